//! Preview capture through nokhwa (V4L2 on Linux; AVFoundation / Media Foundation where nokhwa
//! is built for them). For previews and platforms without a native backend only: nokhwa drops
//! the driver's sequence numbers and timestamp-source flags, so frames here are numbered by
//! the host, `device_ns` is the host monotonic receipt time (no TS_* flag: the instant is
//! unknown), and drops cannot be detected. Use the `v4l` backend for synchronised capture.
//!
//! Construction: `NokhwaBackend::new()`; devices are matched by serial (nokhwa's `misc`
//! field, which on V4L2 holds the bus info) or by path as `by_id`.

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
        let req = RequestedFormat::with_formats(RequestedFormatType::Exact(fmt), &[fmt.format()]);
        let cam = nokhwa::Camera::new(index, req).map_err(|e| CaptureError::Unsupported {
            camera: spec.id.clone(),
            what: e.to_string(),
        })?;
        Ok(Box::new(NokhwaCamera {
            id: spec.id.clone(),
            info,
            cam,
            settings: spec.settings.clone(),
            next_seq: 0,
            streaming: false,
        }))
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

/// One open nokhwa camera.
pub struct NokhwaCamera {
    id: String,
    info: DeviceInfo,
    cam: nokhwa::Camera,
    settings: CameraSettings,
    next_seq: u64,
    streaming: bool,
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
        self.cam
            .set_camera_requset(RequestedFormat::with_formats(
                RequestedFormatType::Exact(fmt),
                &[fmt.format()],
            ))
            .map_err(|e| CaptureError::Unsupported {
                camera: self.id.clone(),
                what: e.to_string(),
            })?;
        self.settings = settings.clone();
        Ok(())
    }

    fn start(&mut self) -> Result<(), CaptureError> {
        self.cam.open_stream().map_err(|e| CaptureError::State {
            camera: self.id.clone(),
            what: e.to_string(),
        })?;
        self.streaming = true;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CaptureError> {
        self.streaming = false;
        self.cam.stop_stream().map_err(|e| CaptureError::State {
            camera: self.id.clone(),
            what: e.to_string(),
        })
    }

    /// Blocks until nokhwa delivers a frame (nokhwa has no timeout; `timeout` is unused).
    fn next_frame(&mut self, _timeout: Duration) -> Result<Frame, CaptureError> {
        if !self.streaming {
            return Err(CaptureError::State {
                camera: self.id.clone(),
                what: "next_frame before start".into(),
            });
        }
        let buf = self.cam.frame().map_err(|e| CaptureError::Io {
            camera: self.id.clone(),
            source: std::io::Error::other(e.to_string()),
        })?;
        let host_mono_ns = crate::trigger::host_mono_ns();
        let realtime_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as i64)
            .unwrap_or(0);
        let res = buf.resolution();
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
            width: res.width(),
            height: res.height(),
            payload: Payload::Bytes(buf.buffer().to_vec()),
        })
    }
}
