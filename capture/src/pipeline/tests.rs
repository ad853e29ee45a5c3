//! The pipeline's threads on the scripted [`testrig`](super::testrig): start/stop races,
//! backlogs at each bounded queue counted as drops (every frame accounted for exactly once),
//! a trigger that falls behind, unplug/replug, and the reaction of each refused request.

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use super::testrig::{self, rig, wait_until, TempDir, TestRig};
use super::*;
use crate::error::Reaction;
use crate::record::{ImageEncoding, SessionReader};

/// Frame-drop reasons (trigger reasons count triggers, not frames).
const FRAME_DROP_REASONS: [&str; 5] = [
    "queue_full",
    "writer_queue_full",
    "late",
    "duplicate",
    "untriggered",
];

fn start(
    rig: &Rig,
    t: &TestRig,
    storage: &Path,
    continuous: bool,
    recycle: Option<FrameRecycler>,
) -> Pipeline {
    let mut cfg = PipelineConfig::new(rig, storage.to_path_buf());
    cfg.continuous_trigger = continuous;
    cfg.recycle = recycle;
    Pipeline::start(rig.clone(), t.capture(), cfg).unwrap_or_else(|e| panic!("{e}"))
}

fn raw(id: Option<&str>) -> SessionOptions {
    SessionOptions {
        id: id.map(str::to_string),
        encoding: ImageEncoding::Raw,
        direct_io: false,
        ..Default::default()
    }
}

fn frame_drops(p: &Pipeline) -> u64 {
    let d = p.drops();
    FRAME_DROP_REASONS
        .iter()
        .map(|r| d.get(*r).copied().unwrap_or(0))
        .sum()
}

/// A recycler that counts returned frames by the returning thread's name and, while closed,
/// holds the thread named `stall` inside the call (a stalled consumer).
#[derive(Clone)]
struct Gate {
    stall: &'static str,
    closed: Arc<(Mutex<bool>, Condvar)>,
    returned: Arc<Mutex<HashMap<String, u64>>>,
}

impl Gate {
    fn new(stall: &'static str) -> Gate {
        Gate {
            stall,
            closed: Arc::new((Mutex::new(true), Condvar::new())),
            returned: Arc::default(),
        }
    }

    fn recycler(&self) -> FrameRecycler {
        let g = self.clone();
        FrameRecycler(Arc::new(move |_frame| {
            let name = std::thread::current().name().unwrap_or("").to_string();
            if name == g.stall {
                let (m, cv) = &*g.closed;
                let mut closed = m.lock().unwrap_or_else(|p| p.into_inner());
                while *closed {
                    closed = cv.wait(closed).unwrap_or_else(|p| p.into_inner());
                }
            }
            let role = name.split('-').next().unwrap_or("").to_string();
            *g.returned.lock().unwrap().entry(role).or_default() += 1;
        }))
    }

    fn open(&self) {
        let (m, cv) = &*self.closed;
        *m.lock().unwrap() = false;
        cv.notify_all();
    }

    fn returned(&self, role: &str) -> u64 {
        self.returned
            .lock()
            .unwrap()
            .get(role)
            .copied()
            .unwrap_or(0)
    }

    fn total(&self) -> u64 {
        self.returned.lock().unwrap().values().sum()
    }
}

/// Opens its gate when dropped. Declared after the pipeline, it drops first: a test that
/// panics while the gate is closed then reports its panic instead of hanging in the
/// pipeline's drop, which waits for the stalled thread.
struct OpenOnDrop(Gate);

impl Drop for OpenOnDrop {
    fn drop(&mut self) {
        let (m, cv) = &*self.0.closed;
        *m.lock().unwrap_or_else(|p| p.into_inner()) = false;
        cv.notify_all();
    }
}

