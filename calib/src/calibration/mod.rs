//! The calibration recipe end to end: model ladder with cross-validated selection, outlier
//! rejection, board warp, rig priors, uncertainty, the `calibration.json` report and the
//! per-camera `.cameramodel` files.
//!
//! Rig priors: the dataset's `nominal_rt_cam_from_rig` / `rig_tolerance` (FORMAT.md), or a
//! [`RigPrior`] built from a rig file (`--rig RIG.toml`): nominal poses with each camera's own
//! tolerance, in the rig file's frame (see [`rig_prior`]).

pub mod fit;
pub mod folder;
pub mod projection_diff;
pub mod rig_prior;
pub mod truth;

use std::path::Path;
use std::time::Instant;

use parallax_core::pose::RtJson;
use parallax_core::Rt;
use serde::Serialize;
use thiserror::Error;

use crate::cameramodel::{CameraModel, CameraModelError};
use crate::dataset::{Dataset, DatasetError};
use crate::lens::LensModelKind;
use crate::model_select::{self, CvResult};
use crate::solve::LmOptions;
use crate::uncertainty::{self, UncertaintyMap};
pub use fit::{Fit, WarpMode};
pub use rig_prior::{CameraPrior, RigPrior, ToleranceBound};

/// Relative σ of the focal length above which focal is reported unobservable. A good
/// 40-view dance gives ~0.02 %; fronto-parallel boards give percent-level σ.
pub const FOCAL_UNOBSERVABLE_REL_SIGMA: f64 = 0.005;

/// Every board within this tilt (deg) of fronto-parallel: focal and distance trade off.
pub const FRONTOPARALLEL_TILT_DEG: f64 = 5.0;

/// Away from observed areas a σ this many times the observed-area worst deserves a warning.
pub const UNOBSERVED_SIGMA_FACTOR: f64 = 5.0;

/// Half-diagonal field of view (deg, stereographic estimate from the focal guess, or the
/// field a fitted perspective model sees at the imager corners) above which the ladder also
/// tries fisheye models (STEREOGRAPHIC, KB4). 60° is where a rectilinear projection has
/// stretched the image corner by tan 60°/60° ≈ 1.65× against an equidistant one: beyond it
/// the perspective family needs its rational terms to bend that far.
pub const FISHEYE_LADDER_HALF_FOV_DEG: f64 = 60.0;

/// Default cross-validation folds over frames.
pub const DEFAULT_CV_FOLDS: usize = 5;

/// Options of [`calibrate`].
#[derive(Clone, Debug)]
pub struct CalibrateOptions {
    /// `None` = choose by cross-validation over the ladder.
    pub lens_model: Option<LensModelKind>,
    /// Override the ladder for `auto`.
    pub ladder: Option<Vec<LensModelKind>>,
    /// Cameras with identical imager and focal estimate share one set of intrinsics.
    pub share_intrinsics: bool,
    pub lock_intrinsics_core: bool,
    pub lock_distortion: bool,
    pub lock_extrinsics: bool,
    pub warp: WarpMode,
    /// Use nominal rig poses with tolerances as Gaussian priors.
    pub use_rig_prior: bool,
    pub outlier_rejection: bool,
    pub max_outlier_passes: usize,
    pub lm: LmOptions,
    pub cv_folds: usize,
    /// Compute the uncertainty maps (costly for big rigs).
    pub uncertainty: bool,
    /// Overrides the dataset's rig prior (the `--rig` hook).
    pub rig_prior: Option<RigPrior>,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions {
            lens_model: None,
            ladder: None,
            share_intrinsics: false,
            lock_intrinsics_core: false,
            lock_distortion: false,
            lock_extrinsics: false,
            warp: WarpMode::Auto,
            use_rig_prior: true,
            outlier_rejection: true,
            max_outlier_passes: 6,
            lm: LmOptions::default(),
            cv_folds: DEFAULT_CV_FOLDS,
            uncertainty: true,
            rig_prior: None,
        }
    }
}

/// Errors of [`calibrate`].
#[derive(Debug, Error)]
pub enum CalibError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    CameraModel(#[from] CameraModelError),
    #[error("{path}: cannot write: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("rig prior names camera {0}, which is not in the dataset")]
    RigCamera(i64),
    #[error("{0}")]
    Failed(String),
}

