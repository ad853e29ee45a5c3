//! The `genicam` backend against aravis' fake GigE Vision camera (`arv-fake-gv-camera-0.8`,
//! Debian's aravis-tools) on 127.0.0.1: real GVCP control and GVSP streaming over UDP on
//! loopback. The camera is opened by IP address, configured, software-triggered frame by frame;
//! then a two-camera rig (the GigE camera beside aravis' in-process fake camera) runs through
//! the registry, the pipeline and the recorder, and the session on disk is checked: every
//! frameset holds both cameras' frames of one trigger.
//!
//! Skips when the binary is absent; fails then under `PARALLAX_REQUIRE_TOOLS=1`. Run with
//! `cargo test --features genicam --test genicam_fake_gv`.
//!
//! GVCP action commands are tested against an in-test device in `backend_gvcp.rs`: aravis 0.8's
//! fake camera does not implement ACTION_CMD.
#![cfg(feature = "genicam")]

mod record_support;

use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use parallax::backends::genicam::GenicamBackend;
use parallax::capture::pipeline::{Pipeline, PipelineConfig};
use parallax::capture::registry::{open_rig, GENICAM_FAKE_ENV};
use parallax::record::encode::StoredImage;
use parallax::record::{SessionOptions, SessionReader, SessionState};
use parallax_core::capture::Camera;
use parallax_core::rig::{Backend, CameraSettings, CameraSpec, CameraTrigger, DeviceMatch};
use parallax_core::{FrameFlags, PixelFormat};
use record_support::{wait_until, write_rig, TempDir};

const FAKE_GV: &str = "arv-fake-gv-camera-0.8";
/// Serial the fake GigE camera is started with (aravis lists its in-process fake camera with serial `1`).
const GV_SERIAL: &str = "PLX01";
/// How long the fake camera may take to answer GVCP after it was spawned.
const START_LIMIT: Duration = Duration::from_secs(10);
/// A software-triggered frame arrives within this on loopback (a loaded 2-core host included).
const FRAME_TIMEOUT: Duration = Duration::from_secs(2);
/// The fake camera polls for a software trigger on its 40 ms frame tick (25 Hz, whatever
/// `AcquisitionFrameRate` says in trigger mode), stamps the frame with the tick and sends it;
/// on a loaded host it sometimes serves a trigger 100 ms late, stamp and delivery alike. So
/// device-clock spacing is compared with delivery spacing on the host: equal within one tick
/// plus 10 ms of scheduling jitter.
const SPACING_TOL_NS: i64 = 50_000_000;
/// Fraction of fired triggers that must yield a complete frameset on a loaded host. The fake
/// GigE camera drops a frame when its GVSP packets are late; those sets are flagged incomplete.
const MIN_COMPLETE_FRACTION: f64 = 0.8;

/// aravis' in-process fake camera's default free-run rate.
const FAKE_FREE_RUN_HZ: f64 = 25.0;

/// Only one fake GigE camera can listen on 127.0.0.1:3956: the tests take turns.
static GV_PORT: Mutex<()> = Mutex::new(());

