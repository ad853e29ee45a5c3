//! The capture daemon's HTTP JSON API (tokio + axum).
//!
//! # Threat model
//!
//! Two kinds of client reach a daemon: programs on the machine or network (`parallax ctl`,
//! scripts, Prometheus), and web browsers, which run code from any site the user visits.
//! Loopback keeps the network out but not the browser: a page can send requests to
//! `127.0.0.1`, and through DNS rebinding (a name of the attacker's that resolves to
//! 127.0.0.1) even read the answers. So, on every request, before any handler runs:
//!
//! * **Host**: must name the bound address (its IP literal; `localhost` for a loopback or
//!   wildcard bind) or a name given with `--allow-host`. A rebound name is refused with 403.
//! * **Origin**: browsers send it on cross-site requests and on every websocket upgrade; when
//!   present it must be `http(s)://` + an allowed host (+ the bound port for the bound
//!   address names). Anything else, `null` included, is refused with 403, and so is a request
//!   whose `Sec-Fetch-Site` says `cross-site`.
//! * **POST** bodies must be declared `application/json` (415 otherwise), so no request a page
//!   can send without a CORS preflight ("simple" requests: form or text bodies) reaches a
//!   handler. The daemon answers no preflight, so a browser never sends the real request.
//! * **Token**: binds 127.0.0.1 by default; a non-loopback address is refused unless a bearer
//!   token is configured, and with a token every request must carry
//!   `Authorization: Bearer <token>` (compared in constant time). The token file must be a
//!   regular file of the daemon's user, readable and writable by nobody else; it is read
//!   bounded.
//!
//! No request names a file path: sessions go under the storage root chosen at start-up, and
//! session ids are restricted to `[A-Za-z0-9._-]`.

pub mod client;
pub mod live;
pub mod metrics;
pub mod openapi;
pub mod preview;

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path as UrlPath, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::capture::pipeline::Pipeline;
use crate::record::{Manifest, SessionOptions, SessionState};
use parallax_capture::{EventSubscription, PipelineError, Reaction};

/// Default listen address: loopback only.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:7878";

/// Longest accepted token file content; a token is a line of printable ASCII.
const MAX_TOKEN_LEN: usize = 4096;
/// Shortest token accepted: 16 characters leave no room for guessing over a network.
const MIN_TOKEN_LEN: usize = 16;

/// What the handlers share.
pub struct AppState {
    pub pipeline: Pipeline,
    pub token: Option<String>,
    /// Host names (besides the bound address) that requests may name in `Host` and `Origin`
    /// (`--allow-host`, e.g. a reverse proxy's name). Lower case, no port.
    pub allow_hosts: Vec<String>,
    /// Live calibration guidance and drift checks, when started (`live::Live::start`).
    pub live: Option<live::Live>,
    /// A simulated rig's studio: what its cameras show follows the session kind.
    pub studio: Option<Studio>,
}

/// The simulated studio behind a sim rig ([`parallax_sim::session::studio`]) and the rig's
/// clock, so a session's show starts at the next trigger.
pub struct Studio {
    pub control: parallax_sim::session::studio::StudioControl,
    pub clock: crate::capture::registry::RigClock,
}

impl Studio {
    /// Before `start_recording`: the dance for a calibration session, the room otherwise.
    fn begin(&self, kind: crate::record::SessionKind) {
        use parallax_sim::session::studio::StudioShow;
        let show = match kind {
            crate::record::SessionKind::Calibration => StudioShow::Dance,
            crate::record::SessionKind::Scene => StudioShow::Room,
        };
        let shown = self.control.begin(show, self.clock.now_ns());
        tracing::info!("studio: the cameras show {shown:?}");
    }

    /// After `stop_recording`: the truth of what the session showed, beside it (scoring only).
    fn finish(&self, pipeline: &Pipeline, dir: &Path) -> anyhow::Result<()> {
        let reader = crate::record::SessionReader::open(dir)?;
        let rig = pipeline.rig();
        let rows: Vec<(u64, usize, Option<u64>, bool)> = reader
            .rows()
            .iter()
            .filter_map(|r| {
                let ci = rig.cameras.iter().position(|c| c.id == r.camera)?;
                let good = !parallax_core::FrameFlags(r.flags).is_bad();
                Some((r.frameset, ci, r.trigger_seq, good))
            })
            .collect();
        self.control
            .finish(dir, &rows)
            .map_err(|e| anyhow::anyhow!("{}: writing the studio's truth: {e}", dir.display()))
    }
}