/// One camera's entry in `calibration.json`.
#[derive(Clone, Debug, Serialize)]
pub struct CameraReport {
    pub id: i64,
    pub lensmodel: &'static str,
    pub intrinsics: Vec<f64>,
    pub intrinsics_names: Vec<&'static str>,
    pub rt_cam_from_rig: RtJson,
    pub image_width: u32,
    pub image_height: u32,
    pub rms_px: f64,
    pub n_corners: usize,
    pub n_outliers: usize,
    pub focal_rel_sigma: Option<f64>,
    pub uncertainty: Option<UncertaintyMap>,
    /// Solved pose vs the nominal one (rig cameras with a prior).
    pub tolerance_check: Option<ToleranceCheck>,
}

/// Solved vs nominal pose of a rig camera.
#[derive(Clone, Debug, Serialize)]
pub struct ToleranceCheck {
    /// Rodrigues components of `R · R_nomᵀ`, degrees.
    pub rot_err_deg: [f64; 3],
    /// Camera-centre displacement, millimetres.
    pub centre_err_mm: [f64; 3],
    /// Rotation-error angle, degrees.
    pub rot_angle_deg: f64,
    /// Camera-centre distance, millimetres.
    pub centre_dist_mm: f64,
    pub tolerance_rot_deg: f64,
    pub tolerance_trans_mm: f64,
    pub bound: ToleranceBound,
    pub within_tolerance: bool,
}

/// `calibration.json`.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationReport {
    pub format: &'static str,
    pub format_version: u32,
    pub dataset: String,
    pub lensmodel: &'static str,
    pub selection: Selection,
    pub cameras: Vec<CameraReport>,
    pub board_warp: WarpReport,
    pub noise_sigma_px: f64,
    pub rms_px: f64,
    pub n_outliers: usize,
    pub reseeded_views: Vec<ViewRef>,
    /// Views left out because their corners contradict the other cameras of the same frame.
    pub dropped_views: Vec<ViewRef>,
    pub protected_views: Vec<ViewRef>,
    pub rational_guarded: bool,
    pub stages: Vec<fit::StageReport>,
    pub warnings: Vec<String>,
    pub seconds: f64,
    /// The command line that wrote this file ([`parallax_core::command::current`] when
    /// [`Calibration::write`] ran), absent when not known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
}

/// An observation by camera id and frame id.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct ViewRef {
    pub camera: i64,
    pub frame: i64,
}

#[derive(Clone, Debug, Serialize)]
pub struct WarpReport {
    pub used: bool,
    pub kx_m: f64,
    pub ky_m: f64,
    /// Likelihood-ratio χ² of warp vs flat (2 dof).
    pub chi2: Option<f64>,
    /// Held-out test of a warp the χ² test would keep ([`fit::warp_heldout`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heldout: Option<fit::WarpHeldout>,
}

/// How the model was chosen.
#[derive(Clone, Debug, Serialize)]
pub struct Selection {
    /// `cross_validation` or `fixed`.
    pub method: &'static str,
    pub folds: usize,
    pub candidates: Vec<CvResult>,
    /// Why the auto ladder left out its splined rung (data density, with the numbers); absent
    /// when the rung was fitted or the ladder was not the default one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub splined_not_supported: Option<String>,
}

/// A finished calibration.
pub struct Calibration {
    pub report: CalibrationReport,
    pub fit: Fit,
    pub models: Vec<CameraModel>,
}

/// Whether the lens as specified (the focal estimate, stereographic field at the imager's
/// half-diagonal) is wide: some camera beyond [`FISHEYE_LADDER_HALF_FOV_DEG`].
pub fn spec_is_wide(ds: &Dataset) -> bool {
    ds.cameras.iter().any(|c| {
        let half_diag =
            0.5 * ((c.image_width as f64).powi(2) + (c.image_height as f64).powi(2)).sqrt();
        (2.0 * (half_diag / (2.0 * c.focal_estimate_px)).atan()).to_degrees()
            > FISHEYE_LADDER_HALF_FOV_DEG
    })
}

/// The ladder for a dataset: pinhole family always, fisheye models for wide fields.
pub fn default_ladder(ds: &Dataset) -> Vec<LensModelKind> {
    use LensModelKind::*;
    let mut l = vec![Pinhole, OpenCv4, OpenCv5, OpenCv8, OpenCv12];
    if spec_is_wide(ds) {
        l.extend([Stereographic, Kb4]);
    }
    l
}

