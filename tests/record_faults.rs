//! Recording on the simulated rig through the live pipeline, with faults: unplug/replug, burst
//! drops, corrupt frames, MJPEG pass-through, a full disk, a writer that cannot keep up, and
//! kill -9 followed by `session check`.

mod record_support;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use parallax::capture::pipeline::{Pipeline, PipelineConfig};
use parallax::capture::registry::open_rig;
use parallax::record::encode::StoredImage;
use parallax::record::{
    check_session, ImageEncoding, Manifest, SessionOptions, SessionReader, SessionState,
};
use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::FrameFlags;
use parallax_sim::rig::{FrameSource, RenderRequest, TestPattern};
use record_support::*;

fn opts(id: &str, encoding: ImageEncoding) -> SessionOptions {
    SessionOptions {
        id: Some(id.into()),
        encoding,
        ..Default::default()
    }
}

/// Every complete frameset reads back, each frame decodes to the right size and, for test
/// pattern frames, shows the camera that took it.
fn assert_complete_framesets_read_back(dir: &Path) -> usize {
    let r = SessionReader::open(dir).unwrap();
    let complete = r.complete_framesets();
    let sets = r.framesets();
    let mut decoded = 0;
    for k in &complete {
        for row in &sets[k] {
            let img = r.load(row).unwrap_or_else(|e| panic!("frameset {k}: {e}"));
            if let StoredImage::U8(img) = img {
                assert_eq!((img.width, img.height), (row.width, row.height));
                if let Some((cam, _)) = TestPattern::decode(&img) {
                    let want: usize = row.camera[1..].parse().unwrap();
                    assert_eq!(cam, want, "{}: pattern says camera {cam}", row.file);
                    decoded += 1;
                }
            }
        }
    }
    assert!(
        complete.is_empty() || decoded > 0,
        "no frame carried a readable test pattern"
    );
    complete.len()
}

#[test]
fn unplug_replug_mid_recording_is_found_again_by_serial() {
    let tmp = TempDir::new("unplug");
    let sim = "seed = 1\ntrigger_latency_us = 100.0\ntrigger_jitter_us = 20.0\nhost_latency_us = 2000.0\nhost_jitter_us = 200.0";
    let unplug = "[[sim.unplug]]\ncamera = \"c1\"\nat_frame = 40\ndown_frames = 20\n";
    let (_, rig) = write_rig(tmp.path(), &rig_text(3, 96, 64, 30.0, sim, unplug));
    let p = start(&rig, &tmp.path().join("sessions"), 5.0);
    p.start_recording(&opts("u", ImageEncoding::Png)).unwrap();
    run_for(&p, 5.0);
    let summary = p.stop_recording().unwrap();
    assert_eq!(summary.state, SessionState::Stopped);
    assert!(p.ready(), "c1 is connected again");
    let st = p.status();
    assert_eq!(st.cameras[1].reconnects, 1);
    drop(p);

    let dir = tmp.path().join("sessions/u");
    let ev = events(&dir);
    let unplugged = ev
        .iter()
        .filter(|e| e["event"] == "unplugged" && e["camera"] == "c1")
        .count();
    let replugged: Vec<_> = ev
        .iter()
        .filter(|e| e["event"] == "replugged" && e["camera"] == "c1")
        .collect();
    assert_eq!(unplugged, 1, "events: {ev:?}");
    assert_eq!(replugged.len(), 1);
    assert_eq!(replugged[0]["serial"], "SN1");
    // Down for 20 trigger periods: the gap is at least 19 periods long.
    let gap_ns = replugged[0]["gap_ns"].as_i64().unwrap();
    const MIN_GAP_NS: i64 = 19 * 33_333_333;
    assert!(gap_ns >= MIN_GAP_NS, "gap {gap_ns} ns < {MIN_GAP_NS}");

    let r = SessionReader::open(&dir).unwrap();
    let c1: Vec<_> = r.rows().iter().filter(|row| row.camera == "c1").collect();
    let restart = c1
        .iter()
        .position(|row| row.flags & FrameFlags::RESTARTED.0 != 0)
        .expect("a RESTARTED frame after the replug");
    assert!(
        restart > 0 && restart + 10 < c1.len(),
        "recording continued after replug: {restart}/{}",
        c1.len()
    );
    assert!(
        c1[restart].seq < c1[restart - 1].seq,
        "device sequence restarted"
    );
    let missing_c1 = ev
        .iter()
        .filter(|e| e["event"] == "incomplete_frameset")
        .filter(|e| e["missing"].as_array().unwrap().iter().any(|m| m == "c1"))
        .count();
    assert!(
        missing_c1 >= 19,
        "framesets without c1 flagged: {missing_c1}"
    );
    let report = check_session(&dir, false).unwrap();
    assert!(report.is_clean(), "{report:?}");
    assert!(assert_complete_framesets_read_back(&dir) > 80);
}

