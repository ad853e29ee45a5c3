//! The daemon's HTTP API on a loopback port (bound to port 0), driven over HTTP: recording,
//! stopping, the session on disk, previews, metrics, websocket events, the token rule,
//! calibration coverage, and the binary with `parallax ctl`.

mod record_support;

use std::net::SocketAddr;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use parallax::capture::pipeline::{FeatureDetector, Pipeline, COVERAGE_GRID};
use parallax::daemon::client::Client;
use parallax::daemon::{serve, AppState};
use parallax::record::{SessionReader, SessionState};
use parallax_core::ImageU8;
use record_support::*;
use serde_json::json;

struct Server {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn serve_background(pipeline: Pipeline, token: Option<String>) -> Server {
    serve_state(AppState::new(pipeline, token))
}

fn serve_state(state: AppState) -> Server {
    let state = Arc::new(state);
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            addr_tx.send(listener.local_addr().unwrap()).unwrap();
            serve(listener, state, async {
                let _ = stop_rx.await;
            })
            .await
            .unwrap();
        });
    });
    Server {
        addr: addr_rx.recv().unwrap(),
        stop: Some(stop_tx),
        thread: Some(thread),
    }
}

const SIM: &str = "seed = 3\ndrop_rate = 0.01\ntrigger_latency_us = 100.0\ntrigger_jitter_us = 20.0\nhost_latency_us = 2000.0\nhost_jitter_us = 200.0";

#[test]
fn record_over_http_and_verify_the_session_on_disk() {
    let tmp = TempDir::new("api");
    let (_, rig) = write_rig(tmp.path(), &rig_text(3, 96, 64, 30.0, SIM, ""));
    let storage = tmp.path().join("sessions");
    let server = serve_background(start(&rig, &storage, 5.0), None);
    let c = Client::new(server.addr.to_string(), None);

    assert_eq!(c.get("/healthz").unwrap().status, 200);
    wait_until("ready", || c.get("/readyz").unwrap().status == 200);
    let cams = c.get("/cameras").unwrap().json().unwrap();
    assert_eq!(cams.as_array().unwrap().len(), 3);
    assert_eq!(cams[1]["id"], "c1");
    assert_eq!(cams[1]["serial"], "SN1");
    assert_eq!(cams[1]["connected"], true);

    let r = c.post("/record/start", Some(&json!({"id": "s1"}))).unwrap();
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(
        c.post("/record/start", Some(&json!({"id": "s2"})))
            .unwrap()
            .status,
        409
    );
    wait_until("framesets on disk", || {
        c.get("/status").unwrap().json().unwrap()["recording"]["framesets_written"]
            .as_u64()
            .unwrap_or(0)
            >= 60
    });
    let st = c.get("/status").unwrap().json().unwrap();
    assert_eq!(st["recording"]["session_id"], "s1");
    assert_eq!(st["cameras_connected"], 3);
    assert!(st["free_disk_bytes"].as_u64().unwrap() > 0);
    assert!(st["skew_p99_ns"].as_i64().is_some());

    let stop = c.post("/record/stop", None).unwrap();
    assert_eq!(stop.status, 200, "{}", stop.text());
    let summary = stop.json().unwrap();
    assert_eq!(summary["state"], "stopped");
    assert_eq!(c.post("/record/stop", None).unwrap().status, 409);

    let dir = storage.join("s1");
    let reader = SessionReader::open(&dir).unwrap();
    assert_eq!(reader.manifest().state, SessionState::Stopped);
    assert_eq!(
        reader.rows().len() as u64,
        summary["frames_written"].as_u64().unwrap()
    );
    let complete = reader.complete_framesets();
    assert!(
        complete.len() >= 50,
        "complete framesets {}",
        complete.len()
    );
    for k in complete.iter().take(20) {
        for row in &reader.framesets()[k] {
            reader.load(row).unwrap();
        }
    }
    assert_eq!(
        std::fs::read_to_string(dir.join("rig.toml")).unwrap(),
        rig.source_toml
    );

    let sessions = c.get("/sessions").unwrap().json().unwrap();
    assert_eq!(sessions[0]["id"], "s1");
    assert_eq!(sessions[0]["state"], "stopped");

    // A client cannot pick a path outside the storage root.
    let bad = c
        .post("/record/start", Some(&json!({"id": "../escape"})))
        .unwrap();
    assert_eq!(bad.status, 400, "path-like ids are refused: {}", bad.text());
    assert!(!tmp.path().join("escape").exists());
}

