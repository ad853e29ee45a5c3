//! Kalibr `camchain.yaml`: `camN` blocks with `camera_model: pinhole`, `intrinsics: [fu, fv,
//! pu, pv]`, `distortion_model` (`radtan` k1 k2 r1 r2 for OPENCV4, `equidistant` k1..k4 for
//! KB4, `none` for PINHOLE), `distortion_coeffs`, `resolution`, and for N ≥ 1 `T_cn_cnm1`
//! (camera N from camera N−1, 4×4). Kalibr's rig frame is cam0: reading gives
//! `cam_from_rig` relative to the first camera. Pixel centres at integers, as ours.

use super::{read_file, rot_from_rows, write_file, ExportError};
use crate::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::Rt;
use std::path::Path;

/// Plain decimals from this magnitude up to [`YAML_PLAIN_MAX`]; exponent form outside.
const YAML_PLAIN_MIN: f64 = 1e-4;
const YAML_PLAIN_MAX: f64 = 1e15;

/// A number that YAML 1.1 (PyYAML's `safe_load`, which Kalibr's ConfigReader uses) reads as
/// a float. Its float pattern is `[-+]?([0-9][0-9_]*)?\.[0-9.]*([eE][-+][0-9]+)?`: a dot is
/// required and an exponent needs its sign, so `1481.6074196187026`, `0.0` and
/// `1.2345e-7` / `1.0e+20` (with the sign) — never `1.48e3` or `0e0`, which come back as
/// strings. Shortest round-trip digits (Rust's `Display`).
pub fn yaml_float(x: f64) -> String {
    if x.is_nan() {
        return ".nan".into();
    }
    if x.is_infinite() {
        return if x > 0.0 {
            ".inf".into()
        } else {
            "-.inf".into()
        };
    }
    let a = x.abs();
    if a == 0.0 || (YAML_PLAIN_MIN..YAML_PLAIN_MAX).contains(&a) {
        let s = format!("{x}");
        return if s.contains('.') { s } else { format!("{s}.0") };
    }
    let s = format!("{x:e}");
    let (mant, exp) = s.split_once('e').unwrap_or((&s, "0"));
    let mant = if mant.contains('.') {
        mant.to_string()
    } else {
        format!("{mant}.0")
    };
    let exp = if exp.starts_with('-') {
        exp.to_string()
    } else {
        format!("+{exp}")
    };
    format!("{mant}e{exp}")
}

fn fmt_list(v: &[f64]) -> String {
    let s: Vec<String> = v.iter().map(|&x| yaml_float(x)).collect();
    format!("[{}]", s.join(", "))
}

/// camchain.yaml text; cameras in the given order (cam0, cam1, …), without overlap
/// information (`cam_overlaps: []`); see [`to_string_with_overlaps`].
pub fn to_string(cams: &[CalibratedCamera]) -> Result<String, ExportError> {
    to_string_with_overlaps(cams, &[])
}

/// Which cameras (indices into the camchain order) saw the board in a frame with each camera:
/// Kalibr's `cam_overlaps`. `frames[c]` are the frame ids camera `c` observed.
pub fn overlaps_from_frames(frames: &[Vec<i64>]) -> Vec<Vec<usize>> {
    (0..frames.len())
        .map(|a| {
            (0..frames.len())
                .filter(|&b| b != a && frames[a].iter().any(|f| frames[b].contains(f)))
                .collect()
        })
        .collect()
}