/// Largest angle (deg) from the optical axis of an imager corner's ray through the fitted
/// lens, over the cameras (rays that cannot be unprojected count as 90°).
pub fn fitted_half_fov_deg(ds: &Dataset, fit: &Fit) -> f64 {
    let mut worst = 0.0f64;
    for (c, spec) in ds.cameras.iter().enumerate() {
        let lens = &fit.state.lenses[fit.cfg.intrinsics_group[c]];
        let (w, h) = (
            spec.image_width as f64 - 1.0,
            spec.image_height as f64 - 1.0,
        );
        for q in [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]] {
            let deg = crate::seed::unproject_for_seed(lens, q)
                .map(|v| v.normalize())
                .filter(|v| v.is_finite())
                .map_or(90.0, |v| v.z.clamp(-1.0, 1.0).acos().to_degrees());
            worst = worst.max(deg);
        }
    }
    worst
}

fn apply_rig_prior(ds: &Dataset, opts: &CalibrateOptions) -> Result<Dataset, CalibError> {
    let mut ds = ds.clone();
    if let Some(rp) = &opts.rig_prior {
        rig_prior::validate(&ds, rp)?;
        let nominal: Vec<Option<Rt>> = (0..ds.cameras.len())
            .map(|c| rig_prior::nominal_in_cam0(&ds, rp, c))
            .collect();
        for (cam, n) in ds.cameras.iter_mut().zip(nominal) {
            cam.nominal_rt_cam_from_rig = n;
        }
    }
    Ok(ds)
}

/// Per-observation inlier masks of a fit.
fn masks(fit: &Fit) -> Vec<Vec<bool>> {
    fit.meas.obs.iter().map(|o| o.inlier.clone()).collect()
}

/// Runs the whole recipe.
pub fn calibrate(ds: &Dataset, opts: &CalibrateOptions) -> Result<Calibration, CalibError> {
    let t0 = Instant::now();
    let ds = apply_rig_prior(ds, opts)?;
    let kinds: Vec<LensModelKind> = match (opts.lens_model, &opts.ladder) {
        (Some(k), _) => vec![k],
        (None, Some(l)) => l.clone(),
        (None, None) => default_ladder(&ds),
    };
    // Too little data for a model is an error when asked for it, a skipped rung otherwise.
    let kinds: Vec<LensModelKind> = if opts.lens_model.is_some() {
        ds.check_enough_for(kinds[0])?;
        kinds
    } else {
        let ok: Vec<LensModelKind> = kinds
            .into_iter()
            .filter(|&k| ds.check_enough_for(k).is_ok())
            .collect();
        if ok.is_empty() {
            ds.check_enough_for(LensModelKind::Pinhole)?;
        }
        ok
    };
    let pre = fit::presolve(&ds, opts);
    // PINHOLE is screened when OPENCV4 is on the ladder too (see [`screen_pinhole`]): it
    // is fitted last, after the rungs that set the common corner set.
    let screen_at = if opts.lens_model.is_none() && kinds.contains(&LensModelKind::OpenCv4) {
        kinds.iter().position(|&k| k == LensModelKind::Pinhole)
    } else {
        None
    };
    let mut fits: Vec<Fit> = kinds
        .iter()
        .enumerate()
        .filter(|&(i, _)| Some(i) != screen_at)
        .map(|(_, &k)| fit::fit_model(&ds, &pre, k, opts))
        .collect();
    let mut kinds = kinds;
    // Strongly curved data behind a narrow focal estimate: the default ladder gets the
    // fisheye rungs too when the fitted perspective models see a wide field.
    if opts.lens_model.is_none() && opts.ladder.is_none() && !kinds.iter().any(|k| k.is_wide()) {
        let half_fov = fits
            .iter()
            .filter(|f| f.kind.num_params() > 4)
            .min_by(|a, b| a.sigma2().total_cmp(&b.sigma2()))
            .map_or(0.0, |f| fitted_half_fov_deg(&ds, f));
        if half_fov > FISHEYE_LADDER_HALF_FOV_DEG {
            for k in [LensModelKind::Stereographic, LensModelKind::Kb4] {
                if ds.check_enough_for(k).is_ok() {
                    fits.push(fit::fit_model(&ds, &pre, k, opts));
                    kinds.push(k);
                }
            }
        }
    }
    // The richest fisheye rung: the splined model, configured from the fitted KB4 and only
    // where the data is dense enough for it (model_select::splined_rung states the
    // criterion); otherwise the reason is kept for the report.
    let mut splined_skipped = None;
    if opts.lens_model.is_none() && opts.ladder.is_none() {
        if let Some(kb4) = fits.iter().find(|f| f.kind == LensModelKind::Kb4) {
            let sizes: Vec<(u32, u32)> = ds
                .cameras
                .iter()
                .map(|c| (c.image_width, c.image_height))
                .collect();
            match model_select::splined_rung(kb4, &sizes) {
                Ok(k) if ds.check_enough_for(k).is_ok() => {
                    fits.push(fit::fit_model(&ds, &pre, k, opts));
                    kinds.push(k);
                }
                Ok(k) => splined_skipped = Some(format!("{}: too few corners", k.mrcal_name())),
                Err(why) => splined_skipped = Some(why),
            }
        }
    }
    let mut screened = None;
    if let Some(p) = screen_at {
        let (f, t) = screen_pinhole(&ds, &pre, &fits, opts);
        fits.insert(p, f);
        screened = t.map(|t| (p, t));
    }
    let (chosen, selection) = if fits.len() == 1 {
        (
            0,
            Selection {
                method: "fixed",
                folds: 0,
                candidates: Vec::new(),
                splined_not_supported: splined_skipped,
            },
        )
    } else {
        let mut sel = select(&ds, &fits, &kinds, screened.clone(), opts);
        if let Some((p, _)) = screened.as_ref().filter(|(p, _)| sel.0 == *p) {
            // The screened rung won after all (its richer rungs were not supported): the
            // choice is made again with its full fit, as without the screen.
            fits[*p] = fit::fit_model(&ds, &pre, kinds[*p], opts);
            sel = select(&ds, &fits, &kinds, None, opts);
        }
        (
            sel.0,
            Selection {
                splined_not_supported: splined_skipped,
                ..sel.1
            },
        )
    };
    let fit = fits
        .into_iter()
        .nth(chosen)
        .ok_or_else(|| CalibError::Failed("no candidate model could be fitted".into()))?;
    Ok(finish(&ds, fit, selection, opts, t0))
}