#[test]
fn burst_drops_and_corrupt_frames_are_logged_stored_and_flagged() {
    let tmp = TempDir::new("drops");
    let sim = "seed = 9\ndrop_rate = 0.02\nburst_rate = 0.01\nburst_len = 6\ncorrupt_rate = 0.03\n\
               trigger_latency_us = 100.0\ntrigger_jitter_us = 20.0\nhost_latency_us = 2000.0\nhost_jitter_us = 200.0";
    let (_, rig) = write_rig(tmp.path(), &rig_text(3, 96, 64, 30.0, sim, ""));
    let p = start(&rig, &tmp.path().join("sessions"), 5.0);
    p.start_recording(&opts("d", ImageEncoding::Png)).unwrap();
    run_for(&p, 8.0);
    p.stop_recording().unwrap();
    drop(p);

    let dir = tmp.path().join("sessions/d");
    let m = Manifest::load(&dir).unwrap();
    let ev = events(&dir);
    let gap_frames: u64 = ev
        .iter()
        .filter(|e| e["event"] == "sequence_gap")
        .map(|e| e["missing"].as_u64().unwrap())
        .sum();
    assert!(gap_frames > 0, "bursts must show as sequence gaps");
    assert_eq!(
        m.counts.frames_dropped.get("device").copied().unwrap_or(0),
        gap_frames
    );
    // Corrupt frames: stored as received, flagged in frames.csv, logged, sets not complete.
    let r = SessionReader::open(&dir).unwrap();
    let bad_flags = (FrameFlags::ERROR | FrameFlags::CORRUPT).0;
    let corrupt: Vec<_> = r
        .rows()
        .iter()
        .filter(|row| row.flags & bad_flags == bad_flags)
        .collect();
    let corrupt_events = ev.iter().filter(|e| e["event"] == "corrupt_frame").count();
    assert!(!corrupt.is_empty());
    assert_eq!(corrupt.len(), corrupt_events);
    let complete = r.complete_framesets();
    for row in &corrupt {
        assert!(
            !complete.contains(&row.frameset),
            "frameset {} has a corrupt frame",
            row.frameset
        );
        match r.load(row).unwrap() {
            // The sim zeroes the bottom quarter of a corrupt image: stored as received.
            StoredImage::U8(img) => {
                assert!(img.data[img.data.len() - 64..].iter().all(|&v| v == 0))
            }
            other => panic!("unexpected {other:?}"),
        }
    }
    assert_eq!(r.rows().len() as u64, m.counts.frames_written);
    assert_eq!(m.counts.framesets_complete as usize, complete.len());
    assert!(check_session(&dir, false).unwrap().is_clean());
    assert_complete_framesets_read_back(&dir);
}

/// Draws the test pattern and JPEG-encodes it, standing for an MJPEG webcam.
struct JpegSource;

fn jpeg_for(camera_index: usize, frame_index: u64) -> Vec<u8> {
    let mut img = parallax_core::ImageU8::new(64, 48, 1);
    for (i, v) in img.data.iter_mut().enumerate() {
        *v = (i as u64 * 3 + frame_index * 7 + camera_index as u64 * 50) as u8;
    }
    parallax::daemon::preview::encode_jpeg(&img).unwrap()
}

impl FrameSource for JpegSource {
    fn supports(&self, f: PixelFormat) -> bool {
        f == PixelFormat::Mjpeg
    }
    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        Payload::Bytes(jpeg_for(req.camera_index, req.frame_index))
    }
}

