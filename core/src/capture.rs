//! The capture seams: a [`CaptureBackend`] finds and opens devices, a [`Camera`] streams
//! [`Frame`]s, a [`TriggerSource`] fires exposures. Concrete backends (sim, v4l, nokhwa, aravis,
//! phone) implement these; only the root crate names them.
//!
//! Everything here is synchronous and blocking with explicit timeouts, so core needs no async
//! runtime; a daemon runs one thread per camera.

use std::time::Duration;

use thiserror::Error;

use crate::frame::Frame;
pub use crate::rig::{CameraSettings, CameraSpec, DeviceMatch};

/// What enumeration tells about one device, before it is opened.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Backend name (`"sim"`, `"v4l"`, …).
    pub backend: String,
    /// Position in this enumeration. Not stable: changes with plug order and replugs.
    pub index: u32,
    /// Backend-specific address (`/dev/video3`, `192.168.1.20`, `sim:3`). Not stable either.
    pub path: String,
    /// Human-readable model name.
    pub name: String,
    /// Device serial number, when the device reports one (stable).
    pub serial: Option<String>,
    /// `/dev/v4l/by-id/…` link, for V4L2 devices (stable per device model + serial).
    pub by_id: Option<String>,
    /// IP address, for network cameras.
    pub ip: Option<String>,
}

impl DeviceMatch {
    /// Whether this rig-file match selects `info`.
    pub fn matches(&self, info: &DeviceInfo) -> bool {
        match self {
            DeviceMatch::Serial(s) => info.serial.as_deref() == Some(s.as_str()),
            DeviceMatch::ById(p) => info.by_id.as_deref() == Some(p.as_str()),
            DeviceMatch::Ip(ip) => info.ip.as_deref() == Some(ip.as_str()),
        }
    }
}

/// A trigger pulse or command, as the trigger source numbered it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TriggerId {
    /// Trigger sequence number, from 0 after `arm`; frames carry it as `trigger_seq`.
    pub seq: u64,
    /// Host monotonic time at which the trigger was issued, ns.
    pub host_mono_ns: i64,
}

/// Capture failures. Backends map their native errors onto these so the daemon can react
/// uniformly (retry on `Timeout`, re-enumerate on `Disconnected`, count `Corrupt`).
#[derive(Debug, Error)]
pub enum CaptureError {
    /// No frame arrived within the timeout.
    #[error("camera `{camera}`: no frame within {timeout:?}")]
    Timeout { camera: String, timeout: Duration },
    /// The device went away (ENODEV, USB unplug, GigE heartbeat lost). The handle is dead:
    /// re-enumerate and open again.
    #[error("camera `{camera}`: disconnected")]
    Disconnected { camera: String },
    /// A frame arrived but could not be used (and the backend chose not to deliver it flagged).
    #[error("camera `{camera}`: corrupt frame {sequence}: {reason}")]
    Corrupt {
        camera: String,
        sequence: u64,
        reason: String,
    },
    /// No enumerated device matches the rig file's device match.
    #[error("camera `{camera}`: no device matches {matcher:?}")]
    NotFound { camera: String, matcher: DeviceMatch },
    /// The device refused a setting (resolution, format, rate, exposure…).
    #[error("camera `{camera}`: unsupported setting: {what}")]
    Unsupported { camera: String, what: String },
    /// The call is not valid in the current state (next_frame before start, …).
    #[error("camera `{camera}`: {what}")]
    State { camera: String, what: String },
    /// Operating-system I/O error.
    #[error("camera `{camera}`: {source}")]
    Io {
        camera: String,
        #[source]
        source: std::io::Error,
    },
}

/// A family of devices (one driver stack).
pub trait CaptureBackend: Send {
    /// Backend name as written in rig files (`backend = "sim"`).
    fn name(&self) -> &str;
    /// Devices present now. Indices and paths are only valid for this enumeration.
    fn enumerate(&mut self) -> Vec<DeviceInfo>;
    /// Opens the device the spec's match selects, configured with the spec's settings but
    /// not streaming.
    fn open(&mut self, spec: &CameraSpec) -> Result<Box<dyn Camera>, CaptureError>;
}

/// One open device.
pub trait Camera: Send {
    /// Rig camera id.
    fn id(&self) -> &str;
    /// What enumeration reported for the device this handle opened.
    fn info(&self) -> &DeviceInfo;
    /// Applies settings. Backends may refuse (`Unsupported`) or require `stop` first (`State`).
    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CaptureError>;
    /// Starts streaming (and, for triggered cameras, waiting for triggers).
    fn start(&mut self) -> Result<(), CaptureError>;
    /// Stops streaming; queued frames are discarded.
    fn stop(&mut self) -> Result<(), CaptureError>;
    /// The next frame, waiting at most `timeout`. Damaged frames are delivered with
    /// `FrameFlags::ERROR`/`CORRUPT` set where the backend can still say which frame it was.
    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CaptureError>;
}

/// Something that makes cameras expose: a software command, a trigger box on a serial line,
/// a USB HID device, a GigE Vision action command.
pub trait TriggerSource: Send {
    /// Prepares to fire; resets the trigger sequence to 0.
    fn arm(&mut self) -> Result<(), CaptureError>;
    /// Fires one trigger now.
    fn fire(&mut self) -> Result<TriggerId, CaptureError>;
}
