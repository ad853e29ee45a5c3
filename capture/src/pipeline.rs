//! The live capture pipeline: one thread per camera, a trigger thread, a grouping thread and,
//! while recording, a writer thread, joined by bounded crossbeam queues.
//!
//! ```text
//! trigger ──TriggerId──┐
//! camera 0 ──Frame──┐  ▼
//! camera 1 ──Frame──┼─► grouping ──Frameset──► writer (sessions/<id>/)
//! camera N ──Frame──┘      └── previews, coverage, stats, events (crate::sink)
//! ```
//!
//! Backpressure policy: every queue is bounded and every send is `try_send`. A full queue drops
//! the item and counts it (`frames_dropped_total{reason="queue_full"}` between capture and
//! grouping, `reason="writer_queue_full"` between grouping and the writer). Nothing upstream
//! ever waits for the disk, so a slow disk can cost frames on disk but never delays a trigger
//! or a camera dequeue, and memory is bounded by the queue capacities.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{bounded, select, Receiver, Sender, TrySendError};
use parallax_core::capture::{Camera, CaptureBackend, CaptureError, TriggerSource};
use parallax_core::rig::TriggerKind;
use parallax_core::time::{host_mono_now_ns, realtime_now_ns};
use parallax_core::{Frame, FrameFlags, ImageU8, Payload, PixelFormat, Rig};
use serde::Serialize;

use crate::clock::ClockEstimate;
use crate::devices::{CaptureRig, RigClock};
use crate::error::PipelineError;
use crate::grouper::{FrameTiming, Frameset, GroupEvent, Grouper, GrouperConfig};
use crate::record::{
    atomic::free_bytes, Event, EventRecord, Manifest, RecordError, SessionKind, SessionOptions,
    SessionState, SessionWriter,
};
use crate::sink::{EventSink, EventSubscription, LiveEvent, Notice, SUBSCRIBER_QUEUE};
use crate::skew::SkewHistogram;

#[cfg(test)]
mod testrig;
#[cfg(test)]
mod tests;

/// Capture -> grouping queue, in frames per camera: a quarter second at 30 fps absorbs a
/// grouping-thread hiccup without holding much memory (16 x 2 MB x 8 = 256 MB at 1080p).
pub const FRAME_QUEUE_PER_CAMERA: usize = 8;
/// Grouping -> writer queue, in framesets: about a second at 30 fps of disk stall absorbed.
pub const WRITER_QUEUE_FRAMESETS: usize = 32;
/// Events waiting for the writer. Events are small; 4096 covers a burst of drop events from
/// every camera without touching memory bounds.
const EVENT_QUEUE: usize = 4096;
/// Open framesets in the grouper (see `GrouperConfig::max_pending`): half a second at 30 fps.
pub const GROUPER_MAX_PENDING: usize = 16;
/// A camera thread with nothing to read on a virtual clock sleeps this long (real time).
const IDLE_POLL: Duration = Duration::from_millis(1);
/// Real cameras block in `next_frame` at most this long, so shutdown is noticed promptly.
const FRAME_TIMEOUT: Duration = Duration::from_millis(200);
/// How often a disconnected camera is looked for again (real time).
const RECONNECT_INTERVAL: Duration = Duration::from_millis(20);
/// Pause after an unexpected camera error before retrying.
const ERROR_BACKOFF: Duration = Duration::from_millis(50);
/// The grouping thread wakes at least this often to close timed-out framesets.
const GROUPER_TICK: Duration = Duration::from_millis(10);
/// Free-run virtual clocks are advanced in steps of this much real time.
const PACER_TICK: Duration = Duration::from_millis(2);
/// Previews (and calibration coverage) are refreshed at most this often per camera: a
/// low-rate thumbnail, not a video stream.
pub const PREVIEW_INTERVAL: Duration = Duration::from_millis(250);
/// Preview thumbnails are downscaled by an integer factor to at most this width.
pub const PREVIEW_MAX_WIDTH: u32 = 320;
/// Trigger-to-complete latencies kept for percentiles (most recent).
const LATENCY_WINDOW: usize = 4096;
/// Triggers more than this many periods behind schedule are skipped, not fired in a burst.
const MAX_TRIGGER_BACKLOG: u32 = 4;
/// Calibration coverage grid, cells across x down.
pub const COVERAGE_GRID: (u32, u32) = (8, 6);
/// A recording's stop waits at most this long (real time) for the triggers requested before
/// it to be fired. Hardware fires in microseconds; the simulator renders every camera's
/// frame inside its fire, which at 2048 px on a loaded machine takes up to a minute.
const STOP_TRIGGER_WAIT: Duration = Duration::from_secs(180);
/// ... and then at most this long for the last fired trigger's frameset to close; after it,
/// the open sets of triggers fired before the stop are closed with what arrived
/// (incomplete), so no frame of this session's triggers lands in the next one.
const STOP_FRAME_WAIT: Duration = Duration::from_secs(1);
/// Poll period of those waits.
const STOP_POLL: Duration = Duration::from_millis(5);

/// Settings of a pipeline.
#[derive(Clone, Debug)]
pub struct PipelineConfig {
    /// Where sessions go.
    pub storage_root: PathBuf,
    /// Virtual clocks run this many times faster than real time (tests, benchmarks).
    pub speed: f64,
    /// Fire the rig trigger at its rate; `false` = only on [`Pipeline::trigger`].
    pub continuous_trigger: bool,
    /// With `continuous_trigger`: the trigger's `fire` waits for the source's own next pulse
    /// (a box elsewhere, [`crate::trigger::PulseFollower`]), so the trigger thread calls it
    /// back to back instead of at the rig's rate.
    pub trigger_paced_by_source: bool,
    pub frame_queue: usize,
    pub writer_queue: usize,
    pub grouper_max_pending: usize,
    /// Where recorded framesets go (default: the session directory).
    pub sink: RecordSink,
    /// Frames the pipeline is done with (written, dropped by a full queue, or seen while not
    /// recording) go here instead of being freed; `None` frees them.
    pub recycle: Option<FrameRecycler>,
}

/// Where the writer thread puts framesets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RecordSink {
    /// Frame files, `frames.csv` and the manifest counts under the session directory.
    #[default]
    Disk,
    /// Framesets are taken off the writer queue and discarded (the session directory holds
    /// only its manifest, rig copy and events): the capture path measured without storage.
    Null,
}

/// Takes back the frames the pipeline has finished with, as a capture backend re-queues its
/// buffers (V4L2 `QBUF`): a source that hands out pooled buffers costs no allocation or copy.
#[derive(Clone)]
pub struct FrameRecycler(pub Arc<dyn Fn(Frame) + Send + Sync>);

impl std::fmt::Debug for FrameRecycler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("FrameRecycler")
    }
}

/// Memory each of the three buffers (capture queue, open framesets, writer queue) may hold
/// at most, bytes: 256 MB each keeps a 16-camera 1080p rig under ~1 GB of frame buffers.
pub const QUEUE_BUDGET_BYTES: usize = 256 << 20;
/// Never fewer than this many framesets per buffer, whatever the budget says.
const MIN_QUEUE_FRAMESETS: usize = 2;

