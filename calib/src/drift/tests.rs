use super::*;
use crate::lens::LensModelKind;
use parallax_core::{Rng, Rt};

const W: u32 = 320;
const H: u32 = 240;
/// Sensor noise of the synthetic images (DN).
const NOISE_DN: f64 = 1.5;

/// A 2x2 array at 12 cm pitch, mild barrel distortion, poses a little off the grid.
fn array() -> Vec<CalibratedCamera> {
    let mut rng = Rng::new(5);
    (0..4u32)
        .map(|id| {
            let centre = DVec3::new((id % 2) as f64 * 0.12, (id / 2) as f64 * 0.12, 0.0);
            let r = if id == 0 {
                [0.0; 3]
            } else {
                [0; 3].map(|_| rng.range(-0.01, 0.01))
            };
            let rot = parallax_core::pose::rodrigues_to_matrix(r);
            CalibratedCamera {
                id,
                lens: Lens {
                    kind: LensModelKind::OpenCv4,
                    params: vec![240.0, 240.0, 159.5, 119.5, -0.05, 0.01, 0.0, 0.0],
                },
                cam_from_rig: Rt::from_rotation_translation(rot, -(rot * centre)),
                width: W,
                height: H,
            }
        })
        .collect()
}

/// Value noise on the plane z = 2 m (rig frame), two octaves.
fn texture(x: f64, y: f64) -> f64 {
    let hash = |i: i64, j: i64| -> f64 {
        let mut h = (i.wrapping_mul(73_856_093) ^ j.wrapping_mul(19_349_663)) as u64;
        h ^= h >> 13;
        h = h.wrapping_mul(0x5bd1_e995);
        h ^= h >> 15;
        (h & 0xffff) as f64 / 65535.0
    };
    let octave = |s: f64| {
        let (u, v) = (x / s, y / s);
        let (i, j) = (u.floor() as i64, v.floor() as i64);
        let (fu, fv) = (u - u.floor(), v - v.floor());
        let a = hash(i, j) * (1.0 - fu) + hash(i + 1, j) * fu;
        let b = hash(i, j + 1) * (1.0 - fu) + hash(i + 1, j + 1) * fu;
        a * (1.0 - fv) + b * fv
    };
    40.0 + 120.0 * octave(0.03) + 80.0 * octave(0.011)
}

/// Camera `cam` looking at the textured plane, with noise from `rng`.
fn render(cam: &CalibratedCamera, rng: &mut Rng) -> ImageU8 {
    let mut img = ImageU8::new(cam.width, cam.height, 1);
    let rig_from_cam = cam.cam_from_rig.inverse();
    for y in 0..cam.height {
        for x in 0..cam.width {
            let Some(d) = cam.lens.unproject([x as f64, y as f64]) else {
                continue;
            };
            let o = rig_from_cam.translation();
            let d = rig_from_cam.rotation() * DVec3::from(d);
            let s = (2.0 - o.z) / d.z;
            let p = o + d * s;
            let v = texture(p.x, p.y) + rng.gauss(NOISE_DN);
            img.set(x, y, 0, v.round().clamp(0.0, 255.0) as u8);
        }
    }
    img
}

/// `cam` turned by `deg` about a skew axis of the camera (nod, pan and roll together: a 2x2
/// array cannot attribute a pure nod, see the module docs).
fn bumped(cam: &CalibratedCamera, deg: f64) -> CalibratedCamera {
    let axis = DVec3::new(1.0, 0.6, 0.8).normalize();
    let b =
        Rt::from_rotation_translation(DMat3::from_axis_angle(axis, deg.to_radians()), DVec3::ZERO);
    CalibratedCamera {
        cam_from_rig: b.compose(&cam.cam_from_rig),
        ..cam.clone()
    }
}

#[test]
fn bad_input_names_the_problem() {
    let cams = array();
    assert_eq!(
        DriftDetector::new(cams[..1].to_vec(), DriftOptions::default()).err(),
        Some(DriftError::TooFewCameras(1))
    );
    let mut d = DriftDetector::new(cams.clone(), DriftOptions::default()).unwrap();
    assert!(matches!(
        d.process(3, &[None]),
        Err(DriftError::ImageCount { frameset: 3, .. })
    ));
    let small = ImageU8::new(10, 10, 1);
    assert!(matches!(
        d.process(4, &[Some(&small), None, None, None]),
        Err(DriftError::ImageSize { camera: 0, .. })
    ));
}

#[test]
fn still_array_is_quiet_and_a_nodded_camera_is_named() {
    let cams = array();
    let mut det = DriftDetector::new(cams.clone(), DriftOptions::default()).unwrap();
    let mut rng = Rng::new(1);
    let still: Vec<ImageU8> = cams.iter().map(|c| render(c, &mut rng)).collect();
    let s = det
        .process(0, &still.iter().map(Some).collect::<Vec<_>>())
        .unwrap();
    assert!(s.alerts.is_empty(), "{:?}", s.alerts);
    for p in &s.pairs {
        assert!(p.matches >= MIN_MATCHES_PER_PAIR, "pair {p:?}");
        let d = p.disparity_px.unwrap();
        assert!(d.abs() < 0.1, "pair {}-{}: disparity {d} px", p.a, p.b);
    }
    let tol = det.tolerance_deg();
    for c in &s.cameras {
        let a = c.angle_deg.unwrap();
        assert!(
            a < tol / 3.0,
            "camera {}: {a}° vs tolerance {tol}°",
            c.camera
        );
    }
    // Camera 3 is knocked by 0.2°: flagged on the second sample, with about that motion.
    let moved: Vec<CalibratedCamera> = cams
        .iter()
        .map(|c| if c.id == 3 { bumped(c, 0.2) } else { c.clone() })
        .collect();
    let mut alerts = Vec::new();
    for k in 1..=2u64 {
        let imgs: Vec<ImageU8> = moved.iter().map(|c| render(c, &mut rng)).collect();
        let s = det
            .process(k * 10, &imgs.iter().map(Some).collect::<Vec<_>>())
            .unwrap();
        alerts.extend(s.alerts);
    }
    assert_eq!(alerts.len(), 1, "{alerts:?}");
    let a = &alerts[0];
    assert_eq!(a.camera, 3);
    assert!(
        (a.angle_deg - 0.2).abs() < 0.03,
        "estimated {}° for a 0.2° knock",
        a.angle_deg
    );
    // The camera turned about its axis (1, 0.6, 0.8); the detector reports the rig-frame
    // rotation of the camera, −that axis (cameras ≈ rig frame).
    let axis = DVec3::new(1.0, 0.6, 0.8).normalize();
    let est = DVec3::from(a.rotation_deg).normalize();
    assert!(
        est.dot(-axis) > 0.95,
        "rotation {:?} vs axis {:?}",
        a.rotation_deg,
        -axis
    );
}
