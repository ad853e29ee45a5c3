//! A dataset (transforms.json with `parallax_camera_id` / `parallax_frameset`) joined with a
//! calibration folder: the reconstruction sees the cameras the calibration solved, not the ones
//! the dataset's transforms.json states (`parallax recon --dataset D --calibration DIR`; a
//! recording without transforms.json is joined by [`crate::recording`]).
//!
//! A recording's transforms.json gives, per view, a physical camera id and a pose. The
//! calibration gives each camera's lens and `cam_from_rig`, with the rig frame fixed to a
//! reference camera (camera 0 in Parallax's calibrations). What the calibration cannot know is
//! where the rig stood in the world for each frameset: that comes from the dataset as the pose
//! of the reference camera in that frameset (a static array: the same pose every time; a moving
//! rig: its odometry). Every other camera of the frameset is then placed by the calibration:
//! `world_from_cam_i = world_from_ref · ref_from_rig · rig_from_cam_i`, and its lens is the
//! calibrated one, scaled to the view's resolution.

use std::collections::BTreeMap;
use std::path::Path;

use glam::DAffine3;
use parallax_calib::{CalibratedCamera, Lens};
use parallax_core::rig::Rig;
use parallax_core::Rt;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, View};
use crate::error::{ReconError, Result};

/// What applying the calibration changed, for metrics.json.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AppliedCalibration {
    pub calibration_dir: String,
    /// Calibrated camera id the rig frame's pose is taken from, per frameset.
    pub reference_camera: u32,
    pub views_updated: usize,
    /// Views dropped because their frameset has no view of the reference camera.
    pub views_without_reference: usize,
    /// Largest pose change against the dataset's own poses (the simulator's truth for a
    /// simulated scene): rotation (degrees) and position (millimetres).
    pub max_pose_change_deg: f64,
    pub max_pose_change_mm: f64,
}

fn rt_from_affine(a: &DAffine3) -> Rt {
    Rt::from_rotation_translation(a.matrix3, a.translation)
}

fn affine_from_rt(rt: &Rt) -> DAffine3 {
    DAffine3::from_mat3_translation(rt.rotation(), rt.translation())
}

/// The calibrated lens for an image of `width`×`height` taken by the camera calibrated at
/// `cam.width`×`cam.height`. mrcal's models (all here) are fx fy cx cy followed by unitless
/// distortion terms, so scaling the image scales the first four; with pixel centres at integers
/// a centre maps as `c' = s·(c + 0.5) − 0.5`.
pub fn scaled_lens(cam: &CalibratedCamera, width: u32, height: u32) -> Result<Lens> {
    crate::recording::scaled_lens(cam, width, height)
}

/// Maps a view's `parallax_camera_id` to a calibrated camera id: a number is the id itself,
/// a name is looked up in the rig file (calibrated id = the camera's index there).
fn calibrated_id(view: &View, rig: Option<&Rig>) -> Result<u32, String> {
    let Some(name) = view.camera_id.as_deref() else {
        return Err(format!(
            "view `{}`: no parallax_camera_id, so it cannot be matched to a calibrated camera",
            view.name
        ));
    };
    if let Ok(id) = name.parse::<u32>() {
        return Ok(id);
    }
    let Some(rig) = rig else {
        return Err(format!(
            "view `{}`: camera `{name}` is a name; give --rig (or keep the rig copy in the \
             dataset folder) to map it to a calibrated camera",
            view.name
        ));
    };
    rig.cameras
        .iter()
        .position(|c| c.id == name)
        .map(|i| i as u32)
        .ok_or_else(|| {
            format!(
                "view `{}`: camera `{name}` is not in rig `{}`",
                view.name, rig.id
            )
        })
}

/// The rig file for a dataset folder: `rig` if given, else the copy a recording keeps
/// (`rig.toml` beside transforms.json), else none.
pub fn dataset_rig(dataset_dir: &Path, rig: Option<&Path>) -> Result<Option<Rig>> {
    if let Some(p) = rig {
        return Ok(Some(Rig::load(p)?));
    }
    let copy = dataset_dir.join("rig.toml");
    if copy.exists() {
        return Ok(Some(Rig::load(&copy)?));
    }
    Ok(None)
}

