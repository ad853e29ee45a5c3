//! Lens-model selection by cross-validation over board views.
//!
//! k-fold over frames: refit each candidate on the other folds (warm-started from its
//! full-data fit), then solve each held-out frame's board pose with the cameras fixed and
//! measure its reprojection error. RMS does not reveal a wrong model (README: OPENCV4 on a
//! strong barrel lens fits to 0.302 px vs 0.295 px yet is 6 px off where there is data);
//! held-out views do, because a wrong model cannot place a *new* board consistently.
//!
//! The choice ([`decide`]) is made by projection, not by mean residual: a mean held-out
//! error is dominated by the image centre and cannot see what a simpler model gets wrong near
//! the edges (issue 11: OPENCV4 for an OPENCV8 lens, held-out 0.2986 vs 0.2984 px, worst
//! observed projection error 1.44 vs 0.76 px). Per lens family, rungs the data does not
//! support (singular or ill-conditioned normal matrix, or a weakly observed group that moves
//! the core intrinsics) are set aside with their numbers; of the rest, the simplest one that
//! is neither significantly worse (likelihood-ratio χ² with the extra parameters as degrees of
//! freedom) nor further than [`PROJECTION_K`] σ from any richer rung's projection over the
//! observed region is chosen. The cross-validation and the extrapolation test (refit without
//! the 20 % of frames reaching furthest out, score those) are recorded as evidence.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use std::time::Instant;

use serde::Serialize;

use crate::calibration::fit::Fit;
use crate::calibration::projection_diff::implied_rotation;
use crate::lens::LensModelKind;
use crate::problem::{Measurements, ObsData, State};
use crate::seed::{self, PoseView};
use crate::solve::{self, LmOptions};
use crate::uncertainty::{self, Covariance};

/// Held-out MSE differences below this fraction of the best MSE are "the same" (0.5 %: a
/// 0.3 px noise floor moves by 0.00075 px, far below anything that matters for a model).
pub const CV_REL_MARGIN: f64 = 0.005;

/// Paired standard errors a simpler model may be behind the best.
pub const CV_SE_FACTOR: f64 = 1.0;

/// A candidate that had to reject more corners than the least-rejecting one by more than
/// this many (or [`OUTLIER_EXCESS_FRAC`] of the corners) does not fit the data: it is not
/// "within noise" whatever its held-out error.
pub const OUTLIER_EXCESS_ABS: usize = 5;
pub const OUTLIER_EXCESS_FRAC: f64 = 0.002;

/// Iterations for a fold's warm-started refit (it starts at the full-data optimum).
const FOLD_MAX_ITERATIONS: usize = 30;

/// A held-out corner's squared error is capped at this residual (px): a corner further off
/// is an unambiguous miss, and one miss (or a point outside the trained model's valid
/// region) must not outweigh a frame of good corners.
pub const HELDOUT_CAP_PX: f64 = 10.0;

/// Σ min(|r|², cap²) over the views' points at `pose` (failed projections count as cap²).
fn heldout_sse(
    board: &crate::dataset::Board,
    warp: [f64; 2],
    views: &[PoseView],
    pose: &parallax_core::Rt,
) -> f64 {
    let cap2 = HELDOUT_CAP_PX * HELDOUT_CAP_PX;
    let mut s = 0.0;
    for v in views {
        let cb = v.cam_from_rig.compose(pose);
        for &(j, q) in &v.points {
            let p = cb.transform(glam::DVec3::from(board.point(j, warp)));
            s += match v.lens.project(p.to_array()) {
                Some(u) => ((u[0] - q[0]).powi(2) + (u[1] - q[1]).powi(2)).min(cap2),
                None => cap2,
            };
        }
    }
    s
}

/// One candidate's cross-validation result.
#[derive(Clone, Debug, Serialize)]
pub struct CvResult {
    pub lensmodel: &'static str,
    pub n_params: usize,
    /// RMS per coordinate of held-out corners (px).
    pub heldout_rms_px: f64,
    /// Per held-out frame: mean squared residual per coordinate (px²).
    #[serde(skip)]
    pub per_frame_mse: Vec<f64>,
    /// Full-data inlier RMS (px).
    pub train_rms_px: f64,
    pub n_outliers: usize,
    pub fit_seconds: f64,
    pub cv_seconds: f64,
    /// Paired difference to the best candidate's held-out MSE (px²) and its standard error.
    pub delta_mse_vs_best: f64,
    pub delta_mse_se: f64,
    /// Extrapolation test (see [`extrapolation_validate`]): RMS per coordinate (px) of the
    /// peripheral frames held out, per frame MSE, paired difference to the best candidate
    /// and its standard error, and whether it is within noise. `None` when not run.
    pub extrapolation_rms_px: Option<f64>,
    #[serde(skip)]
    pub extrapolation_per_frame_mse: Vec<f64>,
    pub extrapolation_delta_mse_vs_best: Option<f64>,
    pub extrapolation_delta_mse_se: Option<f64>,
    pub extrapolation_within_noise: Option<bool>,
    /// Within noise of the best in cross-validation.
    pub within_noise: bool,
    /// The rung was screened out before its full fit (see
    /// [`crate::calibration::calibrate`]): fitted on the common corners only, not
    /// cross-validated; the test that screened it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub screened: Option<SignificanceTest>,
    /// Projection checks against every richer supported rung of the family (see
    /// [`decide`]); empty for the richest and for unsupported rungs.
    pub projection: Vec<ProjectionCheck>,
    /// All of them passed (`None`: not checked).
    pub projection_consistent: Option<bool>,
    /// Support, significance and family evidence of [`decide`] (`None` until decided).
    pub decision: Option<Decision>,
    pub chosen: bool,
}

/// Restricts measurements and state to the frames with `keep(f)`; frames renumbered.
pub fn subset(
    meas: &Measurements,
    state: &State,
    keep: &dyn Fn(usize) -> bool,
) -> (Measurements, State) {
    let nf = state.rt_rig_from_board.len();
    let kept: Vec<usize> = (0..nf).filter(|&f| keep(f)).collect();
    let mut new_of = vec![usize::MAX; nf];
    for (n, &f) in kept.iter().enumerate() {
        new_of[f] = n;
    }
    let obs = meas
        .obs
        .iter()
        .filter(|o| new_of[o.frame] != usize::MAX)
        .map(|o| ObsData {
            frame: new_of[o.frame],
            ..o.clone()
        })
        .collect();
    let mut s = state.clone();
    s.rt_rig_from_board = kept.iter().map(|&f| state.rt_rig_from_board[f]).collect();
    (
        Measurements {
            board: meas.board,
            obs,
        },
        s,
    )
}

