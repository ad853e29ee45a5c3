//! V4L2 cameras (UVC webcams, CSI sensors) through the `v4l` crate: mmap streaming, MJPEG /
//! YUYV / GREY, exposure / gain / frame-rate controls. Frames carry the driver's `sequence`
//! (gaps counted as drops), `V4L2_BUF_FLAG_ERROR` as [`FrameFlags::ERROR`], and `device_ns`
//! moved to mid-exposure from the buffer's SOE/EOF timestamp (CLOCK_MONOTONIC).
//!
//! Construction: `V4lBackend::new()`; devices are matched by `/dev/v4l/by-id/…` link or by the
//! USB serial number sysfs reports. Hardware test: `PARALLAX_V4L_DEVICE=/dev/v4l/by-id/… cargo
//! test --features v4l -- --ignored v4l`.

use std::io;
use std::path::{Path, PathBuf};
use std::time::Duration;

use parallax_core::capture::{Camera, CaptureBackend, CaptureError, DeviceInfo};
use parallax_core::frame::{Frame, FrameFlags, Payload, PixelFormat};
use parallax_core::rig::{CameraSettings, CameraSpec, DeviceMatch};
use v4l::buffer::{Flags, Type};
use v4l::control::{Control, Value};
use v4l::format::FourCC;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::capture::Parameters;
use v4l::video::Capture;
use v4l::{Device, Format, Fraction};

use super::timing::{mid_exposure_ns, SequenceTracker, TimestampSource};

const BACKEND: &str = "v4l";
/// Buffers queued to the driver: 4 rides out one slow dequeue at 60 fps without a drop, and
/// keeps latency at most 3 frames.
pub const BUFFER_COUNT: u32 = 4;
/// `/dev/v4l/by-id`: stable names per device model + serial.
const BY_ID_DIR: &str = "/dev/v4l/by-id";

/// V4L2 control ids (`linux/v4l2-controls.h`).
const V4L2_CID_GAIN: u32 = 0x0098_0913;
const V4L2_CID_EXPOSURE_AUTO: u32 = 0x009a_0901;
const V4L2_CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
/// `V4L2_CID_EXPOSURE_AUTO` value for manual exposure.
const V4L2_EXPOSURE_MANUAL: i64 = 1;
/// `V4L2_CID_EXPOSURE_ABSOLUTE` is in units of 100 µs.
const EXPOSURE_ABSOLUTE_UNIT_US: f64 = 100.0;

fn fourcc(fmt: PixelFormat) -> Option<FourCC> {
    match fmt {
        PixelFormat::Mjpeg => Some(FourCC::new(b"MJPG")),
        PixelFormat::Yuyv => Some(FourCC::new(b"YUYV")),
        PixelFormat::Grey8 => Some(FourCC::new(b"GREY")),
        _ => None,
    }
}

/// The V4L2 backend.
#[derive(Default)]
pub struct V4lBackend;

impl V4lBackend {
    pub fn new() -> V4lBackend {
        V4lBackend
    }
}

/// `/dev/videoN` → its by-id link, if any.
fn by_id_links() -> Vec<(PathBuf, PathBuf)> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(BY_ID_DIR) {
        for e in rd.flatten() {
            if let Ok(target) = std::fs::canonicalize(e.path()) {
                out.push((target, e.path()));
            }
        }
    }
    out
}

/// The USB serial number sysfs reports for `/dev/videoN` (interface → device `serial`).
fn sysfs_serial(dev: &Path) -> Option<String> {
    let name = dev.file_name()?.to_str()?;
    let base = PathBuf::from(format!("/sys/class/video4linux/{name}/device"));
    for rel in ["../serial", "serial"] {
        if let Ok(s) = std::fs::read_to_string(base.join(rel)) {
            let s = s.trim().to_string();
            if !s.is_empty() {
                return Some(s);
            }
        }
    }
    None
}

fn is_capture_node(path: &Path) -> Option<String> {
    let dev = Device::with_path(path).ok()?;
    let caps = dev.query_caps().ok()?;
    caps.capabilities
        .contains(v4l::capability::Flags::VIDEO_CAPTURE)
        .then_some(caps.card)
}

impl CaptureBackend for V4lBackend {
    fn name(&self) -> &str {
        BACKEND
    }