impl PipelineConfig {
    /// Defaults for `rig`, storing under `storage_root`. Queue lengths are the constants above,
    /// cut down so each buffer stays within [`QUEUE_BUDGET_BYTES`].
    pub fn new(rig: &Rig, storage_root: PathBuf) -> Self {
        let n = rig.cameras.len().max(1);
        let frameset_bytes: usize = rig
            .cameras
            .iter()
            .map(|c| {
                let bpp = c.settings.pixel_format.bytes_per_pixel().unwrap_or(1);
                c.settings.width as usize * c.settings.height as usize * bpp
            })
            .sum::<usize>()
            .max(1);
        let fit = |want: usize| {
            want.min(QUEUE_BUDGET_BYTES / frameset_bytes)
                .max(MIN_QUEUE_FRAMESETS)
        };
        PipelineConfig {
            storage_root,
            speed: 1.0,
            continuous_trigger: true,
            trigger_paced_by_source: false,
            frame_queue: fit(FRAME_QUEUE_PER_CAMERA) * n,
            writer_queue: fit(WRITER_QUEUE_FRAMESETS),
            grouper_max_pending: fit(GROUPER_MAX_PENDING),
            sink: RecordSink::Disk,
            recycle: None,
        }
    }
}

/// Finds calibration-target features in an image, for coverage guidance. The built-in
/// pipeline has no detector; the calibration crate's detectors plug in here.
pub trait FeatureDetector: Send {
    /// Feature positions in pixels (any number, possibly none).
    fn detect(&mut self, camera: usize, image: &ImageU8) -> Vec<[f64; 2]>;
}

/// Sees every frameset the grouping thread emits, with the recording in progress (session id
/// and kind), for work beside the pipeline: live calibration guidance, drift checks. Called on
/// the grouping thread, so an implementation only looks and hands off (clone into a bounded
/// queue with `try_send`), never blocks.
pub trait FramesetTap: Send {
    fn offer(&mut self, recording: Option<(&str, SessionKind)>, set: &Frameset<Frame>);
}

/// Emits events into the pipeline's stream (websocket and the recording's `events.jsonl`) from
/// outside its threads.
#[derive(Clone)]
pub struct EventEmitter(Arc<Shared>);

impl EventEmitter {
    pub fn emit(&self, event: Event) {
        self.0.emit(event);
    }
}

/// Per-camera state for `/status` and `/cameras`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CameraStatus {
    pub id: String,
    pub connected: bool,
    pub serial: Option<String>,
    pub path: Option<String>,
    pub frames: u64,
    pub last_seq: Option<u64>,
    pub last_host_mono_ns: Option<i64>,
    pub reconnects: u64,
    pub corrupt: u64,
    pub clock: Option<ClockEstimate>,
}

/// One camera's calibration coverage: which cells of the image have held target features.
#[derive(Clone, Debug, Serialize)]
pub struct CameraCoverage {
    pub camera: String,
    /// Grid size (columns, rows).
    pub grid: (u32, u32),
    /// Row-major, `true` = a feature was seen in the cell.
    pub covered: Vec<bool>,
    pub fraction: f64,
    pub images: u64,
}

/// A low-rate thumbnail.
#[derive(Clone, Debug)]
pub enum PreviewImage {
    /// Downscaled GREY8 (1 channel) or RGB8 (3 channels).
    Pixels(ImageU8),
    /// An MJPEG frame as received.
    Jpeg(Vec<u8>),
}

/// The latest thumbnail of a camera.
#[derive(Clone, Debug)]
pub struct Preview {
    pub seq: u64,
    pub host_mono_ns: i64,
    pub image: PreviewImage,
}

/// The recording in progress.
#[derive(Clone, Debug, Serialize)]
pub struct RecordingStatus {
    pub session_id: String,
    pub dir: String,
    pub kind: SessionKind,
    pub framesets_queued: u64,
    pub framesets_written: u64,
    pub frames_written: u64,
    pub bytes_written: u64,
}

/// How the last recording ended.
#[derive(Clone, Debug, Serialize)]
pub struct RecordingSummary {
    pub session_id: String,
    pub dir: String,
    pub state: SessionState,
    pub stop_reason: Option<String>,
    pub framesets_written: u64,
    pub framesets_complete: u64,
    pub frames_written: u64,
}

impl RecordingSummary {
    fn from_manifest(m: &Manifest, dir: &Path) -> Self {
        RecordingSummary {
            session_id: m.session_id.clone(),
            dir: dir.display().to_string(),
            state: m.state,
            stop_reason: m.stop_reason.clone(),
            framesets_written: m.counts.framesets_written,
            framesets_complete: m.counts.framesets_complete,
            frames_written: m.counts.frames_written,
        }
    }
}

/// Snapshot for `/status`.
#[derive(Clone, Debug, Serialize)]
pub struct PipelineStatus {
    pub rig_id: String,
    pub uptime_s: f64,
    pub clock_ns: i64,
    pub virtual_clock: bool,
    pub cameras: Vec<CameraStatus>,
    pub cameras_connected: usize,
    pub frames_total: u64,
    /// Manual triggers requested and not fired yet (the simulator renders inside a fire).
    pub triggers_queued: u64,
    pub frames_dropped: BTreeMap<String, u64>,
    pub framesets_complete: u64,
    pub framesets_incomplete: u64,
    pub skew_p50_ns: Option<i64>,
    pub skew_p99_ns: Option<i64>,
    pub skew_max_ns: i64,
    pub latency_p50_ns: Option<i64>,
    pub latency_p99_ns: Option<i64>,
    pub frame_queue_depth: usize,
    pub frame_queue_capacity: usize,
    pub writer_queue_depth: usize,
    pub writer_queue_capacity: usize,
    pub storage_root: String,
    pub free_disk_bytes: Option<u64>,
    pub recording: Option<RecordingStatus>,
    pub last_recording: Option<RecordingSummary>,
    pub calibration_coverage: Option<Vec<CameraCoverage>>,
}

enum WriterMsg {
    Set(Box<Frameset<Frame>>),
    Event(Event),
    /// Drop counters at the moment the recording stopped (the last message).
    FinalDrops(BTreeMap<String, u64>),
}

struct ActiveRecording {
    tx: Sender<WriterMsg>,
    /// Events go on their own queue so a writer behind on framesets still logs every event.
    events_tx: Sender<Event>,
    status: Arc<Mutex<RecordingStatus>>,
    handle: JoinHandle<Result<Manifest, RecordError>>,
    dir: PathBuf,
}

struct TriggerMsg {
    seq: u64,
    clock_ns: i64,
    real_ns: i64,
}

#[derive(Default)]
struct GroupStats {
    complete: u64,
    incomplete: u64,
    skew: SkewHistogram,
    latencies_ns: VecDeque<i64>,
}

struct Coverage {
    counts: Vec<Vec<u64>>,
    images: Vec<u64>,
}

