//! Parallax calibration: lens models, targets, detection, the least-squares solver, bundle
//! adjustment with priors, model selection, uncertainty, rectification and file formats.
//!
//! Calibration pipeline (`parallax calibrate`): [`dataset`] (read + validate observations) →
//! [`seed`] (per-view poses, rig extrinsics) → [`solve`] (Levenberg–Marquardt over the
//! [`problem`], board poses Schur-eliminated) → [`model_select`] (cross-validated lens-model
//! ladder) → [`uncertainty`] (projection σ) → [`calibration`] (the whole recipe and its
//! report) → [`cameramodel`] (mrcal's file format).

pub mod cameramodel;
pub mod dataset;
pub mod lens;

pub use lens::{Lens, LensError, LensModelKind, ParamGroups, Projection, MAX_PARAMS};
pub mod target;

pub use target::{Target, TargetError};
