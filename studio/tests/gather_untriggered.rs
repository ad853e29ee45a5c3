//! `gather` of a studio session where one host part has no trigger log (its cameras are
//! externally triggered or free-running): its frames join the studio framesets by studio time,
//! through its clock log, within the rig's sync tolerance. The parts are real recordings on
//! disk (manifest, frames.csv, frame files, logs) read back through the recording reader.

use std::path::{Path, PathBuf};

use parallax_capture::record::manifest::{CAMS_DIR, FRAMES_FILE, MANIFEST_FORMAT, RIG_FILE};
use parallax_capture::record::rows::FRAMES_HEADER;
use parallax_capture::record::{
    FrameRow, Manifest, ManifestCamera, SessionCounts, SessionKind, SessionReader, SessionState,
};
use parallax_studio::clocklog::{append_clock, ClockRecord, CLOCK_FILE};
use parallax_studio::manifest::{append_trigger, TRIGGERS_FILE};
use parallax_studio::{
    gather, HostPart, PartState, StudioFile, StudioManifest, TriggerRecord, TriggerSchedule,
};

/// Studio triggers of the session, 100 ms apart (the studio clock starts at 10 s).
const TRIGGERS: u64 = 12;
const PERIOD_NS: i64 = 100_000_000;
const T0_NS: i64 = 10_000_000_000;
/// Host h2's frames expose 40 µs after each studio trigger time (an external trigger
/// generator locked to the studio), inside the dome's 100 µs sync tolerance; it also delivers
/// frames 50 ms after each, which must not be taken.
const H2_LAG_NS: i64 = 40_000;
const H2_STRAY_NS: i64 = 50_000_000;
/// Host h2's host clock runs 25 ms behind the studio clock; its rig clock is the host clock.
const H2_OFFSET_NS: i64 = -25_000_000;

