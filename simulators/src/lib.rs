//! Parallax simulated rig: the capture traits on a virtual clock, target and scene renderers
//! with exact ground truth, the RGB-D phone simulator and fault injection.
//!
//! * [`render`] — per-camera ray maps through the *true* lens, the calibration-target renderer
//!   (edge-adaptive supersampling, board warp) and the textured-room scene renderer, plus the
//!   imaging chain (exposure, vignetting, optical blur, sensor noise, quantisation).
//! * [`dance`] — board-pose sequences that cover every camera's image, corners included.
//! * [`session`] — simulated calibration sessions and scene datasets written to disk.
//! * [`phone`] — an RGB-D phone stream (ARKit-like depth, confidence, poses).

pub mod dance;
pub mod error;
pub mod phone;
pub mod render;
pub mod rig;
pub mod session;

pub use error::SimError;
