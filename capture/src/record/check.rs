//! `parallax session check DIR [--repair]`: verifies a session after a crash and, with repair,
//! makes it consistent again: cuts torn tails off `frames.csv` and `events.jsonl`, drops rows
//! whose files are missing or unreadable, removes temporaries and unreferenced frame files
//! (written by a frameset whose rows never made it out), and rewrites the manifest from what
//! is actually on disk.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::path::Path;

use serde::Serialize;

use super::atomic::{write_atomic, TMP_SUFFIX};
use super::events::{Event, EventRecord};
use super::manifest::*;
use super::reader::{load_row, parse_rows, OUT_OF_SYNC, SKIP_FLAGS};
use super::rows::FRAMES_HEADER;
use super::RecordError;
use parallax_core::time::{host_mono_now_ns, realtime_now_ns};

/// What `session check` found (and did).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CheckReport {
    pub session: String,
    /// Manifest state before the check (`None`: no readable manifest).
    pub state_before: Option<SessionState>,
    pub rows_ok: u64,
    /// Rows whose file is missing, short or does not decode: (file, why).
    pub rows_unreadable: Vec<(String, String)>,
    pub torn_csv_bytes: u64,
    pub torn_events_bytes: u64,
    /// Frame files no row points at.
    pub orphan_files: Vec<String>,
    /// `*.tmp` leftovers of interrupted atomic writes.
    pub tmp_files: Vec<String>,
    pub framesets_complete: u64,
    pub framesets_incomplete: u64,
    /// Of the incomplete: framesets flagged OUT_OF_SYNC (a studio gather's trigger spread or
    /// clock step).
    pub framesets_out_of_sync: u64,
    /// Whether the manifest counts disagreed with the disk.
    pub manifest_stale: bool,
    pub repaired: bool,
    pub state_after: Option<SessionState>,
}

impl CheckReport {
    /// Whether the session is consistent as it stands.
    pub fn is_clean(&self) -> bool {
        self.state_before.is_some()
            && self.state_before != Some(SessionState::Recording)
            && self.rows_unreadable.is_empty()
            && self.torn_csv_bytes == 0
            && self.torn_events_bytes == 0
            && self.orphan_files.is_empty()
            && self.tmp_files.is_empty()
            && !self.manifest_stale
    }
}

