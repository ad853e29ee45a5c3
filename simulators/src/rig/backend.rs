//! `SimBackend`, its camera handles and its trigger: thin views onto the shared [`World`].

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use parallax_core::capture::{
    Camera, CaptureBackend, CaptureError, DeviceInfo, TriggerId, TriggerSource,
};
use parallax_core::frame::Frame;
use parallax_core::rig::{CameraSettings, CameraSpec, Rig};
use parallax_core::time::NS_PER_SEC;
use thiserror::Error;

use super::source::{FrameSource, TestPattern};
use super::world::{check_format, World};

/// Backend name, as in `backend = "sim"`.
const BACKEND_NAME: &str = "sim";
/// Clock step of `SimTrigger::fire` on a free-run rig (no `rate_hz`): one 30 fps frame, so a
/// loop of `fire` + `next_frame` still makes progress.
const FREE_RUN_TICK_NS: i64 = NS_PER_SEC / 30;
/// Model name the simulated devices report.
const DEVICE_NAME: &str = "Parallax simulated camera";

/// Errors building a simulated rig.
#[derive(Debug, Error)]
pub enum SimError {
    #[error("rig `{rig}`: no [sim] section, so there is no simulated truth to run")]
    NoSimSection { rig: String },
    #[error("rig `{rig}`: no camera has backend = \"sim\"")]
    NoSimCameras { rig: String },
}

type Shared = Arc<Mutex<World>>;

fn lock(world: &Shared) -> MutexGuard<'_, World> {
    // A panic while holding the lock leaves the world consistent enough for a simulator.
    world.lock().unwrap_or_else(|p| p.into_inner())
}

/// The simulated capture backend. Cheap to clone: clones share one virtual world.
#[derive(Clone)]
pub struct SimBackend {
    world: Shared,
}

impl SimBackend {
    /// A backend for the rig's `backend = "sim"` cameras, drawing [`TestPattern`] frames.
    pub fn from_rig(rig: &Rig) -> Result<SimBackend, SimError> {
        SimBackend::with_source(rig, Box::new(TestPattern))
    }

    /// A backend whose frames come from `source` (a scene or target renderer).
    pub fn with_source(rig: &Rig, source: Box<dyn FrameSource>) -> Result<SimBackend, SimError> {
        let world = World::new(rig, source).ok_or_else(|| SimError::NoSimSection {
            rig: rig.id.clone(),
        })?;
        if world.cams.is_empty() {
            return Err(SimError::NoSimCameras {
                rig: rig.id.clone(),
            });
        }
        Ok(SimBackend {
            world: Arc::new(Mutex::new(world)),
        })
    }

    /// The rig trigger (software trigger box firing every triggered sim camera).
    pub fn trigger(&self) -> SimTrigger {
        SimTrigger {
            world: self.world.clone(),
        }
    }

    /// Virtual time now (true time = host monotonic), ns.
    pub fn now_ns(&self) -> i64 {
        lock(&self.world).now_ns
    }

    /// Moves virtual time to `t_ns` if that is later (a rig following real time: see
    /// [`SimTrigger::fire_pulse`]).
    pub fn advance_to(&self, t_ns: i64) {
        lock(&self.world).advance_to(t_ns);
    }

    /// Lets `dt_ns` of virtual time pass (free-run cameras expose meanwhile).
    pub fn advance_ns(&self, dt_ns: i64) {
        let mut w = lock(&self.world);
        let t = w.now_ns.saturating_add(dt_ns.max(0));
        w.advance_to(t);
    }
}

impl CaptureBackend for SimBackend {
    fn name(&self) -> &str {
        BACKEND_NAME
    }

