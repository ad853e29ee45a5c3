//! Per-camera ray maps: unit rays in the camera frame at every pixel corner (and optionally at
//! every pixel centre), computed once through the true lens and reused for all poses.

use parallax_calib::Lens;
use rayon::prelude::*;

/// Unit rays of one camera, camera frame (x right, y down, z forward).
///
/// Corner `(i, j)` (i in 0..=width, j in 0..=height) is the pixel corner at image coordinates
/// `(i - 0.5, j - 0.5)`: pixel `(x, y)` (centre at integer coordinates) spans corners
/// `(x, y)`..`(x + 1, y + 1)`. A ray the lens cannot unproject is stored as NaN.
#[derive(Clone, Debug)]
pub struct RayMap {
    pub width: u32,
    pub height: u32,
    corners: Vec<[f32; 3]>,
    centres: Option<Vec<[f64; 3]>>,
}

const NAN_RAY: [f32; 3] = [f32::NAN; 3];

impl RayMap {
    /// Rays at every pixel corner of a `width × height` image (parallel over rows).
    /// With `with_centres`, also exact f64 rays at pixel centres (for depth ground truth).
    pub fn new(lens: &Lens, width: u32, height: u32, with_centres: bool) -> Self {
        let cw = width as usize + 1;
        let mut corners = vec![NAN_RAY; cw * (height as usize + 1)];
        corners.par_chunks_mut(cw).enumerate().for_each(|(j, row)| {
            for (i, out) in row.iter_mut().enumerate() {
                let q = [i as f64 - 0.5, j as f64 - 0.5];
                if let Some(d) = lens.unproject(q) {
                    *out = [d[0] as f32, d[1] as f32, d[2] as f32];
                }
            }
        });
        let centres = with_centres.then(|| {
            let mut c = vec![[f64::NAN; 3]; width as usize * height as usize];
            c.par_chunks_mut(width as usize)
                .enumerate()
                .for_each(|(y, row)| {
                    for (x, out) in row.iter_mut().enumerate() {
                        if let Some(d) = lens.unproject([x as f64, y as f64]) {
                            *out = d;
                        }
                    }
                });
            c
        });
        RayMap {
            width,
            height,
            corners,
            centres,
        }
    }

    /// Ray at corner `(i, j)`, i in 0..=width, j in 0..=height (NaN where the lens failed).
    #[inline]
    pub fn corner(&self, i: u32, j: u32) -> [f32; 3] {
        self.corners[j as usize * (self.width as usize + 1) + i as usize]
    }

    /// All corner rays, row-major with `width + 1` per row.
    pub fn corners(&self) -> &[[f32; 3]] {
        &self.corners
    }

    /// Exact ray at the centre of pixel `(x, y)` when built `with_centres`, else the normalised
    /// mean of its four corner rays (second-order accurate).
    pub fn centre(&self, x: u32, y: u32) -> [f64; 3] {
        if let Some(c) = &self.centres {
            return c[y as usize * self.width as usize + x as usize];
        }
        self.interpolate(x, y, 0.5, 0.5)
    }

    /// Ray at sub-pixel position `(x - 0.5 + fx, y - 0.5 + fy)`, fx, fy in [0, 1], bilinear in
    /// the pixel's corner rays and renormalised.
    pub fn interpolate(&self, x: u32, y: u32, fx: f64, fy: f64) -> [f64; 3] {
        let c00 = self.corner(x, y);
        let c10 = self.corner(x + 1, y);
        let c01 = self.corner(x, y + 1);
        let c11 = self.corner(x + 1, y + 1);
        let mut d = [0.0f64; 3];
        for k in 0..3 {
            let top = c00[k] as f64 * (1.0 - fx) + c10[k] as f64 * fx;
            let bot = c01[k] as f64 * (1.0 - fx) + c11[k] as f64 * fx;
            d[k] = top * (1.0 - fy) + bot * fy;
        }
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        [d[0] / n, d[1] / n, d[2] / n]
    }
}