/// Cross-validates one fit. `score_mask[obs][k]` selects the corners that are scored
/// (the same for every candidate, so no model gains by rejecting more).
pub fn cross_validate(
    fit: &Fit,
    score_mask: &[Vec<bool>],
    folds: usize,
    lm: &LmOptions,
) -> (f64, Vec<f64>, f64) {
    let t0 = Instant::now();
    let nf = fit.state.rt_rig_from_board.len();
    let folds = folds.clamp(2, nf.max(2));
    let mut acc = HoldoutAcc::new(nf);
    for k in 0..folds {
        let held = |f: usize| f % folds == k;
        holdout(fit, score_mask, lm, &held, &mut acc);
    }
    (acc.rms(), acc.per_frame, t0.elapsed().as_secs_f64())
}

/// Fraction of the frames, those reaching furthest toward the image corners, held out by the
/// extrapolation test: 20 % of a 40–50-view dance is 8–10 boards, enough for a paired
/// standard error, while the 80 % left still cover the centre and mid-field.
pub const EXTRAPOLATION_HOLDOUT_FRAC: f64 = 0.2;

/// The extrapolation test needs at least this many frames (ext_3frames has 3: holding one
/// out leaves too little to fit any distortion).
pub const EXTRAPOLATION_MIN_FRAMES: usize = 10;

/// Frames ordered by how far toward the image corners their corners reach: per frame the
/// largest `|q − centre| / half-diagonal` over its views' scored corners. `sizes` are the
/// cameras' imager sizes.
pub fn periphery_frames(fit: &Fit, score_mask: &[Vec<bool>], sizes: &[(u32, u32)]) -> Vec<usize> {
    let nf = fit.state.rt_rig_from_board.len();
    let mut reach = vec![0.0f64; nf];
    for (i, o) in fit.meas.obs.iter().enumerate() {
        let Some(&(w, h)) = sizes.get(o.camera) else {
            continue;
        };
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        let half_diag = (cx * cx + cy * cy).sqrt().max(1.0);
        for (k, &(_, q)) in o.points.iter().enumerate() {
            if score_mask[i][k] {
                let r = ((q[0] - cx).powi(2) + (q[1] - cy).powi(2)).sqrt() / half_diag;
                reach[o.frame] = reach[o.frame].max(r);
            }
        }
    }
    let mut order: Vec<usize> = (0..nf).collect();
    order.sort_by(|&a, &b| reach[b].total_cmp(&reach[a]));
    order
}

/// Extrapolation test of one fit: refit without the peripheral frames (`held`, from
/// [`periphery_frames`]), then score those frames. A model of the wrong family can match
/// the corners it was fitted to and still bend away beyond them (README: RMS does not reveal
/// a wrong model); random folds rarely ask it to extrapolate, this does.
pub fn extrapolation_validate(
    fit: &Fit,
    score_mask: &[Vec<bool>],
    held_frames: &[usize],
    lm: &LmOptions,
) -> (f64, Vec<f64>, f64) {
    let t0 = Instant::now();
    let nf = fit.state.rt_rig_from_board.len();
    let mut is_held = vec![false; nf];
    for &f in held_frames {
        if f < nf {
            is_held[f] = true;
        }
    }
    let mut acc = HoldoutAcc::new(nf);
    holdout(fit, score_mask, lm, &|f| is_held[f], &mut acc);
    (acc.rms(), acc.per_frame, t0.elapsed().as_secs_f64())
}

/// Held-out squared errors accumulated over folds.
struct HoldoutAcc {
    per_frame: Vec<f64>,
    sse: f64,
    cnt: usize,
}

impl HoldoutAcc {
    fn new(nf: usize) -> Self {
        HoldoutAcc {
            per_frame: vec![f64::NAN; nf],
            sse: 0.0,
            cnt: 0,
        }
    }

    fn rms(&self) -> f64 {
        (self.sse / self.cnt.max(1) as f64).sqrt()
    }
}

/// Refits `fit` without the frames `held(f)` (warm-started from the full-data optimum), then
/// solves each held-out frame's board pose with the cameras fixed and scores its corners.
fn holdout(
    fit: &Fit,
    score_mask: &[Vec<bool>],
    lm: &LmOptions,
    held: &dyn Fn(usize) -> bool,
    acc: &mut HoldoutAcc,
) {
    let nf = fit.state.rt_rig_from_board.len();
    if !(0..nf).any(held) || (0..nf).all(held) {
        return;
    }
    let mut lm = LmOptions {
        max_iterations: FOLD_MAX_ITERATIONS.min(lm.max_iterations),
        ..lm.clone()
    };
    // The refit starts at the full-data optimum of a nearly equal problem: start at the
    // damping the fit ended with, as the fit's own warm stages do.
    if let Some(l) = fit.stages.last().map(|s| s.solve.final_lambda) {
        if l.is_finite() && l > 0.0 {
            lm.initial_lambda = l.min(lm.initial_lambda);
        }
    }
    let (m_train, s_train) = subset(&fit.meas, &fit.state, &|f| !held(f));
    let (trained, _) = solve::solve(&s_train, &fit.cfg, &m_train, &lm);
    for f in (0..nf).filter(|&f| held(f)) {
        let obs: Vec<(usize, &ObsData)> = fit
            .meas
            .obs
            .iter()
            .enumerate()
            .filter(|(_, o)| o.frame == f)
            .collect();
        let views: Vec<PoseView> = obs
            .iter()
            .map(|(i, o)| PoseView {
                lens: &trained.lenses[fit.cfg.intrinsics_group[o.camera]],
                cam_from_rig: trained.rt_cam_from_rig[o.camera],
                points: o
                    .points
                    .iter()
                    .zip(&score_mask[*i])
                    .filter(|(_, &m)| m)
                    .map(|(p, _)| *p)
                    .collect(),
            })
            .collect();
        let n: usize = views.iter().map(|v| v.points.len()).sum();
        if n == 0 {
            continue;
        }
        let (pose, _) = seed::refine_board_pose(
            &fit.meas.board,
            trained.warp,
            &views,
            fit.state.rt_rig_from_board[f],
        );
        let s = heldout_sse(&fit.meas.board, trained.warp, &views, &pose);
        acc.per_frame[f] = s / (2 * n) as f64;
        acc.sse += s;
        acc.cnt += 2 * n;
    }
}