#[test]
fn previews_metrics_openapi_and_events() {
    let tmp = TempDir::new("api2");
    let unplug = "[[sim.unplug]]\ncamera = \"c0\"\nat_frame = 60\ndown_frames = 10\n";
    let (_, rig) = write_rig(tmp.path(), &rig_text(2, 640, 480, 30.0, SIM, unplug));
    let server = serve_background(start(&rig, &tmp.path().join("s"), 2.0), None);
    let c = Client::new(server.addr.to_string(), None);

    // Websocket first, so the unplug at trigger 60 (1 s of real time at 2x) is seen live.
    let url = format!("ws://{}/events", server.addr);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let seen: Vec<serde_json::Value> = rt.block_on(async {
        use futures_util::StreamExt;
        let (mut ws, _) = tokio_tungstenite::connect_async(url).await.unwrap();
        let mut seen = Vec::new();
        let deadline = tokio::time::Instant::now() + WAIT_LIMIT;
        while let Ok(Some(Ok(msg))) = tokio::time::timeout_at(deadline, ws.next()).await {
            if let tokio_tungstenite::tungstenite::Message::Text(t) = msg {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                let done = v["event"] == "replugged";
                seen.push(v);
                if done {
                    break;
                }
            }
        }
        seen
    });
    assert_eq!(seen[0]["event"], "hello");
    assert!(
        seen.iter()
            .any(|e| e["event"] == "unplugged" && e["camera"] == "c0"),
        "{seen:?}"
    );
    assert!(
        seen.iter()
            .any(|e| e["event"] == "replugged" && e["serial"] == "SN0"),
        "{seen:?}"
    );

    wait_until("a preview", || {
        c.get("/preview/c1.jpg").unwrap().status == 200
    });
    let jpg = c.get("/preview/c1.jpg").unwrap();
    assert_eq!(jpg.content_type.as_deref(), Some("image/jpeg"));
    assert_eq!(&jpg.body[..2], &[0xFF, 0xD8]);
    let png = c.get("/preview/c1.png").unwrap();
    assert_eq!(&png.body[1..4], b"PNG");
    let dec = png::Decoder::new(std::io::Cursor::new(png.body.clone()))
        .read_info()
        .unwrap();
    assert_eq!(
        (dec.info().width, dec.info().height),
        (320, 240),
        "640x480 halved to <= 320 wide"
    );
    assert_eq!(c.get("/preview/nope.jpg").unwrap().status, 404);

    let m = c.get("/metrics").unwrap().text();
    for name in [
        "parallax_frames_total ",
        "parallax_frames_dropped_total{reason=\"device\"}",
        "parallax_frameset_skew_seconds_bucket{le=\"+Inf\"}",
        "parallax_queue_depth{queue=\"frames\"}",
        "parallax_free_disk_bytes ",
        "parallax_cameras_connected ",
    ] {
        assert!(m.contains(name), "metrics lack `{name}`:\n{m}");
    }
    let api = c.get("/openapi.json").unwrap().json().unwrap();
    for p in [
        "/status",
        "/record/start",
        "/record/stop",
        "/events",
        "/metrics",
        "/preview/{camera}.jpg",
    ] {
        assert!(api["paths"][p].is_object(), "openapi lacks {p}");
    }
    // The browser guard's answers are documented on every operation.
    assert!(api["paths"]["/record/start"]["post"]["responses"]["403"].is_object());
    assert!(api["paths"]["/record/start"]["post"]["responses"]["415"].is_object());
    assert!(api["paths"]["/status"]["get"]["responses"]["403"].is_object());
    assert_eq!(
        c.post("/trigger", Some(&json!({"count": 3})))
            .unwrap()
            .status,
        200
    );
    assert_eq!(
        c.post("/trigger", Some(&json!({"count": 0})))
            .unwrap()
            .status,
        400
    );
}

