//! A capture host in a studio: the daemon's pipeline, driven over the engine.
//!
//! Tasks: the clock estimator (round trips to the studio clock every [`PING_PERIOD`]), the
//! command handler (start / fire / stop / ping), the heartbeat (status every [`HEARTBEAT`], the
//! part into the key-value store), and one firing thread that fires each scheduled studio
//! trigger when the host clock reads `studio time + offset`. The firing thread needs nothing
//! from the engine once it has a schedule, so a recording goes on while the server is away.
//!
//! Every fired trigger is appended to the part's `studio-triggers.jsonl` (studio trigger ↔ the
//! pipeline's trigger sequence), and every heartbeat the rig clock, the host clock and the
//! studio offset to its `studio-clock.jsonl` (parts without triggers merge by studio time); a
//! detected clock step re-appends the triggers timed since the last good estimate, marked
//! suspect. A host that starts while the key-value store says a
//! session is active rejoins it as a new part and fires the triggers still ahead.
//!
//! In a studio with one trigger box (`[studio] sync = "trigger-box"`) the host fires nothing:
//! its pipeline follows the box ([`crate::capture::registry::BoxFollow`]), and the pulse task
//! hands each pulse the box's host publishes ([`super::trigger_box`]) to the pipeline at its
//! time on this host's clock. Each heartbeat then reports the pulses the host saw and missed
//! ([`BoxPulses`]), from the framesets its pipeline emitted for them.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context};
use futures_util::StreamExt;
use parallax_core::time::host_mono_now_ns;
use parallax_studio::clock::{ClockStep, OffsetEstimator, RoundTrip};
use parallax_studio::clocklog::{append_clock, ClockRecord, CLOCK_FILE};
use parallax_studio::manifest::{
    append_trigger, HostPart, PartState, TriggerRecord, TriggerSchedule, TRIGGERS_FILE,
};

use super::proto::{
    self, Active, BoxPulse, BoxPulses, Command, FireTiming, HostStatus, Reply, RECENT_MISSES,
};
use crate::daemon::AppState;
use crate::record::{SessionKind, SessionOptions};
use crate::trigger::{FollowedPulse, PulseFeed};

/// Round trips to the studio clock: 20 Hz fills the estimator's window in under a second
/// and confirms a step within ~0.1 s, for ~100 bytes/s per host.
pub const PING_PERIOD: Duration = Duration::from_millis(50);
/// Heartbeats: 5 Hz, so the studio sees a dead host within its loss threshold (1 s).
pub const HEARTBEAT: Duration = Duration::from_millis(200);
/// The part is re-put into the key-value store every this many heartbeats (and on changes),
/// so a restarted server gets it back within a second.
const PART_PUT_EVERY: u64 = 5;
/// The firing thread sleeps to this long before a trigger's deadline (an absolute
/// `CLOCK_MONOTONIC` deadline, timer slack 1 ns), then spins to it. A thread woken by its
/// timer runs within tens of µs on an idle machine; this covers that. It is short on
/// purpose: a thread that spins through its scheduler slice loses the CPU to every other
/// runnable thread at the next tick — with 2 ms of spin (session 9) under load 30 on two
/// cores, triggers fired 8–9 ms late — while a thread that wakes and spins briefly still
/// runs on the slice its sleep earned.
const WAKE_MARGIN_NS: i64 = 300_000;
/// Longest sleep of the firing thread while a trigger is far ahead (how fast a stop, a new
/// schedule or a better estimate is seen).
const MAX_NAP_NS: i64 = 10_000_000;
/// Longest sleep of the idle firing thread (how fast a new schedule or a stop is seen).
const IDLE_POLL: Duration = Duration::from_millis(2);
/// The firing thread's real-time priority (SCHED_FIFO, where the process may raise it): low
/// among real-time threads (kernel IRQ threads run at 50), above every normal thread, so a
/// loaded machine does not delay its wake-ups. It spins at most [`WAKE_MARGIN_NS`] per
/// trigger, which the kernel's real-time throttling bounds anyway.
const FIRE_RT_PRIORITY: libc::c_int = 10;
/// A pulse heard from the box with no frameset of this host's after this long is missed:
/// the pipeline's grouping timeout (a frameset's cameras all delivered or given up on) plus a
/// second for the queues.
const PULSE_MISS_AFTER_NS: i64 = parallax_capture::grouper::DEFAULT_TIMEOUT_NS + 1_000_000_000;
/// A rejoining host fires only triggers at least this far ahead: it needs a settled offset
/// estimate and a started recording first.
const REJOIN_LEAD_NS: i64 = 300_000_000;

