//! The studio coordinator: serves the studio clock, starts and stops sessions on every host
//! at one time, fans out "fire at t" schedules, and keeps one view of the hosts (online, clock
//! offset and steps, frames written, outages) — the studio manifest in the key-value store and
//! over its own HTTP API (the daemon's Host/Origin/content-type rules and bearer token).

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context};
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::StreamExt;
use parallax_core::time::host_mono_now_ns;
use parallax_studio::manifest::{HostPart, Outage, StudioManifest, TriggerSchedule};
use parallax_studio::{StudioFile, StudioSync};
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::proto::{self, Active, Command, HostStatus, Reply};
use crate::record::SessionKind;

/// A host is counted away after this long without a heartbeat: five missed beats
/// ([`super::host::HEARTBEAT`] = 200 ms), so one late beat on a loaded host is not an outage.
pub const HOST_LOST_AFTER_NS: i64 = 1_000_000_000;
/// How often the coordinator looks for lost hosts.
const MONITOR_PERIOD: Duration = Duration::from_millis(100);
/// Lead from "start" to the first scheduled trigger: the start request must reach every host
/// and each must create its session folder first (tens of ms), with room for a slow disk.
pub const START_LEAD_NS: i64 = 500_000_000;

/// The studio clock: the coordinator's `CLOCK_MONOTONIC`.
pub fn studio_now_ns() -> i64 {
    host_mono_now_ns()
}

/// One host in the studio view.
#[derive(Clone, Debug, Serialize)]
pub struct HostView {
    pub host: String,
    pub online: bool,
    /// Since the last heartbeat, ms.
    pub last_seen_ms: Option<f64>,
    pub status: Option<HostStatus>,
    pub outages: Vec<Outage>,
    /// Trigger-box studios: the last pulse of which the host has every camera's frame.
    pub last_pulse: Option<u64>,
    /// Trigger-box studios: pulses the host missed in the current part (see
    /// [`super::proto::BoxPulses`]).
    pub pulses_missed: Option<u64>,
}

/// The studio view (`GET /status`).
#[derive(Clone, Debug, Serialize)]
pub struct StudioView {
    pub studio: String,
    pub session: Option<Active>,
    pub hosts: Vec<HostView>,
    /// Hosts online and recording the active session.
    pub hosts_recording: usize,
    /// Studio triggers the active session has fired so far (scheduled time passed).
    pub triggers_due: u64,
}

#[derive(Default)]
struct HostTrack {
    last: Option<HostStatus>,
    last_seen_ns: Option<i64>,
    outages: Vec<Outage>,
}

struct Inner {
    studio: StudioFile,
    client: async_nats::Client,
    kv: async_nats::jetstream::kv::Store,
    hosts: Mutex<BTreeMap<String, HostTrack>>,
    active: Mutex<Option<Active>>,
}

/// A running coordinator.
#[derive(Clone)]
pub struct Studio {
    inner: Arc<Inner>,
}

