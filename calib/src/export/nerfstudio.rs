//! nerfstudio `transforms.json`: one frame per camera with its own intrinsics (`fl_x`,
//! `fl_y`, `cx`, `cy`, `w`, `h`, `k1`..`k4`, `p1`, `p2`), a top-level `camera_model`
//! (PINHOLE, OPENCV for OPENCV4/5 (k3 is nerfstudio's k3), OPENCV_FISHEYE for KB4; one model
//! for the whole file, as nerfstudio requires) and `transform_matrix`: camera-to-world in
//! OpenGL axes (x right, y up, z backwards), world = rig. nerfstudio samples pixel centres at
//! +0.5, so its cx, cy are ours + 0.5.

use super::{read_file, rot_from_rows, write_file, ExportError};
use crate::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::Rt;
use serde_json::{json, Value};
use std::path::Path;

/// nerfstudio's pixel centres sit at half-integers.
const PIXEL_CENTRE_SHIFT: f64 = 0.5;

fn model_name(cam: &CalibratedCamera) -> Result<&'static str, ExportError> {
    Ok(match cam.lens.kind {
        LensModelKind::Pinhole => "PINHOLE",
        LensModelKind::OpenCv4 | LensModelKind::OpenCv5 => "OPENCV",
        LensModelKind::Kb4 => "OPENCV_FISHEYE",
        k => {
            return Err(ExportError::Unsupported {
                format: "nerfstudio",
                camera: cam.id,
                model: k.mrcal_name(),
            })
        }
    })
}