/// Paired comparison of per-frame held-out MSEs against the best: (mean difference, its
/// standard error) over the frames both scored.
pub fn paired(a: &[f64], best: &[f64]) -> (f64, f64) {
    let d: Vec<f64> = a
        .iter()
        .zip(best)
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .map(|(a, b)| a - b)
        .collect();
    let n = d.len().max(1) as f64;
    let mean = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, (var / n).sqrt())
}

/// Picks the simplest candidate within noise of the best; fills the comparison fields.
/// Returns the chosen index.
pub fn choose(results: &mut [CvResult], kinds: &[LensModelKind], n_corners: usize) -> usize {
    let min_out = results.iter().map(|r| r.n_outliers).min().unwrap_or(0);
    let max_out =
        min_out + OUTLIER_EXCESS_ABS.max((OUTLIER_EXCESS_FRAC * n_corners as f64) as usize);
    let best = (0..results.len())
        .filter(|&i| results[i].heldout_rms_px.is_finite())
        .min_by(|&a, &b| {
            results[a]
                .heldout_rms_px
                .total_cmp(&results[b].heldout_rms_px)
        })
        .unwrap_or(0);
    let best_mse = results[best].heldout_rms_px.powi(2);
    // The extrapolation test's best, where it ran.
    let best_x = (0..results.len())
        .filter(|&i| results[i].extrapolation_rms_px.is_some_and(f64::is_finite))
        .min_by(|&a, &b| {
            results[a]
                .extrapolation_rms_px
                .unwrap_or(f64::INFINITY)
                .total_cmp(&results[b].extrapolation_rms_px.unwrap_or(f64::INFINITY))
        });
    for i in 0..results.len() {
        let (mean, se) = paired(&results[i].per_frame_mse, &results[best].per_frame_mse);
        results[i].delta_mse_vs_best = mean;
        results[i].delta_mse_se = se;
        let cv_ok = results[i].heldout_rms_px.is_finite()
            && results[i].n_outliers <= max_out
            && mean <= (CV_SE_FACTOR * se).max(CV_REL_MARGIN * best_mse);
        let x_ok = match (best_x, results[i].extrapolation_rms_px) {
            (Some(bx), Some(x)) => {
                let bx_mse = results[bx].extrapolation_rms_px.unwrap_or(0.0).powi(2);
                let (m, se) = paired(
                    &results[i].extrapolation_per_frame_mse,
                    &results[bx].extrapolation_per_frame_mse,
                );
                results[i].extrapolation_delta_mse_vs_best = Some(m);
                results[i].extrapolation_delta_mse_se = Some(se);
                x.is_finite() && m <= (CV_SE_FACTOR * se).max(CV_REL_MARGIN * bx_mse)
            }
            _ => true,
        };
        // Evidence only: refitted on 80 % of the frames, the richer models lose more
        // precision than they gain in form, so this test prefers the simpler models even
        // where the richer one is right (array4_2x2: OPENCV4 0.3012 px vs OPENCV8 0.3030 px
        // on the peripheral boards, OPENCV8 truth). The projection check below carries the
        // periphery into the choice instead.
        results[i].extrapolation_within_noise = best_x.map(|_| x_ok);
        results[i].within_noise = cv_ok;
    }
    let chosen = (0..results.len())
        .filter(|&i| results[i].within_noise)
        .min_by_key(|&i| {
            (
                kinds[i].num_params(),
                LensModelKind::ALL.iter().position(|k| *k == kinds[i]),
            )
        })
        .unwrap_or(best);
    results[chosen].chosen = true;
    chosen
}

/// Grid width of the projection-consistency check (rows follow the aspect ratio): ~60 px
/// cells on a 1280-wide imager resolve where a model's error grows past the observed area.
pub const PROJECTION_CHECK_GRID_WIDTH: usize = 20;

/// ... plus this many pixels: below what any corner detector resolves (the best measured
/// here reach 0.015 px RMS), so a noise-free fit's tiny σ does not turn round-off into a
/// model difference.
pub const PROJECTION_FLOOR_PX: f64 = 0.02;

/// Radius of the central disc the implied rotation between two fits is fitted over, as a
/// fraction of min(W, H): mrcal's `projection_diff` default focus (min(W, H)/6). The user
/// compares models with the centre aligned; a rotation fitted over the whole observed region
/// would spread a simpler model's edge error over the field and hide it.
pub const PROJECTION_FOCUS_RADIUS_FRAC: f64 = 1.0 / 6.0;

/// The projection-consistency evidence for one candidate against the reference model.
#[derive(Clone, Debug, Serialize)]
pub struct ProjectionCheck {
    /// The richer model compared against.
    pub reference: &'static str,
    /// Worst `|Δq| / σ_ref` over the grid and cameras (`inf` where the candidate cannot
    /// project a direction the reference sees).
    pub z_worst: f64,
    /// `|Δq|` and `σ_ref` (px) at that grid point, and its pixel and camera index.
    pub diff_at_worst_px: f64,
    pub sigma_at_worst_px: f64,
    pub worst_at_px: [f64; 2],
    pub worst_camera: usize,
    /// Worst `|Δq|` (px) over grid cells with observed corners, and over the whole grid.
    pub diff_worst_observed_px: f64,
    pub diff_worst_px: f64,
    /// Worst `|Δq| / σ_ref` over the observed cells (decides) and over the unobserved ones
    /// (reported only: there the richer model's σ is its extrapolation).
    pub z_worst_observed: f64,
    pub z_worst_unobserved: f64,
    /// `|Δq| ≤ PROJECTION_K · σ_ref + PROJECTION_FLOOR_PX` at every observed cell.
    pub consistent: bool,
}

/// The reference's σ on the check grid of one camera.
struct RefGrid {
    /// `(pixel, unit ray through the reference, σ_ref, observed cell)`.
    points: Vec<([f64; 2], glam::DVec3, f64, bool)>,
    /// Per point: inside the central disc the implied rotation is fitted over.
    central: Vec<bool>,
}