    fn enumerate(&mut self) -> Vec<DeviceInfo> {
        let links = by_id_links();
        let mut nodes: Vec<PathBuf> = std::fs::read_dir("/dev")
            .map(|rd| {
                rd.flatten()
                    .map(|e| e.path())
                    .filter(|p| {
                        p.file_name()
                            .and_then(|n| n.to_str())
                            .is_some_and(|n| n.starts_with("video"))
                    })
                    .collect()
            })
            .unwrap_or_default();
        nodes.sort();
        nodes
            .into_iter()
            .filter_map(|p| {
                let card = is_capture_node(&p)?;
                let by_id = links
                    .iter()
                    .find(|(t, _)| *t == p)
                    .map(|(_, l)| l.display().to_string());
                Some((p, card, by_id))
            })
            .enumerate()
            .map(|(i, (p, card, by_id))| DeviceInfo {
                backend: BACKEND.into(),
                index: i as u32,
                path: p.display().to_string(),
                name: card,
                serial: sysfs_serial(&p),
                by_id,
                ip: None,
            })
            .collect()
    }

    fn open(&mut self, spec: &CameraSpec) -> Result<Box<dyn Camera>, CaptureError> {
        Ok(Box::new(self.open_camera(spec)?))
    }
}

impl V4lBackend {
    /// [`CaptureBackend::open`] with the concrete type (for `stats`, `set_readout_ns`).
    pub fn open_camera(&mut self, spec: &CameraSpec) -> Result<V4lCamera, CaptureError> {
        let not_found = || CaptureError::NotFound {
            camera: spec.id.clone(),
            matcher: spec.device.clone(),
        };
        let info = match &spec.device {
            DeviceMatch::ById(p) if Path::new(p).exists() => {
                let target = std::fs::canonicalize(p).map_err(|_| not_found())?;
                DeviceInfo {
                    backend: BACKEND.into(),
                    index: 0,
                    path: target.display().to_string(),
                    name: is_capture_node(&target).ok_or_else(not_found)?,
                    serial: sysfs_serial(&target),
                    by_id: Some(p.clone()),
                    ip: None,
                }
            }
            m => self
                .enumerate()
                .into_iter()
                .find(|d| m.matches(d))
                .ok_or_else(not_found)?,
        };
        let dev = Device::with_path(&info.path).map_err(|e| io_error(&spec.id, e))?;
        let mut cam = V4lCamera {
            id: spec.id.clone(),
            info,
            dev,
            stream: None,
            settings: spec.settings.clone(),
            seq: SequenceTracker::default(),
            readout_ns: 0,
            first_after_start: false,
        };
        cam.apply(&spec.settings)?;
        Ok(cam)
    }
}

fn io_error(camera: &str, e: io::Error) -> CaptureError {
    match e.raw_os_error() {
        Some(libc::ENODEV) | Some(libc::ENXIO) => CaptureError::Disconnected {
            camera: camera.to_string(),
        },
        _ if e.kind() == io::ErrorKind::TimedOut => CaptureError::Timeout {
            camera: camera.to_string(),
            timeout: Duration::ZERO,
        },
        _ => CaptureError::Io {
            camera: camera.to_string(),
            source: e,
        },
    }
}

/// Drop and error counters of one V4L2 camera.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct V4lStats {
    pub frames: u64,
    pub dropped: u64,
    pub errors: u64,
    pub restarts: u64,
}

/// One open V4L2 device.
pub struct V4lCamera {
    id: String,
    info: DeviceInfo,
    dev: Device,
    stream: Option<Stream<'static>>,
    settings: CameraSettings,
    seq: SequenceTracker,
    /// Rolling-shutter readout time, ns (V4L2 does not report it; 0 = global shutter).
    readout_ns: i64,
    first_after_start: bool,
}

impl V4lCamera {
    /// Sets the sensor's readout time used for the mid-exposure timestamp (from the sensor
    /// datasheet or a rolling-shutter calibration).
    pub fn set_readout_ns(&mut self, readout_ns: i64) {
        self.readout_ns = readout_ns.max(0);
    }

    /// Frames, drops (sequence gaps), ERROR-flagged frames, restarts so far.
    pub fn stats(&self) -> V4lStats {
        V4lStats {
            frames: self.seq.frames,
            dropped: self.seq.dropped,
            errors: self.seq.errors,
            restarts: self.seq.restarts,
        }
    }

    fn unsupported(&self, what: String) -> CaptureError {
        CaptureError::Unsupported {
            camera: self.id.clone(),
            what,
        }
    }