/// A PINHOLE rung that cannot be chosen is not worth its full fit: fitted to a lens with
/// distortion it rejects corners pass after pass (array8_4x2: 1017 corners, 12 outlier
/// passes, half the ladder's CPU). It is fitted instead on the corners every candidate is
/// scored on ([`fit::fit_model_on_mask`]: the smallest cost PINHOLE can reach there) and
/// compared with OPENCV4 by the likelihood-ratio test [`model_select::decide`] applies. When
/// that says significantly worse, the full fit would be too (on those corners it can only
/// cost more), so the screened fit stands in for it: in the table, in the decision (it is
/// not cross-validated). Otherwise, or when the screened fit's robust σ does not show that
/// its full fit could not be the best-fitting candidate (whose corners everyone is scored
/// on), PINHOLE gets its full fit. Returns the fit and the screening test when it screened.
fn screen_pinhole(
    ds: &Dataset,
    pre: &fit::Presolved,
    fits: &[Fit],
    opts: &CalibrateOptions,
) -> (Fit, Option<model_select::SignificanceTest>) {
    let full = || fit::fit_model(ds, pre, LensModelKind::Pinhole, opts);
    let (Some(rich), Some(best)) = (
        fits.iter().find(|f| f.kind == LensModelKind::OpenCv4),
        fits.iter().min_by(|a, b| a.sigma2().total_cmp(&b.sigma2())),
    ) else {
        return (full(), None);
    };
    let mask = masks(best);
    let cand = fit::fit_model_on_mask(ds, pre, LensModelKind::Pinhole, opts, &mask);
    let t = model_select::significance(&cand, rich, &mask);
    // Rejection keeps corners within 5.3 σ of the robust σ, so the full fit's σ is not
    // far below it: at a robust σ² SCREEN_SIGMA2_MARGIN× the best candidate's, the full fit
    // is not the best-fitting one.
    let not_best = fit::robust_sigma_of(&cand).powi(2) > SCREEN_SIGMA2_MARGIN * best.sigma2();
    if t.significant && not_best {
        (cand, Some(t))
    } else {
        (full(), None)
    }
}

/// See [`screen_pinhole`]: a clean fit's σ² after χ²(2) rejection at 1 − 1e-6 is within
/// 1 % of its median-based estimate; 4× (2× in σ) leaves room for any rejection pattern.
const SCREEN_SIGMA2_MARGIN: f64 = 4.0;