impl AppState {
    /// A state with no extra allowed host names and no studio.
    pub fn new(pipeline: Pipeline, token: Option<String>) -> Self {
        AppState {
            pipeline,
            token,
            allow_hosts: Vec::new(),
            live: None,
            studio: None,
        }
    }
}

/// Normalises an `--allow-host` value: a DNS name or IP literal, without scheme or port.
pub fn parse_allow_host(s: &str) -> anyhow::Result<String> {
    let h = s.trim().to_ascii_lowercase();
    let ok = !h.is_empty()
        && h.len() <= 253
        && h.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | ':' | '[' | ']'));
    if !ok || h.contains("://") {
        anyhow::bail!("--allow-host `{s}`: want a host name or IP address, without scheme");
    }
    Ok(h)
}

/// The Host/Origin rule for one bound address (see the module docs).
#[derive(Clone, Debug)]
pub struct HostGuard {
    pub bound: SocketAddr,
    pub allow_hosts: Vec<String>,
}

/// Splits `host[:port]` (IPv6 in brackets) into a lower-case host and the port, if any.
fn split_host_port(s: &str) -> Option<(String, Option<u16>)> {
    let s = s.trim();
    if let Some(rest) = s.strip_prefix('[') {
        let (h, tail) = rest.split_once(']')?;
        let port = match tail {
            "" => None,
            t => Some(t.strip_prefix(':')?.parse().ok()?),
        };
        return Some((format!("[{}]", h.to_ascii_lowercase()), port));
    }
    match s.rsplit_once(':') {
        Some((h, p)) if !h.contains(':') => Some((h.to_ascii_lowercase(), Some(p.parse().ok()?))),
        Some(_) => None,
        None => Some((s.to_ascii_lowercase(), None)),
    }
}

impl HostGuard {
    /// Whether `host` (no port) names the bound address.
    fn is_bound_name(&self, host: &str) -> bool {
        let ip = self.bound.ip();
        let literal = host.trim_start_matches('[').trim_end_matches(']');
        match literal.parse::<std::net::IpAddr>() {
            Ok(a) => a == ip || ip.is_unspecified(),
            Err(_) => host == "localhost" && (ip.is_loopback() || ip.is_unspecified()),
        }
    }

    fn is_allowed_name(&self, host: &str) -> bool {
        self.allow_hosts.iter().any(|h| h == host)
    }

    /// `Host` header check: the name must be the bound address or allow-listed.
    pub fn host_ok(&self, value: &str) -> bool {
        match split_host_port(value) {
            Some((h, _)) => self.is_bound_name(&h) || self.is_allowed_name(&h),
            None => false,
        }
    }

    /// `Origin` header check: `http(s)://host[:port]`, the bound address at the bound port,
    /// or an allow-listed name.
    pub fn origin_ok(&self, value: &str) -> bool {
        let (default_port, rest) = if let Some(r) = value.strip_prefix("http://") {
            (80, r)
        } else if let Some(r) = value.strip_prefix("https://") {
            (443, r)
        } else {
            return false;
        };
        if rest.contains('/') || rest.contains('@') {
            return false;
        }
        match split_host_port(rest) {
            Some((h, port)) => {
                self.is_allowed_name(&h)
                    || (self.is_bound_name(&h) && port.unwrap_or(default_port) == self.bound.port())
            }
            None => false,
        }
    }

