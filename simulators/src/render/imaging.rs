//! The imaging chain from linear radiance to sensor values: exposure gain and vignetting
//! (applied by the renderers per pixel, see [`Imaging::vignette`]), then Gaussian optical blur,
//! shot + read noise and 8-bit quantisation ([`Imaging::develop`]).

use parallax_core::{ImageF32, ImageU8, Rng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Gaussian kernel half-width in standard deviations: the tail beyond 3σ holds 0.27 % of the
/// weight, below one 8-bit step for any contrast.
const BLUR_RADIUS_SIGMAS: f64 = 3.0;
/// Below this σ (px) blur is skipped: the kernel would be a delta to within f32 precision.
const MIN_BLUR_SIGMA_PX: f64 = 1e-3;

/// Sensor and optics settings. All intensities are linear, 1.0 = full scale (255).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Imaging {
    /// Radiance → signal gain (exposure time × gain); 1.0 maps white paper to `paper` level.
    pub exposure_gain: f64,
    /// Relative brightness loss at the image corner (the rig file's `vignetting`):
    /// gain = 1 − v·(r / r_corner)², r = distance from the image centre.
    pub vignetting: f64,
    /// Standard deviation of the Gaussian point-spread function, pixels.
    pub blur_sigma_px: f64,
    /// Read noise σ, full-scale units.
    pub read_noise: f64,
    /// Shot noise: variance per unit signal (σ² = shot_noise · signal), full-scale units.
    pub shot_noise: f64,
}

impl Default for Imaging {
    fn default() -> Self {
        Imaging {
            exposure_gain: 1.0,
            vignetting: 0.3,
            blur_sigma_px: 0.7,
            read_noise: 0.004,
            shot_noise: 0.0004,
        }
    }
}

impl Imaging {
    /// No blur, no noise, no vignetting: the ideal pixel-integrated image.
    pub fn ideal() -> Self {
        Imaging {
            exposure_gain: 1.0,
            vignetting: 0.0,
            blur_sigma_px: 0.0,
            read_noise: 0.0,
            shot_noise: 0.0,
        }
    }

    /// Exposure × vignetting factor at pixel (x, y) of a `width × height` image.
    #[inline]
    pub fn vignette(&self, x: f64, y: f64, width: u32, height: u32) -> f32 {
        let (cx, cy) = (0.5 * (width as f64 - 1.0), 0.5 * (height as f64 - 1.0));
        let r2_corner = (cx * cx + cy * cy).max(1.0);
        let r2 = (x - cx).powi(2) + (y - cy).powi(2);
        (self.exposure_gain * (1.0 - self.vignetting * r2 / r2_corner)) as f32
    }

    /// Blurs, adds noise from the stream `(seed, stream)` and quantises to 8 bits.
    /// Deterministic: noise of row `y` comes from its own derived generator.
    pub fn develop(&self, radiance: &mut ImageF32, seed: u64, stream: u64) -> ImageU8 {
        gaussian_blur(radiance, self.blur_sigma_px);
        self.add_noise(radiance, seed, stream);
        radiance.to_u8()
    }

    /// Adds shot + read noise in place.
    pub fn add_noise(&self, img: &mut ImageF32, seed: u64, stream: u64) {
        if self.read_noise <= 0.0 && self.shot_noise <= 0.0 {
            return;
        }
        let row_len = (img.width * img.channels) as usize;
        let base = Rng::derive(seed, stream).next_u64();
        let (read2, shot) = (self.read_noise * self.read_noise, self.shot_noise);
        img.data
            .par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(y, row)| {
                let mut rng = Rng::derive(base, y as u64);
                for v in row.iter_mut() {
                    let var = read2 + shot * (*v as f64).max(0.0);
                    *v += (var.sqrt() * fast_normal(&mut rng)) as f32;
                }
            });
    }
}

/// Approximately standard-normal sample: the sum of four 16-bit uniforms from one draw, centred
/// and scaled to unit variance (Irwin–Hall, n = 4: bounded at ±3.5σ, kurtosis 2.4 instead of 3).
/// Six times cheaper than the polar method and ample for sensor noise on 3 Mpx frames.
#[inline]
fn fast_normal(rng: &mut Rng) -> f64 {
    let u = rng.next_u64();
    let s = (u & 0xFFFF) + ((u >> 16) & 0xFFFF) + ((u >> 32) & 0xFFFF) + (u >> 48);
    // Each 16-bit uniform has mean 32767.5 and variance (65536² − 1)/12.
    const MEAN: f64 = 4.0 * 32767.5;
    const INV_SD: f64 = 1.0 / 37837.2; // sqrt(4 · (65536² − 1) / 12)
    (s as f64 - MEAN) * INV_SD
}