#[test]
fn mjpeg_is_stored_exactly_as_received() {
    let tmp = TempDir::new("mjpeg");
    let text = rig_text(2, 64, 48, 30.0, "seed = 2", "").replace("GREY8", "MJPEG");
    let (_, rig) = write_rig(tmp.path(), &text);
    let capture = open_rig(&rig, Some(Box::new(JpegSource))).unwrap();
    let mut cfg = PipelineConfig::new(&rig, tmp.path().join("s"));
    cfg.speed = 5.0;
    let p = Pipeline::start(rig.clone(), capture, cfg).unwrap();
    p.start_recording(&opts("j", ImageEncoding::Png)).unwrap();
    run_for(&p, 2.0);
    p.stop_recording().unwrap();
    drop(p);
    let dir = tmp.path().join("s/j");
    let r = SessionReader::open(&dir).unwrap();
    assert!(r.rows().len() >= 100);
    for row in r.rows() {
        assert!(row.file.ends_with(".jpg"), "{}", row.file);
        let stored = std::fs::read(dir.join(&row.file)).unwrap();
        let cam: usize = row.camera[1..].parse().unwrap();
        assert!(
            stored == jpeg_for(cam, row.seq),
            "{}: bytes differ from what the camera sent",
            row.file
        );
    }
}

/// A `[storage]` table that turns the free-space floor off (tests on small tmpfs mounts).
const NO_MIN_FREE: &str = "[storage]\nroot = \"sessions\"\nmin_free_mb = 0\n";

/// Mounts a tmpfs of `size` on `dir/mnt`; `None` (test skipped) where mounting needs a
/// privilege this machine does not give.
fn tmpfs(tmp: &TempDir, size: &str) -> Option<(std::path::PathBuf, Mount)> {
    let mnt = tmp.path().join("mnt");
    std::fs::create_dir_all(&mnt).unwrap();
    let ok = Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
        .arg(&mnt)
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            !parallax_core::require_tools(),
            "cannot mount a tmpfs and PARALLAX_REQUIRE_TOOLS=1"
        );
        eprintln!("SKIP: cannot mount a tmpfs here (needs root)");
        return None;
    }
    Some((mnt.clone(), Mount(mnt)))
}

/// Issue 13 case 9: a start on a disk too full for the session's first files leaves nothing
/// `session check` cannot read (here: nothing at all).
#[test]
fn a_start_on_a_full_disk_leaves_nothing_unreadable() {
    let tmp = TempDir::new("fullstart");
    // Smaller than the session's reserve file: the start itself hits ENOSPC.
    let Some((mnt, _guard)) = tmpfs(&tmp, "64k") else {
        return;
    };
    let (_, rig) = write_rig(
        tmp.path(),
        &rig_text(2, 64, 48, 30.0, "seed = 4", NO_MIN_FREE),
    );
    let p = start(&rig, &mnt, 5.0);
    let e = p
        .start_recording(&opts("x", ImageEncoding::Raw))
        .unwrap_err();
    let dir = mnt.join("x");
    assert!(
        !dir.exists() || check_session(&dir, false).is_ok(),
        "start failed ({e:#}) and left {} unreadable",
        dir.display()
    );
}

/// Issue 13 case 6: `[storage] min_free_mb` refuses a start below it ...
#[test]
fn min_free_mb_refuses_to_start() {
    let tmp = TempDir::new("minfree");
    // 1e12 MB (an exabyte) is more than any disk has free.
    let extra = "[storage]\nroot = \"sessions\"\nmin_free_mb = 1000000000000\n";
    let (_, rig) = write_rig(tmp.path(), &rig_text(1, 64, 48, 30.0, "seed = 4", extra));
    let p = start(&rig, &tmp.path().join("s"), 5.0);
    let e = format!(
        "{:#}",
        p.start_recording(&opts("m", ImageEncoding::Raw))
            .unwrap_err()
    );
    assert!(e.contains("min_free_mb"), "{e}");
    assert!(!tmp.path().join("s/m").exists());
}

