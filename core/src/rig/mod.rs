//! The rig file (`rigs/*.toml`): which cameras exist, how to find them, how to set them up,
//! where they nominally sit, how they are triggered and — for simulated rigs — what the
//! simulator should get wrong on purpose. Schema and examples: `rigs/README.md`.
//!
//! Units are part of every key name (`exposure_us`, `translation_mm`, `rotation_deg`); values
//! are bare numbers. A key with another unit (`translation_cm`) or a number written as a string
//! with a unit (`"12 cm"`) is rejected with a [`RigError::WrongUnit`] that names the file, line
//! and key. Loading converts everything to SI (metres, radians, nanoseconds) once.
//!
//! Lens models are stored by their mrcal name plus an intrinsics vector and checked against
//! [`LENS_MODELS`] (name and parameter count); building a usable lens from them is
//! `parallax_calib`'s job (`LensModelKind::from_name`), because core must not depend on calib.

mod error;
mod raw;
pub mod sim;
mod validate;

use std::path::{Path, PathBuf};

pub use error::{Loc, RigError};
pub use sim::{SimCamera, SimConfig, SimMotion, SimMovingObject, UnplugEvent};

use crate::frame::PixelFormat;
use crate::pose::Rt;

/// The lens models a rig file may name: mrcal name and number of intrinsics (mrcal order:
/// `fx fy cx cy` then distortion). Kept in step with `parallax_calib::lens::LensModelKind`;
/// KB4 has no mrcal equivalent and is spelled `LENSMODEL_KB4`.
pub const LENS_MODELS: [(&str, usize); 7] = [
    ("LENSMODEL_PINHOLE", 4),
    ("LENSMODEL_OPENCV4", 8),
    ("LENSMODEL_OPENCV5", 9),
    ("LENSMODEL_OPENCV8", 12),
    ("LENSMODEL_OPENCV12", 16),
    ("LENSMODEL_STEREOGRAPHIC", 4),
    ("LENSMODEL_KB4", 8),
];

/// A parsed and validated rig file, in SI units.
#[derive(Clone, Debug, PartialEq)]
pub struct Rig {
    /// Where it was loaded from (or the name given to [`Rig::parse`]).
    pub path: PathBuf,
    /// `[rig] id`.
    pub id: String,
    /// `[rig] description`.
    pub description: Option<String>,
    /// Largest spread of exposure mid-points that still counts as one frameset, ns.
    pub sync_tolerance_ns: i64,
    /// Which frame the nominal poses are relative to.
    pub rig_frame: RigFrame,
    /// Where recordings go.
    pub storage: Storage,
    /// What fires the cameras.
    pub trigger: TriggerConfig,
    /// Cameras in file order; `CameraSpec::index` is the position here.
    pub cameras: Vec<CameraSpec>,
    /// Simulation parameters (`[sim]`), resolved per camera.
    pub sim: Option<SimConfig>,
    /// The file's text, so a recording can keep an exact copy.
    pub source_toml: String,
}

/// The rig coordinate frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RigFrame {
    /// The frame of this camera (index into `Rig::cameras`); its `cam_from_rig` is identity.
    Camera(usize),
    /// Defined by the nominal poses themselves (e.g. the centre of a dome): `rig_frame = "free"`.
    Free,
}

/// `[storage]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Storage {
    /// Root folder for `sessions/<id>/`.
    pub root: PathBuf,
    /// Recording refuses to start (and stops) below this much free space, MiB.
    pub min_free_mb: u64,
}

/// Default `[storage] root` when the table is absent.
pub const DEFAULT_STORAGE_ROOT: &str = "sessions";
/// Default `[storage] min_free_mb`: a 10-second burst of 8 × 3 MP GREY8 at 30 fps is ~5.7 GB;
/// 8 GiB leaves headroom to finish the file and write the manifest.
pub const DEFAULT_MIN_FREE_MB: u64 = 8192;

