//! Owned image buffers: row-major, channels interleaved, `width * height * channels` samples.
//! Pixel (x, y) has its centre at integer coordinates (0, 0 = centre of the top-left pixel).

use serde::{Deserialize, Serialize};

/// An owned image with `channels` interleaved samples of type `T` per pixel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Image<T> {
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub data: Vec<T>,
}

/// 8-bit image (grey, RGB or RGBA by `channels`).
pub type ImageU8 = Image<u8>;
/// 16-bit image (grey or depth in mm).
pub type ImageU16 = Image<u16>;
/// Float image (linear intensity, metric depth, masks).
pub type ImageF32 = Image<f32>;

impl<T: Copy + Default> Image<T> {
    /// An image filled with `T::default()`.
    pub fn new(width: u32, height: u32, channels: u32) -> Self {
        Image {
            width,
            height,
            channels,
            data: vec![T::default(); width as usize * height as usize * channels as usize],
        }
    }

    /// An image filled with `value`.
    pub fn filled(width: u32, height: u32, channels: u32, value: T) -> Self {
        Image {
            width,
            height,
            channels,
            data: vec![value; width as usize * height as usize * channels as usize],
        }
    }

    /// Index of sample `c` of pixel (x, y).
    #[inline]
    pub fn index(&self, x: u32, y: u32, c: u32) -> usize {
        ((y as usize * self.width as usize + x as usize) * self.channels as usize) + c as usize
    }

    /// Sample `c` of pixel (x, y). Panics out of bounds (callers index in-range pixels).
    #[inline]
    pub fn get(&self, x: u32, y: u32, c: u32) -> T {
        self.data[self.index(x, y, c)]
    }

    /// Sets sample `c` of pixel (x, y).
    #[inline]
    pub fn set(&mut self, x: u32, y: u32, c: u32, v: T) {
        let i = self.index(x, y, c);
        self.data[i] = v;
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Row `y` as a slice of `width * channels` samples.
    pub fn row(&self, y: u32) -> &[T] {
        let w = self.width as usize * self.channels as usize;
        &self.data[y as usize * w..(y as usize + 1) * w]
    }
}

impl Image<f32> {
    /// Bilinear sample of channel `c` at sub-pixel (x, y) (pixel centres at integers).
    /// Returns `None` outside the area spanned by pixel centres.
    pub fn bilinear(&self, x: f64, y: f64, c: u32) -> Option<f32> {
        if !(x >= 0.0 && y >= 0.0) {
            return None;
        }
        let (w, h) = (self.width as f64, self.height as f64);
        if x > w - 1.0 || y > h - 1.0 {
            return None;
        }
        let x0 = (x.floor() as u32).min(self.width.saturating_sub(2));
        let y0 = (y.floor() as u32).min(self.height.saturating_sub(2));
        let fx = (x - x0 as f64) as f32;
        let fy = (y - y0 as f64) as f32;
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let a = self.get(x0, y0, c) * (1.0 - fx) + self.get(x1, y0, c) * fx;
        let b = self.get(x0, y1, c) * (1.0 - fx) + self.get(x1, y1, c) * fx;
        Some(a * (1.0 - fy) + b * fy)
    }

    /// Converts [0,1] floats to 8-bit with rounding and clamping.
    pub fn to_u8(&self) -> ImageU8 {
        Image {
            width: self.width,
            height: self.height,
            channels: self.channels,
            data: self
                .data
                .iter()
                .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect(),
        }
    }
}

impl Image<u8> {
    /// Converts 8-bit to [0,1] floats.
    pub fn to_f32(&self) -> ImageF32 {
        Image {
            width: self.width,
            height: self.height,
            channels: self.channels,
            data: self.data.iter().map(|&v| v as f32 / 255.0).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_at_centres_and_between() {
        let mut img = ImageF32::new(3, 2, 1);
        img.set(0, 0, 0, 0.0);
        img.set(1, 0, 0, 1.0);
        img.set(2, 0, 0, 2.0);
        img.set(0, 1, 0, 10.0);
        img.set(1, 1, 0, 11.0);
        img.set(2, 1, 0, 12.0);
        assert_eq!(img.bilinear(1.0, 0.0, 0), Some(1.0));
        assert_eq!(img.bilinear(2.0, 1.0, 0), Some(12.0));
        assert_eq!(img.bilinear(0.5, 0.5, 0), Some(5.5));
        assert_eq!(img.bilinear(-0.1, 0.0, 0), None);
        assert_eq!(img.bilinear(f64::NAN, 0.0, 0), None);
    }
}