/// ... and stops a recording once free space falls below it, as a disk-full stop.
#[test]
fn min_free_mb_stops_a_recording() {
    let tmp = TempDir::new("minfree2");
    // 4 raw 160x120 cameras at 30 Hz write 2.3 MB/s: the floor is crossed after ~2 s, and
    // checked every second, long before the 16 MB are used up.
    let Some((mnt, _guard)) = tmpfs(&tmp, "16m") else {
        return;
    };
    let extra = "[storage]\nroot = \"sessions\"\nmin_free_mb = 12\n";
    let (_, rig) = write_rig(tmp.path(), &rig_text(4, 160, 120, 30.0, "seed = 4", extra));
    let p = start(&rig, &mnt, 1.0);
    p.start_recording(&opts("m", ImageEncoding::Raw)).unwrap();
    wait_until("the recording to stop by itself", || {
        p.status().recording.is_none()
    });
    let last = p.status().last_recording.unwrap();
    assert_eq!(last.state, SessionState::DiskFull);
    assert!(
        last.stop_reason
            .as_deref()
            .unwrap_or("")
            .contains("min_free_mb"),
        "{last:?}"
    );
    drop(p);
    let dir = mnt.join("m");
    assert!(check_session(&dir, false)
        .unwrap()
        .rows_unreadable
        .is_empty());
    // Stopped at the floor, well before the disk was actually full.
    let free = parallax::record::atomic::free_bytes(&mnt).unwrap();
    assert!(free >= 4 << 20, "free {free}");
}

/// Issue 13 case 9: `session record` exits non-zero, with the reason, after a disk-full stop.
#[test]
fn session_record_exits_non_zero_after_a_fault_stop() {
    let tmp = TempDir::new("fullexit");
    let Some((mnt, _guard)) = tmpfs(&tmp, "2m") else {
        return;
    };
    let (rig_path, _) = write_rig(
        tmp.path(),
        &rig_text(4, 160, 120, 30.0, "seed = 4", NO_MIN_FREE),
    );
    let out = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args([
            "session",
            "record",
            "--speed",
            "5",
            "--seconds",
            "600",
            "--raw",
        ])
        .args(["--id", "f", "--rig"])
        .arg(&rig_path)
        .arg("--storage")
        .arg(&mnt)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "exit 0 after a disk-full stop");
    assert!(
        err.contains("disk full") || err.contains("DiskFull"),
        "{err}"
    );
}

/// Unmounts on drop.
struct Mount(std::path::PathBuf);
impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn disk_full_stops_cleanly_and_everything_written_stays_readable() {
    let tmp = TempDir::new("full");
    let mnt = tmp.path().join("mnt");
    std::fs::create_dir_all(&mnt).unwrap();
    let ok = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"])
        .arg(&mnt)
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("SKIP: cannot mount a tmpfs here (needs root)");
        return;
    }
    let _guard = Mount(mnt.clone());
    let (_, rig) = write_rig(
        tmp.path(),
        &rig_text(4, 160, 120, 30.0, "seed = 4", NO_MIN_FREE),
    );
    let p = start(&rig, &mnt, 5.0);
    p.start_recording(&opts("f", ImageEncoding::Raw)).unwrap();
    wait_until("the recording to stop by itself", || {
        p.status().recording.is_none()
    });
    let st = p.status();
    let last = st.last_recording.clone().expect("the API reports the stop");
    assert_eq!(last.state, SessionState::DiskFull);
    assert_eq!(last.stop_reason.as_deref(), Some("disk full"));
    // Stopping again reports how it ended instead of failing.
    assert_eq!(p.stop_recording().unwrap().state, SessionState::DiskFull);
    // Capture goes on: framesets keep being grouped.
    let before = st.framesets_complete;
    run_for(&p, 1.0);
    assert!(p.status().framesets_complete > before);
    drop(p);

    let dir = mnt.join("f");
    let m = Manifest::load(&dir).unwrap();
    assert_eq!(m.state, SessionState::DiskFull);
    assert!(m.counts.framesets_written > 5, "{:?}", m.counts);
    let report = check_session(&dir, false).unwrap();
    assert!(
        report.rows_unreadable.is_empty() && report.torn_csv_bytes == 0,
        "{report:?}"
    );
    assert!(
        report.orphan_files.is_empty(),
        "partial files removed: {:?}",
        report.orphan_files
    );
    let r = SessionReader::open(&dir).unwrap();
    for row in r.rows() {
        r.load(row).unwrap();
    }
    assert!(events(&dir).iter().any(|e| e["event"] == "disk_full"));
}

