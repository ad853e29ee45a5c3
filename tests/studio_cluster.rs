//! A studio over NATS on loopback (`cluster` feature): a `nats-server` started here, three
//! simulated capture hosts with four cameras each (each its own pipeline, daemon HTTP API on
//! its own port, host agent with its own clock offset), and the coordinator.
//!
//! * `studio_12_cameras_record_gather_calibrate`: a 12-camera calibration session (the
//!   simulated dome, its calibration dance rendered by the hosts' sim cameras through the
//!   library path: `SimHost` with a `DanceSource` per host) recorded on the three hosts,
//!   gathered into one session folder, every frameset complete and holding the right frames,
//!   then calibrated as one 12-camera rig and scored against the simulator's truth.
//! * `studio_faults`: one host is a real `parallax daemon --cluster` process, killed with
//!   SIGKILL mid-session and restarted (it rejoins as a new part); another host's clock is
//!   stepped by 5 ms; the engine's server is killed and restarted mid-session.
//!
//! * `studio_trigger_box`: one simulated trigger box (the box's firmware on a pty) read by
//!   `parallax studio box`, which publishes its pulses; three `parallax daemon --cluster
//!   --studio-sync trigger-box` processes whose sim cameras expose on those pulses, one of
//!   them missing 3 of every 16 pulses. Their heartbeats report the pulses seen and missed;
//!   the gathered session merges by pulse number: every frameset complete but those pulses,
//!   which lack that host's cameras with the reason, and no frame shifted onto another pulse.
//!
//! All skip without `nats-server` and fail without it under `PARALLAX_REQUIRE_TOOLS=1`.
#![cfg(feature = "cluster")]

mod calib_session_common;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use calib_session_common::{assert_score, repo, tmp_dir};
use parallax::cluster::server::{find_nats_server, NatsServer};
use parallax::cluster::simhost::{SimHost, SimHostOptions};
use parallax::cluster::studio::{Studio, StudioView};
use parallax::record::{SessionKind, SessionReader};
use parallax_calib::calibration::truth::{score, Truth};
use parallax_calib::calibration::CalibrateOptions;
use parallax_calib::{LensModelKind, Target};
use parallax_core::frame::Payload;
use parallax_core::Rig;
use parallax_sim::rig::FrameSource;
use parallax_sim::rig::RenderRequest;
use parallax_sim::session::source::{DanceSource, RecordedPose, SlotClock};
use parallax_sim::session::{SimSession, SimSessionOptions};
use parallax_studio::{gather, StudioFile};

/// The dome at a fifth of its 2448 px (as `calib_session_dome`): 12 cameras render and detect
/// in reasonable time in a debug build.
const WIDTH: u32 = 480;
/// Three board poses per camera (`calib_session_dome` explains why fewer is luck).
const POSES: usize = 36;
/// Period of the studio's trigger schedules (the 12-camera test fires one trigger per
/// schedule, each once the previous frameset is written everywhere: the sim cameras run on a
/// virtual clock that each trigger moves one rig period, so a frameset must be rendered,
/// grouped and written before the next trigger moves the clock past the grouper's timeout;
/// at load 30 on two cores a host's four 480 px images took over 1.5 s).
const TRIGGER_PERIOD_NS: i64 = 1_500_000_000;
/// Host clock offsets: hundreds of ms apart, one negative, as unsynchronised PCs are; far
/// apart so that a host firing by its own clock instead of studio time is beyond any
/// tolerance (see `DOME_SYNC_TOLERANCE_US`).
const OFFSETS_NS: [i64; 3] = [0, 237_000_000, -420_000_000];
/// Sync tolerance of the 12-camera test's studio rig, µs. Its sim cameras show the pose of
/// their trigger's count (a virtual clock), so firing skew cannot blur its data, and software
/// triggers of three "hosts" sharing two loaded cores spread by up to 18 ms (measured at load
/// 19; 4 ms is exceeded by 14 of 36 triggers there): at the fault rig's 4 ms the test would
/// calibrate on what the scheduler left. 60 ms is 3x that worst spread and 4x below the
/// smallest offset difference between hosts (237 ms), so a host that fired by a wrong
/// clock still flags every frameset and fails the test.
const DOME_SYNC_TOLERANCE_US: f64 = 60_000.0;
/// Sync tolerance of the fault test's rig, µs. Below the 5 ms step, so the step is also seen
/// as trigger spread.
const TEST_SYNC_TOLERANCE_US: f64 = 4000.0;
/// Free-space floor of the test recordings, MB (the fault rig's too).
const TEST_MIN_FREE_MB: i64 = 64;
/// Framesets the 12-camera test accepts flagged for trigger spread: one in twelve (each
/// camera keeps at least two of its three own poses on average). More means the firing is
/// broken, or the machine too loaded for this test to say anything about calibration.
const MAX_SPREAD_FLAGGED: usize = POSES / 12;
/// Longest wait for a host to do what the studio asked (no wall-time assertion: a bound so a
/// broken studio fails instead of hanging).
const PATIENCE: Duration = Duration::from_secs(600);

// Calibration tolerances: `calib_session_dome`'s (same rig, same dance, same resolution),
// whose measured values and margins are documented there.
const FOCAL_TOL_PCT: f64 = 0.25;
const PP_TOL_PX: f64 = 2.0;
const ROT_TOL_DEG: f64 = 0.3;
/// Camera centres once the rig frame's tilt is removed (see `rig_tilt`).
const TRANS_TOL_MM: f64 = 5.0;
const DIFF_TOL_PX: f64 = 0.5;
/// The score measures translations in camera 0's frame, so an error θ of camera 0's own
/// orientation (its principal point trading with rotation on 14 views: δ px tilt it by δ/f)
/// moves every other camera by its distance from camera 0 times θ. Measured on this dome,
/// directly written without a studio, two noise realisations of the same truth: camera 0's
/// principal point off 0.08 px (worst camera 1.4 mm) and 0.69 px (1.8 mrad: 9.4 mm at the
/// cameras opposite). So the score's translations get the tilt the rotation tolerance allows
/// at the dome's span (cameras 3 m from the centre: 6 m apart), and the centres are checked
/// at `TRANS_TOL_MM` with the tilt removed.
const DOME_SPAN_MM: f64 = 6000.0;
const TRANS_TOL_CAM0_FRAME_MM: f64 =
    TRANS_TOL_MM + DOME_SPAN_MM * ROT_TOL_DEG * (std::f64::consts::PI / 180.0);

/// The trigger-box test runs alone: its five processes on a loaded two-core machine delay
/// the fault test's firing threads by milliseconds, beyond that test's half-step margin. The
/// other two run side by side as before (read locks).
static ALONE: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn nats_or_skip(test: &str) -> Option<PathBuf> {
    match find_nats_server() {
        Some(p) => Some(p),
        None if parallax_core::require_tools() => {
            panic!("{test}: nats-server not found and PARALLAX_REQUIRE_TOOLS=1 (apt-get install nats-server)")
        }
        None => {
            eprintln!("{test}: skipped, nats-server not found (apt-get install nats-server)");
            None
        }
    }
}

fn dome_board() -> Target {
    Target::Chessboard {
        rows: 8,
        cols: 11,
        square_m: 0.10,
    }
}

