//! Ground truth (`calib-bench-truth`, FORMAT.md) and the metrics of `score.py`: focal %,
//! principal point, extrinsic rotation / translation errors of cameras 1..N−1, and the
//! projection difference (fit and observed-cells figures) per camera, worst camera reported.

use std::path::Path;

use parallax_core::pose::RtJson;
use parallax_core::Rt;
use serde::{Deserialize, Serialize};

use super::projection_diff::{projection_diff, ProjectionDiff};
use crate::cameramodel::CameraModel;
use crate::dataset::{Dataset, DatasetError};
use crate::lens::{Lens, LensModelKind};

#[derive(Deserialize)]
struct RawTruth {
    format: String,
    cameras: Vec<RawTruthCamera>,
    #[serde(default)]
    board_warp: Option<RawWarp>,
}

#[derive(Deserialize)]
struct RawTruthCamera {
    id: i64,
    lensmodel: String,
    intrinsics: Vec<f64>,
    rt_cam_from_rig: RtJson,
}

#[derive(Deserialize)]
struct RawWarp {
    kx_m: f64,
    ky_m: f64,
}

/// True camera.
#[derive(Clone, Debug)]
pub struct TruthCamera {
    pub id: i64,
    pub lens: Lens,
    pub rt_cam_from_rig: Rt,
}

/// A truth file.
#[derive(Clone, Debug)]
pub struct Truth {
    pub cameras: Vec<TruthCamera>,
    pub warp: [f64; 2],
}

impl Truth {
    pub fn load(path: &Path) -> Result<Truth, DatasetError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
            path: p.clone(),
            source,
        })?;
        let raw: RawTruth = serde_json::from_str(&text).map_err(|source| DatasetError::Json {
            path: p.clone(),
            source,
            hint: String::new(),
        })?;
        if raw.format != "calib-bench-truth" {
            return Err(DatasetError::Format {
                path: p,
                got: raw.format,
            });
        }
        let mut cameras = Vec::new();
        for c in raw.cameras {
            let kind = LensModelKind::from_name(&c.lensmodel).map_err(|source| {
                DatasetError::UnknownLensModel {
                    path: p.clone(),
                    camera: c.id,
                    source,
                }
            })?;
            let lens = Lens::new(kind, c.intrinsics).map_err(|e| DatasetError::Invalid {
                path: p.clone(),
                what: format!("camera {}: {e}", c.id),
            })?;
            cameras.push(TruthCamera {
                id: c.id,
                lens,
                rt_cam_from_rig: Rt::from(&c.rt_cam_from_rig),
            });
        }
        Ok(Truth {
            cameras,
            warp: raw.board_warp.map_or([0.0; 2], |w| [w.kx_m, w.ky_m]),
        })
    }
}

/// Per-camera metrics.
#[derive(Clone, Debug, Serialize)]
pub struct CameraScore {
    pub id: i64,
    pub focal_err_pct: f64,
    pub pp_err_px: f64,
    pub rot_err_deg: f64,
    pub trans_err_mm: f64,
    pub diff: ProjectionDiff,
}

/// Worst-camera metrics (score.py's top level).
#[derive(Clone, Debug, Serialize)]
pub struct Score {
    pub focal_err_pct: f64,
    pub pp_err_px: f64,
    /// Cameras 1..N−1; `None` for one camera.
    pub rot_err_deg: Option<f64>,
    pub trans_err_mm: Option<f64>,
    pub diff_fit_worst_px: f64,
    pub diff_fit_median_px: f64,
    pub diff_fit_worst_observed_px: f64,
    pub cams: Vec<CameraScore>,
}

/// Scores solved models (in dataset camera order) against the truth.
pub fn score(ds: &Dataset, truth: &Truth, solved: &[CameraModel]) -> Score {
    let mut cams = Vec::new();
    for (c, spec) in ds.cameras.iter().enumerate() {
        let Some(t) = truth.cameras.iter().find(|t| t.id == spec.id) else {
            continue;
        };
        let s = &solved[c];
        let tp = &t.lens.params;
        let sp = &s.lens.params;
        let focal = ((sp[0] - tp[0]).abs() / tp[0]).max((sp[1] - tp[1]).abs() / tp[1]) * 100.0;
        let pp = ((sp[2] - tp[2]).powi(2) + (sp[3] - tp[3]).powi(2)).sqrt();
        let err = s.rt_cam_from_rig.compose(&t.rt_cam_from_rig.inverse());
        let corners: Vec<[f64; 2]> = ds
            .observations
            .iter()
            .filter(|o| o.camera == c)
            .flat_map(|o| o.corners.iter().flatten().copied())
            .collect();
        let diff = projection_diff(
            &t.lens,
            &s.lens,
            spec.image_width,
            spec.image_height,
            &corners,
        );
        cams.push(CameraScore {
            id: spec.id,
            focal_err_pct: focal,
            pp_err_px: pp,
            rot_err_deg: err.angle_rad().to_degrees(),
            trans_err_mm: err.translation().length() * 1e3,
            diff,
        });
    }
    let worst = |f: &dyn Fn(&CameraScore) -> f64, skip: usize| {
        cams.iter()
            .skip(skip)
            .map(f)
            .fold(f64::NAN, |a, b| if a.is_nan() || b > a { b } else { a })
    };
    let multi = cams.len() > 1;
    Score {
        focal_err_pct: worst(&|c| c.focal_err_pct, 0),
        pp_err_px: worst(&|c| c.pp_err_px, 0),
        rot_err_deg: multi.then(|| worst(&|c| c.rot_err_deg, 1)),
        trans_err_mm: multi.then(|| worst(&|c| c.trans_err_mm, 1)),
        diff_fit_worst_px: worst(&|c| c.diff.worst_px, 0),
        diff_fit_median_px: worst(&|c| c.diff.median_px, 0),
        diff_fit_worst_observed_px: worst(&|c| c.diff.worst_observed_px, 0),
        cams,
    }
}
