//! `[sim]`: what a simulated rig gets wrong on purpose, resolved per camera.
//!
//! Every per-camera key can be given in `[sim]` (default for all cameras) and in
//! `[camera.sim]` (that camera only). A `[sim]` with only a `seed` is a perfect rig: zero
//! offsets, drift, latency, jitter, drops, corruption and noise. Random draws (clock-offset
//! and drift spreads, lens and pose jitter) happen here, once, from `seed` and the camera
//! index, so the simulator and every test agree on the ground truth.

use super::raw::{RawPose, RawSim, RawSimCamera};
use super::NominalLens;
use crate::pose::Rt;
use crate::rng::Rng;

const NS_PER_US: f64 = 1e3;
const RAD_PER_DEG: f64 = std::f64::consts::PI / 180.0;
const M_PER_MM: f64 = 1e-3;

/// Rng stream labels (per camera: `camera_index * STREAMS + label`).
const STREAMS: u64 = 8;
const STREAM_CLOCK: u64 = 0;
const STREAM_LENS: u64 = 1;
const STREAM_POSE: u64 = 2;

/// One `[[sim.unplug]]` event: camera `camera` disappears when trigger (or free-run frame)
/// `at_frame` is due and comes back `down_frames` frames later under a new enumeration index.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UnplugEvent {
    /// Camera index into `Rig::cameras`.
    pub camera: usize,
    pub at_frame: u64,
    pub down_frames: u64,
}

/// `[sim.motion]`: how the whole rig moves (handheld phone, orbit), for scene simulators.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SimMotion {
    /// The rig stays at the world origin.
    Static,
    /// The rig circles `look_at_m` at `radius_m`, `height_m` above it, one turn per `period_s`,
    /// camera 0 looking at `look_at_m`.
    Orbit {
        radius_m: f64,
        height_m: f64,
        period_s: f64,
        look_at_m: [f64; 3],
    },
}

/// `[sim.moving_object]`: an object that moves through the scene while a scene session records
/// (the daemon studio's room: a ball rolling across the floor between the array and the
/// crate), so recordings exercise dynamic-object removal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SimMovingObject {
    /// Framesets the object takes to cross its path once: frameset `k` of a session shows it at
    /// `k / (crossing_framesets − 1)` of the way, then it rolls back, and so on (≥ 2).
    pub crossing_framesets: u32,
}

/// The true behaviour of one simulated camera, SI units.
#[derive(Clone, Debug, PartialEq)]
pub struct SimCamera {
    /// Device clock at true time 0, ns.
    pub clock_offset_ns: i64,
    /// Device clock rate error: `device = true · (1 + drift_ppm·1e-6) + offset`.
    pub drift_ppm: f64,
    /// Mean delay from trigger to start of exposure, ns.
    pub trigger_latency_ns: f64,
    /// Gaussian σ of that delay, ns.
    pub trigger_jitter_ns: f64,
    /// Mean delay from end of exposure to the host dequeuing the frame, ns.
    pub host_latency_ns: f64,
    /// Gaussian σ of that delay, ns.
    pub host_jitter_ns: f64,
    /// Probability a frame is dropped on its own.
    pub drop_rate: f64,
    /// Probability a frame starts a burst of `burst_len` dropped frames.
    pub burst_rate: f64,
    pub burst_len: u32,
    /// Probability a delivered frame is flagged corrupt and has a damaged payload.
    pub corrupt_rate: f64,
    /// Gaussian pixel noise σ, 8-bit DN.
    pub pixel_noise_dn: f64,
    /// Gaussian blur σ the renderer should apply, px.
    pub blur_px: f64,
    /// Relative brightness loss at the image corner: `gain = 1 - v · (r / r_corner)²`.
    pub vignetting: f64,
    /// Exposure that renders at nominal brightness, µs (brightness ∝ exposure / this).
    pub reference_exposure_us: f64,
    /// The lens the simulator renders through (nominal + jitter, or `true_lens`).
    pub true_lens: Option<NominalLens>,
    /// The pose the simulator renders from (nominal + jitter, or `true_cam_from_rig`).
    pub true_cam_from_rig: Option<Rt>,
}

/// `[sim]`, resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    pub seed: u64,
    /// Per camera, same order as `Rig::cameras`.
    pub cameras: Vec<SimCamera>,
    pub unplug: Vec<UnplugEvent>,
    pub motion: SimMotion,
    /// `None`: the scene holds still.
    pub moving_object: Option<SimMovingObject>,
}