/// `rigs/sim-dome-12.toml` binned to `WIDTH` (focal and principal point scaled, pixel centres
/// at integers: c' = (c + 0.5)·s − 0.5, and the simulator's principal-point jitter, in pixels,
/// scaled too), with no simulated drops or corrupt frames: this test checks the studio, the
/// fault test checks the faults. Binned so, its true cameras are `calib_session_dome`'s
/// (which scales the simulated cameras after the jitter), whose tolerances this test uses.
/// Left at full-resolution pixels, the jitter is 5x too large: camera 0's true principal point
/// then lies ~5 px from its nominal, and calibrating that dome (directly written, no studio)
/// gave camera 0 a 0.69 px principal-point error — a 1.8 mrad tilt of the rig frame, 9.4 mm at
/// the cameras 6 m across the dome — against 0.08 px and 1.4 mm with the jitter binned.
fn dome_rig_text() -> String {
    let text = std::fs::read_to_string(repo("rigs/sim-dome-12.toml")).unwrap();
    let mut doc: toml::Table = toml::from_str(&text).unwrap();
    let mut scale = None;
    for cam in doc["camera"].as_array_mut().unwrap() {
        let c = cam.as_table_mut().unwrap();
        let res = c["resolution"].as_array().unwrap();
        let (w, h) = (res[0].as_integer().unwrap(), res[1].as_integer().unwrap());
        let s = WIDTH as f64 / w as f64;
        assert!(
            scale.is_none_or(|x| x == s),
            "the dome's cameras differ in width"
        );
        scale = Some(s);
        c.insert(
            "resolution".into(),
            toml::Value::Array(vec![
                (WIDTH as i64).into(),
                ((h as f64 * s).round() as i64).into(),
            ]),
        );
        let lens = c["lens"].as_table_mut().unwrap();
        let k = lens["intrinsics"].as_array_mut().unwrap();
        for (i, v) in k.iter_mut().enumerate().take(4) {
            let x = v.as_float().unwrap();
            *v = (if i < 2 { x * s } else { (x + 0.5) * s - 0.5 }).into();
        }
    }
    // Software triggers on a loaded two-core test machine: a firing thread can wait
    // milliseconds for a core, so the dome's 100 µs (a hardware-trigger figure) would flag
    // framesets for scheduling, not for the studio; `parallax bench studio` measures the skew.
    doc["rig"]
        .as_table_mut()
        .unwrap()
        .insert("sync_tolerance_us".into(), DOME_SYNC_TOLERANCE_US.into());
    // The dome's 16 GB free-space floor is a production figure; this session writes ~50 MB,
    // and on a shared test machine the floor stopped a recording with 17 GB free.
    doc["storage"]
        .as_table_mut()
        .unwrap()
        .insert("min_free_mb".into(), TEST_MIN_FREE_MB.into());
    let sim = doc["sim"].as_table_mut().unwrap();
    let jitter = sim["lens_jitter"].as_table_mut().unwrap();
    let center_px = jitter["center_px"].as_float().unwrap() * scale.unwrap();
    jitter.insert("center_px".into(), center_px.into());
    sim.insert("drop_rate".into(), 0.0.into());
    sim.insert("corrupt_rate".into(), 0.0.into());
    toml::to_string(&doc).unwrap()
}

const DOME_STUDIO: &str = r#"
[studio]
id = "dome"
rig = "dome-480.toml"
[[host]]
id = "h0"
cameras = ["dome00", "dome01", "dome02", "dome03"]
[[host]]
id = "h1"
cameras = ["dome04", "dome05", "dome06", "dome07"]
[[host]]
id = "h2"
cameras = ["dome08", "dome09", "dome10", "dome11"]
"#;

/// A host's cameras drawing from the studio's dance: host camera `i` is studio camera `map[i]`.
struct HostDance {
    inner: DanceSource,
    map: Vec<usize>,
}

impl FrameSource for HostDance {
    fn supports(&self, format: parallax_core::frame::PixelFormat) -> bool {
        self.inner.supports(format)
    }
    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        let mut r = req.clone();
        r.camera_index = self.map[req.camera_index];
        self.inner.render(&r)
    }
}

async fn wait_for(studio: &Studio, what: &str, ok: impl Fn(&StudioView) -> bool) -> StudioView {
    let t0 = Instant::now();
    loop {
        let v = studio.view();
        if ok(&v) {
            return v;
        }
        assert!(
            t0.elapsed() < PATIENCE,
            "{what}: not after {PATIENCE:?}: {}",
            serde_json::to_string_pretty(&serde_json::to_value(&v.hosts).unwrap()).unwrap()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// One raw HTTP/1.1 request to `addr`; the status code.
async fn raw_http(addr: std::net::SocketAddr, request: String) -> u16 {
    tokio::task::spawn_blocking(move || {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(request.as_bytes()).unwrap();
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf).to_string();
        text.split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or(0)
    })
    .await
    .unwrap()
}

/// The studio's HTTP API keeps the daemon's rules: a rebound Host, a cross-site Origin and a
/// non-JSON POST are refused before any handler; a plain local GET is answered; with a token,
/// a request without it or with another is refused.
async fn check_studio_api(studio: &Studio) {
    use parallax::cluster::studio::{router, ApiState};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let state = Arc::new(ApiState {
        studio: studio.clone(),
        token: None,
    });
    let app = router(state, addr, Vec::new());
    let server = tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    let host = format!("127.0.0.1:{}", addr.port());
    let get = |h: &str, extra: &str| {
        format!("GET /status HTTP/1.1\r\nHost: {h}\r\n{extra}Connection: close\r\n\r\n")
    };
    assert_eq!(raw_http(addr, get(&host, "")).await, 200);
    assert_eq!(raw_http(addr, get("rebind.example:80", "")).await, 403);
    assert_eq!(
        raw_http(addr, get(&host, "Origin: http://evil.example\r\n")).await,
        403
    );
    let post = format!(
        "POST /session/stop HTTP/1.1\r\nHost: {host}\r\nContent-Type: text/plain\r\n\
         Content-Length: 2\r\nConnection: close\r\n\r\n{{}}"
    );
    assert_eq!(raw_http(addr, post).await, 415);
    server.abort();
    // With a token (`--token-file`): every route wants it, as the daemon's do.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let state = Arc::new(ApiState {
        studio: studio.clone(),
        token: Some("studio-test-token".into()),
    });
    let app = router(state, addr, Vec::new());
    let server = tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    let host = format!("127.0.0.1:{}", addr.port());
    assert_eq!(raw_http(addr, get(&host, "")).await, 401);
    assert_eq!(
        raw_http(addr, get(&host, "Authorization: Bearer wrong-token\r\n")).await,
        401
    );
    assert_eq!(
        raw_http(
            addr,
            get(&host, "Authorization: Bearer studio-test-token\r\n")
        )
        .await,
        200
    );
    server.abort();
}

/// The gathered folder's consumers see the studio's verdict: the reader's complete framesets
/// are the studio's complete ones, OUT_OF_SYNC marks every frame of the framesets in doubt as
/// a whole and no other, `usable_framesets` (calibrate, recon, export) counts them as such and
/// `session check` reports them.
fn check_gathered_flags(gathered: &Path, report: &parallax_studio::GatherReport) {
    use parallax_core::FrameFlags;
    let reader = SessionReader::open(gathered).unwrap();
    let studio_incomplete: std::collections::BTreeSet<u64> =
        report.incomplete.iter().map(|f| f.studio_seq).collect();
    let doubted: std::collections::BTreeSet<u64> = report
        .incomplete
        .iter()
        .filter(|f| !f.flags.is_empty())
        .map(|f| f.studio_seq)
        .collect();
    let complete: std::collections::BTreeSet<u64> =
        reader.complete_framesets().into_iter().collect();
    assert_eq!(complete.len(), report.framesets_complete);
    assert!(
        complete.is_disjoint(&studio_incomplete),
        "the reader uses framesets the studio marked incomplete: {:?}",
        complete
            .intersection(&studio_incomplete)
            .collect::<Vec<_>>()
    );
    for r in reader.rows() {
        let oos = FrameFlags(r.flags).contains(FrameFlags::OUT_OF_SYNC);
        assert_eq!(
            oos,
            doubted.contains(&r.frameset),
            "{} frameset {}: OUT_OF_SYNC {oos}",
            r.camera,
            r.frameset
        );
    }
    let ids: Vec<String> = reader
        .manifest()
        .cameras
        .iter()
        .map(|c| c.id.clone())
        .collect();
    let ids: Vec<&str> = ids.iter().map(String::as_str).collect();
    let (used, counts) = reader.usable_framesets(None, &ids);
    assert_eq!(used.len(), report.framesets_complete);
    let framesets_with_rows: std::collections::BTreeSet<u64> =
        reader.rows().iter().map(|r| r.frameset).collect();
    let doubted_with_rows = doubted.intersection(&framesets_with_rows).count();
    assert!(
        counts.out_of_sync_framesets_skipped <= doubted_with_rows,
        "{counts:?}, {doubted_with_rows} framesets in doubt"
    );
    let check = parallax::record::check_session(gathered, false).unwrap();
    assert_eq!(check.framesets_complete as usize, report.framesets_complete);
    assert_eq!(check.framesets_out_of_sync as usize, doubted_with_rows);
    eprintln!(
        "gathered: {} complete, {} in doubt (OUT_OF_SYNC), {counts:?}",
        report.framesets_complete,
        doubted.len()
    );
}