/// Longest sensor side a rig file may declare, pixels: above the 14204-pixel side of the
/// largest production sensors (150 MP medium-format backs).
pub const MAX_SENSOR_SIDE: u64 = 16384;
/// Most pixels a rig camera may declare: above the 151 MP of the largest production sensor.
/// Also the default pixel budget of every image decoder ([`crate::limits`]).
pub const MAX_SENSOR_PIXELS: u64 = 160_000_000;
/// Trigger and frame rates a rig may ask for, Hz: from one frame every 1000 s (time lapse) to
/// 100 kHz (the fastest high-speed cameras). Outside, the scheduler spins or never fires.
pub const RATE_RANGE_HZ: (f64, f64) = (1e-3, 1e5);
/// Analogue gain a rig may set, dB: machine-vision cameras span about 0..48 dB.
pub const GAIN_RANGE_DB: (f64, f64) = (-20.0, 100.0);
/// Largest camera offset from the rig origin, mm (10 km): any rig fits, 1e300 does not.
pub const MAX_RIG_TRANSLATION_MM: f64 = 1e7;
/// Largest rotation angle per axis written in a pose, degrees.
pub const MAX_ROTATION_DEG: f64 = 720.0;

/// `[trigger] source`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TriggerKind {
    /// The host sends a software trigger to each camera.
    Software,
    /// A trigger box on a serial line (pulses the cameras' trigger inputs).
    Serial,
    /// A USB HID trigger device.
    UsbHid,
    /// GigE Vision scheduled action commands.
    GenicamAction,
    /// No trigger: cameras free-run at their `fps`, framesets matched by timestamp.
    FreeRun,
}

impl TriggerKind {
    /// The rig-file spelling.
    pub fn name(self) -> &'static str {
        match self {
            TriggerKind::Software => "software",
            TriggerKind::Serial => "serial",
            TriggerKind::UsbHid => "usb-hid",
            TriggerKind::GenicamAction => "genicam-action",
            TriggerKind::FreeRun => "free-run",
        }
    }
}

/// GigE Vision action-command keys.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActionCommand {
    pub device_key: u32,
    pub group_key: u32,
    pub group_mask: u32,
}

/// `[trigger]`.
#[derive(Clone, Debug, PartialEq)]
pub struct TriggerConfig {
    pub kind: TriggerKind,
    /// Trigger rate, Hz (`None` only for free-run).
    pub rate_hz: Option<f64>,
    /// How to find the trigger device (serial / usb-hid).
    pub device: Option<DeviceMatch>,
    /// Serial line speed (serial).
    pub baud: Option<u32>,
    /// USB vendor and product id (usb-hid).
    pub usb_vid_pid: Option<[u16; 2]>,
    /// Action-command keys (genicam-action).
    pub action: Option<ActionCommand>,
}

/// `backend` of a camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Backend {
    Sim,
    V4l,
    Nokhwa,
    Genicam,
    Phone,
}

impl Backend {
    /// The rig-file spelling (`"sim"`, `"v4l"`, …), also `CaptureBackend::name`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Sim => "sim",
            Backend::V4l => "v4l",
            Backend::Nokhwa => "nokhwa",
            Backend::Genicam => "genicam",
            Backend::Phone => "phone",
        }
    }
}

/// How a rig file finds a device: only stable identities (never `/dev/videoN`).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum DeviceMatch {
    /// Device serial number.
    Serial(String),
    /// A `/dev/v4l/by-id/…` link.
    ById(String),
    /// IP address of a network camera or phone.
    Ip(String),
}

/// Whether a camera follows the rig trigger.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraTrigger {
    /// Exposes on the rig's `[trigger]` (free-runs if that is `free-run`).
    Rig,
    /// Free-runs at its own `fps` regardless of `[trigger]`.
    FreeRun,
}

/// Stream settings a camera is opened with; `Camera::configure` can change them.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSettings {
    pub width: u32,
    pub height: u32,
    pub pixel_format: PixelFormat,
    /// Frame rate for free-run, and the upper bound for triggered operation, Hz.
    pub fps: f64,
    /// Exposure time, µs.
    pub exposure_us: f64,
    /// Analogue gain, dB.
    pub gain_db: f64,
    pub trigger: CameraTrigger,
    /// Hardware trigger input (`"Line0"`), for backends that have several.
    pub trigger_line: Option<String>,
}

