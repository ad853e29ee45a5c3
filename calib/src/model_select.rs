//! Lens-model selection by cross-validation over board views.
//!
//! k-fold over frames: refit each candidate on the other folds (warm-started from its
//! full-data fit), then solve each held-out frame's board pose with the cameras fixed and
//! measure its reprojection error. RMS does not reveal a wrong model (README: OPENCV4 on a
//! strong barrel lens fits to 0.302 px vs 0.295 px yet is 6 px off where there is data);
//! held-out views do, because a wrong model cannot place a *new* board consistently.
//!
//! Choice: the simplest candidate (fewest parameters) whose mean held-out squared error per
//! frame is within noise of the best — one paired standard error over the held-out frames,
//! or [`CV_REL_MARGIN`] of the best, whichever is larger.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use std::time::Instant;

use serde::Serialize;

use crate::calibration::fit::Fit;
use crate::lens::LensModelKind;
use crate::problem::{Measurements, ObsData, State};
use crate::seed::{self, PoseView};
use crate::solve::{self, LmOptions};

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
    pub within_noise: bool,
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
    let mut per_frame = vec![f64::NAN; nf];
    let (mut sse, mut cnt) = (0.0, 0usize);
    let lm = LmOptions {
        max_iterations: FOLD_MAX_ITERATIONS.min(lm.max_iterations),
        ..lm.clone()
    };
    for k in 0..folds {
        let held = |f: usize| f % folds == k;
        if !(0..nf).any(held) || (0..nf).all(held) {
            continue;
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
            per_frame[f] = s / (2 * n) as f64;
            sse += s;
            cnt += 2 * n;
        }
    }
    let rms = (sse / cnt.max(1) as f64).sqrt();
    (rms, per_frame, t0.elapsed().as_secs_f64())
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
    for i in 0..results.len() {
        let d: Vec<f64> = results[i]
            .per_frame_mse
            .iter()
            .zip(&results[best].per_frame_mse)
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .map(|(a, b)| a - b)
            .collect();
        let n = d.len().max(1) as f64;
        let mean = d.iter().sum::<f64>() / n;
        let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        let se = (var / n).sqrt();
        results[i].delta_mse_vs_best = mean;
        results[i].delta_mse_se = se;
        results[i].within_noise = results[i].heldout_rms_px.is_finite()
            && results[i].n_outliers <= max_out
            && mean <= (CV_SE_FACTOR * se).max(CV_REL_MARGIN * best_mse);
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