fn check_grid(width: u32, height: u32) -> (Vec<f64>, Vec<f64>) {
    let gw = PROJECTION_CHECK_GRID_WIDTH;
    let gh = ((height as f64 / width as f64 * gw as f64).round() as usize).max(2);
    let lin = |n: usize, hi: f64| -> Vec<f64> {
        (0..n).map(|i| hi * i as f64 / (n - 1) as f64).collect()
    };
    (lin(gw, width as f64 - 1.0), lin(gh, height as f64 - 1.0))
}

fn ref_grid(fit: &Fit, cov: &Covariance, c: usize, width: u32, height: u32) -> RefGrid {
    let (gu, gv) = check_grid(width, height);
    let (du, dv) = (gu[1] - gu[0], gv[1] - gv[0]);
    let mut observed = vec![vec![false; gu.len()]; gv.len()];
    for o in fit.meas.obs.iter().filter(|o| o.camera == c) {
        for (k, &(_, q)) in o.points.iter().enumerate() {
            if o.inlier[k] {
                let i = ((q[0] / du).round().max(0.0) as usize).min(gu.len() - 1);
                let j = ((q[1] / dv).round().max(0.0) as usize).min(gv.len() - 1);
                observed[j][i] = true;
            }
        }
    }
    let lens = &fit.state.lenses[fit.cfg.intrinsics_group[c]];
    let (cx, cy) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
    let radius = width.min(height) as f64 * PROJECTION_FOCUS_RADIUS_FRAC;
    let mut points = Vec::new();
    let mut central = Vec::new();
    for (j, &v) in gv.iter().enumerate() {
        for (i, &u) in gu.iter().enumerate() {
            let Some(ray) = seed::unproject_for_seed(lens, [u, v]).map(|r| r.normalize()) else {
                continue;
            };
            let s = uncertainty::projection_sigma(fit, cov, c, ray);
            if s.is_finite() {
                points.push(([u, v], ray, s, observed[j][i]));
                central.push(((u - cx).powi(2) + (v - cy).powi(2)).sqrt() <= radius);
            }
        }
    }
    RefGrid { points, central }
}