#[test]
fn a_slow_writer_costs_frames_on_disk_never_triggers() {
    let tmp = TempDir::new("slow");
    let (_, rig) = write_rig(tmp.path(), &rig_text(2, 320, 240, 30.0, "seed = 6", ""));
    let capture = open_rig(&rig, None).unwrap();
    let mut cfg = PipelineConfig::new(&rig, tmp.path().join("s"));
    // 40x real time: 1200 framesets/s of two 320x240 PNGs is far beyond one core in debug.
    cfg.speed = 40.0;
    cfg.writer_queue = 2;
    let p = Pipeline::start(rig.clone(), capture, cfg).unwrap();
    p.start_recording(&opts("w", ImageEncoding::Png)).unwrap();
    let t0 = p.status();
    run_for(&p, 20.0);
    let t1 = p.status();
    let summary = p.stop_recording().unwrap();
    let writer_drops = p.drops().get("writer_queue_full").copied().unwrap_or(0);
    assert!(writer_drops > 0, "the writer kept up; nothing tested");
    // Grouping kept pace with the trigger: every fired trigger became a frameset.
    let fired = (t1.clock_ns - t0.clock_ns) as f64 / 33_333_333.0;
    let grouped = (t1.framesets_complete + t1.framesets_incomplete
        - t0.framesets_complete
        - t0.framesets_incomplete) as f64;
    const MIN_GROUPED_FRACTION: f64 = 0.9;
    assert!(
        grouped >= MIN_GROUPED_FRACTION * fired,
        "grouped {grouped} of {fired} triggers"
    );
    assert!(summary.framesets_written > 0);
    drop(p);
    assert!(check_session(&tmp.path().join("s/w"), false)
        .unwrap()
        .is_clean());
}

