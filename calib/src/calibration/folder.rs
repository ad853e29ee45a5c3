//! Reading a calibration folder back (what `parallax calibrate` writes): every
//! `camera-<id>.cameramodel`, and from `calibration.json` each camera's corner residual RMS,
//! the noise the detected corners carry (rectification reports its floor from it).

use std::collections::BTreeMap;
use std::path::Path;

use super::CalibError;
use crate::cameramodel::CameraModel;
use crate::CalibratedCamera;

/// A calibration read from its folder.
#[derive(Clone, Debug)]
pub struct CalibrationFolder {
    /// Sorted by id.
    pub cameras: Vec<CalibratedCamera>,
    /// Camera id → RMS corner residual per coordinate (px), when `calibration.json` has it.
    pub residual_rms_px: BTreeMap<u32, f64>,
}

impl CalibrationFolder {
    /// Reads `dir`; at least one camera model must be there.
    pub fn read(dir: &Path) -> Result<CalibrationFolder, CalibError> {
        let io = |source| CalibError::Io {
            path: dir.display().to_string(),
            source,
        };
        let mut cameras = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(io)? {
            let path = entry.map_err(io)?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if let Some(id) = name
                .strip_prefix("camera-")
                .and_then(|r| r.strip_suffix(".cameramodel"))
                .and_then(|r| r.parse::<u32>().ok())
            {
                let m = CameraModel::read(&path)?;
                cameras.push(CalibratedCamera {
                    id,
                    lens: m.lens,
                    cam_from_rig: m.rt_cam_from_rig,
                    width: m.image_width,
                    height: m.image_height,
                });
            }
        }
        if cameras.is_empty() {
            return Err(CalibError::Failed(format!(
                "{}: no camera-<id>.cameramodel files",
                dir.display()
            )));
        }
        cameras.sort_by_key(|c| c.id);
        let mut residual_rms_px = BTreeMap::new();
        let report = dir.join("calibration.json");
        if let Ok(text) = std::fs::read_to_string(&report) {
            let v: serde_json::Value = serde_json::from_str(&text)
                .map_err(|e| CalibError::Failed(format!("{}: {e}", report.display())))?;
            for c in v["cameras"].as_array().into_iter().flatten() {
                if let (Some(id), Some(rms)) = (c["id"].as_u64(), c["rms_px"].as_f64()) {
                    if let (Ok(id), true) = (u32::try_from(id), rms.is_finite() && rms >= 0.0) {
                        residual_rms_px.insert(id, rms);
                    }
                }
            }
        }
        Ok(CalibrationFolder {
            cameras,
            residual_rms_px,
        })
    }
}