/// One host's answer to one command, with its round trip.
#[derive(Clone, Debug, Serialize)]
pub struct HostAnswer {
    pub host: String,
    pub latency_ns: i64,
    pub reply: Result<Reply, String>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Studio {
    /// Connects and starts serving the clock and collecting heartbeats.
    pub async fn start(url: &str, studio: StudioFile) -> anyhow::Result<Studio> {
        let client = super::connect(url, &format!("parallax-studio-{}", studio.id)).await?;
        let js = async_nats::jetstream::new(client.clone());
        let kv = super::bucket(&js, &studio.id).await?;
        let active = match kv.get(proto::KV_ACTIVE).await {
            Ok(Some(b)) => serde_json::from_slice(&b).ok(),
            _ => None,
        };
        let hosts = studio
            .hosts
            .iter()
            .map(|h| (h.id.clone(), HostTrack::default()))
            .collect();
        let inner = Arc::new(Inner {
            studio,
            client: client.clone(),
            kv,
            hosts: Mutex::new(hosts),
            active: Mutex::new(active),
        });
        let mut clock = client
            .subscribe(proto::clock_subject(&inner.studio.id))
            .await
            .context("subscribing to the clock subject")?;
        let c = client.clone();
        let ptp = super::spawn_ptp_reader();
        tokio::spawn(async move {
            while let Some(msg) = clock.next().await {
                if let Some(r) = msg.reply {
                    let studio_ns = studio_now_ns();
                    let reply = proto::ClockReply {
                        studio_ns,
                        ptp: super::ptp_side(&ptp, studio_ns),
                    };
                    let body = serde_json::to_vec(&reply).unwrap_or_default();
                    let _ = c.publish(r, body.into()).await;
                }
            }
        });
        let mut status = client
            .subscribe(proto::status_wildcard(&inner.studio.id))
            .await
            .context("subscribing to host status")?;
        let i = inner.clone();
        tokio::spawn(async move {
            while let Some(msg) = status.next().await {
                let Ok(s) = serde_json::from_slice::<HostStatus>(&msg.payload) else {
                    continue;
                };
                let now = studio_now_ns();
                let mut hosts = lock(&i.hosts);
                let Some(t) = hosts.get_mut(&s.host) else {
                    continue; // not a host of this studio
                };
                if let Some(o) = t.outages.last_mut().filter(|o| o.to_studio_ns.is_none()) {
                    o.to_studio_ns = Some(now);
                }
                t.last_seen_ns = Some(now);
                t.last = Some(s);
            }
        });
        let i = inner.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(MONITOR_PERIOD);
            loop {
                tick.tick().await;
                let now = studio_now_ns();
                let mut hosts = lock(&i.hosts);
                for t in hosts.values_mut() {
                    let Some(seen) = t.last_seen_ns else { continue };
                    let open = t.outages.last().is_some_and(|o| o.to_studio_ns.is_none());
                    if !open && now - seen > HOST_LOST_AFTER_NS {
                        t.outages.push(Outage {
                            from_studio_ns: seen,
                            to_studio_ns: None,
                            reason: format!(
                                "no heartbeat for {} ms (host down, or the engine unreachable)",
                                HOST_LOST_AFTER_NS / 1_000_000
                            ),
                        });
                    }
                }
            }
        });
        Ok(Studio { inner })
    }

    pub fn studio(&self) -> &StudioFile {
        &self.inner.studio
    }

    /// Sends `cmd` to every host at once; answers in studio host order.
    pub async fn broadcast(&self, cmd: &Command) -> Vec<HostAnswer> {
        let body: Vec<u8> = serde_json::to_vec(cmd).unwrap_or_default();
        let futs = self.inner.studio.hosts.iter().map(|h| {
            let client = self.inner.client.clone();
            let subject = proto::ctl_subject(&self.inner.studio.id, &h.id);
            let body = body.clone();
            let host = h.id.clone();
            async move {
                let t0 = studio_now_ns();
                let r = client.request(subject, body.into()).await;
                let latency_ns = studio_now_ns() - t0;
                let reply = match r {
                    Err(e) => Err(format!("no answer: {e}")),
                    Ok(m) => serde_json::from_slice::<Reply>(&m.payload)
                        .map_err(|e| format!("bad reply: {e}")),
                };
                HostAnswer {
                    host,
                    latency_ns,
                    reply,
                }
            }
        });
        futures_util::future::join_all(futs).await
    }

    /// Waits until every host has a settled clock estimate (at most `timeout`).
    pub async fn wait_settled(&self, timeout: Duration) -> anyhow::Result<()> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let missing: Vec<String> = {
                let hosts = lock(&self.inner.hosts);
                hosts
                    .iter()
                    .filter(|(_, t)| {
                        !t.last
                            .as_ref()
                            .and_then(|s| s.clock)
                            .is_some_and(|c| c.settled)
                    })
                    .map(|(h, _)| h.clone())
                    .collect()
            };
            if missing.is_empty() {
                return Ok(());
            }
            if tokio::time::Instant::now() > deadline {
                bail!(
                    "hosts without a settled clock after {:?}: {}",
                    timeout,
                    missing.join(", ")
                );
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Starts `session_id` on every host with `triggers` software triggers every `period_ns`
    /// from [`START_LEAD_NS`] ahead. Fails (and stops the hosts that started) unless every
    /// host starts.
    pub async fn start_session(
        &self,
        session_id: &str,
        kind: SessionKind,
        triggers: u64,
        period_ns: i64,
    ) -> anyhow::Result<(Active, Vec<HostAnswer>)> {
        if !parallax_studio::valid_id(session_id) {
            bail!("session id `{session_id}`: want 1-64 of [A-Za-z0-9_-]");
        }
        if period_ns <= 0 && triggers > 0 {
            bail!("trigger period must be positive");
        }
        if triggers > 0 && self.inner.studio.sync == StudioSync::TriggerBox {
            bail!(
                "studio `{}` is paced by its trigger box (sync = \"trigger-box\"): start without \
                 software triggers",
                self.inner.studio.id
            );
        }
        if let Some(a) = lock(&self.inner.active).as_ref() {
            bail!("session `{}` is running; stop it first", a.session_id);
        }
        let schedule = (triggers > 0).then(|| TriggerSchedule {
            first_seq: 0,
            t0_studio_ns: studio_now_ns() + START_LEAD_NS,
            period_ns,
            count: triggers,
        });
        let active = Active {
            session_id: session_id.to_string(),
            kind,
            schedules: schedule.into_iter().collect(),
        };
        let answers = self
            .broadcast(&Command::Start {
                session_id: session_id.to_string(),
                kind,
                schedule,
            })
            .await;
        let failed: Vec<String> = answers
            .iter()
            .filter_map(|a| match &a.reply {
                Ok(r) if r.ok => None,
                Ok(r) => Some(format!(
                    "{}: {}",
                    a.host,
                    r.error.clone().unwrap_or_default()
                )),
                Err(e) => Some(format!("{}: {e}", a.host)),
            })
            .collect();
        if !failed.is_empty() {
            let _ = self
                .broadcast(&Command::Stop {
                    session_id: session_id.to_string(),
                })
                .await;
            bail!("session `{session_id}` not started: {}", failed.join("; "));
        }
        let mut m =
            StudioManifest::new(&self.inner.studio.id, session_id, &self.inner.studio.rig.id);
        m.schedule = schedule;
        for a in &answers {
            if let Ok(Reply { part: Some(p), .. }) = &a.reply {
                m.upsert_part(p.clone());
            }
        }
        for t in lock(&self.inner.hosts).values_mut() {
            t.outages.clear();
        }
        self.inner
            .kv
            .put(proto::KV_ACTIVE, serde_json::to_vec(&active)?.into())
            .await
            .context("storing the active session")?;
        self.store_manifest(&m).await?;
        *lock(&self.inner.active) = Some(active.clone());
        Ok((active, answers))
    }

    /// Adds software triggers to the running session: `count` every `period_ns` from studio
    /// time `t0_studio_ns` ("fire at t"; each host converts to its own clock).
    pub async fn fire(
        &self,
        t0_studio_ns: i64,
        period_ns: i64,
        count: u64,
    ) -> anyhow::Result<Vec<HostAnswer>> {
        if self.inner.studio.sync == StudioSync::TriggerBox {
            bail!(
                "studio `{}` is paced by its trigger box: it fires no software triggers",
                self.inner.studio.id
            );
        }
        let mut guard = lock(&self.inner.active).clone();
        let Some(active) = guard.as_mut() else {
            bail!("no session is running");
        };
        let first_seq = active
            .schedules
            .iter()
            .map(|s| s.first_seq + s.count)
            .max()
            .unwrap_or(0);
        let schedule = TriggerSchedule {
            first_seq,
            t0_studio_ns,
            period_ns,
            count,
        };
        active.schedules.push(schedule);
        let answers = self
            .broadcast(&Command::Fire {
                session_id: active.session_id.clone(),
                schedule,
            })
            .await;
        self.inner
            .kv
            .put(proto::KV_ACTIVE, serde_json::to_vec(&*active)?.into())
            .await?;
        *lock(&self.inner.active) = guard;
        Ok(answers)
    }

    /// Stops the session on every host; returns the studio manifest (also stored).
    pub async fn stop_session(&self) -> anyhow::Result<(StudioManifest, Vec<HostAnswer>)> {
        let Some(active) = lock(&self.inner.active).clone() else {
            bail!("no session is running");
        };
        let answers = self
            .broadcast(&Command::Stop {
                session_id: active.session_id.clone(),
            })
            .await;
        let _ = self.inner.kv.delete(proto::KV_ACTIVE).await;
        *lock(&self.inner.active) = None;
        let mut m = self.manifest(&active.session_id).await?;
        m.schedule = merge_schedules(&active.schedules);
        for a in &answers {
            if let Ok(Reply { part: Some(p), .. }) = &a.reply {
                m.upsert_part(p.clone());
            }
        }
        self.store_manifest(&m).await?;
        Ok((m, answers))
    }

    /// The studio manifest of `session_id` from the key-value store: the stored one, every
    /// part the hosts put since, and the outages seen.
    pub async fn manifest(&self, session_id: &str) -> anyhow::Result<StudioManifest> {
        let mut m = read_manifest(&self.inner.kv, &self.inner.studio, session_id).await?;
        for (h, t) in lock(&self.inner.hosts).iter() {
            if !t.outages.is_empty() {
                m.outages.insert(h.clone(), t.outages.clone());
            }
        }
        Ok(m)
    }

    async fn store_manifest(&self, m: &StudioManifest) -> anyhow::Result<()> {
        self.inner
            .kv
            .put(format!("session.{}", m.session_id), m.to_json().into())
            .await
            .context("storing the studio manifest")?;
        Ok(())
    }

    /// The one view of the studio.
    pub fn view(&self) -> StudioView {
        let now = studio_now_ns();
        let session = lock(&self.inner.active).clone();
        let hosts: Vec<HostView> = lock(&self.inner.hosts)
            .iter()
            .map(|(h, t)| HostView {
                host: h.clone(),
                online: t
                    .last_seen_ns
                    .is_some_and(|s| now - s <= HOST_LOST_AFTER_NS),
                last_seen_ms: t.last_seen_ns.map(|s| (now - s) as f64 * 1e-6),
                status: t.last.clone(),
                outages: t.outages.clone(),
                last_pulse: t
                    .last
                    .as_ref()
                    .and_then(|s| s.box_pulses.as_ref())
                    .and_then(|b| b.last_seen),
                pulses_missed: t
                    .last
                    .as_ref()
                    .and_then(|s| s.box_pulses.as_ref())
                    .map(|b| b.missed),
            })
            .collect();
        let hosts_recording = hosts
            .iter()
            .filter(|h| {
                h.online
                    && session.as_ref().is_some_and(|a| {
                        h.status.as_ref().and_then(|s| s.session_id.as_deref())
                            == Some(a.session_id.as_str())
                    })
            })
            .count();
        let triggers_due = session.as_ref().map_or(0, |a| {
            a.schedules
                .iter()
                .map(|s| {
                    s.seqs()
                        .filter(|&q| s.time_of(q).is_some_and(|t| t <= now))
                        .count() as u64
                })
                .sum()
        });
        StudioView {
            studio: self.inner.studio.id.clone(),
            session,
            hosts,
            hosts_recording,
            triggers_due,
        }
    }
}