/// A lens model by name with an intrinsics vector (mrcal order).
#[derive(Clone, Debug, PartialEq)]
pub struct NominalLens {
    /// Canonical mrcal name (`LENSMODEL_OPENCV8`).
    pub model: String,
    /// `fx fy cx cy` (pixels) then the model's distortion parameters.
    pub intrinsics: Vec<f64>,
}

/// How far the true pose may be from the nominal one (a prior for the solver, an acceptance
/// bound for the checker).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseTolerance {
    /// Rotation angle, rad.
    pub rot_rad: f64,
    /// Translation norm, m.
    pub trans_m: f64,
}

/// A depth stream registered to its camera's colour image (phones, RGB-D sensors).
#[derive(Clone, Debug, PartialEq)]
pub struct DepthStream {
    pub width: u32,
    pub height: u32,
    /// `DEPTH16_MM` or `DEPTH_F32_M`.
    pub pixel_format: PixelFormat,
    /// Valid depth range, m.
    pub range_m: [f64; 2],
}

/// One `[[camera]]`.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraSpec {
    /// Unique id within the rig.
    pub id: String,
    /// Position in `Rig::cameras`.
    pub index: usize,
    /// Line of the `[[camera]]` header in the rig file (for later error messages).
    pub line: usize,
    pub backend: Backend,
    pub device: DeviceMatch,
    pub settings: CameraSettings,
    /// Nominal lens (starting point and prior for calibration).
    pub lens: Option<NominalLens>,
    /// Nominal `cam_from_rig`, metres / Rodrigues radians.
    pub cam_from_rig: Option<Rt>,
    pub tolerance: Option<PoseTolerance>,
    pub depth: Option<DepthStream>,
}

impl CameraSpec {
    /// Nominal `cam_from_rig`: as written, or identity for an unposed camera that defines the
    /// rig frame. `None` if neither.
    pub fn nominal_cam_from_rig(&self, rig_frame: RigFrame) -> Option<Rt> {
        match (self.cam_from_rig, rig_frame) {
            (Some(rt), _) => Some(rt),
            (None, RigFrame::Camera(i)) if i == self.index => Some(Rt::IDENTITY),
            _ => None,
        }
    }

    /// Rotation tolerance, rad.
    pub fn tolerance_rad(&self) -> Option<f64> {
        self.tolerance.map(|t| t.rot_rad)
    }

    /// Translation tolerance, m.
    pub fn tolerance_m(&self) -> Option<f64> {
        self.tolerance.map(|t| t.trans_m)
    }
}

impl Rig {
    /// Reads and validates a rig file.
    pub fn load(path: impl AsRef<Path>) -> Result<Rig, RigError> {
        let path = path.as_ref();
        let text = crate::limits::read_text(path).map_err(|e| RigError::Io {
            path: path.display().to_string(),
            source: std::io::Error::other(e.to_string()),
        })?;
        Rig::parse(&text, path)
    }

    /// Parses and validates rig-file text; `path` is only used in messages and `Rig::path`.
    pub fn parse(text: &str, path: impl AsRef<Path>) -> Result<Rig, RigError> {
        validate::parse(text, path.as_ref())
    }

    /// The camera with this id.
    pub fn camera(&self, id: &str) -> Option<&CameraSpec> {
        self.cameras.iter().find(|c| c.id == id)
    }

    /// Nominal `cam_from_rig` of camera `index` (see [`CameraSpec::nominal_cam_from_rig`]).
    pub fn nominal_cam_from_rig(&self, index: usize) -> Option<Rt> {
        self.cameras
            .get(index)
            .and_then(|c| c.nominal_cam_from_rig(self.rig_frame))
    }

    /// Resolved simulation parameters of camera `index`, if the rig has `[sim]`.
    pub fn sim_camera(&self, index: usize) -> Option<&SimCamera> {
        self.sim.as_ref().and_then(|s| s.cameras.get(index))
    }
}