/// Each failed request answers the status of its error's reaction: 400 for an id that names
/// a path, 507 below the rig's storage reserve, 409 for a stop with nothing recording; the
/// OpenAPI document lists them.
#[test]
fn failed_requests_answer_their_reactions_status() {
    let tmp = TempDir::new("reaction");
    // 1e12 MB (an exabyte) is more than any disk has free.
    let reserve = "[storage]\nroot = \"sessions\"\nmin_free_mb = 1000000000000\n";
    let (_, rig) = write_rig(tmp.path(), &rig_text(1, 64, 48, 30.0, SIM, reserve));
    let server = serve_background(start(&rig, &tmp.path().join("s"), 1.0), None);
    let c = Client::new(server.addr.to_string(), None);
    let bad_id = c
        .post("/record/start", Some(&json!({"id": "a/b"})))
        .unwrap();
    assert_eq!(bad_id.status, 400, "{}", bad_id.text());
    let full = c.post("/record/start", Some(&json!({"id": "m"}))).unwrap();
    assert_eq!(full.status, 507, "{}", full.text());
    assert!(full.text().contains("min_free_mb"), "{}", full.text());
    assert!(!tmp.path().join("s/m").exists());
    let stop = c.post("/record/stop", None).unwrap();
    assert_eq!(stop.status, 409, "{}", stop.text());
    let api = c.get("/openapi.json").unwrap().json().unwrap();
    for (path, method, code) in [
        ("/record/start", "post", "400"),
        ("/record/start", "post", "507"),
        ("/record/stop", "post", "409"),
        ("/trigger", "post", "503"),
    ] {
        assert!(
            api["paths"][path][method]["responses"][code].is_object(),
            "openapi: {method} {path} lacks {code}"
        );
    }
}

#[test]
fn with_a_token_every_request_needs_it() {
    let tmp = TempDir::new("token");
    let (_, rig) = write_rig(tmp.path(), &rig_text(1, 64, 48, 30.0, SIM, ""));
    let token = "correct-horse-battery-staple".to_string();
    let server = serve_background(start(&rig, &tmp.path().join("s"), 1.0), Some(token.clone()));
    let anon = Client::new(server.addr.to_string(), None);
    let wrong = Client::new(
        server.addr.to_string(),
        Some("correct-horse-battery-stapl".into()),
    );
    let good = Client::new(server.addr.to_string(), Some(token));
    for path in [
        "/healthz",
        "/status",
        "/cameras",
        "/metrics",
        "/openapi.json",
        "/sessions",
    ] {
        assert_eq!(anon.get(path).unwrap().status, 401, "{path} without token");
        assert_eq!(
            wrong.get(path).unwrap().status,
            401,
            "{path} with a wrong token"
        );
        assert_eq!(good.get(path).unwrap().status, 200, "{path} with the token");
    }
    assert_eq!(anon.post("/record/start", None).unwrap().status, 401);
    assert!(
        !tmp.path().join("s").exists(),
        "an unauthenticated start wrote nothing"
    );
}

/// Reports features on a 4-pixel lattice over the left half of the image (a stand-in for a
/// chessboard detector that sees the target only on the left).
struct LeftHalf;
impl FeatureDetector for LeftHalf {
    fn detect(&mut self, _camera: usize, img: &ImageU8) -> Vec<[f64; 2]> {
        let mut out = Vec::new();
        for y in (0..img.height).step_by(4) {
            for x in (0..img.width / 2).step_by(4) {
                out.push([x as f64, y as f64]);
            }
        }
        out
    }
}

