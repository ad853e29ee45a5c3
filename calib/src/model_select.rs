//! Lens-model selection by cross-validation over board views.
//!
//! k-fold over frames: refit each candidate on the other folds (warm-started from its
//! full-data fit), then solve each held-out frame's board pose with the cameras fixed and
//! measure its reprojection error. RMS does not reveal a wrong model (README: OPENCV4 on a
//! strong barrel lens fits to 0.302 px vs 0.295 px yet is 6 px off where there is data);
//! held-out views do, because a wrong model cannot place a *new* board consistently.
//!
//! Choice, in two steps. (1) Cross-validation: the candidates whose mean held-out squared
//! error per frame is within noise of the best — one paired standard error over the held-out
//! frames, or [`CV_REL_MARGIN`] of the best, whichever is larger. (2) Projection consistency
//! ([`choose_by_projection`]): held-out views seldom reach the image periphery, where a model
//! of the wrong family bends away; so each of those candidates is compared, over a grid
//! covering the whole imager, with every richer one relative to the richer model's own
//! projection uncertainty, and the simplest candidate consistent with all of them is chosen.
//! An extrapolation test (refit without the 20 % of frames reaching furthest out, score
//! those) is recorded as evidence beside them.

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
    /// Projection-consistency checks against every richer candidate within noise (see
    /// [`choose_by_projection`]); empty for the richest and for candidates outside noise.
    pub projection: Vec<ProjectionCheck>,
    /// All of them passed (`None`: not checked).
    pub projection_consistent: Option<bool>,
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
    let lm = LmOptions {
        max_iterations: FOLD_MAX_ITERATIONS.min(lm.max_iterations),
        ..lm.clone()
    };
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
fn paired(a: &[f64], best: &[f64]) -> (f64, f64) {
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

/// A simpler candidate is equivalent to a richer one when, at every grid point, the two
/// project within this many of the richer model's worst-direction σ of each other (after
/// the implied rotation). Under the simpler model's hypothesis the difference is noise whose
/// spread is at most the richer model's σ (nested fits: var(Δ) ≈ var(rich) − var(simple)).
/// Measured where the simpler model is the truth's family (mono_pinhole, ext_longfocal,
/// mono_fisheye vs every richer candidate within noise) the worst ratio is 2.37
/// (mono_fisheye, STEREOGRAPHIC vs OPENCV8; ≤ 1.31 against the models of its own family); a
/// model of the wrong family reaches 3.45 (array4_2x2, OPENCV4 vs OPENCV5 at an image
/// corner) and 4.35 (array8_4x2). 3 sits between them, with thin margins on both sides.
pub const PROJECTION_Z_MAX: f64 = 3.0;

/// ... plus this many pixels: below what any corner detector resolves (the best measured
/// here reach 0.015 px RMS), so a noise-free fit's tiny σ does not turn round-off into a
/// model difference.
pub const PROJECTION_FLOOR_PX: f64 = 0.02;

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
    /// `|Δq| ≤ PROJECTION_Z_MAX · σ_ref + PROJECTION_FLOOR_PX` everywhere.
    pub consistent: bool,
}

/// The reference's σ on the check grid of one camera.
struct RefGrid {
    /// `(pixel, unit ray through the reference, σ_ref, observed cell)`.
    points: Vec<([f64; 2], glam::DVec3, f64, bool)>,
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
    let mut points = Vec::new();
    for (j, &v) in gv.iter().enumerate() {
        for (i, &u) in gu.iter().enumerate() {
            let Some(ray) = seed::unproject_for_seed(lens, [u, v]).map(|r| r.normalize()) else {
                continue;
            };
            let s = uncertainty::projection_sigma(fit, cov, c, ray);
            if s.is_finite() {
                points.push(([u, v], ray, s, observed[j][i]));
            }
        }
    }
    RefGrid { points }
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
        consistent: true,
    };
    for (c, grid) in grids.iter().enumerate() {
        let lens = &cand.state.lenses[cand.cfg.intrinsics_group[c]];
        // The two fits may differ by a rotation of the camera frame that every board
        // absorbs; fit it over the observed cells (all cells when too few are observed).
        let pairs = |observed_only: bool| -> (Vec<glam::DVec3>, Vec<glam::DVec3>) {
            grid.points
                .iter()
                .filter(|p| p.3 || !observed_only)
                .filter_map(|p| seed::unproject_for_seed(lens, p.0).map(|v| (p.1, v.normalize())))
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
            if observed {
                out.diff_worst_observed_px = out.diff_worst_observed_px.max(d);
            }
            if d > PROJECTION_Z_MAX * sigma + PROJECTION_FLOOR_PX {
                out.consistent = false;
            }
            let z = d / sigma;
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

/// Refines the cross-validation choice with what held-out views cannot see: a simpler model
/// whose projection departs from a richer, well-determined one by more than that model's own
/// uncertainty (typically toward the image periphery, where held-out boards seldom reach) is
/// not "within noise" of it. Every candidate within noise by cross-validation is checked
/// against each richer such candidate whose covariance exists (each with its own σ map: the
/// richest model's σ alone is so wide where its extra terms are unconstrained that it hides
/// what a mid-size model already pins down); the simplest candidate consistent with all of
/// them is chosen. `sizes` are the cameras' imager sizes. Returns the chosen index (the
/// cross-validation choice when fewer than two candidates are within noise).
pub fn choose_by_projection(
    fits: &[Fit],
    results: &mut [CvResult],
    kinds: &[LensModelKind],
    sizes: &[(u32, u32)],
) -> usize {
    let cv_choice = results.iter().position(|r| r.chosen).unwrap_or(0);
    let order = |i: usize| {
        (
            kinds[i].num_params(),
            LensModelKind::ALL.iter().position(|k| *k == kinds[i]),
        )
    };
    let mut within: Vec<usize> = (0..results.len())
        .filter(|&i| results[i].within_noise)
        .collect();
    within.sort_by_key(|&i| order(i));
    if within.len() < 2 {
        return cv_choice;
    }
    // σ maps of every candidate that can serve as a reference.
    let grids: Vec<Option<Vec<RefGrid>>> = within
        .iter()
        .map(|&i| {
            uncertainty::covariance(&fits[i]).map(|cov| {
                sizes
                    .iter()
                    .enumerate()
                    .map(|(c, &(w, h))| ref_grid(&fits[i], &cov, c, w, h))
                    .collect()
            })
        })
        .collect();
    let mut chosen = None;
    for (a, &i) in within.iter().enumerate() {
        let checks: Vec<ProjectionCheck> = within
            .iter()
            .enumerate()
            .skip(a + 1)
            .filter_map(|(b, &j)| {
                grids[b]
                    .as_ref()
                    .map(|g| projection_check(&fits[j], g, &fits[i]))
            })
            .collect();
        let consistent = checks.iter().all(|c| c.consistent);
        if consistent && chosen.is_none() {
            chosen = Some(i);
        }
        results[i].projection_consistent = Some(consistent);
        results[i].projection = checks;
    }
    let chosen = chosen.unwrap_or(cv_choice);
    for (i, r) in results.iter_mut().enumerate() {
        r.chosen = i == chosen;
    }
    chosen
}
