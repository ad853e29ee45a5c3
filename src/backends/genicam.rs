//! GenICam cameras (GigE Vision, USB3 Vision) through aravis. Frames carry the device
//! `frame_id` (gaps counted as drops), the device timestamp moved to mid-exposure, and buffer
//! status (`MissingPackets`, `Timeout`, …) as [`FrameFlags::INCOMPLETE`] / `ERROR`. Scheduled
//! triggering by GVCP action command is [`super::gvcp::ActionTrigger`]; cameras are prepared
//! for it with [`GenicamCamera::use_action_trigger`].
//!
//! Construction: `GenicamBackend::new()`; devices are matched by IP address (GigE), serial
//! number (read from the opened camera), or aravis device id given as `by_id`. An IP address
//! that discovery does not list (a camera on a routed subnet, or on loopback, which has no
//! broadcast) is opened directly. [`GenicamBackend::software_trigger`] is the rig trigger for
//! `source = "software"`: one `TriggerSoftware` to every camera the backend opened.
//! [`GenicamBackend::with_action_keys`] arms cameras for GVCP action commands as they open.
//! With `PARALLAX_GENICAM_FAKE=1` the registry enables aravis' `Fake` interface
//! ([`GenicamBackend::with_fake_camera`]): a rig can then name its in-process fake camera
//! (aravis lists it with `serial = "1"`).

use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;

use aravis::prelude::*;
use aravis::{Buffer, BufferStatus, Camera as ArvCamera, PixelFormat as ArvPixelFormat, Stream};
use parallax_core::capture::{
    Camera, CaptureBackend, CaptureError, DeviceInfo, TriggerId, TriggerSource,
};
use parallax_core::frame::{Frame, FrameFlags, Payload, PixelFormat};
use parallax_core::rig::{CameraSettings, CameraSpec, CameraTrigger, DeviceMatch};

use super::timing::{mid_exposure_ns, SequenceTracker, TimestampSource};

const BACKEND: &str = "genicam";
/// Buffers queued to the aravis stream: 8 covers a 30 ms host stall at 200 fps.
pub const BUFFER_COUNT: usize = 8;
/// GEV 2 / U3V `frame_id` is 64 bits (GEV 1 block ids are 16 bits: use `with_bits(16)`).
const FRAME_ID_BITS: u32 = 64;

/// aravis keeps a global device list; serialise our access to it.
static DEVICE_LIST: Mutex<()> = Mutex::new(());

/// One entry of aravis' device list.
struct Listed {
    id: String,
    vendor: String,
    model: String,
    serial: String,
    address: String,
}

/// A string aravis returned (`NULL` → empty).
///
/// # Safety
/// `p` is NULL or a NUL-terminated string valid for the call.
unsafe fn c_string(p: *const std::ffi::c_char) -> String {
    if p.is_null() {
        String::new()
    } else {
        // SAFETY: non-NULL and NUL-terminated by the caller's contract.
        unsafe { std::ffi::CStr::from_ptr(p) }
            .to_string_lossy()
            .into_owned()
    }
}

fn list_devices() -> Vec<Listed> {
    let _g = DEVICE_LIST.lock().unwrap_or_else(|p| p.into_inner());
    // SAFETY: every call into aravis' global device list in this crate holds DEVICE_LIST;
    // indices are below the count just read, and the strings are copied before the lock ends.
    // (The aravis crate's `get_device_list` omits the serial number, hence the direct calls.)
    unsafe {
        aravis_sys::arv_update_device_list();
        (0..aravis_sys::arv_get_n_devices())
            .map(|i| Listed {
                id: c_string(aravis_sys::arv_get_device_id(i)),
                vendor: c_string(aravis_sys::arv_get_device_vendor(i)),
                model: c_string(aravis_sys::arv_get_device_model(i)),
                serial: c_string(aravis_sys::arv_get_device_serial_nbr(i)),
                address: c_string(aravis_sys::arv_get_device_address(i)),
            })
            .collect()
    }
}

fn glib_err(camera: &str, what: &str, e: aravis::glib::Error) -> CaptureError {
    CaptureError::Unsupported {
        camera: camera.to_string(),
        what: format!("{what}: {e}"),
    }
}