#[test]
fn calibration_session_reports_coverage_per_camera() {
    let tmp = TempDir::new("cov");
    let (_, rig) = write_rig(tmp.path(), &rig_text(2, 64, 48, 30.0, SIM, ""));
    let p = start(&rig, &tmp.path().join("s"), 5.0);
    p.set_detector(Box::new(LeftHalf));
    let server = serve_background(p, None);
    let c = Client::new(server.addr.to_string(), None);
    assert!(c.get("/status").unwrap().json().unwrap()["calibration_coverage"].is_null());
    let r = c
        .post(
            "/record/start",
            Some(&json!({"id": "cal", "kind": "calibration"})),
        )
        .unwrap();
    assert_eq!(r.status, 201, "{}", r.text());
    wait_until("coverage", || {
        let st = c.get("/status").unwrap().json().unwrap();
        st["calibration_coverage"][1]["images"]
            .as_u64()
            .unwrap_or(0)
            >= 2
    });
    let st = c.get("/status").unwrap().json().unwrap();
    let (gx, gy) = COVERAGE_GRID;
    for cam in st["calibration_coverage"].as_array().unwrap() {
        let covered: Vec<bool> = cam["covered"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_bool().unwrap())
            .collect();
        assert_eq!(covered.len(), (gx * gy) as usize);
        for (i, &cov) in covered.iter().enumerate() {
            let left = (i as u32 % gx) < gx / 2;
            assert_eq!(cov, left, "camera {} cell {i}", cam["camera"]);
        }
        assert_eq!(cam["fraction"], 0.5);
    }
    c.post("/record/stop", None).unwrap();
    assert!(c.get("/status").unwrap().json().unwrap()["calibration_coverage"].is_null());
}