#[test]
fn kill_9_mid_recording_then_session_check_repairs() {
    let tmp = TempDir::new("kill");
    let sim = "seed = 8\ntrigger_latency_us = 100.0\ntrigger_jitter_us = 20.0";
    let (rig_path, _) = write_rig(tmp.path(), &rig_text(3, 96, 64, 30.0, sim, ""));
    let storage = tmp.path().join("s");
    let exe = env!("CARGO_BIN_EXE_parallax");
    let mut child = Command::new(exe)
        .args(["session", "record", "--speed", "5", "--id", "k", "--rig"])
        .arg(&rig_path)
        .arg("--storage")
        .arg(&storage)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let dir = storage.join("k");
    let csv = dir.join("frames.csv");
    wait_until("rows in frames.csv", || {
        std::fs::read_to_string(&csv).is_ok_and(|t| t.lines().count() > 200)
    });
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(Manifest::load(&dir).unwrap().state, SessionState::Recording);

    let out = Command::new(exe)
        .args(["session", "check", "--json"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["repaired"], true);
    assert_eq!(report["state_after"], "recovered");
    let m = Manifest::load(&dir).unwrap();
    assert_eq!(m.state, SessionState::Recovered);
    // Issue 13 case 9: the recovered end time is on the same clock as the start, not before it.
    let stopped = m
        .stopped_realtime_ns
        .expect("recovered sessions have an end time");
    assert!(
        stopped >= m.started_realtime_ns,
        "stopped {stopped} before started {}",
        m.started_realtime_ns
    );
    let again = check_session(&dir, false).unwrap();
    assert!(again.is_clean(), "after repair: {again:?}");
    let complete = assert_complete_framesets_read_back(&dir);
    assert_eq!(complete as u64, m.counts.framesets_complete);
    assert!(complete > 60, "complete framesets: {complete}");
}

/// Counts the frames a pipeline hands back.
fn counting_recycler() -> (
    parallax::capture::pipeline::FrameRecycler,
    std::sync::Arc<std::sync::atomic::AtomicU64>,
) {
    let n = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let n2 = n.clone();
    let r = parallax::capture::pipeline::FrameRecycler(std::sync::Arc::new(move |_f| {
        n2.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    }));
    (r, n)
}

fn start_with(
    rig: &parallax_core::Rig,
    storage: &Path,
    sink: parallax::capture::pipeline::RecordSink,
    recycle: parallax::capture::pipeline::FrameRecycler,
) -> Pipeline {
    let capture = open_rig(rig, None).unwrap();
    let mut cfg = PipelineConfig::new(rig, storage.to_path_buf());
    cfg.speed = 5.0;
    cfg.sink = sink;
    cfg.recycle = Some(recycle);
    Pipeline::start(rig.clone(), capture, cfg).unwrap()
}

/// Virtual seconds each sink test records: 60 framesets at 30 Hz.
const SINK_TEST_S: f64 = 2.0;
/// Framesets at least written of the 60 triggered: a loaded test machine may drop a few at the
/// start and end of the window, never many.
const SINK_TEST_MIN_SETS: u64 = 50;

#[test]
fn null_sink_takes_framesets_and_returns_every_frame() {
    let tmp = TempDir::new("nullsink");
    let (_, rig) = write_rig(tmp.path(), &rig_text(4, 64, 48, 30.0, "seed = 3", ""));
    let (recycle, returned) = counting_recycler();
    let p = start_with(
        &rig,
        &tmp.path().join("sessions"),
        parallax::capture::pipeline::RecordSink::Null,
        recycle,
    );
    p.start_recording(&opts("n", ImageEncoding::Raw)).unwrap();
    run_for(&p, SINK_TEST_S);
    let taken = p.status().recording.unwrap();
    let summary = p.stop_recording().unwrap();
    assert_eq!(summary.state, SessionState::Stopped);
    let frames_total = p.frames_total();
    drop(p);
    assert!(
        taken.framesets_written >= SINK_TEST_MIN_SETS,
        "null sink took {} framesets, want >= {SINK_TEST_MIN_SETS}",
        taken.framesets_written
    );
    assert_eq!(
        taken.bytes_written, 0,
        "the null sink writes no frame bytes"
    );
    let back = returned.load(std::sync::atomic::Ordering::SeqCst);
    assert!(
        back >= taken.frames_written && back <= frames_total,
        "returned {back} frames; null sink took {}, cameras delivered {frames_total}",
        taken.frames_written
    );
    let files = std::fs::read_dir(tmp.path().join("sessions/n/cams/c0"))
        .unwrap()
        .count();
    assert_eq!(files, 0, "null sink stored frame files");
}

/// Direct I/O (the default) and buffered writes each record framesets that read back.
#[test]
fn direct_io_recording_reads_back_and_returns_written_frames() {
    recording_reads_back_and_returns_written_frames(true);
}

#[test]
fn buffered_recording_reads_back_and_returns_written_frames() {
    recording_reads_back_and_returns_written_frames(false);
}

fn recording_reads_back_and_returns_written_frames(direct_io: bool) {
    let tmp = TempDir::new(if direct_io { "directio" } else { "buffered" });
    // 96 x 64 GREY8 = 6144 bytes: one aligned block through O_DIRECT and a 2048-byte tail.
    let (_, rig) = write_rig(tmp.path(), &rig_text(4, 96, 64, 30.0, "seed = 4", ""));
    let (recycle, returned) = counting_recycler();
    let p = start_with(
        &rig,
        &tmp.path().join("sessions"),
        parallax::capture::pipeline::RecordSink::Disk,
        recycle,
    );
    let mut o = opts("d", ImageEncoding::Raw);
    assert!(o.direct_io, "direct I/O is the default");
    o.direct_io = direct_io;
    p.start_recording(&o).unwrap();
    run_for(&p, SINK_TEST_S);
    let summary = p.stop_recording().unwrap();
    drop(p);
    assert_eq!(summary.state, SessionState::Stopped);
    assert!(
        summary.framesets_complete >= SINK_TEST_MIN_SETS,
        "{} complete framesets, want >= {SINK_TEST_MIN_SETS}",
        summary.framesets_complete
    );
    let back = returned.load(std::sync::atomic::Ordering::SeqCst);
    assert!(
        back >= summary.frames_written,
        "returned {back} frames, wrote {}",
        summary.frames_written
    );
    let dir = tmp.path().join("sessions/d");
    let report = check_session(&dir, false).unwrap();
    assert!(report.is_clean(), "{report:?}");
    let read = assert_complete_framesets_read_back(&dir) as u64;
    assert_eq!(read, summary.framesets_complete);
}
