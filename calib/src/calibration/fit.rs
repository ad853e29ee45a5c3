//! Fitting one lens model: the recipe (seed → geometry-only pre-solve → + intrinsics core →
//! expand to the target model → full solve with outlier rejection → optional board warp),
//! with mis-seeded views detected and re-seeded rather than discarded.

use std::time::Instant;

use serde::Serialize;

use super::CalibrateOptions;
use crate::dataset::Dataset;
use crate::lens::{splined, Lens, LensModelKind, SplinedConfig};
use crate::problem::{self, Config, ExtrinsicPrior, IntrinsicPrior, Measurements, State};
use crate::seed::{self, PoseView};
use crate::solve::{self, LmOptions, SolveReport};

/// A view whose pre-solve RMS exceeds this multiple of the median view RMS (and
/// [`MISSEED_MIN_PX`]) is treated as mis-seeded: mrcal's recipe keeps such a view at a wrong
/// local minimum (a board 128° off in mono_opencv8) and later throws its corners away.
const MISSEED_RMS_FACTOR: f64 = 5.0;

/// ... and only if its RMS is above this many pixels (noise-level views are never re-seeded).
const MISSEED_MIN_PX: f64 = 2.0;

/// The datasheet focal is 3–10 % off (FORMAT.md); a pre-solve that moves it by more than
/// this is sliding along the focal–distance degeneracy (ext_frontoparallel: f → 62 px).
const FOCAL_SLIDE_FRAC: f64 = 0.3;

/// A re-seeded pose must cut the view's RMS to this fraction to be taken.
const RESEED_GAIN: f64 = 0.5;

/// Huber threshold (px) during the pre-solves and the first full solve: gross outliers
/// (±20 px) get linear, not quadratic, influence while 0.3 px noise stays quadratic.
const PRESOLVE_HUBER_PX: f64 = 2.0;

/// For a 2-D Gaussian residual, |r|²/σ² ~ χ²(2); median(χ²₂) = 2 ln 2. Used to estimate σ
/// robustly from the median squared residual norm.
const CHI2_2_MEDIAN: f64 = 2.0 * std::f64::consts::LN_2;

/// Rejection threshold on |r|²/σ²: the χ²(2) quantile at 1 − 1e-6, `−2 ln(1e-6)` = 27.6
/// (|r| > 5.3σ). With ~10⁴ clean corners it rejects one clean corner in ~100 datasets.
pub const OUTLIER_CHI2_2: f64 = 27.631021115928547;

/// Floor of the σ used for rejection (px): the best corner detectors measured here reach
/// 0.015 px RMS, so residuals below ~5×0.01 px are never evidence of an outlier (noise-free
/// data would otherwise reject round-off).
const OUTLIER_MIN_SIGMA_PX: f64 = 0.01;

/// A view may lose at most this fraction of its corners to rejection: more means the view,
/// not its corners, is wrong (mis-seeded) and it is re-seeded instead.
const VIEW_MAX_REJECT_FRAC: f64 = 0.3;

/// After the pre-solve and re-seeding, a view of a frame that other cameras also saw, whose RMS
/// is still above this multiple of the median view RMS and [`INCONSISTENT_MIN_PX`], contradicts
/// them: its corner ids are shifted (a partial board numbered from the wrong edge) or its
/// image belongs to another frame. Re-seeding cannot fix that, and keeping it wrecks the shared
/// board pose, so the view is excluded and reported.
const INCONSISTENT_RMS_FACTOR: f64 = 20.0;

/// ... and only above this RMS (px): a whole-square id shift gives tens of pixels.
const INCONSISTENT_MIN_PX: f64 = 10.0;

/// Rejection passes (each followed by a re-solve) before giving up on a stable inlier set.
const MAX_OUTLIER_PASSES: usize = 6;

/// Likelihood-ratio threshold for keeping the 2-parameter board warp: χ²(2) at 1 − 1e-3.
const WARP_CHI2_2: f64 = 13.815510557964274;

/// The warp is only tried with at least this many frames: with fewer, a bowed board and
/// lens distortion are confounded (ext_3frames "finds" a 0.25 mm bow that is not there).
const MIN_FRAMES_FOR_WARP: usize = 10;

/// Field over which a KB4 seed is fitted to a stereographic pre-solve (rad, ≈ 75°: the
/// widest field in the benchmark, mono_fisheye's 150° HFOV).
const KB4_SEED_THETA_MAX_RAD: f64 = 1.3;

/// The pre-solves only position the poses for the full model (their lens is the wrong
/// model anyway): stop at a 0.1 % cost change.
const PRESOLVE_COST_RTOL: f64 = 1e-2;

/// Relative cost change that ends the intermediate (pre-final) stages.
const INTERMEDIATE_COST_RTOL: f64 = 1e-5;

/// σ of the weak prior on the rational denominator terms k4..k6 (OPENCV8/12). Negligible
/// against well-constrained data (hugedistortion's k4 = 0.7 is pinned by its corners to
/// ~1e-3, so the bias is < 1e-6) but it stops the drift along the 0/0 valley where the data
/// cannot separate numerator from denominator (array8_4x2 camera 4 drifted to k1 ≈ k4 ≈ −1.2
/// with σ = 1).
const RATIONAL_PRIOR_SIGMA: f64 = 0.1;

/// The stronger prior used when a fit lands on the 0/0 degeneracy (see [`rational_ok`]).
const RATIONAL_GUARD_SIGMA: f64 = 0.05;

/// The rational model is degenerate when numerator or denominator of the radial factor comes
/// closer to zero than this anywhere up to [`RATIONAL_CHECK_RADIUS_FACTOR`] × the largest
/// observed radius (OpenCV's fit on mono_pinhole reached 0 at r ≈ 0.6).
const RATIONAL_MIN_FACTOR: f64 = 0.2;

