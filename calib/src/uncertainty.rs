//! Projection uncertainty from the solution covariance, like `mrcal.projection_uncertainty`
//! (worst-direction σ, at infinity).
//!
//! Covariance: `σ² (JᵀJ)⁻¹` with σ² the residual noise variance. The camera block of the
//! inverse is `S⁻¹`, the inverse of the Schur complement the solver already forms; the board
//! poses enter through the same elimination. A direction `v` of camera c is mapped the way
//! mrcal does it: to the rig, through every board frame and back with the *perturbed* board
//! poses averaged (a perturbation of the intrinsics that all boards absorb by rotating is not
//! an uncertainty of where a world point lands), then through the perturbed extrinsics and
//! intrinsics. `Σ_q = A S⁻¹ Aᵀ + Σ_f J_f V_f⁻¹ J_fᵀ`, `A = J_c − Σ_f J_f V_f⁻¹ W_fᵀ`.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use glam::{DMat3, DVec3};
use serde::Serialize;

use crate::calibration::fit::Fit;
use crate::problem::geometry::{rot, rotate_jac, rotate_jac_factor};
use crate::problem::{self, Config, Layout};
use crate::solve::{self, dense};

/// Above this camera-block size the board-pose terms are left out (they make `A` dense: the
/// cost per query grows as n²); the σ is then the marginal of the camera parameters alone,
/// which is larger (conservative) by the part the boards would absorb.
pub const FULL_PROPAGATION_MAX_N: usize = 400;

/// Grid width for the uncertainty and coverage maps (mrcal's tools use 16 for uncertainty).
pub const UNCERTAINTY_GRID_WIDTH: usize = 16;

/// The solution covariance in Schur form.
pub struct Covariance {
    pub sigma2: f64,
    pub layout: Layout,
    pub cfg: Config,
    /// `(JᵀJ)⁻¹` camera block (n × n), zero for locked parameters.
    pub s_inv: Vec<f64>,
    pub vinv: Vec<[f64; 36]>,
    pub w: Vec<Vec<f64>>,
    pub local: Vec<Vec<usize>>,
    pub frames_obs: Vec<Vec<usize>>,
    /// The board-pose terms of [`projection_sigma`], formed once (`None` when they are left
    /// out: see [`FULL_PROPAGATION_MAX_N`]).
    pub frame_propagation: Option<FramePropagation>,
}

/// The averaged-board-pose propagation of [`projection_sigma`] reduced to what does not
/// depend on the direction. For a point `p_ref` in the rig frame, frame `f`'s rotation
/// columns of `J_f` are `J_l,fᵀ g` with `g = p_ref × ∂q/∂p_ref / n_f`, because
/// `d(R_f x)/dr_f = −[R_f x]× J_l,f` with `R_f x = p_ref` for every frame
/// ([`rotate_jac_factor`]). So `Σ_f J_f V_f⁻¹ J_fᵀ = gᵀ F g` and
/// `Σ_f Σ_{o∈f} W_o V_f⁻¹ J_fᵀ = K g` with the sums below: per direction 3·n work instead of a
/// pass over every observation.
pub struct FramePropagation {
    /// `F = Σ_f J_l,f (V_f⁻¹)_rr J_l,fᵀ` (3 × 3; `_rr` the rotation block).
    pub f: DMat3,
    /// `K = Σ_f Σ_{o∈f} W_o (V_f⁻¹)_{·r} J_l,fᵀ`, scattered into the camera block (n rows × 3).
    pub k: Vec<[f64; 3]>,
    /// `S⁻¹ K` (n rows × 3) and `Kᵀ S⁻¹ K`: with `A = A_c − K g` (`A_c` the direction's own
    /// camera's few columns), `A S⁻¹ Aᵀ = A_c S⁻¹ A_cᵀ − A_c (S⁻¹K) g − (…)ᵀ + gᵀ (KᵀS⁻¹K) g`,
    /// so a query costs its own columns squared instead of n² (the projection check asks
    /// hundreds of directions per camera of every rung).
    pub s_inv_k: Vec<[f64; 3]>,
    pub k_s_inv_k: DMat3,
}

