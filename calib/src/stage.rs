//! The calibration stage as one call: a recording (or a loose `cams/<camera>/<frame>.*` image
//! folder) with its target, or a FORMAT.md observations file, calibrated into a calibration
//! folder — `camera-<id>.cameramodel` per camera, `calibration.json`, the camera exports
//! (opencv/, colmap/ with cameras and no images, camchain.yaml, exports.json; datasets with
//! images come from `parallax export`) and, from images, observations.json
//! and report.json ([`crate::session`]). `parallax calibrate` and `parallax demo` call
//! [`calibrate_stage`]; the rectification stage is [`crate::rectify::recording`].
//!
//! With a rig file, dataset camera ids are rig camera indices (`[[camera]]` order); each
//! camera's nominal `cam_from_rig` and its own tolerance become the prior, and every camera
//! outside its tolerance is reported. A recording carries its own rig.toml (nominal lenses),
//! used when no rig is given.

use std::path::PathBuf;

use parallax_core::rig::Rig;
use serde::Serialize;
use thiserror::Error;

use crate::calibration::{calibrate, CalibError, CalibrateOptions, Calibration, CalibrationReport};
use crate::dataset::{Dataset, DatasetError, MAX_FOCAL_PER_IMAGER_SIDE};
use crate::detect::CornerRefinement;
use crate::session::{self, ExportsReport, Progress, SessionError, SessionOptions, SessionReport};
use crate::{Target, TargetError};

/// What is calibrated.
#[derive(Clone, Debug, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CalibrationInput {
    /// A recording (`manifest.json`, `frames.csv`: frames associated by frameset, flagged and
    /// incomplete framesets skipped; png/jpg/raw frames) or a folder with
    /// `cams/<camera>/<frame>.png|jpg|tif`, showing `target`.
    Images {
        dir: PathBuf,
        /// Target file (calib/targets/*.toml).
        target: PathBuf,
        corner_refinement: CornerRefinement,
        /// Focal estimate (px) for cameras without a nominal lens in the rig.
        focal_px: Option<f64>,
    },
    /// Observations (`calib-bench-dataset` JSON, shared/bench/calib/FORMAT.md).
    Observations(PathBuf),
}

/// Options of [`calibrate_stage`].
#[derive(Clone, Debug)]
pub struct CalibrateStageOptions {
    pub input: CalibrationInput,
    /// The calibration folder written.
    pub out: PathBuf,
    /// Rig file: nominal poses with per-camera tolerances as the prior (replacing the
    /// dataset's), nominal lenses as focal estimates for images.
    pub rig: Option<PathBuf>,
    /// The solve (`rig_prior` is filled in from `rig`).
    pub solve: CalibrateOptions,
}

impl CalibrateStageOptions {
    /// A recording or image folder showing `target`, calibrated into `out` with the default
    /// solve (model chosen by cross-validation, the recording's rig prior).
    pub fn recording(
        dir: impl Into<PathBuf>,
        target: impl Into<PathBuf>,
        out: impl Into<PathBuf>,
    ) -> Self {
        CalibrateStageOptions {
            input: CalibrationInput::Images {
                dir: dir.into(),
                target: target.into(),
                corner_refinement: CornerRefinement::default(),
                focal_px: None,
            },
            out: out.into(),
            rig: None,
            solve: CalibrateOptions::default(),
        }
    }
}

/// What [`calibrate_stage`] wrote and found (serialisable: `parallax calibrate --json`).
#[derive(Clone, Debug, Serialize)]
pub struct CalibrateStageReport {
    /// The calibration folder.
    pub out: PathBuf,
    /// `calibration.json`.
    pub calibration: CalibrationReport,
    /// From images: `report.json` (detection per camera, the recording's skipped framesets,
    /// excluded views).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub session: Option<SessionReport>,
    /// Every export: written as calibrated, through a nearest model, or skipped.
    pub exports: ExportsReport,
    /// Whether any camera had a nominal pose and tolerance to be checked against.
    pub tolerance_checked: bool,
    /// Dataset ids of cameras outside their mechanical tolerance.
    pub outside_tolerance: Vec<i64>,
    /// The solve's warnings, then the recording's.
    pub warnings: Vec<String>,
}

/// A finished stage: its report and the calibration itself (models, fit).
pub struct CalibrateStageRun {
    pub report: CalibrateStageReport,
    pub calibration: Calibration,
}

