//! A small supersampled renderer of calibration targets with exact corner truth, for the
//! detectors' tests and `parallax bench detect`. The simulator's renderer (parallax-sim) is
//! the full one; this keeps calib's tests self-contained.
//!
//! Camera: pinhole with radial distortion `x_d = x·(1 + k1 r² + k2 r⁴)` on normalised
//! coordinates (a stand-in for the real lens models, invertible by fixed-point iteration),
//! pixel centres at integers. Image = `dark + (bright − dark)·reflectance`, background grey
//! where the ray misses the printed board, Gaussian blur, then Gaussian noise.

use super::GrayImage;
use crate::target::Target;
use glam::{DMat3, DVec3};
use parallax_core::Rng;
use rayon::prelude::*;

/// Scene and camera of one synthetic view.
#[derive(Clone, Debug)]
pub struct SynthView {
    pub width: u32,
    pub height: u32,
    /// Pinhole focal length (px) and principal point.
    pub f_px: f64,
    pub c_px: [f64; 2],
    /// Radial distortion on normalised coordinates.
    pub k1: f64,
    pub k2: f64,
    /// Rotation and translation (metres) of `cam_from_board`.
    pub cam_from_board_r: DMat3,
    pub cam_from_board_t: DVec3,
    /// Gaussian blur σ (px) applied after rendering; 0 for none.
    pub blur_px: f64,
    /// Gaussian noise σ in intensity units (image spans 0..1).
    pub noise: f64,
    /// Supersampling per axis.
    pub supersample: u32,
    pub seed: u64,
}

/// Intensities of black ink, white paper and the background.
const DARK: f32 = 0.1;
const BRIGHT: f32 = 0.9;
const BACKGROUND: f32 = 0.45;
/// Fixed-point iterations inverting the radial distortion; converges to 1e-12 for |k1 r²| < 0.5.
const UNDISTORT_ITERS: usize = 30;