/// The studio manifest of `session_id` as the key-value store holds it (the coordinator's
/// last store, updated with every part the hosts put since).
pub async fn read_manifest(
    kv: &async_nats::jetstream::kv::Store,
    studio: &StudioFile,
    session_id: &str,
) -> anyhow::Result<StudioManifest> {
    let key = format!("session.{session_id}");
    let mut m = match kv.get(&key).await {
        Ok(Some(b)) => StudioManifest::from_json(&b, &key)?,
        _ => StudioManifest::new(&studio.id, session_id, &studio.rig.id),
    };
    let prefix = proto::kv_part_prefix(session_id);
    let mut keys = kv.keys().await.context("listing parts")?;
    let mut names = Vec::new();
    while let Some(k) = keys.next().await {
        if let Ok(k) = k {
            if k.starts_with(&prefix) {
                names.push(k);
            }
        }
    }
    for k in names {
        if let Ok(Some(b)) = kv.get(&k).await {
            if let Ok(p) = serde_json::from_slice::<HostPart>(&b) {
                m.upsert_part(p);
            }
        }
    }
    if m.parts.is_empty() && m.schedule.is_none() {
        bail!("session `{session_id}`: nothing in the studio's key-value store");
    }
    Ok(m)
}

/// [`read_manifest`] over a fresh connection (no coordinator needed).
pub async fn fetch_manifest(
    url: &str,
    studio: &StudioFile,
    session_id: &str,
) -> anyhow::Result<StudioManifest> {
    let client = super::connect(url, "parallax-studio-gather").await?;
    let js = async_nats::jetstream::new(client);
    let kv = super::bucket(&js, &studio.id).await?;
    read_manifest(&kv, studio, session_id).await
}