    /// Why `headers` (of a `method` request) must not reach a handler, if they must not.
    pub fn refuse(&self, method: &axum::http::Method, headers: &HeaderMap) -> Option<Response> {
        let text = |name: header::HeaderName| {
            headers
                .get_all(name)
                .iter()
                .map(|v| v.to_str().unwrap_or("\u{fffd}").to_string())
                .collect::<Vec<_>>()
        };
        let hosts = text(header::HOST);
        if hosts.len() != 1 || !self.host_ok(&hosts[0]) {
            return Some(error(
                StatusCode::FORBIDDEN,
                format!(
                    "Host {:?} is not this daemon's address {} (pass --allow-host NAME to allow a name)",
                    hosts, self.bound
                ),
            ));
        }
        let origins = text(header::ORIGIN);
        if origins.len() > 1 || origins.first().is_some_and(|o| !self.origin_ok(o)) {
            return Some(error(
                StatusCode::FORBIDDEN,
                format!("cross-site request refused: Origin {origins:?}"),
            ));
        }
        let site = text(header::HeaderName::from_static("sec-fetch-site"));
        if site.iter().any(|s| s.eq_ignore_ascii_case("cross-site")) {
            return Some(error(
                StatusCode::FORBIDDEN,
                "cross-site request refused (Sec-Fetch-Site: cross-site)",
            ));
        }
        if *method == axum::http::Method::POST {
            let json = text(header::CONTENT_TYPE).first().is_some_and(|ct| {
                ct.split(';')
                    .next()
                    .unwrap_or("")
                    .trim()
                    .eq_ignore_ascii_case("application/json")
            });
            if !json {
                return Some(error(
                    StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    "POST bodies must be sent as Content-Type: application/json",
                ));
            }
        }
        None
    }
}

/// The [`HostGuard`] as middleware (the studio coordinator's API uses it too).
pub async fn guard(State(g): State<Arc<HostGuard>>, req: Request, next: Next) -> Response {
    if let Some(refusal) = g.refuse(req.method(), req.headers()) {
        return refusal;
    }
    next.run(req).await
}

/// Refuses a non-loopback `addr` without a token.
pub fn check_listen(addr: &SocketAddr, token: Option<&str>) -> anyhow::Result<()> {
    if !addr.ip().is_loopback() && token.is_none() {
        anyhow::bail!(
            "refusing to listen on non-loopback {addr} without a bearer token: pass --token-file"
        );
    }
    Ok(())
}

/// Reads a token file: one line, at least 16 printable ASCII characters. The file must be a
/// regular file owned by this user and neither readable nor writable by group or others (a
/// token others can read is no secret; one others can write lets them choose it).
pub fn read_token(path: &Path) -> anyhow::Result<String> {
    use std::os::unix::fs::MetadataExt;
    let (file, meta) = parallax_core::limits::open_regular(path)
        .map_err(|e| anyhow::anyhow!("token file: {e}"))?;
    let mode = meta.mode() & 0o777;
    if mode & 0o077 != 0 {
        anyhow::bail!(
            "token file {} is accessible to group or others (mode {mode:03o}): run `chmod 600 {}`",
            path.display(),
            path.display()
        );
    }
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    if meta.uid() != me {
        anyhow::bail!(
            "token file {} is owned by uid {}, not by this user (uid {me})",
            path.display(),
            meta.uid()
        );
    }
    let bytes = parallax_core::limits::read_bounded(file, path, MAX_TOKEN_LEN as u64 + 2)
        .map_err(|e| anyhow::anyhow!("token file: {e}"))?;
    let text = String::from_utf8(bytes)
        .map_err(|_| anyhow::anyhow!("token file {}: not UTF-8 text", path.display()))?;
    let token = text.trim();
    if token.len() < MIN_TOKEN_LEN
        || token.len() > MAX_TOKEN_LEN
        || !token.chars().all(|c| c.is_ascii_graphic())
    {
        anyhow::bail!(
            "token file {}: want one line of {MIN_TOKEN_LEN}..{MAX_TOKEN_LEN} printable ASCII characters",
            path.display()
        );
    }
    Ok(token.to_string())
}

/// Length-independent comparison, so response time does not leak the token prefix.
pub fn token_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        diff |= (a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0)) as usize;
    }
    diff == 0
}

