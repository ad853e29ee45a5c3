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
    /// Fraction of corner cells filled by (checked) interpolation rather than unprojected.
    pub interpolated_frac: f64,
    corners: Vec<[f32; 3]>,
    centres: Option<Vec<[f64; 3]>>,
}

const NAN_RAY: [f32; 3] = [f32::NAN; 3];
/// Corners are unprojected exactly on a grid of this step; a cell whose exact centre ray agrees
/// with the bilinear interpolation of its four nodes (in the normalised plane) to within
/// [`INTERP_TOL_PX`] is filled by interpolation, any other cell exactly. Bilinear error peaks at
/// the cell centre for smooth maps, so the check bounds it; typical lenses pass everywhere and
/// cost 1/8 of a full per-corner unproject.
const CELL: usize = 4;
/// Interpolation accepted below this error, in pixels (normalised-plane error × fx): 10x below
/// the renders' 0.02 px corner-accuracy budget.
const INTERP_TOL_PX: f64 = 2e-3;
/// Cells with a node ray beyond ~78° off-axis (z below this) are computed exactly.
const MIN_INTERP_Z: f64 = 0.2;

fn to_f32(d: [f64; 3]) -> [f32; 3] {
    [d[0] as f32, d[1] as f32, d[2] as f32]
}

fn normalise_ab(a: f64, b: f64) -> [f64; 3] {
    let n = (a * a + b * b + 1.0).sqrt();
    [a / n, b / n, 1.0 / n]
}

/// Unit rays at the pixel corners `(i − 0.5, j − 0.5)`, i in 0..cw, j in 0..ch.
fn corner_rays(lens: &Lens, cw: usize, ch: usize) -> (Vec<[f32; 3]>, f64) {
    let q_of = |i: usize, j: usize| [i as f64 - 0.5, j as f64 - 0.5];
    let focal_px = lens.params.first().copied().unwrap_or(1.0).abs();
    let (ncx, ncy) = ((cw - 1).div_ceil(CELL), (ch - 1).div_ceil(CELL));
    let node = |k: usize, n: usize| (k * CELL).min(n - 1);
    let nodes: Vec<Option<[f64; 3]>> = (0..(ncx + 1) * (ncy + 1))
        .into_par_iter()
        .map(|k| lens.unproject(q_of(node(k % (ncx + 1), cw), node(k / (ncx + 1), ch))))
        .collect();
    // Per cell: interpolate (true) or compute exactly (false).
    let interp: Vec<bool> = (0..ncx * ncy)
        .into_par_iter()
        .map(|k| {
            let (cx, cy) = (k % ncx, k / ncx);
            let (i0, i1, j0, j1) = (
                node(cx, cw),
                node(cx + 1, cw),
                node(cy, ch),
                node(cy + 1, ch),
            );
            let n4 = [
                nodes[cy * (ncx + 1) + cx],
                nodes[cy * (ncx + 1) + cx + 1],
                nodes[(cy + 1) * (ncx + 1) + cx],
                nodes[(cy + 1) * (ncx + 1) + cx + 1],
            ];
            if !n4.iter().all(|n| n.is_some_and(|d| d[2] > MIN_INTERP_Z)) {
                return false;
            }
            let ab = n4.map(|n| n.map_or([0.0; 2], |d| [d[0] / d[2], d[1] / d[2]]));
            let (mi, mj) = ((i0 + i1) as f64 * 0.5, (j0 + j1) as f64 * 0.5);
            let Some(exact) = lens.unproject([mi - 0.5, mj - 0.5]) else {
                return false;
            };
            if !(exact[2] > MIN_INTERP_Z) {
                return false;
            }
            let a = 0.25 * (ab[0][0] + ab[1][0] + ab[2][0] + ab[3][0]);
            let b = 0.25 * (ab[0][1] + ab[1][1] + ab[2][1] + ab[3][1]);
            let err = (a - exact[0] / exact[2]).hypot(b - exact[1] / exact[2]) * focal_px;
            err < INTERP_TOL_PX
        })
        .collect();
    let frac = interp.iter().filter(|&&b| b).count() as f64 / interp.len().max(1) as f64;
    let mut out = vec![NAN_RAY; cw * ch];
    out.par_chunks_mut(cw).enumerate().for_each(|(j, row)| {
        let cy = (j / CELL).min(ncy - 1);
        let (j0, j1) = (node(cy, ch), node(cy + 1, ch));
        let fy = if j1 > j0 {
            (j - j0) as f64 / (j1 - j0) as f64
        } else {
            0.0
        };
        for (i, out) in row.iter_mut().enumerate() {
            let cx = (i / CELL).min(ncx - 1);
            let (i0, i1) = (node(cx, cw), node(cx + 1, cw));
            let at_node = (i == i0 || i == i1) && (j == j0 || j == j1);
            let ray = if at_node {
                let (nx, ny) = (
                    if i == i0 { cx } else { cx + 1 },
                    if j == j0 { cy } else { cy + 1 },
                );
                nodes[ny * (ncx + 1) + nx]
            } else if interp[cy * ncx + cx] {
                let fx = (i - i0) as f64 / (i1 - i0) as f64;
                let n4 = [
                    nodes[cy * (ncx + 1) + cx],
                    nodes[cy * (ncx + 1) + cx + 1],
                    nodes[(cy + 1) * (ncx + 1) + cx],
                    nodes[(cy + 1) * (ncx + 1) + cx + 1],
                ];
                let ab = n4.map(|n| n.map_or([0.0; 2], |d| [d[0] / d[2], d[1] / d[2]]));
                let w = [
                    (1.0 - fx) * (1.0 - fy),
                    fx * (1.0 - fy),
                    (1.0 - fx) * fy,
                    fx * fy,
                ];
                let a: f64 = (0..4).map(|k| w[k] * ab[k][0]).sum();
                let b: f64 = (0..4).map(|k| w[k] * ab[k][1]).sum();
                Some(normalise_ab(a, b))
            } else {
                lens.unproject(q_of(i, j))
            };
            if let Some(d) = ray {
                *out = to_f32(d);
            }
        }
    });
    (out, frac)
}