/// How far beyond the observed field the rational factor is checked.
const RATIONAL_CHECK_RADIUS_FACTOR: f64 = 1.2;

/// Floor of the pixel noise σ that priors are expressed against (px): the datasets store
/// corners to 0.001 px, i.e. 0.0003 px RMS quantisation.
const MIN_PRIOR_PIXEL_SIGMA: f64 = 1e-3;

/// One stage of a fit.
#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    pub stage: String,
    #[serde(flatten)]
    pub solve: SolveReport,
    pub rms_px: f64,
}

/// The outcome of fitting one model.
#[derive(Clone, Debug)]
pub struct Fit {
    pub kind: LensModelKind,
    pub state: State,
    pub cfg: Config,
    pub meas: Measurements,
    pub stages: Vec<StageReport>,
    /// Views re-seeded after the pre-solve (observation indices).
    pub reseeded_views: Vec<usize>,
    /// Views excluded as inconsistent with the other cameras (observation indices).
    pub dropped_views: Vec<usize>,
    /// Rejected corners.
    pub n_outliers: usize,
    /// Views that kept their corners because rejection would have emptied them.
    pub protected_views: Vec<usize>,
    pub warp_used: bool,
    /// The χ² statistic of the warp test (None when not tested).
    pub warp_chi2: Option<f64>,
    /// The warp's held-out test ([`warp_heldout`]; None when the χ² test already rejected
    /// the warp or it was not tested).
    pub warp_heldout: Option<WarpHeldout>,
    /// The rational-denominator guard fired.
    pub rational_guarded: bool,
    pub seconds: f64,
}

impl Fit {
    /// Per-coordinate RMS of inlier residuals (px).
    pub fn rms_px(&self) -> f64 {
        rms(&self.state, &self.cfg, &self.meas)
    }

    /// Noise variance per coordinate from the residuals, `cost / (m − n)`.
    pub fn sigma2(&self) -> f64 {
        let m = 2 * self.meas.num_inliers();
        let layout = problem::Layout::new(&self.state, &self.cfg);
        let n_free = layout.free.iter().filter(|&&f| f).count()
            + if self.cfg.optimize_frames {
                6 * self.state.rt_rig_from_board.len()
            } else {
                0
            };
        let data_cost = data_cost(&self.state, &self.cfg, &self.meas);
        data_cost / (m.saturating_sub(n_free).max(1)) as f64
    }
}

/// Σ|r|² over inliers (no priors, no robust loss).
pub fn data_cost(state: &State, cfg: &Config, meas: &Measurements) -> f64 {
    let plain = Config {
        huber_px: None,
        extrinsic_priors: vec![None; cfg.extrinsic_priors.len()],
        intrinsic_priors: Vec::new(),
        ..cfg.clone()
    };
    problem::cost(state, &plain, meas)
}

fn rms(state: &State, cfg: &Config, meas: &Measurements) -> f64 {
    let n = meas.num_inliers().max(1);
    (data_cost(state, cfg, meas) / (2 * n) as f64).sqrt()
}