/// camchain.yaml text with `cam_overlaps` per camera (`overlaps[n]`: the camchain indices
/// of the cameras overlapping camera n; missing entries are written as `[]`).
pub fn to_string_with_overlaps(
    cams: &[CalibratedCamera],
    overlaps: &[Vec<usize>],
) -> Result<String, ExportError> {
    let mut s = String::new();
    for (n, cam) in cams.iter().enumerate() {
        let p = &cam.lens.params;
        let (dm, dc): (&str, &[f64]) = match cam.lens.kind {
            LensModelKind::Pinhole => ("none", &[]),
            LensModelKind::OpenCv4 => ("radtan", &p[4..8]),
            LensModelKind::Kb4 => ("equidistant", &p[4..8]),
            k => {
                return Err(ExportError::Unsupported {
                    format: "Kalibr",
                    camera: cam.id,
                    model: k.mrcal_name(),
                })
            }
        };
        s += &format!("cam{n}:\n");
        if n > 0 {
            let cn_from_cnm1 = cam
                .cam_from_rig
                .compose(&cams[n - 1].cam_from_rig.inverse());
            let m = cn_from_cnm1.to_matrix4();
            s += "  T_cn_cnm1:\n";
            for row in m {
                s += &format!("  - {}\n", fmt_list(&row));
            }
        }
        let ov: Vec<String> = overlaps
            .get(n)
            .map(|v| v.iter().map(|i| i.to_string()).collect())
            .unwrap_or_default();
        s += &format!("  cam_overlaps: [{}]\n", ov.join(", "));
        s += &format!("  camera_id: {}\n", cam.id);
        s += "  camera_model: pinhole\n";
        s += &format!("  intrinsics: {}\n", fmt_list(&p[..4]));
        s += &format!("  distortion_model: {dm}\n");
        s += &format!("  distortion_coeffs: {}\n", fmt_list(dc));
        s += &format!("  resolution: [{}, {}]\n", cam.width, cam.height);
        s += &format!("  rostopic: /cam{n}/image_raw\n");
    }
    Ok(s)
}

/// Writes `path` (usually `camchain.yaml`).
pub fn write(path: &Path, cams: &[CalibratedCamera]) -> Result<(), ExportError> {
    write_file(path, &to_string(cams)?)
}

/// Writes `path` with `cam_overlaps` (see [`to_string_with_overlaps`]).
pub fn write_with_overlaps(
    path: &Path,
    cams: &[CalibratedCamera],
    overlaps: &[Vec<usize>],
) -> Result<(), ExportError> {
    write_file(path, &to_string_with_overlaps(cams, overlaps)?)
}

/// Reads a camchain written by [`write`] (or Kalibr with the same keys).
pub fn read(path: &Path) -> Result<Vec<CalibratedCamera>, ExportError> {
    parse(&read_file(path)?, &path.display().to_string())
}