/// State shared by the pipeline's threads and its owner.
struct Shared {
    rig: Rig,
    cfg: PipelineConfig,
    clock: RigClock,
    /// The rig clock as the grouping thread last read it. `/status` and `/metrics` read this
    /// instead of the clock: a simulator's clock is behind the lock its renderer holds, and a
    /// status request must not wait on capture work.
    clock_seen_ns: AtomicI64,
    running: AtomicBool,
    started: Instant,
    frames_total: AtomicU64,
    drops: Mutex<BTreeMap<String, u64>>,
    cams: Vec<Mutex<CameraStatus>>,
    group: Mutex<GroupStats>,
    clocks: Mutex<Vec<Option<ClockEstimate>>>,
    recording: Mutex<Option<ActiveRecording>>,
    last_recording: Mutex<Option<RecordingSummary>>,
    previews: Mutex<Vec<Option<Preview>>>,
    preview_due: Mutex<Vec<Instant>>,
    coverage: Mutex<Option<Coverage>>,
    detector: Mutex<Option<Box<dyn FeatureDetector>>>,
    tap: Mutex<Option<Box<dyn FramesetTap>>>,
    events: EventSink,
    frame_queue_len: Mutex<Option<Sender<(usize, Frame)>>>,
    /// Manual triggers accepted by [`Pipeline::trigger`], and those the trigger thread has
    /// fired (or failed to fire) since: equal when none is queued.
    manual_requested: AtomicU64,
    manual_done: AtomicU64,
    /// The latest trigger fired (−1: none yet), and the highest trigger a frameset was emitted
    /// for.
    last_fired_seq: AtomicI64,
    emitted_seq: AtomicI64,
    /// The triggers of the latest emitted framesets (see [`Pipeline::emitted_triggers`]).
    emitted_log: Mutex<EmittedLog>,
}

/// Framesets kept in [`Pipeline::emitted_triggers`]' log: 40 s at 100 Hz, far more than a
/// reader polling every heartbeat falls behind.
const EMITTED_LOG_LEN: usize = 4096;

/// The trigger sequence and completeness of the latest emitted framesets.
#[derive(Default)]
struct EmittedLog {
    /// Index of the next frameset emitted with a trigger sequence.
    next: u64,
    recent: VecDeque<(u64, bool)>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicked thread leaves counters, not invariants: keep serving.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    fn count_drop(&self, reason: &str, n: u64) {
        if n > 0 {
            *lock(&self.drops).entry(reason.to_string()).or_default() += n;
        }
    }

    /// Broadcasts an event (websocket) and logs it into the recording, if any.
    fn emit(&self, event: Event) {
        self.emit_counted(None, event);
    }

    /// [`Self::emit`], counting `drop` (reason, frames) under the same recording lock, so a
    /// session's drop counters and its logged events agree.
    fn emit_counted(&self, drop: Option<(&str, u64)>, event: Event) {
        let rec = EventRecord {
            host_mono_ns: host_mono_now_ns(),
            realtime_ns: realtime_now_ns(),
            event: event.clone(),
        };
        self.events.send(LiveEvent::Logged(rec));
        let recording = lock(&self.recording);
        if let Some((reason, n)) = drop {
            self.count_drop(reason, n);
        }
        if let Some(r) = recording.as_ref() {
            if r.events_tx.try_send(event).is_err() {
                self.count_drop("event_queue_full", 1);
            }
        }
    }

    /// Hands `frame` back to the recycler, if any (otherwise it is freed here).
    fn recycle(&self, frame: Frame) {
        if let Some(r) = &self.cfg.recycle {
            (r.0)(frame);
        }
    }

    /// [`Self::recycle`] for every frame of a frameset.
    fn recycle_set(&self, set: Frameset<Frame>) {
        if self.cfg.recycle.is_some() {
            for m in set.members.into_iter().flatten() {
                self.recycle(m.item);
            }
        }
    }

    fn cam_id(&self, c: usize) -> String {
        self.rig
            .cameras
            .get(c)
            .map_or_else(|| format!("cam{c}"), |s| s.id.clone())
    }
}

/// A running capture pipeline. Dropping it stops every thread (finishing any recording).
pub struct Pipeline {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    manual_fire: Option<Sender<u32>>,
    flush: Sender<FlushRequest>,
}

/// Asks the grouping thread to close every open frameset up to a trigger and to answer when
/// done.
struct FlushRequest {
    through_seq: u64,
    done: Sender<()>,
}

impl Pipeline {
    /// Opens every camera of `rig` through `capture` and starts streaming. Cameras that cannot
    /// be opened now are looked for again continuously (`/readyz` stays false until found).
    pub fn start(
        rig: Rig,
        capture: CaptureRig,
        cfg: PipelineConfig,
    ) -> Result<Pipeline, PipelineError> {
        let n = rig.cameras.len();
        let shared = Arc::new(Shared {
            cams: rig
                .cameras
                .iter()
                .map(|c| {
                    Mutex::new(CameraStatus {
                        id: c.id.clone(),
                        ..Default::default()
                    })
                })
                .collect(),
            clocks: Mutex::new(vec![None; n]),
            previews: Mutex::new(vec![None; n]),
            preview_due: Mutex::new(vec![Instant::now(); n]),
            clock_seen_ns: AtomicI64::new(capture.clock.now_ns()),
            clock: capture.clock.clone(),
            rig,
            cfg,
            running: AtomicBool::new(true),
            started: Instant::now(),
            frames_total: AtomicU64::new(0),
            drops: Mutex::new(BTreeMap::new()),
            group: Mutex::new(GroupStats::default()),
            recording: Mutex::new(None),
            last_recording: Mutex::new(None),
            coverage: Mutex::new(None),
            detector: Mutex::new(None),
            tap: Mutex::new(None),
            events: EventSink::default(),
            frame_queue_len: Mutex::new(None),
            manual_requested: AtomicU64::new(0),
            manual_done: AtomicU64::new(0),
            last_fired_seq: AtomicI64::new(-1),
            emitted_seq: AtomicI64::new(-1),
            emitted_log: Mutex::new(EmittedLog::default()),
        });
        let (frame_tx, frame_rx) = bounded::<(usize, Frame)>(shared.cfg.frame_queue.max(1));
        let (trig_tx, trig_rx) = bounded::<TriggerMsg>(1024);
        let (flush_tx, flush_rx) = bounded::<FlushRequest>(1);
        *lock(&shared.frame_queue_len) = Some(frame_tx.clone());
        let backend = Arc::new(Mutex::new(capture.backend));

        let mut threads = Vec::new();
        for c in 0..n {
            let first = {
                let spec = &shared.rig.cameras[c];
                let mut b = lock(&backend);
                open_and_start(b.as_mut(), spec)
            };
            let cam = match first {
                Ok(cam) => {
                    let mut st = lock(&shared.cams[c]);
                    st.connected = true;
                    st.serial = cam.info().serial.clone();
                    st.path = Some(cam.info().path.clone());
                    Some(cam)
                }
                Err(e) => {
                    shared.emit(Event::Error {
                        camera: Some(shared.cam_id(c)),
                        message: e.to_string(),
                    });
                    None
                }
            };
            let (sh, b, tx) = (shared.clone(), backend.clone(), frame_tx.clone());
            threads.push(spawn(format!("cam-{c}"), move || {
                camera_loop(sh, b, c, cam, tx)
            })?);
        }
        drop(frame_tx);

        let mut manual_fire = None;
        match capture.trigger {
            Some(trigger) => {
                let (mtx, mrx) = bounded::<u32>(64);
                manual_fire = Some(mtx);
                let period = capture.trigger_period_ns;
                let sh = shared.clone();
                threads.push(spawn("trigger".into(), move || {
                    trigger_loop(sh.clone(), trigger, period, trig_tx, mrx);
                    // Whatever is still queued will never fire: a stop must not wait for it.
                    sh.manual_done.store(u64::MAX, Ordering::SeqCst);
                })?);
            }
            None => {
                drop(trig_tx);
                if let RigClock::Virtual { advance, .. } = capture.clock.clone() {
                    let sh = shared.clone();
                    threads.push(spawn("pacer".into(), move || pacer_loop(sh, advance))?);
                }
            }
        }
        let sh = shared.clone();
        threads.push(spawn("grouping".into(), move || {
            grouping_loop(sh, frame_rx, trig_rx, flush_rx)
        })?);
        Ok(Pipeline {
            shared,
            threads,
            manual_fire,
            flush: flush_tx,
        })
    }

