//! Calibration exports and imports in other tools' formats (mrcal's `.cameramodel` lives in
//! `cameramodel.rs`): OpenCV FileStorage YAML, COLMAP text models, Kalibr `camchain.yaml`,
//! and nerfstudio's pose convention. Each writer has a reader for its own output so the round
//! trip is tested; the readers parse the subset these tools write, not all of YAML. A
//! calibration folder writes cameras only, never a file naming images it lacks: datasets with
//! images are `parallax_recon::export`'s.
//!
//! Pixel conventions: OpenCV and Kalibr put pixel centres at integers, as Parallax does;
//! COLMAP and nerfstudio put the top-left pixel's centre at (0.5, 0.5), so their cx, cy are
//! ours + 0.5.

pub mod colmap;
pub mod kalibr;
pub mod nearest;
pub mod nerfstudio;
pub mod opencv;

use crate::lens::LensError;
use thiserror::Error;

/// Errors of export and import.
#[derive(Debug, Error)]
pub enum ExportError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{format}: camera {camera}: lens model {model} has no equivalent in this format")]
    Unsupported {
        format: &'static str,
        camera: u32,
        model: &'static str,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {source}")]
    Lens { path: String, source: LensError },
}

pub(crate) fn write_file(path: &std::path::Path, text: &str) -> Result<(), ExportError> {
    std::fs::write(path, text).map_err(|source| ExportError::Io {
        path: path.display().to_string(),
        source,
    })
}

pub(crate) fn read_file(path: &std::path::Path) -> Result<String, ExportError> {
    std::fs::read_to_string(path).map_err(|source| ExportError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Row-major 3×3 of a rotation (shared by the formats and rectification).
pub fn rot_rows(r: glam::DMat3) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = r.col(j)[i];
        }
    }
    m
}

/// Rotation from row-major rows.
pub fn rot_from_rows(m: [[f64; 3]; 3]) -> glam::DMat3 {
    glam::DMat3::from_cols(
        glam::DVec3::new(m[0][0], m[1][0], m[2][0]),
        glam::DVec3::new(m[0][1], m[1][1], m[2][1]),
        glam::DVec3::new(m[0][2], m[1][2], m[2][2]),
    )
}

/// Numbers in a `[a, b, c]` list (spaces, newlines allowed).
pub(crate) fn parse_list(s: &str) -> Option<Vec<f64>> {
    let inner = s.trim().strip_prefix('[')?.strip_suffix(']')?;
    inner
        .split(',')
        .map(|x| x.trim())
        .filter(|x| !x.is_empty())
        .map(|x| x.parse::<f64>().ok())
        .collect()
}

#[cfg(test)]
pub(crate) mod test_rig {
    use crate::{CalibratedCamera, Lens, LensModelKind};
    use parallax_core::Rt;

    /// Two cameras with distortion and a 12 cm baseline, camera 0 at the rig origin.
    pub fn rig(kind: LensModelKind) -> Vec<CalibratedCamera> {
        let dist: &[f64] = match kind {
            LensModelKind::Pinhole => &[],
            LensModelKind::OpenCv4 => &[-0.28, 0.09, 0.001, -0.0005],
            LensModelKind::OpenCv5 => &[-0.28, 0.09, 0.001, -0.0005, 0.01],
            LensModelKind::OpenCv8 => &[-0.28, 0.09, 0.001, -0.0005, 0.01, 0.02, -0.03, 0.004],
            LensModelKind::Kb4 => &[0.0035, 0.0007, -0.002, 0.0002],
            _ => &[],
        };
        (0..2)
            .map(|i| {
                let mut p = vec![531.5 + i as f64, 533.25, 319.75 + 2.0 * i as f64, 241.125];
                p.extend_from_slice(dist);
                CalibratedCamera {
                    id: i,
                    lens: Lens::new(kind, p).unwrap(),
                    cam_from_rig: if i == 0 {
                        Rt::IDENTITY
                    } else {
                        Rt {
                            r: [0.0067, 0.0045, -0.0035],
                            t: [-0.12, 0.0011, 0.0005],
                        }
                    },
                    width: 640,
                    height: 480,
                }
            })
            .collect()
    }

    /// Round trips print through decimal text: 1e-12 relative is what 17 significant digits
    /// and the Rodrigues ↔ matrix conversion keep.
    pub const ROUNDTRIP_TOL: f64 = 1e-9;

    pub fn assert_same(a: &[CalibratedCamera], b: &[CalibratedCamera]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert_eq!(
                (x.id, x.width, x.height, x.lens.kind),
                (y.id, y.width, y.height, y.lens.kind)
            );
            for (p, q) in x.lens.params.iter().zip(&y.lens.params) {
                assert!(
                    (p - q).abs() <= ROUNDTRIP_TOL,
                    "camera {}: params {:?} vs {:?}",
                    x.id,
                    x.lens.params,
                    y.lens.params
                );
            }
            for k in 0..3 {
                assert!(
                    (x.cam_from_rig.r[k] - y.cam_from_rig.r[k]).abs() <= ROUNDTRIP_TOL,
                    "r {:?} {:?}",
                    x.cam_from_rig,
                    y.cam_from_rig
                );
                assert!(
                    (x.cam_from_rig.t[k] - y.cam_from_rig.t[k]).abs() <= ROUNDTRIP_TOL,
                    "t {:?} {:?}",
                    x.cam_from_rig,
                    y.cam_from_rig
                );
            }
        }
    }
}
