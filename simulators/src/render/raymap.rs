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
/// Corners unprojected exactly on a grid of this step; the rest start from a bilinear guess in
/// the normalised plane and are refined by Newton on `project` (2–3 `project_jac` calls instead
/// of a full iterative unproject, ~3x cheaper for OPENCV8).
const COARSE_STEP: usize = 8;
/// Newton stops when the reprojection is this close to the corner (px): f32 ray storage rounds
/// at ~1e-4 px anyway.
const NEWTON_TOL_PX: f64 = 1e-7;
const NEWTON_MAX_ITERS: usize = 6;
/// Coarse rays with a smaller z (beyond ~78° off-axis) skip the normalised-plane guess.
const MIN_GUESS_Z: f64 = 0.2;

/// Ray through pixel `q` by Newton on the normalised plane from the guess `(a, b)`;
/// `None` if it does not converge (the caller falls back to `Lens::unproject`).
fn refine(lens: &Lens, q: [f64; 2], mut a: f64, mut b: f64) -> Option<[f64; 3]> {
    for _ in 0..NEWTON_MAX_ITERS {
        let pr = lens.project_jac([a, b, 1.0])?;
        let (ru, rv) = (pr.q[0] - q[0], pr.q[1] - q[1]);
        if ru.hypot(rv) < NEWTON_TOL_PX {
            let n = (a * a + b * b + 1.0).sqrt();
            return Some([a / n, b / n, 1.0 / n]);
        }
        let j = pr.dq_dp;
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        if !(det.abs() > 1e-12) {
            return None;
        }
        a -= (j[1][1] * ru - j[0][1] * rv) / det;
        b -= (-j[1][0] * ru + j[0][0] * rv) / det;
    }
    None
}

/// Unit rays at the pixel corners `(i − 0.5, j − 0.5)`, i in 0..cw, j in 0..ch.
fn corner_rays(lens: &Lens, cw: usize, ch: usize) -> Vec<[f32; 3]> {
    let q_of = |i: usize, j: usize| [i as f64 - 0.5, j as f64 - 0.5];
    let (gw, gh) = (
        (cw - 1).div_ceil(COARSE_STEP) + 1,
        (ch - 1).div_ceil(COARSE_STEP) + 1,
    );
    let gi = |k: usize, n: usize| (k * COARSE_STEP).min(n - 1);
    let coarse: Vec<Option<[f64; 3]>> = (0..gw * gh)
        .into_par_iter()
        .map(|k| lens.unproject(q_of(gi(k % gw, cw), gi(k / gw, ch))))
        .collect();
    let mut out = vec![NAN_RAY; cw * ch];
    out.par_chunks_mut(cw).enumerate().for_each(|(j, row)| {
        let gj0 = (j / COARSE_STEP).min(gh - 2);
        let (j0, j1) = (gi(gj0, ch), gi(gj0 + 1, ch));
        let fy = if j1 > j0 {
            (j - j0) as f64 / (j1 - j0) as f64
        } else {
            0.0
        };
        for (i, out) in row.iter_mut().enumerate() {
            let gi0 = (i / COARSE_STEP).min(gw - 2);
            let (i0, i1) = (gi(gi0, cw), gi(gi0 + 1, cw));
            let fx = if i1 > i0 {
                (i - i0) as f64 / (i1 - i0) as f64
            } else {
                0.0
            };
            let corners = [
                coarse[gj0 * gw + gi0],
                coarse[gj0 * gw + gi0 + 1],
                coarse[(gj0 + 1) * gw + gi0],
                coarse[(gj0 + 1) * gw + gi0 + 1],
            ];
            let q = q_of(i, j);
            let exact_node = (i == i0 || i == i1) && (j == j0 || j == j1);
            let guess = if exact_node {
                None
            } else if corners
                .iter()
                .all(|c| c.is_some_and(|d| d[2] > MIN_GUESS_Z))
            {
                let ab = corners.map(|c| c.map_or([0.0; 2], |d| [d[0] / d[2], d[1] / d[2]]));
                let w = [
                    (1.0 - fx) * (1.0 - fy),
                    fx * (1.0 - fy),
                    (1.0 - fx) * fy,
                    fx * fy,
                ];
                let a: f64 = (0..4).map(|k| w[k] * ab[k][0]).sum();
                let b: f64 = (0..4).map(|k| w[k] * ab[k][1]).sum();
                refine(lens, q, a, b)
            } else {
                None
            };
            if let Some(d) = guess.or_else(|| lens.unproject(q)) {
                *out = [d[0] as f32, d[1] as f32, d[2] as f32];
            }
        }
    });
    out
}

impl RayMap {
    /// Rays at every pixel corner of a `width × height` image (parallel over rows).
    /// With `with_centres`, also exact f64 rays at pixel centres (for depth ground truth).
    pub fn new(lens: &Lens, width: u32, height: u32, with_centres: bool) -> Self {
        let corners = corner_rays(lens, width as usize + 1, height as usize + 1);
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

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_calib::LensModelKind;

    /// f32 storage of a unit vector: 6e-8 relative per component.
    const RAY_TOL: f64 = 2e-7;

    #[test]
    fn refined_rays_equal_exact_unproject() {
        let lens = Lens::new(
            LensModelKind::OpenCv8,
            vec![
                300.0, 300.0, 160.0, 120.0, -0.12, 0.05, 2e-4, -1e-4, -0.005, 0.02, 0.004, 0.0005,
            ],
        )
        .unwrap();
        let m = RayMap::new(&lens, 321, 241, false);
        for j in 0..=241 {
            for i in 0..=321 {
                let want = lens.unproject([i as f64 - 0.5, j as f64 - 0.5]).unwrap();
                let got = m.corner(i, j);
                for k in 0..3 {
                    let d = (got[k] as f64 - want[k]).abs();
                    assert!(
                        d < RAY_TOL,
                        "corner ({i},{j})[{k}]: map={} unproject={} |d|={d:e} tol={RAY_TOL:e}",
                        got[k],
                        want[k]
                    );
                }
            }
        }
    }
}