impl FramePropagation {
    fn new(
        state: &crate::problem::State,
        vinv: &[[f64; 36]],
        w: &[Vec<f64>],
        local: &[Vec<usize>],
        frames_obs: &[Vec<usize>],
        n: usize,
    ) -> FramePropagation {
        let mut f_sum = DMat3::ZERO;
        let mut k = vec![[0.0; 3]; n];
        for (f, rt) in state.rt_rig_from_board.iter().enumerate() {
            let jl = rotate_jac_factor(rt.r, &rot(rt.r));
            let vi = &vinv[f];
            // B = (V_f⁻¹)_{·r} J_lᵀ (6 × 3).
            let mut b = [[0.0; 3]; 6];
            for (i, bi) in b.iter_mut().enumerate() {
                let vr = DVec3::new(vi[i * 6], vi[i * 6 + 1], vi[i * 6 + 2]);
                // Row i of (V⁻¹)_{·r} times J_lᵀ: (J_l · vr)ᵀ.
                *bi = (jl * vr).to_array();
            }
            let vrr = DMat3::from_cols(
                DVec3::new(vi[0], vi[6], vi[12]),
                DVec3::new(vi[1], vi[7], vi[13]),
                DVec3::new(vi[2], vi[8], vi[14]),
            );
            f_sum += jl * vrr * jl.transpose();
            for &o in &frames_obs[f] {
                let idx = &local[o];
                let wo = &w[o];
                for (aa, &gi) in idx.iter().enumerate() {
                    for c in 0..3 {
                        let mut s = 0.0;
                        for m in 0..6 {
                            s += wo[aa * 6 + m] * b[m][c];
                        }
                        k[gi][c] += s;
                    }
                }
            }
        }
        FramePropagation {
            f: f_sum,
            k,
            s_inv_k: Vec::new(),
            k_s_inv_k: DMat3::ZERO,
        }
    }

    /// Fills [`FramePropagation::s_inv_k`] and [`FramePropagation::k_s_inv_k`].
    fn with_s_inv(mut self, s_inv: &[f64], n: usize) -> FramePropagation {
        let nz: Vec<usize> = (0..n).filter(|&j| self.k[j] != [0.0; 3]).collect();
        let mut sk = vec![[0.0; 3]; n];
        for (i, ski) in sk.iter_mut().enumerate() {
            for &j in &nz {
                let v = s_inv[i * n + j];
                for c in 0..3 {
                    ski[c] += v * self.k[j][c];
                }
            }
        }
        let mut ksk = [[0.0; 3]; 3];
        for &i in &nz {
            for c1 in 0..3 {
                for c2 in 0..3 {
                    ksk[c2][c1] += self.k[i][c1] * sk[i][c2];
                }
            }
        }
        // Column-major: ksk[c2] is column c2.
        self.k_s_inv_k = DMat3::from_cols_array_2d(&ksk);
        self.s_inv_k = sk;
        self
    }
}

/// Builds the covariance at a fit's solution; `None` if `JᵀJ` is singular there.
pub fn covariance(fit: &Fit) -> Option<Covariance> {
    let mut cfg = fit.cfg.clone();
    cfg.huber_px = None;
    let normal = problem::linearize(&fit.state, &cfg, &fit.meas);
    let fo = solve::frames_obs(&fit.meas, fit.state.rt_rig_from_board.len());
    let red = solve::reduce(&normal, &cfg, &fo, 0.0)?;
    let n = normal.layout.n;
    let mut s = red.s;
    for i in 0..n {
        if !normal.layout.free[i] {
            for j in 0..n {
                s[i * n + j] = 0.0;
                s[j * n + i] = 0.0;
            }
            s[i * n + i] = 1.0;
        }
    }
    dense::cholesky_in_place(&mut s, n).ok()?;
    let mut s_inv = dense::cholesky_inverse(&s, n);
    for i in 0..n {
        if !normal.layout.free[i] {
            s_inv[i * n + i] = 0.0;
        }
    }
    let frame_propagation = (cfg.optimize_frames
        && n <= FULL_PROPAGATION_MAX_N
        && !fit.state.rt_rig_from_board.is_empty())
    .then(|| {
        FramePropagation::new(&fit.state, &red.vinv, &normal.w, &normal.local, &fo, n)
            .with_s_inv(&s_inv, n)
    });
    Some(Covariance {
        frame_propagation,
        sigma2: fit.sigma2(),
        layout: normal.layout,
        cfg,
        s_inv,
        vinv: red.vinv,
        w: normal.w,
        local: normal.local,
        frames_obs: fo,
    })
}