/// Cross-validation evidence and the decision over `fits` (`screened`: the index of a rung
/// fitted by [`screen_pinhole`] and its test); returns the chosen index and the selection.
fn select(
    ds: &Dataset,
    fits: &[Fit],
    kinds: &[LensModelKind],
    screened: Option<(usize, model_select::SignificanceTest)>,
    opts: &CalibrateOptions,
) -> (usize, Selection) {
    {
        // Score every candidate on the corners the best-fitting one (smallest σ) keeps.
        let ref_fit = (0..fits.len())
            .min_by(|&a, &b| fits[a].sigma2().total_cmp(&fits[b].sigma2()))
            .unwrap_or(0);
        let mask = masks(&fits[ref_fit]);
        let sizes: Vec<(u32, u32)> = ds
            .cameras
            .iter()
            .map(|c| (c.image_width, c.image_height))
            .collect();
        // The same peripheral frames for every candidate.
        let nf = fits[ref_fit].state.rt_rig_from_board.len();
        let n_held =
            ((nf as f64 * model_select::EXTRAPOLATION_HOLDOUT_FRAC).round() as usize).max(1);
        let periphery: Option<Vec<usize>> =
            (nf >= model_select::EXTRAPOLATION_MIN_FRAMES).then(|| {
                let mut p = model_select::periphery_frames(&fits[ref_fit], &mask, &sizes);
                p.truncate(n_held);
                p
            });
        let mut results: Vec<CvResult> = fits
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let screen = screened
                    .as_ref()
                    .filter(|(p, _)| *p == i)
                    .map(|t| t.1.clone());
                let (rms, per_frame, secs) = if screen.is_some() {
                    (f64::NAN, Vec::new(), 0.0)
                } else {
                    model_select::cross_validate(f, &mask, opts.cv_folds, &opts.lm)
                };
                let x = periphery
                    .as_ref()
                    .filter(|_| screen.is_none())
                    .map(|p| model_select::extrapolation_validate(f, &mask, p, &opts.lm));
                CvResult {
                    screened: screen,
                    lensmodel: f.kind.mrcal_name(),
                    n_params: f.kind.num_params(),
                    heldout_rms_px: rms,
                    per_frame_mse: per_frame,
                    train_rms_px: f.rms_px(),
                    n_outliers: f.n_outliers,
                    fit_seconds: f.seconds,
                    cv_seconds: secs + x.as_ref().map_or(0.0, |x| x.2),
                    delta_mse_vs_best: 0.0,
                    delta_mse_se: 0.0,
                    extrapolation_rms_px: x.as_ref().map(|x| x.0),
                    extrapolation_per_frame_mse: x.map(|x| x.1).unwrap_or_default(),
                    extrapolation_delta_mse_vs_best: None,
                    extrapolation_delta_mse_se: None,
                    extrapolation_within_noise: None,
                    within_noise: false,
                    projection: Vec::new(),
                    projection_consistent: None,
                    decision: None,
                    chosen: false,
                }
            })
            .collect();
        model_select::choose(&mut results, kinds, ds.num_corners());
        let prefer = if spec_is_wide(ds) {
            model_select::Family::Fisheye
        } else {
            model_select::Family::Perspective
        };
        let c = model_select::decide(fits, &mut results, kinds, &sizes, &mask, prefer);
        (
            c,
            Selection {
                method: "support+likelihood_ratio+projection(cross_validation as evidence)",
                folds: opts.cv_folds,
                candidates: results,
                splined_not_supported: None,
            },
        )
    }
}