fn host_status<'a>(
    v: &'a StudioView,
    host: &str,
) -> Option<&'a parallax::cluster::proto::HostStatus> {
    v.hosts.iter().find(|h| h.host == host)?.status.as_ref()
}

#[test]
fn studio_12_cameras_record_gather_calibrate() {
    let Some(bin) = nats_or_skip("studio_12_cameras_record_gather_calibrate") else {
        return;
    };
    let _shared = ALONE.read().unwrap_or_else(|e| e.into_inner());
    let dir = tmp_dir("studio12");
    std::fs::write(dir.join("dome-480.toml"), dome_rig_text()).unwrap();
    std::fs::write(dir.join("studio.toml"), DOME_STUDIO).unwrap();
    let studio = StudioFile::load(&dir.join("studio.toml")).unwrap();
    assert_eq!(studio.rig.cameras.len(), 12);
    let mut o = SimSessionOptions::from_rig(&studio.rig).unwrap();
    o.target = dome_board();
    o.dance.n_poses = POSES;
    let session = Arc::new(SimSession::new(o).unwrap());
    assert_eq!(session.poses.len(), POSES);
    let server = NatsServer::start(&bin, &dir.join("nats")).unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let gathered = dir.join("gathered");
    let (manifest, host_dirs) = rt.block_on(async {
        let coordinator = Studio::start(&server.url(), studio.clone()).await.unwrap();
        let mut hosts = Vec::new();
        for (h, offset) in studio.hosts.iter().zip(OFFSETS_NS) {
            let rig = Rig::parse(
                &studio.host_rig_toml(&h.id).unwrap(),
                format!("{}.toml", h.id),
            )
            .unwrap();
            let map = rig
                .cameras
                .iter()
                .map(|c| {
                    studio
                        .rig
                        .cameras
                        .iter()
                        .position(|s| s.id == c.id)
                        .unwrap()
                })
                .collect();
            let source = HostDance {
                inner: DanceSource::new(session.clone(), SlotClock::from_rig(&rig, POSES).unwrap()),
                map,
            };
            hosts.push(
                SimHost::start(SimHostOptions {
                    url: server.url(),
                    studio: studio.id.clone(),
                    host: h.id.clone(),
                    rig,
                    source: Some(Box::new(source)),
                    storage: dir.join("hosts").join(&h.id),
                    clock_offset_ns: offset,
                    follow: None,
                })
                .await
                .unwrap(),
            );
        }
        // Three daemons' APIs on three ports.
        let ports: std::collections::BTreeSet<u16> = hosts.iter().map(|h| h.http.port()).collect();
        assert_eq!(ports.len(), 3);
        coordinator.wait_settled(PATIENCE).await.unwrap();
        check_studio_api(&coordinator).await;
        // Each host's estimate finds its offset within its bound (+1 ms for the loaded machine).
        let v = coordinator.view();
        for (h, want) in studio.hosts.iter().zip(OFFSETS_NS) {
            let c = host_status(&v, &h.id).unwrap().clock.unwrap();
            assert!(
                (c.offset_ns - want).abs() <= c.bound_ns + 1_000_000,
                "{}: offset {} want {want} bound {}",
                h.id,
                c.offset_ns,
                c.bound_ns
            );
        }
        // One pose per studio trigger, held until every host has written its frameset (a
        // calibration dance's "hold still"): on a loaded machine a host renders its four
        // images more slowly than any fixed trigger rate, and a frame still rendering when the
        // next trigger moves its virtual clock on would be dropped by its grouper.
        coordinator
            .start_session("dance", SessionKind::Calibration, 0, TRIGGER_PERIOD_NS)
            .await
            .unwrap();
        for k in 1..=POSES as u64 {
            let t0 = parallax::cluster::studio::studio_now_ns()
                + parallax::cluster::studio::START_LEAD_NS;
            let answers = coordinator.fire(t0, TRIGGER_PERIOD_NS, 1).await.unwrap();
            assert!(
                answers.iter().all(|a| a.reply.as_ref().is_ok_and(|r| r.ok)),
                "trigger {k}: {answers:?}"
            );
            wait_for(&coordinator, &format!("frameset {k} written"), |v| {
                studio.hosts.iter().all(|h| {
                    host_status(v, &h.id)
                        .is_some_and(|s| s.triggers_fired == k && s.framesets_written == k)
                })
            })
            .await;
        }
        let (manifest, answers) = coordinator.stop_session().await.unwrap();
        assert!(
            answers.iter().all(|a| a.reply.as_ref().is_ok_and(|r| r.ok)),
            "{answers:?}"
        );
        let dirs: Vec<PathBuf> = manifest
            .parts
            .iter()
            .map(|p| PathBuf::from(&p.dir))
            .collect();
        for h in hosts {
            h.shutdown().await;
        }
        (manifest, dirs)
    });
    assert_eq!(manifest.parts.len(), 3, "{manifest:?}");
    let report = gather(&studio, &manifest, |p| PathBuf::from(&p.dir), &gathered).unwrap();
    assert_eq!(report.framesets, POSES);
    // Every frame of every frameset is there. A frameset may be in doubt only for its hosts'
    // software triggers firing further apart than the tolerance (a thread of a loaded machine
    // waiting for a core), and then its frames are flagged and skipped downstream.
    let spread: Vec<(u64, i64)> = report
        .incomplete
        .iter()
        .map(|f| (f.studio_seq, f.trigger_spread_ns))
        .collect();
    eprintln!("framesets in doubt for trigger spread (seq, ns): {spread:?}");
    assert!(
        report.incomplete.iter().all(|f| f.missing.is_empty()
            && f.trigger_spread_ns > studio.rig.sync_tolerance_ns
            && f.flags.len() == 1
            && f.flags[0].contains("trigger spread")),
        "incomplete framesets: {}",
        serde_json::to_string_pretty(&report.incomplete).unwrap()
    );
    assert!(
        report.incomplete.len() <= MAX_SPREAD_FLAGGED,
        "{} of {POSES} framesets flagged for trigger spread, want <= {MAX_SPREAD_FLAGGED}",
        report.incomplete.len()
    );
    check_gathered_flags(&gathered, &report);
    // Every part logged its clocks each heartbeat (what a part without a trigger log merges
    // by): the offsets in it are its host's own, within the estimator's bound (+1 ms for the
    // loaded machine, as above).
    for (part_dir, want) in host_dirs.iter().zip(OFFSETS_NS) {
        let path = part_dir.join(parallax_studio::clocklog::CLOCK_FILE);
        let log = std::fs::read_to_string(&path).unwrap();
        let recs: Vec<parallax_studio::clocklog::ClockRecord> = log
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert!(!recs.is_empty(), "{}: no clock record", path.display());
        for r in &recs {
            assert!(
                (r.offset_ns - want).abs() <= r.bound_ns + 1_000_000,
                "{}: {r:?}, host offset {want}",
                path.display()
            );
        }
    }
    // Correctly merged: the gathered frame of studio camera c at frameset k is, byte for byte,
    // the frame its host stored for its k-th trigger (every host fired trigger k as its own
    // k-th: one part each, from the pipeline's start).
    let reader = SessionReader::open(&gathered).unwrap();
    assert_eq!(reader.manifest().cameras.len(), 12);
    for part_dir in &host_dirs {
        let host = SessionReader::open(part_dir).unwrap();
        for row in host.rows() {
            let k = row.trigger_seq.unwrap();
            let g = reader
                .rows()
                .iter()
                .find(|r| r.frameset == k && r.camera == row.camera)
                .unwrap_or_else(|| panic!("{} trigger {k}: not gathered", row.camera));
            let a = std::fs::read(part_dir.join(&row.file)).unwrap();
            let b = std::fs::read(gathered.join(&g.file)).unwrap();
            assert!(
                a == b,
                "{} frameset {k}: gathered frame differs from the host's",
                row.camera
            );
        }
    }
    // One 12-camera rig.
    let truth_dir = dir.join("truth");
    std::fs::create_dir_all(&truth_dir).unwrap();
    let recorded: Vec<RecordedPose> = (0..POSES)
        .map(|k| RecordedPose {
            pose: k,
            frame: k as u32,
            cameras: vec![true; 12],
        })
        .collect();
    session
        .recorded_as(&recorded)
        .write_files(&truth_dir)
        .unwrap();
    let out = parallax_calib::session::run(
        &gathered,
        &dir.join("calib"),
        &parallax_calib::session::SessionOptions {
            target: dome_board(),
            rig: Some(&studio.rig),
            focal_px: None,
            calibrate: CalibrateOptions {
                lens_model: Some(LensModelKind::OpenCv5),
                ..Default::default()
            },
        },
    )
    .unwrap();
    assert_eq!(out.calibration.models.len(), 12);
    let truth = Truth::load(&truth_dir.join("truth.json")).unwrap();
    let s = score(&out.dataset, &truth, &out.calibration.models);
    assert_score(
        "studio-dome-12",
        &s,
        FOCAL_TOL_PCT,
        PP_TOL_PX,
        ROT_TOL_DEG,
        TRANS_TOL_CAM0_FRAME_MM,
        DIFF_TOL_PX,
    );
    let (tilt, centres) = rig_tilt(&out.dataset, &truth, &out.calibration.models);
    eprintln!(
        "rig frame tilt {:.3} mrad; camera centres with it removed, mm: {centres:.2?}",
        tilt * 1e3
    );
    assert!(
        tilt.to_degrees() <= ROT_TOL_DEG,
        "rig frame tilted {:.3}°",
        tilt.to_degrees()
    );
    for (c, e) in centres.iter().enumerate() {
        assert!(
            *e <= TRANS_TOL_MM,
            "camera {c}: centre {e:.2} mm from the truth once the rig frame's tilt is removed, tol {TRANS_TOL_MM}"
        );
    }
    // The backend over the job queue: the gathered session exported in two frameset ranges
    // by two `parallax worker`s sharing the queue, each range's report back on the results
    // subject and the export on disk.
    rt.block_on(export_by_workers(
        &server.url(),
        &studio.id,
        &gathered,
        &dir.join("calib"),
        &dir.join("jobs"),
    ));
    drop(server);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The rotation of the solved rig frame about its origin (camera 0) that best maps the solved
/// camera centres onto the true ones (linearised: the tilt is milliradians), its angle (rad),
/// and each camera's centre error after it (mm, dataset camera order).
fn rig_tilt(
    ds: &parallax_calib::dataset::Dataset,
    truth: &Truth,
    solved: &[parallax_calib::cameramodel::CameraModel],
) -> (f64, Vec<f64>) {
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let mut pairs = Vec::new();
    for (c, spec) in ds.cameras.iter().enumerate() {
        let t = truth.cameras.iter().find(|t| t.id == spec.id).unwrap();
        pairs.push((
            solved[c].rt_cam_from_rig.inverse().t,
            t.rt_cam_from_rig.inverse().t,
        ));
    }
    // min_ω Σ |t − (s + ω × s)|²: (Σ |s|²I − s sᵀ) ω = Σ s × (t − s).
    let mut a = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    for (s, t) in &pairs {
        let n2: f64 = s.iter().map(|x| x * x).sum();
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] += if i == j { n2 } else { 0.0 } - s[i] * s[j];
            }
        }
        let d = [t[0] - s[0], t[1] - s[1], t[2] - s[2]];
        let sd = cross(*s, d);
        for i in 0..3 {
            b[i] += sd[i];
        }
    }
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d0 = det(&a);
    assert!(
        d0.abs() > 1e-9,
        "camera centres are collinear: no tilt to remove"
    );
    let mut w = [0.0; 3];
    for (k, wk) in w.iter_mut().enumerate() {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *wk = det(&m) / d0;
    }
    let errs = pairs
        .iter()
        .map(|(s, t)| {
            let ws = cross(w, *s);
            (0..3)
                .map(|i| (t[i] - s[i] - ws[i]).powi(2))
                .sum::<f64>()
                .sqrt()
                * 1e3
        })
        .collect();
    ((w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt(), errs)
}

