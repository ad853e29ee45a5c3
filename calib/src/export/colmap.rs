//! COLMAP text model: `cameras.txt` (one camera per rig camera: PINHOLE, OPENCV,
//! FULL_OPENCV or OPENCV_FISHEYE) and `images.txt` (one image per camera, pose
//! `cam_from_world` with world = rig, quaternion w x y z and translation; empty 2-D point
//! lines). COLMAP's principal point is ours + 0.5 (pixel centres at half-integers).
//!
//! On disk a calibration writes the cameras alone ([`write_cameras`]): its `images.txt`
//! names no image, because a calibration has no scene images to name (`parallax export
//! --recording REC --calibration CAL --format colmap` writes a model with its images).

use super::{read_file, write_file, ExportError};
use crate::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::pose::{quat_to_rodrigues, rodrigues_to_quat};
use parallax_core::Rt;
use std::path::Path;

/// COLMAP puts the top-left pixel's centre at (0.5, 0.5).
const PIXEL_CENTRE_SHIFT: f64 = 0.5;

fn model(cam: &CalibratedCamera) -> Result<(&'static str, Vec<f64>), ExportError> {
    let p = &cam.lens.params;
    let core = [
        p[0],
        p[1],
        p[2] + PIXEL_CENTRE_SHIFT,
        p[3] + PIXEL_CENTRE_SHIFT,
    ];
    let with = |rest: &[f64]| core.iter().chain(rest).copied().collect::<Vec<f64>>();
    Ok(match cam.lens.kind {
        LensModelKind::Pinhole => ("PINHOLE", with(&[])),
        LensModelKind::OpenCv4 => ("OPENCV", with(&p[4..8])),
        // FULL_OPENCV: k1 k2 p1 p2 k3 k4 k5 k6.
        LensModelKind::OpenCv5 => (
            "FULL_OPENCV",
            with(&[p[4], p[5], p[6], p[7], p[8], 0.0, 0.0, 0.0]),
        ),
        LensModelKind::OpenCv8 => ("FULL_OPENCV", with(&p[4..12])),
        LensModelKind::Kb4 => ("OPENCV_FISHEYE", with(&p[4..8])),
        _ => {
            return Err(ExportError::Unsupported {
                format: "COLMAP",
                camera: cam.id,
                model: cam.lens.kind.mrcal_name(),
            })
        }
    })
}