fn finish(
    ds: &Dataset,
    fit: Fit,
    selection: Selection,
    opts: &CalibrateOptions,
    t0: Instant,
) -> Calibration {
    let mut warnings = Vec::new();
    let cov = if opts.uncertainty {
        let c = uncertainty::covariance(&fit);
        if c.is_none() {
            warnings.push(
                "JᵀJ is singular at the solution: some parameter is unobservable; no uncertainty computed".into(),
            );
        }
        c
    } else {
        None
    };
    let focal_sig = cov.as_ref().map(|c| uncertainty::focal_rel_sigma(&fit, c));
    // Board tilt relative to the line of sight, per view.
    let max_tilt_deg = fit
        .meas
        .obs
        .iter()
        .map(|o| {
            let cb =
                fit.state.rt_cam_from_rig[o.camera].compose(&fit.state.rt_rig_from_board[o.frame]);
            let n = cb.rotation().col(2);
            let centre = cb.transform(glam::DVec3::new(
                (ds.board.cols - 1) as f64 * ds.board.spacing_m / 2.0,
                (ds.board.rows - 1) as f64 * ds.board.spacing_m / 2.0,
                0.0,
            ));
            n.dot(centre.normalize())
                .abs()
                .clamp(0.0, 1.0)
                .acos()
                .to_degrees()
        })
        .fold(0.0, f64::max);
    if max_tilt_deg < FRONTOPARALLEL_TILT_DEG {
        warnings.push(format!(
            "every board view is within {max_tilt_deg:.1}° of fronto-parallel: focal length is \
             unobservable (it trades off against board distance); tilt the board ±30–45°"
        ));
    }
    let mut cameras = Vec::new();
    let mut models = Vec::new();
    let tol = ds.rig_tolerance;
    let rig_checks = opts
        .rig_prior
        .as_ref()
        .map(|rp| rig_prior::tolerance_checks(ds, rp, &fit.state.rt_cam_from_rig));
    for (c, spec) in ds.cameras.iter().enumerate() {
        let g = fit.cfg.intrinsics_group[c];
        let lens = fit.state.lenses[g].clone();
        let rt = fit.state.rt_cam_from_rig[c];
        let (mut s2, mut n, mut nout) = (0.0, 0, 0);
        for o in fit.meas.obs.iter().filter(|o| o.camera == c) {
            for k in 0..o.points.len() {
                if !o.inlier[k] {
                    nout += 1;
                    continue;
                }
                if let Some(r) =
                    crate::problem::corner_residual(&fit.state, &fit.cfg, &fit.meas.board, o, k)
                {
                    s2 += r[0] * r[0] + r[1] * r[1];
                    n += 1;
                }
            }
        }
        let unc = cov.as_ref().map(|cv| {
            uncertainty::uncertainty_map(&fit, cv, c, spec.image_width, spec.image_height)
        });
        let fsig = focal_sig.as_ref().map(|v| v[g]);
        if let Some(fs) = fsig {
            if fs > FOCAL_UNOBSERVABLE_REL_SIGMA {
                warnings.push(format!(
                    "camera {}: focal length is poorly observable (σ_f/f = {:.2} %)",
                    spec.id,
                    fs * 100.0
                ));
            }
        }
        if let Some(u) = &unc {
            if u.sigma_median_unobserved_px > UNOBSERVED_SIGMA_FACTOR * u.sigma_worst_observed_px {
                warnings.push(format!(
                    "camera {}: projection σ away from observed areas is {:.2} px (median) vs \
                     {:.2} px worst where boards were seen: cover more of the image",
                    spec.id, u.sigma_median_unobserved_px, u.sigma_worst_observed_px
                ));
            }
        }
        let tolerance_check = match (&rig_checks, spec.nominal_rt_cam_from_rig, tol) {
            (Some(checks), _, _) => checks[c].clone(),
            (None, Some(nom), Some(tol)) if c > 0 => {
                let err = rt.compose(
                    &Rt::from_rotation_translation(nom.rotation(), glam::DVec3::ZERO).inverse(),
                );
                let centre = -(rt.rotation().transpose() * rt.translation());
                let nom_centre = -(nom.rotation().transpose() * nom.translation());
                let d = (centre - nom_centre) * 1e3;
                let rot_err_deg = err.r.map(|v| v.to_degrees());
                let within = rot_err_deg.iter().all(|v| v.abs() <= tol.rot_deg)
                    && d.to_array().iter().all(|v| v.abs() <= tol.trans_mm);
                Some(ToleranceCheck {
                    rot_err_deg,
                    centre_err_mm: d.to_array(),
                    rot_angle_deg: glam::DVec3::from(rot_err_deg).length(),
                    centre_dist_mm: d.length(),
                    tolerance_rot_deg: tol.rot_deg,
                    tolerance_trans_mm: tol.trans_mm,
                    bound: ToleranceBound::PerComponent,
                    within_tolerance: within,
                })
            }
            _ => None,
        };
        if let Some(tc) = tolerance_check.as_ref().filter(|t| !t.within_tolerance) {
            let (rot, trans) = match tc.bound {
                ToleranceBound::PerComponent => ("per Rodrigues component", "per axis"),
                ToleranceBound::Norm => ("angle", "distance"),
            };
            warnings.push(format!(
                "camera {}: outside mechanical tolerance (rotation error {:.3?}° = {:.3}°, centre \
                 error {:.2?} mm = {:.2} mm; tolerance ±{}° {rot} / ±{} mm {trans})",
                spec.id,
                tc.rot_err_deg,
                tc.rot_angle_deg,
                tc.centre_err_mm,
                tc.centre_dist_mm,
                tc.tolerance_rot_deg,
                tc.tolerance_trans_mm
            ));
        }
        models.push(CameraModel {
            lens: lens.clone(),
            rt_cam_from_rig: rt,
            image_width: spec.image_width,
            image_height: spec.image_height,
        });
        cameras.push(CameraReport {
            id: spec.id,
            lensmodel: lens.kind.mrcal_name(),
            intrinsics_names: lens.kind.param_names().to_vec(),
            intrinsics: lens.params.clone(),
            rt_cam_from_rig: RtJson::from(rt),
            image_width: spec.image_width,
            image_height: spec.image_height,
            rms_px: (s2 / (2 * n.max(1)) as f64).sqrt(),
            n_corners: n,
            n_outliers: nout,
            focal_rel_sigma: fsig,
            uncertainty: unc,
            tolerance_check,
        });
    }
    if fit.rational_guarded {
        warnings.push(
            "the rational distortion terms reached the 0/0 degeneracy; refitted with k4..k6 held near 0".into(),
        );
    }
    let view_ref = |k: usize| ViewRef {
        camera: ds.cameras[fit.meas.obs[k].camera].id,
        frame: ds.frame_ids[fit.meas.obs[k].frame],
    };
    for &k in &fit.dropped_views {
        let v = view_ref(k);
        warnings.push(format!(
            "camera {} frame {}: view excluded: its corners contradict the other cameras' views \
             of the same frame (mis-numbered board or wrong frame)",
            v.camera, v.frame
        ));
    }
    let report = CalibrationReport {
        format: "parallax-calibration",
        format_version: 1,
        dataset: ds.name.clone(),
        lensmodel: fit.kind.mrcal_name(),
        selection,
        cameras,
        board_warp: WarpReport {
            used: fit.warp_used,
            kx_m: fit.state.warp[0],
            ky_m: fit.state.warp[1],
            chi2: fit.warp_chi2,
            heldout: fit.warp_heldout.clone(),
        },
        noise_sigma_px: fit.sigma2().sqrt(),
        rms_px: fit.rms_px(),
        n_outliers: fit.n_outliers,
        reseeded_views: fit.reseeded_views.iter().map(|&k| view_ref(k)).collect(),
        dropped_views: fit.dropped_views.iter().map(|&k| view_ref(k)).collect(),
        protected_views: fit.protected_views.iter().map(|&k| view_ref(k)).collect(),
        rational_guarded: fit.rational_guarded,
        stages: fit.stages.clone(),
        warnings,
        seconds: t0.elapsed().as_secs_f64(),
        command: None,
    };
    Calibration {
        report,
        fit,
        models,
    }
}