    fn enumerate(&mut self) -> Vec<DeviceInfo> {
        let w = lock(&self.world);
        let mut out: Vec<DeviceInfo> = w
            .cams
            .iter()
            .filter(|c| c.plugged)
            .map(|c| DeviceInfo {
                backend: BACKEND_NAME.to_string(),
                index: c.enum_index,
                path: format!("sim:{}", c.enum_index),
                name: DEVICE_NAME.to_string(),
                serial: c.info_serial.clone(),
                by_id: c.info_by_id.clone(),
                ip: c.info_ip.clone(),
            })
            .collect();
        out.sort_by_key(|d| d.index);
        out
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
        let mut w = lock(&self.world);
        let ci = w
            .cams
            .iter()
            .position(|c| c.plugged && c.enum_index == info.index)
            .ok_or_else(|| CaptureError::NotFound {
                camera: spec.id.clone(),
                matcher: spec.device.clone(),
            })?;
        if w.cams[ci].open {
            return Err(CaptureError::State {
                camera: spec.id.clone(),
                what: "device is already open (busy)".into(),
            });
        }
        validate_settings(&w, &spec.id, &spec.settings)?;
        let cam = &mut w.cams[ci];
        cam.open = true;
        cam.streaming = false;
        cam.settings = spec.settings.clone();
        let epoch = cam.epoch;
        drop(w);
        Ok(Box::new(SimCameraHandle {
            world: self.world.clone(),
            cam: ci,
            epoch,
            id: spec.id.clone(),
            info,
        }))
    }
}

fn validate_settings(w: &World, id: &str, s: &CameraSettings) -> Result<(), CaptureError> {
    let unsupported = |what: String| CaptureError::Unsupported {
        camera: id.to_string(),
        what,
    };
    if !check_format(w.source.as_ref(), s.pixel_format) {
        return Err(unsupported(format!(
            "pixel format {:?} (the frame source cannot draw it)",
            s.pixel_format
        )));
    }
    if s.width == 0 || s.height == 0 || !(s.fps.is_finite() && s.fps > 0.0) {
        return Err(unsupported(format!(
            "{}x{} at {} fps",
            s.width, s.height, s.fps
        )));
    }
    if !(s.exposure_us > 0.0 && s.exposure_us <= 1e6 / s.fps) {
        return Err(unsupported(format!(
            "exposure {} µs at {} fps",
            s.exposure_us, s.fps
        )));
    }
    Ok(())
}

/// An open simulated camera. Dead (always `Disconnected`) once its device was unplugged, even
/// after the device comes back: re-enumerate and open again, as with real hardware.
pub struct SimCameraHandle {
    world: Shared,
    cam: usize,
    epoch: u64,
    id: String,
    info: DeviceInfo,
}

impl SimCameraHandle {
    fn alive(&self, w: &World) -> Result<(), CaptureError> {
        let c = &w.cams[self.cam];
        if c.epoch != self.epoch || !c.plugged {
            return Err(CaptureError::Disconnected {
                camera: self.id.clone(),
            });
        }
        Ok(())
    }
}

impl Drop for SimCameraHandle {
    fn drop(&mut self) {
        let mut w = lock(&self.world);
        let c = &mut w.cams[self.cam];
        if c.epoch == self.epoch {
            c.open = false;
            c.streaming = false;
            c.queue.clear();
        }
    }
}

impl Camera for SimCameraHandle {
    fn id(&self) -> &str {
        &self.id
    }

    fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CaptureError> {
        let mut w = lock(&self.world);
        self.alive(&w)?;
        if w.cams[self.cam].streaming {
            return Err(CaptureError::State {
                camera: self.id.clone(),
                what: "configure while streaming; stop first".into(),
            });
        }
        validate_settings(&w, &self.id, settings)?;
        w.cams[self.cam].settings = settings.clone();
        Ok(())
    }