    fn apply(&mut self, s: &CameraSettings) -> Result<(), CaptureError> {
        let cc = fourcc(s.pixel_format).ok_or_else(|| {
            self.unsupported(format!(
                "pixel format {:?} (v4l: MJPEG, YUYV, GREY8)",
                s.pixel_format
            ))
        })?;
        let got = self
            .dev
            .set_format(&Format::new(s.width, s.height, cc))
            .map_err(|e| io_error(&self.id, e))?;
        if (got.width, got.height, got.fourcc) != (s.width, s.height, cc) {
            return Err(self.unsupported(format!(
                "{}x{} {:?}: the driver offers {}x{} {}",
                s.width, s.height, s.pixel_format, got.width, got.height, got.fourcc
            )));
        }
        if s.fps.is_finite() && s.fps > 0.0 {
            // Frame interval as a fraction with ms resolution of the rate (29.97 → 1000/29970).
            let interval = Fraction::new(1000, (s.fps * 1000.0).round() as u32);
            self.dev
                .set_params(&Parameters::new(interval))
                .map_err(|e| io_error(&self.id, e))?;
        }
        // Manual exposure first (auto exposure would override the value), then gain. Devices
        // without these controls (some CSI bridges) refuse: that is reported, not ignored.
        let exposure = (s.exposure_us / EXPOSURE_ABSOLUTE_UNIT_US).round().max(1.0) as i64;
        for (cid, value, what) in [
            (
                V4L2_CID_EXPOSURE_AUTO,
                V4L2_EXPOSURE_MANUAL,
                "manual exposure",
            ),
            (V4L2_CID_EXPOSURE_ABSOLUTE, exposure, "exposure"),
            // UVC gain has no unit: the rig's gain_db is written as the raw control value.
            (V4L2_CID_GAIN, s.gain_db.round() as i64, "gain"),
        ] {
            self.dev
                .set_control(Control {
                    id: cid,
                    value: Value::Integer(value),
                })
                .map_err(|e| self.unsupported(format!("{what} = {value}: {e}")))?;
        }
        self.settings = s.clone();
        Ok(())
    }
}

/// A buffer timestamp (CLOCK_MONOTONIC timeval) in ns.
// `time_t` is i64 here but i32 on 32-bit targets: the casts are for those.
#[allow(clippy::unnecessary_cast)]
fn timeval_ns(sec: libc::time_t, usec: libc::time_t) -> i64 {
    sec as i64 * 1_000_000_000 + usec as i64 * 1000
}

/// Whether an MJPEG payload has the JPEG start and end markers (a cheap check for truncated
/// frames; full validation needs a decode).
fn jpeg_markers_ok(b: &[u8]) -> bool {
    b.len() >= 4
        && b[..2] == [0xff, 0xd8]
        && b[b.len().saturating_sub(64)..]
            .windows(2)
            .any(|w| w == [0xff, 0xd9])
}

impl Camera for V4lCamera {
    fn id(&self) -> &str {
        &self.id
    }

    fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CaptureError> {
        if self.stream.is_some() {
            return Err(CaptureError::State {
                camera: self.id.clone(),
                what: "configure while streaming; stop first".into(),
            });
        }
        self.apply(settings)
    }