    /// The rig being captured.
    pub fn rig(&self) -> &Rig {
        &self.shared.rig
    }

    /// Where sessions go.
    pub fn storage_root(&self) -> &Path {
        &self.shared.cfg.storage_root
    }

    /// Installs the feature detector used for calibration coverage.
    pub fn set_detector(&self, detector: Box<dyn FeatureDetector>) {
        *lock(&self.shared.detector) = Some(detector);
    }

    /// Installs the frameset tap (see [`FramesetTap`]).
    pub fn set_tap(&self, tap: Box<dyn FramesetTap>) {
        *lock(&self.shared.tap) = Some(tap);
    }

    /// An emitter of events into this pipeline's stream.
    pub fn event_emitter(&self) -> EventEmitter {
        EventEmitter(self.shared.clone())
    }

    /// A subscription to every event from now on (see [`crate::sink`]: a bounded queue of
    /// [`SUBSCRIBER_QUEUE`] events; what a slow subscriber misses is counted, never waited for).
    pub fn subscribe(&self) -> EventSubscription {
        self.shared.events.subscribe(SUBSCRIBER_QUEUE)
    }

    /// Fires `count` extra triggers (or the only ones, with `continuous_trigger = false`).
    /// Fails with [`PipelineError::NoTrigger`] on a free-running rig,
    /// [`PipelineError::TriggerBusy`] while earlier requests are still queued, and
    /// [`PipelineError::TriggerStopped`] once the trigger thread has ended (arming failed).
    pub fn trigger(&self, count: u32) -> Result<(), PipelineError> {
        match &self.manual_fire {
            Some(tx) => {
                // Counted first: the trigger thread may fire them before try_send returns.
                let sh = &self.shared;
                sh.manual_requested
                    .fetch_add(u64::from(count), Ordering::SeqCst);
                tx.try_send(count).map_err(|e| {
                    sh.manual_requested
                        .fetch_sub(u64::from(count), Ordering::SeqCst);
                    match e {
                        TrySendError::Full(_) => PipelineError::TriggerBusy,
                        TrySendError::Disconnected(_) => PipelineError::TriggerStopped {
                            rig: sh.rig.id.clone(),
                        },
                    }
                })
            }
            None => Err(PipelineError::NoTrigger {
                rig: self.shared.rig.id.clone(),
            }),
        }
    }

    /// The rig clock now (the clock of the frames' `host_mono_ns`), ns.
    pub fn rig_clock_now_ns(&self) -> i64 {
        self.shared.clock.now_ns()
    }

    /// The framesets emitted with a trigger sequence since `cursor` (0 at first; pass back the
    /// returned cursor), each as (trigger sequence, complete), oldest first. Only the latest
    /// [`EMITTED_LOG_LEN`] are kept: a reader further behind gets those, and the returned count
    /// of framesets it missed.
    pub fn emitted_triggers(&self, cursor: u64) -> (u64, Vec<(u64, bool)>, u64) {
        let log = lock(&self.shared.emitted_log);
        let first = log.next - log.recent.len() as u64;
        let from = cursor.max(first);
        let skip = (from - first) as usize;
        let out = log.recent.iter().skip(skip).copied().collect();
        (log.next, out, from - cursor.min(from))
    }

    /// Every rig camera is connected.
    pub fn ready(&self) -> bool {
        self.shared.cams.iter().all(|c| lock(c).connected)
    }