/// Worst-direction σ (px) of projecting direction `v_in_cam` (unit) of camera `c`.
pub fn projection_sigma(fit: &Fit, cov: &Covariance, c: usize, v_in_cam: DVec3) -> f64 {
    let st = &fit.state;
    let g = cov.cfg.intrinsics_group[c];
    let lens = &st.lenses[g];
    let Some((pr, cols)) = lens.project_jac_sparse(v_in_cam.to_array()) else {
        return f64::NAN;
    };
    let n = cov.layout.n;
    let rc = rot(st.rt_cam_from_rig[c].r);
    let p_ref = rc.transpose() * v_in_cam;
    // The direction's own columns of A (intrinsics, extrinsic rotation: translation has no
    // effect at infinity), sparse.
    let mut a: Vec<(usize, [f64; 2])> = cols
        .into_iter()
        .map(|(i, d)| (cov.layout.group_offset[g] + i, d))
        .collect();
    if let Some(o) = cov.layout.ext_offset[c] {
        let (_, d) = rotate_jac(st.rt_cam_from_rig[c].r, &rc, p_ref);
        let dr = [0, 1].map(|row| d.transpose() * DVec3::from(pr.dq_dp[row]));
        a.extend((0..3).map(|k| (o + k, [dr[0][k], dr[1][k]])));
    }
    a.retain(|(_, d)| *d != [0.0, 0.0]);
    // [xx, xy, yy] of A S⁻¹ Aᵀ + Σ_f J_f V_f⁻¹ J_fᵀ.
    let mut sum = [0.0; 3];
    for &(i, ai) in &a {
        let mut t = [0.0; 2];
        for &(j, aj) in &a {
            let v = cov.s_inv[i * n + j];
            t[0] += v * aj[0];
            t[1] += v * aj[1];
        }
        sum[0] += ai[0] * t[0];
        sum[1] += ai[0] * t[1];
        sum[2] += ai[1] * t[1];
    }
    let nf = st.rt_rig_from_board.len();
    if let Some(fp) = &cov.frame_propagation {
        // J_f's rotation columns for this direction: J_l,fᵀ g_row with g_row = p_ref × ∂q/∂p_ref
        // / n_f the same for every frame (see [`FramePropagation`]); translation has no
        // effect at infinity. A = A_c − K g.
        let inv_n = 1.0 / nf as f64;
        let g: [DVec3; 2] = [0, 1].map(|row| {
            let dq_dref = rc.transpose() * DVec3::from(pr.dq_dp[row]);
            p_ref.cross(dq_dref) * inv_n
        });
        // A_c S⁻¹ K g, per (row of A_c, row of g).
        let mut cross = [[0.0; 2]; 2];
        for &(i, ai) in &a {
            let sk = DVec3::from(fp.s_inv_k[i]);
            let (s0, s1) = (sk.dot(g[0]), sk.dot(g[1]));
            cross[0][0] += ai[0] * s0;
            cross[0][1] += ai[0] * s1;
            cross[1][0] += ai[1] * s0;
            cross[1][1] += ai[1] * s1;
        }
        for (r1, r2, slot) in [(0, 0, 0), (0, 1, 1), (1, 1, 2)] {
            // Σ_f J_f V_f⁻¹ J_fᵀ = gᵀ F g, and the K terms of A S⁻¹ Aᵀ.
            sum[slot] += g[r1].dot(fp.f * g[r2]) + g[r1].dot(fp.k_s_inv_k * g[r2])
                - cross[r1][r2]
                - cross[r2][r1];
        }
    }
    let [sxx, sxy, syy] = sum;
    let (sxx, sxy, syy) = (sxx * cov.sigma2, sxy * cov.sigma2, syy * cov.sigma2);
    let half = 0.5 * (sxx + syy);
    let disc = (0.25 * (sxx - syy).powi(2) + sxy * sxy).sqrt();
    (half + disc).max(0.0).sqrt()
}