/// The host's clock as the studio sees it: `CLOCK_MONOTONIC` plus a simulated offset (0 on a
/// real host; studio tests and the bench run several "hosts" on one machine and give each its
/// own offset, and step it, through this).
#[derive(Clone, Debug, Default)]
pub struct HostClock(Arc<AtomicI64>);

impl HostClock {
    pub fn with_offset(offset_ns: i64) -> HostClock {
        HostClock(Arc::new(AtomicI64::new(offset_ns)))
    }
    pub fn now_ns(&self) -> i64 {
        host_mono_now_ns() + self.0.load(Ordering::Relaxed)
    }
    /// Steps the simulated clock by `ns`.
    pub fn step(&self, ns: i64) {
        self.0.fetch_add(ns, Ordering::Relaxed);
    }
    pub fn offset_ns(&self) -> i64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// Who this host is.
#[derive(Clone, Debug)]
pub struct HostConfig {
    pub url: String,
    pub studio: String,
    pub host: String,
    pub clock: HostClock,
    /// The studio's trigger box: where its pulses go (the pipeline follows the box, see
    /// [`crate::capture::registry::BoxFollow`]); `None` for studio software triggers.
    pub pulses: Option<PulseFeed>,
}

/// The running part.
struct Part {
    session_id: String,
    part: u32,
    dir: PathBuf,
    log: std::fs::File,
    /// `studio-clock.jsonl`: rig clock ↔ host clock ↔ studio offset, for merging by time.
    clock_log: std::fs::File,
    records: Vec<TriggerRecord>,
    pending: VecDeque<(u64, i64)>,
    state: PartState,
    /// Lateness of the latest fired triggers (ns, at most [`proto::RECENT_LATENESS`]) and the
    /// count of this part's triggers fired later than the rig's sync tolerance.
    late_recent: VecDeque<i64>,
    late_beyond_tolerance: u64,
}

impl Part {
    fn host_part(&self, host: &str, cameras: &[String], framesets_written: u64) -> HostPart {
        HostPart {
            host: host.to_string(),
            part: self.part,
            cameras: cameras.to_vec(),
            dir: self.dir.display().to_string(),
            state: self.state,
            framesets_written,
        }
    }
}

struct Shared {
    cfg: HostConfig,
    app: Arc<AppState>,
    cameras: Vec<String>,
    estimator: Mutex<OffsetEstimator>,
    part: Mutex<Option<Part>>,
    /// Triggers this process fired through the pipeline = the next trigger's sequence.
    fired: AtomicU64,
    stop: AtomicBool,
    /// Bumped when the part changes, so the heartbeat re-puts it at once.
    part_version: AtomicU64,
    /// The local ptp4l's last answer, and whether the last clock sample came from PTP.
    ptp: Mutex<Option<parallax_studio::ptp::PtpStatus>>,
    clock_from_ptp: AtomicBool,
    /// Trigger-box studios: the box's pulses heard and accounted.
    box_track: Mutex<BoxTrack>,
    /// The firing thread runs at real-time priority ([`FIRE_RT_PRIORITY`]).
    fire_realtime: AtomicBool,
}

/// The box's pulses as this host heard them and what its pipeline made of them.
#[derive(Default)]
struct BoxTrack {
    /// Cursor into [`crate::capture::pipeline::Pipeline::emitted_triggers`].
    cursor: u64,
    /// Pulses heard and not yet accounted: sequence → host monotonic time heard.
    pending: BTreeMap<u64, i64>,
    status: BoxPulses,
}

impl BoxTrack {
    fn miss(&mut self, seq: u64) {
        self.status.missed += 1;
        self.status.missed_recent.push(seq);
        if self.status.missed_recent.len() > RECENT_MISSES {
            self.status.missed_recent.remove(0);
        }
    }

    /// Pulse `seq` heard at `now_ns`; a gap since the last one heard is missed.
    fn heard(&mut self, seq: u64, now_ns: i64) {
        if let Some(last) = self.status.last_heard {
            if seq > last + 1 {
                // Never heard (the engine lost them, or this host was away): missed.
                for s in last + 1..seq {
                    self.miss(s);
                }
            }
        }
        self.status.last_heard = Some(seq);
        self.pending.insert(seq, now_ns);
    }

    /// Accounts the framesets emitted since the last call, then the pulses heard too long
    /// ago to still get one.
    fn account(&mut self, emitted: &[(u64, bool)], now_ns: i64) {
        for &(seq, complete) in emitted {
            if self.pending.remove(&seq).is_none() {
                continue; // from before this count, or already given up on
            }
            if complete {
                self.status.seen += 1;
                self.status.last_seen = self.status.last_seen.max(Some(seq));
            } else {
                self.miss(seq);
            }
        }
        let expired: Vec<u64> = self
            .pending
            .iter()
            .filter(|&(_, &t)| now_ns - t > PULSE_MISS_AFTER_NS)
            .map(|(&q, _)| q)
            .collect();
        for q in expired {
            self.pending.remove(&q);
            self.miss(q);
        }
    }

