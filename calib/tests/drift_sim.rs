//! Drift detection on the simulated planar array looking at the simulator's room: a camera
//! bumped mid-recording (the simulator's [`CameraBump`]) is flagged within 30 framesets, and
//! ten virtual minutes of an unbumped array with sensor noise and dropped frames raise
//! nothing.
//!
//! Sizes for CI (2 cores, debug build): a 2x2 corner of the bench's `array8_4x2` truth
//! (OPENCV lenses, poses jittered within ±1° / ±2 mm) rendered at 320×240. The array is
//! still, so each camera's optical image is rendered once (and once more after its bump);
//! every frameset adds fresh sensor noise and the drops.

use parallax_calib::drift::{DriftAlert, DriftDetector, DriftOptions};
use parallax_calib::CalibratedCamera;
use parallax_core::{ImageU8, Rng};
use parallax_sim::render::scene::Scene;
use parallax_sim::render::RayMap;
use parallax_sim::session::scene::{rig_pose, SceneCamera};
use parallax_sim::session::source::CameraBump;
use parallax_sim::session::SimSessionOptions;

const WIDTH: u32 = 320;
/// The sim rig's trigger rate (rigs/sim-planar-4x2.toml).
const RATE_HZ: f64 = 10.0;
/// Sensor noise (DN): the sim rig's `pixel_noise_dn` is 1.0; 2 leaves margin.
const NOISE_DN: f64 = 2.0;
/// Per-camera frame drop probability, ten times the sim rig's `drop_rate`.
const DROP_RATE: f64 = 0.02;
/// A burst of this many framesets without camera 1 (an unplug) every this many framesets.
const BURST: (u64, u64) = (30, 1000);
/// The budget: a bump is flagged within this many framesets.
const FLAG_WITHIN_FRAMESETS: u64 = 30;
/// Mean grey level (DN) the optical images are exposed to.
const EXPOSED_MEAN_DN: f64 = 110.0;
/// Supersampling of the optical images.
const SUPERSAMPLE: u32 = 2;

struct Array {
    cams: Vec<SceneCamera>,
    scene: Scene,
    rays: Vec<RayMap>,
}

fn array() -> Array {
    let opts = SimSessionOptions::planar_grid(2, 2, 0.12, 2048, 1536, 0);
    let cams: Vec<SceneCamera> = opts
        .cameras
        .iter()
        .map(|c| {
            SceneCamera::from_lens(
                &c.id.to_string(),
                &c.lens,
                c.cam_from_rig,
                c.width,
                c.height,
                Some(WIDTH),
            )
            .unwrap()
        })
        .collect();
    let rays = cams
        .iter()
        .map(|c| RayMap::new(&c.lens(), c.width, c.height, true))
        .collect();
    Array {
        scene: Scene::room(0, false),
        cams,
        rays,
    }
}

/// The calibration the detector is given: the true cameras.
fn calibration(a: &Array) -> Vec<CalibratedCamera> {
    a.cams
        .iter()
        .enumerate()
        .map(|(k, c)| CalibratedCamera {
            id: k as u32,
            lens: c.lens(),
            cam_from_rig: c.cam_from_rig,
            width: c.width,
            height: c.height,
        })
        .collect()
}

