//! Every shipped rig file parses, and the geometry in the sim rigs is what their comments say.

use std::path::PathBuf;

use glam::DVec3;
use parallax_core::rig::{Backend, DeviceMatch, Rig, RigFrame, TriggerKind};

/// Poses are written to 1e-5 deg and 1e-3 mm; compare derived geometry at 1e-5 m / 1e-6 rad.
const POSE_TEXT_TOL: f64 = 1e-5;

fn rigs_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../rigs")
}

fn load(name: &str) -> Rig {
    let path = rigs_dir().join(name);
    Rig::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn every_rig_file_parses() {
    let mut n = 0;
    for entry in std::fs::read_dir(rigs_dir()).expect("rigs/ exists") {
        let path = entry.expect("dir entry").path();
        if path.extension().and_then(|e| e.to_str()) == Some("toml") {
            let rig = Rig::load(&path).unwrap_or_else(|e| panic!("{e}"));
            assert!(!rig.cameras.is_empty(), "{}", path.display());
            for c in &rig.cameras {
                assert!(
                    !matches!(&c.device, DeviceMatch::ById(p) if p.starts_with("/dev/video")),
                    "{}: {}",
                    path.display(),
                    c.id
                );
            }
            n += 1;
        }
    }
    assert!(n >= 6, "expected the 6 shipped rig files, found {n}");
}

#[test]
fn planar_4x2_layout() {
    let rig = load("sim-planar-4x2.toml");
    assert_eq!(rig.cameras.len(), 8);
    assert_eq!(rig.rig_frame, RigFrame::Camera(0));
    assert_eq!(rig.trigger.kind, TriggerKind::Software);
    const PITCH_M: f64 = 0.12;
    for (i, c) in rig.cameras.iter().enumerate() {
        assert_eq!(c.backend, Backend::Sim);
        assert_eq!((c.settings.width, c.settings.height), (2048, 1536));
        let lens = c.lens.as_ref().expect("lens");
        assert_eq!(lens.model, "LENSMODEL_OPENCV8");
        assert_eq!(lens.intrinsics.len(), 12);
        let rt = rig.nominal_cam_from_rig(i).expect("pose");
        // Camera centre in the rig frame: -R^T t.
        let centre = -(rt.rotation().transpose() * rt.translation());
        let want = DVec3::new((i % 4) as f64 * PITCH_M, (i / 4) as f64 * PITCH_M, 0.0);
        let d = (centre - want).length();
        assert!(d < POSE_TEXT_TOL, "cam{i}: centre={centre} want={want} |d|={d:e}");
        if i > 0 {
            let tol = c.tolerance.expect("tolerance");
            assert!((tol.rot_rad - 1f64.to_radians()).abs() < 1e-12, "{tol:?}");
            assert!((tol.trans_m - 0.002).abs() < 1e-12, "{tol:?}");
        }
    }
    let sim = rig.sim.as_ref().expect("[sim]");
    assert_eq!(sim.unplug.len(), 1);
    assert_eq!(sim.unplug[0].camera, 5);
}

#[test]
fn planar_true_poses_within_tolerance() {
    // pose_jitter (σ 0.3 deg, 0.6 mm per axis) must stay inside the 1 deg / 2 mm tolerance for
    // this seed, or the solver's priors would be inconsistent with the simulated truth.
    let rig = load("sim-planar-4x2.toml");
    for (i, c) in rig.cameras.iter().enumerate().skip(1) {
        let nominal = rig.nominal_cam_from_rig(i).expect("pose");
        let truth = rig.sim_camera(i).and_then(|s| s.true_cam_from_rig).expect("truth");
        let delta = truth.compose(&nominal.inverse());
        let tol = c.tolerance.expect("tol");
        // delta's translation is in the camera frame after rotation; compare camera centres.
        let c_true = -(truth.rotation().transpose() * truth.translation());
        let c_nom = -(nominal.rotation().transpose() * nominal.translation());
        let dt = (c_true - c_nom).length();
        assert!(delta.angle_rad() <= tol.rot_rad, "cam{i}: rot {} > {}", delta.angle_rad(), tol.rot_rad);
        assert!(dt <= tol.trans_m, "cam{i}: trans {dt} > {}", tol.trans_m);
        assert!(delta.angle_rad() > 0.0, "cam{i}: jitter must perturb the pose");
    }
    assert_eq!(rig.sim_camera(0).and_then(|s| s.true_cam_from_rig), Some(parallax_core::Rt::IDENTITY));
}

#[test]
fn dome_converges_on_volume_centre() {
    let rig = load("sim-dome-12.toml");
    assert_eq!(rig.cameras.len(), 12);
    assert_eq!(rig.rig_frame, RigFrame::Free);
    const RADIUS_M: f64 = 3.0;
    for (i, c) in rig.cameras.iter().enumerate() {
        let rt = rig.nominal_cam_from_rig(i).expect("pose");
        // The volume centre (rig origin) must sit on the optical axis, 3 m ahead.
        let p_in_cam = rt.transform(DVec3::ZERO);
        let off_axis = (p_in_cam.x.powi(2) + p_in_cam.y.powi(2)).sqrt();
        assert!(off_axis < POSE_TEXT_TOL, "{}: centre off axis by {off_axis:e} m", c.id);
        assert!((p_in_cam.z - RADIUS_M).abs() < POSE_TEXT_TOL, "{}: depth {}", c.id, p_in_cam.z);
        // Camera y axis points down-ish (gravity is +y in the rig frame).
        let y_in_rig = rt.rotation().transpose() * DVec3::Y;
        assert!(y_in_rig.y > 0.0, "{}: camera upside down: y={y_in_rig}", c.id);
    }
}

#[test]
fn fisheye_field_of_view() {
    let rig = load("sim-fisheye.toml");
    let c = &rig.cameras[0];
    let lens = c.lens.as_ref().expect("lens");
    assert_eq!(lens.model, "LENSMODEL_STEREOGRAPHIC");
    // Stereographic: r = 2 f tan(θ/2); HFOV = 2θ at r = half the width.
    let half_w = c.settings.width as f64 / 2.0;
    let hfov_deg = 2.0 * (2.0 * (half_w / (2.0 * lens.intrinsics[0])).atan()).to_degrees();
    assert!((hfov_deg - 150.0).abs() < 1.0, "HFOV {hfov_deg} deg");
    assert_eq!(rig.trigger.kind, TriggerKind::FreeRun);
    let sim = rig.sim_camera(0).expect("sim");
    assert!((sim.drift_ppm + 35.0).abs() < 1e-12 && sim.clock_offset_ns == 1_250_000_000, "{sim:?}");
}

#[test]
fn phone_has_registered_depth() {
    let rig = load("sim-phone-rgbd.toml");
    let c = &rig.cameras[0];
    assert_eq!((c.settings.width, c.settings.height), (1920, 1440));
    let d = c.depth.as_ref().expect("depth");
    assert_eq!((d.width, d.height), (256, 192));
    assert!(d.pixel_format.is_depth());
    assert!(matches!(rig.sim.as_ref().map(|s| s.motion), Some(parallax_core::rig::SimMotion::Orbit { .. })));
}

#[test]
fn hardware_rigs_match_by_stable_ids() {
    let uvc = load("uvc-planar-2x2.toml");
    assert_eq!(uvc.trigger.kind, TriggerKind::Serial);
    assert!(uvc.cameras.iter().all(|c| matches!(&c.device, DeviceMatch::ById(p) if p.starts_with("/dev/v4l/by-id/"))));
    let gige = load("genicam-4.toml");
    assert_eq!(gige.trigger.kind, TriggerKind::GenicamAction);
    assert!(gige.cameras.iter().all(|c| matches!(c.device, DeviceMatch::Ip(_))));
    assert!(gige.sim.is_none() && uvc.sim.is_none());
}

#[test]
fn same_file_same_truth() {
    let a = load("sim-planar-4x2.toml");
    let b = load("sim-planar-4x2.toml");
    assert_eq!(a.sim, b.sim);
    // Spreads are drawn: cameras differ.
    let s = a.sim.as_ref().expect("sim");
    assert_ne!(s.cameras[0].clock_offset_ns, s.cameras[1].clock_offset_ns);
}
