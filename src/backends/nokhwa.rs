//! Preview capture through nokhwa (V4L2 on Linux; AVFoundation / Media Foundation where nokhwa
//! is built for them). For previews and platforms without a native backend only: nokhwa drops
//! the driver's sequence numbers and timestamp-source flags, so frames here are numbered by
//! the host, `device_ns` is the host monotonic receipt time (no TS_* flag: the instant is
//! unknown), and drops cannot be detected. Use the `v4l` backend for synchronised capture.
//!
//! Construction: `NokhwaBackend::new()`; devices are matched by serial (nokhwa's `misc`
//! field, which on V4L2 holds the bus info) or by path as `by_id`.

use std::sync::mpsc;
use std::time::Duration;

use nokhwa::utils::{
    ApiBackend, CameraFormat, CameraIndex, FrameFormat, RequestedFormat, RequestedFormatType,
    Resolution,
};
use parallax_core::capture::{Camera, CaptureBackend, CaptureError, DeviceInfo};
use parallax_core::frame::{Frame, FrameFlags, Payload, PixelFormat};
use parallax_core::rig::{CameraSettings, CameraSpec};

const BACKEND: &str = "nokhwa";

/// The nokhwa backend.
#[derive(Default)]
pub struct NokhwaBackend;

impl NokhwaBackend {
    pub fn new() -> NokhwaBackend {
        NokhwaBackend
    }
}

impl CaptureBackend for NokhwaBackend {
    fn name(&self) -> &str {
        BACKEND
    }

    fn enumerate(&mut self) -> Vec<DeviceInfo> {
        nokhwa::query(ApiBackend::Auto)
            .unwrap_or_default()
            .into_iter()
            .enumerate()
            .map(|(i, c)| DeviceInfo {
                backend: BACKEND.into(),
                index: i as u32,
                path: c.index().to_string(),
                name: c.human_name(),
                serial: Some(c.misc()).filter(|m| !m.is_empty()),
                by_id: Some(c.index().to_string()),
                ip: None,
            })
            .collect()
    }

    fn open(&mut self, spec: &CameraSpec) -> Result<Box<dyn Camera>, CaptureError> {
        let info = self
            .enumerate()
            .into_iter()
            .find(|d| spec.device.matches(d))
            .ok_or_else(|| CaptureError::NotFound {
                camera: spec.id.clone(),
                matcher: spec.device.clone(),
            })?;
        let index = match info.path.parse::<u32>() {
            Ok(i) => CameraIndex::Index(i),
            Err(_) => CameraIndex::String(info.path.clone()),
        };
        let fmt = camera_format(&spec.id, &spec.settings)?;
        // nokhwa's camera is not Send: it lives on its own thread, driven over a channel.
        let (tx, rx) = mpsc::channel::<Cmd>();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
        let worker = std::thread::Builder::new()
            .name(format!("nokhwa-{}", spec.id))
            .spawn(move || worker(index, fmt, rx, ready_tx))
            .map_err(|source| CaptureError::Io {
                camera: spec.id.clone(),
                source,
            })?;
        ready_rx
            .recv()
            .unwrap_or_else(|_| Err("nokhwa worker exited".into()))
            .map_err(|what| CaptureError::Unsupported {
                camera: spec.id.clone(),
                what,
            })?;
        Ok(Box::new(NokhwaCamera {
            id: spec.id.clone(),
            info,
            tx,
            _worker: worker,
            settings: spec.settings.clone(),
            next_seq: 0,
            streaming: false,
        }))
    }
}

type Reply<T> = mpsc::Sender<Result<T, String>>;

enum Cmd {
    Configure(CameraFormat, Reply<()>),
    Start(Reply<()>),
    Stop(Reply<()>),
    /// Bytes, width, height.
    Frame(Reply<(Vec<u8>, u32, u32)>),
}

fn request(fmt: CameraFormat) -> RequestedFormat<'static> {
    let formats: &'static [FrameFormat] = match fmt.format() {
        FrameFormat::MJPEG => &[FrameFormat::MJPEG],
        FrameFormat::YUYV => &[FrameFormat::YUYV],
        _ => &[FrameFormat::GRAY],
    };
    RequestedFormat::with_formats(RequestedFormatType::Exact(fmt), formats)
}

