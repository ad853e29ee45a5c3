//! The rig file as serde reads it: every table denies unknown keys, values that later checks
//! must point at are `Spanned`. Validation into [`super::Rig`] happens in `super::validate`.

use serde::Deserialize;
use toml::Spanned;

use crate::frame::PixelFormat;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawFile {
    pub rig: RawRig,
    #[serde(default)]
    pub storage: Option<RawStorage>,
    pub trigger: RawTrigger,
    #[serde(default)]
    pub camera: Vec<Spanned<RawCamera>>,
    #[serde(default)]
    pub sim: Option<Spanned<RawSim>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawRig {
    pub id: String,
    #[serde(default)]
    pub description: Option<String>,
    pub sync_tolerance_us: f64,
    #[serde(default)]
    pub rig_frame: Option<Spanned<String>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawStorage {
    pub root: String,
    pub min_free_mb: u64,
}

#[derive(Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum RawTriggerKind {
    Software,
    Serial,
    UsbHid,
    GenicamAction,
    FreeRun,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawTrigger {
    pub source: Spanned<RawTriggerKind>,
    #[serde(default)]
    pub rate_hz: Option<f64>,
    #[serde(default)]
    pub serial: Option<Spanned<String>>,
    #[serde(default)]
    pub by_id: Option<Spanned<String>>,
    #[serde(default)]
    pub ip: Option<Spanned<String>>,
    #[serde(default)]
    pub baud: Option<u32>,
    #[serde(default)]
    pub usb_vid_pid: Option<[u16; 2]>,
    #[serde(default)]
    pub action: Option<RawAction>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawAction {
    pub device_key: u32,
    pub group_key: u32,
    pub group_mask: u32,
}

#[derive(Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub(crate) enum RawBackend {
    Sim,
    V4l,
    Nokhwa,
    Genicam,
    Phone,
}

#[derive(Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum RawCameraTrigger {
    #[default]
    Rig,
    FreeRun,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawCamera {
    pub id: Spanned<String>,
    pub backend: RawBackend,
    #[serde(default)]
    pub serial: Option<Spanned<String>>,
    #[serde(default)]
    pub by_id: Option<Spanned<String>>,
    #[serde(default)]
    pub ip: Option<Spanned<String>>,
    pub resolution: Spanned<[u32; 2]>,
    pub pixel_format: PixelFormat,
    pub fps: Spanned<f64>,
    pub exposure_us: Spanned<f64>,
    #[serde(default)]
    pub gain_db: f64,
    #[serde(default)]
    pub trigger: RawCameraTrigger,
    #[serde(default)]
    pub trigger_line: Option<String>,
    #[serde(default)]
    pub lens: Option<Spanned<RawLens>>,
    #[serde(default)]
    pub cam_from_rig: Option<Spanned<RawPose>>,
    #[serde(default)]
    pub tolerance: Option<Spanned<RawTolerance>>,
    #[serde(default)]
    pub depth: Option<Spanned<RawDepth>>,
    #[serde(default)]
    pub sim: Option<Spanned<RawSimCamera>>,
}

#[derive(Deserialize, Clone)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawLens {
    pub model: String,
    pub intrinsics: Vec<f64>,
}

#[derive(Deserialize, Clone, Copy)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawPose {
    pub rotation_deg: [f64; 3],
    pub translation_mm: [f64; 3],
}

#[derive(Deserialize, Clone, Copy)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawTolerance {
    pub rot_deg: f64,
    pub trans_mm: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawDepth {
    pub resolution: [u32; 2],
    pub pixel_format: Spanned<PixelFormat>,
    pub range_m: [f64; 2],
}