impl SimCamera {
    /// Device-clock time for a true time, ns.
    pub fn device_ns(&self, true_ns: i64) -> i64 {
        let scaled = true_ns as f64 * (1.0 + self.drift_ppm * 1e-6);
        scaled.round() as i64 + self.clock_offset_ns
    }
}

pub(super) fn pose_to_rt(p: &RawPose) -> Rt {
    Rt {
        r: p.rotation_deg.map(|d| d * RAD_PER_DEG),
        t: p.translation_mm.map(|mm| mm * M_PER_MM),
    }
}

/// Inputs of one camera for [`resolve`].
pub(super) struct CameraInput<'a> {
    pub overrides: Option<&'a RawSimCamera>,
    pub nominal_lens: Option<&'a NominalLens>,
    pub true_lens: Option<NominalLens>,
    pub nominal_pose: Option<Rt>,
    pub exposure_us: f64,
    /// The rig-frame camera: its true pose is identity by definition.
    pub defines_rig_frame: bool,
}

pub(super) fn resolve_camera(raw: &RawSim, index: usize, cam: &CameraInput<'_>) -> SimCamera {
    let g = raw.defaults();
    let o = cam.overrides.cloned().unwrap_or_default();
    let pick = |c: Option<f64>, d: Option<f64>| c.or(d).unwrap_or(0.0);
    let base = index as u64 * STREAMS;

    let mut rng = Rng::derive(raw.seed, base + STREAM_CLOCK);
    let spread_offset_us = rng.gauss(raw.clock_offset_spread_us);
    let spread_drift_ppm = rng.gauss(raw.drift_spread_ppm);
    let clock_offset_us = match o.clock_offset_us {
        Some(v) => v,
        None => g.clock_offset_us.unwrap_or(0.0) + spread_offset_us,
    };
    let drift_ppm = match o.drift_ppm {
        Some(v) => v,
        None => g.drift_ppm.unwrap_or(0.0) + spread_drift_ppm,
    };

    let true_lens = cam.true_lens.clone().or_else(|| {
        cam.nominal_lens.map(|l| {
            let j = raw.lens_jitter;
            let mut rng = Rng::derive(raw.seed, base + STREAM_LENS);
            let mut p = l.intrinsics.clone();
            for (k, v) in p.iter_mut().enumerate() {
                *v = match k {
                    0 | 1 => *v * (1.0 + rng.gauss(j.focal_rel)),
                    2 | 3 => *v + rng.gauss(j.center_px),
                    _ => *v + rng.gauss(j.distortion_abs),
                };
            }
            NominalLens {
                model: l.model.clone(),
                intrinsics: p,
            }
        })
    });

    let true_cam_from_rig = if cam.defines_rig_frame {
        Some(Rt::IDENTITY)
    } else if let Some(p) = o.true_cam_from_rig.as_ref() {
        Some(pose_to_rt(p))
    } else {
        cam.nominal_pose.map(|nominal| {
            let j = raw.pose_jitter;
            let mut rng = Rng::derive(raw.seed, base + STREAM_POSE);
            let jitter = Rt {
                r: [0; 3].map(|_| rng.gauss(j.rot_deg * RAD_PER_DEG)),
                t: [0; 3].map(|_| rng.gauss(j.trans_mm * M_PER_MM)),
            };
            // Jitter applied in the camera frame: true = jitter ∘ nominal.
            jitter.compose(&nominal)
        })
    };

    SimCamera {
        clock_offset_ns: (clock_offset_us * NS_PER_US).round() as i64,
        drift_ppm,
        trigger_latency_ns: pick(o.trigger_latency_us, g.trigger_latency_us) * NS_PER_US,
        trigger_jitter_ns: pick(o.trigger_jitter_us, g.trigger_jitter_us) * NS_PER_US,
        host_latency_ns: pick(o.host_latency_us, g.host_latency_us) * NS_PER_US,
        host_jitter_ns: pick(o.host_jitter_us, g.host_jitter_us) * NS_PER_US,
        drop_rate: pick(o.drop_rate, g.drop_rate),
        burst_rate: pick(o.burst_rate, g.burst_rate),
        burst_len: o.burst_len.or(g.burst_len).unwrap_or(0),
        corrupt_rate: pick(o.corrupt_rate, g.corrupt_rate),
        pixel_noise_dn: pick(o.pixel_noise_dn, g.pixel_noise_dn),
        blur_px: pick(o.blur_px, g.blur_px),
        vignetting: pick(o.vignetting, g.vignetting),
        reference_exposure_us: raw.reference_exposure_us.unwrap_or(cam.exposure_us),
        true_lens,
        true_cam_from_rig,
    }
}