fn worker(
    index: CameraIndex,
    fmt: CameraFormat,
    rx: mpsc::Receiver<Cmd>,
    ready: mpsc::Sender<Result<(), String>>,
) {
    let mut cam = match nokhwa::Camera::new(index, request(fmt)) {
        Ok(c) => {
            let _ = ready.send(Ok(()));
            c
        }
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return;
        }
    };
    // Replies to a caller that gave up (timeout) are dropped with their channel.
    for cmd in rx {
        match cmd {
            Cmd::Configure(f, r) => {
                let _ = r.send(
                    cam.set_camera_requset(request(f))
                        .map(|_| ())
                        .map_err(|e| e.to_string()),
                );
            }
            Cmd::Start(r) => {
                let _ = r.send(cam.open_stream().map_err(|e| e.to_string()));
            }
            Cmd::Stop(r) => {
                let _ = r.send(cam.stop_stream().map_err(|e| e.to_string()));
            }
            Cmd::Frame(r) => {
                let out = cam.frame().map_err(|e| e.to_string()).map(|b| {
                    let res = b.resolution();
                    (b.buffer().to_vec(), res.width(), res.height())
                });
                let _ = r.send(out);
            }
        }
    }
}

fn camera_format(id: &str, s: &CameraSettings) -> Result<CameraFormat, CaptureError> {
    let ff = match s.pixel_format {
        PixelFormat::Mjpeg => FrameFormat::MJPEG,
        PixelFormat::Yuyv => FrameFormat::YUYV,
        PixelFormat::Grey8 => FrameFormat::GRAY,
        other => {
            return Err(CaptureError::Unsupported {
                camera: id.to_string(),
                what: format!("pixel format {other:?} (nokhwa: MJPEG, YUYV, GREY8)"),
            })
        }
    };
    Ok(CameraFormat::new(
        Resolution::new(s.width, s.height),
        ff,
        s.fps.round().max(1.0) as u32,
    ))
}

/// One open nokhwa camera (a handle to its worker thread).
pub struct NokhwaCamera {
    id: String,
    info: DeviceInfo,
    tx: mpsc::Sender<Cmd>,
    _worker: std::thread::JoinHandle<()>,
    settings: CameraSettings,
    next_seq: u64,
    streaming: bool,
}

/// How long configure / start / stop wait for the worker (opening a V4L2 stream takes
/// ~100 ms; margin for a loaded host).
const CONTROL_TIMEOUT: Duration = Duration::from_secs(5);

impl NokhwaCamera {
    fn call<T>(
        &self,
        make: impl FnOnce(Reply<T>) -> Cmd,
        timeout: Duration,
    ) -> Result<Result<T, String>, CaptureError> {
        let (rtx, rrx) = mpsc::channel();
        self.tx
            .send(make(rtx))
            .map_err(|_| CaptureError::Disconnected {
                camera: self.id.clone(),
            })?;
        match rrx.recv_timeout(timeout) {
            Ok(r) => Ok(r),
            Err(mpsc::RecvTimeoutError::Timeout) => Err(CaptureError::Timeout {
                camera: self.id.clone(),
                timeout,
            }),
            Err(mpsc::RecvTimeoutError::Disconnected) => Err(CaptureError::Disconnected {
                camera: self.id.clone(),
            }),
        }
    }

    fn state(&self, what: String) -> CaptureError {
        CaptureError::State {
            camera: self.id.clone(),
            what,
        }
    }
}

impl Camera for NokhwaCamera {
    fn id(&self) -> &str {
        &self.id
    }

    fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CaptureError> {
        let fmt = camera_format(&self.id, settings)?;
        self.call(|r| Cmd::Configure(fmt, r), CONTROL_TIMEOUT)?
            .map_err(|what| CaptureError::Unsupported {
                camera: self.id.clone(),
                what,
            })?;
        self.settings = settings.clone();
        Ok(())
    }

    fn start(&mut self) -> Result<(), CaptureError> {
        self.call(Cmd::Start, CONTROL_TIMEOUT)?
            .map_err(|w| self.state(w))?;
        self.streaming = true;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CaptureError> {
        self.streaming = false;
        self.call(Cmd::Stop, CONTROL_TIMEOUT)?
            .map_err(|w| self.state(w))
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CaptureError> {
        if !self.streaming {
            return Err(self.state("next_frame before start".into()));
        }
        let (data, width, height) =
            self.call(Cmd::Frame, timeout)?
                .map_err(|e| CaptureError::Io {
                    camera: self.id.clone(),
                    source: std::io::Error::other(e),
                })?;
        let host_mono_ns = crate::capture::host_mono_now_ns();
        let realtime_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as i64)
            .unwrap_or(0);
        let seq = self.next_seq;
        self.next_seq += 1;
        let mut flags = FrameFlags::NONE;
        if seq == 0 {
            flags |= FrameFlags::RESTARTED;
        }
        Ok(Frame {
            camera_id: self.id.clone(),
            sequence: seq,
            trigger_seq: None,
            device_ns: host_mono_ns,
            host_mono_ns,
            realtime_ns,
            exposure_us: self.settings.exposure_us,
            gain_db: self.settings.gain_db,
            flags,
            pixel_format: self.settings.pixel_format,
            width,
            height,
            payload: Payload::Bytes(data),
        })
    }
}