/// Checks session `dir`; with `repair`, fixes what it finds.
pub fn check_session(dir: &Path, repair: bool) -> Result<CheckReport, RecordError> {
    let mut report = CheckReport {
        session: dir.display().to_string(),
        ..Default::default()
    };
    let manifest = Manifest::load(dir).ok();
    report.state_before = manifest.as_ref().map(|m| m.state);

    let csv_path = dir.join(FRAMES_FILE);
    let last_write = std::fs::metadata(&csv_path)
        .and_then(|md| md.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .and_then(|d| i64::try_from(d.as_nanos()).ok());
    let csv_bytes = std::fs::read(&csv_path).map_err(|e| RecordError::io(&csv_path, e))?;
    let parsed = parse_rows(&csv_bytes, &csv_path.display().to_string())?;
    report.torn_csv_bytes = parsed.torn_bytes;

    let mut good = Vec::new();
    let mut bytes_written = 0u64;
    for row in parsed.rows {
        match load_row(dir, &row) {
            Ok(_) => {
                bytes_written += std::fs::metadata(dir.join(&row.file))
                    .map(|m| m.len())
                    .unwrap_or(0);
                good.push(row);
            }
            Err(why) => report.rows_unreadable.push((row.file.clone(), why)),
        }
    }
    report.rows_ok = good.len() as u64;

    // Which cameras a complete frameset needs: the manifest's, else the rig copy's.
    let cameras: Vec<String> = match &manifest {
        Some(m) => m.cameras.iter().map(|c| c.id.clone()).collect(),
        None => match parallax_core::Rig::load(dir.join(RIG_FILE)) {
            Ok(rig) => rig.cameras.iter().map(|c| c.id.clone()).collect(),
            Err(_) => {
                let mut seen = BTreeSet::new();
                good.iter().for_each(|r| {
                    seen.insert(r.camera.clone());
                });
                seen.into_iter().collect()
            }
        },
    };
    let mut sets: BTreeMap<u64, Vec<(&str, u32)>> = BTreeMap::new();
    for r in &good {
        sets.entry(r.frameset)
            .or_default()
            .push((&r.camera, r.flags));
    }
    for rows in sets.values() {
        let complete = rows.len() == cameras.len()
            && rows.iter().all(|(_, f)| f & SKIP_FLAGS == 0)
            && cameras.iter().all(|c| rows.iter().any(|(rc, _)| rc == c));
        if rows.iter().any(|(_, f)| f & OUT_OF_SYNC != 0) {
            report.framesets_out_of_sync += 1;
        }
        if complete {
            report.framesets_complete += 1;
        } else {
            report.framesets_incomplete += 1;
        }
    }

    // Files on disk that no row references, and temporaries anywhere in the session.
    let referenced: HashSet<&str> = good.iter().map(|r| r.file.as_str()).collect();
    let unreadable: HashSet<&str> = report
        .rows_unreadable
        .iter()
        .map(|(f, _)| f.as_str())
        .collect();
    for name in list_files(dir, "") {
        if name.ends_with(TMP_SUFFIX) {
            report.tmp_files.push(name);
        } else if name.starts_with(&format!("{CAMS_DIR}/"))
            && !referenced.contains(name.as_str())
            && !unreadable.contains(name.as_str())
        {
            report.orphan_files.push(name);
        }
    }

    let events_path = dir.join(EVENTS_FILE);
    let events_bytes = std::fs::read(&events_path).unwrap_or_default();
    let events_valid = valid_events_len(&events_bytes);
    report.torn_events_bytes = events_bytes.len() as u64 - events_valid;

    let counts = SessionCounts {
        frames_written: good.len() as u64,
        framesets_written: sets.len() as u64,
        framesets_complete: report.framesets_complete,
        framesets_incomplete: report.framesets_incomplete,
        bytes_written,
        frames_dropped: manifest
            .as_ref()
            .map(|m| m.counts.frames_dropped.clone())
            .unwrap_or_default(),
    };
    report.manifest_stale = match &manifest {
        Some(m) => {
            m.counts.frames_written != counts.frames_written
                || m.counts.framesets_written != counts.framesets_written
                || m.counts.framesets_complete != counts.framesets_complete
        }
        None => true,
    };
    report.state_after = report.state_before;
    if !repair || report.is_clean() {
        return Ok(report);
    }

    // Repair. Order: data files first, then the row index, then the manifest.
    if !report.rows_unreadable.is_empty() || report.torn_csv_bytes > 0 {
        let mut text = format!("{FRAMES_HEADER}\n");
        for r in &good {
            text += &r.to_line();
        }
        write_atomic(&csv_path, text.as_bytes()).map_err(|e| RecordError::io(&csv_path, e))?;
    }
    for f in report.tmp_files.iter().chain(&report.orphan_files) {
        let _ = std::fs::remove_file(dir.join(f));
    }
    for (f, _) in &report.rows_unreadable {
        let _ = std::fs::remove_file(dir.join(f));
    }
    let _ = std::fs::remove_file(dir.join(".reserve"));
    if report.torn_events_bytes > 0 {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(&events_path)
            .map_err(|e| RecordError::io(&events_path, e))?;
        f.set_len(events_valid)
            .map_err(|e| RecordError::io(&events_path, e))?;
    }
    let mut m = match manifest {
        Some(m) => m,
        None => rebuild_manifest(dir, &cameras, &good)?,
    };
    if m.state == SessionState::Recording {
        m.state = SessionState::Recovered;
        m.stop_reason = Some(
            "the recorder stopped without closing the session; recovered by session check".into(),
        );
        // The last write to frames.csv (before any repair) is when recording stopped: rows'
        // realtime_ns may come from a device clock. Never before the start.
        let stopped = last_write.or_else(|| good.iter().map(|r| r.realtime_ns).max());
        m.stopped_realtime_ns = Some(
            stopped
                .unwrap_or(m.started_realtime_ns)
                .max(m.started_realtime_ns),
        );
    }
    m.counts = counts;
    m.store(dir)?;
    let what = format!(
        "kept {} rows, dropped {} unreadable, cut {} torn bytes, removed {} orphan and {} temporary files",
        report.rows_ok,
        report.rows_unreadable.len(),
        report.torn_csv_bytes,
        report.orphan_files.len(),
        report.tmp_files.len()
    );
    let rec = EventRecord {
        host_mono_ns: host_mono_now_ns(),
        realtime_ns: realtime_now_ns(),
        event: Event::Repaired { what },
    };
    if let Ok(mut line) = serde_json::to_string(&rec) {
        line.push('\n');
        use std::io::Write;
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&events_path)
        {
            let _ = f.write_all(line.as_bytes());
        }
    }
    report.repaired = true;
    report.state_after = Some(m.state);
    Ok(report)
}

fn rebuild_manifest(
    dir: &Path,
    cameras: &[String],
    rows: &[super::FrameRow],
) -> Result<Manifest, RecordError> {
    let rig = parallax_core::Rig::load(dir.join(RIG_FILE)).ok();
    Ok(Manifest {
        format: MANIFEST_FORMAT.to_string(),
        session_id: dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default(),
        kind: SessionKind::Scene,
        rig_id: rig.as_ref().map(|r| r.id.clone()).unwrap_or_default(),
        rig_file: RIG_FILE.to_string(),
        calibration_id: None,
        encoding: "png".into(),
        started_realtime_ns: rows.iter().map(|r| r.realtime_ns).min().unwrap_or(0),
        stopped_realtime_ns: None,
        state: SessionState::Recording,
        stop_reason: None,
        cameras: cameras
            .iter()
            .map(|id| {
                let first = rows.iter().find(|r| &r.camera == id);
                ManifestCamera {
                    id: id.clone(),
                    serial: None,
                    width: first.map_or(0, |r| r.width),
                    height: first.map_or(0, |r| r.height),
                    pixel_format: first.map_or(String::new(), |r| r.pixel_format.clone()),
                }
            })
            .collect(),
        counts: SessionCounts::default(),
        command: None,
    })
}

/// Byte length of the prefix of `events.jsonl` made of complete JSON lines.
fn valid_events_len(bytes: &[u8]) -> u64 {
    let mut pos = 0;
    while pos < bytes.len() {
        let Some(nl) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            break;
        };
        if serde_json::from_slice::<serde_json::Value>(&bytes[pos..pos + nl]).is_err() {
            break;
        }
        pos += nl + 1;
    }
    pos as u64
}

/// Every file under `dir`, as `/`-separated paths relative to the session root.
fn list_files(root: &Path, rel: &str) -> Vec<String> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(root.join(rel)) else {
        return out;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let p = if rel.is_empty() {
            name
        } else {
            format!("{rel}/{name}")
        };
        match e.file_type() {
            Ok(t) if t.is_dir() => out.extend(list_files(root, &p)),
            Ok(_) => out.push(p),
            Err(_) => {}
        }
    }
    out
}