    /// A new count (a part starts): what was heard before belongs to no part.
    fn restart(&mut self) {
        self.pending.clear();
        self.status = BoxPulses {
            last_heard: self.status.last_heard,
            last_seen: self.status.last_seen,
            ..Default::default()
        };
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A running host agent.
pub struct HostAgent {
    shared: Arc<Shared>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    firing: Option<std::thread::JoinHandle<()>>,
    kv: async_nats::jetstream::kv::Store,
}

impl HostAgent {
    /// Connects, starts the tasks, and rejoins a session the key-value store says is active.
    /// The pipeline must be in manual-trigger mode (the studio fires it), or, with
    /// `cfg.pulses`, follow the studio's trigger box.
    pub async fn start(cfg: HostConfig, app: Arc<AppState>) -> anyhow::Result<HostAgent> {
        if !parallax_studio::valid_id(&cfg.host) || !parallax_studio::valid_id(&cfg.studio) {
            bail!(
                "host id `{}` / studio id `{}`: want 1-64 of [A-Za-z0-9_-]",
                cfg.host,
                cfg.studio
            );
        }
        let client = super::connect(&cfg.url, &format!("parallax-host-{}", cfg.host)).await?;
        let js = async_nats::jetstream::new(client.clone());
        let kv = super::bucket(&js, &cfg.studio).await?;
        let cameras = app
            .pipeline
            .rig()
            .cameras
            .iter()
            .map(|c| c.id.clone())
            .collect();
        let shared = Arc::new(Shared {
            cfg: cfg.clone(),
            app,
            cameras,
            estimator: Mutex::new(OffsetEstimator::new()),
            part: Mutex::new(None),
            fired: AtomicU64::new(0),
            stop: AtomicBool::new(false),
            part_version: AtomicU64::new(0),
            ptp: Mutex::new(None),
            clock_from_ptp: AtomicBool::new(false),
            box_track: Mutex::new(BoxTrack::default()),
            fire_realtime: AtomicBool::new(false),
        });
        let mut tasks = Vec::new();
        tasks.push(tokio::spawn(clock_task(shared.clone(), client.clone())));
        let sub = client
            .subscribe(proto::ctl_subject(&cfg.studio, &cfg.host))
            .await
            .context("subscribing to the host's control subject")?;
        tasks.push(tokio::spawn(ctl_task(shared.clone(), client.clone(), sub)));
        if cfg.pulses.is_some() {
            let pulses = client
                .subscribe(proto::pulse_subject(&cfg.studio))
                .await
                .context("subscribing to the trigger box's pulses")?;
            tasks.push(tokio::spawn(pulse_task(shared.clone(), pulses)));
        }
        tasks.push(tokio::spawn(heartbeat_task(
            shared.clone(),
            client.clone(),
            kv.clone(),
        )));
        let fs = shared.clone();
        let firing = std::thread::Builder::new()
            .name(format!("studio-fire-{}", cfg.host))
            .spawn(move || firing_loop(fs))
            .context("starting the firing thread")?;
        let agent = HostAgent {
            shared,
            tasks,
            firing: Some(firing),
            kv,
        };
        if let Err(e) = agent.rejoin().await {
            tracing::warn!("host {}: not rejoining the active session: {e:#}", cfg.host);
        }
        Ok(agent)
    }

    /// Rejoins the active session, if any, as a new part.
    async fn rejoin(&self) -> anyhow::Result<()> {
        let Ok(Some(bytes)) = self.kv.get(proto::KV_ACTIVE).await else {
            return Ok(());
        };
        let Ok(active) = serde_json::from_slice::<Active>(&bytes) else {
            tracing::warn!("key-value `active` does not parse; not rejoining");
            return Ok(());
        };
        let prefix = format!(
            "{}{}.",
            proto::kv_part_prefix(&active.session_id),
            self.shared.cfg.host
        );
        let mut parts = 0u32;
        if let Ok(mut keys) = self.kv.keys().await {
            while let Some(Ok(k)) = keys.next().await {
                if let Some(n) = k.strip_prefix(&prefix).and_then(|n| n.parse::<u32>().ok()) {
                    parts = parts.max(n + 1);
                }
            }
        }
        // Wait for a settled clock (the triggers still ahead are timed by it).
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        while !lock(&self.shared.estimator)
            .estimate()
            .is_some_and(|e| e.settled)
        {
            if std::time::Instant::now() > deadline {
                bail!(
                    "rejoining `{}`: no settled clock estimate after 5 s (is the studio running?)",
                    active.session_id
                );
            }
            tokio::time::sleep(PING_PERIOD).await;
        }
        let est = lock(&self.shared.estimator)
            .estimate()
            .map_or(0, |e| e.offset_ns);
        let studio_now = self.shared.cfg.clock.now_ns() - est;
        let ahead: Vec<(u64, i64)> = active
            .schedules
            .iter()
            .filter(|_| self.shared.cfg.pulses.is_none())
            .flat_map(|s| s.seqs().filter_map(move |q| s.time_of(q).map(|t| (q, t))))
            .filter(|&(_, t)| t > studio_now + REJOIN_LEAD_NS)
            .collect();
        tracing::info!(
            "host {} rejoins session {} as part {parts}: {} triggers ahead",
            self.shared.cfg.host,
            active.session_id,
            ahead.len()
        );
        let sh = self.shared.clone();
        tokio::task::spawn_blocking(move || {
            start_part(&sh, &active.session_id, active.kind, parts, ahead)
        })
        .await??;
        Ok(())
    }

    /// Stops firing, finishes a running part (state stopped) and ends the tasks.
    pub async fn shutdown(mut self) {
        let sh = self.shared.clone();
        let _ = tokio::task::spawn_blocking(move || stop_part(&sh)).await;
        let _ = put_part(&self.shared, &self.kv).await;
        self.shared.stop.store(true, Ordering::SeqCst);
        for t in &self.tasks {
            t.abort();
        }
        if let Some(f) = self.firing.take() {
            let _ = f.join();
        }
    }

    pub fn clock(&self) -> &HostClock {
        &self.shared.cfg.clock
    }
}

impl Drop for HostAgent {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        for t in &self.tasks {
            t.abort();
        }
    }
}

fn part_dir_name(session_id: &str, part: u32) -> String {
    if part == 0 {
        session_id.to_string()
    } else {
        format!("{session_id}.p{part}")
    }
}

/// Starts recording part `part` of `session_id` and queues `triggers`.
fn start_part(
    sh: &Shared,
    session_id: &str,
    kind: SessionKind,
    part: u32,
    triggers: Vec<(u64, i64)>,
) -> anyhow::Result<HostPart> {
    let mut cur = lock(&sh.part);
    if let Some(p) = cur.as_ref().filter(|p| p.state == PartState::Recording) {
        if p.session_id == session_id {
            // A repeated start (the studio retried): same part.
            return Ok(p.host_part(&sh.cfg.host, &sh.cameras, 0));
        }
        bail!(
            "host `{}` is recording session `{}`",
            sh.cfg.host,
            p.session_id
        );
    }
    let opts = SessionOptions {
        id: Some(part_dir_name(session_id, part)),
        kind,
        ..Default::default()
    };
    let rec = sh.app.pipeline.start_recording(&opts)?;
    let dir = std::fs::canonicalize(&rec.dir).unwrap_or_else(|_| PathBuf::from(&rec.dir));
    let log_path = dir.join(TRIGGERS_FILE);
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let clock_path = dir.join(CLOCK_FILE);
    let clock_log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&clock_path)
        .with_context(|| format!("creating {}", clock_path.display()))?;
    let p = Part {
        session_id: session_id.to_string(),
        part,
        dir,
        log,
        clock_log,
        records: Vec::new(),
        pending: triggers.into_iter().collect(),
        state: PartState::Recording,
        late_recent: VecDeque::new(),
        late_beyond_tolerance: 0,
    };
    let hp = p.host_part(&sh.cfg.host, &sh.cameras, 0);
    *cur = Some(p);
    lock(&sh.box_track).restart();
    sh.part_version.fetch_add(1, Ordering::SeqCst);
    Ok(hp)
}

fn stop_part(sh: &Shared) -> anyhow::Result<Option<HostPart>> {
    let mut cur = lock(&sh.part);
    let Some(p) = cur.as_mut().filter(|p| p.state == PartState::Recording) else {
        return Ok(None);
    };
    p.pending.clear();
    p.state = PartState::Stopped;
    let summary = sh.app.pipeline.stop_recording()?;
    sh.part_version.fetch_add(1, Ordering::SeqCst);
    Ok(Some(p.host_part(
        &sh.cfg.host,
        &sh.cameras,
        summary.framesets_written,
    )))
}

fn handle(sh: &Shared, cmd: Command) -> anyhow::Result<Option<HostPart>> {
    match cmd {
        Command::Ping => Ok(None),
        Command::Start {
            session_id,
            kind,
            schedule,
        } => {
            if !lock(&sh.estimator).estimate().is_some_and(|e| e.settled) {
                bail!(
                    "host `{}`: clock offset not settled yet (round trips to the studio clock)",
                    sh.cfg.host
                );
            }
            if schedule.is_some() && sh.cfg.pulses.is_some() {
                bail!(
                    "host `{}` follows the studio's trigger box: it fires no studio triggers",
                    sh.cfg.host
                );
            }
            let triggers = schedule.map(|s| schedule_times(&s)).unwrap_or_default();
            start_part(sh, &session_id, kind, 0, triggers).map(Some)
        }
        Command::Fire {
            session_id,
            schedule,
        } => {
            if sh.cfg.pulses.is_some() {
                bail!(
                    "host `{}` follows the studio's trigger box: it fires no studio triggers",
                    sh.cfg.host
                );
            }
            let mut cur = lock(&sh.part);
            let Some(p) = cur
                .as_mut()
                .filter(|p| p.state == PartState::Recording && p.session_id == session_id)
            else {
                bail!("host `{}` is not recording `{session_id}`", sh.cfg.host);
            };
            p.pending.extend(schedule_times(&schedule));
            Ok(None)
        }
        Command::Stop { session_id } => {
            let same = lock(&sh.part)
                .as_ref()
                .is_some_and(|p| p.session_id == session_id);
            if !same {
                bail!("host `{}` has no part of `{session_id}`", sh.cfg.host);
            }
            stop_part(sh)
        }
    }
}

fn schedule_times(s: &TriggerSchedule) -> Vec<(u64, i64)> {
    s.seqs()
        .filter_map(|q| s.time_of(q).map(|t| (q, t)))
        .collect()
}

async fn ctl_task(sh: Arc<Shared>, client: async_nats::Client, mut sub: async_nats::Subscriber) {
    while let Some(msg) = sub.next().await {
        let Some(reply_to) = msg.reply.clone() else {
            continue;
        };
        let result = match serde_json::from_slice::<Command>(&msg.payload) {
            Err(e) => Err(anyhow::anyhow!("bad command: {e}")),
            Ok(Command::Ping) => Ok(None),
            Ok(cmd) => {
                let s = sh.clone();
                match tokio::task::spawn_blocking(move || handle(&s, cmd)).await {
                    Ok(r) => r,
                    Err(e) => Err(anyhow::anyhow!("{e}")),
                }
            }
        };
        let reply = match result {
            Ok(part) => Reply {
                host: sh.cfg.host.clone(),
                ok: true,
                error: None,
                host_ns: sh.cfg.clock.now_ns(),
                part,
            },
            Err(e) => Reply {
                host: sh.cfg.host.clone(),
                ok: false,
                error: Some(format!("{e:#}")),
                host_ns: sh.cfg.clock.now_ns(),
                part: None,
            },
        };
        let body = serde_json::to_vec(&reply).unwrap_or_default();
        if let Err(e) = client.publish(reply_to, body.into()).await {
            tracing::warn!("host {}: reply not sent: {e}", sh.cfg.host);
        }
    }
}

async fn clock_task(sh: Arc<Shared>, client: async_nats::Client) {
    let subject = proto::clock_subject(&sh.cfg.studio);
    let ptp = super::spawn_ptp_reader();
    let mut tick = tokio::time::interval(PING_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let Some((rt, reply)) = round_trip(&client, &subject, &sh.cfg.clock).await else {
            continue;
        };
        let local_recv_ns = rt.local_recv_ns;
        *lock(&sh.ptp) = lock(&ptp).clone();
        let from_ptp = reply.ptp.as_ref().and_then(|studio| {
            let local = super::ptp_side(&ptp, local_recv_ns)?;
            parallax_studio::ptp::ptp_offset(&local, studio)
        });
        let step = {
            let mut e = lock(&sh.estimator);
            let mut step = e.add(rt);
            // Both sources in one minimum filter: PTP's bound (µs) wins over a round trip's
            // whenever both follow one grandmaster.
            if let Some((offset, bound)) = from_ptp {
                let ptp_step = e.add(parallax_studio::ptp::as_round_trip(
                    local_recv_ns,
                    offset,
                    bound,
                ));
                step = step.or(ptp_step);
            }
            step
        };
        sh.clock_from_ptp
            .store(from_ptp.is_some(), Ordering::SeqCst);
        if let Some(step) = step {
            tracing::warn!(
                "host {}: clock stepped by {} µs against the studio clock",
                sh.cfg.host,
                step.step_ns / 1000
            );
            mark_suspect(&sh, &step);
        }
    }
}

/// One round trip to the studio clock (`subject`), timed on `clock`; the studio's reply.
pub(crate) async fn round_trip(
    client: &async_nats::Client,
    subject: &str,
    clock: &HostClock,
) -> Option<(RoundTrip, proto::ClockReply)> {
    let local_send_ns = clock.now_ns();
    let msg = client
        .request(subject.to_string(), Vec::<u8>::new().into())
        .await
        .ok()?;
    let local_recv_ns = clock.now_ns();
    let reply = proto::ClockReply::parse(&msg.payload)?;
    Some((
        RoundTrip {
            local_send_ns,
            remote_ns: reply.studio_ns,
            local_recv_ns,
        },
        reply,
    ))
}

/// Why a trigger timed by the offset `step` invalidated is suspect.
fn suspect_reason(step: &ClockStep) -> String {
    format!(
        "clock stepped by {} µs (detected by round trips); triggers fired after the last good \
         estimate were timed by the old offset",
        step.step_ns / 1000
    )
}

/// Re-logs the triggers timed by the offset the step invalidated, marked suspect.
fn mark_suspect(sh: &Shared, step: &ClockStep) {
    let mut cur = lock(&sh.part);
    let Some(p) = cur.as_mut() else { return };
    let why = suspect_reason(step);
    let Part { records, log, .. } = p;
    for r in records
        .iter_mut()
        .filter(|r| r.fired_local_ns > step.after_local_ns)
    {
        r.suspect = Some(why.clone());
        if let Err(e) = append_trigger(log, r) {
            tracing::error!("host {}: trigger log: {e}", sh.cfg.host);
        }
    }
}

async fn put_part(sh: &Shared, kv: &async_nats::jetstream::kv::Store) -> anyhow::Result<()> {
    let hp = {
        let cur = lock(&sh.part);
        let Some(p) = cur.as_ref() else {
            return Ok(());
        };
        (
            proto::kv_part(&p.session_id, &sh.cfg.host, p.part),
            p.host_part(&sh.cfg.host, &sh.cameras, 0),
        )
    };
    let written = sh
        .app
        .pipeline
        .status()
        .recording
        .map(|r| r.framesets_written);
    let (key, mut part) = hp;
    if let Some(w) = written {
        part.framesets_written = w;
    }
    kv.put(key, serde_json::to_vec(&part)?.into()).await?;
    Ok(())
}

async fn heartbeat_task(
    sh: Arc<Shared>,
    client: async_nats::Client,
    kv: async_nats::jetstream::kv::Store,
) {
    let subject = proto::status_subject(&sh.cfg.studio, &sh.cfg.host);
    let mut tick = tokio::time::interval(HEARTBEAT);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut beats = 0u64;
    let mut put_version = u64::MAX;
    loop {
        tick.tick().await;
        beats += 1;
        let s = sh.clone();
        let Ok(status) = tokio::task::spawn_blocking(move || {
            log_clock(&s);
            account_pulses(&s);
            host_status(&s)
        })
        .await
        else {
            continue;
        };
        if client
            .publish(
                subject.clone(),
                serde_json::to_vec(&status).unwrap_or_default().into(),
            )
            .await
            .is_err()
        {
            continue;
        }
        let v = sh.part_version.load(Ordering::SeqCst);
        if v != put_version || beats.is_multiple_of(PART_PUT_EVERY) {
            match put_part(&sh, &kv).await {
                Ok(()) => put_version = v,
                Err(e) => tracing::debug!("host {}: part not stored: {e:#}", sh.cfg.host),
            }
        }
    }
}

/// Appends the rig clock, the host clock and the studio offset, read together, to the
/// recording part's clock log: parts merged by studio time (no trigger log) need it, and it
/// costs ~100 bytes per heartbeat.
fn log_clock(sh: &Shared) {
    let Some(est) = lock(&sh.estimator).estimate() else {
        return;
    };
    // The pipeline's rig clock (the rows' `host_mono_ns`), then the host clock.
    let rig_ns = sh.app.pipeline.rig_clock_now_ns();
    let r = ClockRecord {
        rig_ns,
        host_ns: sh.cfg.clock.now_ns(),
        offset_ns: est.offset_ns,
        bound_ns: est.bound_ns,
    };
    let mut cur = lock(&sh.part);
    let Some(p) = cur.as_mut().filter(|p| p.state == PartState::Recording) else {
        return;
    };
    if let Err(e) = append_clock(&mut p.clock_log, &r) {
        tracing::error!("host {}: clock log: {e}", sh.cfg.host);
    }
}

fn host_status(sh: &Shared) -> HostStatus {
    let (clock, steps) = {
        let e = lock(&sh.estimator);
        (e.estimate(), e.steps().to_vec())
    };
    let st = sh.app.pipeline.status();
    let cur = lock(&sh.part);
    HostStatus {
        host: sh.cfg.host.clone(),
        host_ns: sh.cfg.clock.now_ns(),
        clock,
        steps,
        cameras: st.cameras.len(),
        cameras_connected: st.cameras_connected,
        session_id: cur.as_ref().map(|p| p.session_id.clone()),
        part: cur.as_ref().map(|p| p.part),
        framesets_written: st.recording.map_or(0, |r| r.framesets_written),
        triggers_fired: cur.as_ref().map_or(0, |p| p.records.len() as u64),
        last_studio_seq: cur
            .as_ref()
            .and_then(|p| p.records.last().map(|r| r.studio_seq)),
        triggers_pending: cur.as_ref().map_or(0, |p| p.pending.len() as u64),
        ptp: lock(&sh.ptp).clone(),
        clock_source: if sh.clock_from_ptp.load(Ordering::SeqCst) {
            "ptp"
        } else {
            "round_trip"
        }
        .into(),
        box_pulses: sh
            .cfg
            .pulses
            .as_ref()
            .map(|_| lock(&sh.box_track).status.clone()),
        fire_timing: sh.cfg.pulses.is_none().then(|| {
            let mut late: Vec<i64> = cur
                .as_ref()
                .map(|p| p.late_recent.iter().copied().collect())
                .unwrap_or_default();
            FireTiming {
                priority: if sh.fire_realtime.load(Ordering::SeqCst) {
                    "realtime"
                } else {
                    "normal"
                }
                .into(),
                fired: cur.as_ref().map_or(0, |p| p.records.len() as u64),
                late_p50_ns: parallax_studio::quantile(&mut late, 0.5).unwrap_or(0),
                late_max_ns: late.iter().copied().max().unwrap_or(0),
                late_beyond_tolerance: cur.as_ref().map_or(0, |p| p.late_beyond_tolerance),
            }
        }),
    }
}

/// Accounts the framesets the pipeline emitted for the box's pulses (trigger-box studios).
fn account_pulses(sh: &Shared) {
    if sh.cfg.pulses.is_none() {
        return;
    }
    let mut t = lock(&sh.box_track);
    let (next, emitted, _) = sh.app.pipeline.emitted_triggers(t.cursor);
    t.cursor = next;
    t.account(&emitted, host_mono_now_ns());
}

/// Hands each pulse of the studio's trigger box to the pipeline at its time on this host's
/// clock (studio time + this host's offset estimate, less the simulated offset the host clock
/// adds to `CLOCK_MONOTONIC`, which the rig clock runs on).
async fn pulse_task(sh: Arc<Shared>, mut sub: async_nats::Subscriber) {
    let Some(feed) = sh.cfg.pulses.clone() else {
        return;
    };
    let mut unplaced = 0u64;
    while let Some(msg) = sub.next().await {
        let Ok(p) = serde_json::from_slice::<BoxPulse>(&msg.payload) else {
            continue;
        };
        let Some(est) = lock(&sh.estimator).estimate() else {
            // No clock offset yet: the pulse cannot be placed on this host's clock.
            unplaced += 1;
            if unplaced.is_power_of_two() {
                tracing::warn!(
                    "host {}: {unplaced} trigger-box pulses before a clock estimate",
                    sh.cfg.host
                );
            }
            continue;
        };
        let host_mono_ns = p.studio_ns + est.offset_ns - sh.cfg.clock.offset_ns();
        lock(&sh.box_track).heard(p.seq, host_mono_now_ns());
        if !feed.send(FollowedPulse {
            seq: p.seq,
            host_mono_ns,
        }) {
            tracing::warn!(
                "host {}: trigger-box pulse {} not handed to the pipeline (its queue is full)",
                sh.cfg.host,
                p.seq
            );
        }
    }
}

/// Raises the calling thread to [`FIRE_RT_PRIORITY`] (SCHED_FIFO) where the process may,
/// and sets its timer slack to 1 ns (the default 50 µs lets the kernel coalesce its wake-up
/// that late). Whether it runs at real-time priority.
fn firing_thread_scheduling() -> bool {
    // SAFETY: both calls act on the calling thread only, with valid arguments.
    unsafe {
        libc::prctl(
            libc::PR_SET_TIMERSLACK,
            1 as libc::c_ulong,
            0 as libc::c_ulong,
            0 as libc::c_ulong,
            0 as libc::c_ulong,
        );
        let param = libc::sched_param {
            sched_priority: FIRE_RT_PRIORITY,
        };
        libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) == 0
    }
}