impl Calibration {
    /// Writes `camera-<id>.cameramodel` per camera and `calibration.json` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), CalibError> {
        std::fs::create_dir_all(dir).map_err(|source| CalibError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        // mrcal's optimization_inputs: the same solve for every camera's file.
        let sizes: Vec<[u32; 2]> = self
            .models
            .iter()
            .map(|m| [m.image_width, m.image_height])
            .collect();
        let inputs = crate::cameramodel::optimization_inputs::from_fit(&self.fit, &sizes)
            .map_err(CameraModelError::OptimizationInputs)?;
        for (i, (m, c)) in self.models.iter().zip(&self.report.cameras).enumerate() {
            m.write_with(
                &dir.join(format!("camera-{}.cameramodel", c.id)),
                Some((&inputs, i)),
            )?;
        }
        let p = dir.join("calibration.json");
        let mut report = self.report.clone();
        if report.command.is_none() {
            report.command = parallax_core::command::current();
        }
        let text = serde_json::to_string_pretty(&report)
            .map_err(|e| CalibError::Failed(format!("serialising the report: {e}")))?;
        std::fs::write(&p, text).map_err(|source| CalibError::Io {
            path: p.display().to_string(),
            source,
        })
    }

    /// A short human summary, warnings last.
    pub fn summary(&self) -> String {
        let mut s = self.results_summary();
        for w in &self.report.warnings {
            s += &format!("  warning: {w}\n");
        }
        s
    }