    /// Camera states.
    pub fn cameras(&self) -> Vec<CameraStatus> {
        let clocks = lock(&self.shared.clocks).clone();
        self.shared
            .cams
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let mut s = lock(c).clone();
                s.clock = clocks.get(i).copied().flatten();
                s
            })
            .collect()
    }

    /// The latest thumbnail of camera `id`.
    pub fn preview(&self, id: &str) -> Option<Preview> {
        let i = self.shared.rig.cameras.iter().position(|c| c.id == id)?;
        lock(&self.shared.previews)[i].clone()
    }

    /// Skew histogram so far.
    pub fn skew(&self) -> SkewHistogram {
        lock(&self.shared.group).skew.clone()
    }

    /// Drop counters by reason.
    pub fn drops(&self) -> BTreeMap<String, u64> {
        lock(&self.shared.drops).clone()
    }

    /// Frames received from cameras so far.
    pub fn frames_total(&self) -> u64 {
        self.shared.frames_total.load(Ordering::Relaxed)
    }

    /// Everything `/status` shows.
    pub fn status(&self) -> PipelineStatus {
        let sh = &self.shared;
        let cameras = self.cameras();
        let (complete, incomplete, skew, lat) = {
            let g = lock(&sh.group);
            let mut lat: Vec<i64> = g.latencies_ns.iter().copied().collect();
            lat.sort_unstable();
            (g.complete, g.incomplete, g.skew.clone(), lat)
        };
        let pct = |q: f64| -> Option<i64> {
            if lat.is_empty() {
                None
            } else {
                Some(lat[((lat.len() - 1) as f64 * q).round() as usize])
            }
        };
        let (frame_depth, frame_cap) = lock(&sh.frame_queue_len)
            .as_ref()
            .map_or((0, 0), |t| (t.len(), t.capacity().unwrap_or(0)));
        let (recording, writer_depth) = match lock(&sh.recording).as_ref() {
            Some(r) => (Some(lock(&r.status).clone()), r.tx.len()),
            None => (None, 0),
        };
        let coverage = lock(&sh.coverage).as_ref().map(|cov| {
            cov.counts
                .iter()
                .enumerate()
                .map(|(i, cells)| {
                    let covered: Vec<bool> = cells.iter().map(|&n| n > 0).collect();
                    let fraction =
                        covered.iter().filter(|&&b| b).count() as f64 / covered.len().max(1) as f64;
                    CameraCoverage {
                        camera: sh.cam_id(i),
                        grid: COVERAGE_GRID,
                        covered,
                        fraction,
                        images: cov.images[i],
                    }
                })
                .collect()
        });
        PipelineStatus {
            rig_id: sh.rig.id.clone(),
            uptime_s: sh.started.elapsed().as_secs_f64(),
            clock_ns: if sh.clock.is_virtual() {
                sh.clock_seen_ns.load(Ordering::Relaxed)
            } else {
                sh.clock.now_ns()
            },
            virtual_clock: sh.clock.is_virtual(),
            cameras_connected: cameras.iter().filter(|c| c.connected).count(),
            cameras,
            frames_total: sh.frames_total.load(Ordering::Relaxed),
            triggers_queued: sh
                .manual_requested
                .load(Ordering::SeqCst)
                .saturating_sub(sh.manual_done.load(Ordering::SeqCst)),
            frames_dropped: self.drops(),
            framesets_complete: complete,
            framesets_incomplete: incomplete,
            skew_p50_ns: skew.quantile_upper_ns(0.5),
            skew_p99_ns: skew.quantile_upper_ns(0.99),
            skew_max_ns: skew.max_ns,
            latency_p50_ns: pct(0.5),
            latency_p99_ns: pct(0.99),
            frame_queue_depth: frame_depth,
            frame_queue_capacity: frame_cap,
            writer_queue_depth: writer_depth,
            writer_queue_capacity: sh.cfg.writer_queue,
            storage_root: sh.cfg.storage_root.display().to_string(),
            free_disk_bytes: free_bytes(existing_ancestor(&sh.cfg.storage_root)).ok(),
            recording,
            last_recording: lock(&sh.last_recording).clone(),
            calibration_coverage: coverage,
        }
    }

    /// Starts recording a session under the storage root. Fails with
    /// [`PipelineError::AlreadyRecording`], or the session writer's refusal
    /// ([`PipelineError::Record`]: bad id, session exists, storage full or below the rig's
    /// reserve).
    pub fn start_recording(&self, opts: &SessionOptions) -> Result<RecordingStatus, PipelineError> {
        let sh = &self.shared;
        let mut rec = lock(&sh.recording);
        if let Some(r) = rec.as_ref() {
            return Err(PipelineError::AlreadyRecording {
                session_id: lock(&r.status).session_id.clone(),
            });
        }
        let writer = SessionWriter::create(&sh.cfg.storage_root, &sh.rig, opts)?;
        let dir = writer.dir().to_path_buf();
        let status = Arc::new(Mutex::new(RecordingStatus {
            session_id: writer.manifest().session_id.clone(),
            dir: dir.display().to_string(),
            kind: opts.kind,
            framesets_queued: 0,
            framesets_written: 0,
            frames_written: 0,
            bytes_written: 0,
        }));
        *lock(&sh.coverage) = (opts.kind == SessionKind::Calibration).then(|| Coverage {
            counts: vec![
                vec![0; (COVERAGE_GRID.0 * COVERAGE_GRID.1) as usize];
                sh.rig.cameras.len()
            ],
            images: vec![0; sh.rig.cameras.len()],
        });
        let (tx, rx) = bounded(sh.cfg.writer_queue.max(1));
        let (events_tx, events_rx) = bounded(EVENT_QUEUE);
        let (sh2, st2) = (self.shared.clone(), status.clone());
        let drops_at_start = self.drops();
        let handle = spawn("writer".into(), move || {
            writer_loop(sh2, writer, rx, events_rx, st2, drops_at_start)
        })?;
        let out = lock(&status).clone();
        *rec = Some(ActiveRecording {
            tx,
            events_tx,
            status,
            handle,
            dir,
        });
        drop(rec);
        Ok(out)
    }

    /// Stops the recording: the triggers requested before the stop are fired and their
    /// framesets closed (see [`STOP_TRIGGER_WAIT`], [`STOP_FRAME_WAIT`]), queued framesets are
    /// written, the session is closed. Returns how it ended;
    /// [`PipelineError::NotRecording`] if nothing was recording.
    pub fn stop_recording(&self) -> Result<RecordingSummary, PipelineError> {
        let recording = lock(&self.shared.recording).is_some();
        if recording {
            self.finish_triggers();
        }
        let (active, drops_now) = {
            let mut rec = lock(&self.shared.recording);
            (rec.take(), self.drops())
        };
        let Some(active) = active else {
            if let Some(last) = lock(&self.shared.last_recording).clone() {
                // Already stopped by itself (disk full, I/O error): report how.
                if last.state != SessionState::Stopped {
                    return Ok(last);
                }
            }
            return Err(PipelineError::NotRecording);
        };
        // Blocking is fine here: the writer is draining the queue.
        let _ = active.tx.send(WriterMsg::FinalDrops(drops_now));
        drop(active.tx);
        drop(active.events_tx);
        let result = active
            .handle
            .join()
            .map_err(|_| PipelineError::WriterPanicked {
                dir: active.dir.clone(),
            })?;
        let summary = match result {
            Ok(m) => RecordingSummary::from_manifest(&m, &active.dir),
            Err(source) => {
                return Err(PipelineError::Closing {
                    dir: active.dir,
                    source,
                })
            }
        };
        *lock(&self.shared.last_recording) = Some(summary.clone());
        *lock(&self.shared.coverage) = None;
        Ok(summary)
    }

    /// Waits (bounded) until every manual trigger requested so far has fired and the last
    /// fired trigger's frameset was emitted, then has the grouping thread close the sets
    /// still open up to that trigger, so they reach the recording being stopped.
    fn finish_triggers(&self) {
        let sh = &self.shared;
        if self.manual_fire.is_some() {
            let t0 = Instant::now();
            while sh.manual_done.load(Ordering::SeqCst) < sh.manual_requested.load(Ordering::SeqCst)
                && t0.elapsed() < STOP_TRIGGER_WAIT
                && sh.running.load(Ordering::Relaxed)
            {
                std::thread::sleep(STOP_POLL);
            }
        }
        let Ok(last) = u64::try_from(sh.last_fired_seq.load(Ordering::SeqCst)) else {
            return;
        };
        let t0 = Instant::now();
        while sh.emitted_seq.load(Ordering::SeqCst) < last as i64 && t0.elapsed() < STOP_FRAME_WAIT
        {
            std::thread::sleep(STOP_POLL);
        }
        let (done, wait) = bounded(1);
        let asked = self.flush.send_timeout(
            FlushRequest {
                through_seq: last,
                done,
            },
            STOP_FRAME_WAIT,
        );
        if asked.is_ok() {
            let _ = wait.recv_timeout(STOP_FRAME_WAIT);
        }
    }

    /// Stops every thread, finishing a recording in progress.
    pub fn shutdown(mut self) {
        self.stop_threads();
    }

    fn stop_threads(&mut self) {
        if self
            .shared
            .recording
            .lock()
            .map(|r| r.is_some())
            .unwrap_or(false)
        {
            let _ = self.stop_recording();
        }
        self.shared.running.store(false, Ordering::SeqCst);
        self.manual_fire = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        self.stop_threads();
    }
}

/// Starts a named pipeline thread.
fn spawn<T: Send + 'static>(
    name: String,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<JoinHandle<T>, PipelineError> {
    std::thread::Builder::new()
        .name(name.clone())
        .spawn(f)
        .map_err(|source| PipelineError::Thread { name, source })
}

/// The nearest existing directory at or above `p` (free space of a root not yet created).
fn existing_ancestor(p: &Path) -> &Path {
    let mut cur = p;
    loop {
        if cur.exists() {
            return cur;
        }
        match cur.parent() {
            Some(parent) if !parent.as_os_str().is_empty() => cur = parent,
            _ => return Path::new("."),
        }
    }
}

fn open_and_start(
    backend: &mut dyn CaptureBackend,
    spec: &parallax_core::CameraSpec,
) -> Result<Box<dyn Camera>, CaptureError> {
    let mut cam = backend.open(spec)?;
    cam.start()?;
    Ok(cam)
}

