//! Parallax calibration: lens models, targets, detection, the least-squares solver, bundle
//! adjustment with priors, model selection, uncertainty, rectification and file formats.
//!
//! Calibration pipeline (`parallax calibrate`): [`dataset`] (read + validate observations) →
//! [`seed`] (per-view poses, rig extrinsics) → [`solve`] (Levenberg–Marquardt over the
//! [`problem`], board poses Schur-eliminated) → [`model_select`] (cross-validated lens-model
//! ladder) → [`uncertainty`] (projection σ) → [`calibration`] (the whole recipe and its
//! report) → [`cameramodel`] (mrcal's file format).
//!
//! Stage runners (typed options, serialisable reports; the CLI and the demo call them):
//! [`stage`] calibrates a recording, an image folder or an observations file into a calibration
//! folder; [`rectify::recording`] rectifies a recording with one.

pub mod calibration;
pub mod camera;
pub mod cameramodel;
pub mod dataset;
pub mod detect;
pub mod drift;
pub mod export;
pub mod guide;
pub mod lens;
pub mod model_select;
pub mod problem;
pub mod rectify;
pub mod report;
pub mod seed;
pub mod session;
pub mod solve;
pub mod stage;
pub mod target;
pub mod uncertainty;

pub use camera::CalibratedCamera;
pub use lens::{
    Lens, LensError, LensModelKind, ParamGroups, Projection, SplinedConfig, SplinedProjection,
    MAX_PARAMS,
};
pub use target::{Target, TargetError};