impl SynthView {
    /// A view of the board centred `distance_m` in front of the camera, tilted by `tilt_deg`
    /// about an axis at `axis_deg` in the board plane and rotated by `roll_deg` about the
    /// optical axis. `camera_on_plus_z` puts the camera on the board's +z side (AprilGrid:
    /// the printed face is seen from +z); otherwise on −z (chessboard, OpenCV's convention).
    #[allow(clippy::too_many_arguments)]
    pub fn looking_at(
        target: &Target,
        width: u32,
        height: u32,
        f_px: f64,
        distance_m: f64,
        tilt_deg: f64,
        axis_deg: f64,
        roll_deg: f64,
        camera_on_plus_z: bool,
    ) -> Self {
        let (lo, hi) = target.printed_extent();
        let centre = DVec3::new(0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.0);
        let flip = if camera_on_plus_z {
            DMat3::from_diagonal(DVec3::new(-1.0, 1.0, -1.0))
        } else {
            DMat3::IDENTITY
        };
        let axis = DVec3::new(
            axis_deg.to_radians().cos(),
            axis_deg.to_radians().sin(),
            0.0,
        );
        let r = DMat3::from_rotation_z(roll_deg.to_radians())
            * DMat3::from_axis_angle(axis, tilt_deg.to_radians())
            * flip;
        let t = DVec3::new(0.0, 0.0, distance_m) - r * centre;
        SynthView {
            width,
            height,
            f_px,
            c_px: [0.5 * (width as f64 - 1.0), 0.5 * (height as f64 - 1.0)],
            k1: 0.0,
            k2: 0.0,
            cam_from_board_r: r,
            cam_from_board_t: t,
            blur_px: 1.0,
            noise: 0.01,
            supersample: 4,
            seed: 0,
        }
    }

    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let s = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        (x * s, y * s)
    }

    /// Pixel of a camera-frame point; `None` behind the camera.
    pub fn project_cam(&self, p: DVec3) -> Option<[f64; 2]> {
        if !(p.z > 0.0) {
            return None;
        }
        let (xd, yd) = self.distort(p.x / p.z, p.y / p.z);
        Some([self.f_px * xd + self.c_px[0], self.f_px * yd + self.c_px[1]])
    }

    /// Pixel of a board point.
    pub fn project_board(&self, p_in_board: [f64; 3]) -> Option<[f64; 2]> {
        self.project_cam(self.cam_from_board_r * DVec3::from(p_in_board) + self.cam_from_board_t)
    }

    /// True pixel of every target point (`None` behind the camera or outside the image).
    pub fn truth(&self, target: &Target) -> Vec<Option<[f64; 2]>> {
        target
            .points()
            .into_iter()
            .map(|p| {
                self.project_board(p).filter(|q| {
                    q[0] >= 0.0
                        && q[1] >= 0.0
                        && q[0] <= self.width as f64 - 1.0
                        && q[1] <= self.height as f64 - 1.0
                })
            })
            .collect()
    }

    /// Renders the view.
    pub fn render(&self, target: &Target) -> GrayImage {
        let w = self.width as usize;
        // n-rooks lattice of ss² samples: every sample has its own row and column, so an
        // axis-aligned edge is resolved to 1/ss² px instead of a square grid's 1/ss.
        let ns = (self.supersample.max(1) * self.supersample.max(1)) as usize;
        let mult = lattice_multiplier(ns);
        let offsets: Vec<(f64, f64)> = (0..ns)
            .map(|k| {
                (
                    (k as f64 + 0.5) / ns as f64 - 0.5,
                    ((k * mult) % ns) as f64 / ns as f64 + 0.5 / ns as f64 - 0.5,
                )
            })
            .collect();
        let rt = self.cam_from_board_r.transpose();
        let o_b = -(rt * self.cam_from_board_t);
        let mut img = GrayImage::new(self.width, self.height);
        let distorted = self.k1 != 0.0 || self.k2 != 0.0;
        img.data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, out) in row.iter_mut().enumerate() {
                let mut acc = 0.0f32;
                for &(ox, oy) in &offsets {
                    {
                        let (u, v) = (x as f64 + ox, y as f64 + oy);
                        let (xd, yd) = (
                            (u - self.c_px[0]) / self.f_px,
                            (v - self.c_px[1]) / self.f_px,
                        );
                        let (mut xu, mut yu) = (xd, yd);
                        for _ in 0..if distorted { UNDISTORT_ITERS } else { 0 } {
                            let r2 = xu * xu + yu * yu;
                            let s = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
                            xu = xd / s;
                            yu = yd / s;
                        }
                        let d_b = rt * DVec3::new(xu, yu, 1.0);
                        let lambda = -o_b.z / d_b.z;
                        let val = if lambda > 0.0 && lambda.is_finite() {
                            let p = o_b + lambda * d_b;
                            target
                                .reflectance(p.x, p.y)
                                .map_or(BACKGROUND, |r| DARK + (BRIGHT - DARK) * r)
                        } else {
                            BACKGROUND
                        };
                        acc += val;
                    }
                }
                *out = acc / ns as f32;
            }
        });
        let mut img = img.gaussian(self.blur_px);
        if self.noise > 0.0 {
            let mut rng = Rng::new(self.seed);
            for v in &mut img.data {
                *v += rng.gauss(self.noise) as f32;
            }
        }
        img
    }
}

/// The odd multiplier nearest n/φ coprime with n: a rank-1 lattice that spreads the samples.
fn lattice_multiplier(n: usize) -> usize {
    let gcd = |mut a: usize, mut b: usize| {
        while b != 0 {
            (a, b) = (b, a % b);
        }
        a
    };
    let target = (n as f64 * 0.618_034).round() as usize;
    (0..n)
        .flat_map(|d| [target + d, target.saturating_sub(d)])
        .find(|&m| m > 0 && m < n && gcd(m, n) == 1)
        .unwrap_or(1)
}