/// Per-observation RMS (px) over its inlier corners; points that fail to project count as
/// 1e4 px.
fn view_rms(state: &State, cfg: &Config, meas: &Measurements) -> Vec<f64> {
    let res = problem::residuals(state, cfg, meas);
    meas.obs
        .iter()
        .zip(&res)
        .map(|(o, r)| {
            let mut s = 0.0;
            let mut n = 0;
            for (k, rk) in r.iter().enumerate() {
                if !o.inlier[k] {
                    continue;
                }
                n += 1;
                s += match rk {
                    Some(r) => r[0] * r[0] + r[1] * r[1],
                    None => 1e8,
                };
            }
            (s / (2 * n.max(1)) as f64).sqrt()
        })
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The model-independent start: seed + pre-solves + re-seeding. Shared by every candidate
/// of the model ladder.
#[derive(Clone, Debug)]
pub struct Presolved {
    pub state: State,
    pub meas: Measurements,
    pub stages: Vec<StageReport>,
    pub reseeded_views: Vec<usize>,
    /// Views excluded as inconsistent with the other cameras (observation indices).
    pub dropped_views: Vec<usize>,
    pub seed_kind: LensModelKind,
    pub prior_pixel_sigma: f64,
    /// The dataset states its noise (then priors use it as is).
    pub noise_given: bool,
    pub seconds: f64,
}

fn base_config(ds: &Dataset, state: &State, opts: &CalibrateOptions) -> Config {
    let mut cfg = Config::all_free(state);
    cfg.intrinsics_group = intrinsics_groups(ds, opts);
    cfg.free_intrinsics = state
        .lenses
        .iter()
        .map(|l| vec![true; l.params.len()])
        .collect();
    if let (true, Some(rp)) = (opts.use_rig_prior, &opts.rig_prior) {
        for c in 1..ds.cameras.len() {
            cfg.extrinsic_priors[c] = super::rig_prior::extrinsic_prior(ds, rp, c);
        }
    } else if opts.use_rig_prior {
        if let Some(tol) = ds.rig_tolerance {
            for (c, spec) in ds.cameras.iter().enumerate().skip(1) {
                if let Some(nominal) = spec.nominal_rt_cam_from_rig {
                    // Uniform ±a has σ = a/√3 (FORMAT.md: the displacement is uniform).
                    cfg.extrinsic_priors[c] = Some(ExtrinsicPrior {
                        nominal,
                        sigma_rot_rad: tol.rot_deg.to_radians() / 3f64.sqrt(),
                        sigma_centre_m: tol.trans_mm * 1e-3 / 3f64.sqrt(),
                    });
                }
            }
        }
    }
    cfg
}

/// Camera → intrinsics group. With `share_intrinsics`, cameras with the same imager size and
/// focal estimate share one lens.
pub fn intrinsics_groups(ds: &Dataset, opts: &CalibrateOptions) -> Vec<usize> {
    if !opts.share_intrinsics {
        return (0..ds.cameras.len()).collect();
    }
    let mut keys: Vec<(u32, u32, u64)> = Vec::new();
    ds.cameras
        .iter()
        .map(|c| {
            let key = (c.image_width, c.image_height, c.focal_estimate_px.to_bits());
            match keys.iter().position(|k| *k == key) {
                Some(g) => g,
                None => {
                    keys.push(key);
                    keys.len() - 1
                }
            }
        })
        .collect()
}

fn stage(
    name: &str,
    state: &State,
    cfg: &Config,
    meas: &Measurements,
    lm: &LmOptions,
    stages: &mut Vec<StageReport>,
) -> State {
    let (s, rep) = solve::solve(state, cfg, meas, lm);
    push_stage(name, s, rep, cfg, meas, stages)
}

/// [`stage`] for a solve that continues from the previous stage's optimum of a nearly equal
/// problem (freed terms, a changed inlier set, the warp): LM starts at the damping the
/// previous stage ended with (never above `lm.initial_lambda`). From the default start the
/// damping shrinks by only 3× per accepted step, so a start that is already at the optimum
/// spent 4–6 damping-limited iterations creeping the last 1e-7 of the cost.
fn stage_warm(
    name: &str,
    state: &State,
    cfg: &Config,
    meas: &Measurements,
    lm: &LmOptions,
    stages: &mut Vec<StageReport>,
) -> State {
    let mut warm = lm.clone();
    if let Some(prev) = stages.last() {
        if prev.solve.final_lambda.is_finite() {
            warm.initial_lambda = prev.solve.final_lambda.min(lm.initial_lambda);
        }
    }
    let (s, rep) = solve::solve(state, cfg, meas, &warm);
    push_stage(name, s, rep, cfg, meas, stages)
}

fn push_stage(
    name: &str,
    s: State,
    rep: SolveReport,
    cfg: &Config,
    meas: &Measurements,
    stages: &mut Vec<StageReport>,
) -> State {
    stages.push(StageReport {
        stage: name.to_string(),
        rms_px: rms(&s, cfg, meas),
        solve: rep,
    });
    s
}

/// Re-seeds views whose RMS is far above the rest: tries the mirrored pose, the pose from
/// another camera of the same frame, and a fresh homography through the current lens; keeps
/// whichever refines best. Returns the re-seeded observation indices.
fn reseed_bad_views(state: &mut State, cfg: &Config, meas: &Measurements) -> Vec<usize> {
    let rms_v = view_rms(state, cfg, meas);
    let mut sorted = rms_v.clone();
    let med = median(&mut sorted);
    let limit = (MISSEED_RMS_FACTOR * med).max(MISSEED_MIN_PX);
    let mut out = Vec::new();
    for (k, o) in meas.obs.iter().enumerate() {
        if rms_v[k] <= limit {
            continue;
        }
        let c = o.camera;
        let lens = state.lenses[cfg.intrinsics_group[c]].clone();
        let cam_from_rig = state.rt_cam_from_rig[c];
        let views = [PoseView {
            lens: &lens,
            cam_from_rig,
            points: o.points.clone(),
        }];
        let current = state.rt_rig_from_board[o.frame];
        let cam_from_board = cam_from_rig.compose(&current);
        let mut cands = vec![
            current,
            cam_from_rig
                .inverse()
                .compose(&seed::mirror_pose(&cam_from_board, &meas.board)),
        ];
        if let Some((p, _)) = seed::seed_view_pose(&lens, &meas.board, &o.points) {
            cands.push(cam_from_rig.inverse().compose(&p));
        }
        let best = cands
            .into_iter()
            .map(|init| seed::refine_board_pose(&meas.board, state.warp, &views, init))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((pose, r)) = best {
            // Refining one view alone always lowers its own RMS a little; only a new basin
            // (a different pose, not a polish of the same one) counts as a re-seed.
            if r < RESEED_GAIN * rms_v[k] {
                state.rt_rig_from_board[o.frame] = pose;
                out.push(k);
            }
        }
    }
    out
}

/// [`reseed_bad_views`], kept only when it lowers the joint cost (a view refined alone
/// can move away from what the other views of its frame say).
fn reseed_checked(state: &mut State, cfg: &Config, meas: &Measurements) -> Vec<usize> {
    let before = state.clone();
    let c0 = problem::cost(state, cfg, meas);
    let r = reseed_bad_views(state, cfg, meas);
    if r.is_empty() || problem::cost(state, cfg, meas) >= c0 {
        *state = before;
        return Vec::new();
    }
    r
}

/// Seeds and pre-solves (geometry only, then + intrinsics core) with the seed lens.
pub fn presolve(ds: &Dataset, opts: &CalibrateOptions) -> Presolved {
    let t0 = Instant::now();
    let groups = intrinsics_groups(ds, opts);
    let ngroups = groups.iter().max().map_or(0, |m| m + 1);
    let cam_lenses: Vec<Lens> = ds
        .cameras
        .iter()
        .map(|c| seed::seed_lens(c.image_width, c.image_height, c.focal_estimate_px))
        .collect();
    let seed_kind = cam_lenses[0].kind;
    // All cameras seed through the same model kind, so groups stay consistent.
    let cam_lenses: Vec<Lens> = cam_lenses
        .into_iter()
        .map(|mut l| {
            l.kind = seed_kind;
            l
        })
        .collect();
    let views = seed::seed_all_views(ds, &cam_lenses);
    let mut group_lenses = vec![cam_lenses[0].clone(); ngroups];
    for (c, &g) in groups.iter().enumerate() {
        group_lenses[g] = cam_lenses[c].clone();
    }
    let mut state = seed::seed_state(ds, &group_lenses, &views);
    let mut meas = Measurements::from_dataset(ds);
    let mut cfg = base_config(ds, &state, opts);
    cfg.huber_px = Some(PRESOLVE_HUBER_PX);
    cfg.free_intrinsics = state
        .lenses
        .iter()
        .map(|l| vec![false; l.params.len()])
        .collect();
    let mut stages = Vec::new();
    let lm = LmOptions {
        max_iterations: opts.lm.max_iterations.min(50),
        cost_rtol: PRESOLVE_COST_RTOL,
        ..opts.lm.clone()
    };
    state = stage("presolve_geometry", &state, &cfg, &meas, &lm, &mut stages);
    let mut reseeded = reseed_checked(&mut state, &cfg, &meas);
    if !reseeded.is_empty() {
        state = stage(
            "presolve_geometry_reseeded",
            &state,
            &cfg,
            &meas,
            &lm,
            &mut stages,
        );
    }
    cfg.free_intrinsics = state
        .lenses
        .iter()
        .map(|l| vec![!opts.lock_intrinsics_core; l.params.len()])
        .collect();
    let before_core = state.clone();
    state = stage("presolve_core", &state, &cfg, &meas, &lm, &mut stages);
    let slid = state.lenses.iter().zip(&before_core.lenses).any(|(a, b)| {
        (a.params[0] / b.params[0] - 1.0).abs() > FOCAL_SLIDE_FRAC
            || (a.params[1] / b.params[1] - 1.0).abs() > FOCAL_SLIDE_FRAC
    });
    if slid {
        // The focal slid down the focal–distance degeneracy (fronto-parallel boards):
        // keep the datasheet focal for the pre-solve, let the full model decide.
        state = before_core;
        for f in cfg.free_intrinsics.iter_mut() {
            f[0] = false;
            f[1] = false;
        }
        state = stage(
            "presolve_core_focal_locked",
            &state,
            &cfg,
            &meas,
            &lm,
            &mut stages,
        );
    }
    let again = reseed_checked(&mut state, &cfg, &meas);
    if !again.is_empty() {
        state = stage(
            "presolve_core_reseeded",
            &state,
            &cfg,
            &meas,
            &lm,
            &mut stages,
        );
        reseeded.extend(again);
    }
    let dropped = exclude_inconsistent_views(&state, &cfg, &mut meas);
    if !dropped.is_empty() {
        state = stage(
            "presolve_inconsistent_views_excluded",
            &state,
            &cfg,
            &meas,
            &lm,
            &mut stages,
        );
    }
    let prior_pixel_sigma = match ds.noise_px_stdev {
        Some(s) => s,
        None => robust_sigma(&state, &cfg, &meas),
    }
    .max(MIN_PRIOR_PIXEL_SIGMA);
    Presolved {
        state,
        meas,
        stages,
        reseeded_views: reseeded,
        dropped_views: dropped,
        seed_kind,
        prior_pixel_sigma,
        noise_given: ds.noise_px_stdev.is_some(),
        seconds: t0.elapsed().as_secs_f64(),
    }
}

/// Excludes views whose residuals contradict the other views of their frame (see
/// [`INCONSISTENT_RMS_FACTOR`]); returns their observation indices.
fn exclude_inconsistent_views(state: &State, cfg: &Config, meas: &mut Measurements) -> Vec<usize> {
    let rms = view_rms(state, cfg, meas);
    let mut sorted = rms.clone();
    let med = median(&mut sorted);
    let limit = (INCONSISTENT_RMS_FACTOR * med).max(INCONSISTENT_MIN_PX);
    let mut views_per_frame = std::collections::HashMap::new();
    for o in &meas.obs {
        *views_per_frame.entry(o.frame).or_insert(0usize) += 1;
    }
    let mut dropped = Vec::new();
    for (k, o) in meas.obs.iter_mut().enumerate() {
        // A view alone in its frame has its own board pose: nothing to contradict.
        if rms[k] > limit && views_per_frame.get(&o.frame).copied().unwrap_or(0) > 1 {
            o.excluded = true;
            o.inlier = vec![false; o.points.len()];
            if let Some(n) = views_per_frame.get_mut(&o.frame) {
                *n -= 1;
            }
            dropped.push(k);
        }
    }
    dropped
}

/// [`robust_sigma`] of a fit's state (all corners, inliers or not).
pub fn robust_sigma_of(fit: &Fit) -> f64 {
    robust_sigma(&fit.state, &fit.cfg, &fit.meas)
}

/// σ per coordinate from the median squared residual norm over all corners (robust to a
/// minority of outliers).
fn robust_sigma(state: &State, cfg: &Config, meas: &Measurements) -> f64 {
    let mut s2: Vec<f64> = problem::residuals(state, cfg, meas)
        .iter()
        .flatten()
        .flatten()
        .map(|r| r[0] * r[0] + r[1] * r[1])
        .collect();
    (median(&mut s2) / CHI2_2_MEDIAN).sqrt()
}

/// Converts a lens to another model: core copied, distortion zero.
pub fn expand_lens(lens: &Lens, kind: LensModelKind) -> Lens {
    if kind == LensModelKind::Kb4 && lens.kind == LensModelKind::Stereographic {
        // KB4's θ_d fitted to the stereographic 2·tan(θ/2) over a 75° field.
        if let Ok(l) = lens.to_kb4_seed(KB4_SEED_THETA_MAX_RAD) {
            return l;
        }
    }
    let mut params = vec![0.0; kind.num_params()];
    params[..4].copy_from_slice(&lens.params[..4]);
    if lens.kind == kind {
        params.copy_from_slice(&lens.params);
    }
    Lens { kind, params }
}

fn rational_indices(kind: LensModelKind) -> &'static [usize] {
    match kind {
        LensModelKind::OpenCv8 | LensModelKind::OpenCv12 => &[9, 10, 11],
        _ => &[],
    }
}