    /// [`Self::summary`] without the warnings (a CLI prints results on stdout and warnings on
    /// stderr).
    pub fn results_summary(&self) -> String {
        let r = &self.report;
        let mut s =
            format!(
            "{}: {} ({} cameras), RMS {:.3} px, noise σ {:.3} px, {} outliers rejected, warp {}\n",
            r.dataset,
            r.lensmodel,
            r.cameras.len(),
            r.rms_px,
            r.noise_sigma_px,
            r.n_outliers,
            if r.board_warp.used {
                format!(
                    "[{:.2}, {:.2}] mm (χ² {:.1}{})",
                    r.board_warp.kx_m * 1e3,
                    r.board_warp.ky_m * 1e3,
                    r.board_warp.chi2.unwrap_or(f64::NAN),
                    r.board_warp.heldout.as_ref().map_or(String::new(), |h| format!(
                        ", held-out frames gain {:.2e} ± {:.2e} px²",
                        h.gain_mse, h.gain_se
                    ))
                )
            } else if let Some(h) = &r.board_warp.heldout {
                format!(
                    "not used (χ² {:.1}, but held-out frames gain {:.2e} ± {:.2e} px²)",
                    r.board_warp.chi2.unwrap_or(f64::NAN),
                    h.gain_mse,
                    h.gain_se
                )
            } else {
                "not used".into()
            }
        );
        s += &self.selection_table();
        for c in &r.cameras {
            let (sc, sw) = c.uncertainty.as_ref().map_or((f64::NAN, f64::NAN), |u| {
                (u.sigma_center_px, u.sigma_worst_px)
            });
            s += &format!(
                "  camera {}: f = [{:.2}, {:.2}] c = [{:.2}, {:.2}]  RMS {:.3} px  σ centre {:.3} px worst {:.3} px\n",
                c.id, c.intrinsics[0], c.intrinsics[1], c.intrinsics[2], c.intrinsics[3], c.rms_px, sc, sw
            );
        }
        s
    }

    /// The warnings, one `warning: …` line each (the CLI prints them to stderr).
    pub fn warnings_text(&self) -> String {
        self.report
            .warnings
            .iter()
            .map(|w| format!("warning: {w}\n"))
            .collect()
    }

    /// The model-selection table: per rung its support, the likelihood-ratio test and the
    /// worst projection difference (in σ of the richer rung, observed / unobserved region)
    /// against the richer rungs, the cross-validation evidence, and the verdict.
    pub fn selection_table(&self) -> String {
        let cands = &self.report.selection.candidates;
        if cands.is_empty() {
            return String::new();
        }
        let mut s = format!(
            "  {:<24} {:>3} {:>9} {:>9} {:>12} {:>13} {:>11} {:>9}  verdict\n",
            "model", "par", "train px", "held px", "cond", "LR χ²/crit", "z obs", "z unobs"
        );
        for c in cands {
            let d = c.decision.as_ref();
            let cond = d.map_or(f64::NAN, |d| d.support.intrinsics_condition);
            let lr = d
                .and_then(|d| {
                    d.significance
                        .iter()
                        .max_by(|a, b| (a.chi2 / a.critical).total_cmp(&(b.chi2 / b.critical)))
                })
                .map_or("-".to_string(), |t| {
                    format!("{:.1}/{:.1}", t.chi2, t.critical)
                });
            let zo = c
                .projection
                .iter()
                .map(|p| p.z_worst_observed)
                .fold(f64::NAN, f64::max);
            let zu = c
                .projection
                .iter()
                .map(|p| p.z_worst_unobserved)
                .fold(f64::NAN, f64::max);
            let verdict = match d {
                _ if c.chosen => "<- chosen".to_string(),
                Some(d) if !d.support.supported => {
                    format!("not supported by the data: {}", d.support.reason)
                }
                Some(d) if d.family_choice => "best of its family".to_string(),
                Some(d) if d.acceptable == Some(false) => {
                    let sig = d.significance.iter().any(|t| t.significant);
                    let proj = c.projection_consistent == Some(false);
                    match (sig, proj) {
                        (true, true) => "significantly worse; projection differs".into(),
                        (true, false) => "significantly worse".into(),
                        _ => "projection differs".into(),
                    }
                }
                _ => "richer rung not needed".to_string(),
            };
            s += &format!(
                "  {:<24} {:>3} {:>9.4} {:>9.4} {:>12.3e} {:>13} {:>11.2} {:>9.2}  {}{}\n",
                c.lensmodel,
                c.n_params,
                c.train_rms_px,
                c.heldout_rms_px,
                cond,
                lr,
                zo,
                zu,
                verdict,
                if c.screened.is_some() {
                    " (screened: fitted on the common corners, not cross-validated)"
                } else if c.within_noise {
                    ""
                } else {
                    " (CV: outside noise)"
                }
            );
        }
        s
    }
}