/// The aravis action-command selector cameras are armed on (`TriggerSource = Action1`).
pub const ACTION_SELECTOR: u32 = 1;

/// Cameras a software trigger reaches: a handle to each opened camera's device, alive while
/// that camera is (the token is the camera's).
type TriggerTargets = Arc<Mutex<Vec<(String, Weak<()>, ArvCamera)>>>;

/// The aravis backend.
pub struct GenicamBackend {
    targets: TriggerTargets,
    action_keys: Option<(u32, u32, u32)>,
}

impl GenicamBackend {
    pub fn new() -> GenicamBackend {
        GenicamBackend {
            targets: Arc::new(Mutex::new(Vec::new())),
            action_keys: None,
        }
    }

    /// A backend that also sees aravis' in-process fake camera (no network needed).
    pub fn with_fake_camera() -> GenicamBackend {
        let _g = DEVICE_LIST.lock().unwrap_or_else(|p| p.into_inner());
        // SAFETY: a NUL-terminated literal; aravis copies the name.
        unsafe { aravis_sys::arv_enable_interface(c"Fake".as_ptr()) };
        GenicamBackend::new()
    }

    /// Rig-triggered cameras are armed for action commands with these keys as they open
    /// (`TriggerSource = Action1`, see [`GenicamCamera::use_action_trigger`]).
    pub fn with_action_keys(mut self, device_key: u32, group_key: u32, group_mask: u32) -> Self {
        self.action_keys = Some((device_key, group_key, group_mask));
        self
    }

    /// The rig trigger for software-triggered GenICam rigs: each `fire` sends
    /// `TriggerSoftware` to every camera this backend has open (including cameras opened
    /// again after a replug), stamped with the host time just before the first command.
    pub fn software_trigger(&self) -> GenicamSoftwareTrigger {
        GenicamSoftwareTrigger {
            targets: self.targets.clone(),
            seq: 0,
            armed: false,
        }
    }
}

/// See [`GenicamBackend::software_trigger`].
pub struct GenicamSoftwareTrigger {
    targets: TriggerTargets,
    seq: u64,
    armed: bool,
}

impl TriggerSource for GenicamSoftwareTrigger {
    fn arm(&mut self) -> Result<(), CaptureError> {
        self.seq = 0;
        self.armed = true;
        Ok(())
    }

    fn fire(&mut self) -> Result<TriggerId, CaptureError> {
        if !self.armed {
            return Err(CaptureError::State {
                camera: "genicam software trigger".into(),
                what: "fire before arm".into(),
            });
        }
        let mut targets = self.targets.lock().unwrap_or_else(|p| p.into_inner());
        targets.retain(|(_, alive, _)| alive.strong_count() > 0);
        let host_mono_ns = crate::capture::host_mono_now_ns();
        // Every camera gets its command even if one fails; the first failure is reported. A
        // camera that missed the trigger shows as a missing frame in that frameset.
        let mut first_err = None;
        for (id, _, cam) in targets.iter() {
            if let Err(e) = cam.software_trigger() {
                first_err.get_or_insert_with(|| glib_err(id, "TriggerSoftware", e));
            }
        }
        drop(targets);
        let seq = self.seq;
        self.seq += 1;
        match first_err {
            Some(e) => Err(e),
            None => Ok(TriggerId { seq, host_mono_ns }),
        }
    }
}

impl Default for GenicamBackend {
    fn default() -> Self {
        GenicamBackend::new()
    }
}

fn to_info(i: usize, d: &Listed) -> DeviceInfo {
    DeviceInfo {
        backend: BACKEND.into(),
        index: i as u32,
        path: d.id.clone(),
        name: format!("{} {}", d.vendor, d.model),
        serial: (!d.serial.is_empty()).then(|| d.serial.clone()),
        by_id: Some(d.id.clone()),
        ip: (!d.address.is_empty() && d.address != "0.0.0.0").then(|| d.address.clone()),
    }
}

impl CaptureBackend for GenicamBackend {
    fn name(&self) -> &str {
        BACKEND
    }

    fn enumerate(&mut self) -> Vec<DeviceInfo> {
        list_devices()
            .iter()
            .enumerate()
            .map(|(i, d)| to_info(i, d))
            .collect()
    }