/// Replaces every view's camera by the calibrated one (see the module doc). Views of a
/// frameset without a view of the reference camera are dropped (counted).
pub fn apply_calibration(
    ds: &mut Dataset,
    cams: &[CalibratedCamera],
    rig: Option<&Rig>,
    calibration_dir: &Path,
) -> Result<AppliedCalibration> {
    let join = |message: String| ReconError::Join {
        dir: calibration_dir.to_path_buf(),
        message,
    };
    let by_id: BTreeMap<u32, &CalibratedCamera> = cams.iter().map(|c| (c.id, c)).collect();
    let Some(reference) = cams.first() else {
        return Err(join("no camera-<id>.cameramodel files".into()));
    };
    // The reference camera's pose in each frameset, from the dataset.
    let mut world_from_ref: BTreeMap<u32, DAffine3> = BTreeMap::new();
    for v in ds.train.iter().chain(&ds.test) {
        if calibrated_id(v, rig).map_err(join)? == reference.id {
            let Some(fs) = v.frameset else {
                return Err(join(format!(
                    "view `{}`: no parallax_frameset, so its rig pose cannot be found",
                    v.name
                )));
            };
            world_from_ref.insert(fs, v.camera.world_from_cam);
        }
    }
    let ref_from_rig = reference.cam_from_rig;
    let mut report = AppliedCalibration {
        calibration_dir: calibration_dir.display().to_string(),
        reference_camera: reference.id,
        views_updated: 0,
        views_without_reference: 0,
        max_pose_change_deg: 0.0,
        max_pose_change_mm: 0.0,
    };
    for views in [&mut ds.train, &mut ds.test] {
        let mut kept = Vec::with_capacity(views.len());
        for mut v in views.drain(..) {
            let id = calibrated_id(&v, rig).map_err(join)?;
            let cam = by_id.get(&id).ok_or_else(|| {
                join(format!(
                    "view `{}`: camera {id} is not in the calibration",
                    v.name
                ))
            })?;
            let Some(w_ref) = v.frameset.and_then(|fs| world_from_ref.get(&fs)) else {
                report.views_without_reference += 1;
                continue;
            };
            let world_from_cam = rt_from_affine(w_ref)
                .compose(&ref_from_rig)
                .compose(&cam.cam_from_rig.inverse());
            let old = rt_from_affine(&v.camera.world_from_cam);
            let change = old.inverse().compose(&world_from_cam);
            report.max_pose_change_deg = report
                .max_pose_change_deg
                .max(change.angle_rad().to_degrees());
            report.max_pose_change_mm = report
                .max_pose_change_mm
                .max((world_from_cam.translation() - old.translation()).length() * 1e3);
            v.camera.lens = scaled_lens(cam, v.camera.width, v.camera.height)
                .map_err(|e| join(format!("view `{}`: {e}", v.name)))?;
            v.camera.world_from_cam = affine_from_rt(&world_from_cam);
            report.views_updated += 1;
            kept.push(v);
        }
        *views = kept;
    }
    if ds.train.is_empty() {
        return Err(join(format!(
            "no training view left after applying it: no frameset has a view of reference \
             camera {}",
            reference.id
        )));
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_calib::LensModelKind;

    fn cam(w: u32, h: u32) -> CalibratedCamera {
        CalibratedCamera {
            id: 0,
            lens: Lens::new(
                LensModelKind::OpenCv4,
                vec![1000.0, 1001.0, 1023.5, 767.5, -0.1, 0.01, 1e-4, -2e-4],
            )
            .unwrap(),
            cam_from_rig: Rt::IDENTITY,
            width: w,
            height: h,
        }
    }

    /// A ray through a pixel of the full image and through the same image point of a 1/32
    /// copy must agree: pixel (x, y) of the full image is (x+0.5)/32−0.5 in the small one.
    #[test]
    fn scaled_lens_keeps_rays() {
        let c = cam(2048, 1536);
        let small = scaled_lens(&c, 64, 48).unwrap();
        for q in [
            [0.0, 0.0],
            [1023.5, 767.5],
            [2047.0, 1535.0],
            [300.0, 1200.0],
        ] {
            let r_full = c.lens.unproject(q).unwrap();
            let qs = [(q[0] + 0.5) / 32.0 - 0.5, (q[1] + 0.5) / 32.0 - 0.5];
            let r_small = small.unproject(qs).unwrap();
            let d: f64 = (0..3)
                .map(|k| (r_full[k] - r_small[k]).powi(2))
                .sum::<f64>()
                .sqrt();
            // Unproject is an iterative inverse converged to ~1e-12; scaling is exact.
            assert!(d < 1e-9, "pixel {q:?}: rays differ by {d} (tol 1e-9)");
        }
    }

    fn view(name: &str, cam_id: &str, fs: u32, world_from_cam: Rt) -> View {
        View {
            name: name.into(),
            camera: crate::camera::Camera {
                lens: Lens::new(LensModelKind::Pinhole, vec![30.0, 30.0, 31.5, 23.5]).unwrap(),
                width: 64,
                height: 48,
                world_from_cam: affine_from_rt(&world_from_cam),
            },
            rgb_premul: parallax_core::image::ImageF32::new(64, 48, 3),
            alpha: None,
            depth_m: None,
            valid: None,
            object_mask: None,
            clean_rgb: None,
            clean_depth_m: None,
            dynamic_mask: None,
            camera_id: Some(cam_id.into()),
            timestamp_ns: None,
            frameset: Some(fs),
        }
    }

    /// Camera 1 must land where the reference camera's pose of its frameset and the
    /// calibrated cam_from_rig put it, whatever the dataset said; a frameset without the
    /// reference camera is dropped and counted.
    #[test]
    fn views_take_the_calibrated_geometry() {
        let mut c0 = cam(2048, 1536);
        c0.id = 0;
        let mut c1 = cam(2048, 1536);
        c1.id = 1;
        // Camera 1 sits 0.1 m to the right of camera 0 (rig = camera 0), turned 2°.
        c1.cam_from_rig = Rt::from_rotation_translation(
            glam::DMat3::from_rotation_y(2f64.to_radians()),
            glam::DVec3::new(-0.1, 0.0, 0.0),
        )
        .inverse();
        let world_from_ref = [
            Rt::from_rotation_translation(glam::DMat3::IDENTITY, glam::DVec3::new(0.0, 0.0, -3.0)),
            Rt::from_rotation_translation(
                glam::DMat3::from_rotation_y(0.5),
                glam::DVec3::new(1.0, 0.0, -2.0),
            ),
        ];
        let wrong =
            Rt::from_rotation_translation(glam::DMat3::IDENTITY, glam::DVec3::new(5.0, 5.0, 5.0));
        let mut ds = Dataset {
            train: vec![
                view("a0", "0", 0, world_from_ref[0]),
                view("a1", "1", 0, wrong),
                view("b0", "0", 1, world_from_ref[1]),
            ],
            test: vec![view("b1", "1", 1, wrong), view("c1", "1", 2, wrong)],
            background: [1.0; 3],
            scene_box: crate::dataset::Aabb {
                min: [-1.0; 3],
                max: [1.0; 3],
            },
            removable_box: None,
        };
        let r = apply_calibration(&mut ds, &[c0, c1.clone()], None, Path::new("calib")).unwrap();
        assert_eq!((r.views_updated, r.views_without_reference), (4, 1));
        for (v, w_ref) in [
            (&ds.train[1], world_from_ref[0]),
            (&ds.test[0], world_from_ref[1]),
        ] {
            let want = w_ref.compose(&c1.cam_from_rig.inverse());
            let got = rt_from_affine(&v.camera.world_from_cam);
            let d = got.inverse().compose(&want);
            // Composition of three rigid transforms in f64: exact to rounding.
            assert!(
                d.angle_rad() < 1e-12 && d.translation().length() < 1e-12,
                "view {}: pose off by {} rad / {} m (tol 1e-12)",
                v.name,
                d.angle_rad(),
                d.translation().length()
            );
            assert_eq!(v.camera.lens.kind, LensModelKind::OpenCv4);
            assert!((v.camera.lens.params[0] - 1000.0 / 32.0).abs() < 1e-12);
        }
    }

    #[test]
    fn scaled_lens_rejects_crops() {
        let e = scaled_lens(&cam(2048, 1536), 64, 64)
            .unwrap_err()
            .to_string();
        assert!(e.contains("aspect"), "{e}");
    }
}
