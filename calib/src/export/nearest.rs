//! The nearest model a format can hold: when the calibrated lens model has no equivalent in
//! an export format, a model the format has (radtan / OPENCV4…8 for the perspective family,
//! equidistant KB4 for fisheye models) is fitted to the calibrated projection over the whole
//! imager, and its worst projection difference is reported; the export is skipped only when
//! that difference is above [`NEAREST_MAX_DIFF_PX`].

// Index loops mirror the normal-equation formulas (rows, parameters).
#![allow(clippy::needless_range_loop)]

use crate::lens::{Lens, LensModelKind};
use crate::solve::dense;

/// An export through a fitted nearest model is written only when its projection stays within
/// this many pixels of the calibrated one everywhere on the imager: 0.1 px is a third of the
/// 0.3 px corner noise of a typical board dance and a fifth of the 0.5 px reprojection error
/// Kalibr's maintainers accept for a whole calibration (shared/notes/calibration.md), so the
/// conversion does not change what a user of the other tool sees.
pub const NEAREST_MAX_DIFF_PX: f64 = 0.1;

/// Grid width of the fit (rows follow the aspect ratio).
const NEAREST_GRID_WIDTH: usize = 40;

/// Levenberg–Marquardt iterations of the fit (≤ 12 parameters, a smooth problem).
const NEAREST_ITERATIONS: usize = 100;

/// The candidates for `kind`, richest first (the first one a format accepts is used).
pub fn nearest_kinds(kind: LensModelKind) -> &'static [LensModelKind] {
    use LensModelKind::*;
    match kind {
        Stereographic | Kb4 | SplinedStereographic(_) => &[Kb4],
        OpenCv12 => &[OpenCv8, OpenCv5, OpenCv4],
        OpenCv8 => &[OpenCv5, OpenCv4],
        OpenCv5 => &[OpenCv4],
        Pinhole | OpenCv4 => &[],
    }
}

/// `lens` re-expressed as `target`, fitted over a grid of the `width × height` imager; with
/// the worst projection difference (px) over the grid points both models can project.
pub fn fit_nearest(
    lens: &Lens,
    target: LensModelKind,
    width: u32,
    height: u32,
) -> Option<(Lens, f64)> {
    let gw = NEAREST_GRID_WIDTH;
    let gh = ((height as f64 / width as f64 * gw as f64).round() as usize).max(2);
    let mut pairs: Vec<([f64; 3], [f64; 2])> = Vec::new();
    for j in 0..gh {
        for i in 0..gw {
            let q = [
                (width as f64 - 1.0) * i as f64 / (gw - 1) as f64,
                (height as f64 - 1.0) * j as f64 / (gh - 1) as f64,
            ];
            if let Some(v) = crate::seed::unproject_for_seed(lens, q) {
                let v = v.normalize();
                if v.is_finite() && v.z > 0.0 {
                    pairs.push((v.to_array(), q));
                }
            }
        }
    }
    if pairs.len() < 2 * target.num_params() {
        return None;
    }
    let mut params = vec![0.0; target.num_params()];
    params[..4].copy_from_slice(&lens.params[..4]);
    let mut cur = Lens::new(target, params).ok()?;
    if target == LensModelKind::Kb4 && lens.kind == LensModelKind::Stereographic {
        if let Ok(l) = lens.to_kb4_seed(1.3) {
            cur = l;
        }
    }
    let n = target.num_params();
    let cost = |l: &Lens| -> f64 {
        pairs
            .iter()
            .map(|(v, q)| match l.project(*v) {
                Some(p) => (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2),
                None => 1e6,
            })
            .sum()
    };
    let mut c = cost(&cur);
    let mut lambda = 1e-3;
    for _ in 0..NEAREST_ITERATIONS {
        let mut jtj = vec![0.0; n * n];
        let mut jtr = vec![0.0; n];
        for (v, q) in &pairs {
            let Some(pr) = cur.project_jac(*v) else {
                continue;
            };
            for row in 0..2 {
                let r = pr.q[row] - q[row];
                let jr = &pr.dq_dparams[row][..n];
                for a in 0..n {
                    jtr[a] += jr[a] * r;
                    for b in 0..n {
                        jtj[a * n + b] += jr[a] * jr[b];
                    }
                }
            }
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut m = jtj.clone();
            for a in 0..n {
                m[a * n + a] *= 1.0 + lambda;
                m[a * n + a] += 1e-12;
            }
            if dense::cholesky_in_place(&mut m, n).is_err() {
                lambda *= 10.0;
                continue;
            }
            let mut step: Vec<f64> = jtr.iter().map(|x| -x).collect();
            dense::cholesky_solve(&m, n, &mut step);
            let trial: Vec<f64> = cur.params.iter().zip(&step).map(|(p, s)| p + s).collect();
            let Ok(tl) = Lens::new(target, trial) else {
                lambda *= 10.0;
                continue;
            };
            let tc = cost(&tl);
            if tc < c {
                let done = (c - tc) <= 1e-14 * c.max(1e-300);
                cur = tl;
                c = tc;
                lambda = (lambda * 0.3).max(1e-12);
                improved = !done;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let worst = pairs
        .iter()
        .map(|(v, q)| match cur.project(*v) {
            Some(p) => ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt(),
            None => f64::INFINITY,
        })
        .fold(0.0, f64::max);
    Some((cur, worst))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opencv5_with_zero_k3_converts_exactly() {
        let l = Lens::new(
            LensModelKind::OpenCv5,
            vec![800.0, 810.0, 320.0, 240.0, -0.2, 0.05, 1e-4, -2e-4, 0.0],
        )
        .unwrap();
        let (n, worst) = fit_nearest(&l, LensModelKind::OpenCv4, 640, 480).unwrap();
        assert!(worst < 1e-6, "{worst}");
        for (a, b) in n.params.iter().zip(&l.params) {
            assert!((a - b).abs() < 1e-6 * b.abs().max(1.0), "{:?}", n.params);
        }
    }

    #[test]
    fn a_real_k3_is_reported_not_hidden() {
        let l = Lens::new(
            LensModelKind::OpenCv5,
            vec![500.0, 500.0, 320.0, 240.0, -0.3, 0.1, 0.0, 0.0, -0.08],
        )
        .unwrap();
        let (_, worst) = fit_nearest(&l, LensModelKind::OpenCv4, 640, 480).unwrap();
        // The fit absorbs most of k3 in k1, k2 but not all of it at the corners.
        assert!(worst > 1e-3 && worst.is_finite(), "{worst}");
    }

    #[test]
    fn stereographic_to_equidistant() {
        let l = Lens::new(
            LensModelKind::Stereographic,
            vec![300.0, 300.0, 640.0, 400.0],
        )
        .unwrap();
        let (n, worst) = fit_nearest(&l, LensModelKind::Kb4, 1280, 800).unwrap();
        assert_eq!(n.kind, LensModelKind::Kb4);
        // KB4's odd polynomial in θ follows 2 tan(θ/2) to well under a pixel over ±70°.
        assert!(worst < 0.5, "{worst}");
    }
}