    fn open(&mut self, spec: &CameraSpec) -> Result<Box<dyn Camera>, CaptureError> {
        Ok(Box::new(self.open_camera(spec)?))
    }
}

impl GenicamBackend {
    /// [`CaptureBackend::open`] with the concrete type (for `use_action_trigger`,
    /// `software_trigger`, `set_timestamp_model`).
    pub fn open_camera(&mut self, spec: &CameraSpec) -> Result<GenicamCamera, CaptureError> {
        let not_found = || CaptureError::NotFound {
            camera: spec.id.clone(),
            matcher: spec.device.clone(),
        };
        let listed = self
            .enumerate()
            .into_iter()
            .find(|d| spec.device.matches(d));
        let (cam, info) = match (listed, &spec.device) {
            (Some(info), _) => (
                ArvCamera::new(Some(&info.path)).map_err(|_| not_found())?,
                info,
            ),
            // Discovery broadcasts; a camera on another subnet or on loopback answers a
            // discovery sent to its own address, which aravis does for an IP name.
            (None, DeviceMatch::Ip(ip)) => {
                let cam = {
                    let _g = DEVICE_LIST.lock().unwrap_or_else(|p| p.into_inner());
                    ArvCamera::new(Some(ip)).map_err(|_| not_found())?
                };
                let s = |r: Result<aravis::glib::GString, _>| r.ok().map(|g| g.to_string());
                let (vendor, model) = (s(cam.vendor_name()), s(cam.model_name()));
                let serial = s(cam.device_serial_number());
                let info = DeviceInfo {
                    backend: BACKEND.into(),
                    index: 0,
                    path: ip.clone(),
                    name: format!(
                        "{} {}",
                        vendor.unwrap_or_default(),
                        model.unwrap_or_default()
                    ),
                    serial,
                    by_id: None,
                    ip: Some(ip.clone()),
                };
                (cam, info)
            }
            (None, _) => return Err(not_found()),
        };
        if let DeviceMatch::Serial(want) = &spec.device {
            // The id-derived serial is a guess; the device's own register decides.
            if let Ok(sn) = cam.device_serial_number() {
                if sn.as_str() != want {
                    return Err(not_found());
                }
            }
        }
        let mut c = GenicamCamera {
            id: spec.id.clone(),
            info,
            cam,
            stream: None,
            settings: spec.settings.clone(),
            seq: SequenceTracker::with_bits(FRAME_ID_BITS),
            ts_source: TimestampSource::StartOfExposure,
            readout_ns: 0,
            first_after_start: false,
            alive: Arc::new(()),
        };
        c.apply(&spec.settings)?;
        if let (Some((dk, gk, gm)), CameraTrigger::Rig) = (self.action_keys, spec.settings.trigger)
        {
            c.use_action_trigger(ACTION_SELECTOR, dk, gk, gm)?;
        }
        let mut targets = self.targets.lock().unwrap_or_else(|p| p.into_inner());
        targets.retain(|(id, alive, _)| alive.strong_count() > 0 && *id != spec.id);
        targets.push((spec.id.clone(), Arc::downgrade(&c.alive), c.cam.clone()));
        Ok(c)
    }
}

fn arv_format(f: PixelFormat) -> Option<ArvPixelFormat> {
    match f {
        PixelFormat::Grey8 => Some(ArvPixelFormat::MONO_8),
        PixelFormat::Rgb8 => Some(ArvPixelFormat::RGB_8_PACKED),
        PixelFormat::Yuyv => Some(ArvPixelFormat::YUV_422_YUYV_PACKED),
        _ => None,
    }
}

/// One open GenICam camera.
pub struct GenicamCamera {
    id: String,
    info: DeviceInfo,
    cam: ArvCamera,
    stream: Option<Stream>,
    settings: CameraSettings,
    seq: SequenceTracker,
    ts_source: TimestampSource,
    readout_ns: i64,
    first_after_start: bool,
    /// Held while this camera is open: the backend's software trigger reaches it until then.
    alive: Arc<()>,
}

impl GenicamCamera {
    /// Which instant the device timestamp latches (SFNC leaves it to the vendor; most latch
    /// exposure start, the default here) and the rolling-shutter readout time, ns.
    pub fn set_timestamp_model(&mut self, src: TimestampSource, readout_ns: i64) {
        self.ts_source = src;
        self.readout_ns = readout_ns.max(0);
    }