/// Sleeps until `CLOCK_MONOTONIC` reads `deadline_ns` (an absolute deadline: time spent
/// before the call is not slept twice, and a late wake-up is the kernel's alone).
fn sleep_until_mono(deadline_ns: i64) {
    let ts = libc::timespec {
        tv_sec: deadline_ns.div_euclid(1_000_000_000) as libc::time_t,
        tv_nsec: deadline_ns.rem_euclid(1_000_000_000) as libc::c_long,
    };
    // SAFETY: `ts` is a valid timespec; the remaining-time pointer may be null with
    // TIMER_ABSTIME. An interrupted sleep (EINTR) returns early; the caller re-checks the time.
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        );
    }
}

/// Fires the queued studio triggers on time (host clock = studio time + offset estimate):
/// sleeps to [`WAKE_MARGIN_NS`] before each, then spins to it without taking a lock (a
/// lock holder preempted meanwhile cannot delay the trigger). A trigger whose wake-up came
/// late anyway fires at once; its log records when it really fired.
fn firing_loop(sh: Arc<Shared>) {
    let realtime = firing_thread_scheduling();
    sh.fire_realtime.store(realtime, Ordering::SeqCst);
    if realtime {
        tracing::info!(
            "host {}: studio triggers fired by a real-time thread (SCHED_FIFO {FIRE_RT_PRIORITY})",
            sh.cfg.host
        );
    } else {
        tracing::info!(
            "host {}: studio triggers fired at normal priority (no permission for SCHED_FIFO:              CAP_SYS_NICE); a loaded machine can make them late, which their log records",
            sh.cfg.host
        );
    }
    let tolerance_ns = sh.app.pipeline.rig().sync_tolerance_ns;
    while !sh.stop.load(Ordering::SeqCst) {
        let next = lock(&sh.part)
            .as_ref()
            .filter(|p| p.state == PartState::Recording)
            .and_then(|p| p.pending.front().copied());
        let Some((seq, studio_ns)) = next else {
            std::thread::sleep(IDLE_POLL);
            continue;
        };
        let Some(offset_ns) = lock(&sh.estimator).estimate().map(|e| e.offset_ns) else {
            std::thread::sleep(IDLE_POLL);
            continue;
        };
        let target = studio_ns + offset_ns;
        // The host clock is CLOCK_MONOTONIC plus its (simulated) offset.
        let deadline_mono_ns = target - sh.cfg.clock.offset_ns();
        let wait = deadline_mono_ns - host_mono_now_ns();
        if wait > MAX_NAP_NS + WAKE_MARGIN_NS {
            // Far ahead: nap, then look again (a stop or a better estimate is seen).
            sleep_until_mono(host_mono_now_ns() + MAX_NAP_NS);
            continue;
        }
        if wait > WAKE_MARGIN_NS {
            sleep_until_mono(deadline_mono_ns - WAKE_MARGIN_NS);
        }
        while sh.cfg.clock.now_ns() < target {
            std::hint::spin_loop();
        }
        let fired_local_ns = sh.cfg.clock.now_ns();
        let fired = sh.app.pipeline.trigger(1);
        let late_ns = fired_local_ns - target;
        let mut cur = lock(&sh.part);
        let Some(p) = cur.as_mut() else { continue };
        if p.pending.front() != Some(&(seq, studio_ns)) {
            continue; // stopped or replaced meanwhile
        }
        p.pending.pop_front();
        match fired {
            Ok(()) => {
                let local_seq = sh.fired.fetch_add(1, Ordering::SeqCst);
                // A step confirmed while this trigger waited: its offset was read before it,
                // and `mark_suspect` ran before this record existed, so flag it here. (A step
                // confirmed after this point finds the record in `p.records`.)
                let suspect = {
                    let e = lock(&sh.estimator);
                    let now = e.estimate().map_or(offset_ns, |est| est.offset_ns);
                    e.steps()
                        .iter()
                        .rev()
                        .find(|st| st.after_local_ns < fired_local_ns)
                        .filter(|st| (now - offset_ns).abs() > st.step_ns.abs() / 2)
                        .map(suspect_reason)
                };
                let r = TriggerRecord {
                    studio_seq: seq,
                    local_seq,
                    studio_ns,
                    fired_local_ns,
                    offset_ns,
                    suspect,
                };
                if let Err(e) = append_trigger(&mut p.log, &r) {
                    tracing::error!("host {}: trigger log: {e}", sh.cfg.host);
                }
                p.records.push(r);
                if p.late_recent.len() == proto::RECENT_LATENESS {
                    p.late_recent.pop_front();
                }
                p.late_recent.push_back(late_ns);
                if late_ns > tolerance_ns {
                    p.late_beyond_tolerance += 1;
                    if p.late_beyond_tolerance.is_power_of_two() {
                        tracing::warn!(
                            "host {}: studio trigger {seq} fired {} µs late, beyond the sync \
                             tolerance {} µs ({} so far in this part; the merge flags such \
                             framesets when the hosts' spread exceeds it)",
                            sh.cfg.host,
                            late_ns / 1000,
                            tolerance_ns / 1000,
                            p.late_beyond_tolerance
                        );
                    }
                }
            }
            Err(e) => tracing::warn!(
                "host {}: studio trigger {seq} not fired: {e:#}",
                sh.cfg.host
            ),
        }
    }
}