/// Compares `cand` with the reference on every camera's grid.
fn projection_check(reference: &Fit, grids: &[RefGrid], cand: &Fit) -> ProjectionCheck {
    let mut out = ProjectionCheck {
        reference: reference.kind.mrcal_name(),
        z_worst: 0.0,
        diff_at_worst_px: 0.0,
        sigma_at_worst_px: f64::NAN,
        worst_at_px: [f64::NAN; 2],
        worst_camera: 0,
        diff_worst_observed_px: 0.0,
        diff_worst_px: 0.0,
        z_worst_observed: 0.0,
        z_worst_unobserved: 0.0,
        consistent: true,
    };
    for (c, grid) in grids.iter().enumerate() {
        let lens = &cand.state.lenses[cand.cfg.intrinsics_group[c]];
        // The two fits may differ by a rotation of the camera frame that every board
        // absorbs; fit it, as mrcal's projection_diff does, over a disc at the imager centre
        // (over every cell when too few grid points fall in it).
        let pairs = |central_only: bool| -> (Vec<glam::DVec3>, Vec<glam::DVec3>) {
            grid.points
                .iter()
                .zip(&grid.central)
                .filter(|(_, &c)| c || !central_only)
                .filter_map(|(p, _)| {
                    seed::unproject_for_seed(lens, p.0).map(|v| (p.1, v.normalize()))
                })
                .unzip()
        };
        let (mut v0, mut v1) = pairs(true);
        if v0.len() < 3 {
            (v0, v1) = pairs(false);
        }
        let rot = if v0.len() >= 3 {
            crate::problem::geometry::rot(implied_rotation(&v0, &v1))
        } else {
            glam::DMat3::IDENTITY
        };
        for &(q, ray, sigma, observed) in &grid.points {
            let d = lens
                .project((rot * ray).to_array())
                .map(|p| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
                .filter(|d| d.is_finite())
                .unwrap_or(f64::INFINITY);
            out.diff_worst_px = out.diff_worst_px.max(d);
            let z = d / sigma;
            if observed {
                out.diff_worst_observed_px = out.diff_worst_observed_px.max(d);
                out.z_worst_observed = out.z_worst_observed.max(z);
                if d > PROJECTION_K * sigma + PROJECTION_FLOOR_PX {
                    out.consistent = false;
                }
            } else {
                out.z_worst_unobserved = out.z_worst_unobserved.max(z);
            }
            if z > out.z_worst || out.sigma_at_worst_px.is_nan() {
                out.z_worst = z;
                out.diff_at_worst_px = d;
                out.sigma_at_worst_px = sigma;
                out.worst_at_px = q;
                out.worst_camera = c;
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// The decision: lens family, support, significance and projection.
// ---------------------------------------------------------------------------------------

/// Lens families of the ladder. Within a family each rung adds a group of terms to the
/// previous one (nested: the LR test and the "intrinsics move" test apply); across families
/// the models are not nested.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// PINHOLE ⊂ OPENCV4 ⊂ OPENCV5 ⊂ OPENCV8 ⊂ OPENCV12: narrow and moderately wide lenses.
    Perspective,
    /// STEREOGRAPHIC, KB4 (equidistant polynomial): fisheye lenses.
    Fisheye,
}

impl Family {
    pub fn of(kind: LensModelKind) -> Family {
        if kind.is_wide() {
            Family::Fisheye
        } else {
            Family::Perspective
        }
    }
}

/// Significance level of the likelihood-ratio test "the richer rung's extra terms are zero".
/// Each rung is tested against every richer supported rung of its family (up to four), so a
/// ladder runs up to ten tests: at 0.1 % per test a correct simple model is rejected by chance
/// in under 1 % of calibrations (at 1 % that was one held-out pinhole set in twelve: χ² 10.3 on
/// 1 dof for OPENCV5's k3). A missing term of the size that matters is far beyond it (issue
/// 11's array4_2x2: χ² ≈ 43 on 16 dof against a 0.1 % quantile of 39.3).
pub const LR_ALPHA: f64 = 0.001;

/// Standard-normal quantile at `1 − LR_ALPHA` (3.0902 for 0.1 %), for the χ² quantile.
const LR_Z: f64 = 3.090_232_306_167_813_6;

/// Standard-normal quantile at `1 − LR_ALPHA / 2`: χ²(1) is the square of a normal.
const LR_Z_HALF: f64 = 3.290_526_731_491_925_5;

/// χ²(ν) quantile at `1 − LR_ALPHA`: exact for ν = 1 (`z²`) and ν = 2 (`−2 ln α`),
/// Wilson–Hilferty above (within 2 % of the tables for ν ≥ 3: 16.55 vs 16.27 at ν = 3,
/// 39.39 vs 39.25 at ν = 16).
pub fn chi2_quantile(dof: usize) -> f64 {
    match dof {
        0 | 1 => LR_Z_HALF * LR_Z_HALF,
        2 => -2.0 * LR_ALPHA.ln(),
        _ => {
            let v = dof as f64;
            let a = 2.0 / (9.0 * v);
            v * (1.0 - a + LR_Z * a.sqrt()).powi(3)
        }
    }
}

/// A simpler rung is acceptable where its projection is within this many of the richer
/// rung's worst-direction σ of the richer one's, at every observed grid cell. Under the
/// hypothesis that the simpler model is right, the difference of two nested fits has
/// covariance Σ_rich − Σ_simple ≤ Σ_rich, so `|Δq|/σ_rich` is at most a 2-D Gaussian norm in
/// units of its worst-direction σ: P(> 3) ≤ e^(−9/2) = 1.1 % per point, and the grid points are
/// strongly correlated (the difference is a smooth function of a few parameters), so 3 keeps
/// the false rejections near the LR test's level while a 3σ systematic difference, which is
/// what a user would see, is not accepted.
pub const PROJECTION_K: f64 = 3.0;

/// A rung whose covariance has, for any camera, a core parameter (fx fy cx cy) with a σ more
/// than this many times that of the previous rung has added a weakly observed group: the new
/// terms take (1 − 1/10²) = 99 % of that parameter's information (thin prism against the
/// principal point, rational terms against focal). Such a rung must not move the core.
pub const WEAK_GROUP_SIGMA_INFLATION: f64 = 10.0;

/// ... by more than this many of the rung's own σ of that parameter (the issue's bar: "move by
/// more than their own σ"): a move that large, in a parameter the new group can trade with,
/// is the trade, not a correction.
pub const WEAK_GROUP_MAX_SHIFT_SIGMAS: f64 = 1.0;

/// Condition number of a camera's intrinsics correlation matrix (from the covariance) above
/// which the normal matrix is ill-conditioned at the solution: at 1e12 f64's 16 digits leave
/// four, and a σ computed from it means nothing.
pub const MAX_INTRINSICS_CONDITION: f64 = 1e12;

/// Why a rung is or is not supported by the data.
#[derive(Clone, Debug, Serialize)]
pub struct Support {
    pub supported: bool,
    /// Human-readable reason with the numbers (empty when supported).
    pub reason: String,
    /// Worst condition number of a camera's intrinsics correlation matrix (`inf`: singular).
    pub intrinsics_condition: f64,
    /// σ of fx fy cx cy of each camera group (px).
    pub core_sigma_px: Vec<[f64; 4]>,
    /// Rung compared against for the weak-group test (the previous rung of the family).
    pub previous: Option<&'static str>,
    /// Largest σ_core(this) / σ_core(previous) over cameras and fx fy cx cy.
    pub core_sigma_inflation: Option<f64>,
    /// Largest |core(this) − core(previous)| / σ_core(this) and its size (px).
    pub core_shift_sigmas: Option<f64>,
    pub core_shift_px: Option<f64>,
}

/// Likelihood-ratio test of a simpler rung against a richer one, on the common corner set.
#[derive(Clone, Debug, Serialize)]
pub struct SignificanceTest {
    pub reference: &'static str,
    /// `(C_simple − C_rich) / σ²_rich` over the common scored corners.
    pub chi2: f64,
    pub dof: usize,
    /// χ²(dof) quantile at 1 − [`LR_ALPHA`].
    pub critical: f64,
    pub significant: bool,
}

/// Everything the decision used for one candidate.
#[derive(Clone, Debug, Serialize)]
pub struct Decision {
    pub family: Family,
    pub support: Support,
    /// Σ|r|² over the corners scored for every candidate (px²) and their count.
    pub cost_common_px2: f64,
    pub n_common: usize,
    /// Against every richer supported rung of the family.
    pub significance: Vec<SignificanceTest>,
    /// Acceptable as a stand-in for every richer supported rung: not significantly worse and
    /// within `PROJECTION_K σ` over the observed region. `None` for the richest / unsupported.
    pub acceptable: Option<bool>,
    /// Chosen within its family.
    pub family_choice: bool,
}

fn jacobi_eigenvalues(mut a: Vec<f64>, n: usize) -> Vec<f64> {
    for _sweep in 0..60 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j].powi(2))
            .sum();
        if off < 1e-30 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let sgn = if theta >= 0.0 { 1.0 } else { -1.0 };
                let t = sgn / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let akp = a[k * n + p];
                    let akq = a[k * n + q];
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let apk = a[p * n + k];
                    let aqk = a[q * n + k];
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
            }
        }
    }
    (0..n).map(|i| a[i * n + i]).collect()
}

/// Condition number of each camera group's intrinsics correlation matrix, and the core σ.
pub fn intrinsics_stats(fit: &Fit, cov: &Covariance) -> (f64, Vec<[f64; 4]>) {
    let n = cov.layout.n;
    let mut worst = 0.0f64;
    let mut core = Vec::new();
    for g in 0..fit.state.lenses.len() {
        let off = cov.layout.group_offset[g];
        let idx: Vec<usize> = (off..off + cov.layout.group_len[g])
            .filter(|&i| cov.layout.free[i])
            .collect();
        let sd: Vec<f64> = idx.iter().map(|&i| cov.s_inv[i * n + i].sqrt()).collect();
        let m = idx.len();
        let mut corr = vec![0.0; m * m];
        for a in 0..m {
            for b in 0..m {
                corr[a * m + b] = cov.s_inv[idx[a] * n + idx[b]] / (sd[a] * sd[b]);
            }
        }
        let cond = if m == 0 || sd.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            f64::INFINITY
        } else {
            let ev = jacobi_eigenvalues(corr, m);
            let (lo, hi) = ev.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| {
                (lo.min(e), hi.max(e))
            });
            if lo > 0.0 {
                hi / lo
            } else {
                f64::INFINITY
            }
        };
        worst = worst.max(cond);
        let mut c = [f64::NAN; 4];
        for (k, ck) in c.iter_mut().enumerate() {
            let i = off + k;
            if i < off + cov.layout.group_len[g] {
                *ck = (cov.s_inv[i * n + i] * cov.sigma2).sqrt();
            }
        }
        core.push(c);
    }
    (worst, core)
}

