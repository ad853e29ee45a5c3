//! Calibration-target renderer: rays ∩ (optionally warped) board, printed appearance from
//! [`Target::reflectance`], supersampling only where a pixel's footprint straddles an edge.
//!
//! Every edge of the printed pattern lies on one of a finite set of board-frame lines
//! `x = xs[i]` or `y = ys[j]` (chessboard squares, AprilGrid tag cells and gap squares, the
//! printed extent). A pixel whose footprint's bounding box (in board coordinates) crosses none of
//! them is uniform and takes one sample; the others are integrated over a 55-point Fibonacci
//! lattice, whose 55 distinct abscissae and ordinates resolve an axis-aligned edge to 1/55 px.

use super::{Imaging, RayMap};
use parallax_calib::Target;
use parallax_core::{ImageF32, Rt};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Supersampling lattice size (a Fibonacci number) and its generator (the previous one).
const AA_SAMPLES: usize = 55;
const AA_GENERATOR: usize = 34;
/// Fixed-point iterations of ray ∩ warped board: each contracts the error by
/// |∇warp|·tan(incidence) ≲ 0.05 for mm-scale warps at ≤ 70° incidence, so 4 give < 1e-8 m.
const WARP_ITERATIONS: usize = 4;
/// Cells per tag side of a Kalibr tag36h11 AprilGrid tag (6 data + 2 × 2 border).
const APRILGRID_TAG_CELLS: u32 = 10;

/// mrcal's `calobject_warp`: z += 4·kx·xr·(1 − xr) + 4·ky·yr·(1 − yr), with xr, yr the board
/// point coordinates divided by the span of the points (for a chessboard xr = col/(cols − 1)).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BoardWarp {
    /// Deflection at the board centre along x, metres.
    pub kx_m: f64,
    /// Deflection at the board centre along y, metres.
    pub ky_m: f64,
}

impl BoardWarp {
    /// True when both deflections are zero.
    pub fn is_flat(&self) -> bool {
        self.kx_m == 0.0 && self.ky_m == 0.0
    }
}

/// Printed appearance: reflectance of ink and paper, and the brightness of what lies behind.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoardLook {
    pub ink: f32,
    pub paper: f32,
    /// Mean background radiance (a smooth, corner-free function of the ray around this level).
    pub background: f32,
    /// Albedo of the unprinted back of the board.
    pub back: f32,
}

impl Default for BoardLook {
    fn default() -> Self {
        BoardLook {
            ink: 0.06,
            paper: 0.85,
            background: 0.35,
            back: 0.5,
        }
    }
}

/// Renders one target with a given warp and look. Build once, render any pose through any
/// camera's [`RayMap`].
#[derive(Clone, Debug)]
pub struct BoardRenderer {
    pub target: Target,
    pub warp: BoardWarp,
    pub look: BoardLook,
    span: [f64; 2],
    extent: ([f64; 2], [f64; 2]),
    edges_x: Vec<f64>,
    edges_y: Vec<f64>,
    lattice: Vec<[f32; 2]>,
}

/// Sorted, deduplicated candidate edge positions along one board axis.
fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v.dedup();
    v
}

/// True if some value of the sorted `lines` lies in [lo, hi].
#[inline]
fn crosses(lines: &[f64], lo: f64, hi: f64) -> bool {
    let i = lines.partition_point(|&v| v < lo);
    i < lines.len() && lines[i] <= hi
}

impl BoardRenderer {
    pub fn new(target: Target, warp: BoardWarp, look: BoardLook) -> Self {
        let (lo, hi) = target.printed_extent();
        let (mut xs, mut ys) = (vec![lo[0], hi[0]], vec![lo[1], hi[1]]);
        match target {
            Target::Chessboard {
                rows,
                cols,
                square_m,
            } => {
                xs.extend((-1..=cols as i64).map(|k| k as f64 * square_m));
                ys.extend((-1..=rows as i64).map(|k| k as f64 * square_m));
            }
            Target::Aprilgrid {
                tag_rows,
                tag_cols,
                tag_size_m,
                spacing_ratio,
                ..
            } => {
                let pitch = tag_size_m * (1.0 + spacing_ratio);
                let cell = tag_size_m / APRILGRID_TAG_CELLS as f64;
                for (n, out) in [(tag_cols, &mut xs), (tag_rows, &mut ys)] {
                    for c in 0..=n {
                        for k in 0..=APRILGRID_TAG_CELLS {
                            out.push(c as f64 * pitch + k as f64 * cell);
                        }
                    }
                }
            }
        }
        let pts = target.points();
        let span = [
            pts.iter().map(|p| p[0]).fold(0.0, f64::max),
            pts.iter().map(|p| p[1]).fold(0.0, f64::max),
        ];
        let lattice = (0..AA_SAMPLES)
            .map(|i| {
                let fx = (i as f64 + 0.5) / AA_SAMPLES as f64;
                let fy = (((i * AA_GENERATOR) % AA_SAMPLES) as f64 + 0.5) / AA_SAMPLES as f64;
                [fx as f32, fy as f32]
            })
            .collect();
        BoardRenderer {
            target,
            warp,
            look,
            span,
            extent: (lo, hi),
            edges_x: sorted(xs),
            edges_y: sorted(ys),
            lattice,
        }
    }