/// Fires `n` triggers one at a time, each after the previous one's frames were dequeued, so
/// the trailing framesets complete and close.
fn fire_settled(p: &Pipeline, cameras: u64, n: u64) {
    for _ in 0..n {
        let want = p.frames_total() + cameras;
        p.trigger(1).unwrap();
        wait_until("the trigger's frames", || p.frames_total() >= want);
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn concurrent_starts_and_stops_record_each_session_once() {
    let tmp = TempDir::new("race");
    let r = rig(2, "");
    let t = TestRig::new(&r);
    let p = Arc::new(start(&r, &t, tmp.path(), true, None));
    let (starts, stops) = (Arc::new(Mutex::new(Vec::new())), Arc::new(Mutex::new(0u64)));
    let workers: Vec<_> = (0..4)
        .map(|w| {
            let (p, starts, stops) = (p.clone(), starts.clone(), stops.clone());
            std::thread::spawn(move || {
                for i in 0..8 {
                    match p.start_recording(&raw(Some(&format!("w{w}-{i}")))) {
                        Ok(st) => starts.lock().unwrap().push(st.session_id),
                        Err(PipelineError::AlreadyRecording { .. }) => {}
                        Err(e) => panic!("start: {e}"),
                    }
                    std::thread::sleep(Duration::from_millis(3));
                    match p.stop_recording() {
                        Ok(_) => *stops.lock().unwrap() += 1,
                        Err(PipelineError::NotRecording) => {}
                        Err(e) => panic!("stop: {e}"),
                    }
                }
            })
        })
        .collect();
    for w in workers {
        w.join().unwrap();
    }
    if p.stop_recording().is_ok() {
        *stops.lock().unwrap() += 1;
    }
    let starts = starts.lock().unwrap().clone();
    let stops = *stops.lock().unwrap();
    assert!(!starts.is_empty(), "no start succeeded");
    assert_eq!(
        starts.len() as u64,
        stops,
        "each started session is stopped exactly once"
    );
    for id in &starts {
        let reader =
            SessionReader::open(&tmp.path().join(id)).unwrap_or_else(|e| panic!("{id}: {e}"));
        assert_eq!(reader.manifest().state, SessionState::Stopped, "{id}");
        assert_eq!(
            reader.rows().len() as u64,
            reader.manifest().counts.frames_written,
            "{id}: frames.csv against the manifest"
        );
    }
    let on_disk = std::fs::read_dir(tmp.path()).unwrap().count();
    assert_eq!(on_disk, starts.len(), "refused starts leave nothing behind");
}

/// A stop right after triggers were requested: they fire (a slow trigger device, as the
/// simulator's render-inside-fire is), and their framesets go to the session being stopped,
/// not to the next one.
#[test]
fn a_stop_keeps_the_framesets_of_triggers_requested_before_it() {
    let tmp = TempDir::new("stopdrain");
    let r = rig(3, "");
    let t = TestRig::new(&r);
    t.set_fire_delay(Duration::from_millis(150));
    let p = start(&r, &t, tmp.path(), false, None);
    wait_until("cameras connected", || p.ready());
    p.start_recording(&raw(Some("a"))).unwrap();
    p.trigger(3).unwrap();
    let a = p.stop_recording().unwrap();
    assert_eq!(
        t.fired(),
        3,
        "every requested trigger fired before the stop returned"
    );
    assert_eq!((a.framesets_written, a.framesets_complete), (3, 3), "{a:?}");
    p.start_recording(&raw(Some("b"))).unwrap();
    let b = p.stop_recording().unwrap();
    assert_eq!(
        b.framesets_written, 0,
        "nothing of session a's triggers in b: {b:?}"
    );
}

#[test]
fn dropping_the_pipeline_while_recording_closes_the_session() {
    let tmp = TempDir::new("dropwhile");
    let r = rig(3, "");
    let t = TestRig::new(&r);
    let p = start(&r, &t, tmp.path(), true, None);
    p.start_recording(&raw(Some("s"))).unwrap();
    wait_until("framesets written", || {
        p.status()
            .recording
            .is_some_and(|r| r.framesets_written >= 5)
    });
    drop(p);
    let reader = SessionReader::open(&tmp.path().join("s")).unwrap();
    assert_eq!(reader.manifest().state, SessionState::Stopped);
    assert!(reader.manifest().counts.framesets_written >= 5);
}

/// A grouping thread that stops taking frames: the capture queue fills and the camera threads
/// drop what does not fit, counted as `queue_full`; no frame is lost uncounted.
#[test]
fn a_stalled_grouping_thread_costs_counted_queue_full_drops() {
    let tmp = TempDir::new("stallgroup");
    let (r, cams) = (rig(3, ""), 3u64);
    let t = TestRig::new(&r);
    let gate = Gate::new("grouping");
    let p = start(&r, &t, tmp.path(), false, Some(gate.recycler()));
    let _open = OpenOnDrop(gate.clone());
    let burst = 200u64;
    p.trigger(burst as u32).unwrap();
    wait_until("every burst frame dequeued", || {
        p.frames_total() == cams * burst
    });
    let queue_full = p.drops().get("queue_full").copied().unwrap_or(0);
    // Before it stalled on its first closed frameset, the grouping thread held at most its
    // open framesets and the one it closed; the queue holds the rest until it is full.
    let capacity = p.status().frame_queue_capacity as u64;
    let held = (PipelineConfig::new(&r, tmp.path().into()).grouper_max_pending as u64 + 1) * cams;
    assert!(
        queue_full >= cams * burst - capacity - held,
        "queue_full={queue_full}: a stalled consumer holds at most the queue ({capacity}) and \
         {held} frames in open framesets"
    );
    gate.open();
    fire_settled(&p, cams, 3);
    let total = p.frames_total();
    wait_until("every frame returned or counted", || {
        gate.total() + frame_drops(&p) - p.drops().get("queue_full").copied().unwrap_or(0) == total
    });
    assert_eq!(
        gate.returned("cam"),
        p.drops().get("queue_full").copied().unwrap_or(0),
        "frames dropped at the full queue are the camera threads' returns"
    );
    assert_eq!(p.status().frames_total, t.fired() * cams);
}

/// A writer that stops taking framesets: the writer queue fills and whole framesets are
/// dropped at it, counted as `writer_queue_full`; capture goes on, and at the end every frame
/// is either in the session or counted, in the pipeline and in the manifest alike.
#[test]
fn a_stalled_writer_costs_counted_writer_queue_drops() {
    let tmp = TempDir::new("stallwriter");
    let (r, cams) = (rig(3, ""), 3u64);
    let t = TestRig::new(&r);
    let gate = Gate::new("writer");
    let p = start(&r, &t, tmp.path(), false, Some(gate.recycler()));
    let _open = OpenOnDrop(gate.clone());
    p.start_recording(&raw(Some("s"))).unwrap();
    // Complete framesets one trigger at a time (a burst would overflow the frame queue first,
    // by a count that depends on scheduling): the stalled writer holds its first frameset, the
    // writer queue fills with the next ones, and the one after that is dropped there.
    let capacity = p.status().writer_queue_capacity as u64;
    for _ in 0..capacity + 4 {
        fire_settled(&p, cams, 1);
        if p.drops().get("writer_queue_full").copied().unwrap_or(0) > 0 {
            break;
        }
    }
    wait_until("framesets dropped at the writer queue", || {
        p.drops().get("writer_queue_full").copied().unwrap_or(0) > 0
    });
    gate.open();
    fire_settled(&p, cams, 3);
    let total = p.frames_total();
    wait_until("every frame written or counted", || {
        let written = p.status().recording.map_or(0, |r| r.frames_written);
        written + frame_drops(&p) == total
    });
    let summary = p.stop_recording().unwrap();
    let drops = p.drops();
    assert_eq!(summary.frames_written + frame_drops(&p), total);
    let reader = SessionReader::open(&tmp.path().join("s")).unwrap();
    assert_eq!(reader.rows().len() as u64, summary.frames_written);
    assert_eq!(
        reader
            .manifest()
            .counts
            .frames_dropped
            .get("writer_queue_full"),
        drops.get("writer_queue_full"),
        "manifest and pipeline agree on the writer-queue drops"
    );
}

/// A trigger device slower than the rig rate: the trigger thread skips what it cannot fire
/// (counted as `trigger_overrun`) instead of firing a burst to catch up.
#[test]
fn a_slow_trigger_skips_counted_overruns() {
    let tmp = TempDir::new("overrun");
    let r = rig(2, "");
    let t = TestRig::new(&r);
    // Five trigger periods per fire: beyond the backlog of MAX_TRIGGER_BACKLOG periods.
    let period = Duration::from_secs_f64(1.0 / testrig::RATE_HZ);
    t.set_fire_delay(period * (MAX_TRIGGER_BACKLOG + 1));
    let p = start(&r, &t, tmp.path(), true, None);
    wait_until("overruns counted", || {
        p.drops().get("trigger_overrun").copied().unwrap_or(0) > 0
    });
    wait_until("framesets still complete", || {
        p.status().framesets_complete >= 3
    });
}

/// Unplug and replug: the camera is reported gone (event, status, readiness), found again by
/// its serial at a new path, and its restarted sequence is not counted as a device drop.
#[test]
fn an_unplugged_camera_is_found_again() {
    let tmp = TempDir::new("replug");
    let r = rig(2, "");
    let t = TestRig::new(&r);
    let p = start(&r, &t, tmp.path(), true, None);
    let events = p.subscribe();
    wait_until("frames from c1", || p.cameras()[1].frames >= 10);
    assert!(p.ready());
    t.unplug(1);
    wait_until("c1 reported gone", || !p.cameras()[1].connected);
    assert!(!p.ready());
    let frames_before = p.cameras()[1].frames;
    t.replug(1);
    wait_until("c1 back", || p.cameras()[1].connected);
    wait_until("c1 streams again", || {
        p.cameras()[1].frames > frames_before + 5
    });
    let c1 = &p.cameras()[1];
    assert_eq!((c1.reconnects, t.opens(1)), (1, 2));
    assert_eq!(c1.path.as_deref(), Some("test:1.2"));
    let mut seen = Vec::new();
    while let Ok(LiveEvent::Logged(rec)) = events.recv_timeout(Duration::from_millis(50)) {
        seen.push(rec.event);
    }
    let unplugged = seen
        .iter()
        .position(|e| matches!(e, Event::Unplugged { camera } if camera == "c1"));
    let replugged = seen.iter().position(|e| {
        matches!(e, Event::Replugged { camera, serial, .. }
            if camera == "c1" && serial.as_deref() == Some("SN1"))
    });
    assert!(
        matches!((unplugged, replugged), (Some(u), Some(r)) if u < r),
        "unplugged then replugged: {seen:?}"
    );
    assert_eq!(events.take_missed(), 0);
    assert_eq!(
        p.drops().get("device"),
        None,
        "a restart is not a sequence gap"
    );
    assert!(p.ready());
}

/// Each refused request says how to react.
#[test]
fn refused_requests_carry_their_reaction() {
    let tmp = TempDir::new("reactions");
    let r = rig(1, "");
    let t = TestRig::new(&r);
    let p = start(&r, &t, tmp.path(), false, None);
    let reaction = |e: PipelineError| (e.reaction(), e.to_string());
    let (re, msg) = reaction(p.stop_recording().unwrap_err());
    assert_eq!(re, Reaction::Conflict, "{msg}");
    let (re, msg) = reaction(p.start_recording(&raw(Some("../x"))).unwrap_err());
    assert_eq!(re, Reaction::FixRequest, "{msg}");
    p.start_recording(&raw(Some("s"))).unwrap();
    let (re, msg) = reaction(p.start_recording(&raw(Some("t"))).unwrap_err());
    assert_eq!(re, Reaction::Conflict, "{msg}");
    p.stop_recording().unwrap();
    let (re, msg) = reaction(p.start_recording(&raw(Some("s"))).unwrap_err());
    assert_eq!(re, Reaction::Conflict, "session exists: {msg}");
    drop(p);

    // 1e12 MB (an exabyte) is more than any disk has free.
    let reserve = rig(1, "root = \"sessions\"\nmin_free_mb = 1000000000000");
    let p = start(&reserve, &TestRig::new(&reserve), tmp.path(), false, None);
    let (re, msg) = reaction(p.start_recording(&raw(Some("m"))).unwrap_err());
    assert_eq!(re, Reaction::FreeStorage, "{msg}");
    drop(p);

    let mut free_run = TestRig::new(&r).capture();
    free_run.trigger = None;
    let p = Pipeline::start(
        r.clone(),
        free_run,
        PipelineConfig::new(&r, tmp.path().into()),
    )
    .unwrap();
    let (re, msg) = reaction(p.trigger(1).unwrap_err());
    assert_eq!(re, Reaction::Conflict, "free-run: {msg}");
}