/// Σ|r|² of `fit` over the corners selected by `mask` (no priors, no robust loss), and their
/// number. Corners that fail to project count as [`HELDOUT_CAP_PX`]².
pub fn common_cost(fit: &Fit, mask: &[Vec<bool>]) -> (f64, usize) {
    let mut s = 0.0;
    let mut n = 0;
    let cfg = crate::problem::Config {
        huber_px: None,
        ..fit.cfg.clone()
    };
    for (i, o) in fit.meas.obs.iter().enumerate() {
        for k in 0..o.points.len() {
            if !mask.get(i).and_then(|m| m.get(k)).copied().unwrap_or(false) {
                continue;
            }
            n += 1;
            s += match crate::problem::corner_residual(&fit.state, &cfg, &fit.meas.board, o, k) {
                Some(r) => r[0] * r[0] + r[1] * r[1],
                None => HELDOUT_CAP_PX * HELDOUT_CAP_PX,
            };
        }
    }
    (s, n)
}

/// The likelihood-ratio test of `simple` against the richer `rich` on the corners `mask`
/// selects: the statistic [`decide`] uses.
pub fn significance(simple: &Fit, rich: &Fit, mask: &[Vec<bool>]) -> SignificanceTest {
    let s2 = rich.sigma2().max(f64::MIN_POSITIVE);
    let chi2 = (common_cost(simple, mask).0 - common_cost(rich, mask).0) / s2;
    let dof = free_intrinsics(rich).saturating_sub(free_intrinsics(simple));
    let critical = chi2_quantile(dof);
    SignificanceTest {
        reference: rich.kind.mrcal_name(),
        chi2,
        dof,
        critical,
        significant: chi2 > critical,
    }
}

fn free_intrinsics(fit: &Fit) -> usize {
    fit.cfg
        .free_intrinsics
        .iter()
        .map(|g| g.iter().filter(|&&b| b).count())
        .sum()
}