/// `false` when a rational lens's numerator or denominator approaches zero inside the
/// checked field (the 0/0 degeneracy).
pub fn rational_ok(lens: &Lens, max_r2: f64) -> bool {
    if rational_indices(lens.kind).is_empty() {
        return true;
    }
    let p = &lens.params;
    let steps = 64;
    let rmax2 = max_r2 * RATIONAL_CHECK_RADIUS_FACTOR * RATIONAL_CHECK_RADIUS_FACTOR;
    (0..=steps).all(|i| {
        let r2 = rmax2 * i as f64 / steps as f64;
        let num = 1.0 + p[4] * r2 + p[5] * r2 * r2 + p[8] * r2 * r2 * r2;
        let den = 1.0 + p[9] * r2 + p[10] * r2 * r2 + p[11] * r2 * r2 * r2;
        num > RATIONAL_MIN_FACTOR && den > RATIONAL_MIN_FACTOR
    })
}

/// Largest observed normalised radius² (x/z)² + (y/z)² per camera (inliers).
fn max_r2_per_group(state: &State, cfg: &Config, meas: &Measurements) -> Vec<f64> {
    let mut out = vec![0.0f64; state.lenses.len()];
    for o in &meas.obs {
        let g = cfg.intrinsics_group[o.camera];
        let cf = state.rt_cam_from_rig[o.camera].compose(&state.rt_rig_from_board[o.frame]);
        for &(j, _) in &o.points {
            let p = cf.transform(glam::DVec3::from(meas.board.point(j, state.warp)));
            if p.z > 0.0 {
                out[g] = out[g].max((p.x * p.x + p.y * p.y) / (p.z * p.z));
            }
        }
    }
    out
}

