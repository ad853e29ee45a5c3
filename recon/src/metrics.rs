//! Image and depth metrics, full-frame and inside a mask. PSNR and SSIM on [0,1] values
//! (the NeRF protocol: per image, then averaged over views by the caller).

use parallax_core::ImageF32;
use serde::{Deserialize, Serialize};

/// SSIM constants of Wang et al. for a dynamic range of 1: (0.01 L)², (0.03 L)².
const SSIM_C1: f64 = 1e-4;
const SSIM_C2: f64 = 9e-4;
/// SSIM window: 11 taps of a Gaussian with σ = 1.5 px (Wang et al.).
const SSIM_RADIUS: i64 = 5;
const SSIM_SIGMA: f64 = 1.5;
/// PSNR of a perfect match is infinite; report this ceiling instead (MSE 1e-10).
const PSNR_CEILING_DB: f64 = 100.0;

/// PSNR (dB) over pixels where `mask` (if given) is > 0.5, all channels.
pub fn psnr(a: &ImageF32, b: &ImageF32, mask: Option<&ImageF32>) -> Option<f64> {
    let mse = mse(a, b, mask)?;
    Some(if mse <= 1e-10 {
        PSNR_CEILING_DB
    } else {
        -10.0 * mse.log10()
    })
}

/// Mean squared error over masked pixels and all channels; `None` if no pixel is selected.
pub fn mse(a: &ImageF32, b: &ImageF32, mask: Option<&ImageF32>) -> Option<f64> {
    assert_eq!(
        (a.width, a.height, a.channels),
        (b.width, b.height, b.channels),
        "mse: image shapes differ"
    );
    let ch = a.channels as usize;
    let (mut s, mut n) = (0.0f64, 0usize);
    for i in 0..a.pixel_count() {
        if mask.is_some_and(|m| m.data[i] <= 0.5) {
            continue;
        }
        for c in 0..ch {
            let d = (a.data[i * ch + c] - b.data[i * ch + c]) as f64;
            s += d * d;
        }
        n += ch;
    }
    (n > 0).then(|| s / n as f64)
}

fn gaussian_kernel() -> Vec<f64> {
    let k: Vec<f64> = (-SSIM_RADIUS..=SSIM_RADIUS)
        .map(|i| (-(i * i) as f64 / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp())
        .collect();
    let s: f64 = k.iter().sum();
    k.into_iter().map(|v| v / s).collect()
}

/// Separable Gaussian blur with clamped borders, one channel.
fn blur(src: &[f64], w: usize, h: usize, k: &[f64]) -> Vec<f64> {
    let r = SSIM_RADIUS;
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let xx = (x as i64 + j as i64 - r).clamp(0, w as i64 - 1) as usize;
                s += kv * src[y * w + xx];
            }
            tmp[y * w + x] = s;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let yy = (y as i64 + j as i64 - r).clamp(0, h as i64 - 1) as usize;
                s += kv * tmp[yy * w + x];
            }
            out[y * w + x] = s;
        }
    }
    out
}

/// Per-pixel SSIM map averaged over channels.
pub fn ssim_map(a: &ImageF32, b: &ImageF32) -> Vec<f64> {
    assert_eq!(
        (a.width, a.height, a.channels),
        (b.width, b.height, b.channels),
        "ssim: image shapes differ"
    );
    let (w, h, ch) = (a.width as usize, a.height as usize, a.channels as usize);
    let k = gaussian_kernel();
    let mut acc = vec![0.0; w * h];
    for c in 0..ch {
        let x: Vec<f64> = (0..w * h).map(|i| a.data[i * ch + c] as f64).collect();
        let y: Vec<f64> = (0..w * h).map(|i| b.data[i * ch + c] as f64).collect();
        let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
        let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
        let xy: Vec<f64> = x.iter().zip(&y).map(|(p, q)| p * q).collect();
        let (mx, my) = (blur(&x, w, h, &k), blur(&y, w, h, &k));
        let (sxx, syy, sxy) = (
            blur(&xx, w, h, &k),
            blur(&yy, w, h, &k),
            blur(&xy, w, h, &k),
        );
        for i in 0..w * h {
            let vx = sxx[i] - mx[i] * mx[i];
            let vy = syy[i] - my[i] * my[i];
            let cxy = sxy[i] - mx[i] * my[i];
            let num = (2.0 * mx[i] * my[i] + SSIM_C1) * (2.0 * cxy + SSIM_C2);
            let den = (mx[i] * mx[i] + my[i] * my[i] + SSIM_C1) * (vx + vy + SSIM_C2);
            acc[i] += num / den / ch as f64;
        }
    }
    acc
}