/// Workers sharing the job queue in [`export_by_workers`].
const WORKERS: usize = 2;

async fn export_by_workers(url: &str, studio: &str, rec: &Path, cal: &Path, out: &Path) {
    use futures_util::StreamExt;
    use parallax::cluster::worker::{results_subject, run_worker, submit, Job, JobResult};
    let client = parallax::cluster::connect(url, "test-jobs").await.unwrap();
    let js = async_nats::jetstream::new(client.clone());
    let mut results = client.subscribe(results_subject(studio)).await.unwrap();
    client.flush().await.unwrap();
    let reader = SessionReader::open(rec).unwrap();
    let sets = reader.complete_framesets();
    let half = sets[sets.len() / 2];
    let ranges = [(sets[0], half - 1), (half, *sets.last().unwrap())];
    let mut workers = Vec::new();
    for w in 0..WORKERS {
        let c = parallax::cluster::connect(url, &format!("test-worker-{w}"))
            .await
            .unwrap();
        let studio = studio.to_string();
        workers.push(tokio::spawn(async move {
            run_worker(c, &studio, &format!("w{w}"), None).await
        }));
    }
    for (i, r) in ranges.iter().enumerate() {
        let job = Job::Export {
            id: format!("export-{i}"),
            recording: rec.to_path_buf(),
            calibration: cal.to_path_buf(),
            format: "colmap".into(),
            out: out.join(format!("range-{i}")),
            framesets: Some(*r),
        };
        submit(&js, studio, &job).await.unwrap();
    }
    let mut got: std::collections::BTreeMap<String, JobResult> = Default::default();
    while got.len() < ranges.len() {
        let msg = tokio::time::timeout(PATIENCE, results.next())
            .await
            .expect("no job result")
            .unwrap();
        let r: JobResult = serde_json::from_slice(&msg.payload).unwrap();
        got.insert(r.id.clone(), r);
    }
    for w in workers {
        w.abort();
    }
    for (i, r) in ranges.iter().enumerate() {
        let res = &got[&format!("export-{i}")];
        assert!(res.ok, "export job {i}: {:?}", res.error);
        let report = res.report.as_ref().unwrap();
        let want = sets.iter().filter(|&&s| s >= r.0 && s <= r.1).count() as u64;
        assert_eq!(report["framesets_exported"], want, "job {i}: {report}");
        assert_eq!(report["images"], want * 12, "job {i}: {report}");
        let dir = out.join(format!("range-{i}"));
        assert!(dir.join("export.json").is_file(), "job {i}: no export.json");
        assert!(
            dir.join("sparse/cameras.txt").is_file(),
            "job {i}: no COLMAP cameras in {}",
            dir.display()
        );
    }
}