fn find_tool(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// The fake camera binary, or `None` (test skipped) when absent and tools are not required.
fn fake_gv_binary() -> Option<PathBuf> {
    match find_tool(FAKE_GV) {
        Some(p) => Some(p),
        None => {
            let required = std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1");
            assert!(
                !required,
                "{FAKE_GV} not on PATH and PARALLAX_REQUIRE_TOOLS=1 (apt-get install aravis-tools)"
            );
            eprintln!("skipped: {FAKE_GV} not on PATH (apt-get install aravis-tools)");
            None
        }
    }
}

/// The fake camera process, killed (by its own pid) on drop.
struct FakeGv {
    child: Child,
}

impl FakeGv {
    fn start(bin: &PathBuf) -> FakeGv {
        // The port must be free before we spawn, or the fake camera exits ("Failed to start").
        let deadline = Instant::now() + START_LIMIT;
        while UdpSocket::bind("127.0.0.1:3956").is_err() {
            assert!(
                Instant::now() < deadline,
                "127.0.0.1:3956 stays busy: another GigE Vision device is listening there"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        let child = Command::new(bin)
            .args(["-i", "127.0.0.1", "-s", GV_SERIAL])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {}: {e}", bin.display()));
        let mut fake = FakeGv { child };
        // Listening once the port is taken.
        loop {
            if let Some(status) = fake.child.try_wait().unwrap() {
                panic!("{FAKE_GV} exited at start: {status}");
            }
            if UdpSocket::bind("127.0.0.1:3956").is_err() {
                break;
            }
            assert!(Instant::now() < deadline, "{FAKE_GV} did not open GVCP");
            std::thread::sleep(Duration::from_millis(20));
        }
        fake
    }
}

impl Drop for FakeGv {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn gv_spec(width: u32, height: u32) -> CameraSpec {
    CameraSpec {
        id: "gv0".into(),
        index: 0,
        line: 1,
        backend: Backend::Genicam,
        device: DeviceMatch::Ip("127.0.0.1".into()),
        settings: CameraSettings {
            width,
            height,
            pixel_format: PixelFormat::Grey8,
            fps: 20.0,
            exposure_us: 2000.0,
            gain_db: 0.0,
            trigger: CameraTrigger::Rig,
            trigger_line: None,
        },
        lens: None,
        cam_from_rig: None,
        tolerance: None,
        depth: None,
    }
}

/// Opened by IP (loopback has no broadcast, so discovery cannot list it), configured,
/// software-triggered: one frame per trigger at the configured size, consecutive frame ids,
/// device timestamps advancing with host time; reconfigured between streams.
#[test]
fn fake_gige_camera_over_loopback() {
    let Some(bin) = fake_gv_binary() else { return };
    let _port = GV_PORT.lock().unwrap_or_else(|p| p.into_inner());
    let _fake = FakeGv::start(&bin);

    let mut backend = GenicamBackend::new();
    let mut cam = backend
        .open_camera(&gv_spec(128, 96))
        .unwrap_or_else(|e| panic!("open the fake GigE camera: {e}"));
    assert_eq!(cam.info().serial.as_deref(), Some(GV_SERIAL));
    assert_eq!(cam.info().ip.as_deref(), Some("127.0.0.1"));

    for (pass, (w, h)) in [(128u32, 96u32), (64, 48)].into_iter().enumerate() {
        let mut spec = gv_spec(w, h);
        spec.settings.exposure_us = 1500.0;
        cam.configure(&spec.settings)
            .unwrap_or_else(|e| panic!("configure {w}x{h}: {e}"));
        cam.start().unwrap();
        let trigger_period = Duration::from_millis(100);
        let mut frames = Vec::new();
        for _ in 0..10 {
            cam.software_trigger().unwrap();
            let f = cam
                .next_frame(FRAME_TIMEOUT)
                .unwrap_or_else(|e| panic!("{w}x{h}: frame {}: {e}", frames.len()));
            frames.push(f);
            std::thread::sleep(trigger_period);
        }
        cam.stop().unwrap();
        assert!(frames[0].flags.contains(FrameFlags::RESTARTED));
        for f in &frames {
            assert!(!f.flags.is_bad(), "{w}x{h}: flags {:?}", f.flags);
            assert_eq!((f.width, f.height), (w, h), "frame size");
            assert_eq!(
                f.payload.byte_len(),
                (w * h) as usize,
                "GREY8 payload bytes"
            );
            assert_eq!(f.exposure_us, 1500.0);
        }
        for (i, pair) in frames.windows(2).enumerate() {
            assert_eq!(
                pair[1].sequence,
                pair[0].sequence + 1,
                "{w}x{h}: one frame per trigger"
            );
            assert!(pair[1].host_mono_ns > pair[0].host_mono_ns + trigger_period.as_nanos() as i64);
            // The device clock advances as the host's does between deliveries.
            let device_dt = pair[1].device_ns - pair[0].device_ns;
            let host_dt = pair[1].host_mono_ns - pair[0].host_mono_ns;
            assert!(
                (device_dt - host_dt).abs() <= SPACING_TOL_NS,
                "{w}x{h}: frames {i},{}: device spacing {device_dt} ns, delivery spacing \
                 {host_dt} ns, tol {SPACING_TOL_NS}",
                i + 1
            );
        }
        let (n, dropped, errors, _) = cam.stats();
        let want = 10 * (pass as u64 + 1);
        assert_eq!(
            (n, dropped, errors),
            (want, 0, 0),
            "frames, drops, errors so far"
        );
    }
}

/// Two GenICam cameras through the registry, grouped and recorded by the pipeline: the fake
/// GigE camera over loopback UDP, fired by the rig's software trigger, and aravis' in-process
/// fake camera free-running beside it (aravis 0.8's in-process fake ignores trigger mode, so
/// the rig says `trigger = "free-run"` for it). Each frameset holds one frame per camera, all
/// assigned to the same trigger; the free-running camera's frames between triggers are dropped
/// as untriggered, never merged into a set.
#[test]
fn genicam_rig_records_framesets() {
    let Some(bin) = fake_gv_binary() else { return };
    let _port = GV_PORT.lock().unwrap_or_else(|p| p.into_inner());
    let _fake = FakeGv::start(&bin);
    let dir = TempDir::new("genicam-rig");
    let rate_hz = 5.0;
    let (w, h) = (96u32, 64u32);
    let text = format!(
        "[rig]\nid = \"gv-loopback\"\nsync_tolerance_us = 20000.0\n\n\
         [trigger]\nsource = \"software\"\nrate_hz = {rate_hz}\n\n\
         [[camera]]\nid = \"gige\"\nbackend = \"genicam\"\nip = \"127.0.0.1\"\n\
         resolution = [{w}, {h}]\npixel_format = \"GREY8\"\nfps = {rate_hz}\nexposure_us = 1000.0\n\n\
         [[camera]]\nid = \"inproc\"\nbackend = \"genicam\"\nserial = \"1\"\ntrigger = \"free-run\"\n\
         resolution = [{w}, {h}]\npixel_format = \"GREY8\"\nfps = {FAKE_FREE_RUN_HZ}\nexposure_us = 1000.0\n"
    );
    let (_, rig) = write_rig(dir.path(), &text);
    // The in-process fake camera is on aravis' `Fake` interface, off unless asked for.
    std::env::set_var(GENICAM_FAKE_ENV, "1");
    let capture = open_rig(&rig, None).unwrap_or_else(|e| panic!("open rig: {e:#}"));
    let storage = dir.path().join("sessions");
    let cfg = PipelineConfig::new(&rig, storage.clone());
    let p = Pipeline::start(rig.clone(), capture, cfg).unwrap();
    wait_until("both cameras connected", || p.ready());
    // Let the first triggers settle, then record.
    std::thread::sleep(Duration::from_millis(300));
    let opts = SessionOptions {
        id: Some("gv".into()),
        ..Default::default()
    };
    p.start_recording(&opts).unwrap();
    let record_for = Duration::from_secs(4);
    std::thread::sleep(record_for);
    let summary = p.stop_recording().unwrap();
    let status = p.status();
    p.shutdown();
    assert_eq!(summary.state, SessionState::Stopped);

    let reader = SessionReader::open(&storage.join("gv")).unwrap();
    let sets = reader.framesets();
    let fired = (record_for.as_secs_f64() * rate_hz).round() as usize;
    let complete = reader.complete_framesets();
    assert!(
        complete.len() as f64 >= MIN_COMPLETE_FRACTION * fired as f64,
        "complete framesets {} of ~{fired} triggers (min fraction {MIN_COMPLETE_FRACTION}); \
         drops {:?}",
        complete.len(),
        status.frames_dropped
    );
    let mut last_trigger = None;
    let mut last_device: std::collections::HashMap<String, (u64, i64, i64)> = Default::default();
    for (index, rows) in &sets {
        let triggers: Vec<Option<u64>> = rows.iter().map(|r| r.trigger_seq).collect();
        let t = triggers[0].unwrap_or_else(|| panic!("frameset {index}: no trigger_seq"));
        assert!(
            triggers.iter().all(|&x| x == Some(t)),
            "frameset {index}: one trigger, got {triggers:?}"
        );
        assert!(
            last_trigger.is_none_or(|l| t > l),
            "frameset {index}: trigger {t} after {last_trigger:?}"
        );
        last_trigger = Some(t);
        let mut cams: Vec<&str> = rows.iter().map(|r| r.camera.as_str()).collect();
        cams.sort_unstable();
        cams.dedup();
        assert_eq!(
            cams.len(),
            rows.len(),
            "frameset {index}: one frame per camera"
        );
        for r in rows {
            assert_eq!((r.width, r.height), (w, h));
            let img = reader
                .load(r)
                .unwrap_or_else(|e| panic!("frameset {index} {}: {e}", r.camera));
            match img {
                StoredImage::U8(i) => {
                    assert_eq!((i.width, i.height, i.data.len()), (w, h, (w * h) as usize))
                }
                other => panic!("frameset {index} {}: stored as {other:?}", r.camera),
            }
            if let Some(&(seq, device_ns, host_ns)) = last_device.get(&r.camera) {
                assert!(r.seq > seq, "{}: seq {} after {seq}", r.camera, r.seq);
                let device_dt = r.device_ns - device_ns;
                let host_dt = r.host_mono_ns - host_ns;
                assert!(
                    (device_dt - host_dt).abs() <= SPACING_TOL_NS,
                    "{} frameset {index}: device spacing {device_dt} ns, delivery spacing \
                     {host_dt} ns, tol {SPACING_TOL_NS}",
                    r.camera
                );
            }
            last_device.insert(r.camera.clone(), (r.seq, r.device_ns, r.host_mono_ns));
        }
    }
    assert_eq!(last_device.len(), 2, "both cameras recorded");
    // The free-running camera's frames between triggers have no trigger to answer: dropped
    // and counted as untriggered. The triggered GigE camera loses none that way.
    let untriggered = status
        .frames_dropped
        .get("untriggered")
        .copied()
        .unwrap_or(0);
    let frames_of = |id: &str| {
        status
            .cameras
            .iter()
            .find(|c| c.id == id)
            .map_or(0, |c| c.frames)
    };
    assert!(
        untriggered <= frames_of("inproc"),
        "untriggered {untriggered} > frames of the free-running camera {}; gige {}",
        frames_of("inproc"),
        frames_of("gige")
    );
    let fired_total = fired as u64;
    assert!(
        frames_of("inproc") > 2 * fired_total,
        "the in-process camera free-runs at {FAKE_FREE_RUN_HZ} Hz: {} frames",
        frames_of("inproc")
    );
}
