//! Recording a simulated session through the capture path: the rig's sim backend drawing from
//! a simulator [`FrameSource`] (registry), the live [`Pipeline`] (camera threads, grouping,
//! writer) and the session recorder, on the backend's virtual clock with the software trigger.
//! `parallax sim session|scene --via-capture` use it; the simulator then writes its ground
//! truth beside the recording, keyed by the recorded frameset indices ([`recorded_slots`]).
//!
//! **Pacing.** Trigger `k` is fired at virtual time `k · period` (the clock starts at 0 and
//! only the trigger moves it), so its exposures fall in slot `k` of the source's
//! [`parallax_sim::session::source::SlotClock`]. The driver fires one trigger, then waits (in
//! real time) until that frameset is written before firing the next: nothing queues up, so no
//! queue of the pipeline ever overflows however slow rendering or PNG encoding is. A frameset
//! that cannot complete (a dropped frame) is waited for at most [`LOCKSTEP_TIMEOUT`]; it is
//! closed by the grouper's timeout later. After the last trigger the clock is moved past the
//! grouper timeout so every open frameset closes, and the recording is stopped.
//!
//! **Layout.** `DIR` becomes the session directory itself (storage root = its parent, session
//! id = its name): `manifest.json`, `rig.toml`, `frames.csv`, `events.jsonl` and
//! `cams/<rig camera id>/<frameset:08>.png`. The frameset index equals the trigger sequence
//! (and so the slot) while framesets close in trigger order, which they do unless a frame is
//! dropped; `frames.csv` always has both, and [`recorded_slots`] maps one to the other.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use parallax_core::rig::TriggerKind;
use parallax_core::{FrameFlags, Rig};
use parallax_sim::rig::FrameSource;
use parallax_sim::session::scene::SimSceneOptions;
use parallax_sim::session::source::{
    write_recorded_transforms, DanceSource, RecordedPose, RecordedView, SceneSource, SlotClock,
};
use parallax_sim::session::{SimSession, SimSessionOptions};
use std::sync::Arc;

use super::frameset::DEFAULT_TIMEOUT_NS;
use super::pipeline::{Pipeline, PipelineConfig, RecordingSummary};
use super::registry::{open_rig, RigClock};
use crate::record::{FrameRow, ImageEncoding, SessionKind, SessionOptions, SessionReader};

/// Longest real-time wait for one frameset to be written before the next trigger is fired
/// anyway. Rendering a frameset of 16 × 5 Mpx frames and encoding them takes a few seconds
/// unoptimised; a frameset missing a dropped frame never completes and costs this much once.
pub const LOCKSTEP_TIMEOUT: Duration = Duration::from_secs(20);
/// How often the driver looks at the pipeline's status (real time).
const POLL: Duration = Duration::from_millis(2);
/// After the final clock advance: the grouping thread closes timed-out framesets within one
/// tick (10 ms); waiting this long with no new frameset written means none is left.
const SETTLE: Duration = Duration::from_millis(200);

/// What [`record_sim`] recorded.
#[derive(Clone, Debug)]
pub struct SimRecording {
    /// The session directory.
    pub dir: PathBuf,
    pub summary: RecordingSummary,
    /// Trigger period, ns (trigger `k` fired at `k · period_ns` virtual time).
    pub period_ns: i64,
    pub triggers: usize,
    /// Triggers whose frameset was not written within [`LOCKSTEP_TIMEOUT`].
    pub waits_timed_out: usize,
    /// `frames.csv`, in write order.
    pub rows: Vec<FrameRow>,
    /// Wall time of the recording, s.
    pub wall_s: f64,
}