// ---- faults --------------------------------------------------------------------------------

/// Fault-test triggers: 10 Hz for 9 s — room for a kill, a rejoin and a server restart.
const FAULT_TRIGGERS: u64 = 90;
const FAULT_PERIOD_NS: i64 = 100_000_000;
/// Host h0's clock offset before its step.
const H0_OFFSET_NS: i64 = -8_000_000;
/// Frames of the last triggers before a SIGKILL may still be in the host pipeline's queues
/// (grouper, writer) and die with the process: a few framesets.
const KILL_QUEUE_LOSS: u64 = 5;
/// The clock step the issue names.
const STEP_NS: i64 = 5_000_000;
/// A detected step within this of 5 ms, and an offset estimate within this of the truth
/// before it: the estimator's bound on loopback is tens of µs; a loaded machine's round trips
/// can stretch to a few hundred µs.
const STEP_TOL_NS: i64 = 1_000_000;

/// 4 small GREY8 sim cameras per host (the test pattern, 96 px: the smallest that holds its
/// code), 3 hosts, exact sim.
fn fault_rig_text() -> String {
    let mut t = format!(
        "[rig]\nid = \"fault-12\"\nsync_tolerance_us = {TEST_SYNC_TOLERANCE_US:.1}\nrig_frame = \"free\"\n\
         [storage]\nroot = \"sessions\"\nmin_free_mb = {TEST_MIN_FREE_MB}\n[trigger]\nsource = \"software\"\nrate_hz = 10.0\n\
         [sim]\nseed = 5\ndrop_rate = 0.0\ncorrupt_rate = 0.0\n",
    );
    for i in 0..12 {
        t.push_str(&format!(
            "[[camera]]\nid = \"c{i:02}\"\nbackend = \"sim\"\nserial = \"SIM-FAULT-{i:02}\"\nresolution = [96, 16]\npixel_format = \"GREY8\"\n\
             fps = 10.0\nexposure_us = 1000.0\ncam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}.0, 0.0, 0.0] }}\n",
            i * 100
        ));
    }
    t
}

const FAULT_STUDIO: &str = r#"
[studio]
id = "faults"
rig = "fault-12.toml"
[[host]]
id = "h0"
cameras = ["c00", "c01", "c02", "c03"]
[[host]]
id = "h1"
cameras = ["c04", "c05", "c06", "c07"]
[[host]]
id = "h2"
cameras = ["c08", "c09", "c10", "c11"]
"#;

