//! Parallax simulated rig: the capture traits on a virtual clock, target and scene renderers
//! with exact ground truth, the RGB-D phone simulator and fault injection.

pub mod phone_export;
pub mod rig;