/// Why the stage failed.
#[derive(Debug, Error)]
pub enum StageError {
    /// Options that cannot work, refused before any detection starts.
    #[error("{0}")]
    Options(String),
    #[error("loading rig {path}: {source}")]
    Rig {
        path: String,
        #[source]
        source: parallax_core::RigError,
    },
    #[error("loading {path}: {source}")]
    Target {
        path: String,
        #[source]
        source: TargetError,
    },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Calib(#[from] CalibError),
}

/// Runs the calibration stage (see the module doc); `progress` hears of detection and the
/// solve. Everything that can be refused is refused before any detection starts.
pub fn calibrate_stage(
    opts: &CalibrateStageOptions,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<CalibrateStageRun, StageError> {
    if let CalibrationInput::Images { dir, focal_px, .. } = &opts.input {
        // A recording carries its own rig.toml (nominal lenses); a loose image folder does not.
        if opts.rig.is_none() && focal_px.is_none() && !dir.join("rig.toml").is_file() {
            return Err(StageError::Options(
                "--session needs a focal estimate: give --focal-px F (pixels) or --rig RIG.toml \
                 with nominal lenses (a recording's own rig.toml is used when present)"
                    .into(),
            ));
        }
        if let Some(f) = *focal_px {
            // The dataset check (MAX_FOCAL_PER_IMAGER_SIDE × the imager) needs the image sizes;
            // against the largest imager a dataset may declare it can be applied now.
            let max_f = MAX_FOCAL_PER_IMAGER_SIDE * (1u64 << 20) as f64;
            if !(f.is_finite() && f > 0.0 && f <= max_f) {
                return Err(StageError::Options(format!(
                    "--focal-px {f:?}: expected a positive number of pixels (at most {max_f:e})"
                )));
            }
        }
    }
    if opts.solve.cv_folds < 2 {
        return Err(StageError::Options(format!(
            "--folds {}: need at least 2",
            opts.solve.cv_folds
        )));
    }
    let rig = opts
        .rig
        .as_ref()
        .map(|p| {
            Rig::load(p).map_err(|source| StageError::Rig {
                path: p.display().to_string(),
                source,
            })
        })
        .transpose()?;
    let (calibration, session, exports) = match &opts.input {
        CalibrationInput::Images {
            dir,
            target,
            corner_refinement,
            focal_px,
        } => {
            let t = Target::load(target).map_err(|source| StageError::Target {
                path: target.display().to_string(),
                source,
            })?;
            let sopts = SessionOptions {
                target: t,
                rig: rig.as_ref(),
                focal_px: *focal_px,
                calibrate: opts.solve.clone(),
            };
            let out = session::run_with(dir, &opts.out, &sopts, *corner_refinement, progress)?;
            let exports = out.report.exports.clone();
            (out.calibration, Some(out.report), exports)
        }
        CalibrationInput::Observations(path) => {
            let ds = Dataset::load(path)?;
            let mut solve = opts.solve.clone();
            let mut warnings = Vec::new();
            if let (Some(rig), true) = (&rig, solve.use_rig_prior) {
                let ids: Vec<i64> = ds.cameras.iter().map(|c| c.id).collect();
                solve.rig_prior = session::rig_prior(rig, &ids)?;
                if solve.rig_prior.is_none() {
                    warnings.push(
                        "--rig: camera 0 has no nominal pose and tolerance; no rig prior".into(),
                    );
                }
            }
            let mut cal = calibrate(&ds, &solve)?;
            cal.write(&opts.out)?;
            let exports = session::write_exports(&opts.out, &cal)?;
            cal.report.warnings.extend(warnings);
            (cal, None, exports)
        }
    };
    let r = &calibration.report;
    let mut warnings = r.warnings.clone();
    if let Some(rec) = session.as_ref().and_then(|s| s.recording.as_ref()) {
        warnings.extend(rec.warnings.iter().cloned());
    }
    let report = CalibrateStageReport {
        out: opts.out.clone(),
        calibration: r.clone(),
        tolerance_checked: r.cameras.iter().any(|c| c.tolerance_check.is_some()),
        outside_tolerance: r
            .cameras
            .iter()
            .filter(|c| {
                c.tolerance_check
                    .as_ref()
                    .is_some_and(|t| !t.within_tolerance)
            })
            .map(|c| c.id)
            .collect(),
        session,
        exports,
        warnings,
    };
    Ok(CalibrateStageRun {
        report,
        calibration,
    })
}
