//! OpenCV FileStorage YAML, one file per camera: `image_width`, `image_height`,
//! `camera_matrix` (3×3), `distortion_coefficients` (1×N in OpenCV's order k1 k2 p1 p2 [k3
//! [k4 k5 k6 [s1 s2 s3 s4]]], the same as mrcal's OPENCVn; KB4 writes its 4 fisheye
//! coefficients and `distortion_model: fisheye`), `R`, `T` (`cam_from_rig`, metres) and
//! `camera_id`. Loads with `cv2.FileStorage(path, cv2.FILE_STORAGE_READ)`.

use super::{read_file, rot_from_rows, rot_rows, write_file, ExportError};
use crate::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::Rt;
use std::path::Path;

fn matrix(name: &str, rows: usize, cols: usize, data: &[f64]) -> String {
    let vals: Vec<String> = data.iter().map(|v| format!("{v:.17e}")).collect();
    format!(
        "{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {} ]\n",
        vals.join(", ")
    )
}

/// The FileStorage text of one camera.
pub fn to_string(cam: &CalibratedCamera) -> Result<String, ExportError> {
    let p = &cam.lens.params;
    let (model, dist): (&str, &[f64]) = match cam.lens.kind {
        LensModelKind::Pinhole => ("plumb_bob", &[]),
        LensModelKind::OpenCv4
        | LensModelKind::OpenCv5
        | LensModelKind::OpenCv8
        | LensModelKind::OpenCv12 => ("plumb_bob", &p[4..]),
        LensModelKind::Kb4 => ("fisheye", &p[4..]),
        LensModelKind::Stereographic | LensModelKind::SplinedStereographic(_) => {
            return Err(ExportError::Unsupported {
                format: "OpenCV",
                camera: cam.id,
                model: cam.lens.kind.mrcal_name(),
            })
        }
    };
    let mut s = String::from("%YAML:1.0\n---\n");
    s += &format!("camera_id: {}\n", cam.id);
    s += &format!("image_width: {}\nimage_height: {}\n", cam.width, cam.height);
    s += &format!("distortion_model: {model}\n");
    s += &matrix(
        "camera_matrix",
        3,
        3,
        &[p[0], 0.0, p[2], 0.0, p[1], p[3], 0.0, 0.0, 1.0],
    );
    let d: Vec<f64> = if dist.is_empty() {
        vec![0.0; 4]
    } else {
        dist.to_vec()
    };
    s += &matrix("distortion_coefficients", 1, d.len(), &d);
    let r = rot_rows(cam.cam_from_rig.rotation());
    s += &matrix("R", 3, 3, &r.concat());
    s += &matrix("T", 3, 1, &cam.cam_from_rig.t);
    Ok(s)
}

/// Writes one camera's file.
pub fn write(path: &Path, cam: &CalibratedCamera) -> Result<(), ExportError> {
    write_file(path, &to_string(cam)?)
}

/// Reads a file written by [`write`] (or OpenCV with the same keys).
pub fn read(path: &Path) -> Result<CalibratedCamera, ExportError> {
    parse(&read_file(path)?, &path.display().to_string())
}

/// Parses FileStorage text; `origin` names it in errors.
pub fn parse(text: &str, origin: &str) -> Result<CalibratedCamera, ExportError> {
    let err = |m: String| ExportError::Parse {
        path: origin.to_string(),
        message: m,
    };
    let scalar = |key: &str| -> Option<String> {
        text.lines().find_map(|l| {
            let l = l.trim();
            l.strip_prefix(key)
                .and_then(|r| r.strip_prefix(':'))
                .map(|v| v.trim().trim_matches('"').to_string())
        })
    };
    let matrix = |key: &str| -> Result<Vec<f64>, ExportError> {
        let start = text
            .find(&format!("{key}: !!opencv-matrix"))
            .ok_or_else(|| err(format!("missing matrix `{key}`")))?;
        let rest = &text[start..];
        let d = rest
            .find("data:")
            .ok_or_else(|| err(format!("`{key}`: no data")))?;
        let after = &rest[d + 5..];
        let end = after
            .find(']')
            .ok_or_else(|| err(format!("`{key}`: unterminated data")))?;
        super::parse_list(&after[..=end]).ok_or_else(|| err(format!("`{key}`: bad numbers")))
    };
    let num = |key: &str| -> Result<u32, ExportError> {
        scalar(key)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| err(format!("missing or bad `{key}`")))
    };
    let k = matrix("camera_matrix")?;
    if k.len() != 9 {
        return Err(err("camera_matrix must be 3x3".into()));
    }
    let d = matrix("distortion_coefficients")?;
    let fisheye = scalar("distortion_model").as_deref() == Some("fisheye");
    let zero = d.iter().all(|&v| v == 0.0);
    let kind = match (fisheye, d.len()) {
        (true, 4) => LensModelKind::Kb4,
        (false, 4) if zero => LensModelKind::Pinhole,
        (false, 4) => LensModelKind::OpenCv4,
        (false, 5) => LensModelKind::OpenCv5,
        (false, 8) => LensModelKind::OpenCv8,
        (false, 12) => LensModelKind::OpenCv12,
        (_, n) => return Err(err(format!("{n} distortion coefficients"))),
    };
    let mut params = vec![k[0], k[4], k[2], k[5]];
    if kind != LensModelKind::Pinhole {
        params.extend_from_slice(&d);
    }
    let lens = Lens::new(kind, params).map_err(|source| ExportError::Lens {
        path: origin.to_string(),
        source,
    })?;
    let r = matrix("R")?;
    let t = matrix("T")?;
    if r.len() != 9 || t.len() != 3 {
        return Err(err("R must be 3x3 and T 3x1".into()));
    }
    let rot = rot_from_rows([[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]]);
    Ok(CalibratedCamera {
        id: scalar("camera_id")
            .and_then(|v| v.parse().ok())
            .unwrap_or(0),
        lens,
        cam_from_rig: Rt::from_rotation_translation(rot, glam::DVec3::new(t[0], t[1], t[2])),
        width: num("image_width")?,
        height: num("image_height")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::test_rig::{assert_same, rig};

    #[test]
    fn round_trip_every_supported_model() {
        for kind in [
            LensModelKind::Pinhole,
            LensModelKind::OpenCv4,
            LensModelKind::OpenCv5,
            LensModelKind::OpenCv8,
            LensModelKind::Kb4,
        ] {
            let cams = rig(kind);
            let back: Vec<CalibratedCamera> = cams
                .iter()
                .map(|c| parse(&to_string(c).unwrap(), "mem").unwrap())
                .collect();
            assert_same(&cams, &back);
        }
    }
}