    /// Arms the camera for GVCP action commands: `TriggerSource = Action<n>` and the keys
    /// (SFNC `ActionDeviceKey`, `ActionGroupKey`, `ActionGroupMask`, selector `n`).
    pub fn use_action_trigger(
        &mut self,
        action: u32,
        device_key: u32,
        group_key: u32,
        group_mask: u32,
    ) -> Result<(), CaptureError> {
        let id = self.id.clone();
        let e = |what: &str| {
            let id = id.clone();
            let what = what.to_string();
            move |err| glib_err(&id, &what, err)
        };
        self.cam
            .set_integer("ActionDeviceKey", device_key as i64)
            .map_err(e("ActionDeviceKey"))?;
        self.cam
            .set_integer("ActionSelector", action as i64)
            .map_err(e("ActionSelector"))?;
        self.cam
            .set_integer("ActionGroupKey", group_key as i64)
            .map_err(e("ActionGroupKey"))?;
        self.cam
            .set_integer("ActionGroupMask", group_mask as i64)
            .map_err(e("ActionGroupMask"))?;
        self.cam
            .set_trigger(&format!("Action{action}"))
            .map_err(e("TriggerSource Action"))
    }

    /// Sends a software trigger (TriggerSoftware).
    pub fn software_trigger(&self) -> Result<(), CaptureError> {
        self.cam
            .software_trigger()
            .map_err(|e| glib_err(&self.id, "TriggerSoftware", e))
    }

    /// Frames, drops (frame-id gaps), flagged buffers, restarts.
    pub fn stats(&self) -> (u64, u64, u64, u64) {
        (
            self.seq.frames,
            self.seq.dropped,
            self.seq.errors,
            self.seq.restarts,
        )
    }

    fn apply(&mut self, s: &CameraSettings) -> Result<(), CaptureError> {
        let id = self.id.clone();
        let e = |what: String| {
            let id = id.clone();
            move |err| glib_err(&id, &what, err)
        };
        let fmt = arv_format(s.pixel_format).ok_or_else(|| CaptureError::Unsupported {
            camera: id.clone(),
            what: format!(
                "pixel format {:?} (genicam: GREY8, RGB8, YUYV)",
                s.pixel_format
            ),
        })?;
        self.cam
            .set_pixel_format(fmt)
            .map_err(e(format!("pixel format {:?}", s.pixel_format)))?;
        self.cam
            .set_region(0, 0, s.width as i32, s.height as i32)
            .map_err(e(format!("region {}x{}", s.width, s.height)))?;
        self.cam
            .set_exposure_time(s.exposure_us)
            .map_err(e(format!("exposure {} µs", s.exposure_us)))?;
        // SFNC Gain is in dB.
        self.cam
            .set_gain(s.gain_db)
            .map_err(e(format!("gain {} dB", s.gain_db)))?;
        match s.trigger {
            CameraTrigger::FreeRun => {
                self.cam
                    .clear_triggers()
                    .map_err(e("clear triggers".into()))?;
                self.cam
                    .set_frame_rate(s.fps)
                    .map_err(e(format!("frame rate {} Hz", s.fps)))?;
            }
            CameraTrigger::Rig => {
                let src = s.trigger_line.as_deref().unwrap_or("Software");
                self.cam
                    .set_trigger(src)
                    .map_err(e(format!("trigger source {src}")))?;
            }
        }
        self.settings = s.clone();
        Ok(())
    }
}