async fn auth(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    if let Some(token) = &st.token {
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .unwrap_or("");
        if !token_eq(given.as_bytes(), token.as_bytes()) {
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

/// The API router for a daemon listening on `bound`.
pub fn router(state: Arc<AppState>, bound: SocketAddr) -> Router {
    let host_guard = Arc::new(HostGuard {
        bound,
        allow_hosts: state.allow_hosts.clone(),
    });
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .route("/cameras", get(cameras))
        .route("/status", get(status))
        .route("/sessions", get(sessions))
        .route("/record/start", post(record_start))
        .route("/record/stop", post(record_stop))
        .route("/trigger", post(trigger))
        .route("/preview/{file}", get(preview))
        .route("/events", get(events))
        .route("/metrics", get(metrics_handler))
        .route("/openapi.json", get(|| async { Json(openapi::spec()) }))
        .layer(middleware::from_fn_with_state(state.clone(), auth))
        // Outermost: a cross-site request is refused before the token is even looked at.
        .layer(middleware::from_fn_with_state(host_guard, guard))
        .with_state(state)
}

/// Serves the API on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: Arc<AppState>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let bound = listener.local_addr()?;
    axum::serve(listener, router(state, bound))
        .with_graceful_shutdown(shutdown)
        .await
}

/// The HTTP status of each reaction a pipeline error asks for.
pub fn reaction_status(r: Reaction) -> StatusCode {
    match r {
        Reaction::FixRequest => StatusCode::BAD_REQUEST,
        Reaction::Conflict => StatusCode::CONFLICT,
        Reaction::RetryLater => StatusCode::SERVICE_UNAVAILABLE,
        Reaction::FreeStorage => StatusCode::INSUFFICIENT_STORAGE,
        Reaction::Internal => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// A failed pipeline request: its reaction's status, the error's message.
fn pipeline_error(e: &PipelineError) -> Response {
    error(reaction_status(e.reaction()), e)
}

fn error(code: StatusCode, msg: impl std::fmt::Display) -> Response {
    (code, Json(json!({"error": msg.to_string()}))).into_response()
}

async fn readyz(State(st): State<Arc<AppState>>) -> Response {
    let cams = st.pipeline.cameras();
    let missing: Vec<&str> = cams
        .iter()
        .filter(|c| !c.connected)
        .map(|c| c.id.as_str())
        .collect();
    if missing.is_empty() {
        (StatusCode::OK, Json(json!({"ready": true}))).into_response()
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"ready": false, "missing": missing})),
        )
            .into_response()
    }
}

/// One camera in `/cameras`: rig spec beside live state.
#[derive(Serialize)]
struct CameraInfo {
    id: String,
    backend: &'static str,
    width: u32,
    height: u32,
    pixel_format: &'static str,
    fps: f64,
    #[serde(flatten)]
    live: crate::capture::pipeline::CameraStatus,
}

async fn cameras(State(st): State<Arc<AppState>>) -> Json<Vec<CameraInfo>> {
    let rig = st.pipeline.rig();
    let live = st.pipeline.cameras();
    Json(
        rig.cameras
            .iter()
            .zip(live)
            .map(|(spec, live)| CameraInfo {
                id: spec.id.clone(),
                backend: spec.backend.name(),
                width: spec.settings.width,
                height: spec.settings.height,
                pixel_format: crate::record::encode::format_name(spec.settings.pixel_format),
                fps: spec.settings.fps,
                live,
            })
            .collect(),
    )
}

