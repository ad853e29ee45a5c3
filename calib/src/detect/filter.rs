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
pub(crate) const GAUSS_RADIUS_SIGMAS: f64 = 3.0;

thread_local! {
    /// The blur's intermediate (horizontal pass), kept per thread between calls: a fresh
    /// image-sized buffer costs a page fault per 4 KiB on every detection (~10 % of it).
    static ROWS_PASS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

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
        // Truncation is the floor here (the coordinates are clamped to ≥ 0), and unlike
        // `floor` it needs no libm call on a baseline x86-64 target.
        let x0 = (xc as usize).min(w.saturating_sub(2));
        let y0 = (yc as usize).min(h.saturating_sub(2));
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
        if !(sigma > 0.0) || self.data.is_empty() {
            return self.clone();
        }
        let k = gaussian_kernel(sigma);
        let (w, h) = (self.width as usize, self.height as usize);
        ROWS_PASS.with_borrow_mut(|tmp| self.gaussian_with(&k, w, h, tmp))
    }

    /// [`GrayImage::gaussian`] with the horizontal pass written to `tmp` (every sample of it
    /// is overwritten, so stale contents do not matter).
    fn gaussian_with(&self, k: &[f32], w: usize, h: usize, tmp: &mut Vec<f32>) -> GrayImage {
        if tmp.len() != w * h {
            tmp.resize(w * h, 0.0);
        }
        let mut padded = Vec::with_capacity(w + k.len());
        for (src, dst) in self.data.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
            convolve_row_clamped(src, k, &mut padded, dst);
        }
        let r = k.len() / 2;
        let mut out = vec![0.0f32; w * h];
        let row = |yy: isize| {
            let yy = yy.clamp(0, h as isize - 1) as usize;
            &tmp[yy * w..(yy + 1) * w]
        };
        for (y, dst) in out.chunks_exact_mut(w).enumerate() {
            // The kernel is symmetric: pair the rows at ±j (half the multiplies).
            let y = y as isize;
            for (d, &s) in dst.iter_mut().zip(row(y)) {
                *d = k[r] * s;
            }
            for (j, &kv) in k.iter().enumerate().take(r) {
                let off = (r - j) as isize;
                for ((d, &a), &b) in dst.iter_mut().zip(row(y - off)).zip(row(y + off)) {
                    *d += kv * (a + b);
                }
            }
        }
        GrayImage {
            width: self.width,
            height: self.height,
            data: out,
        }
    }

    /// The rectangle `[x0, x0 + w) × [y0, y0 + h)` clipped to the image, and its top-left
    /// corner (the offset to add to the crop's pixel coordinates).
    pub fn crop(&self, x0: isize, y0: isize, w: usize, h: usize) -> (GrayImage, [usize; 2]) {
        let (iw, ih) = (self.width as isize, self.height as isize);
        let (xa, ya) = (x0.clamp(0, iw), y0.clamp(0, ih));
        let xb = (x0 + w as isize).clamp(xa, iw);
        let yb = (y0 + h as isize).clamp(ya, ih);
        let (cw, ch) = ((xb - xa) as usize, (yb - ya) as usize);
        let mut data = Vec::with_capacity(cw * ch);
        for y in ya as usize..yb as usize {
            let row = y * iw as usize;
            data.extend_from_slice(&self.data[row + xa as usize..row + xb as usize]);
        }
        (
            GrayImage {
                width: cw as u32,
                height: ch as u32,
                data,
            },
            [xa as usize, ya as usize],
        )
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

/// A normalised Gaussian kernel of `2·ceil(3σ) + 1` taps.
fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let r = (GAUSS_RADIUS_SIGMAS * sigma).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// `dst = src ⊛ k` along one row with clamped edges. The row is copied once into `padded`
/// (edge samples repeated), so the inner loop is a branch-free multiply-add over slices that
/// the compiler vectorises.
fn convolve_row_clamped(src: &[f32], k: &[f32], padded: &mut Vec<f32>, dst: &mut [f32]) {
    let r = k.len() / 2;
    let (first, last) = (src[0], src[src.len() - 1]);
    padded.clear();
    padded.extend(std::iter::repeat_n(first, r));
    padded.extend_from_slice(src);
    padded.extend(std::iter::repeat_n(last, r));
    let n = src.len();
    for (d, &s) in dst.iter_mut().zip(&padded[r..r + n]) {
        *d = k[r] * s;
    }
    // The kernel is symmetric: pair the taps at ±(r − j) (half the multiplies).
    for (j, &kv) in k.iter().enumerate().take(r) {
        let (lo, hi) = (&padded[j..j + n], &padded[2 * r - j..2 * r - j + n]);
        for ((d, &a), &b) in dst.iter_mut().zip(lo).zip(hi) {
            *d += kv * (a + b);
        }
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
        // The fast path equals the textbook clamped convolution.
        let mut rng = parallax_core::Rng::new(3);
        let mut img = GrayImage::new(23, 17);
        img.data
            .iter_mut()
            .for_each(|v| *v = rng.range(0.0, 1.0) as f32);
        let fast = img.gaussian(1.3);
        let k = gaussian_kernel(1.3);
        let r = (k.len() / 2) as isize;
        let at = |x: isize, y: isize| img.at(x.clamp(0, 22) as usize, y.clamp(0, 16) as usize);
        for y in 0..17isize {
            for x in 0..23isize {
                let mut acc = 0.0f32;
                for (j, kj) in k.iter().enumerate() {
                    for (i, ki) in k.iter().enumerate() {
                        acc += kj * ki * at(x + i as isize - r, y + j as isize - r);
                    }
                }
                let got = fast.at(x as usize, y as usize);
                assert!(
                    (got - acc).abs() < FLOAT_TOL,
                    "({x},{y}): fast={got} direct={acc} tol={FLOAT_TOL}"
                );
            }
        }
        let (c, o) = img.crop(20, -2, 5, 6);
        assert_eq!((c.width, c.height, o), (3, 4, [20, 0]));
        assert_eq!(c.at(2, 3), img.at(22, 3));
        let v = ramp.sample(1.25, 2.5);
        assert!((v - 26.25).abs() < FLOAT_TOL, "sample={v} expect=26.25");
        assert_eq!(ramp.sample(3.0, 3.0), 33.0);
    }
}