/// Per-camera simulation overrides, `[camera.sim]`; the same keys in `[sim]` are defaults.
#[derive(Deserialize, Default, Clone)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawSimCamera {
    pub clock_offset_us: Option<f64>,
    pub drift_ppm: Option<f64>,
    pub trigger_latency_us: Option<f64>,
    pub trigger_jitter_us: Option<f64>,
    pub host_latency_us: Option<f64>,
    pub host_jitter_us: Option<f64>,
    pub drop_rate: Option<f64>,
    pub burst_rate: Option<f64>,
    pub burst_len: Option<u32>,
    pub corrupt_rate: Option<f64>,
    pub pixel_noise_dn: Option<f64>,
    pub blur_px: Option<f64>,
    pub vignetting: Option<f64>,
    pub true_lens: Option<Spanned<RawLens>>,
    pub true_cam_from_rig: Option<RawPose>,
}

#[derive(Deserialize, Clone, Copy, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawLensJitter {
    #[serde(default)]
    pub focal_rel: f64,
    #[serde(default)]
    pub center_px: f64,
    #[serde(default)]
    pub distortion_abs: f64,
}

#[derive(Deserialize, Clone, Copy, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawPoseJitter {
    pub rot_deg: f64,
    pub trans_mm: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawUnplug {
    pub camera: Spanned<String>,
    pub at_frame: u64,
    pub down_frames: u64,
}

#[derive(Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum RawMotionKind {
    #[default]
    Static,
    Orbit,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawMotion {
    pub kind: RawMotionKind,
    #[serde(default)]
    pub radius_m: f64,
    #[serde(default)]
    pub height_m: f64,
    #[serde(default)]
    pub period_s: f64,
    #[serde(default)]
    pub look_at_m: [f64; 3],
}

/// `[sim.moving_object]`: the scene's moving object (the studio room's rolling ball).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawMovingObject {
    pub crossing_framesets: Spanned<u32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawSim {
    pub seed: u64,
    #[serde(default)]
    pub reference_exposure_us: Option<f64>,
    #[serde(default)]
    pub clock_offset_spread_us: f64,
    #[serde(default)]
    pub drift_spread_ppm: f64,
    #[serde(default)]
    pub lens_jitter: RawLensJitter,
    #[serde(default)]
    pub pose_jitter: RawPoseJitter,
    #[serde(default)]
    pub unplug: Vec<RawUnplug>,
    #[serde(default)]
    pub motion: Option<RawMotion>,
    #[serde(default)]
    pub moving_object: Option<RawMovingObject>,
    // Defaults for every camera; `[camera.sim]` overrides. Listed out (not flattened) because
    // serde's `flatten` cannot be combined with `deny_unknown_fields`.
    pub clock_offset_us: Option<f64>,
    pub drift_ppm: Option<f64>,
    pub trigger_latency_us: Option<f64>,
    pub trigger_jitter_us: Option<f64>,
    pub host_latency_us: Option<f64>,
    pub host_jitter_us: Option<f64>,
    pub drop_rate: Option<f64>,
    pub burst_rate: Option<f64>,
    pub burst_len: Option<u32>,
    pub corrupt_rate: Option<f64>,
    pub pixel_noise_dn: Option<f64>,
    pub blur_px: Option<f64>,
    pub vignetting: Option<f64>,
}

impl RawSim {
    /// The per-camera keys of `[sim]` as an override set (no true lens/pose at rig level).
    pub fn defaults(&self) -> RawSimCamera {
        RawSimCamera {
            clock_offset_us: self.clock_offset_us,
            drift_ppm: self.drift_ppm,
            trigger_latency_us: self.trigger_latency_us,
            trigger_jitter_us: self.trigger_jitter_us,
            host_latency_us: self.host_latency_us,
            host_jitter_us: self.host_jitter_us,
            drop_rate: self.drop_rate,
            burst_rate: self.burst_rate,
            burst_len: self.burst_len,
            corrupt_rate: self.corrupt_rate,
            pixel_noise_dn: self.pixel_noise_dn,
            blur_px: self.blur_px,
            vignetting: self.vignetting,
            true_lens: None,
            true_cam_from_rig: None,
        }
    }
}