/// Normalised 1-D Gaussian taps for σ (px), length 2r + 1.
fn gaussian_taps(sigma_px: f64) -> Vec<f32> {
    let r = (BLUR_RADIUS_SIGMAS * sigma_px).ceil() as i64;
    let w: Vec<f64> = (-r..=r)
        .map(|i| (-0.5 * (i as f64 / sigma_px).powi(2)).exp())
        .collect();
    let s: f64 = w.iter().sum();
    w.iter().map(|v| (v / s) as f32).collect()
}

/// Separable Gaussian blur in place, edges clamped (the scene continues beyond the border).
pub fn gaussian_blur(img: &mut ImageF32, sigma_px: f64) {
    if !(sigma_px > MIN_BLUR_SIGMA_PX) || img.width == 0 || img.height == 0 {
        return;
    }
    let taps = gaussian_taps(sigma_px);
    let r = (taps.len() / 2) as i64;
    let (w, h, ch) = (img.width as i64, img.height as i64, img.channels as usize);
    let row_len = w as usize * ch;
    // Horizontal pass.
    let src = img.data.clone();
    img.data
        .par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(y, out)| {
            let row = &src[y * row_len..(y + 1) * row_len];
            for x in 0..w {
                if x >= r && x + r < w {
                    // Interior: no clamping, contiguous taps.
                    let base = (x - r) as usize * ch;
                    for c in 0..ch {
                        let mut acc = 0.0f32;
                        for (k, &t) in taps.iter().enumerate() {
                            acc += t * row[base + k * ch + c];
                        }
                        out[x as usize * ch + c] = acc;
                    }
                    continue;
                }
                for c in 0..ch {
                    let mut acc = 0.0f32;
                    for (k, &t) in taps.iter().enumerate() {
                        let xx = (x + k as i64 - r).clamp(0, w - 1) as usize;
                        acc += t * row[xx * ch + c];
                    }
                    out[x as usize * ch + c] = acc;
                }
            }
        });
    // Vertical pass.
    let src = img.data.clone();
    img.data
        .par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(y, out)| {
            out.iter_mut().for_each(|v| *v = 0.0);
            for (k, &t) in taps.iter().enumerate() {
                let yy = (y as i64 + k as i64 - r).clamp(0, h - 1) as usize;
                let row = &src[yy * row_len..(yy + 1) * row_len];
                for (o, s) in out.iter_mut().zip(row) {
                    *o += t * s;
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Blur must preserve the mean of an image to f32 rounding (normalised kernel).
    const MEAN_TOL: f64 = 1e-5;

    /// 10⁶ samples: the mean's standard error is 0.001, the variance's 0.0014 (Irwin–Hall
    /// kurtosis 2.4); 5σ.
    #[test]
    fn fast_normal_moments() {
        let mut rng = Rng::new(3);
        let n = 1_000_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let z = fast_normal(&mut rng);
            s1 += z;
            s2 += z * z;
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.005, "mean={mean} tol=0.005");
        assert!((var - 1.0).abs() < 0.007, "var={var} tol=0.007");
    }

    #[test]
    fn blur_preserves_constant_and_mean() {
        let mut img = ImageF32::filled(17, 9, 1, 0.25);
        gaussian_blur(&mut img, 1.3);
        for v in &img.data {
            assert!((v - 0.25).abs() < 1e-6, "constant changed: {v}");
        }
        let mut img = ImageF32::new(31, 31, 1);
        img.set(15, 15, 0, 1.0);
        gaussian_blur(&mut img, 1.0);
        let s: f64 = img.data.iter().map(|&v| v as f64).sum();
        assert!((s - 1.0).abs() < MEAN_TOL, "sum={s} tol={MEAN_TOL}");
        // Second moment = σ² per axis.
        let var: f64 = (0..31)
            .flat_map(|y| (0..31).map(move |x| (x, y)))
            .map(|(x, _y)| img.get(x, _y, 0) as f64 * ((x as f64 - 15.0).powi(2)))
            .sum();
        assert!((var - 1.0).abs() < 0.01, "var={var} want 1 tol=0.01");
    }
}
