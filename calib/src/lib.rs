//! Parallax calibration: lens models, targets, detection, the least-squares solver, bundle
//! adjustment with priors, model selection, uncertainty, rectification and file formats.

pub mod lens;

pub use lens::{Lens, LensError, LensModelKind, ParamGroups, Projection, MAX_PARAMS};
pub mod target;

pub use target::{Target, TargetError};
pub mod camera;
pub mod detect;
pub mod export;

pub use camera::CalibratedCamera;
pub mod rectify;