/// Parses camchain text.
pub fn parse(text: &str, origin: &str) -> Result<Vec<CalibratedCamera>, ExportError> {
    let err = |m: String| ExportError::Parse {
        path: origin.to_string(),
        message: m,
    };
    // Split into camN blocks.
    let mut blocks: Vec<Vec<&str>> = Vec::new();
    for line in text.lines() {
        if line.starts_with("cam") && line.trim_end().ends_with(':') {
            blocks.push(Vec::new());
        } else if let Some(b) = blocks.last_mut() {
            b.push(line);
        }
    }
    let mut out: Vec<CalibratedCamera> = Vec::new();
    for (n, b) in blocks.iter().enumerate() {
        let key = |k: &str| -> Option<&str> {
            b.iter().find_map(|l| {
                l.trim()
                    .strip_prefix(k)
                    .and_then(|r| r.strip_prefix(':'))
                    .map(str::trim)
            })
        };
        let list = |k: &str| -> Result<Vec<f64>, ExportError> {
            key(k)
                .and_then(super::parse_list)
                .ok_or_else(|| err(format!("cam{n}: missing or bad `{k}`")))
        };
        let intr = list("intrinsics")?;
        let dist = list("distortion_coeffs")?;
        let res = list("resolution")?;
        if intr.len() != 4 || res.len() != 2 {
            return Err(err(format!(
                "cam{n}: intrinsics need 4 values, resolution 2"
            )));
        }
        let kind = match (key("distortion_model"), dist.len()) {
            (Some("none"), 0) => LensModelKind::Pinhole,
            (Some("radtan"), 4) => LensModelKind::OpenCv4,
            (Some("equidistant"), 4) => LensModelKind::Kb4,
            (m, l) => {
                return Err(err(format!(
                    "cam{n}: distortion {m:?} with {l} coefficients"
                )))
            }
        };
        let lens = Lens::new(kind, intr.into_iter().chain(dist).collect()).map_err(|source| {
            ExportError::Lens {
                path: origin.to_string(),
                source,
            }
        })?;
        let cam_from_rig = if n == 0 {
            Rt::IDENTITY
        } else {
            let start = b
                .iter()
                .position(|l| l.trim() == "T_cn_cnm1:")
                .ok_or_else(|| err(format!("cam{n}: missing T_cn_cnm1")))?;
            let rows: Vec<Vec<f64>> = b[start + 1..start + 5]
                .iter()
                .map(|l| l.trim().strip_prefix('-').and_then(super::parse_list))
                .collect::<Option<_>>()
                .ok_or_else(|| err(format!("cam{n}: bad T_cn_cnm1")))?;
            if rows.iter().any(|r| r.len() != 4) {
                return Err(err(format!("cam{n}: T_cn_cnm1 must be 4x4")));
            }
            let rot = rot_from_rows([
                [rows[0][0], rows[0][1], rows[0][2]],
                [rows[1][0], rows[1][1], rows[1][2]],
                [rows[2][0], rows[2][1], rows[2][2]],
            ]);
            let t = glam::DVec3::new(rows[0][3], rows[1][3], rows[2][3]);
            Rt::from_rotation_translation(rot, t).compose(&out[n - 1].cam_from_rig)
        };
        out.push(CalibratedCamera {
            id: key("camera_id")
                .and_then(|v| v.parse().ok())
                .unwrap_or(n as u32),
            lens,
            cam_from_rig,
            width: res[0] as u32,
            height: res[1] as u32,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::test_rig::{assert_same, rig};

    #[test]
    fn round_trip_radtan_equidistant_none() {
        for kind in [
            LensModelKind::Pinhole,
            LensModelKind::OpenCv4,
            LensModelKind::Kb4,
        ] {
            let mut cams = rig(kind);
            // A third camera makes the chain compose twice.
            let mut c2 = cams[1].clone();
            c2.id = 2;
            c2.cam_from_rig = Rt {
                r: [-0.01, 0.02, 0.003],
                t: [-0.24, 0.002, -0.001],
            };
            cams.push(c2);
            let text = to_string(&cams).unwrap();
            assert_same(&cams, &parse(&text, "mem").unwrap());
        }
        assert!(to_string(&rig(LensModelKind::OpenCv8)).is_err());
    }

    /// PyYAML's YAML 1.1 float pattern, `[-+]?([0-9][0-9_]*)?\.[0-9.]*([eE][-+][0-9]+)?`,
    /// checked by hand (no regex crate here).
    fn yaml11_float(s: &str) -> bool {
        let s = s.strip_prefix(['-', '+']).unwrap_or(s);
        let (mant, exp) = match s.find(['e', 'E']) {
            Some(i) => (&s[..i], Some(&s[i + 1..])),
            None => (s, None),
        };
        let Some(dot) = mant.find('.') else {
            return false;
        };
        let (int, frac) = (&mant[..dot], &mant[dot + 1..]);
        let int_ok = int.is_empty()
            || (int.starts_with(|c: char| c.is_ascii_digit())
                && int.chars().all(|c| c.is_ascii_digit() || c == '_'));
        let frac_ok = frac.chars().all(|c| c.is_ascii_digit() || c == '.');
        let exp_ok = match exp {
            None => true,
            Some(e) => {
                e.len() >= 2
                    && e.starts_with(['-', '+'])
                    && e[1..].chars().all(|c| c.is_ascii_digit())
            }
        };
        int_ok && frac_ok && exp_ok
    }

    #[test]
    fn numbers_are_yaml_1_1_floats_and_round_trip() {
        for x in [
            1_481.607_419_618_702_6,
            0.0,
            -0.0,
            1.0,
            -3.0,
            1e-7,
            -2.5e-12,
            1e20,
            123_456_789.0,
            0.000_123,
            f64::MIN_POSITIVE,
            f64::MAX,
        ] {
            let s = yaml_float(x);
            assert!(yaml11_float(&s), "{x} -> {s}");
            assert_eq!(s.parse::<f64>().unwrap(), x, "{s}");
        }
        assert!(!yaml11_float("1.48160741961870258e3"));
        assert!(!yaml11_float("0e0"));
        assert!(yaml11_float("1.0e+3"));
    }

    #[test]
    fn overlaps_follow_shared_frames() {
        let ov = overlaps_from_frames(&[vec![1, 2], vec![2, 3], vec![7]]);
        assert_eq!(ov, vec![vec![1], vec![0], vec![]]);
        let cams = rig(LensModelKind::OpenCv4);
        let text = to_string_with_overlaps(&cams, &[vec![1], vec![0]]).unwrap();
        assert!(text.contains("cam_overlaps: [1]") && text.contains("cam_overlaps: [0]"));
        assert_same(&cams, &parse(&text, "mem").unwrap());
    }
}