async fn status(State(st): State<Arc<AppState>>) -> Response {
    let s = st.clone();
    let status = tokio::task::spawn_blocking(move || {
        let mut v = serde_json::to_value(s.pipeline.status())?;
        if let (Some(live), serde_json::Value::Object(m)) = (&s.live, &mut v) {
            let l = live.status();
            m.insert(
                "calibration_guide".into(),
                serde_json::to_value(&l.calibration_guide)?,
            );
            m.insert("drift".into(), serde_json::to_value(&l.drift)?);
            m.insert("live_error".into(), serde_json::to_value(&l.error)?);
            m.insert("live_jobs_pending".into(), l.jobs_pending.into());
        }
        serde_json::Result::Ok(v)
    })
    .await;
    match status {
        Ok(Ok(v)) => Json(v).into_response(),
        Ok(Err(e)) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

/// One entry of `/sessions`.
#[derive(Serialize)]
pub struct SessionEntry {
    pub id: String,
    pub state: Option<SessionState>,
    pub kind: Option<crate::record::SessionKind>,
    pub started_realtime_ns: Option<i64>,
    pub framesets_written: Option<u64>,
    pub frames_written: Option<u64>,
    /// Why the manifest could not be read, if it could not.
    pub error: Option<String>,
}

/// Sessions under a storage root, newest first.
pub fn list_sessions(root: &Path) -> Vec<SessionEntry> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(root) else {
        return out;
    };
    for e in entries.flatten() {
        if !e.file_type().is_ok_and(|t| t.is_dir()) {
            continue;
        }
        let id = e.file_name().to_string_lossy().to_string();
        match Manifest::load(&e.path()) {
            Ok(m) => out.push(SessionEntry {
                id,
                state: Some(m.state),
                kind: Some(m.kind),
                started_realtime_ns: Some(m.started_realtime_ns),
                framesets_written: Some(m.counts.framesets_written),
                frames_written: Some(m.counts.frames_written),
                error: None,
            }),
            Err(err) => out.push(SessionEntry {
                id,
                state: None,
                kind: None,
                started_realtime_ns: None,
                framesets_written: None,
                frames_written: None,
                error: Some(err.to_string()),
            }),
        }
    }
    out.sort_by(|a, b| {
        b.started_realtime_ns
            .cmp(&a.started_realtime_ns)
            .then(b.id.cmp(&a.id))
    });
    out
}

async fn sessions(State(st): State<Arc<AppState>>) -> Json<Vec<SessionEntry>> {
    let root = st.pipeline.storage_root().to_path_buf();
    Json(
        tokio::task::spawn_blocking(move || list_sessions(&root))
            .await
            .unwrap_or_default(),
    )
}

/// The `parallax ctl` command a `POST /record/start` with `opts` amounts to, sent to the
/// daemon at `host` (the request's `Host`): what a recording made through the API records as
/// its command. `None` when the request asks for what `ctl` cannot say (an encoding other
/// than PNG or raw, buffered I/O, a write limit): a wrong command is worse than none.
pub fn ctl_record_command(opts: &SessionOptions, host: Option<&str>) -> Option<String> {
    use crate::record::ImageEncoding;
    use parallax_core::command::shell_quote;
    if opts.direct_io != crate::record::writer::DIRECT_IO_DEFAULT || opts.write_limit_mb_s.is_some()
    {
        return None;
    }
    let mut w: Vec<String> = vec!["parallax".into(), "ctl".into()];
    if let Some(h) = host.filter(|h| *h != DEFAULT_LISTEN) {
        w.extend(["--addr".into(), h.to_string()]);
    }
    w.extend(["record".into(), "start".into()]);
    if let Some(id) = &opts.id {
        w.extend(["--id".into(), id.clone()]);
    }
    if opts.kind == crate::record::SessionKind::Calibration {
        w.push("--calibration".into());
    }
    if let Some(c) = &opts.calibration_id {
        w.extend(["--calibration-id".into(), c.clone()]);
    }
    match opts.encoding {
        ImageEncoding::Png => {}
        ImageEncoding::Raw => w.push("--raw".into()),
        ImageEncoding::Rice | ImageEncoding::Lz4 => return None,
    }
    Some(
        w.iter()
            .map(|x| shell_quote(x))
            .collect::<Vec<_>>()
            .join(" "),
    )
}

async fn record_start(
    State(st): State<Arc<AppState>>,
    headers: HeaderMap,
    body: Option<Json<SessionOptions>>,
) -> Response {
    let mut opts = body.map(|Json(o)| o).unwrap_or_default();
    if opts.command.is_none() {
        let host = headers.get(header::HOST).and_then(|h| h.to_str().ok());
        opts.command = ctl_record_command(&opts, host);
    }
    let s = st.clone();
    let start = move || {
        if let Some(studio) = &s.studio {
            if s.pipeline.status().recording.is_none() {
                studio.begin(opts.kind);
            }
        }
        s.pipeline.start_recording(&opts)
    };
    match tokio::task::spawn_blocking(start).await {
        Ok(Ok(rec)) => (StatusCode::CREATED, Json(rec)).into_response(),
        Ok(Err(e)) => pipeline_error(&e),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

async fn record_stop(State(st): State<Arc<AppState>>) -> Response {
    let s = st.clone();
    let stop = move || {
        let summary = s
            .pipeline
            .stop_recording()
            .map_err(|e| pipeline_error(&e))?;
        if let Some(studio) = &s.studio {
            studio
                .finish(&s.pipeline, Path::new(&summary.dir))
                .map_err(|e| error(StatusCode::INTERNAL_SERVER_ERROR, format!("{e:#}")))?;
        }
        Ok::<_, Response>(summary)
    };
    match tokio::task::spawn_blocking(stop).await {
        Ok(Ok(summary)) => Json(summary).into_response(),
        Ok(Err(r)) => r,
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

#[derive(Deserialize, Default)]
struct TriggerBody {
    count: Option<u32>,
}

/// Most triggers one request may ask for (a minute at 30 Hz).
const MAX_TRIGGERS_PER_REQUEST: u32 = 1800;

async fn trigger(State(st): State<Arc<AppState>>, body: Option<Json<TriggerBody>>) -> Response {
    let count = body.and_then(|Json(b)| b.count).unwrap_or(1);
    if count == 0 || count > MAX_TRIGGERS_PER_REQUEST {
        return error(
            StatusCode::BAD_REQUEST,
            format!("count must be 1..={MAX_TRIGGERS_PER_REQUEST}"),
        );
    }
    match st.pipeline.trigger(count) {
        Ok(()) => Json(json!({"queued": count})).into_response(),
        Err(e) => pipeline_error(&e),
    }
}

async fn preview(State(st): State<Arc<AppState>>, UrlPath(file): UrlPath<String>) -> Response {
    let (camera, ext) = match file.rsplit_once('.') {
        Some((c, e)) if e == "jpg" || e == "png" => (c.to_string(), e.to_string()),
        _ => return error(StatusCode::NOT_FOUND, "use /preview/<camera>.jpg or .png"),
    };
    if st.pipeline.rig().camera(&camera).is_none() {
        return error(StatusCode::NOT_FOUND, format!("no camera `{camera}`"));
    }
    let Some(p) = st.pipeline.preview(&camera) else {
        return error(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("no frame from `{camera}` yet"),
        );
    };
    let encoded = tokio::task::spawn_blocking(move || {
        if ext == "png" {
            preview::preview_png(&p).map(|o| o.map(|b| (b, "image/png")))
        } else {
            preview::preview_jpeg(&p).map(|b| Some((b, "image/jpeg")))
        }
    })
    .await;
    match encoded {
        Ok(Ok(Some((bytes, mime)))) => {
            let mut h = HeaderMap::new();
            h.insert(header::CONTENT_TYPE, header::HeaderValue::from_static(mime));
            h.insert(
                header::CACHE_CONTROL,
                header::HeaderValue::from_static("no-store"),
            );
            (h, bytes).into_response()
        }
        Ok(Ok(None)) => error(StatusCode::NOT_FOUND, "MJPEG camera: use .jpg"),
        Ok(Err(e)) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

async fn events(State(st): State<Arc<AppState>>, ws: WebSocketUpgrade) -> Response {
    let sub = st.pipeline.subscribe();
    ws.on_upgrade(move |socket| forward_events(socket, sub))
}

/// JSON lines between the event bridge thread and the websocket task; the pipeline's own
/// subscriber queue is the buffer that counts losses, this only decouples the two.
const EVENT_BRIDGE_QUEUE: usize = 64;
/// How often the bridge thread, with no event to pass on, looks whether its websocket closed.
const EVENT_BRIDGE_POLL: std::time::Duration = std::time::Duration::from_millis(100);

/// Adapts a pipeline subscription (crossbeam, blocking) to the async websocket task: a thread
/// passes events on as JSON text, and `{"event": "lagged", "missed": n}` when the
/// subscription lost events. It ends when the websocket task drops the receiver or the
/// pipeline goes away.
fn bridge_events(sub: EventSubscription) -> tokio::sync::mpsc::Receiver<String> {
    let (tx, rx) = tokio::sync::mpsc::channel(EVENT_BRIDGE_QUEUE);
    let spawned = std::thread::Builder::new()
        .name("events-ws".into())
        .spawn(move || loop {
            let missed = sub.take_missed();
            if missed > 0 {
                let t = json!({"event": "lagged", "missed": missed}).to_string();
                if tx.blocking_send(t).is_err() {
                    return;
                }
            }
            match sub.recv_timeout(EVENT_BRIDGE_POLL) {
                Ok(ev) => {
                    let Ok(text) = serde_json::to_string(&ev) else {
                        continue;
                    };
                    if tx.blocking_send(text).is_err() {
                        return;
                    }
                }
                Err(crossbeam_channel::RecvTimeoutError::Timeout) if !tx.is_closed() => {}
                Err(_) => return,
            }
        });
    if let Err(e) = spawned {
        // The sender went with the closure: the websocket ends after its hello.
        tracing::warn!("events websocket: cannot start its bridge thread: {e}");
    }
    rx
}

async fn forward_events(mut socket: WebSocket, sub: EventSubscription) {
    let hello = json!({"event": "hello", "version": env!("CARGO_PKG_VERSION")}).to_string();
    if socket.send(Message::Text(hello.into())).await.is_err() {
        return;
    }
    let mut rx = bridge_events(sub);
    loop {
        tokio::select! {
            msg = rx.recv() => match msg {
                Some(text) => {
                    if socket.send(Message::Text(text.into())).await.is_err() {
                        return;
                    }
                }
                None => return,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => {}
            },
        }
    }
}

async fn metrics_handler(State(st): State<Arc<AppState>>) -> Response {
    let s = st.clone();
    let text = tokio::task::spawn_blocking(move || {
        let mut t = metrics::render(&s.pipeline.status(), &s.pipeline.skew());
        if let Some(live) = &s.live {
            t += &metrics::render_live(&live.status(), s.pipeline.rig());
        }
        t
    })
    .await;
    match text {
        Ok(t) => (
            [(
                header::CONTENT_TYPE,
                "text/plain; version=0.0.4; charset=utf-8",
            )],
            t,
        )
            .into_response(),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_rule() {
        let lo: SocketAddr = "127.0.0.1:0".parse().unwrap();
        let lo6: SocketAddr = "[::1]:0".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:7878".parse().unwrap();
        assert!(check_listen(&lo, None).is_ok());
        assert!(check_listen(&lo6, None).is_ok());
        assert!(check_listen(&any, None).is_err());
        assert!(check_listen(&any, Some("0123456789abcdef")).is_ok());
    }

    #[test]
    fn host_and_origin_rule() {
        let g = HostGuard {
            bound: "127.0.0.1:7878".parse().unwrap(),
            allow_hosts: vec!["rig.lab".into()],
        };
        for ok in [
            "127.0.0.1:7878",
            "127.0.0.1",
            "localhost:7878",
            "LOCALHOST",
            "rig.lab:443",
        ] {
            assert!(g.host_ok(ok), "{ok}");
        }
        for bad in [
            "attacker.example:7878",
            "127.0.0.2:7878",
            "",
            "localhost.attacker.example",
            "[::1]:7878",
            "127.0.0.1:x",
        ] {
            assert!(!g.host_ok(bad), "{bad}");
        }
        for ok in [
            "http://127.0.0.1:7878",
            "http://localhost:7878",
            "https://rig.lab",
            "http://rig.lab:8080",
        ] {
            assert!(g.origin_ok(ok), "{ok}");
        }
        for bad in [
            "null",
            "http://attacker.example",
            "http://127.0.0.1",
            "http://localhost:3000",
            "file://",
            "http://127.0.0.1:7878@attacker.example",
            "ws://127.0.0.1:7878",
        ] {
            assert!(!g.origin_ok(bad), "{bad}");
        }
        let any = HostGuard {
            bound: "0.0.0.0:7878".parse().unwrap(),
            allow_hosts: vec![],
        };
        assert!(any.host_ok("192.168.1.20:7878") && !any.host_ok("rebind.example:7878"));
        let v6 = HostGuard {
            bound: "[::1]:7878".parse().unwrap(),
            allow_hosts: vec![],
        };
        assert!(v6.host_ok("[::1]:7878") && v6.origin_ok("http://[::1]:7878"));
        assert!(
            parse_allow_host("http://x").is_err()
                && parse_allow_host("Rig.Lab").unwrap() == "rig.lab"
        );
    }

    #[test]
    fn token_compare() {
        assert!(token_eq(b"abc", b"abc"));
        assert!(!token_eq(b"abc", b"abd"));
        assert!(!token_eq(b"abc", b"abcd"));
        assert!(!token_eq(b"", b"a"));
    }
}