/// Rejects outliers by the χ² threshold (σ estimated robustly each pass), protecting whole
/// views; returns (n rejected, protected views).
fn reject_outliers(state: &State, cfg: &Config, meas: &mut Measurements) -> (usize, Vec<usize>) {
    let sigma = robust_sigma(state, cfg, meas).max(OUTLIER_MIN_SIGMA_PX);
    let thr = OUTLIER_CHI2_2 * sigma * sigma;
    let mut n = 0;
    let mut protected = Vec::new();
    let res = problem::residuals(state, cfg, meas);
    for (k, (o, r)) in meas.obs.iter_mut().zip(&res).enumerate() {
        if o.excluded {
            continue;
        }
        let flags: Vec<bool> = r
            .iter()
            .map(|rk| match rk {
                Some(r) => r[0] * r[0] + r[1] * r[1] <= thr,
                None => false,
            })
            .collect();
        let rejected = flags.iter().filter(|&&f| !f).count();
        if rejected as f64 > VIEW_MAX_REJECT_FRAC * o.points.len() as f64 {
            protected.push(k);
            o.inlier = vec![true; o.points.len()];
        } else {
            n += rejected;
            o.inlier = flags;
        }
    }
    (n, protected)
}

/// Rejection passes to a stable inlier set (each re-solves), or one plain solve when
/// rejection is off. Returns (rejected corners, protected views).
fn outlier_passes(
    state: &mut State,
    cfg: &Config,
    meas: &mut Measurements,
    opts: &CalibrateOptions,
    lm: &LmOptions,
    stages: &mut Vec<StageReport>,
    label: &str,
) -> (usize, Vec<usize>) {
    if !opts.outlier_rejection {
        *state = stage(&format!("{label}_plain"), state, cfg, meas, lm, stages);
        return (0, Vec::new());
    }
    let (mut n_out, mut protected) = (0, Vec::new());
    for pass in 0..opts.max_outlier_passes.clamp(1, MAX_OUTLIER_PASSES) {
        let before: Vec<Vec<bool>> = meas.obs.iter().map(|o| o.inlier.clone()).collect();
        let (n, p) = reject_outliers(state, cfg, meas);
        n_out = n;
        if !p.is_empty() {
            // Views that would lose most corners are wrong as a whole: re-seed them.
            let _ = reseed_bad_views(state, cfg, meas);
        }
        protected = p;
        let changed = meas.obs.iter().zip(&before).any(|(o, b)| o.inlier != *b);
        *state = stage_warm(
            &format!("{label}_outlier_pass{}", pass + 1),
            state,
            cfg,
            meas,
            lm,
            stages,
        );
        if !changed {
            break;
        }
    }
    (n_out, protected)
}

/// If a rational lens sits on the 0/0 degeneracy, restarts it from `expanded` under the
/// stronger prior (robust solve). Returns whether it fired.
fn guard_rational(
    state: &mut State,
    cfg: &mut Config,
    meas: &Measurements,
    expanded: &State,
    lm: &LmOptions,
    stages: &mut Vec<StageReport>,
) -> bool {
    let r2 = max_r2_per_group(state, cfg, meas);
    let bad: Vec<usize> = (0..state.lenses.len())
        .filter(|&g| !rational_ok(&state.lenses[g], r2[g]))
        .collect();
    if bad.is_empty() {
        return false;
    }
    for p in cfg.intrinsic_priors.iter_mut() {
        if bad.contains(&p.group) {
            p.sigma = RATIONAL_GUARD_SIGMA;
        }
    }
    // Distortion near zero is always inside the valid region: restart the bad lenses there.
    for &g in &bad {
        state.lenses[g] = expanded.lenses[g].clone();
    }
    let mut c = cfg.clone();
    c.huber_px = Some(PRESOLVE_HUBER_PX);
    *state = stage("rational_guard_robust", state, &c, meas, lm, stages);
    true
}