/// Camera `k`'s optical image (grey, no noise) with `bumps` applied at frameset `fs`.
fn optical(a: &Array, k: usize, bumps: &[CameraBump], fs: usize) -> Vec<f64> {
    let world_from_rig = rig_pose(&a.cams, 0, 1, 0.0);
    let cam_from_rig = CameraBump::apply(bumps, k, fs, &a.cams[k].cam_from_rig);
    let world_from_cam = world_from_rig.compose(&cam_from_rig.inverse());
    let f = a.scene.render(&a.rays[k], &world_from_cam, SUPERSAMPLE);
    let grey: Vec<f64> = f
        .rgb
        .data
        .chunks_exact(3)
        .map(|p| (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0)
        .collect();
    // Exposure: the room's mean radiance to mid-grey (what auto-exposure does), clipped.
    let mean = grey.iter().sum::<f64>() / grey.len().max(1) as f64;
    grey.iter()
        .map(|v| (v * EXPOSED_MEAN_DN / mean.max(1e-9)).min(255.0))
        .collect()
}

fn noisy(clean: &[f64], w: u32, h: u32, rng: &mut Rng) -> ImageU8 {
    ImageU8 {
        width: w,
        height: h,
        channels: 1,
        data: clean
            .iter()
            .map(|v| (v + rng.gauss(NOISE_DN)).round().clamp(0.0, 255.0) as u8)
            .collect(),
    }
}

/// Runs `framesets` framesets through the detector; `bumps` change the optical images from
/// their frameset on. Returns every alert.
fn run(a: &Array, framesets: u64, bumps: &[CameraBump], seed: u64) -> Vec<DriftAlert> {
    let mut det = DriftDetector::new(calibration(a), DriftOptions::default()).unwrap();
    let mut rng = Rng::new(seed);
    let mut clean: Vec<Vec<f64>> = (0..a.cams.len()).map(|k| optical(a, k, &[], 0)).collect();
    let mut alerts = Vec::new();
    for fs in 0..framesets {
        for b in bumps.iter().filter(|b| b.at_frameset as u64 == fs) {
            clean[b.camera] = optical(a, b.camera, bumps, b.at_frameset);
        }
        // Drops are drawn for every frameset, checked or not, as a recording has them.
        let present: Vec<bool> = (0..a.cams.len())
            .map(|k| {
                let burst = k == 1 && fs % BURST.1 < BURST.0;
                rng.uniform() >= DROP_RATE && !burst
            })
            .collect();
        if !det.due(fs) {
            continue;
        }
        let imgs: Vec<Option<ImageU8>> = (0..a.cams.len())
            .map(|k| {
                present[k].then(|| noisy(&clean[k], a.cams[k].width, a.cams[k].height, &mut rng))
            })
            .collect();
        let refs: Vec<Option<&ImageU8>> = imgs.iter().map(|i| i.as_ref()).collect();
        let s = det.process(fs, &refs).unwrap();
        alerts.extend(s.alerts);
    }
    alerts
}

#[test]
fn a_camera_bumped_by_a_fifth_of_a_degree_is_flagged_within_30_framesets() {
    let a = array();
    // Camera 3 (bottom right) is knocked by 0.2° about a skew axis at frameset 137 (not on
    // the sampling grid); a 2x2 array cannot attribute a pure nod (calib's drift docs).
    let at = 137;
    let axis = glam::DVec3::new(1.0, 0.6, 0.8).normalize() * 0.2;
    let bumps = [CameraBump {
        camera: 3,
        at_frameset: at,
        rotation_deg: axis.to_array(),
    }];
    let alerts = run(&a, at as u64 + 60, &bumps, 1);
    assert!(!alerts.is_empty(), "the bump was not flagged");
    let first = &alerts[0];
    eprintln!("alerts: {alerts:?}");
    assert_eq!(first.camera, 3, "wrong camera named: {alerts:?}");
    assert!(
        first.frameset >= at as u64 && first.frameset - at as u64 <= FLAG_WITHIN_FRAMESETS,
        "flagged at frameset {} for a bump at {at}",
        first.frameset
    );
    assert!(
        (first.angle_deg - 0.2).abs() < 0.05,
        "estimated motion {}° for a 0.2° bump",
        first.angle_deg
    );
    assert_eq!(alerts.len(), 1, "only the bumped camera: {alerts:?}");
}

#[test]
fn ten_virtual_minutes_unbumped_with_noise_and_drops_raise_nothing() {
    let a = array();
    let framesets = (10.0 * 60.0 * RATE_HZ) as u64;
    let alerts = run(&a, framesets, &[], 2);
    assert!(alerts.is_empty(), "false alarms: {alerts:?}");
}
