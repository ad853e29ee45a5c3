//! A calibrated camera: what the exports, imports and rectification need.

use crate::lens::Lens;
use parallax_core::Rt;
use serde::{Deserialize, Serialize};

/// One calibrated camera of a rig. Pixel centres at integers (the project's convention);
/// formats with another convention are converted on export/import.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibratedCamera {
    pub id: u32,
    pub lens: Lens,
    /// Rig → camera (`p_in_cam = cam_from_rig · p_in_rig`), metres.
    pub cam_from_rig: Rt,
    pub width: u32,
    pub height: u32,
}
