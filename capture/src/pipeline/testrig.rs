//! A scripted rig for the pipeline's thread tests: cameras on a virtual clock that expose one
//! frame each per trigger, a trigger that can be slowed down, and unplug/replug on command.
//! Frames are tiny GREY8 images, so a test is about threads and queues, not pixels.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicI64, AtomicU32, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use parallax_core::capture::{
    Camera, CaptureBackend, CaptureError, DeviceInfo, TriggerId, TriggerSource,
};
use parallax_core::capture::{CameraSettings, CameraSpec};
use parallax_core::{Frame, FrameFlags, Payload, PixelFormat, Rig};

use crate::devices::{CaptureRig, RigClock};

/// Test frames are this small: 16 × 8 GREY8.
pub const WIDTH: u32 = 16;
pub const HEIGHT: u32 = 8;
/// Trigger rate of the test rigs, Hz (virtual time).
pub const RATE_HZ: f64 = 100.0;
/// No test waits longer than this for a condition (real time).
pub const WAIT_LIMIT: Duration = Duration::from_secs(30);

/// A rig file of `n` cameras `c0…`, software trigger at [`RATE_HZ`], `storage` table body.
pub fn rig(n: usize, storage: &str) -> Rig {
    let mut t = format!(
        "[rig]\nid = \"t\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\n\
         rate_hz = {RATE_HZ}\n\n"
    );
    for i in 0..n {
        t += &format!(
            "[[camera]]\nid = \"c{i}\"\nbackend = \"sim\"\nserial = \"SN{i}\"\n\
             resolution = [{WIDTH}, {HEIGHT}]\npixel_format = \"GREY8\"\nfps = {RATE_HZ}\n\
             exposure_us = 1000.0\n\n"
        );
    }
    if !storage.is_empty() {
        t += &format!("[storage]\n{storage}\n");
    }
    Rig::parse(&t, "test-rig.toml").unwrap_or_else(|e| panic!("{e}"))
}

#[derive(Default)]
struct Cam {
    plugged: bool,
    /// Bumped by every unplug: handles opened before it are dead.
    generation: u64,
    /// Whether a handle of the current generation is streaming.
    streaming: bool,
    queue: VecDeque<Frame>,
    next_seq: u64,
    /// The next frame is the first after a reopen.
    restarted: bool,
    opens: u64,
}

struct State {
    ids: Vec<String>,
    cams: Vec<Cam>,
    period_ns: i64,
    fired: u64,
    /// Real time each `fire` takes (a slow trigger device).
    fire_delay: Duration,
}

/// The rig's shared state: what the test scripts and the fake devices read.
#[derive(Clone)]
pub struct TestRig {
    state: Arc<Mutex<State>>,
    clock_ns: Arc<AtomicI64>,
}

fn lock(m: &Mutex<State>) -> MutexGuard<'_, State> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl TestRig {
    /// Every camera of `rig` plugged in; the clock at 0.
    pub fn new(rig: &Rig) -> TestRig {
        let cams = rig
            .cameras
            .iter()
            .map(|_| Cam {
                plugged: true,
                ..Default::default()
            })
            .collect();
        TestRig {
            state: Arc::new(Mutex::new(State {
                ids: rig.cameras.iter().map(|c| c.id.clone()).collect(),
                cams,
                period_ns: (1e9 / RATE_HZ).round() as i64,
                fired: 0,
                fire_delay: Duration::ZERO,
            })),
            clock_ns: Arc::new(AtomicI64::new(0)),
        }
    }

    /// The devices as the pipeline takes them (software trigger, virtual clock).
    pub fn capture(&self) -> CaptureRig {
        let (now, adv) = (self.clock_ns.clone(), self.clock_ns.clone());
        let period = lock(&self.state).period_ns;
        CaptureRig {
            backend: Box::new(Backend(self.clone())),
            trigger: Some(Box::new(Trigger(self.clone()))),
            trigger_period_ns: Some(period),
            clock: RigClock::Virtual {
                now: Arc::new(move || now.load(Ordering::SeqCst)),
                advance: Arc::new(move |dt| {
                    adv.fetch_add(dt, Ordering::SeqCst);
                }),
            },
        }
    }

    /// Unplugs camera `c`: its handle reports `Disconnected`, opening it fails until
    /// [`Self::replug`].
    pub fn unplug(&self, c: usize) {
        let mut st = lock(&self.state);
        let cam = &mut st.cams[c];
        cam.plugged = false;
        cam.streaming = false;
        cam.generation += 1;
        cam.queue.clear();
    }

    /// Plugs camera `c` back in; its sequence restarts at 0 when it is opened again.
    pub fn replug(&self, c: usize) {
        lock(&self.state).cams[c].plugged = true;
    }

    /// How often camera `c` was opened.
    pub fn opens(&self, c: usize) -> u64 {
        lock(&self.state).cams[c].opens
    }

    /// Triggers fired so far.
    pub fn fired(&self) -> u64 {
        lock(&self.state).fired
    }

    /// Makes every `fire` take `d` of real time.
    pub fn set_fire_delay(&self, d: Duration) {
        lock(&self.state).fire_delay = d;
    }
}