/// The choice over the whole ladder; fills `decision` and `chosen` in `results` (whose CV
/// fields are evidence). Per family, rungs in order of size:
///
/// 1. Support: a rung is not supported by the data when its covariance does not exist
///    (JᵀJ singular), its intrinsics correlation is ill-conditioned
///    ([`MAX_INTRINSICS_CONDITION`]), or it adds a weakly observed group (a core σ inflated
///    more than [`WEAK_GROUP_SIGMA_INFLATION`]× over the previous rung) that moves the core
///    by more than [`WEAK_GROUP_MAX_SHIFT_SIGMAS`] of its own σ. Rungs above an unsupported
///    one contain its group and are not supported either.
/// 2. Within the family: the simplest supported rung that is, against every richer supported
///    rung, not significantly worse (LR χ², [`LR_ALPHA`]) and within [`PROJECTION_K`] σ of
///    its projection at every observed grid cell ([`PROJECTION_FLOOR_PX`] floor).
/// 3. Across families (wide ladders only): the `prefer`red family's choice unless it is
///    significantly worse than the other family's (LR χ² with the parameter-count difference
///    as dof, at least 1). The preference comes from the lens as specified (the field of view
///    of the focal estimate): a fisheye lens ends on a fisheye model unless the data says
///    otherwise, and a lens specified narrow whose fitted field turned out wide gets a fisheye
///    model only when the data asks for it (with few views the two tie).
pub fn decide(
    fits: &[Fit],
    results: &mut [CvResult],
    kinds: &[LensModelKind],
    sizes: &[(u32, u32)],
    mask: &[Vec<bool>],
    prefer: Family,
) -> usize {
    let order = |i: usize| {
        (
            kinds[i].num_params(),
            LensModelKind::ALL.iter().position(|k| *k == kinds[i]),
        )
    };
    let covs: Vec<Option<Covariance>> = fits.iter().map(uncertainty::covariance).collect();
    let costs: Vec<(f64, usize)> = fits.iter().map(|f| common_cost(f, mask)).collect();
    let mut decisions: Vec<Option<Decision>> = vec![None; fits.len()];
    let mut family_choice: Vec<(Family, usize)> = Vec::new();
    for fam in [Family::Perspective, Family::Fisheye] {
        let mut rungs: Vec<usize> = (0..fits.len())
            .filter(|&i| Family::of(kinds[i]) == fam)
            .collect();
        if rungs.is_empty() {
            continue;
        }
        rungs.sort_by_key(|&i| order(i));
        // 1. Support.
        let mut broken: Option<&'static str> = None;
        let mut prev: Option<(usize, Vec<[f64; 4]>)> = None;
        let mut supported = Vec::new();
        for &i in &rungs {
            let mut s = Support {
                supported: true,
                reason: String::new(),
                intrinsics_condition: f64::INFINITY,
                core_sigma_px: Vec::new(),
                previous: prev.as_ref().map(|(p, _)| kinds[*p].mrcal_name()),
                core_sigma_inflation: None,
                core_shift_sigmas: None,
                core_shift_px: None,
            };
            match &covs[i] {
                None => {
                    s.supported = false;
                    s.reason = "JᵀJ is singular at the solution".into();
                }
                Some(cov) => {
                    let (cond, core) = intrinsics_stats(&fits[i], cov);
                    s.intrinsics_condition = cond;
                    if let Some((p, pcore)) = &prev {
                        let (mut infl, mut shift_z, mut shift_px) = (0.0f64, 0.0f64, 0.0f64);
                        for g in 0..core.len().min(pcore.len()) {
                            for k in 0..4 {
                                let (sr, sp) = (core[g][k], pcore[g][k]);
                                if sr.is_finite() && sp.is_finite() && sp > 0.0 {
                                    infl = infl.max(sr / sp);
                                }
                                let d = (fits[i].state.lenses[g].params[k]
                                    - fits[*p].state.lenses[g].params[k])
                                    .abs();
                                if sr > 0.0 && d / sr > shift_z {
                                    shift_z = d / sr;
                                    shift_px = d;
                                }
                            }
                        }
                        s.core_sigma_inflation = Some(infl);
                        s.core_shift_sigmas = Some(shift_z);
                        s.core_shift_px = Some(shift_px);
                        if infl > WEAK_GROUP_SIGMA_INFLATION
                            && shift_z > WEAK_GROUP_MAX_SHIFT_SIGMAS
                        {
                            s.supported = false;
                            s.reason = format!(
                                "its extra terms are weakly observed (core σ ×{infl:.1} over {}) \
                                 and move the core by {shift_px:.3} px = {shift_z:.1} σ",
                                kinds[*p].mrcal_name()
                            );
                        }
                    }
                    if s.supported && !(cond <= MAX_INTRINSICS_CONDITION) {
                        s.supported = false;
                        s.reason = format!(
                            "ill-conditioned at the solution (intrinsics correlation condition {cond:.2e})"
                        );
                    }
                    s.core_sigma_px = core.clone();
                    if s.supported && broken.is_none() {
                        prev = Some((i, core));
                    }
                }
            }
            if s.supported {
                if let Some(b) = broken {
                    s.supported = false;
                    s.reason =
                        format!("contains the terms of {b}, which the data does not support");
                }
            } else if broken.is_none() {
                broken = Some(kinds[i].mrcal_name());
            }
            if s.supported {
                supported.push(i);
            }
            decisions[i] = Some(Decision {
                family: fam,
                support: s,
                cost_common_px2: costs[i].0,
                n_common: costs[i].1,
                significance: Vec::new(),
                acceptable: None,
                family_choice: false,
            });
        }
        if supported.is_empty() {
            continue;
        }
        // 2. Within the family.
        let grids: Vec<Option<Vec<RefGrid>>> = supported
            .iter()
            .map(|&i| {
                covs[i].as_ref().map(|cov| {
                    sizes
                        .iter()
                        .enumerate()
                        .map(|(c, &(w, h))| ref_grid(&fits[i], cov, c, w, h))
                        .collect()
                })
            })
            .collect();
        let mut pick = None;
        for (a, &i) in supported.iter().enumerate() {
            let mut sig = Vec::new();
            let mut proj = Vec::new();
            for (b, &j) in supported.iter().enumerate().skip(a + 1) {
                let s2 = fits[j].sigma2().max(f64::MIN_POSITIVE);
                let chi2 = (costs[i].0 - costs[j].0) / s2;
                let dof = free_intrinsics(&fits[j]).saturating_sub(free_intrinsics(&fits[i]));
                let crit = chi2_quantile(dof);
                sig.push(SignificanceTest {
                    reference: kinds[j].mrcal_name(),
                    chi2,
                    dof,
                    critical: crit,
                    significant: chi2 > crit,
                });
                if let Some(g) = &grids[b] {
                    proj.push(projection_check(&fits[j], g, &fits[i]));
                }
            }
            let last = a + 1 == supported.len();
            let ok = sig.iter().all(|s| !s.significant) && proj.iter().all(|p| p.consistent);
            if let Some(d) = decisions[i].as_mut() {
                d.significance = sig;
                d.acceptable = (!last).then_some(ok);
            }
            results[i].projection_consistent = (!last).then(|| proj.iter().all(|p| p.consistent));
            results[i].projection = proj;
            if ok && pick.is_none() {
                pick = Some(i);
            }
        }
        let pick = pick.unwrap_or(supported[supported.len() - 1]);
        if let Some(d) = decisions[pick].as_mut() {
            d.family_choice = true;
        }
        family_choice.push((fam, pick));
    }
    // 3. Across families.
    let chosen = match family_choice.as_slice() {
        [] => (0..fits.len())
            .min_by(|&a, &b| costs[a].0.total_cmp(&costs[b].0))
            .unwrap_or(0),
        [(_, only)] => *only,
        _ => {
            let of = |fam: Family| {
                family_choice
                    .iter()
                    .find(|(f, _)| *f == fam)
                    .map(|x| x.1)
                    .unwrap_or(0)
            };
            let other = match prefer {
                Family::Fisheye => Family::Perspective,
                Family::Perspective => Family::Fisheye,
            };
            let (f, p) = (of(prefer), of(other));
            // Is the preferred family's choice `f` significantly worse than the other's `p`?
            let s2 = fits[p].sigma2().max(f64::MIN_POSITIVE);
            let chi2 = (costs[f].0 - costs[p].0) / s2;
            let dof = free_intrinsics(&fits[p])
                .abs_diff(free_intrinsics(&fits[f]))
                .max(1);
            let crit = chi2_quantile(dof);
            if let Some(d) = decisions[f].as_mut() {
                d.significance.push(SignificanceTest {
                    reference: kinds[p].mrcal_name(),
                    chi2,
                    dof,
                    critical: crit,
                    significant: chi2 > crit,
                });
            }
            if chi2 > crit {
                p
            } else {
                f
            }
        }
    };
    for (i, r) in results.iter_mut().enumerate() {
        r.decision = decisions[i].take();
        r.chosen = i == chosen;
    }
    chosen
}

// ---------------------------------------------------------------------------------------
// The splined rung: configured from the fitted fisheye, gated on data density.
// ---------------------------------------------------------------------------------------

/// Knots across of the auto ladder's splined rung: mrcal's documentation example density
/// (`Nx=16`); `Ny` follows the imager's aspect at the same spacing.
pub const SPLINED_AUTO_NX: u16 = 16;

/// Margin on the fitted horizontal field for the knots' `fov_x_deg`: corners at the imager's
/// edge stay inside the spline's own patches (mrcal: "wide enough to cover the full viewable
/// span, not so wide to waste knots").
pub const SPLINED_AUTO_FOV_MARGIN: f64 = 1.1;

/// Corners per free control value the splined rung needs over the whole data: an unbiased
/// least-squares fit predicts its own data with an RMS error of σ·√(p/N) per coordinate
/// (splined_solve.rs measures 1.5× that at the edges); at 20 corners (40 measurements) per
/// control value that is ≤ σ/√40·1.5 ≈ 0.25 σ, below the noise the other rungs are judged
/// by. With fewer the spline only adds variance (the bench's 4000-corner sets: 7.7 px error
/// in observed cells for mrcal's own splined fit).
pub const SPLINED_MIN_CORNERS_PER_PARAM: f64 = 20.0;

