//! The projection-difference metric of `shared/bench/calib/score.py` (mrcal's
//! `projection_diff` with `use_uncertainties=False`): a 60-wide grid over the imager,
//! unprojected at infinity through the first (true) model, rotated by the implied rotation
//! fitted over a disc of radius min(W, H)/6 at the imager centre, projected through the
//! second (solved) model; the pixel distance to the grid point is the difference.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use glam::{DMat3, DVec3};
use serde::Serialize;

use crate::lens::Lens;
use crate::problem::geometry::{rot, rotate_jac};
use crate::solve::dense;

/// mrcal's default grid width for `projection_diff`.
pub const DIFF_GRID_WIDTH: usize = 60;

/// Gauss–Newton iterations of the implied-rotation fit (starts at the Kabsch solution,
/// which is already within a hair of the optimum).
const ROTATION_FIT_ITERATIONS: usize = 20;

/// Result of comparing two lenses of one camera.
#[derive(Clone, Debug, Serialize)]
pub struct ProjectionDiff {
    pub worst_px: f64,
    pub median_px: f64,
    /// Worst over grid cells within one cell of an observed corner (score.py's mask).
    pub worst_observed_px: f64,
    /// The fitted rotation (Rodrigues) from the first model's frame to the second's.
    pub implied_r: [f64; 3],
}

fn unproject(lens: &Lens, q: [f64; 2]) -> Option<DVec3> {
    crate::seed::unproject_for_seed(lens, q).map(|v| v.normalize())
}

/// Rotation maximising Σ v1·R v0 (Horn's quaternion method via power iteration).
fn kabsch(v0: &[DVec3], v1: &[DVec3]) -> DMat3 {
    let mut m = [[0.0; 3]; 3];
    for (a, b) in v0.iter().zip(v1) {
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += a[i] * b[j];
            }
        }
    }
    let (sxx, sxy, sxz) = (m[0][0], m[0][1], m[0][2]);
    let (syx, syy, syz) = (m[1][0], m[1][1], m[1][2]);
    let (szx, szy, szz) = (m[2][0], m[2][1], m[2][2]);
    let n = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ];
    // Shift to make the largest eigenvalue dominant, then power-iterate.
    let shift: f64 = n.iter().flatten().map(|v| v.abs()).sum::<f64>();
    let mut q = [1.0, 0.0, 0.0, 0.0];
    for _ in 0..200 {
        let mut nq = [0.0; 4];
        for i in 0..4 {
            nq[i] = shift * q[i] + (0..4).map(|j| n[i][j] * q[j]).sum::<f64>();
        }
        let norm = nq.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm == 0.0 {
            break;
        }
        q = nq.map(|v| v / norm);
    }
    DMat3::from_quat(glam::DQuat::from_xyzw(q[1], q[2], q[3], q[0]).normalize())
}