fn camera_loop(
    sh: Arc<Shared>,
    backend: Arc<Mutex<Box<dyn CaptureBackend>>>,
    c: usize,
    mut cam: Option<Box<dyn Camera>>,
    tx: Sender<(usize, Frame)>,
) {
    let spec = sh.rig.cameras[c].clone();
    let virtual_clock = sh.clock.is_virtual();
    let poll = if virtual_clock {
        Duration::ZERO
    } else {
        FRAME_TIMEOUT
    };
    let mut last_frame_ns: Option<i64> = None;
    let mut last_seq: Option<u64> = None;
    let mut was_connected = cam.is_some();
    while sh.running.load(Ordering::Relaxed) {
        let Some(camera) = cam.as_mut() else {
            std::thread::sleep(RECONNECT_INTERVAL);
            let opened = {
                let mut b = lock(&backend);
                open_and_start(b.as_mut(), &spec)
            };
            if let Ok(new_cam) = opened {
                let info = new_cam.info().clone();
                {
                    let mut st = lock(&sh.cams[c]);
                    st.connected = true;
                    st.serial = info.serial.clone();
                    st.path = Some(info.path.clone());
                    if was_connected {
                        st.reconnects += 1;
                    }
                }
                let now = sh.clock.now_ns();
                sh.emit(Event::Replugged {
                    camera: spec.id.clone(),
                    serial: info.serial,
                    path: info.path,
                    gap_ns: last_frame_ns.map_or(0, |t| now - t),
                });
                was_connected = true;
                cam = Some(new_cam);
            }
            continue;
        };
        match camera.next_frame(poll) {
            Ok(frame) => {
                sh.frames_total.fetch_add(1, Ordering::Relaxed);
                last_frame_ns = Some(frame.host_mono_ns);
                // Device drops are sequence gaps seen here, before any queue of ours can drop
                // a frame (which would otherwise look like a device gap downstream).
                if frame.flags.contains(FrameFlags::RESTARTED) {
                    last_seq = None;
                }
                if let Some(prev) = last_seq {
                    if frame.sequence > prev + 1 {
                        let missing = frame.sequence - prev - 1;
                        sh.emit_counted(
                            Some(("device", missing)),
                            Event::SequenceGap {
                                camera: spec.id.clone(),
                                after_seq: prev,
                                next_seq: frame.sequence,
                                missing,
                            },
                        );
                    }
                }
                last_seq = Some(frame.sequence);
                {
                    let mut st = lock(&sh.cams[c]);
                    st.frames += 1;
                    st.last_seq = Some(frame.sequence);
                    st.last_host_mono_ns = Some(frame.host_mono_ns);
                    if frame.flags.is_bad() {
                        st.corrupt += 1;
                    }
                }
                match tx.try_send((c, frame)) {
                    Ok(()) => {}
                    Err(TrySendError::Full((_, frame))) => {
                        sh.count_drop("queue_full", 1);
                        sh.recycle(frame);
                    }
                    Err(TrySendError::Disconnected(_)) => break,
                }
            }
            Err(CaptureError::Timeout { .. }) => {
                if virtual_clock {
                    std::thread::sleep(IDLE_POLL);
                }
            }
            Err(CaptureError::Disconnected { .. }) => {
                cam = None;
                lock(&sh.cams[c]).connected = false;
                sh.emit(Event::Unplugged {
                    camera: spec.id.clone(),
                });
            }
            Err(e) => {
                sh.emit(Event::Error {
                    camera: Some(spec.id.clone()),
                    message: e.to_string(),
                });
                std::thread::sleep(ERROR_BACKOFF);
            }
        }
    }
}

fn trigger_loop(
    sh: Arc<Shared>,
    mut trigger: Box<dyn TriggerSource>,
    period_ns: Option<i64>,
    tx: Sender<TriggerMsg>,
    manual: Receiver<u32>,
) {
    if let Err(e) = trigger.arm() {
        sh.emit(Event::Error {
            camera: None,
            message: format!("trigger: {e}"),
        });
        return;
    }
    let paced_by_source = sh.cfg.continuous_trigger && sh.cfg.trigger_paced_by_source;
    let period_real = period_ns
        .filter(|&p| p > 0 && sh.cfg.continuous_trigger && !paced_by_source)
        .map(|p| Duration::from_secs_f64(p as f64 * 1e-9 / sh.cfg.speed.max(1e-6)));
    let mut next = Instant::now();
    let fire = |sh: &Shared, trigger: &mut Box<dyn TriggerSource>| match trigger.fire() {
        Ok(id) => {
            sh.last_fired_seq
                .fetch_max(i64::try_from(id.seq).unwrap_or(i64::MAX), Ordering::SeqCst);
            let msg = TriggerMsg {
                seq: id.seq,
                clock_ns: id.host_mono_ns,
                real_ns: host_mono_now_ns(),
            };
            if tx.try_send(msg).is_err() {
                sh.count_drop("trigger_queue_full", 1);
            }
        }
        Err(e) => sh.emit(Event::Error {
            camera: None,
            message: format!("trigger: {e}"),
        }),
    };
    while sh.running.load(Ordering::Relaxed) {
        let wait = match period_real {
            _ if paced_by_source => Duration::ZERO,
            Some(_) => next.saturating_duration_since(Instant::now()),
            None => GROUPER_TICK,
        };
        match manual.recv_timeout(wait) {
            Ok(n) => {
                for _ in 0..n {
                    fire(&sh, &mut trigger);
                    sh.manual_done.fetch_add(1, Ordering::SeqCst);
                }
                continue;
            }
            Err(crossbeam_channel::RecvTimeoutError::Disconnected)
                if period_real.is_none() && !paced_by_source =>
            {
                break
            }
            Err(_) => {}
        }
        if paced_by_source {
            // `fire` returns at the source's next pulse (or its timeout).
            fire(&sh, &mut trigger);
            continue;
        }
        if let Some(p) = period_real {
            if Instant::now() >= next {
                fire(&sh, &mut trigger);
                next += p;
                // Far behind (suspended, overloaded): skip, never burst-fire.
                let now = Instant::now();
                if now > next + p * MAX_TRIGGER_BACKLOG {
                    let skipped = ((now - next).as_secs_f64() / p.as_secs_f64()) as u64;
                    sh.count_drop("trigger_overrun", skipped);
                    next = now + p;
                }
            }
        }
    }
}

fn pacer_loop(sh: Arc<Shared>, advance: Arc<dyn Fn(i64) + Send + Sync>) {
    let mut last = Instant::now();
    while sh.running.load(Ordering::Relaxed) {
        std::thread::sleep(PACER_TICK);
        let now = Instant::now();
        let dt = (now - last).as_secs_f64() * sh.cfg.speed;
        last = now;
        advance((dt * 1e9).round() as i64);
    }
}

fn frame_timing(f: &Frame) -> FrameTiming {
    FrameTiming {
        sequence: f.sequence,
        trigger_seq: f.trigger_seq,
        device_ns: f.device_ns,
        host_mono_ns: f.host_mono_ns,
        bad: f.flags.is_bad(),
        restarted: f.flags.contains(FrameFlags::RESTARTED),
    }
}