/// Mean SSIM over masked pixels (all pixels without a mask).
pub fn ssim(a: &ImageF32, b: &ImageF32, mask: Option<&ImageF32>) -> Option<f64> {
    let map = ssim_map(a, b);
    let (mut s, mut n) = (0.0, 0usize);
    for (i, v) in map.iter().enumerate() {
        if mask.is_some_and(|m| m.data[i] <= 0.5) {
            continue;
        }
        s += v;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// Depth errors (metres) over pixels valid in both maps (> 0) and inside the mask.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DepthErrors {
    /// Mean absolute error.
    pub l1_m: f64,
    /// Root mean squared error.
    pub l2_m: f64,
    pub pixels: usize,
}

pub fn depth_errors(
    pred: &ImageF32,
    gt: &ImageF32,
    mask: Option<&ImageF32>,
) -> Option<DepthErrors> {
    let (mut s1, mut s2, mut n) = (0.0, 0.0, 0usize);
    for i in 0..gt.data.len() {
        if mask.is_some_and(|m| m.data[i] <= 0.5) || gt.data[i] <= 0.0 || pred.data[i] <= 0.0 {
            continue;
        }
        let d = (pred.data[i] - gt.data[i]) as f64;
        s1 += d.abs();
        s2 += d * d;
        n += 1;
    }
    (n > 0).then(|| DepthErrors {
        l1_m: s1 / n as f64,
        l2_m: (s2 / n as f64).sqrt(),
        pixels: n,
    })
}

/// Mean of the values that exist.
pub fn mean(v: impl IntoIterator<Item = Option<f64>>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v.into_iter().flatten() {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_core::Rng;

    fn noise_img(seed: u64, w: u32, h: u32) -> ImageF32 {
        let mut r = Rng::new(seed);
        let mut img = ImageF32::new(w, h, 3);
        img.data.iter_mut().for_each(|v| *v = r.uniform() as f32);
        img
    }

    /// PSNR of known MSE: f64 logs, exact to rounding.
    const DB_TOL: f64 = 1e-9;

    #[test]
    fn psnr_of_constant_offset_and_mask() {
        let a = ImageF32::filled(8, 8, 3, 0.5);
        let mut b = ImageF32::filled(8, 8, 3, 0.6);
        let want = -10.0 * (0.1f64 * 0.1).log10();
        let got = psnr(&a, &b, None).unwrap();
        assert!((got - want).abs() < 1e-4, "psnr {got} vs {want}");
        // Inside a mask that excludes a corrupted pixel the PSNR is unchanged.
        b.data[0] = 10.0;
        let mut m = ImageF32::filled(8, 8, 1, 1.0);
        m.data[0] = 0.0;
        let got_m = psnr(&a, &b, Some(&m)).unwrap();
        assert!(
            (got_m - got).abs() < DB_TOL + 1e-4,
            "masked psnr {got_m} vs {got}"
        );
    }

    #[test]
    fn ssim_identity_and_ordering() {
        let a = noise_img(1, 24, 20);
        let s = ssim(&a, &a, None).unwrap();
        assert!((s - 1.0).abs() < 1e-12, "ssim(a,a) = {s}");
        let mut slight = a.clone();
        slight
            .data
            .iter_mut()
            .for_each(|v| *v = (*v * 0.95 + 0.02).min(1.0));
        let other = noise_img(2, 24, 20);
        let s1 = ssim(&a, &slight, None).unwrap();
        let s2 = ssim(&a, &other, None).unwrap();
        assert!(s1 > 0.9 && s2 < 0.2, "ssim slight {s1} unrelated {s2}");
    }

    #[test]
    fn depth_errors_skip_invalid() {
        let gt = ImageF32 {
            width: 3,
            height: 1,
            channels: 1,
            data: vec![1.0, 2.0, 0.0],
        };
        let pred = ImageF32 {
            data: vec![1.5, 1.0, 5.0],
            ..gt.clone()
        };
        let e = depth_errors(&pred, &gt, None).unwrap();
        assert_eq!(e.pixels, 2);
        assert!(
            (e.l1_m - 0.75).abs() < 1e-6 && (e.l2_m - (0.625f64).sqrt()).abs() < 1e-6,
            "{e:?}"
        );
    }
}