/// Fits the rotation minimising mrcal's Σ (2(1 − v1·R v0))² over the given pairs.
pub fn implied_rotation(v0: &[DVec3], v1: &[DVec3]) -> [f64; 3] {
    let mut r = parallax_core::pose::matrix_to_rodrigues(kabsch(v0, v1));
    let cost = |r: [f64; 3]| {
        let m = rot(r);
        v0.iter()
            .zip(v1)
            .map(|(a, b)| (2.0 * (1.0 - b.dot(m * *a))).powi(2))
            .sum::<f64>()
    };
    let mut c = cost(r);
    let mut lambda = 1e-6;
    for _ in 0..ROTATION_FIT_ITERATIONS {
        let m = rot(r);
        let mut h = [0.0; 9];
        let mut g = [0.0; 3];
        for (a, b) in v0.iter().zip(v1) {
            let (ra, d) = rotate_jac(r, &m, *a);
            let e = 2.0 * (1.0 - b.dot(ra));
            let j = -2.0 * (d.transpose() * *b);
            for p in 0..3 {
                g[p] += j[p] * e;
                for q in 0..3 {
                    h[p * 3 + q] += j[p] * j[q];
                }
            }
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut a = h;
            for p in 0..3 {
                a[p * 3 + p] += lambda * h[p * 3 + p].max(1e-30) + 1e-300;
            }
            let mut d = [-g[0], -g[1], -g[2]];
            if dense::cholesky_in_place(&mut a, 3).is_err() {
                lambda *= 10.0;
                continue;
            }
            dense::cholesky_solve(&a, 3, &mut d);
            let cand = [r[0] + d[0], r[1] + d[1], r[2] + d[2]];
            let c2 = cost(cand);
            if c2 < c {
                r = cand;
                improved = (c - c2) > 1e-15 * c;
                c = c2;
                lambda *= 0.1;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    r
}

/// The grid of `projection_diff`: columns, rows (pixel coordinates).
pub fn diff_grid(width: u32, height: u32) -> (Vec<f64>, Vec<f64>) {
    let gw = DIFF_GRID_WIDTH;
    let gh = (height as f64 / width as f64 * gw as f64).round() as usize;
    let lin = |n: usize, hi: f64| -> Vec<f64> {
        (0..n)
            .map(|i| {
                if n > 1 {
                    hi * i as f64 / (n - 1) as f64
                } else {
                    0.0
                }
            })
            .collect()
    };
    (
        lin(gw, width as f64 - 1.0),
        lin(gh.max(1), height as f64 - 1.0),
    )
}

/// Grid cells within one cell (4-neighbourhood) of an observed corner, `[row][col]`.
pub fn observed_mask(width: u32, height: u32, corners: &[[f64; 2]]) -> Vec<Vec<bool>> {
    let (gu, gv) = diff_grid(width, height);
    let (nw, nh) = (gu.len(), gv.len());
    let du = if nw > 1 { gu[1] - gu[0] } else { 1.0 };
    let dv = if nh > 1 { gv[1] - gv[0] } else { 1.0 };
    let mut m = vec![vec![false; nw]; nh];
    for q in corners {
        let ix = ((q[0] - gu[0]) / du).round().clamp(0.0, (nw - 1) as f64) as usize;
        let iy = ((q[1] - gv[0]) / dv).round().clamp(0.0, (nh - 1) as f64) as usize;
        m[iy][ix] = true;
    }
    let mut d = m.clone();
    for y in 0..nh {
        for x in 0..nw {
            if m[y][x] {
                if y > 0 {
                    d[y - 1][x] = true;
                }
                if y + 1 < nh {
                    d[y + 1][x] = true;
                }
                if x > 0 {
                    d[y][x - 1] = true;
                }
                if x + 1 < nw {
                    d[y][x + 1] = true;
                }
            }
        }
    }
    d
}

/// Compares `solved` against `truth` for an imager of `width × height` with the observed
/// corners `corners` (for the observed-cells figure).
pub fn projection_diff(
    truth: &Lens,
    solved: &Lens,
    width: u32,
    height: u32,
    corners: &[[f64; 2]],
) -> ProjectionDiff {
    let (gu, gv) = diff_grid(width, height);
    let (w, h) = (width as f64, height as f64);
    let (fcx, fcy) = ((w - 1.0) / 2.0, (h - 1.0) / 2.0);
    let radius = w.min(h) / 6.0;
    let mut v0s = Vec::new();
    let mut fit0 = Vec::new();
    let mut fit1 = Vec::new();
    for &v in &gv {
        for &u in &gu {
            let a = unproject(truth, [u, v]);
            let b = unproject(solved, [u, v]);
            v0s.push(a);
            if let (Some(a), Some(b)) = (a, b) {
                if (u - fcx).powi(2) + (v - fcy).powi(2) < radius * radius {
                    fit0.push(a);
                    fit1.push(b);
                }
            }
        }
    }
    let r = implied_rotation(&fit0, &fit1);
    let m = rot(r);
    let mask = observed_mask(width, height, corners);
    let mut diffs = Vec::with_capacity(v0s.len());
    let mut worst_obs = 0.0f64;
    for (iy, &v) in gv.iter().enumerate() {
        for (ix, &u) in gu.iter().enumerate() {
            let d = v0s[iy * gu.len() + ix]
                .and_then(|a| solved.project((m * a).to_array()))
                .map(|q| ((q[0] - u).powi(2) + (q[1] - v).powi(2)).sqrt())
                .filter(|d| d.is_finite())
                .unwrap_or(f64::INFINITY);
            if mask[iy][ix] {
                worst_obs = worst_obs.max(d);
            }
            diffs.push(d);
        }
    }
    let worst = diffs.iter().cloned().fold(0.0, f64::max);
    let mut sorted = diffs.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    // numpy's median of an even count averages the two middle values.
    let n = sorted.len();
    let median = if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    };
    ProjectionDiff {
        worst_px: worst,
        median_px: median,
        worst_observed_px: worst_obs,
        implied_r: r,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lens::LensModelKind;

    /// Rotation recovery from exact unit vectors. mrcal's objective (2(1 − cos θ))² is
    /// quartic in the angle at an exact fit, so it pins the rotation only to ~ε^¼ ≈ 1e-4
    /// rad in the worst case; the Kabsch start does much better. 1e-6 rad ≈ 0.001 px at
    /// f = 1000.
    const ROT_TOL: f64 = 1e-6;

    #[test]
    fn recovers_a_pure_rotation_and_scores_zero() {
        let lens = Lens::new(LensModelKind::Pinhole, vec![1000.0, 1000.0, 639.5, 479.5]).unwrap();
        let d = projection_diff(&lens, &lens, 1280, 960, &[[640.0, 480.0]]);
        assert!(d.worst_px < 1e-9, "{d:?}");
        let r_true = [0.01, -0.02, 0.005];
        let m = rot(r_true);
        let v0: Vec<DVec3> = (0..50)
            .map(|i| {
                DVec3::new(
                    (i as f64 * 0.37).sin() * 0.3,
                    (i as f64 * 0.71).cos() * 0.3,
                    1.0,
                )
                .normalize()
            })
            .collect();
        let v1: Vec<DVec3> = v0.iter().map(|v| m * *v).collect();
        let r = implied_rotation(&v0, &v1);
        for k in 0..3 {
            assert!(
                (r[k] - r_true[k]).abs() < ROT_TOL,
                "got {r:?} want {r_true:?} tol {ROT_TOL:e}"
            );
        }
        // A principal-point shift shows up away from the fitted centre disc only partly:
        // the difference must be positive but bounded by the shift.
        let shifted =
            Lens::new(LensModelKind::Pinhole, vec![1000.0, 1000.0, 641.5, 479.5]).unwrap();
        let d = projection_diff(&lens, &shifted, 1280, 960, &[[640.0, 480.0]]);
        assert!(d.worst_px > 0.0 && d.worst_px < 2.0, "{d:?}");
    }
}