/// The grouping config a rig implies: trigger sequence for triggered rigs, timestamps within
/// half a frame period for free-run.
pub fn grouper_config(rig: &Rig, max_pending: usize) -> GrouperConfig {
    let n = rig.cameras.len();
    let mut cfg = match rig.trigger.kind {
        TriggerKind::FreeRun => {
            let fps = rig
                .cameras
                .iter()
                .map(|c| c.settings.fps)
                .fold(f64::INFINITY, f64::min);
            GrouperConfig::timestamp(n, if fps.is_finite() { fps } else { 30.0 })
        }
        _ => GrouperConfig::trigger(n),
    };
    cfg.max_pending = max_pending;
    cfg
}

fn grouping_loop(
    sh: Arc<Shared>,
    frames: Receiver<(usize, Frame)>,
    triggers: Receiver<TriggerMsg>,
    flush: Receiver<FlushRequest>,
) {
    let mut grouper: Grouper<Frame> =
        Grouper::new(grouper_config(&sh.rig, sh.cfg.grouper_max_pending));
    let mut fired_real: HashMap<u64, i64> = HashMap::new();
    let mut triggers_open = true;
    loop {
        let running = sh.running.load(Ordering::Relaxed);
        if !running {
            break;
        }
        let never = crossbeam_channel::never();
        let trig_rx = if triggers_open { &triggers } else { &never };
        select! {
            recv(frames) -> msg => match msg {
                Ok((c, frame)) => {
                    let timing = frame_timing(&frame);
                    grouper.push(c, timing, frame);
                }
                Err(_) => break,
            },
            recv(trig_rx) -> msg => match msg {
                Ok(t) => {
                    grouper.note_trigger(t.seq, t.clock_ns);
                    fired_real.insert(t.seq, t.real_ns);
                    if fired_real.len() > LATENCY_WINDOW {
                        let min = t.seq.saturating_sub(LATENCY_WINDOW as u64 / 2);
                        fired_real.retain(|&s, _| s >= min);
                    }
                }
                Err(_) => triggers_open = false,
            },
            recv(flush) -> msg => if let Ok(f) = msg {
                grouper.flush_through(i64::try_from(f.through_seq).unwrap_or(i64::MAX));
                drain(&sh, &mut grouper, &mut fired_real);
                let _ = f.done.send(());
            },
            default(GROUPER_TICK) => {}
        }
        let now = sh.clock.now_ns();
        sh.clock_seen_ns.store(now, Ordering::Relaxed);
        grouper.advance(now);
        drain(&sh, &mut grouper, &mut fired_real);
    }
    grouper.flush();
    drain(&sh, &mut grouper, &mut fired_real);
}

fn dropped(
    sh: &Shared,
    camera: usize,
    reason: &'static str,
) -> (Option<(&'static str, u64)>, Event) {
    (
        Some((reason, 1)),
        Event::Dropped {
            camera: Some(sh.cam_id(camera)),
            reason: reason.into(),
            count: 1,
        },
    )
}

fn drain(sh: &Shared, grouper: &mut Grouper<Frame>, fired_real: &mut HashMap<u64, i64>) {
    for ev in grouper.take_events() {
        let event = match ev {
            // Counted by the camera thread (see `camera_loop`); here they would include frames
            // our own capture queue dropped.
            GroupEvent::SequenceGap { .. } => continue,
            GroupEvent::Late { camera, .. } => dropped(sh, camera, "late"),
            GroupEvent::Duplicate { camera, .. } => dropped(sh, camera, "duplicate"),
            GroupEvent::Untriggered { camera, .. } => dropped(sh, camera, "untriggered"),
            GroupEvent::ClockReset { camera } => (
                None,
                Event::ClockReset {
                    camera: sh.cam_id(camera),
                },
            ),
        };
        sh.emit_counted(event.0, event.1);
    }
    let sets: Vec<Frameset<Frame>> = grouper.drain_ready().collect();
    if sets.is_empty() {
        return;
    }
    *lock(&sh.clocks) = (0..sh.rig.cameras.len())
        .map(|c| grouper.clock(c))
        .collect();
    for mut set in sets {
        if let Some(seq) = set.trigger_seq.and_then(|s| i64::try_from(s).ok()) {
            sh.emitted_seq.fetch_max(seq, Ordering::SeqCst);
        }
        // A trigger the grouper assigned by timing (hardware cameras do not number their
        // frames by trigger) is the frame's trigger from here on: frames.csv records it.
        for m in set.members.iter_mut().flatten() {
            if m.item.trigger_seq.is_none() {
                m.item.trigger_seq = m.timing.trigger_seq;
            }
        }
        let complete = set.is_complete();
        if let Some(seq) = set.trigger_seq {
            let mut log = lock(&sh.emitted_log);
            log.next += 1;
            log.recent.push_back((seq, complete));
            if log.recent.len() > EMITTED_LOG_LEN {
                log.recent.pop_front();
            }
        }
        {
            let mut g = lock(&sh.group);
            if complete {
                g.complete += 1;
            } else {
                g.incomplete += 1;
            }
            if set.present() >= 2 {
                g.skew.record(set.skew_ns);
            }
            if complete {
                if let Some(real) = set.trigger_seq.and_then(|s| fired_real.remove(&s)) {
                    g.latencies_ns.push_back(host_mono_now_ns() - real);
                    if g.latencies_ns.len() > LATENCY_WINDOW {
                        g.latencies_ns.pop_front();
                    }
                }
            }
        }
        update_previews(sh, &set);
        if let Some(tap) = lock(&sh.tap).as_mut() {
            let rec = lock(&sh.recording).as_ref().map(|r| {
                let st = lock(&r.status);
                (st.session_id.clone(), st.kind)
            });
            tap.offer(rec.as_ref().map(|(id, k)| (id.as_str(), *k)), &set);
        }
        let rec = lock(&sh.recording);
        match rec.as_ref() {
            Some(r) => {
                let n = set.present() as u64;
                match r.tx.try_send(WriterMsg::Set(Box::new(set))) {
                    Ok(()) => lock(&r.status).framesets_queued += 1,
                    Err(e) => {
                        drop(rec);
                        sh.count_drop("writer_queue_full", n);
                        if let WriterMsg::Set(set) = e.into_inner() {
                            sh.recycle_set(*set);
                        }
                    }
                }
            }
            None => {
                drop(rec);
                sh.recycle_set(set);
            }
        }
    }
}

/// 8-bit pixels of a frame, when it has them (GREY8 / RGB8; a Bayer frame demosaiced to RGB,
/// bilinear, so the detector sees the scene and not the mosaic's pattern).
pub fn frame_image(f: &Frame) -> Option<ImageU8> {
    if let Some(pattern) = f.pixel_format.bayer_pattern() {
        let raw = match &f.payload {
            Payload::U8(img) if img.channels == 1 => img.clone(),
            Payload::Bytes(b) if b.len() == f.width as usize * f.height as usize => ImageU8 {
                width: f.width,
                height: f.height,
                channels: 1,
                data: b.clone(),
            },
            _ => return None,
        };
        return Some(parallax_core::bayer::demosaic_bilinear(&raw, pattern));
    }
    match (&f.payload, f.pixel_format) {
        (Payload::U8(img), _) => Some(img.clone()),
        (Payload::Bytes(b), PixelFormat::Grey8 | PixelFormat::Rgb8) => {
            let channels = if f.pixel_format == PixelFormat::Grey8 {
                1
            } else {
                3
            };
            (b.len() == (f.width * f.height * channels) as usize).then(|| ImageU8 {
                width: f.width,
                height: f.height,
                channels,
                data: b.clone(),
            })
        }
        _ => None,
    }
}

/// Borrowed 8-bit pixels of a frame: (width, height, channels, samples).
fn frame_pixels(f: &Frame) -> Option<(u32, u32, u32, &[u8])> {
    match (&f.payload, f.pixel_format) {
        (Payload::U8(img), _) => Some((img.width, img.height, img.channels, &img.data)),
        (Payload::Bytes(b), fmt)
            if fmt == PixelFormat::Rgb8 || fmt.bytes_per_pixel() == Some(1) =>
        {
            // GREY8 and Bayer (previewed as its mosaic samples): one byte per pixel.
            let ch = if fmt == PixelFormat::Rgb8 { 3 } else { 1 };
            (b.len() == (f.width * f.height * ch) as usize).then_some((
                f.width,
                f.height,
                ch,
                b.as_slice(),
            ))
        }
        _ => None,
    }
}

/// Integer-factor downscale to at most `max_width` pixels across, sampling the centre pixel of
/// each block: a thumbnail costs (w/k)·(h/k) reads, not w·h (a 1080p box filter at 16 cameras
/// would cost the grouping thread a tenth of a core).
pub fn downscale(img: &ImageU8, max_width: u32) -> ImageU8 {
    downscale_raw(img.width, img.height, img.channels, &img.data, max_width)
}

fn downscale_raw(width: u32, height: u32, ch: u32, data: &[u8], max_width: u32) -> ImageU8 {
    let k = width.div_ceil(max_width.max(1)).max(1);
    let (w, h) = ((width / k).max(1), (height / k).max(1));
    let mut out = ImageU8::new(w, h, ch);
    for y in 0..h {
        let sy = (y * k + k / 2).min(height - 1) as usize;
        for x in 0..w {
            let sx = (x * k + k / 2).min(width - 1) as usize;
            for c in 0..ch as usize {
                out.data[((y * w + x) * ch) as usize + c] =
                    data[(sy * width as usize + sx) * ch as usize + c];
            }
        }
    }
    out
}

fn update_previews(sh: &Shared, set: &Frameset<Frame>) {
    let now = Instant::now();
    for (c, m) in set.members.iter().enumerate() {
        let Some(m) = m else { continue };
        {
            let mut due = lock(&sh.preview_due);
            if now < due[c] {
                continue;
            }
            due[c] = now + PREVIEW_INTERVAL;
        }
        let f = &m.item;
        let image = match (&f.payload, f.pixel_format) {
            (Payload::Bytes(b), PixelFormat::Mjpeg) => Some(PreviewImage::Jpeg(b.clone())),
            _ => frame_pixels(f).map(|(w, h, ch, data)| {
                // Coverage guidance while a calibration session records (full resolution).
                if !f.flags.is_bad() && lock(&sh.coverage).is_some() {
                    if let Some(img) = frame_image(f) {
                        update_coverage(sh, c, &img);
                    }
                }
                PreviewImage::Pixels(downscale_raw(w, h, ch, data, PREVIEW_MAX_WIDTH))
            }),
        };
        if let Some(image) = image {
            lock(&sh.previews)[c] = Some(Preview {
                seq: f.sequence,
                host_mono_ns: f.host_mono_ns,
                image,
            });
        }
    }
}

fn update_coverage(sh: &Shared, c: usize, img: &ImageU8) {
    if lock(&sh.coverage).is_none() {
        return;
    }
    let points = match lock(&sh.detector).as_mut() {
        Some(d) => d.detect(c, img),
        None => return,
    };
    let mut cov = lock(&sh.coverage);
    let Some(cov) = cov.as_mut() else { return };
    cov.images[c] += 1;
    let (gx, gy) = COVERAGE_GRID;
    for [x, y] in points {
        // Pixel centres at integers: the image spans [-0.5, w - 0.5).
        let u = (x + 0.5) / img.width as f64;
        let v = (y + 0.5) / img.height as f64;
        if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
            continue;
        }
        let cell = (v * gy as f64) as usize * gx as usize + (u * gx as f64) as usize;
        cov.counts[c][cell] += 1;
    }
}