/// Per-camera uncertainty and coverage maps on a grid.
#[derive(Clone, Debug, Serialize)]
pub struct UncertaintyMap {
    pub grid_width: usize,
    pub grid_height: usize,
    /// Pixel coordinates of the grid columns / rows (`linspace(0, W−1)`, like mrcal).
    pub grid_u: Vec<f64>,
    pub grid_v: Vec<f64>,
    /// Worst-direction σ at infinity (px), `[row][col]`; `null` where unprojection fails.
    pub sigma_px: Vec<Vec<Option<f64>>>,
    /// Observed (inlier) corners nearest to each grid point, `[row][col]`.
    pub coverage: Vec<Vec<u32>>,
    pub sigma_center_px: f64,
    pub sigma_worst_px: f64,
    /// Worst σ over cells with observed corners.
    pub sigma_worst_observed_px: f64,
    /// Median σ over cells without corners (NaN when every cell is covered).
    pub sigma_median_unobserved_px: f64,
}

fn finite_max(it: impl Iterator<Item = f64>) -> f64 {
    it.filter(|v| v.is_finite())
        .fold(f64::NAN, |a, b| if a.is_nan() || b > a { b } else { a })
}

/// Computes the map for camera `c`.
pub fn uncertainty_map(
    fit: &Fit,
    cov: &Covariance,
    c: usize,
    width: u32,
    height: u32,
) -> UncertaintyMap {
    let gw = UNCERTAINTY_GRID_WIDTH;
    let gh = ((height as f64 / width as f64 * gw as f64).round() as usize).max(2);
    let lin = |n: usize, hi: f64| -> Vec<f64> {
        (0..n).map(|i| hi * i as f64 / (n - 1) as f64).collect()
    };
    let gu = lin(gw, width as f64 - 1.0);
    let gv = lin(gh, height as f64 - 1.0);
    let lens = &fit.state.lenses[cov.cfg.intrinsics_group[c]];
    let sigma_at = |q: [f64; 2]| -> Option<f64> {
        let v = crate::seed::unproject_for_seed(lens, q)?;
        let s = projection_sigma(fit, cov, c, v.normalize());
        s.is_finite().then_some(s)
    };
    let sigma: Vec<Vec<Option<f64>>> = gv
        .iter()
        .map(|&v| gu.iter().map(|&u| sigma_at([u, v])).collect())
        .collect();
    let mut coverage = vec![vec![0u32; gw]; gh];
    let (du, dv) = (gu[1] - gu[0], gv[1] - gv[0]);
    for o in fit.meas.obs.iter().filter(|o| o.camera == c) {
        for (k, &(_, q)) in o.points.iter().enumerate() {
            if !o.inlier[k] {
                continue;
            }
            let i = ((q[0] / du).round().max(0.0) as usize).min(gw - 1);
            let j = ((q[1] / dv).round().max(0.0) as usize).min(gh - 1);
            coverage[j][i] += 1;
        }
    }
    let center =
        sigma_at([(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0]).unwrap_or(f64::NAN);
    let all = sigma.iter().flatten().map(|s| s.unwrap_or(f64::NAN));
    let worst = finite_max(all);
    let worst_obs = finite_max(
        sigma
            .iter()
            .flatten()
            .zip(coverage.iter().flatten())
            .filter(|(_, &n)| n > 0)
            .map(|(s, _)| s.unwrap_or(f64::NAN)),
    );
    let mut unobs: Vec<f64> = sigma
        .iter()
        .flatten()
        .zip(coverage.iter().flatten())
        .filter(|(_, &n)| n == 0)
        .filter_map(|(s, _)| *s)
        .collect();
    unobs.sort_by(|a, b| a.total_cmp(b));
    let med_unobs = if unobs.is_empty() {
        f64::NAN
    } else {
        unobs[unobs.len() / 2]
    };
    UncertaintyMap {
        grid_width: gw,
        grid_height: gh,
        grid_u: gu,
        grid_v: gv,
        sigma_px: sigma,
        coverage,
        sigma_center_px: center,
        sigma_worst_px: worst,
        sigma_worst_observed_px: worst_obs,
        sigma_median_unobserved_px: med_unobs,
    }
}

/// Relative σ of each intrinsics group's fx (σ_fx / fx).
pub fn focal_rel_sigma(fit: &Fit, cov: &Covariance) -> Vec<f64> {
    let n = cov.layout.n;
    fit.state
        .lenses
        .iter()
        .enumerate()
        .map(|(g, l)| {
            let i = cov.layout.group_offset[g];
            (cov.s_inv[i * n + i] * cov.sigma2).sqrt() / l.params[0].abs()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::{calibrate, CalibrateOptions, WarpMode};
    use crate::dataset::synth::{generate, SynthOptions};
    use crate::lens::{Lens, LensModelKind};

    /// [`projection_sigma`] expands `A S⁻¹ Aᵀ` around the direction's own columns: it must
    /// equal the dense form `A = A_c − K g` over the whole camera block (the form it
    /// replaced). Both are f64 sums of the same products in another order; the averaged board
    /// poses cancel part of the intrinsics' σ, so allow rounding of the larger terms.
    #[test]
    fn projection_sigma_matches_the_dense_form() {
        const SIGMA_REL_TOL: f64 = 1e-9;
        let (ds, _) = generate(&SynthOptions {
            cameras: 2,
            grid_cols: 2,
            frames: 12,
            lens: Lens::new(
                LensModelKind::OpenCv4,
                vec![1000.0, 1000.0, 639.5, 479.5, -0.05, 0.01, 0.0, 0.0],
            )
            .unwrap(),
            seed: 7,
            ..Default::default()
        });
        let opts = CalibrateOptions {
            lens_model: Some(LensModelKind::OpenCv4),
            warp: WarpMode::Off,
            uncertainty: false,
            ..Default::default()
        };
        let fit = calibrate(&ds, &opts).unwrap().fit;
        let cov = covariance(&fit).unwrap();
        let fp = cov.frame_propagation.as_ref().unwrap();
        let n = cov.layout.n;
        let st = &fit.state;
        let nf = st.rt_rig_from_board.len() as f64;
        for c in 0..2 {
            let lens = &st.lenses[cov.cfg.intrinsics_group[c]];
            for q in [
                [639.5, 479.5],
                [50.0, 40.0],
                [1200.0, 900.0],
                [900.0, 100.0],
            ] {
                let v = crate::seed::unproject_for_seed(lens, q)
                    .unwrap()
                    .normalize();
                let got = projection_sigma(&fit, &cov, c, v);
                // The dense form.
                let (pr, cols) = lens.project_jac_sparse(v.to_array()).unwrap();
                let g0 = cov.layout.group_offset[cov.cfg.intrinsics_group[c]];
                let mut a = vec![[0.0; 2]; n];
                for (i, d) in cols {
                    a[g0 + i] = d;
                }
                let rc = rot(st.rt_cam_from_rig[c].r);
                let p_ref = rc.transpose() * v;
                if let Some(o) = cov.layout.ext_offset[c] {
                    let (_, d) = rotate_jac(st.rt_cam_from_rig[c].r, &rc, p_ref);
                    for row in 0..2 {
                        let dr = d.transpose() * DVec3::from(pr.dq_dp[row]);
                        for k in 0..3 {
                            a[o + k][row] = dr[k];
                        }
                    }
                }
                let g: [DVec3; 2] =
                    [0, 1].map(|row| p_ref.cross(rc.transpose() * DVec3::from(pr.dq_dp[row])) / nf);
                for (i, k) in fp.k.iter().enumerate() {
                    let kv = DVec3::from(*k);
                    a[i][0] -= kv.dot(g[0]);
                    a[i][1] -= kv.dot(g[1]);
                }
                let mut s = [
                    g[0].dot(fp.f * g[0]),
                    g[0].dot(fp.f * g[1]),
                    g[1].dot(fp.f * g[1]),
                ];
                for i in 0..n {
                    for j in 0..n {
                        let m = cov.s_inv[i * n + j];
                        s[0] += a[i][0] * m * a[j][0];
                        s[1] += a[i][0] * m * a[j][1];
                        s[2] += a[i][1] * m * a[j][1];
                    }
                }
                let s = s.map(|x| x * cov.sigma2);
                let half = 0.5 * (s[0] + s[2]);
                let want = (half + (0.25 * (s[0] - s[2]).powi(2) + s[1] * s[1]).sqrt())
                    .max(0.0)
                    .sqrt();
                let tol = SIGMA_REL_TOL * want;
                assert!(
                    (got - want).abs() <= tol,
                    "camera {c} pixel {q:?}: ours={got} dense={want} tol={tol:e}"
                );
            }
        }
    }
}