/// Records `triggers` framesets of `rig`'s simulated cameras drawing from `source` into the
/// session directory `dir` (must not exist, or be empty). The rig must be a software-triggered
/// sim rig with a trigger rate.
pub fn record_sim(
    rig: &Rig,
    source: Box<dyn FrameSource>,
    triggers: usize,
    dir: &Path,
    kind: SessionKind,
    encoding: ImageEncoding,
) -> Result<SimRecording> {
    if rig.trigger.kind == TriggerKind::FreeRun {
        bail!(
            "rig `{}` is free-running; a simulated session is recorded with the software trigger",
            rig.id
        );
    }
    let Some(hz) = rig.trigger.rate_hz.filter(|hz| *hz > 0.0) else {
        bail!("rig `{}` has no trigger rate_hz", rig.id);
    };
    let period_ns = (1e9 / hz).round() as i64;
    let (root, id) = session_root_and_id(dir)?;
    let capture = open_rig(rig, Some(source))?;
    let clock = capture.clock.clone();
    let RigClock::Virtual { advance, .. } = clock.clone() else {
        bail!("rig `{}`: not a simulated rig (no virtual clock)", rig.id);
    };
    if clock.now_ns() != 0 {
        bail!(
            "the simulated clock must start at 0 (it reads {})",
            clock.now_ns()
        );
    }
    let mut cfg = PipelineConfig::new(rig, root);
    cfg.continuous_trigger = false;
    let t0 = Instant::now();
    let pipeline = Pipeline::start(rig.clone(), capture, cfg)?;
    if !pipeline.ready() {
        let missing: Vec<String> = pipeline
            .cameras()
            .into_iter()
            .filter(|c| !c.connected)
            .map(|c| c.id)
            .collect();
        pipeline.shutdown();
        bail!("cameras not connected: {}", missing.join(", "));
    }
    let opts = SessionOptions {
        id: Some(id),
        kind,
        calibration_id: None,
        encoding,
        direct_io: false,
        write_limit_mb_s: None,
        // `parallax sim session|scene --via-capture …`.
        command: parallax_core::command::current(),
    };
    pipeline.start_recording(&opts)?;
    let written = |p: &Pipeline| -> Result<u64> {
        match p.status().recording {
            Some(r) => Ok(r.framesets_written),
            None => bail!("the recording stopped by itself (disk full or I/O error)"),
        }
    };
    let mut waits_timed_out = 0;
    for k in 0..triggers {
        pipeline.trigger(1)?;
        let deadline = Instant::now() + LOCKSTEP_TIMEOUT;
        while written(&pipeline)? < k as u64 + 1 {
            if Instant::now() > deadline {
                waits_timed_out += 1;
                break;
            }
            std::thread::sleep(POLL);
        }
    }
    if written(&pipeline)? < triggers as u64 {
        // Close framesets still waiting for a dropped frame: move the clock past the timeout.
        advance(DEFAULT_TIMEOUT_NS + period_ns);
        let mut last = written(&pipeline)?;
        let mut since = Instant::now();
        while since.elapsed() < SETTLE && last < triggers as u64 {
            std::thread::sleep(POLL);
            let now = written(&pipeline)?;
            if now != last {
                last = now;
                since = Instant::now();
            }
        }
    }
    let summary = pipeline.stop_recording()?;
    pipeline.shutdown();
    let dir = PathBuf::from(&summary.dir);
    let reader = SessionReader::open(&dir).with_context(|| format!("reading {}", dir.display()))?;
    Ok(SimRecording {
        rows: reader.rows().to_vec(),
        dir,
        summary,
        period_ns,
        triggers,
        waits_timed_out,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Storage root and session id for a session directory `dir` (removed first if empty).
fn session_root_and_id(dir: &Path) -> Result<(PathBuf, String)> {
    if dir.exists() {
        let empty = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .next()
            .is_none();
        if !empty {
            bail!(
                "{} exists and is not empty; a recorded session needs a new directory",
                dir.display()
            );
        }
        std::fs::remove_dir(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    let id = dir
        .file_name()
        .and_then(|n| n.to_str())
        .map(str::to_string)
        .with_context(|| format!("{}: no directory name", dir.display()))?;
    let root = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((root, id))
}

/// One recorded slot (dance pose / scene frameset): its frameset index and, per rig camera,
/// the stored row (`None` where the frame was not stored).
#[derive(Clone, Debug)]
pub struct RecordedSlot<'a> {
    pub slot: usize,
    pub frameset: u64,
    pub rows: Vec<Option<&'a FrameRow>>,
}

impl RecordedSlot<'_> {
    /// Per rig camera: a frame was stored and is not flagged bad.
    pub fn good(&self) -> Vec<bool> {
        self.rows
            .iter()
            .map(|r| r.is_some_and(|r| !FrameFlags(r.flags).is_bad()))
            .collect()
    }
}

/// Groups `rows` by trigger sequence (= slot, see the module docs) for slots below `slots`,
/// sorted by slot. Rows without a trigger sequence or of unknown cameras are skipped.
pub fn recorded_slots<'a>(rig: &Rig, rows: &'a [FrameRow], slots: usize) -> Vec<RecordedSlot<'a>> {
    let mut by_slot: BTreeMap<usize, RecordedSlot<'a>> = BTreeMap::new();
    for r in rows {
        let Some(s) = r.trigger_seq.map(|s| s as usize).filter(|&s| s < slots) else {
            continue;
        };
        let Some(ci) = rig.cameras.iter().position(|c| c.id == r.camera) else {
            continue;
        };
        let e = by_slot.entry(s).or_insert_with(|| RecordedSlot {
            slot: s,
            frameset: r.frameset,
            rows: vec![None; rig.cameras.len()],
        });
        e.rows[ci] = Some(r);
    }
    by_slot.into_values().collect()
}

/// Records the calibration dance of `options` (built from `rig`, e.g. by
/// [`SimSessionOptions::from_rig`]) through the capture path into `dir`, then writes the truth
/// files (`truth.json`, `observations.json`, `truth/camera-<i>.cameramodel`) beside the
/// recording, keyed by the recorded frameset indices. Returns the recording and the session
/// as recorded (poses renumbered to frameset indices; observations of stored, good frames).
pub fn record_dance(
    rig: &Rig,
    options: SimSessionOptions,
    dir: &Path,
) -> Result<(SimRecording, SimSession)> {
    record_dance_with(rig, options, dir, ImageEncoding::Png)
}

/// [`record_dance`] with the recorder's image encoding chosen (PNG or raw).
pub fn record_dance_with(
    rig: &Rig,
    options: SimSessionOptions,
    dir: &Path,
    encoding: ImageEncoding,
) -> Result<(SimRecording, SimSession)> {
    if options.cameras.len() != rig.cameras.len() {
        bail!(
            "the session has {} cameras, rig `{}` has {}",
            options.cameras.len(),
            rig.id,
            rig.cameras.len()
        );
    }
    let session = Arc::new(SimSession::new(options)?);
    let n = session.poses.len();
    let slots = SlotClock::from_rig(rig, n)?;
    let source = DanceSource::new(session.clone(), slots);
    let rec = record_sim(
        rig,
        Box::new(source),
        n,
        dir,
        SessionKind::Calibration,
        encoding,
    )?;
    let recorded: Vec<RecordedPose> = recorded_slots(rig, &rec.rows, n)
        .iter()
        .map(|r| RecordedPose {
            pose: r.slot,
            frame: r.frameset as u32,
            cameras: r.good(),
        })
        .collect();
    let truth = session.recorded_as(&recorded);
    truth.write_files(&rec.dir)?;
    Ok((rec, truth))
}

/// Records the scene of `options` (cameras in `rig` order, e.g. from
/// [`SimSceneOptions::from_rig`]) through the capture path into `dir`: RGB frames recorded, the
/// ground truth (`depth/`, `masks/`, `clean/`, `clean_depth/`, `dynamic_masks/`) written by the
/// simulator while it renders, and `transforms.json` pointing at the recorded frames. The rig's
/// cameras are recorded at the scene cameras' sizes (`--width`). Returns the recording and the
/// number of views in `transforms.json`.
pub fn record_scene(
    rig: &Rig,
    options: SimSceneOptions,
    dir: &Path,
) -> Result<(SimRecording, usize)> {
    if options.cameras.len() != rig.cameras.len() {
        bail!(
            "the scene has {} cameras, rig `{}` has {}",
            options.cameras.len(),
            rig.id,
            rig.cameras.len()
        );
    }
    let mut rig = rig.clone();
    for (c, s) in rig.cameras.iter_mut().zip(&options.cameras) {
        c.settings.width = s.width;
        c.settings.height = s.height;
    }
    let slots = SlotClock::from_rig(&rig, options.framesets)?;
    // The session directory is created by the recorder, so the truth rendered meanwhile goes
    // to a sibling folder first and is moved in afterwards.
    let (root, id) = session_root_and_id(dir)?;
    let staging = root.join(format!(".{id}.truth"));
    if staging.exists() {
        std::fs::remove_dir_all(&staging)
            .with_context(|| format!("removing {}", staging.display()))?;
    }
    let source = SceneSource::new(options.clone(), slots, &staging)?;
    let errors = source.errors();
    let rec = record_sim(
        &rig,
        Box::new(source),
        options.framesets,
        dir,
        SessionKind::Scene,
        ImageEncoding::Png,
    )?;
    let errors = errors.lock().map(|e| e.clone()).unwrap_or_default();
    if let Some(e) = errors.first() {
        bail!("writing scene ground truth: {e} ({} errors)", errors.len());
    }
    for entry in std::fs::read_dir(&staging).with_context(|| staging.display().to_string())? {
        let from = entry?.path();
        if let Some(name) = from.file_name() {
            let to = rec.dir.join(name);
            std::fs::rename(&from, &to)
                .with_context(|| format!("moving {} to {}", from.display(), to.display()))?;
        }
    }
    std::fs::remove_dir(&staging).with_context(|| staging.display().to_string())?;
    let views: Vec<RecordedView> = recorded_slots(&rig, &rec.rows, options.framesets)
        .iter()
        .flat_map(|s| {
            s.rows.iter().enumerate().filter_map(|(ci, r)| {
                r.filter(|r| !FrameFlags(r.flags).is_bad())
                    .map(|r| RecordedView {
                        fs: s.slot,
                        camera: ci,
                        image: r.file.clone(),
                    })
            })
        })
        .collect();
    let n = write_recorded_transforms(&options, &rec.dir, &views)?;
    Ok((rec, n))
}