/// OpenGL camera-to-world 4×4 (row-major) of `cam_from_rig`.
pub fn c2w_opengl(cam_from_rig: &Rt) -> [[f64; 4]; 4] {
    let rig_from_cam = cam_from_rig.inverse();
    let mut m = rig_from_cam.to_matrix4();
    // OpenCV camera axes (y down, z forward) → OpenGL (y up, z backwards): negate columns 1, 2.
    for row in m.iter_mut().take(3) {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    m
}

/// The transforms.json value; image paths are `images/camera-<id>.png`.
pub fn to_value(cams: &[CalibratedCamera]) -> Result<Value, ExportError> {
    let mut model = None;
    let mut frames = Vec::new();
    for cam in cams {
        let name = model_name(cam)?;
        if model.is_some_and(|m| m != name) {
            return Err(ExportError::Unsupported {
                format: "nerfstudio (one camera_model per file)",
                camera: cam.id,
                model: cam.lens.kind.mrcal_name(),
            });
        }
        model = Some(name);
        let p = &cam.lens.params;
        let d = |i: usize| p.get(i).copied().unwrap_or(0.0);
        let (k1, k2, k3, k4, p1, p2) = match cam.lens.kind {
            LensModelKind::Kb4 => (d(4), d(5), d(6), d(7), 0.0, 0.0),
            _ => (d(4), d(5), d(8), 0.0, d(6), d(7)),
        };
        frames.push(json!({
            "file_path": format!("images/camera-{}.png", cam.id),
            "camera_id": cam.id,
            "fl_x": p[0], "fl_y": p[1],
            "cx": p[2] + PIXEL_CENTRE_SHIFT, "cy": p[3] + PIXEL_CENTRE_SHIFT,
            "w": cam.width, "h": cam.height,
            "k1": k1, "k2": k2, "k3": k3, "k4": k4, "p1": p1, "p2": p2,
            "transform_matrix": c2w_opengl(&cam.cam_from_rig),
        }));
    }
    Ok(json!({"camera_model": model.unwrap_or("PINHOLE"), "frames": frames}))
}

/// Writes `path` (usually `transforms.json`).
pub fn write(path: &Path, cams: &[CalibratedCamera]) -> Result<(), ExportError> {
    let v = to_value(cams)?;
    write_file(path, &serde_json::to_string_pretty(&v).unwrap_or_default())
}

/// Reads a file written by [`write`].
pub fn read(path: &Path) -> Result<Vec<CalibratedCamera>, ExportError> {
    let text = read_file(path)?;
    let origin = path.display().to_string();
    let v: Value = serde_json::from_str(&text).map_err(|e| ExportError::Parse {
        path: origin.clone(),
        message: e.to_string(),
    })?;
    from_value(&v, &origin)
}

/// Parses a transforms.json value.
#[allow(clippy::needless_range_loop)] // index loops mirror the maths
pub fn from_value(v: &Value, origin: &str) -> Result<Vec<CalibratedCamera>, ExportError> {
    let err = |m: String| ExportError::Parse {
        path: origin.to_string(),
        message: m,
    };
    let model = v["camera_model"].as_str().unwrap_or("PINHOLE");
    let frames = v["frames"]
        .as_array()
        .ok_or_else(|| err("no frames".into()))?;
    let mut out = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let g = |k: &str| -> Result<f64, ExportError> {
            f[k].as_f64()
                .or_else(|| v[k].as_f64())
                .ok_or_else(|| err(format!("frame {i}: missing `{k}`")))
        };
        let o = |k: &str| f[k].as_f64().or_else(|| v[k].as_f64()).unwrap_or(0.0);
        let core = vec![
            g("fl_x")?,
            g("fl_y")?,
            g("cx")? - PIXEL_CENTRE_SHIFT,
            g("cy")? - PIXEL_CENTRE_SHIFT,
        ];
        let (kind, extra) = match model {
            "PINHOLE" => (LensModelKind::Pinhole, vec![]),
            "OPENCV" if o("k3") == 0.0 => (
                LensModelKind::OpenCv4,
                vec![o("k1"), o("k2"), o("p1"), o("p2")],
            ),
            "OPENCV" => (
                LensModelKind::OpenCv5,
                vec![o("k1"), o("k2"), o("p1"), o("p2"), o("k3")],
            ),
            "OPENCV_FISHEYE" => (LensModelKind::Kb4, vec![o("k1"), o("k2"), o("k3"), o("k4")]),
            m => return Err(err(format!("camera_model {m}"))),
        };
        let lens = Lens::new(kind, core.into_iter().chain(extra).collect()).map_err(|source| {
            ExportError::Lens {
                path: origin.to_string(),
                source,
            }
        })?;
        let m = f["transform_matrix"]
            .as_array()
            .ok_or_else(|| err(format!("frame {i}: no transform_matrix")))?;
        let at = |r: usize, c: usize| m.get(r).and_then(|row| row.get(c)).and_then(Value::as_f64);
        let mut rows = [[0.0; 3]; 3];
        let mut t = [0.0; 3];
        for r in 0..3 {
            for c in 0..3 {
                // Undo the OpenGL flip of columns 1 and 2.
                let s = if c == 0 { 1.0 } else { -1.0 };
                rows[r][c] = s * at(r, c).ok_or_else(|| err(format!("frame {i}: bad matrix")))?;
            }
            t[r] = at(r, 3).ok_or_else(|| err(format!("frame {i}: bad matrix")))?;
        }
        let rig_from_cam = Rt::from_rotation_translation(rot_from_rows(rows), glam::DVec3::from(t));
        out.push(CalibratedCamera {
            id: f["camera_id"].as_u64().map_or(i as u32, |x| x as u32),
            lens,
            cam_from_rig: rig_from_cam.inverse(),
            width: g("w")? as u32,
            height: g("h")? as u32,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::test_rig::{assert_same, rig};

    #[test]
    fn round_trip_and_opengl_axes() {
        for kind in [
            LensModelKind::Pinhole,
            LensModelKind::OpenCv4,
            LensModelKind::OpenCv5,
            LensModelKind::Kb4,
        ] {
            let cams = rig(kind);
            let v = to_value(&cams).unwrap();
            assert_same(&cams, &from_value(&v, "mem").unwrap());
        }
        // Camera 1 sits at +12 cm along the rig's x (t = −R c): its OpenGL c2w translation
        // is its centre, and its third column (backwards) is −(optical axis).
        let cams = rig(LensModelKind::OpenCv4);
        let m = c2w_opengl(&cams[1].cam_from_rig);
        assert!((m[0][3] - 0.12).abs() < 1e-3, "centre x = {}", m[0][3]);
        assert!(m[2][2] < -0.99, "OpenGL z must point backwards: {m:?}");
    }
}