/// Largest angle off the optical axis (radians) of any inlier corner, per intrinsics group.
fn max_theta_per_group(state: &State, cfg: &Config, meas: &Measurements) -> Vec<f64> {
    let mut out = vec![0.0f64; state.lenses.len()];
    for o in &meas.obs {
        let g = cfg.intrinsics_group[o.camera];
        let cf = state.rt_cam_from_rig[o.camera].compose(&state.rt_rig_from_board[o.frame]);
        for (k, &(j, _)) in o.points.iter().enumerate() {
            if !o.inlier[k] {
                continue;
            }
            let p = cf.transform(glam::DVec3::from(meas.board.point(j, state.warp)));
            let theta = (p.x * p.x + p.y * p.y).sqrt().atan2(p.z);
            if theta.is_finite() {
                out[g] = out[g].max(theta);
            }
        }
    }
    out
}

/// A splined lens reproducing a fitted KB4 lens: its core, and control values interpolating
/// KB4's `θ_d(θ) − 2 tan(θ/2)` radially, held constant past `theta_max_rad` (the observed
/// field: beyond it KB4 itself is extrapolating). A non-KB4 lens keeps its core with a zero
/// correction (exactly STEREOGRAPHIC).
pub fn splined_seed(lens: &Lens, cfg: SplinedConfig, theta_max_rad: f64) -> Lens {
    let kind = LensModelKind::SplinedStereographic(cfg);
    let mut params = lens.params[..4].to_vec();
    if lens.kind == LensModelKind::Kb4 {
        let k = [
            lens.params[4],
            lens.params[5],
            lens.params[6],
            lens.params[7],
        ];
        let theta_d = |th: f64| {
            let t = th * th;
            th * (1.0 + t * (k[0] + t * (k[1] + t * (k[2] + t * k[3]))))
        };
        params.extend(splined::fit_radial(&cfg, theta_d, theta_max_rad));
    } else {
        params.resize(cfg.num_params(), 0.0);
    }
    Lens { kind, params }
}

/// Fits the splined model mrcal's way: a full KB4 fit first (poses, inliers, warp decision),
/// its core kept and locked (the core is redundant with the spline: mrcal's docs and
/// `mrcal-calibrate-cameras` lock it), the control values seeded from KB4's radial profile
/// ([`splined_seed`]), then the control values and all poses solved with mrcal's
/// regularisation and the usual outlier passes.
fn fit_splined(ds: &Dataset, pre: &Presolved, sc: SplinedConfig, opts: &CalibrateOptions) -> Fit {
    let t0 = Instant::now();
    let base = fit_model(ds, pre, LensModelKind::Kb4, opts);
    let kind = LensModelKind::SplinedStereographic(sc);
    let theta_max = max_theta_per_group(&base.state, &base.cfg, &base.meas);
    let mut state = base.state.clone();
    state.lenses = state
        .lenses
        .iter()
        .zip(&theta_max)
        .map(|(l, &th)| splined_seed(l, sc, th))
        .collect();
    let mut cfg = base.cfg.clone();
    cfg.intrinsic_priors.clear();
    cfg.free_intrinsics = state
        .lenses
        .iter()
        .map(|l| {
            (0..l.params.len())
                .map(|i| i >= 4 && !opts.lock_distortion)
                .collect()
        })
        .collect();
    let mut meas = base.meas.clone();
    let mut stages = base.stages.clone();
    let lm = opts.lm.clone();
    cfg.huber_px = None;
    state = stage("splined", &state, &cfg, &meas, &lm, &mut stages);
    let (n_outliers, protected) = outlier_passes(
        &mut state,
        &cfg,
        &mut meas,
        opts,
        &lm,
        &mut stages,
        "splined",
    );
    Fit {
        kind,
        state,
        cfg,
        meas,
        stages,
        reseeded_views: base.reseeded_views,
        dropped_views: base.dropped_views,
        n_outliers,
        protected_views: protected,
        warp_used: base.warp_used,
        warp_chi2: base.warp_chi2,
        warp_heldout: base.warp_heldout.clone(),
        rational_guarded: false,
        seconds: t0.elapsed().as_secs_f64() + pre.seconds,
    }
}

/// A dense model's fit through its robust full solve (the stages every later step of
/// [`fit_model`] starts from).
struct RobustStart {
    state: State,
    cfg: Config,
    meas: Measurements,
    stages: Vec<StageReport>,
    /// The lens expanded to the target model, before the full solve (the rational guard's
    /// restart point).
    expanded: State,
    lm: LmOptions,
    lm_rough: LmOptions,
}

