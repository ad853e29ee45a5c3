//! The capture daemon's HTTP JSON API (tokio + axum).
//!
//! Security defaults: binds 127.0.0.1; a non-loopback address is refused unless a bearer token
//! is configured, and with a token every request must carry `Authorization: Bearer <token>`.
//! No request names a file path: sessions go under the storage root chosen at start-up, and
//! session ids are restricted to `[A-Za-z0-9._-]`.

pub mod client;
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

/// Reads a token file: one line, at least 16 printable ASCII characters.
pub fn read_token(path: &Path) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("token file {}: {e}", path.display()))?;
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
fn token_eq(a: &[u8], b: &[u8]) -> bool {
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

/// The API router.
pub fn router(state: Arc<AppState>) -> Router {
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
        .with_state(state)
}

/// Serves the API on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: Arc<AppState>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router(state))
        .with_graceful_shutdown(shutdown)
        .await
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
    match tokio::task::spawn_blocking(move || s.pipeline.status()).await {
        Ok(status) => Json(status).into_response(),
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

async fn record_start(
    State(st): State<Arc<AppState>>,
    body: Option<Json<SessionOptions>>,
) -> Response {
    let opts = body.map(|Json(o)| o).unwrap_or_default();
    let s = st.clone();
    match tokio::task::spawn_blocking(move || s.pipeline.start_recording(&opts)).await {
        Ok(Ok(rec)) => (StatusCode::CREATED, Json(rec)).into_response(),
        Ok(Err(e)) => error(StatusCode::CONFLICT, format!("{e:#}")),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e),
    }
}

async fn record_stop(State(st): State<Arc<AppState>>) -> Response {
    let s = st.clone();
    match tokio::task::spawn_blocking(move || s.pipeline.stop_recording()).await {
        Ok(Ok(summary)) => Json(summary).into_response(),
        Ok(Err(e)) => error(StatusCode::CONFLICT, format!("{e:#}")),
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
        Err(e) => error(StatusCode::CONFLICT, e),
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
    let rx = st.pipeline.subscribe();
    ws.on_upgrade(move |socket| forward_events(socket, rx))
}

async fn forward_events(mut socket: WebSocket, mut rx: tokio::sync::broadcast::Receiver<String>) {
    let hello = json!({"event": "hello", "version": env!("CARGO_PKG_VERSION")}).to_string();
    if socket.send(Message::Text(hello.into())).await.is_err() {
        return;
    }
    loop {
        tokio::select! {
            msg = rx.recv() => match msg {
                Ok(text) => {
                    if socket.send(Message::Text(text.into())).await.is_err() {
                        return;
                    }
                }
                Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                    let t = json!({"event": "lagged", "missed": n}).to_string();
                    if socket.send(Message::Text(t.into())).await.is_err() {
                        return;
                    }
                }
                Err(_) => return,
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
        metrics::render(&s.pipeline.status(), &s.pipeline.skew())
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
    fn token_compare() {
        assert!(token_eq(b"abc", b"abc"));
        assert!(!token_eq(b"abc", b"abd"));
        assert!(!token_eq(b"abc", b"abcd"));
        assert!(!token_eq(b"", b"a"));
    }
}