fn studio() -> StudioFile {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../rigs/studios/dome-3x4.toml");
    StudioFile::load(&p).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pxstudio-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes one host part: frames `(own frameset, trigger_seq, rig time, tag)` of each camera,
/// each frame file holding its tag.
fn write_part(dir: &Path, cameras: &[String], frames: &[(u64, Option<u64>, i64, String)]) {
    std::fs::create_dir_all(dir.join(CAMS_DIR)).unwrap();
    let mut csv = format!("{FRAMES_HEADER}\n");
    for c in cameras {
        std::fs::create_dir_all(dir.join(CAMS_DIR).join(c)).unwrap();
        for (fs, trig, rig_ns, tag) in frames {
            let file = format!("{CAMS_DIR}/{c}/{fs:08}.raw");
            std::fs::write(dir.join(&file), format!("{c} {tag}")).unwrap();
            let row = FrameRow {
                frameset: *fs,
                camera: c.clone(),
                seq: *fs,
                trigger_seq: *trig,
                device_ns: *rig_ns,
                host_mono_ns: *rig_ns,
                realtime_ns: *rig_ns,
                exposure_us: 1000.0,
                gain_db: 0.0,
                flags: 0,
                width: 8,
                height: 8,
                pixel_format: "GREY8".into(),
                file,
            };
            csv.push_str(&row.to_line());
        }
    }
    std::fs::write(dir.join(FRAMES_FILE), csv).unwrap();
    std::fs::write(dir.join(RIG_FILE), "").unwrap();
    Manifest {
        format: MANIFEST_FORMAT.into(),
        session_id: "s".into(),
        kind: SessionKind::Scene,
        rig_id: "part".into(),
        rig_file: RIG_FILE.into(),
        calibration_id: None,
        encoding: "raw".into(),
        started_realtime_ns: 0,
        stopped_realtime_ns: Some(1),
        state: SessionState::Stopped,
        stop_reason: None,
        cameras: cameras
            .iter()
            .map(|c| ManifestCamera {
                id: c.clone(),
                serial: None,
                width: 8,
                height: 8,
                pixel_format: "GREY8".into(),
            })
            .collect(),
        counts: SessionCounts::default(),
        command: None,
    }
    .store(dir)
    .unwrap();
}

/// Writes a clock log covering the session: rig = host clock, host = studio + offset.
fn write_clock(dir: &Path, offset_ns: i64) {
    let mut f = std::fs::File::create(dir.join(CLOCK_FILE)).unwrap();
    let start = T0_NS - 1_000_000_000 + offset_ns;
    for k in 0..(TRIGGERS as i64 * PERIOD_NS / 200_000_000 + 10) {
        let host_ns = start + k * 200_000_000;
        append_clock(
            &mut f,
            &ClockRecord {
                rig_ns: host_ns,
                host_ns,
                offset_ns,
                bound_ns: 30_000,
            },
        )
        .unwrap();
    }
}

fn trigger_time(s: u64) -> i64 {
    T0_NS + s as i64 * PERIOD_NS
}

/// Writes the session: h0 and h1 fired every studio trigger (with their own offsets and a
/// few µs of firing jitter); h2 has no trigger log.
fn write_session(root: &Path, studio: &StudioFile) -> StudioManifest {
    let mut m = StudioManifest::new("dome", "s", "sim-dome-12");
    m.schedule = Some(TriggerSchedule {
        first_seq: 0,
        t0_studio_ns: T0_NS,
        period_ns: PERIOD_NS,
        count: TRIGGERS,
    });
    for (host, offset_ns, jitter_ns) in
        [("h0", 3_000_000i64, 10_000i64), ("h1", -2_000_000, 20_000)]
    {
        let dir = root.join(host);
        let cams = studio.host(host).unwrap().cameras.clone();
        let frames: Vec<_> = (0..TRIGGERS)
            .map(|s| {
                (
                    s,
                    Some(s),
                    trigger_time(s) + offset_ns,
                    format!("trigger {s}"),
                )
            })
            .collect();
        write_part(&dir, &cams, &frames);
        let mut log = std::fs::File::create(dir.join(TRIGGERS_FILE)).unwrap();
        for s in 0..TRIGGERS {
            append_trigger(
                &mut log,
                &TriggerRecord {
                    studio_seq: s,
                    local_seq: s,
                    studio_ns: trigger_time(s),
                    fired_local_ns: trigger_time(s) + offset_ns + jitter_ns,
                    offset_ns,
                    suspect: None,
                },
            )
            .unwrap();
        }
        write_clock(&dir, offset_ns);
        m.upsert_part(part(host, &cams, &dir));
    }
    // h2: externally triggered, its own frameset numbers, on its own clock; a stray frame
    // between every two triggers.
    let dir = root.join("h2");
    let cams = studio.host("h2").unwrap().cameras.clone();
    let mut frames = Vec::new();
    for s in 0..TRIGGERS {
        let studio_ns = trigger_time(s) + H2_LAG_NS;
        frames.push((
            2 * s,
            None,
            studio_ns + H2_OFFSET_NS,
            format!("trigger {s}"),
        ));
        frames.push((
            2 * s + 1,
            None,
            studio_ns + H2_STRAY_NS + H2_OFFSET_NS,
            format!("stray after {s}"),
        ));
    }
    write_part(&dir, &cams, &frames);
    write_clock(&dir, H2_OFFSET_NS);
    m.upsert_part(part("h2", &cams, &dir));
    m
}

fn part(host: &str, cams: &[String], dir: &Path) -> HostPart {
    HostPart {
        host: host.into(),
        part: 0,
        cameras: cams.to_vec(),
        dir: dir.display().to_string(),
        state: PartState::Stopped,
        framesets_written: 0,
    }
}

#[test]
fn a_part_without_trigger_log_joins_by_studio_time() {
    let studio = studio();
    let root = tmp("untriggered");
    let m = write_session(&root.join("parts"), &studio);
    assert!(!root.join("parts/h2").join(TRIGGERS_FILE).exists());
    let out = root.join("gathered");
    let report = gather(&studio, &m, |p| PathBuf::from(&p.dir), &out).unwrap();
    assert_eq!(
        (report.framesets, report.framesets_complete),
        (TRIGGERS as usize, TRIGGERS as usize),
        "{:#?}",
        report.incomplete
    );
    // Every camera's frame of studio frameset s is the one exposed for trigger s.
    let r = SessionReader::open(&out).unwrap();
    assert_eq!(r.complete_framesets().len(), TRIGGERS as usize);
    for (fs, rows) in r.framesets() {
        assert_eq!(rows.len(), 12, "frameset {fs}");
        for row in rows {
            let text = std::fs::read_to_string(out.join(&row.file)).unwrap();
            assert_eq!(
                text,
                format!("{} trigger {fs}", row.camera),
                "frameset {fs} camera {}",
                row.camera
            );
        }
    }
    assert!(out.join("hosts/h2.0").join(CLOCK_FILE).exists());

    // Without its clock log h2 cannot be placed: every frameset lacks its cameras, and says
    // why.
    std::fs::remove_file(root.join("parts/h2").join(CLOCK_FILE)).unwrap();
    let blind = gather(&studio, &m, |p| PathBuf::from(&p.dir), &root.join("blind")).unwrap();
    assert_eq!(blind.framesets_complete, 0);
    assert!(blind.incomplete.iter().all(|f| f.missing.len() == 4
        && f.missing[0]
            .reason
            .contains("no trigger log and no clock log")));
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_wrong_clock_offset_is_caught_by_the_tolerance_not_merged() {
    // h2's clock log says its host clock is 25 ms + 30 µs behind: its frames land 70 µs
    // from the triggers — still inside the 100 µs tolerance. 25 ms + 200 µs: outside, so
    // nothing of h2 merges rather than the wrong frames.
    let studio = studio();
    for (extra_ns, merges) in [(30_000i64, true), (200_000, false)] {
        let root = tmp(&format!("offset{extra_ns}"));
        let m = write_session(&root.join("parts"), &studio);
        write_clock(&root.join("parts/h2"), H2_OFFSET_NS - extra_ns);
        let g = gather(&studio, &m, |p| PathBuf::from(&p.dir), &root.join("g")).unwrap();
        let want = if merges { TRIGGERS as usize } else { 0 };
        assert_eq!(g.framesets_complete, want, "extra {extra_ns} ns");
        if !merges {
            assert!(g.incomplete.iter().all(|f| f.missing.len() == 4
                && f.missing[0]
                    .reason
                    .contains("within the sync tolerance 100 µs")));
        }
        std::fs::remove_dir_all(&root).unwrap();
    }
}