fn robust_start(
    ds: &Dataset,
    pre: &Presolved,
    kind: LensModelKind,
    opts: &CalibrateOptions,
) -> RobustStart {
    let mut stages = pre.stages.clone();
    let meas = pre.meas.clone();
    let mut state = pre.state.clone();
    state.lenses = state.lenses.iter().map(|l| expand_lens(l, kind)).collect();
    let mut cfg = base_config(ds, &state, opts);
    cfg.prior_pixel_sigma = pre.prior_pixel_sigma;
    let lens_lens: Vec<usize> = state.lenses.iter().map(|l| l.params.len()).collect();
    let free_for = |core: bool, dist: bool| -> Vec<Vec<bool>> {
        lens_lens
            .iter()
            .map(|&n| (0..n).map(|i| if i < 4 { core } else { dist }).collect())
            .collect()
    };
    let core_free = !opts.lock_intrinsics_core;
    let dist_free = !opts.lock_distortion;
    cfg.intrinsic_priors = (0..state.lenses.len())
        .flat_map(|g| {
            rational_indices(kind)
                .iter()
                .map(move |&param| IntrinsicPrior {
                    group: g,
                    param,
                    value: 0.0,
                    sigma: RATIONAL_PRIOR_SIGMA,
                })
        })
        .collect();
    let lm = opts.lm.clone();
    // Intermediate stages only need to get close; the final plain least-squares passes run
    // to `opts.lm.cost_rtol`.
    let lm_rough = LmOptions {
        cost_rtol: INTERMEDIATE_COST_RTOL.max(opts.lm.cost_rtol),
        ..opts.lm.clone()
    };
    if kind.is_wide() && kind != pre.seed_kind && kind.num_params() > 4 && dist_free {
        // Fisheye targets: intrinsics only, poses held, moves the new distortion terms to
        // where the data puts them first. (Not for the OPENCV family: with poses held at
        // the biased pre-solve, array8_4x2 then slid into a 2 %-focal local minimum; mrcal's
        // recipe goes straight to the full solve too.)
        let mut c = cfg.clone();
        c.free_intrinsics = free_for(core_free, true);
        c.optimize_extrinsics = false;
        c.optimize_frames = false;
        c.huber_px = Some(PRESOLVE_HUBER_PX);
        state = stage(
            "expand_intrinsics",
            &state,
            &c,
            &meas,
            &lm_rough,
            &mut stages,
        );
    }
    let expanded = state.clone();
    cfg.free_intrinsics = free_for(core_free, dist_free);
    cfg.optimize_extrinsics = !opts.lock_extrinsics;
    cfg.huber_px = Some(PRESOLVE_HUBER_PX);
    if !rational_indices(kind).is_empty() && dist_free {
        // Rational terms held at 0 first: the polynomial model gets close to the optimum
        // before the denominator can wander along the 0/0 valley (without this step
        // array8_4x2 took 79 iterations into a degenerate local minimum).
        let mut c = cfg.clone();
        for f in c.free_intrinsics.iter_mut() {
            for &i in rational_indices(kind) {
                f[i] = false;
            }
        }
        state = stage(
            "full_robust_polynomial",
            &state,
            &c,
            &meas,
            &lm_rough,
            &mut stages,
        );
    }
    state = if !rational_indices(kind).is_empty() && dist_free {
        stage_warm("full_robust", &state, &cfg, &meas, &lm_rough, &mut stages)
    } else {
        stage("full_robust", &state, &cfg, &meas, &lm_rough, &mut stages)
    };
    if !pre.noise_given {
        cfg.prior_pixel_sigma = robust_sigma(&state, &cfg, &meas).max(MIN_PRIOR_PIXEL_SIGMA);
    }
    RobustStart {
        state,
        cfg,
        meas,
        stages,
        expanded,
        lm,
        lm_rough,
    }
}

/// Fits `kind` starting from a pre-solve.
pub fn fit_model(
    ds: &Dataset,
    pre: &Presolved,
    kind: LensModelKind,
    opts: &CalibrateOptions,
) -> Fit {
    if let Some(sc) = kind.splined() {
        return fit_splined(ds, pre, sc, opts);
    }
    let t0 = Instant::now();
    let RobustStart {
        mut state,
        mut cfg,
        mut meas,
        mut stages,
        expanded,
        lm,
        lm_rough,
    } = robust_start(ds, pre, kind, opts);
    let mut rational_guarded = false;
    if guard_rational(
        &mut state,
        &mut cfg,
        &meas,
        &expanded,
        &lm_rough,
        &mut stages,
    ) {
        rational_guarded = true;
    }
    cfg.huber_px = None;
    let (mut n_outliers, mut protected) =
        outlier_passes(&mut state, &cfg, &mut meas, opts, &lm, &mut stages, "full");
    if guard_rational(
        &mut state,
        &mut cfg,
        &meas,
        &expanded,
        &lm_rough,
        &mut stages,
    ) {
        rational_guarded = true;
        cfg.huber_px = None;
        (n_outliers, protected) = outlier_passes(
            &mut state,
            &cfg,
            &mut meas,
            opts,
            &lm,
            &mut stages,
            "guarded",
        );
    }
    // Board warp.
    let mut warp_used = false;
    let mut warp_chi2 = None;
    let mut warp_heldout_test = None;
    if opts.warp == WarpMode::On
        || (opts.warp == WarpMode::Auto && state.rt_rig_from_board.len() >= MIN_FRAMES_FOR_WARP)
    {
        let mut cw = cfg.clone();
        cw.optimize_warp = true;
        let sw = stage_warm("warp", &state, &cw, &meas, &lm, &mut stages);
        let fit0 = Fit {
            kind,
            state: state.clone(),
            cfg: cfg.clone(),
            meas: meas.clone(),
            stages: Vec::new(),
            reseeded_views: Vec::new(),
            dropped_views: Vec::new(),
            n_outliers,
            protected_views: Vec::new(),
            warp_used: false,
            warp_chi2: None,
            warp_heldout: None,
            rational_guarded,
            seconds: 0.0,
        };
        let s2 = fit0.sigma2().max(f64::MIN_POSITIVE);
        let chi2 = (data_cost(&state, &cfg, &meas) - data_cost(&sw, &cw, &meas)) / s2;
        warp_chi2 = Some(chi2);
        // A significant χ² is necessary, not sufficient: the warp must also predict frames
        // it was not fitted to (see [`warp_heldout`]).
        let keep = opts.warp == WarpMode::On
            || (chi2 > WARP_CHI2_2 && {
                let fitw = Fit {
                    state: sw.clone(),
                    cfg: cw.clone(),
                    warp_used: true,
                    ..fit0.clone()
                };
                let h = warp_heldout(&fit0, &fitw, opts);
                let k = h.supported;
                warp_heldout_test = Some(h);
                k
            });
        if keep {
            warp_used = true;
            state = sw;
            cfg = cw;
            // Corners rejected under the flat-board model may be fine with the warp.
            (n_outliers, protected) =
                outlier_passes(&mut state, &cfg, &mut meas, opts, &lm, &mut stages, "warp");
        }
    }
    Fit {
        kind,
        state,
        cfg,
        meas,
        stages,
        reseeded_views: pre.reseeded_views.clone(),
        dropped_views: pre.dropped_views.clone(),
        n_outliers,
        protected_views: protected,
        warp_used,
        warp_chi2,
        warp_heldout: warp_heldout_test,
        rational_guarded,
        seconds: t0.elapsed().as_secs_f64() + pre.seconds,
    }
}