/// One schedule covering consecutive equal-period schedules, or the first one (the manifest
/// keeps one schedule; `fire` schedules after the first are in the hosts' trigger logs).
fn merge_schedules(s: &[TriggerSchedule]) -> Option<TriggerSchedule> {
    let first = *s.first()?;
    let mut out = first;
    for n in &s[1..] {
        let contiguous = n.first_seq == out.first_seq + out.count
            && n.period_ns == out.period_ns
            && n.t0_studio_ns == out.t0_studio_ns + out.count as i64 * out.period_ns;
        if !contiguous {
            return Some(out);
        }
        out.count += n.count;
    }
    Some(out)
}

// ---- HTTP API ------------------------------------------------------------------------------

/// What the studio's handlers share.
pub struct ApiState {
    pub studio: Studio,
    pub token: Option<String>,
}

#[derive(Deserialize)]
struct StartBody {
    session_id: String,
    #[serde(default)]
    kind: SessionKind,
    #[serde(default)]
    triggers: u64,
    /// Trigger period, ms (default: the studio rig's trigger rate).
    period_ms: Option<f64>,
}

#[derive(Deserialize)]
struct FireBody {
    /// Studio time of the first trigger, ns (default: now + the start lead).
    t0_studio_ns: Option<i64>,
    period_ms: Option<f64>,
    count: u64,
}