/// Median corners per observed spline cell (knot interval holding ≥ 1 corner): each cell's
/// correction is pinned by the corners inside it and its neighbours; below this the cell's
/// ~2 effective unknowns (one knot, two components) are fixed by a handful of corners and by
/// the regularisation, i.e. the field there is the prior, not the data.
pub const SPLINED_MIN_CORNERS_PER_CELL: f64 = 50.0;

/// The splined rung for the ladder, configured from a fitted fisheye `base` (KB4): `Nx =`
/// [`SPLINED_AUTO_NX`], `Ny` by the imager aspect, `fov_x_deg` from the fitted horizontal
/// field ×[`SPLINED_AUTO_FOV_MARGIN`]. `Err(reason)` (with the numbers) when the data does not
/// support it: too few corners per control value ([`SPLINED_MIN_CORNERS_PER_PARAM`]) or too
/// few per observed cell ([`SPLINED_MIN_CORNERS_PER_CELL`]), per camera group.
pub fn splined_rung(base: &Fit, sizes: &[(u32, u32)]) -> Result<LensModelKind, String> {
    let st = &base.state;
    let cfg = &base.cfg;
    // The field: horizontal edges of every group's imager through its fitted lens.
    let mut half_x = 0.0f64;
    let mut aspect = 0.0f64;
    for (c, &(w, h)) in sizes.iter().enumerate() {
        let lens = &st.lenses[cfg.intrinsics_group[c]];
        let cy = lens.params[3];
        for qx in [0.0, w as f64 - 1.0] {
            let v = lens
                .unproject([qx, cy])
                .ok_or_else(|| format!("camera {c}: the imager edge does not unproject"))?;
            half_x = half_x.max(v[0].abs().atan2(v[2]));
        }
        aspect = aspect.max(h as f64 / w as f64);
    }
    let fov = (2.0 * half_x * SPLINED_AUTO_FOV_MARGIN).to_degrees().ceil();
    if !(fov > 0.0) || fov >= 360.0 {
        return Err(format!("fitted horizontal field {fov:.0}° is out of range"));
    }
    let nx = SPLINED_AUTO_NX;
    let ny = ((f64::from(nx) * aspect).round() as u16).max(4);
    let sc = crate::lens::SplinedConfig::new(3, nx, ny, fov as u16)?;
    let kind = LensModelKind::SplinedStereographic(sc);
    let spu = sc.segments_per_u();
    let ngroups = st.lenses.len();
    let mut cells: Vec<std::collections::HashMap<(i64, i64), usize>> =
        vec![std::collections::HashMap::new(); ngroups];
    let mut corners = vec![0usize; ngroups];
    for o in &base.meas.obs {
        let g = cfg.intrinsics_group[o.camera];
        let cf = st.rt_cam_from_rig[o.camera].compose(&st.rt_rig_from_board[o.frame]);
        for (k, &(j, _)) in o.points.iter().enumerate() {
            if !o.inlier[k] {
                continue;
            }
            let p = cf.transform(glam::DVec3::from(base.meas.board.point(j, st.warp)));
            let d = p.length() + p.z;
            if !(d > 0.0) {
                continue;
            }
            let (ux, uy) = (2.0 * p.x / d, 2.0 * p.y / d);
            let ix = (ux * spu + 0.5 * (f64::from(sc.nx) - 1.0)).floor() as i64;
            let iy = (uy * spu + 0.5 * (f64::from(sc.ny) - 1.0)).floor() as i64;
            *cells[g].entry((ix, iy)).or_default() += 1;
            corners[g] += 1;
        }
    }
    let free = (sc.num_params() - 4) as f64;
    for g in 0..ngroups {
        let need = SPLINED_MIN_CORNERS_PER_PARAM * free;
        if (corners[g] as f64) < need {
            return Err(format!(
                "{}: group {g} has {} corners, {:.0} needed ({SPLINED_MIN_CORNERS_PER_PARAM} per \
                 control value)",
                kind.mrcal_name(),
                corners[g],
                need
            ));
        }
        let mut per: Vec<usize> = cells[g].values().copied().collect();
        per.sort_unstable();
        let median = per.get(per.len() / 2).copied().unwrap_or(0) as f64;
        if median < SPLINED_MIN_CORNERS_PER_CELL {
            return Err(format!(
                "{}: group {g}: median {median:.0} corners per observed spline cell over {} \
                 cells, {SPLINED_MIN_CORNERS_PER_CELL} needed",
                kind.mrcal_name(),
                per.len()
            ));
        }
    }
    Ok(kind)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi2_quantile_matches_tables_at_a_tenth_of_a_percent() {
        // χ²(ν) at 0.999 from the standard tables.
        for (dof, exact) in [
            (1, 10.828),
            (2, 13.816),
            (3, 16.266),
            (4, 18.467),
            (16, 39.252),
            (64, 104.716),
        ] {
            let q = chi2_quantile(dof);
            assert!((q / exact - 1.0).abs() < 0.02, "dof {dof}: {q} vs {exact}");
        }
        // The array4_2x2 figure: χ² ≈ 43 on 16 extra parameters is significant.
        assert!(43.0 > chi2_quantile(16));
    }

    #[test]
    fn jacobi_eigenvalues_of_a_known_matrix() {
        // [[2,1,0],[1,2,0],[0,0,5]]: eigenvalues 1, 3, 5.
        let mut ev = jacobi_eigenvalues(vec![2.0, 1.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 5.0], 3);
        ev.sort_by(|a, b| a.total_cmp(b));
        for (e, want) in ev.iter().zip([1.0, 3.0, 5.0]) {
            assert!((e - want).abs() < 1e-12, "{ev:?}");
        }
        // Nearly singular correlation: condition ≈ (1 + ρ) / (1 − ρ).
        let rho = 1.0 - 1e-9;
        let ev = jacobi_eigenvalues(vec![1.0, rho, rho, 1.0], 2);
        let cond = ev[0].max(ev[1]) / ev[0].min(ev[1]);
        assert!(
            (cond / ((1.0 + rho) / (1.0 - rho)) - 1.0).abs() < 1e-5,
            "{cond}"
        );
    }

    #[test]
    fn families_split_the_ladder() {
        use LensModelKind::*;
        for k in [Pinhole, OpenCv4, OpenCv5, OpenCv8, OpenCv12] {
            assert_eq!(Family::of(k), Family::Perspective);
        }
        for k in [Stereographic, Kb4] {
            assert_eq!(Family::of(k), Family::Fisheye);
        }
    }
}