    /// Warp height z (board frame, metres) at board point (x, y).
    #[inline]
    pub fn warp_z(&self, x: f64, y: f64) -> f64 {
        if self.warp.is_flat() {
            return 0.0;
        }
        let xr = if self.span[0] > 0.0 {
            x / self.span[0]
        } else {
            0.0
        };
        let yr = if self.span[1] > 0.0 {
            y / self.span[1]
        } else {
            0.0
        };
        4.0 * self.warp.kx_m * xr * (1.0 - xr) + 4.0 * self.warp.ky_m * yr * (1.0 - yr)
    }

    /// Board point `id` including the warp, board frame, metres.
    pub fn point(&self, id: usize) -> Option<[f64; 3]> {
        let p = self.target.point(id)?;
        Some([p[0], p[1], p[2] + self.warp_z(p[0], p[1])])
    }

    /// Board-frame (x, y) where the camera-frame ray `d` meets the board, or `None`.
    /// `board_from_cam` gives the ray origin `o` and rotation `r` (row-major 3x3) in the board frame.
    #[inline]
    fn intersect(&self, o: [f64; 3], r: &[[f64; 3]; 3], d: [f32; 3]) -> Option<[f64; 2]> {
        let d = [d[0] as f64, d[1] as f64, d[2] as f64];
        let e = [
            r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2],
            r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2],
            r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2],
        ];
        if !(e[2].abs() > 1e-12) {
            return None;
        }
        let mut s = -o[2] / e[2];
        if !self.warp.is_flat() {
            for _ in 0..WARP_ITERATIONS {
                let (x, y) = (o[0] + s * e[0], o[1] + s * e[1]);
                s = (self.warp_z(x, y) - o[2]) / e[2];
            }
        }
        if !(s > 0.0) {
            return None;
        }
        Some([o[0] + s * e[0], o[1] + s * e[1]])
    }

    #[inline]
    fn albedo(&self, refl: f32) -> f32 {
        self.look.ink + (self.look.paper - self.look.ink) * refl
    }

    /// Board-frame (x, y) of every pixel corner of `rays` for the pose `cam_from_board`
    /// (NaN where the ray misses the board plane).
    pub fn corner_coords(&self, rays: &RayMap, cam_from_board: &Rt) -> Vec<[f32; 2]> {
        let board_from_cam = cam_from_board.inverse();
        let m = board_from_cam.rotation();
        let r = [
            [m.x_axis.x, m.y_axis.x, m.z_axis.x],
            [m.x_axis.y, m.y_axis.y, m.z_axis.y],
            [m.x_axis.z, m.y_axis.z, m.z_axis.z],
        ];
        let o = board_from_cam.t;
        let cw = rays.width as usize + 1;
        let mut out = vec![[f32::NAN; 2]; rays.corners().len()];
        out.par_chunks_mut(cw)
            .zip(rays.corners().par_chunks(cw))
            .for_each(|(dst, src)| {
                for (q, d) in dst.iter_mut().zip(src) {
                    if let Some(xy) = self.intersect(o, &r, *d) {
                        *q = [xy[0] as f32, xy[1] as f32];
                    }
                }
            });
        out
    }

    /// Pixel-integrated radiance (× exposure and vignetting of `imaging`) of the board seen from
    /// `cam_from_board` through `rays`. `full_supersampling` integrates every pixel (reference).
    pub fn render_radiance(
        &self,
        rays: &RayMap,
        cam_from_board: &Rt,
        imaging: &Imaging,
        full_supersampling: bool,
    ) -> ImageF32 {
        let (w, h) = (rays.width, rays.height);
        let coords = self.corner_coords(rays, cam_from_board);
        let cam_z_in_board = cam_from_board.inverse().t[2];
        let facing = if crate::dance::printed_on_positive_z(&self.target) {
            cam_z_in_board > 0.0
        } else {
            cam_z_in_board < 0.0
        };
        let cw = w as usize + 1;
        // Background radiance: a smooth separable pattern in image coordinates (tables per
        // column and row: the background must be cheap, it covers most of most frames).
        let bx: Vec<f32> = (0..w)
            .map(|x| (6.0 * x as f64 / w as f64 + 0.7).sin() as f32)
            .collect();
        let by: Vec<f32> = (0..h)
            .map(|y| (4.0 * y as f64 / h as f64 - 0.3).cos() as f32)
            .collect();
        let mut img = ImageF32::new(w, h, 1);
        img.data
            .par_chunks_mut(w as usize)
            .enumerate()
            .for_each(|(y, out)| {
                let top = &coords[y * cw..(y + 1) * cw];
                let bot = &coords[(y + 1) * cw..(y + 2) * cw];
                let rtop = &rays.corners()[y * cw..(y + 1) * cw];
                for x in 0..w as usize {
                    let c = [top[x], top[x + 1], bot[x], bot[x + 1]];
                    // The background needs the pixel's ray; only pixels off the board pay for it.
                    let bg = || {
                        if rtop[x][0].is_nan() {
                            0.0
                        } else {
                            self.look.background * (1.0 + 0.25 * bx[x] * by[y])
                        }
                    };
                    let v = self.pixel_value(c, &bg, full_supersampling, facing);
                    out[x] = v * imaging.vignette(x as f64, y as f64, w, h);
                }
            });
        img
    }

    /// Mean albedo over a pixel whose corners map to board coordinates `c` (TL, TR, BL, BR).
    #[inline]
    fn pixel_value(&self, c: [[f32; 2]; 4], bg: &dyn Fn() -> f32, full: bool, facing: bool) -> f32 {
        if c.iter().any(|p| p[0].is_nan()) {
            return bg();
        }
        let (mut x0, mut x1, mut y0, mut y1) = (c[0][0], c[0][0], c[0][1], c[0][1]);
        for p in &c[1..] {
            x0 = x0.min(p[0]);
            x1 = x1.max(p[0]);
            y0 = y0.min(p[1]);
            y1 = y1.max(p[1]);
        }
        let sample = |fx: f32, fy: f32| -> f32 {
            let x = (c[0][0] * (1.0 - fx) + c[1][0] * fx) * (1.0 - fy)
                + (c[2][0] * (1.0 - fx) + c[3][0] * fx) * fy;
            let y = (c[0][1] * (1.0 - fx) + c[1][1] * fx) * (1.0 - fy)
                + (c[2][1] * (1.0 - fx) + c[3][1] * fx) * fy;
            match self.target.reflectance(x as f64, y as f64) {
                Some(r) if facing => self.albedo(r),
                Some(_) => self.look.back,
                None => bg(),
            }
        };
        let (lo, hi) = (self.extent.0, self.extent.1);
        if (x1 as f64) < lo[0] || (x0 as f64) > hi[0] || (y1 as f64) < lo[1] || (y0 as f64) > hi[1]
        {
            return bg();
        }
        let edge = crosses(&self.edges_x, x0 as f64, x1 as f64)
            || crosses(&self.edges_y, y0 as f64, y1 as f64);
        if !edge && !full {
            return sample(0.5, 0.5);
        }
        let sum: f32 = self.lattice.iter().map(|s| sample(s[0], s[1])).sum();
        sum / self.lattice.len() as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_calib::{Lens, LensModelKind};

    fn lens() -> Lens {
        Lens::new(LensModelKind::Pinhole, vec![300.0, 300.0, 79.5, 59.5]).unwrap()
    }

    /// Edge-adaptive rendering must equal integrating every pixel: any pixel where they differ
    /// is an edge the candidate lines missed. f32 summation order is the same, so equality is
    /// exact up to the one-sample vs 55-sample mean of a uniform pixel (≤ 1 ulp-ish).
    const ADAPTIVE_TOL: f32 = 1e-5;

    #[test]
    fn adaptive_equals_full_supersampling() {
        let rays = RayMap::new(&lens(), 160, 120, false);
        let targets = [
            Target::Chessboard {
                rows: 4,
                cols: 5,
                square_m: 0.03,
            },
            Target::Aprilgrid {
                tag_rows: 2,
                tag_cols: 3,
                tag_size_m: 0.04,
                spacing_ratio: 0.3,
                first_id: 0,
            },
        ];
        let pose = Rt {
            r: [0.3, -0.4, 0.2],
            t: [-0.05, -0.04, 0.55],
        };
        for t in targets {
            let r = BoardRenderer::new(
                t.clone(),
                BoardWarp {
                    kx_m: 0.002,
                    ky_m: -0.001,
                },
                BoardLook::default(),
            );
            let a = r.render_radiance(&rays, &pose, &Imaging::ideal(), false);
            let b = r.render_radiance(&rays, &pose, &Imaging::ideal(), true);
            let mut n_edge = 0;
            for (i, (x, y)) in a.data.iter().zip(&b.data).enumerate() {
                assert!(
                    (x - y).abs() <= ADAPTIVE_TOL,
                    "{t:?}: pixel {i}: adaptive={x} full={y} tol={ADAPTIVE_TOL}"
                );
                if (y - r.look.paper).abs() > 1e-3 && (y - r.look.ink).abs() > 1e-3 {
                    n_edge += 1;
                }
            }
            assert!(
                n_edge > 100,
                "{t:?}: too few edge pixels ({n_edge}): board not in view?"
            );
        }
    }
}