#[test]
fn binary_refuses_non_loopback_without_token_and_ctl_drives_it() {
    let tmp = TempDir::new("bin");
    let (rig_path, _) = write_rig(tmp.path(), &rig_text(2, 64, 48, 30.0, SIM, ""));
    let exe = env!("CARGO_BIN_EXE_parallax");
    let out = Command::new(exe)
        .args(["daemon", "--listen", "0.0.0.0:0", "--rig"])
        .arg(&rig_path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("refusing"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let port_file = tmp.path().join("addr");
    let storage = tmp.path().join("s");
    let mut daemon = Command::new(exe)
        .args(["daemon", "--listen", "127.0.0.1:0", "--speed", "5", "--rig"])
        .arg(&rig_path)
        .arg("--storage")
        .arg(&storage)
        .arg("--port-file")
        .arg(&port_file)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_until("the daemon to listen", || port_file.exists());
    let addr = std::fs::read_to_string(&port_file).unwrap();
    let ctl = |args: &[&str]| {
        let o = Command::new(exe)
            .args(["ctl", "--addr", &addr])
            .args(args)
            .output()
            .unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stdout).to_string(),
        )
    };
    let (ok, text) = ctl(&["record", "start", "--id", "viactl"]);
    assert!(ok, "{text}");
    wait_until("frames", || {
        let (_, t) = ctl(&["status"]);
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        v["recording"]["framesets_written"].as_u64().unwrap_or(0) > 20
    });
    // Case 11: `parallax ctl status | head -1` — the reader goes away; no panic.
    let mut piped = Command::new(exe)
        .args(["ctl", "--addr", &addr, "status"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(piped.stdout.take());
    let out = piped.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && !err.contains("panicked"),
        "{:?}: {err}",
        out.status
    );
    let (ok, text) = ctl(&["record", "stop"]);
    assert!(ok, "{text}");
    let (ok, text) = ctl(&["sessions"]);
    assert!(ok && text.contains("viactl"), "{text}");
    let (ok, _) = ctl(&["record", "stop"]);
    assert!(!ok, "stopping twice is an error");
    // SIGTERM: the daemon shuts down cleanly.
    unsafe { libc::kill(daemon.id() as i32, libc::SIGTERM) };
    let mut status = None;
    for _ in 0..200 {
        if let Some(s) = daemon.try_wait().unwrap() {
            status = Some(s);
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = status.unwrap_or_else(|| {
        let _ = daemon.kill();
        panic!("daemon did not stop on SIGTERM")
    });
    assert!(status.success(), "{status:?}");
    assert_eq!(
        SessionReader::open(&storage.join("viactl"))
            .unwrap()
            .manifest()
            .state,
        SessionState::Stopped
    );
}

// ---- Issue 13: the browser next door ------------------------------------------------------

/// Sends one raw HTTP/1.1 request (`head` without the final blank line) and returns the status.
fn raw_status(addr: SocketAddr, head: &str, body: &str) -> u16 {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(WAIT_LIMIT)).unwrap();
    let req = format!(
        "{head}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).unwrap();
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out);
    text.split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {text:?}"))
}

/// Case 1: a page on another site (foreign Origin), a rebound name (foreign Host), and a
/// "simple" form/text POST all get refused before any handler runs, on every mutating endpoint;
/// nothing is recorded or triggered. The same requests from `Client` (what `parallax ctl` uses)
/// work, and `--allow-host` names are let through.
#[test]
fn cross_site_requests_are_refused_and_change_nothing() {
    let tmp = TempDir::new("xsite");
    let (_, rig) = write_rig(tmp.path(), &rig_text(1, 64, 48, 30.0, SIM, ""));
    let storage = tmp.path().join("s");
    let mut state = AppState::new(start(&rig, &storage, 2.0), None);
    state.allow_hosts = vec!["rig.lab.example".into()];
    let server = serve_state(state);
    let a = server.addr;
    let port = a.port();
    let json = "Content-Type: application/json";
    let start_body = r#"{"id":"evil"}"#;
    for (path, body) in [
        ("/record/start", start_body),
        ("/record/stop", ""),
        ("/trigger", r#"{"count":5}"#),
    ] {
        let cases = [
            // fetch(…, {mode: 'no-cors'}) from a page elsewhere.
            (
                format!("POST {path} HTTP/1.1\r\nHost: {a}\r\nOrigin: http://attacker.example\r\n{json}"),
                403,
            ),
            // A sandboxed frame or file:// page.
            (format!("POST {path} HTTP/1.1\r\nHost: {a}\r\nOrigin: null\r\n{json}"), 403),
            // Another server on localhost (another port) is another origin.
            (
                format!("POST {path} HTTP/1.1\r\nHost: {a}\r\nOrigin: http://127.0.0.1:1\r\n{json}"),
                403,
            ),
            // DNS rebinding: the attacker's name resolving to 127.0.0.1.
            (
                format!("POST {path} HTTP/1.1\r\nHost: attacker.example:{port}\r\n{json}"),
                403,
            ),
            (format!("POST {path} HTTP/1.1\r\nHost: {a}\r\nSec-Fetch-Site: cross-site\r\n{json}"), 403),
            // A form post: no preflight, so it must not reach the handler.
            (
                format!("POST {path} HTTP/1.1\r\nHost: {a}\r\nContent-Type: text/plain"),
                415,
            ),
            (format!("POST {path} HTTP/1.1\r\nHost: {a}"), 415),
        ];
        for (head, want) in cases {
            assert_eq!(raw_status(a, &head, body), want, "{head}");
        }
    }
    // Reads that leak data after rebinding are refused too.
    for path in ["/status", "/preview/c0.jpg", "/sessions", "/metrics"] {
        let head = format!("GET {path} HTTP/1.1\r\nHost: attacker.example:{port}");
        assert_eq!(raw_status(a, &head, ""), 403, "{path}");
    }
    // The cross-site websocket upgrade is refused.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://{a}/events").into_client_request().unwrap();
        req.headers_mut()
            .insert("Origin", "http://attacker.example".parse().unwrap());
        let err = tokio_tungstenite::connect_async(req).await.unwrap_err();
        assert!(err.to_string().contains("403"), "{err}");
    });
    // Nothing changed.
    let c = Client::new(a.to_string(), None);
    let st = c.get("/status").unwrap().json().unwrap();
    assert!(st["recording"].is_null(), "{st}");
    assert!(!storage.join("evil").exists());
    // Same-origin, allow-listed and plain clients work.
    let same = format!(
        "GET /status HTTP/1.1\r\nHost: localhost:{port}\r\nOrigin: http://localhost:{port}"
    );
    assert_eq!(raw_status(a, &same, ""), 200);
    let proxied =
        "GET /status HTTP/1.1\r\nHost: rig.lab.example\r\nOrigin: https://rig.lab.example";
    assert_eq!(raw_status(a, proxied, ""), 200);
    let r = c.post("/record/start", Some(&json!({"id": "ok"}))).unwrap();
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(c.post("/record/stop", None).unwrap().status, 200);
    assert!(storage.join("ok").is_dir());
}

/// Case 11: `/status` and `/metrics` answer while the simulator's clock is held by capture
/// work (here: a gate the test holds), instead of queueing behind it.
#[test]
fn status_does_not_wait_on_capture_work() {
    use parallax::capture::pipeline::PipelineConfig;
    use parallax::capture::registry::{open_rig, RigClock};
    let tmp = TempDir::new("busy");
    let (_, rig) = write_rig(tmp.path(), &rig_text(1, 64, 48, 30.0, SIM, ""));
    let mut capture = open_rig(&rig, None).unwrap();
    let gate = Arc::new(std::sync::Mutex::new(()));
    if let RigClock::Virtual { now, advance } = capture.clock.clone() {
        let g = gate.clone();
        capture.clock = RigClock::Virtual {
            now: Arc::new(move || {
                let _held = g.lock().unwrap_or_else(|p| p.into_inner());
                now()
            }),
            advance,
        };
    } else {
        panic!("the sim rig has a virtual clock");
    }
    let cfg = PipelineConfig::new(&rig, tmp.path().join("s"));
    let p = Pipeline::start(rig.clone(), capture, cfg).unwrap();
    let server = serve_background(p, None);
    let c = Client::new(server.addr.to_string(), None);
    assert_eq!(c.get("/status").unwrap().status, 200);
    let busy = gate.lock().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let c2 = c.clone();
    std::thread::spawn(move || {
        let _ = tx.send((
            c2.get("/status").map(|r| r.status).ok(),
            c2.get("/metrics").map(|r| r.status).ok(),
        ));
    });
    // A hang detector, not a timing assertion: the answer needs no capture work at all.
    let got = rx.recv_timeout(WAIT_LIMIT);
    drop(busy);
    assert_eq!(
        got.ok(),
        Some((Some(200), Some(200))),
        "/status or /metrics waited on the capture clock"
    );
}

/// Case 8: a token file others can read or write is refused, and so is one that never ends.
#[test]
fn token_file_must_be_owner_only_and_is_read_bounded() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = TempDir::new("tok");
    let f = tmp.path().join("token");
    std::fs::write(&f, "correct-horse-battery-staple\n").unwrap();
    for mode in [0o666, 0o644, 0o640, 0o620] {
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(mode)).unwrap();
        let e = parallax::daemon::read_token(&f).unwrap_err().to_string();
        assert!(
            e.contains("chmod 600") && e.contains("token"),
            "{mode:o}: {e}"
        );
    }
    std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
    assert_eq!(
        parallax::daemon::read_token(&f).unwrap(),
        "correct-horse-battery-staple"
    );
    let e = parallax::daemon::read_token(std::path::Path::new("/dev/zero"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/dev/zero") && e.contains("device"), "{e}");
    let big = tmp.path().join("big");
    std::fs::write(&big, vec![b'a'; 1 << 20]).unwrap();
    std::fs::set_permissions(&big, std::fs::Permissions::from_mode(0o600)).unwrap();
    let e = parallax::daemon::read_token(&big).unwrap_err().to_string();
    assert!(e.contains("bytes"), "{e}");
    // The binary refuses to start with a world-writable token.
    std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o666)).unwrap();
    let (rig_path, _) = write_rig(tmp.path(), &rig_text(1, 64, 48, 30.0, SIM, ""));
    let out = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["daemon", "--listen", "127.0.0.1:0", "--token-file"])
        .arg(&f)
        .arg("--rig")
        .arg(&rig_path)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("chmod 600"));
}