/// `parallax daemon --cluster` for host h1, as its own process.
fn spawn_daemon(dir: &Path, url: &str, offset_ns: i64) -> std::process::Child {
    std::process::Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["daemon", "--rig"])
        .arg(dir.join("h1.toml"))
        .args(["--listen", "127.0.0.1:0", "--storage"])
        .arg(dir.join("hosts").join("h1"))
        .args(["--cluster", url, "--host-id", "h1", "--studio-id", "faults"])
        .arg(format!("--sim-clock-offset-ns={offset_ns}"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .unwrap()
}

async fn sleep_until_studio(t_ns: i64) {
    let now = parallax::cluster::studio::studio_now_ns();
    if t_ns > now {
        tokio::time::sleep(Duration::from_nanos((t_ns - now) as u64)).await;
    }
}

#[test]
fn studio_faults() {
    let Some(bin) = nats_or_skip("studio_faults") else {
        return;
    };
    let _shared = ALONE.read().unwrap_or_else(|e| e.into_inner());
    let dir = tmp_dir("studio-faults");
    std::fs::write(dir.join("fault-12.toml"), fault_rig_text()).unwrap();
    std::fs::write(dir.join("studio.toml"), FAULT_STUDIO).unwrap();
    let studio = StudioFile::load(&dir.join("studio.toml")).unwrap();
    std::fs::write(dir.join("h1.toml"), studio.host_rig_toml("h1").unwrap()).unwrap();
    let mut server = NatsServer::start(&bin, &dir.join("nats")).unwrap();
    let url = server.url();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let mut daemon = spawn_daemon(&dir, &url, 25_000_000);
    let (manifest, t_kill, step_mono_ns, server_down) = rt.block_on(async {
        let coordinator = Studio::start(&url, studio.clone()).await.unwrap();
        let mut hosts = Vec::new();
        for (h, offset) in [("h0", H0_OFFSET_NS), ("h2", 61_000_000)] {
            let rig = Rig::parse(&studio.host_rig_toml(h).unwrap(), format!("{h}.toml")).unwrap();
            hosts.push(
                SimHost::start(SimHostOptions {
                    url: url.clone(),
                    studio: studio.id.clone(),
                    host: h.into(),
                    rig,
                    source: None,
                    storage: dir.join("hosts").join(h),
                    clock_offset_ns: offset,
                    follow: None,
                })
                .await
                .unwrap(),
            );
        }
        coordinator.wait_settled(PATIENCE).await.unwrap();
        let (active, _) = coordinator
            .start_session(
                "faulty",
                SessionKind::Scene,
                FAULT_TRIGGERS,
                FAULT_PERIOD_NS,
            )
            .await
            .unwrap();
        let t0 = active.schedules[0].t0_studio_ns;
        let at = |k: i64| t0 + k * FAULT_PERIOD_NS;

        // Host h1 killed at trigger ~15.
        sleep_until_studio(at(15)).await;
        daemon.kill().unwrap();
        daemon.wait().unwrap();
        let t_kill = parallax::cluster::studio::studio_now_ns();
        let v = wait_for(&coordinator, "h1 seen away", |v| {
            v.hosts
                .iter()
                .any(|h| h.host == "h1" && !h.online && !h.outages.is_empty())
        })
        .await;
        // The others keep recording meanwhile.
        for h in ["h0", "h2"] {
            assert!(
                v.hosts.iter().any(|x| x.host == h && x.online),
                "{h} offline"
            );
        }
        // Host h0's clock stepped by 5 ms just after trigger 30 (so trigger 31 is likely timed
        // by the stale offset before the step is confirmed).
        sleep_until_studio(at(30) + 10_000_000).await;
        let step_mono_ns = parallax_core::time::host_mono_now_ns();
        hosts[0].clock.step(STEP_NS);
        // h1 restarts and rejoins at ~trigger 35.
        sleep_until_studio(at(35)).await;
        daemon = spawn_daemon(&dir, &url, 25_000_000);
        let v = wait_for(&coordinator, "h1 rejoined", |v| {
            host_status(v, "h1").is_some_and(|s| s.part == Some(1) && s.triggers_fired > 0)
        })
        .await;
        let t_rejoin = host_status(&v, "h1").unwrap().last_studio_seq.unwrap();
        // The engine's server killed at trigger ~60 and back at ~70.
        sleep_until_studio(at(60)).await;
        server.kill();
        let down_from = parallax::cluster::studio::studio_now_ns();
        sleep_until_studio(at(70)).await;
        server.restart().unwrap();
        let down_to = parallax::cluster::studio::studio_now_ns();
        // Resync: every host heard again, every host still firing its schedule.
        wait_for(
            &coordinator,
            "all hosts back after the server restart",
            |v| {
                v.hosts.iter().all(|h| {
                    h.online
                        && h.status
                            .as_ref()
                            .is_some_and(|s| s.last_studio_seq.is_some_and(|q| q >= 72))
                })
            },
        )
        .await;
        sleep_until_studio(at(FAULT_TRIGGERS as i64) + 300_000_000).await;
        let v = coordinator.view();
        let steps = &host_status(&v, "h0").unwrap().steps;
        assert_eq!(steps.len(), 1, "h0 clock steps: {steps:?}");
        assert!(
            (steps[0].step_ns - STEP_NS).abs() <= STEP_TOL_NS,
            "h0 step {} ns, want {STEP_NS} ± {STEP_TOL_NS}",
            steps[0].step_ns
        );
        for h in ["h1", "h2"] {
            assert!(
                host_status(&v, h).unwrap().steps.is_empty(),
                "{h}: a step reported"
            );
        }
        // Heartbeats say how late each host fired (and at which priority).
        for h in ["h0", "h1", "h2"] {
            let t = host_status(&v, h).unwrap().fire_timing.clone().unwrap();
            eprintln!("{h}: heartbeat fire timing {t:?}");
            assert!(
                t.fired > 0 && t.late_p50_ns >= 0 && t.late_max_ns >= t.late_p50_ns,
                "{h}: {t:?}"
            );
        }
        let (manifest, answers) = coordinator.stop_session().await.unwrap();
        assert!(
            answers.iter().all(|a| a.reply.as_ref().is_ok_and(|r| r.ok)),
            "{answers:?}"
        );
        for h in hosts {
            h.shutdown().await;
        }
        let _ = t_rejoin;
        (manifest, t_kill, step_mono_ns, (down_from, down_to))
    });
    let _ = daemon.kill();
    let _ = daemon.wait();
    // Parts: h0, h1 (killed), h1 (rejoined), h2.
    let parts: Vec<(String, u32)> = manifest
        .parts
        .iter()
        .map(|p| (p.host.clone(), p.part))
        .collect();
    assert_eq!(
        parts,
        [
            ("h0".into(), 0),
            ("h1".into(), 0),
            ("h1".into(), 1),
            ("h2".into(), 0)
        ],
        "{manifest:?}"
    );
    let gathered = dir.join("gathered");
    let report = gather(&studio, &manifest, |p| PathBuf::from(&p.dir), &gathered).unwrap();
    assert_eq!(report.framesets, FAULT_TRIGGERS as usize);
    let schedule = manifest.schedule.unwrap();
    let incomplete: std::collections::BTreeMap<u64, &parallax_studio::MergedFrameset> = report
        .incomplete
        .iter()
        .map(|f| (f.studio_seq, f))
        .collect();
    let part_dir = |host: &str, part: u32| {
        let p = manifest
            .parts
            .iter()
            .find(|p| p.host == host && p.part == part)
            .unwrap();
        PathBuf::from(&p.dir)
    };
    let logs = |host: &str, part: u32| {
        parallax_studio::manifest::read_triggers(
            &part_dir(host, part).join("studio-triggers.jsonl"),
        )
        .unwrap()
    };
    let last_before = logs("h1", 0).iter().map(|t| t.studio_seq).max().unwrap();
    let first_back = logs("h1", 1).iter().map(|t| t.studio_seq).min().unwrap();
    assert!(
        first_back > last_before + 10,
        "h1 fired {last_before} then {first_back}"
    );
    // When the studio heard from h1 again (its first outage closed).
    let h1_back_ns = manifest.outages["h1"]
        .iter()
        .find(|o| o.from_studio_ns <= t_kill && o.to_studio_ns.is_some_and(|to| to > t_kill))
        .and_then(|o| o.to_studio_ns)
        .unwrap_or_else(|| panic!("no outage of h1 around its kill: {:?}", manifest.outages));
    let mut h1_away = 0;
    for seq in schedule.seqs() {
        let t = schedule.time_of(seq).unwrap();
        let f = incomplete.get(&seq);
        let missing: Vec<&parallax_studio::MissingFrame> =
            f.map(|f| f.missing.iter().collect()).unwrap_or_default();
        // h0 and h2 kept every frame, whatever happened to h1, the clock or the server; h1
        // lost frames only while it was dead (and the last ones it had queued when killed).
        for m in &missing {
            assert_eq!(m.host, "h1", "frameset {seq}: {m:?}");
            assert!(
                seq + KILL_QUEUE_LOSS >= last_before && seq < first_back,
                "frameset {seq}: h1 frame missing outside its death ({last_before}..{first_back}): {m:?}"
            );
        }
        if seq > last_before && seq < first_back {
            assert_eq!(missing.len(), 4, "frameset {seq}: {f:?}");
            if t > t_kill + parallax::cluster::studio::HOST_LOST_AFTER_NS && t < h1_back_ns {
                // Marked away by the studio, with the reason.
                assert!(
                    missing
                        .iter()
                        .all(|m| m.reason.contains("host `h1` away: no heartbeat")),
                    "frameset {seq}: {missing:?}"
                );
            }
            h1_away += 1;
        }
        // Recorded locally through the server's outage: nothing missing.
        if t > server_down.0 && t < server_down.1 {
            assert!(
                missing.is_empty(),
                "frameset {seq} during the server outage: {f:?}"
            );
        }
    }
    assert!(
        h1_away >= 10,
        "only {h1_away} framesets marked for the dead host"
    );
    // The step: every h0 trigger fired after the step but timed by the stale offset (the
    // "hosts" share one clock, so the step's moment is known here) is flagged as suspect, and
    // was indeed mis-timed by the step; flags name the step and sit just after trigger 30.
    // A trigger's error against its schedule is the lateness its host recorded (its firing
    // thread woke late: the scheduler's, tens of µs idle, milliseconds under load) plus the
    // error of the offset it was timed by. Only the second is the step's, so it is checked
    // alone, within the estimator's accuracy; the lateness is never negative (the host never
    // fires early), and whatever it is, the merge below judges the recorded firing times.
    let flagged: std::collections::BTreeSet<u64> = report
        .incomplete
        .iter()
        .filter(|f| {
            f.flags
                .iter()
                .any(|x| x.contains("host `h0`: clock stepped"))
        })
        .map(|f| f.studio_seq)
        .collect();
    let mut stale = 0;
    for r in logs("h0", 0) {
        let after_step = r.fired_local_ns - H0_OFFSET_NS >= step_mono_ns;
        let stale_offset = (r.offset_ns - H0_OFFSET_NS).abs() < STEP_NS / 2;
        if after_step && stale_offset {
            stale += 1;
            let true_fired_ns = r.fired_local_ns - (H0_OFFSET_NS + STEP_NS);
            let late_ns = r.fired_local_ns - (r.studio_ns + r.offset_ns);
            let offset_error_ns = true_fired_ns - r.studio_ns - late_ns;
            assert!(
                (offset_error_ns + STEP_NS).abs() <= STEP_TOL_NS,
                "h0 trigger {}: fired {} ns off schedule, {late_ns} ns of it late by the host's \
                 record, so its offset was {offset_error_ns} ns off, want -{STEP_NS} ± {STEP_TOL_NS}",
                r.studio_seq,
                true_fired_ns - r.studio_ns
            );
            assert!(
                flagged.contains(&r.studio_seq),
                "h0 trigger {} timed by the stale offset, not flagged",
                r.studio_seq
            );
        }
    }
    check_fire_times(&manifest.parts, &report, studio.rig.sync_tolerance_ns);
    eprintln!("h0 triggers timed by the stale offset: {stale}");
    assert!(
        flagged.iter().all(|&s| (29..=45).contains(&s)),
        "flagged framesets {flagged:?}, want them just after trigger 30"
    );
    eprintln!("framesets flagged for the clock step: {flagged:?}");
    let spread: Vec<(u64, i64)> = report
        .incomplete
        .iter()
        .filter(|f| f.flags.iter().any(|x| x.contains("spread")))
        .map(|f| (f.studio_seq, f.trigger_spread_ns))
        .collect();
    eprintln!("framesets flagged for trigger spread (seq, ns): {spread:?}");
    // The gathered folder reads like a single-host recording, and its readers skip exactly
    // the framesets the studio calls incomplete: missing frames are absent, bad ones keep their
    // flags, and every frame of a frameset in doubt (spread, step) is flagged OUT_OF_SYNC.
    let reader = SessionReader::open(&gathered).unwrap();
    assert_eq!(reader.manifest().cameras.len(), 12);
    check_gathered_flags(&gathered, &report);
    drop(server);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Firing lateness, and the merge's verdict on it. Each host's trigger log says when it
/// fired every studio trigger (host clock) and by which offset it timed it, so its lateness
/// (fired − (schedule + offset)) is its own record, never negative. Late triggers are what
/// a loaded machine does (this test does not bound them: that would assert the scheduler's
/// wall time); what the studio promises is that the recorded firing times judge every
/// frameset: the spread gather reports is the spread of the hosts' logged times in studio
/// time (the last record per host and trigger, as the merge takes it: a rejoined part's, a
/// re-logged suspect one), and a frameset beyond the sync tolerance is flagged, never merged.
fn check_fire_times(
    parts: &[parallax_studio::HostPart],
    report: &parallax_studio::GatherReport,
    tolerance_ns: i64,
) {
    let mut fired: std::collections::BTreeMap<(String, u64), i64> = Default::default();
    for p in parts {
        let mut late: Vec<i64> = Vec::new();
        let log = Path::new(&p.dir).join("studio-triggers.jsonl");
        for r in parallax_studio::manifest::read_triggers(&log).unwrap() {
            let late_ns = r.fired_local_ns - (r.studio_ns + r.offset_ns);
            assert!(
                late_ns >= 0,
                "{} part {} trigger {}: fired {late_ns} ns before its target",
                p.host,
                p.part,
                r.studio_seq
            );
            if r.suspect.is_none() {
                late.push(late_ns);
            }
            fired.insert((p.host.clone(), r.studio_seq), r.fired_studio_ns());
        }
        let beyond = late.iter().filter(|&&l| l > tolerance_ns).count();
        late.sort_unstable();
        if !late.is_empty() {
            eprintln!(
                "{} part {}: {} triggers fired late by p50 {} µs, p99 {} µs, max {} µs; {beyond} \
                 beyond the tolerance {} µs",
                p.host,
                p.part,
                late.len(),
                late[late.len() / 2] / 1000,
                late[(late.len() - 1) * 99 / 100] / 1000,
                late[late.len() - 1] / 1000,
                tolerance_ns / 1000
            );
        }
    }
    let mut per_seq: std::collections::BTreeMap<u64, Vec<i64>> = Default::default();
    for ((_, seq), t) in fired {
        per_seq.entry(seq).or_default().push(t);
    }
    let incomplete: std::collections::BTreeMap<u64, &parallax_studio::MergedFrameset> = report
        .incomplete
        .iter()
        .map(|f| (f.studio_seq, f))
        .collect();
    let mut beyond = 0;
    for (seq, ts) in &per_seq {
        let spread = ts.iter().max().unwrap() - ts.iter().min().unwrap();
        let flagged = incomplete.get(seq).is_some_and(|f| {
            assert_eq!(
                f.trigger_spread_ns, spread,
                "frameset {seq}: gather's spread against the hosts' logs"
            );
            f.flags.iter().any(|x| x.contains("trigger spread"))
        });
        assert_eq!(
            flagged,
            spread > tolerance_ns,
            "frameset {seq}: spread {spread} ns of the logged firing times, tolerance \
             {tolerance_ns} ns, flagged {flagged}"
        );
        beyond += usize::from(flagged);
    }
    eprintln!(
        "firing times: {} studio triggers, {beyond} spread beyond the tolerance and flagged",
        per_seq.len()
    );
}

// ---- one trigger box -----------------------------------------------------------------------

/// The box's rate, Hz (the rig's `rate_hz`): 20 Hz keeps the session short.
const BOX_RATE_HZ: f64 = 20.0;
const BOX_PERIOD_NS: i64 = 50_000_000;
/// Host h2's cameras miss `BOX_MISS_RUN` of every `BOX_MISS_EVERY` pulses (the daemon's
/// `--sim-miss-pulses`): pulses with seq % 16 >= 13.
const BOX_MISS_RUN: u64 = 3;
const BOX_MISS_EVERY: u64 = 16;
/// Pulses every host must have seen whole before the session stops: 3 s of pulses, 9 of them
/// missed on h2.
const BOX_MIN_SEEN: u64 = 60;
/// Sync tolerance of the box rig, µs: the frames of one pulse spread by the sim cameras'
/// delivery jitter and the hosts' offset estimates (tens of µs to a few ms on a loaded
/// machine), while a frame merged onto the neighbouring pulse would be a period (50 ms) off,
/// 5x beyond it.
const BOX_SYNC_TOLERANCE_US: f64 = 10_000.0;
/// A gathered frame lies within this of its pulse's edge (the box firmware's own log, on
/// this machine's monotonic clock), ns: delivery (3 ms + jitter), exposure (1 ms) and the
/// conversions box → box host → studio → host, far below the half period a shift would need.
const BOX_FRAME_TOL_NS: i64 = BOX_PERIOD_NS / 2;

fn box_rig_text() -> String {
    let mut t = format!(
        "[rig]\nid = \"box-12\"\nsync_tolerance_us = {BOX_SYNC_TOLERANCE_US:.1}\nrig_frame = \"free\"\n\
         [storage]\nroot = \"sessions\"\nmin_free_mb = {TEST_MIN_FREE_MB}\n\
         [trigger]\nsource = \"serial\"\nserial = \"SIM-BOX\"\nbaud = 115200\nrate_hz = {BOX_RATE_HZ:.1}\n\
         [sim]\nseed = 7\ndrop_rate = 0.0\ncorrupt_rate = 0.0\nhost_latency_us = 3000.0\nhost_jitter_us = 500.0\n",
    );
    for i in 0..12 {
        t.push_str(&format!(
            "[[camera]]\nid = \"c{i:02}\"\nbackend = \"sim\"\nserial = \"SIM-BOX-{i:02}\"\nresolution = [96, 16]\npixel_format = \"GREY8\"\n\
             fps = {BOX_RATE_HZ:.1}\nexposure_us = 1000.0\ncam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}.0, 0.0, 0.0] }}\n",
            i * 100
        ));
    }
    t
}

const BOX_STUDIO: &str = r#"
[studio]
id = "boxed"
rig = "box-12.toml"
sync = "trigger-box"
[[host]]
id = "h0"
cameras = ["c00", "c01", "c02", "c03"]
[[host]]
id = "h1"
cameras = ["c04", "c05", "c06", "c07"]
[[host]]
id = "h2"
cameras = ["c08", "c09", "c10", "c11"]
"#;

fn box_missed(seq: u64) -> bool {
    seq % BOX_MISS_EVERY >= BOX_MISS_EVERY - BOX_MISS_RUN
}

/// A child process killed (and reaped) when dropped, so a failing test leaves none behind.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_box_daemon(dir: &Path, url: &str, host: &str, offset_ns: i64, miss: bool) -> Child {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_parallax"));
    c.args(["daemon", "--rig"])
        .arg(dir.join(format!("{host}.toml")))
        .args(["--listen", "127.0.0.1:0", "--storage"])
        .arg(dir.join("hosts").join(host))
        .args(["--cluster", url, "--host-id", host, "--studio-id", "boxed"])
        .args(["--studio-sync", "trigger-box", "--sim-frames", "pattern"])
        .arg(format!("--sim-clock-offset-ns={offset_ns}"));
    if miss {
        c.arg(format!("--sim-miss-pulses={BOX_MISS_RUN}/{BOX_MISS_EVERY}"));
    }
    Child(
        c.stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .unwrap(),
    )
}

#[test]
fn studio_trigger_box() {
    use parallax::trigger::{McuOptions, SimulatedMcu};
    let Some(bin) = nats_or_skip("studio_trigger_box") else {
        return;
    };
    let _alone = ALONE.write().unwrap_or_else(|e| e.into_inner());
    let dir = tmp_dir("studio-box");
    std::fs::write(dir.join("box-12.toml"), box_rig_text()).unwrap();
    std::fs::write(dir.join("studio.toml"), BOX_STUDIO).unwrap();
    let studio = StudioFile::load(&dir.join("studio.toml")).unwrap();
    for h in ["h0", "h1", "h2"] {
        std::fs::write(
            dir.join(format!("{h}.toml")),
            studio.host_rig_toml(h).unwrap(),
        )
        .unwrap();
    }
    let server = NatsServer::start(&bin, &dir.join("nats")).unwrap();
    let url = server.url();
    // The box: its firmware's clock runs on this machine's monotonic clock, so its log gives
    // every pulse's edge there exactly.
    let mcu = SimulatedMcu::spawn(McuOptions::default()).unwrap();
    let box_proc = Child(
        std::process::Command::new(env!("CARGO_BIN_EXE_parallax"))
            .args(["studio", "box", "--studio"])
            .arg(dir.join("studio.toml"))
            .args(["--cluster", url.as_str(), "--device"])
            .arg(mcu.path())
            .arg("--sim-clock-offset-ns=-3000000")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let daemons = [
        spawn_box_daemon(&dir, &url, "h0", 0, false),
        spawn_box_daemon(&dir, &url, "h1", 31_000_000, false),
        spawn_box_daemon(&dir, &url, "h2", -17_000_000, true),
    ];
    let (manifest, view) = rt.block_on(async {
        let coordinator = Studio::start(&url, studio.clone()).await.unwrap();
        coordinator.wait_settled(PATIENCE).await.unwrap();
        wait_for(&coordinator, "every host hears the box", |v| {
            v.hosts.iter().all(|h| {
                h.status
                    .as_ref()
                    .and_then(|s| s.box_pulses.as_ref())
                    .is_some_and(|b| b.last_heard.is_some())
            })
        })
        .await;
        // A box studio fires no software triggers.
        assert!(coordinator
            .start_session("refused", SessionKind::Scene, 5, BOX_PERIOD_NS)
            .await
            .is_err());
        coordinator
            .start_session("boxed-1", SessionKind::Scene, 0, BOX_PERIOD_NS)
            .await
            .unwrap();
        let view = wait_for(&coordinator, "every host sees the box's pulses", |v| {
            v.hosts.iter().all(|h| {
                h.status
                    .as_ref()
                    .and_then(|s| s.box_pulses.as_ref())
                    .is_some_and(|b| b.seen >= BOX_MIN_SEEN && (b.missed > 0) == (h.host == "h2"))
            })
        })
        .await;
        let (manifest, answers) = coordinator.stop_session().await.unwrap();
        assert!(
            answers.iter().all(|a| a.reply.as_ref().is_ok_and(|r| r.ok)),
            "{answers:?}"
        );
        (manifest, view)
    });
    drop(daemons);
    drop(box_proc);
    let log = mcu.shutdown();
    // The studio view: every host's last pulse; h2's misses are its faulty pulses, the
    // others miss none.
    for h in &view.hosts {
        let b = h.status.as_ref().unwrap().box_pulses.clone().unwrap();
        eprintln!(
            "{}: last pulse {:?}, seen {}, missed {} {:?}",
            h.host, h.last_pulse, b.seen, b.missed, b.missed_recent
        );
        assert!(h.last_pulse.is_some(), "{}: no last pulse", h.host);
        assert_eq!(h.pulses_missed, Some(b.missed));
        if h.host == "h2" {
            assert!(!b.missed_recent.is_empty());
            assert!(
                b.missed_recent.iter().all(|&q| box_missed(q)),
                "h2 missed {:?}, want only seq % {BOX_MISS_EVERY} >= {}",
                b.missed_recent,
                BOX_MISS_EVERY - BOX_MISS_RUN
            );
        } else {
            assert_eq!(b.missed, 0, "{}: {:?}", h.host, b.missed_recent);
        }
    }
    let gathered = dir.join("gathered");
    let report = gather(&studio, &manifest, |p| PathBuf::from(&p.dir), &gathered).unwrap();
    // The pulses each host's part covers (a start or stop reaches hosts at slightly different
    // pulses): framesets inside every part's span are checked exactly.
    let mut lo = 0u64;
    let mut hi = u64::MAX;
    for p in &manifest.parts {
        let r = SessionReader::open(Path::new(&p.dir)).unwrap();
        let seqs: Vec<u64> = r.rows().iter().filter_map(|x| x.trigger_seq).collect();
        lo = lo.max(*seqs.iter().min().unwrap());
        hi = hi.min(*seqs.iter().max().unwrap());
    }
    assert!(
        hi >= lo + BOX_MIN_SEEN,
        "parts overlap on pulses {lo}..={hi} only"
    );
    let incomplete: std::collections::BTreeMap<u64, &parallax_studio::MergedFrameset> = report
        .incomplete
        .iter()
        .map(|f| (f.studio_seq, f))
        .collect();
    let h2_cams = ["c08", "c09", "c10", "c11"];
    for seq in lo..=hi {
        match incomplete.get(&seq) {
            None => assert!(!box_missed(seq), "pulse {seq}: complete, but h2 missed it"),
            Some(f) => {
                assert!(box_missed(seq), "pulse {seq} incomplete: {f:?}");
                assert!(f.flags.is_empty(), "pulse {seq}: {:?}", f.flags);
                let cams: Vec<&str> = f.missing.iter().map(|m| m.camera.as_str()).collect();
                assert_eq!(cams, h2_cams, "pulse {seq}: {f:?}");
                for m in &f.missing {
                    assert!(
                        m.reason.contains(&format!(
                            "no frame of trigger-box pulse {seq} stored on `h2`"
                        )),
                        "pulse {seq}: {m:?}"
                    );
                }
            }
        }
    }
    // Not shifted: every gathered frame lies at its own pulse's edge (the firmware's log).
    let edge: std::collections::BTreeMap<u64, i64> = log.edges_host_mono_ns().into_iter().collect();
    let reader = SessionReader::open(&gathered).unwrap();
    assert_eq!(reader.manifest().cameras.len(), 12);
    let framesets: std::collections::BTreeSet<u64> =
        reader.rows().iter().map(|r| r.frameset).collect();
    for seq in lo..=hi {
        assert!(
            framesets.contains(&seq),
            "pulse {seq}: no gathered frameset"
        );
    }
    let mut worst = 0i64;
    for r in reader.rows() {
        let t = edge[&r.frameset];
        let off = r.host_mono_ns - t;
        worst = worst.max(off.abs());
        assert!(
            off.abs() < BOX_FRAME_TOL_NS,
            "{} frameset {}: frame {} µs from its pulse",
            r.camera,
            r.frameset,
            off / 1000
        );
    }
    eprintln!(
        "trigger box: {} framesets ({} complete) over pulses {lo}..={hi}; worst frame {} µs \
         from its pulse",
        report.framesets,
        report.framesets_complete,
        worst / 1000
    );
    check_gathered_flags(&gathered, &report);
    drop(server);
    let _ = std::fs::remove_dir_all(&dir);
}