/// Folds of the warp's held-out test: the ladder's cross-validation folds.
const WARP_HELDOUT_MIN_FOLDS: usize = 2;

/// The warp is kept only when its held-out gain is this many paired standard errors above 0
/// (one-sided 0.1 %, the level of every other test of the ladder, [`WARP_CHI2_2`] included).
pub const WARP_HELDOUT_Z: f64 = 3.090_232_306_167_813_6;

/// The board warp's held-out test: what keeping it gains on frames it was not fitted to.
#[derive(Clone, Debug, Serialize)]
pub struct WarpHeldout {
    pub folds: usize,
    /// Held-out RMS per coordinate (px), flat board and warped.
    pub flat_rms_px: f64,
    pub warp_rms_px: f64,
    /// Mean over held-out frames of (flat − warped) per-frame MSE (px²) and its standard error.
    pub gain_mse: f64,
    pub gain_se: f64,
    /// `gain_mse > WARP_HELDOUT_Z · gain_se`.
    pub supported: bool,
}

/// Cross-validates the warp: `flat` and `warped` (the same fit with the warp free) are refitted
/// on the other folds of frames and scored on each held-out frame (its board pose solved with
/// the cameras and the warp as trained), on the same corners. The χ² test measures the warp
/// against the residuals it was fitted to, with σ from the same fit; corner errors on real
/// images are not independent Gaussians (a detector's bias repeats along a board edge), and a
/// bow can then soak up what is a lens or detector error rather than the board's shape. A real
/// bow is the same board in every frame, so it predicts held-out frames; a fitted-to-noise
/// one does not.
pub fn warp_heldout(flat: &Fit, warped: &Fit, opts: &CalibrateOptions) -> WarpHeldout {
    let mask: Vec<Vec<bool>> = flat.meas.obs.iter().map(|o| o.inlier.clone()).collect();
    let folds = opts.cv_folds.max(WARP_HELDOUT_MIN_FOLDS);
    let (rf, pf, _) = crate::model_select::cross_validate(flat, &mask, folds, &opts.lm);
    let (rw, pw, _) = crate::model_select::cross_validate(warped, &mask, folds, &opts.lm);
    let (d, se) = crate::model_select::paired(&pf, &pw);
    WarpHeldout {
        folds,
        flat_rms_px: rf,
        warp_rms_px: rw,
        gain_mse: d,
        gain_se: se,
        supported: d > WARP_HELDOUT_Z * se,
    }
}

/// A dense rung fitted for the model-selection screen: [`fit_model`]'s stages through the
/// robust full solve, then plain least squares on exactly the corners `mask` selects (views
/// the pre-solve excluded stay out). Its cost there is the smallest the rung can reach on
/// those corners, so a richer rung it is significantly worse than on them is one its full
/// fit (its own inliers, its warp decision) is significantly worse than too: the full fit
/// minimises a different cost, so on `mask` it can only do worse. No outlier passes and no
/// warp test: the warp is free whenever the full fit might keep it (a screened-out rung
/// reports the mask's rejections as its own).
pub fn fit_model_on_mask(
    ds: &Dataset,
    pre: &Presolved,
    kind: LensModelKind,
    opts: &CalibrateOptions,
    mask: &[Vec<bool>],
) -> Fit {
    let t0 = Instant::now();
    let RobustStart {
        state,
        mut cfg,
        mut meas,
        mut stages,
        lm,
        ..
    } = robust_start(ds, pre, kind, opts);
    let mut n_outliers = 0;
    for (o, m) in meas.obs.iter_mut().zip(mask) {
        if o.excluded {
            continue;
        }
        o.inlier = m.clone();
        n_outliers += m.iter().filter(|&&b| !b).count();
    }
    cfg.huber_px = None;
    // With the warp free whenever the full fit may use it: the minimum then bounds the full
    // fit's cost whichever way its warp test goes.
    cfg.optimize_warp = opts.warp == WarpMode::On
        || (opts.warp == WarpMode::Auto && state.rt_rig_from_board.len() >= MIN_FRAMES_FOR_WARP);
    let state = stage_warm("screen_common_mask", &state, &cfg, &meas, &lm, &mut stages);
    Fit {
        kind,
        state,
        meas,
        stages,
        reseeded_views: pre.reseeded_views.clone(),
        dropped_views: pre.dropped_views.clone(),
        n_outliers,
        protected_views: Vec::new(),
        warp_used: cfg.optimize_warp,
        warp_chi2: None,
        warp_heldout: None,
        rational_guarded: false,
        seconds: t0.elapsed().as_secs_f64() + pre.seconds,
        cfg,
    }
}

/// Whether to estimate the board warp.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WarpMode {
    /// Estimate it and keep it when the likelihood-ratio test says the data supports it.
    Auto,
    On,
    Off,
}