fn api_error(code: StatusCode, msg: impl std::fmt::Display) -> Response {
    (code, Json(json!({"error": msg.to_string()}))).into_response()
}

fn period_ns(studio: &Studio, period_ms: Option<f64>) -> Result<i64, String> {
    match period_ms {
        Some(ms) if ms > 0.0 && ms.is_finite() => Ok((ms * 1e6).round() as i64),
        Some(ms) => Err(format!("period_ms {ms}: want a positive number")),
        None => studio
            .studio()
            .rig
            .trigger
            .rate_hz
            .filter(|hz| *hz > 0.0)
            .map(|hz| (1e9 / hz).round() as i64)
            .ok_or_else(|| "the studio rig has no trigger rate: give period_ms".to_string()),
    }
}

async fn api_status(State(st): State<Arc<ApiState>>) -> Json<StudioView> {
    Json(st.studio.view())
}

async fn api_start(State(st): State<Arc<ApiState>>, Json(b): Json<StartBody>) -> Response {
    let p = match period_ns(&st.studio, b.period_ms) {
        Ok(p) => p,
        Err(e) => return api_error(StatusCode::BAD_REQUEST, e),
    };
    match st
        .studio
        .start_session(&b.session_id, b.kind, b.triggers, p)
        .await
    {
        Ok((active, answers)) => (
            StatusCode::CREATED,
            Json(json!({"session": active, "hosts": answers})),
        )
            .into_response(),
        Err(e) => api_error(StatusCode::CONFLICT, format!("{e:#}")),
    }
}

async fn api_fire(State(st): State<Arc<ApiState>>, Json(b): Json<FireBody>) -> Response {
    let p = match period_ns(&st.studio, b.period_ms) {
        Ok(p) => p,
        Err(e) => return api_error(StatusCode::BAD_REQUEST, e),
    };
    let t0 = b
        .t0_studio_ns
        .unwrap_or_else(|| studio_now_ns() + START_LEAD_NS);
    match st.studio.fire(t0, p, b.count).await {
        Ok(answers) => Json(json!({"hosts": answers})).into_response(),
        Err(e) => api_error(StatusCode::CONFLICT, format!("{e:#}")),
    }
}

async fn api_stop(State(st): State<Arc<ApiState>>) -> Response {
    match st.studio.stop_session().await {
        Ok((m, answers)) => Json(json!({"manifest": m, "hosts": answers})).into_response(),
        Err(e) => api_error(StatusCode::CONFLICT, format!("{e:#}")),
    }
}

async fn api_auth(
    State(st): State<Arc<ApiState>>,
    req: axum::extract::Request,
    next: Next,
) -> Response {
    if let Some(token) = &st.token {
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .unwrap_or("");
        if !crate::daemon::token_eq(given.as_bytes(), token.as_bytes()) {
            return (
                StatusCode::UNAUTHORIZED,
                [(header::WWW_AUTHENTICATE, "Bearer")],
                Json(json!({"error": "missing or wrong bearer token"})),
            )
                .into_response();
        }
    }
    next.run(req).await
}

/// The studio API for a coordinator listening on `bound`: `GET /status`, `POST
/// /session/start|fire|stop`, behind the daemon's guard (Host/Origin/Sec-Fetch-Site, JSON
/// POST bodies) and token.
pub fn router(state: Arc<ApiState>, bound: SocketAddr, allow_hosts: Vec<String>) -> Router {
    let guard = Arc::new(crate::daemon::HostGuard { bound, allow_hosts });
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/status", get(api_status))
        .route("/session/start", post(api_start))
        .route("/session/fire", post(api_fire))
        .route("/session/stop", post(api_stop))
        .layer(middleware::from_fn_with_state(state.clone(), api_auth))
        .layer(middleware::from_fn_with_state(guard, crate::daemon::guard))
        .with_state(state)
}