fn writer_loop(
    sh: Arc<Shared>,
    mut writer: SessionWriter,
    rx: Receiver<WriterMsg>,
    events_rx: Receiver<Event>,
    status: Arc<Mutex<RecordingStatus>>,
    drops_at_start: BTreeMap<String, u64>,
) -> Result<Manifest, RecordError> {
    let dir = writer.dir().to_path_buf();
    let since_start = |now: &BTreeMap<String, u64>| -> BTreeMap<String, u64> {
        now.iter()
            .map(|(k, v)| (k.clone(), v - drops_at_start.get(k).copied().unwrap_or(0)))
            .filter(|(_, v)| *v > 0)
            .collect()
    };
    let mut final_drops = None;
    let log_pending = |writer: &mut SessionWriter| {
        for e in events_rx.try_iter() {
            let _ = writer.log(e);
        }
    };
    loop {
        let msg = select! {
            recv(rx) -> m => match m {
                Ok(m) => m,
                Err(_) => break,
            },
            recv(events_rx) -> e => match e {
                Ok(e) => WriterMsg::Event(e),
                Err(_) => continue,
            },
        };
        match msg {
            WriterMsg::Set(set) if sh.cfg.sink == RecordSink::Null => {
                let mut st = lock(&status);
                st.framesets_written += 1;
                st.frames_written += set.present() as u64;
                drop(st);
                sh.recycle_set(*set);
            }
            WriterMsg::Set(set) => match writer.write_frameset(&set) {
                Ok(()) => {
                    sh.recycle_set(*set);
                    let c = &writer.manifest().counts;
                    let mut st = lock(&status);
                    st.framesets_written = c.framesets_written;
                    st.frames_written = c.frames_written;
                    st.bytes_written = c.bytes_written;
                }
                Err(RecordError::DiskFull { path }) => {
                    // The writer closed the session (state disk_full). Stop recording now.
                    let summary = RecordingSummary::from_manifest(writer.manifest(), &dir);
                    *lock(&sh.last_recording) = Some(summary);
                    let active = lock(&sh.recording).take();
                    sh.events.send(LiveEvent::Notice(Notice::DiskFull {
                        path,
                        session: writer.manifest().session_id.clone(),
                    }));
                    drop(active);
                    return Ok(writer.manifest().clone());
                }
                Err(e) => {
                    sh.emit(Event::Error {
                        camera: None,
                        message: e.to_string(),
                    });
                    if writer.is_closed() {
                        break;
                    }
                }
            },
            WriterMsg::Event(e) => {
                let _ = writer.log(e);
            }
            WriterMsg::FinalDrops(at_stop) => {
                // Every event counted in `at_stop` is already queued: log them all now.
                log_pending(&mut writer);
                final_drops = Some(since_start(&at_stop));
                continue;
            }
        }
        writer.set_dropped(since_start(&lock(&sh.drops)));
    }
    log_pending(&mut writer);
    writer.set_dropped(final_drops.unwrap_or_else(|| since_start(&lock(&sh.drops))));
    writer.finish("stop requested")
}