struct Backend(TestRig);

impl CaptureBackend for Backend {
    fn name(&self) -> &str {
        "test"
    }

    fn enumerate(&mut self) -> Vec<DeviceInfo> {
        let st = lock(&self.0.state);
        (0..st.ids.len())
            .filter(|&c| st.cams[c].plugged)
            .map(|c| info(c, st.cams[c].opens))
            .collect()
    }

    fn open(&mut self, spec: &CameraSpec) -> Result<Box<dyn Camera>, CaptureError> {
        let mut st = lock(&self.0.state);
        let c = st.ids.iter().position(|id| *id == spec.id);
        let Some(c) = c.filter(|&c| st.cams[c].plugged) else {
            return Err(CaptureError::NotFound {
                camera: spec.id.clone(),
                matcher: spec.device.clone(),
            });
        };
        let cam = &mut st.cams[c];
        cam.opens += 1;
        cam.restarted = cam.opens > 1;
        cam.next_seq = 0;
        Ok(Box::new(TestCamera {
            rig: self.0.clone(),
            c,
            id: spec.id.clone(),
            generation: cam.generation,
            info: info(c, cam.opens),
        }))
    }
}

fn info(c: usize, opens: u64) -> DeviceInfo {
    DeviceInfo {
        backend: "test".into(),
        index: c as u32,
        // A replugged device comes back at another address, as USB devices do.
        path: format!("test:{c}.{opens}"),
        name: "test camera".into(),
        serial: Some(format!("SN{c}")),
        by_id: None,
        ip: None,
    }
}

struct TestCamera {
    rig: TestRig,
    c: usize,
    id: String,
    generation: u64,
    info: DeviceInfo,
}

impl TestCamera {
    fn alive<'a>(&self, st: &'a mut State) -> Result<&'a mut Cam, CaptureError> {
        let cam = &mut st.cams[self.c];
        if !cam.plugged || cam.generation != self.generation {
            return Err(CaptureError::Disconnected {
                camera: self.id.clone(),
            });
        }
        Ok(cam)
    }
}

impl Camera for TestCamera {
    fn id(&self) -> &str {
        &self.id
    }

    fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn configure(&mut self, _settings: &CameraSettings) -> Result<(), CaptureError> {
        Ok(())
    }

    fn start(&mut self) -> Result<(), CaptureError> {
        let mut st = lock(&self.rig.state);
        self.alive(&mut st)?.streaming = true;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CaptureError> {
        let mut st = lock(&self.rig.state);
        self.alive(&mut st)?.streaming = false;
        Ok(())
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CaptureError> {
        let mut st = lock(&self.rig.state);
        match self.alive(&mut st)?.queue.pop_front() {
            Some(f) => Ok(f),
            None => Err(CaptureError::Timeout {
                camera: self.id.clone(),
                timeout,
            }),
        }
    }
}

struct Trigger(TestRig);

impl TriggerSource for Trigger {
    fn arm(&mut self) -> Result<(), CaptureError> {
        lock(&self.0.state).fired = 0;
        Ok(())
    }

    fn fire(&mut self) -> Result<TriggerId, CaptureError> {
        let delay = lock(&self.0.state).fire_delay;
        if !delay.is_zero() {
            std::thread::sleep(delay);
        }
        let mut st = lock(&self.0.state);
        let t_ns = self.0.clock_ns.fetch_add(st.period_ns, Ordering::SeqCst) + st.period_ns;
        let seq = st.fired;
        st.fired += 1;
        for (c, id) in st.ids.clone().into_iter().enumerate() {
            let cam = &mut st.cams[c];
            if !(cam.plugged && cam.streaming) {
                continue;
            }
            let mut flags = FrameFlags::NONE;
            if std::mem::take(&mut cam.restarted) {
                flags |= FrameFlags::RESTARTED;
            }
            cam.queue.push_back(Frame {
                camera_id: id,
                sequence: cam.next_seq,
                trigger_seq: Some(seq),
                device_ns: t_ns,
                host_mono_ns: t_ns,
                realtime_ns: t_ns,
                exposure_us: 1000.0,
                gain_db: 0.0,
                flags,
                pixel_format: PixelFormat::Grey8,
                width: WIDTH,
                height: HEIGHT,
                payload: Payload::Bytes(vec![(seq % 251) as u8; (WIDTH * HEIGHT) as usize]),
            });
            cam.next_seq += 1;
        }
        Ok(TriggerId {
            seq,
            host_mono_ns: t_ns,
        })
    }
}

/// Polls `cond` until it holds, panicking with `what` after [`WAIT_LIMIT`].
pub fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < WAIT_LIMIT, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// A fresh directory under the system temp dir, removed on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(label: &str) -> TempDir {
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::SeqCst);
        let p = std::env::temp_dir().join(format!(
            "parallax-capture-{label}-{}-{n}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        TempDir(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