    fn start(&mut self) -> Result<(), CaptureError> {
        if self.stream.is_none() {
            let s = Stream::with_buffers(&self.dev, Type::VideoCapture, BUFFER_COUNT)
                .map_err(|e| io_error(&self.id, e))?;
            self.stream = Some(s);
            self.seq.restart();
            self.first_after_start = true;
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CaptureError> {
        // Dropping the stream unmaps the buffers and sends STREAMOFF.
        self.stream = None;
        Ok(())
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CaptureError> {
        let id = self.id.clone();
        let stream = self.stream.as_mut().ok_or_else(|| CaptureError::State {
            camera: id.clone(),
            what: "next_frame before start".into(),
        })?;
        stream.set_timeout(timeout.max(Duration::from_millis(1)));
        let (buf, meta) = match stream.next() {
            Ok(x) => x,
            Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                return Err(CaptureError::Timeout {
                    camera: id,
                    timeout,
                })
            }
            Err(e) => return Err(io_error(&id, e)),
        };
        let host_mono_ns = crate::capture::host_mono_now_ns();
        let realtime_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as i64)
            .unwrap_or(0);
        let used = (meta.bytesused as usize).min(buf.len());
        let data = buf[..used].to_vec();
        let raw_flags = u32::from(meta.flags);
        let error = meta.flags.contains(Flags::ERROR);
        let step = self.seq.observe(meta.sequence as u64, error);
        let mut flags = FrameFlags::TS_MID_EXPOSURE;
        if error {
            flags |= FrameFlags::ERROR;
        }
        let s = &self.settings;
        match s.pixel_format.bytes_per_pixel() {
            Some(bpp) if data.len() < bpp * s.width as usize * s.height as usize => {
                flags |= FrameFlags::INCOMPLETE
            }
            None if !jpeg_markers_ok(&data) => flags |= FrameFlags::CORRUPT,
            _ => {}
        }
        if self.first_after_start || step.restarted {
            flags |= FrameFlags::RESTARTED;
            self.first_after_start = false;
        }
        let ts_ns = timeval_ns(meta.timestamp.sec, meta.timestamp.usec);
        let src = TimestampSource::from_v4l2_flags(raw_flags);
        let exposure_ns = (s.exposure_us * 1000.0).round() as i64;
        Ok(Frame {
            camera_id: id,
            sequence: step.sequence,
            trigger_seq: None,
            device_ns: mid_exposure_ns(ts_ns, src, exposure_ns, self.readout_ns),
            host_mono_ns,
            realtime_ns,
            exposure_us: s.exposure_us,
            gain_db: s.gain_db,
            flags,
            pixel_format: s.pixel_format,
            width: s.width,
            height: s.height,
            payload: Payload::Bytes(data),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_core::rig::CameraTrigger;

    #[test]
    fn jpeg_marker_check() {
        assert!(jpeg_markers_ok(&[0xff, 0xd8, 1, 2, 3, 0xff, 0xd9]));
        assert!(!jpeg_markers_ok(&[0xff, 0xd8, 1, 2, 3, 4]));
        assert!(!jpeg_markers_ok(&[0, 0, 0xff, 0xd9]));
    }

    #[test]
    fn absent_device_is_not_found() {
        let spec = CameraSpec {
            id: "cam0".into(),
            index: 0,
            line: 1,
            backend: parallax_core::rig::Backend::V4l,
            device: DeviceMatch::ById("/dev/v4l/by-id/no-such-camera".into()),
            settings: CameraSettings {
                width: 640,
                height: 480,
                pixel_format: PixelFormat::Mjpeg,
                fps: 30.0,
                exposure_us: 10_000.0,
                gain_db: 0.0,
                trigger: CameraTrigger::FreeRun,
                trigger_line: None,
            },
            lens: None,
            cam_from_rig: None,
            tolerance: None,
            depth: None,
        };
        assert!(matches!(
            V4lBackend::new().open(&spec),
            Err(CaptureError::NotFound { .. })
        ));
    }

    /// A real camera: `PARALLAX_V4L_DEVICE=/dev/v4l/by-id/…` (640x480 MJPEG at 30 fps).
    #[test]
    #[ignore]
    fn v4l_streams_from_a_real_device() {
        let path = std::env::var("PARALLAX_V4L_DEVICE").expect("set PARALLAX_V4L_DEVICE");
        let mut spec_settings = CameraSettings {
            width: 640,
            height: 480,
            pixel_format: PixelFormat::Mjpeg,
            fps: 30.0,
            exposure_us: 10_000.0,
            gain_db: 0.0,
            trigger: CameraTrigger::FreeRun,
            trigger_line: None,
        };
        if let Ok(f) = std::env::var("PARALLAX_V4L_FORMAT") {
            spec_settings.pixel_format = serde_json::from_str(&format!("\"{f}\"")).unwrap();
        }
        let spec = CameraSpec {
            id: "hw".into(),
            index: 0,
            line: 1,
            backend: parallax_core::rig::Backend::V4l,
            device: DeviceMatch::ById(path),
            settings: spec_settings,
            lens: None,
            cam_from_rig: None,
            tolerance: None,
            depth: None,
        };
        let mut cam = V4lBackend::new().open(&spec).unwrap();
        cam.start().unwrap();
        let frames: Vec<Frame> = (0..30)
            .map(|_| cam.next_frame(Duration::from_secs(2)).unwrap())
            .collect();
        assert!(frames[0].flags.contains(FrameFlags::RESTARTED));
        for w in frames.windows(2) {
            assert!(w[1].sequence > w[0].sequence, "sequence must increase");
            assert!(w[1].device_ns > w[0].device_ns, "timestamps must increase");
        }
    }
}