    fn start(&mut self) -> Result<(), CaptureError> {
        let mut w = lock(&self.world);
        self.alive(&w)?;
        let c = &mut w.cams[self.cam];
        if !c.streaming {
            c.streaming = true;
            c.device_seq = 0;
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CaptureError> {
        let mut w = lock(&self.world);
        self.alive(&w)?;
        let c = &mut w.cams[self.cam];
        c.streaming = false;
        c.queue.clear();
        Ok(())
    }

    /// Virtual waiting: a queued frame that arrives within `timeout` is returned with the
    /// clock moved to its arrival; a free-running camera lets time pass until its next frame
    /// or the deadline. A triggered camera with nothing queued returns `Timeout` at once
    /// without moving the clock — in a single-threaded simulation no trigger can come while
    /// the caller waits.
    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CaptureError> {
        let mut w = lock(&self.world);
        self.alive(&w)?;
        if !w.cams[self.cam].streaming {
            return Err(CaptureError::State {
                camera: self.id.clone(),
                what: "next_frame before start".into(),
            });
        }
        let timeout_ns = i64::try_from(timeout.as_nanos()).unwrap_or(i64::MAX);
        let deadline = w.now_ns.saturating_add(timeout_ns);
        let free_running = w.cams[self.cam].free_running(w.trigger_kind);
        loop {
            if let Some(arrival) = w.cams[self.cam].queue.front().map(|f| f.host_mono_ns) {
                if arrival <= deadline {
                    let t = arrival.max(w.now_ns);
                    w.advance_to(t);
                    self.alive(&w)?;
                    if let Some(f) = w.cams[self.cam].queue.pop_front() {
                        return Ok(f);
                    }
                    continue;
                }
                w.advance_to(deadline);
                break;
            }
            if !free_running {
                break;
            }
            let slot = w.cams[self.cam].free_next_slot;
            let next_start = w.cams[self.cam].free_slot_start_ns(slot);
            if next_start > deadline {
                w.advance_to(deadline);
                break;
            }
            let t = next_start.max(w.now_ns);
            w.advance_to(t);
            self.alive(&w)?;
        }
        self.alive(&w)?;
        Err(CaptureError::Timeout {
            camera: self.id.clone(),
            timeout,
        })
    }
}

/// The simulated rig trigger. Each `fire` triggers every streaming, triggered sim camera at
/// the current virtual time and then advances the clock one trigger period (`1 / rate_hz`),
/// standing for the host loop that fires at that rate.
pub struct SimTrigger {
    world: Shared,
}

impl SimTrigger {
    /// Trigger period, ns (0 for a free-run rig).
    pub fn period_ns(&self) -> i64 {
        lock(&self.world).trigger_period_ns
    }
}

impl SimTrigger {
    /// A pulse of a trigger box outside the simulator reaching every streaming, triggered sim
    /// camera: sequence `seq` (the box's), edge at virtual time `t_ns` (in the past when the
    /// pulse is reported after its edge, as a box's are). The clock does not move: a rig that
    /// follows a box keeps its virtual clock on real time ([`SimBackend::advance_to`]).
    pub fn fire_pulse(&self, seq: u64, t_ns: i64) -> Result<TriggerId, CaptureError> {
        let mut w = lock(&self.world);
        if !w.armed {
            return Err(CaptureError::State {
                camera: "trigger".into(),
                what: "pulse before arm".into(),
            });
        }
        w.fire_at(seq, t_ns);
        Ok(TriggerId {
            seq,
            host_mono_ns: t_ns,
        })
    }
}

impl TriggerSource for SimTrigger {
    fn arm(&mut self) -> Result<(), CaptureError> {
        let mut w = lock(&self.world);
        w.armed = true;
        w.trigger_seq = 0;
        Ok(())
    }

    fn fire(&mut self) -> Result<TriggerId, CaptureError> {
        let mut w = lock(&self.world);
        if !w.armed {
            return Err(CaptureError::State {
                camera: "trigger".into(),
                what: "fire before arm".into(),
            });
        }
        let host_mono_ns = w.now_ns;
        let seq = w.fire();
        let period = if w.trigger_period_ns > 0 {
            w.trigger_period_ns
        } else {
            FREE_RUN_TICK_NS
        };
        let t = w.now_ns.saturating_add(period);
        w.advance_to(t);
        Ok(TriggerId { seq, host_mono_ns })
    }
}
