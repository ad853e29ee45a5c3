//! The drift check over a stored recording (`parallax session drift REC --calibration CAL`):
//! the same detector as the live hook, on the recording's checked framesets.

use std::path::Path;

use parallax_capture::record::reader::SessionReader;
use parallax_core::rig::Rig;
use parallax_core::ImageU8;
use serde::Serialize;

use super::{DriftAlert, DriftDetector, DriftError, DriftOptions, DriftSample};
use crate::detect::imageio::{self, ImageSource};
use crate::CalibratedCamera;

/// What a recording's drift check found.
#[derive(Clone, Debug, Serialize)]
pub struct RecordingDrift {
    pub session_id: String,
    pub framesets: usize,
    pub framesets_checked: usize,
    pub tolerance_deg: f64,
    pub subsample: u64,
    pub alerts: Vec<DriftAlert>,
    pub samples: Vec<DriftSample>,
}

fn rec_err(dir: &Path, what: impl std::fmt::Display) -> DriftError {
    DriftError::Options(format!("{}: {what}", dir.display()))
}

/// Runs the detector over recording `dir` with calibration `cams`. A recording camera is the
/// calibrated camera whose id is its index in the recording's `rig.toml` (or, without one, its
/// id read as a number), as `parallax calibrate --session` numbers them; cameras without a
/// calibration are an error naming them. Flagged frames count as missing.
pub fn check_recording(
    dir: &Path,
    cams: &[CalibratedCamera],
    opts: DriftOptions,
) -> Result<RecordingDrift, DriftError> {
    let reader = SessionReader::open(dir).map_err(|e| rec_err(dir, e))?;
    let m = reader.manifest();
    let rig_path = dir.join(&m.rig_file);
    let rig = if rig_path.is_file() {
        Some(Rig::load(&rig_path).map_err(|e| rec_err(&rig_path, e))?)
    } else {
        None
    };
    // Calibration order → recording camera id.
    let mut rec_id: Vec<Option<String>> = vec![None; cams.len()];
    for c in &m.cameras {
        let id = match &rig {
            Some(r) => r
                .cameras
                .iter()
                .position(|rc| rc.id == c.id)
                .map(|i| i as u32),
            None => c.id.parse::<u32>().ok(),
        };
        let k = id
            .and_then(|id| cams.iter().position(|cal| cal.id == id))
            .ok_or_else(|| {
                rec_err(
                    dir,
                    format!(
                        "recording camera `{}` has no calibrated camera (calibrated ids: {:?})",
                        c.id,
                        cams.iter().map(|c| c.id).collect::<Vec<_>>()
                    ),
                )
            })?;
        rec_id[k] = Some(c.id.clone());
    }
    let mut det = DriftDetector::new(cams.to_vec(), opts)?;
    let sets = reader.framesets();
    let mut out = RecordingDrift {
        session_id: m.session_id.clone(),
        framesets: sets.len(),
        framesets_checked: 0,
        tolerance_deg: det.tolerance_deg(),
        subsample: det.opts.subsample,
        alerts: Vec::new(),
        samples: Vec::new(),
    };
    for (&index, rows) in &sets {
        if !det.due(index) {
            continue;
        }
        let mut imgs: Vec<Option<ImageU8>> = vec![None; cams.len()];
        for (k, id) in rec_id.iter().enumerate() {
            let Some(row) = id
                .as_ref()
                .and_then(|id| rows.iter().find(|r| &r.camera == id))
            else {
                continue;
            };
            if parallax_core::FrameFlags(row.flags).is_unusable() {
                continue;
            }
            let src = ImageSource::of_row(dir, row).map_err(|e| rec_err(dir, e))?;
            // A frame that no longer decodes (cut by a power loss) is a missing frame.
            let Ok(img) = imageio::load(&src) else {
                continue;
            };
            imgs[k] = Some(ImageU8 {
                width: img.width,
                height: img.height,
                channels: img.channels,
                data: img.to_u8(),
            });
        }
        let refs: Vec<Option<&ImageU8>> = imgs.iter().map(|i| i.as_ref()).collect();
        let s = det.process(index, &refs)?;
        out.framesets_checked += 1;
        out.alerts.extend(s.alerts.iter().cloned());
        out.samples.push(s);
    }
    Ok(out)
}