/// `(cameras.txt, images.txt)` text. Image names are `camera-<id>.png`.
pub fn to_strings(cams: &[CalibratedCamera]) -> Result<(String, String), ExportError> {
    let mut c = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    c += &format!("# Number of cameras: {}\n", cams.len());
    let mut i = String::from("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
    i += &format!(
        "# Number of images: {}, mean observations per image: 0\n",
        cams.len()
    );
    for cam in cams {
        let (name, params) = model(cam)?;
        let ps: Vec<String> = params.iter().map(|v| format!("{v:.17e}")).collect();
        c += &format!(
            "{} {name} {} {} {}\n",
            cam.id + 1,
            cam.width,
            cam.height,
            ps.join(" ")
        );
        let q = rodrigues_to_quat(cam.cam_from_rig.r);
        let t = cam.cam_from_rig.t;
        i += &format!(
            "{} {:.17e} {:.17e} {:.17e} {:.17e} {:.17e} {:.17e} {:.17e} {} camera-{}.png\n\n",
            cam.id + 1,
            q.w,
            q.x,
            q.y,
            q.z,
            t[0],
            t[1],
            t[2],
            cam.id + 1,
            cam.id
        );
    }
    Ok((c, i))
}

/// `images.txt` of a model of cameras alone: the header, no image.
pub const NO_IMAGES_TXT: &str = "# Image list with two lines of data per image:\n\
#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
#   POINTS2D[] as (X, Y, POINT3D_ID)\n\
# Number of images: 0, mean observations per image: 0\n\
# A calibration's cameras only: `parallax export --recording REC --calibration CAL \
--format colmap --out DIR` writes a model with one image per camera per frameset.\n";

/// Writes a COLMAP model of the cameras alone: `dir/cameras.txt`, an `images.txt` with no
/// image ([`NO_IMAGES_TXT`]) and an empty `points3D.txt` (COLMAP reads a model only when
/// all three are there). The rig poses are not in it (COLMAP keeps poses per image).
pub fn write_cameras(dir: &Path, cams: &[CalibratedCamera]) -> Result<(), ExportError> {
    let (c, _) = to_strings(cams)?;
    std::fs::create_dir_all(dir).map_err(|source| ExportError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    write_file(&dir.join("cameras.txt"), &c)?;
    write_file(&dir.join("images.txt"), NO_IMAGES_TXT)?;
    write_file(&dir.join("points3D.txt"), "# 3D point list (empty)\n")
}

/// Reads a model written by [`write_cameras`] (identity poses: it has no image) or a model
/// whose `images.txt` has one image per camera: camera id = COLMAP camera id − 1.
pub fn read(dir: &Path) -> Result<Vec<CalibratedCamera>, ExportError> {
    let c = read_file(&dir.join("cameras.txt"))?;
    let i = read_file(&dir.join("images.txt"))?;
    parse(&c, &i, &dir.display().to_string())
}

/// Parses `cameras.txt` and `images.txt` text.
pub fn parse(
    cameras: &str,
    images: &str,
    origin: &str,
) -> Result<Vec<CalibratedCamera>, ExportError> {
    let err = |m: String| ExportError::Parse {
        path: origin.to_string(),
        message: m,
    };
    let mut out = Vec::new();
    for line in cameras
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
    {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 5 {
            return Err(err(format!("camera line `{line}`")));
        }
        let num = |s: &str| {
            s.parse::<f64>()
                .map_err(|_| err(format!("bad number `{s}`")))
        };
        let id: u32 = f[0]
            .parse()
            .map_err(|_| err(format!("bad camera id `{}`", f[0])))?;
        let (w, h): (u32, u32) = (
            f[2].parse().map_err(|_| err("bad width".into()))?,
            f[3].parse().map_err(|_| err("bad height".into()))?,
        );
        let mut p = f[4..]
            .iter()
            .map(|s| num(s))
            .collect::<Result<Vec<f64>, _>>()?;
        if p.len() < 4 {
            return Err(err(format!("camera {id}: too few parameters")));
        }
        p[2] -= PIXEL_CENTRE_SHIFT;
        p[3] -= PIXEL_CENTRE_SHIFT;
        let kind = match (f[1], p.len()) {
            ("PINHOLE", 4) => LensModelKind::Pinhole,
            ("OPENCV", 8) => LensModelKind::OpenCv4,
            ("FULL_OPENCV", 12) if p[9..].iter().all(|&v| v == 0.0) => {
                p.truncate(9);
                LensModelKind::OpenCv5
            }
            ("FULL_OPENCV", 12) => LensModelKind::OpenCv8,
            ("OPENCV_FISHEYE", 8) => LensModelKind::Kb4,
            (m, n) => return Err(err(format!("camera {id}: model {m} with {n} parameters"))),
        };
        let lens = Lens::new(kind, p).map_err(|source| ExportError::Lens {
            path: origin.to_string(),
            source,
        })?;
        out.push(CalibratedCamera {
            id: id.saturating_sub(1),
            lens,
            cam_from_rig: Rt::IDENTITY,
            width: w,
            height: h,
        });
    }
    // Image lines alternate with (possibly empty) point lines: take lines with 10 fields
    // whose first field is an integer image id.
    let mut lines = images.lines().filter(|l| !l.trim_start().starts_with('#'));
    while let Some(line) = lines.next() {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 10 {
            continue;
        }
        let v: Vec<f64> = f[1..8]
            .iter()
            .map(|s| {
                s.parse::<f64>()
                    .map_err(|_| err(format!("bad number `{s}`")))
            })
            .collect::<Result<_, _>>()?;
        let cam_id: u32 = f[8]
            .parse()
            .map_err(|_| err(format!("bad camera id `{}`", f[8])))?;
        let q = glam::DQuat::from_xyzw(v[1], v[2], v[3], v[0]).normalize();
        let rt = Rt {
            r: quat_to_rodrigues(q),
            t: [v[4], v[5], v[6]],
        };
        if let Some(cam) = out.iter_mut().find(|c| c.id + 1 == cam_id) {
            cam.cam_from_rig = rt;
        }
        lines.next(); // the POINTS2D line
    }
    Ok(out)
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
            let (c, i) = to_strings(&cams).unwrap();
            assert!(
                c.contains(&format!("{:.17e}", cams[0].lens.params[2] + 0.5)),
                "{c}"
            );
            assert_same(&cams, &parse(&c, &i, "mem").unwrap());
        }
        let mut st = rig(LensModelKind::Pinhole);
        st[0].lens.kind = LensModelKind::Stereographic;
        assert!(matches!(
            to_strings(&st),
            Err(ExportError::Unsupported { .. })
        ));
    }
}
