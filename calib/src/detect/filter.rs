//! Single-channel float images and the few filters the detectors need.

use parallax_core::image::Image;

/// A single-channel float image, row-major; any scale (the detectors normalise contrast).
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

/// Gaussian kernels are cut at this many standard deviations (the tail beyond holds < 0.3 %).
const GAUSS_RADIUS_SIGMAS: f64 = 3.0;

impl GrayImage {
    /// A zero image.
    pub fn new(width: u32, height: u32) -> Self {
        GrayImage {
            width,
            height,
            data: vec![0.0; width as usize * height as usize],
        }
    }

    /// Grey from 8-bit (channels averaged), scaled to [0, 1].
    pub fn from_u8(img: &Image<u8>) -> Self {
        Self::from_samples(img.width, img.height, img.channels, &img.data, 1.0 / 255.0)
    }

    /// Grey from 16-bit (channels averaged), scaled to [0, 1].
    pub fn from_u16(img: &Image<u16>) -> Self {
        Self::from_samples(
            img.width,
            img.height,
            img.channels,
            &img.data,
            1.0 / 65535.0,
        )
    }

    /// Grey from float (channels averaged), unscaled.
    pub fn from_f32(img: &Image<f32>) -> Self {
        Self::from_samples(img.width, img.height, img.channels, &img.data, 1.0)
    }

    fn from_samples<T: Copy + Into<f64>>(w: u32, h: u32, ch: u32, data: &[T], scale: f64) -> Self {
        let ch = ch.max(1) as usize;
        let n = w as usize * h as usize;
        let colour = if ch >= 3 { 3 } else { 1 };
        let data = (0..n)
            .map(|i| {
                let s: f64 = (0..colour)
                    .map(|c| data.get(i * ch + c).map_or(0.0, |&v| v.into()))
                    .sum();
                (s * scale / colour as f64) as f32
            })
            .collect();
        GrayImage {
            width: w,
            height: h,
            data,
        }
    }

    /// As an `Image<f32>` with one channel.
    pub fn to_image(&self) -> Image<f32> {
        Image {
            width: self.width,
            height: self.height,
            channels: 1,
            data: self.data.clone(),
        }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width as usize + x]
    }

    /// Bilinear sample at (x, y), clamped to the image (pixel centres at integers).
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let (w, h) = (self.width as usize, self.height as usize);
        let xc = x.clamp(0.0, (w - 1) as f64);
        let yc = y.clamp(0.0, (h - 1) as f64);
        let x0 = (xc.floor() as usize).min(w.saturating_sub(2));
        let y0 = (yc.floor() as usize).min(h.saturating_sub(2));
        let fx = (xc - x0 as f64) as f32;
        let fy = (yc - y0 as f64) as f32;
        let i = y0 * w + x0;
        let d = &self.data;
        let a = d[i] + (d[i + 1] - d[i]) * fx;
        let b = d[i + w] + (d[i + w + 1] - d[i + w]) * fx;
        a + (b - a) * fy
    }

    /// Bicubic (Catmull-Rom) sample at (x, y), clamped to the image. Its derivative is
    /// continuous, so fits over resampled windows do not see bilinear's facets.
    pub fn sample_cubic(&self, x: f64, y: f64) -> f32 {
        let (w, h) = (self.width as isize, self.height as isize);
        let (fx, fy) = (x.floor(), y.floor());
        let (tx, ty) = ((x - fx) as f32, (y - fy) as f32);
        let (ix, iy) = (fx as isize, fy as isize);
        let weights = |t: f32| {
            let (t2, t3) = (t * t, t * t * t);
            [
                -0.5 * t3 + t2 - 0.5 * t,
                1.5 * t3 - 2.5 * t2 + 1.0,
                -1.5 * t3 + 2.0 * t2 + 0.5 * t,
                0.5 * t3 - 0.5 * t2,
            ]
        };
        let (wx, wy) = (weights(tx), weights(ty));
        let mut acc = 0.0;
        for (j, wyj) in wy.iter().enumerate() {
            let yy = (iy + j as isize - 1).clamp(0, h - 1) as usize;
            let row = &self.data[yy * w as usize..(yy + 1) * w as usize];
            let mut r = 0.0;
            for (i, wxi) in wx.iter().enumerate() {
                let xx = (ix + i as isize - 1).clamp(0, w - 1) as usize;
                r += wxi * row[xx];
            }
            acc += wyj * r;
        }
        acc
    }

    /// True when (x, y) is at least `margin` pixels inside the image.
    #[inline]
    pub fn inside(&self, x: f64, y: f64, margin: f64) -> bool {
        x >= margin
            && y >= margin
            && x <= self.width as f64 - 1.0 - margin
            && y <= self.height as f64 - 1.0 - margin
    }

    /// Separable Gaussian blur with standard deviation `sigma` px (edges clamped).
    pub fn gaussian(&self, sigma: f64) -> GrayImage {
        if !(sigma > 0.0) {
            return self.clone();
        }
        let r = (GAUSS_RADIUS_SIGMAS * sigma).ceil() as isize;
        let mut k: Vec<f32> = (-r..=r)
            .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let s: f32 = k.iter().sum();
        k.iter_mut().for_each(|v| *v /= s);
        let (w, h) = (self.width as usize, self.height as usize);
        let mut tmp = vec![0.0f32; w * h];
        for y in 0..h {
            let row = &self.data[y * w..(y + 1) * w];
            let out = &mut tmp[y * w..(y + 1) * w];
            for (x, o) in out.iter_mut().enumerate() {
                let mut acc = 0.0;
                for (j, kv) in k.iter().enumerate() {
                    let xx = (x as isize + j as isize - r).clamp(0, w as isize - 1) as usize;
                    acc += kv * row[xx];
                }
                *o = acc;
            }
        }
        let mut out = vec![0.0f32; w * h];
        for y in 0..h {
            for (j, kv) in k.iter().enumerate() {
                let yy = (y as isize + j as isize - r).clamp(0, h as isize - 1) as usize;
                let src = &tmp[yy * w..(yy + 1) * w];
                let dst = &mut out[y * w..(y + 1) * w];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += kv * s;
                }
            }
        }
        GrayImage {
            width: self.width,
            height: self.height,
            data: out,
        }
    }

    /// (min, max) of the samples.
    pub fn min_max(&self) -> (f32, f32) {
        self.data
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A blur preserves the mean of a constant image to float rounding.
    const FLOAT_TOL: f32 = 1e-5;

    #[test]
    fn gaussian_keeps_constant_and_sample_interpolates() {
        let mut img = GrayImage::new(20, 10);
        img.data.iter_mut().for_each(|v| *v = 0.5);
        let b = img.gaussian(1.5);
        assert!(b.data.iter().all(|&v| (v - 0.5).abs() < FLOAT_TOL));
        let mut ramp = GrayImage::new(4, 4);
        for y in 0..4 {
            for x in 0..4 {
                ramp.data[y * 4 + x] = x as f32 + 10.0 * y as f32;
            }
        }
        let v = ramp.sample(1.25, 2.5);
        assert!((v - 26.25).abs() < FLOAT_TOL, "sample={v} expect=26.25");
        assert_eq!(ramp.sample(3.0, 3.0), 33.0);
    }
}