impl Camera for GenicamCamera {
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
        if self.stream.is_some() {
            return Ok(());
        }
        let id = self.id.clone();
        let payload = self
            .cam
            .payload()
            .map_err(|e| glib_err(&id, "payload size", e))? as usize;
        let stream = self
            .cam
            .create_stream()
            .map_err(|e| glib_err(&id, "create stream", e))?;
        for _ in 0..BUFFER_COUNT {
            stream.push_buffer(Buffer::new_allocate(payload));
        }
        self.cam
            .start_acquisition()
            .map_err(|e| glib_err(&id, "start acquisition", e))?;
        self.stream = Some(stream);
        self.seq.restart();
        self.first_after_start = true;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CaptureError> {
        if self.stream.take().is_some() {
            self.cam
                .stop_acquisition()
                .map_err(|e| glib_err(&self.id, "stop acquisition", e))?;
        }
        Ok(())
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CaptureError> {
        let id = self.id.clone();
        let stream = self.stream.as_ref().ok_or_else(|| CaptureError::State {
            camera: id.clone(),
            what: "next_frame before start".into(),
        })?;
        let us = u64::try_from(timeout.as_micros()).unwrap_or(u64::MAX);
        let buf = stream.timeout_pop_buffer(us).ok_or(CaptureError::Timeout {
            camera: id.clone(),
            timeout,
        })?;
        let host_mono_ns = crate::capture::host_mono_now_ns();
        let status = buf.status();
        let data = buf.image_data();
        let frame_id = buf.frame_id();
        let device_ts = buf.timestamp() as i64;
        // aravis' system timestamp is the host wall clock at buffer completion.
        let realtime_ns = buf.system_timestamp() as i64;
        let (w, h) = (
            buf.image_width().max(0) as u32,
            buf.image_height().max(0) as u32,
        );
        stream.push_buffer(buf);
        let mut flags = FrameFlags::TS_MID_EXPOSURE;
        match status {
            BufferStatus::Success => {}
            BufferStatus::MissingPackets | BufferStatus::Timeout | BufferStatus::SizeMismatch => {
                flags |= FrameFlags::INCOMPLETE
            }
            _ => flags |= FrameFlags::ERROR,
        }
        let step = self.seq.observe(frame_id, flags.is_bad());
        if self.first_after_start || step.restarted {
            flags |= FrameFlags::RESTARTED;
            self.first_after_start = false;
        }
        let s = &self.settings;
        let exposure_ns = (s.exposure_us * 1000.0).round() as i64;
        Ok(Frame {
            camera_id: id,
            sequence: step.sequence,
            trigger_seq: None,
            device_ns: mid_exposure_ns(device_ts, self.ts_source, exposure_ns, self.readout_ns),
            host_mono_ns,
            realtime_ns,
            exposure_us: s.exposure_us,
            gain_db: s.gain_db,
            flags,
            pixel_format: s.pixel_format,
            width: if w > 0 { w } else { s.width },
            height: if h > 0 { h } else { s.height },
            payload: Payload::Bytes(data),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(device: DeviceMatch, trigger: CameraTrigger) -> CameraSpec {
        CameraSpec {
            id: "gv0".into(),
            index: 0,
            line: 1,
            backend: parallax_core::rig::Backend::Genicam,
            device,
            settings: CameraSettings {
                width: 64,
                height: 48,
                pixel_format: PixelFormat::Grey8,
                fps: 20.0,
                exposure_us: 2000.0,
                gain_db: 0.0,
                trigger,
                trigger_line: None,
            },
            lens: None,
            cam_from_rig: None,
            tolerance: None,
            depth: None,
        }
    }

    /// aravis' in-process fake camera, software-triggered: frames arrive one per trigger,
    /// with increasing frame ids and no drops.
    #[test]
    fn fake_camera_software_trigger() {
        let mut b = GenicamBackend::with_fake_camera();
        let devs = b.enumerate();
        let fake = devs
            .iter()
            .find(|d| d.path.contains("Fake"))
            .unwrap_or_else(|| panic!("no aravis fake camera in {devs:?}"));
        let mut c = b
            .open_camera(&spec(
                DeviceMatch::ById(fake.path.clone()),
                CameraTrigger::Rig,
            ))
            .unwrap();
        c.start().unwrap();
        let mut frames = Vec::new();
        for _ in 0..5 {
            c.software_trigger().unwrap();
            frames.push(c.next_frame(Duration::from_secs(2)).unwrap());
        }
        c.stop().unwrap();
        assert!(frames[0].flags.contains(FrameFlags::RESTARTED));
        for f in &frames {
            assert!(!f.flags.is_bad(), "flags {:?}", f.flags);
            assert_eq!((f.width, f.height), (64, 48));
            assert_eq!(f.payload.byte_len(), 64 * 48);
        }
        for w in frames.windows(2) {
            assert_eq!(w[1].sequence, w[0].sequence + 1, "one frame per trigger");
        }
        assert_eq!(c.stats().1, 0, "no drops");
    }
}