impl RayMap {
    /// Rays at every pixel corner of a `width × height` image (parallel over rows).
    /// With `with_centres`, also exact f64 rays at pixel centres (for depth ground truth).
    pub fn new(lens: &Lens, width: u32, height: u32, with_centres: bool) -> Self {
        let (corners, interpolated_frac) =
            corner_rays(lens, width as usize + 1, height as usize + 1);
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
            interpolated_frac,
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

    /// Interpolation tolerance (2e-3 px at f = 1450 px ≈ 1.4e-6 rad at the checked cell centre,
    /// where bilinear error peaks) with 1.5x margin, plus f32 storage.
    const RAY_TOL: f64 = 2.2e-6;

    #[test]
    fn interpolated_rays_equal_exact_unproject() {
        // The bench's array lens: the image centre (principal point inside the map) and its
        // top-left corner (strongest distortion); 321x241 maps keep the test fast in debug.
        for (cx, cy, min_frac) in [(160.0, 120.0, 0.9), (1024.0, 768.0, 0.0)] {
            let lens = Lens::new(
                LensModelKind::OpenCv8,
                vec![
                    1450.0, 1450.0, cx, cy, -0.12, 0.05, 2e-4, -1e-4, -0.005, 0.02, 0.004, 0.0005,
                ],
            )
            .unwrap();
            let m = RayMap::new(&lens, 321, 241, false);
            assert!(
                m.interpolated_frac >= min_frac,
                "pp ({cx},{cy}): only {} of the cells interpolated, want ≥ {min_frac}",
                m.interpolated_frac
            );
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
}
