//! `gather`: every host's part of a studio session copied into one session folder that reads
//! like a single-host recording — `manifest.json` with every studio camera, the studio rig as
//! `rig.toml`, `frames.csv` with one frameset per studio trigger (frameset index = trigger
//! sequence = studio trigger number) and `cams/<camera>/<frameset:08>.<ext>` — plus
//! `studio.json` (the studio manifest and every incomplete frameset with its reasons) and
//! `hosts/<host>.<part>/` (each part's own manifest, events and trigger log, for the record).
//! Each part is merged by its trigger log, the studio trigger box's pulse sequence, or studio
//! time through its clock log (`studio-clock.jsonl`; see [`crate::merge`]).
//! Every frame of a frameset the studio doubts as a whole (trigger spread, clock step) carries
//! `FrameFlags::OUT_OF_SYNC`, so the folder's readers skip exactly the studio's incomplete
//! framesets: missing frames are absent and bad ones keep their own flags.
//!
//! Frames are hard-linked when the part is on the same file system, copied otherwise. Parts on
//! other machines are reached through whatever makes their folders readable here (a mount,
//! rsync beforehand); the folder of each part is resolved by the caller.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use parallax_capture::record::manifest::{
    CAMS_DIR, EVENTS_FILE, FRAMES_FILE, MANIFEST_FILE, MANIFEST_FORMAT, RIG_FILE,
};
use parallax_capture::record::rows::FRAMES_HEADER;
use parallax_capture::record::{
    Manifest, ManifestCamera, SessionCounts, SessionReader, SessionState,
};
use parallax_core::FrameFlags;
use serde::Serialize;

use crate::clocklog::{read_clock, ClockMap, CLOCK_FILE};
use crate::file::{StudioFile, StudioSync};
use crate::manifest::{read_triggers, HostPart, StudioManifest, STUDIO_FILE, TRIGGERS_FILE};
use crate::merge::{merge_parts, slots_without_triggers, MergedFrameset, PartKey, PartRows};
use crate::StudioError;

/// What [`gather`] did.
#[derive(Clone, Debug, Serialize)]
pub struct GatherReport {
    pub out: PathBuf,
    pub framesets: usize,
    pub framesets_complete: usize,
    pub frames: u64,
    pub bytes: u64,
    /// Frames hard-linked rather than copied.
    pub linked: u64,
    /// Every frameset that is not complete, with its reasons.
    pub incomplete: Vec<MergedFrameset>,
}

#[derive(Serialize)]
struct StudioFileOut<'a> {
    manifest: &'a StudioManifest,
    framesets: usize,
    framesets_complete: usize,
    incomplete: &'a [MergedFrameset],
}

fn link_or_copy(from: &Path, to: &Path) -> Result<(u64, bool), StudioError> {
    // Into a folder gathered before (`gather_into` with `force`): `to` may be a hard link of
    // `from` itself, and copying onto it would truncate the host's frame. Unlinking it
    // leaves the host's file alone.
    if std::fs::symlink_metadata(to).is_ok() {
        std::fs::remove_file(to).map_err(|e| StudioError::io(to, e))?;
    }
    if std::fs::hard_link(from, to).is_ok() {
        let len = std::fs::metadata(to)
            .map_err(|e| StudioError::io(to, e))?
            .len();
        return Ok((len, true));
    }
    let len = std::fs::copy(from, to).map_err(|e| StudioError::io(from, e))?;
    Ok((len, false))
}

/// Gathers `manifest`'s parts (folder of each from `dir_of`) into `out`, which must not
/// exist or be empty.
pub fn gather(
    studio: &StudioFile,
    manifest: &StudioManifest,
    dir_of: impl Fn(&HostPart) -> PathBuf,
    out: &Path,
) -> Result<GatherReport, StudioError> {
    gather_into(studio, manifest, dir_of, out, false)
}

/// [`gather`], into a folder that need not be empty when `force` (`parallax studio gather
/// --force`): the session's files are rewritten, files of an earlier gather that this one
/// does not name stay (no reader looks at frames `frames.csv` does not list).
pub fn gather_into(
    studio: &StudioFile,
    manifest: &StudioManifest,
    dir_of: impl Fn(&HostPart) -> PathBuf,
    out: &Path,
    force: bool,
) -> Result<GatherReport, StudioError> {
    if !force
        && out.exists()
        && std::fs::read_dir(out)
            .map_err(|e| StudioError::io(out, e))?
            .next()
            .is_some()
    {
        return Err(StudioError::Invalid(format!(
            "{} exists and is not empty; gather writes a new session folder",
            out.display()
        )));
    }
    if manifest.parts.is_empty() {
        return Err(StudioError::Invalid(format!(
            "session `{}`: the studio manifest lists no host part",
            manifest.session_id
        )));
    }
    let mut parts = Vec::new();
    let mut readers = Vec::new();
    let mut dirs = Vec::new();
    for p in &manifest.parts {
        if studio.host(&p.host).is_none() {
            return Err(StudioError::Invalid(format!(
                "session `{}`: part of host `{}`, which studio `{}` does not have",
                manifest.session_id, p.host, studio.id
            )));
        }
        let dir = dir_of(p);
        let reader = SessionReader::open(&dir).map_err(|source| StudioError::Record {
            host: p.host.clone(),
            source,
        })?;
        let triggers_path = dir.join(TRIGGERS_FILE);
        let triggers = if triggers_path.exists() {
            read_triggers(&triggers_path)?
        } else {
            Vec::new()
        };
        let clock_path = dir.join(CLOCK_FILE);
        let clock = if clock_path.exists() {
            read_clock(&clock_path)?
        } else {
            ClockMap::default()
        };
        let rows = reader.rows().to_vec();
        parts.push(PartRows {
            host: p.host.clone(),
            part: p.part,
            key: PartKey::of(studio.sync, &triggers, &rows),
            rows,
            triggers,
            clock,
        });
        readers.push(reader);
        dirs.push(dir);
    }
    // The studio framesets. Studio triggers: the manifest's schedule (every trigger of it,
    // fired or not) and every trigger a host logged (`fire` schedules after the first are
    // only there). One trigger box: every pulse a host saw. Neither: the studio-time parts'
    // framesets clustered within the sync tolerance.
    let tolerance_ns = studio.rig.sync_tolerance_ns;
    let seqs: Vec<(u64, i64)> = match studio.sync {
        StudioSync::StudioTriggers => {
            let mut seq_times: BTreeMap<u64, i64> = BTreeMap::new();
            if let Some(s) = &manifest.schedule {
                seq_times.extend(s.seqs().filter_map(|q| s.time_of(q).map(|t| (q, t))));
            }
            for t in parts
                .iter()
                .filter(|p| p.key == PartKey::StudioTriggers)
                .flat_map(|p| &p.triggers)
            {
                seq_times.entry(t.studio_seq).or_insert(t.studio_ns);
            }
            if seq_times.is_empty() {
                slots_without_triggers(&parts, tolerance_ns)
            } else {
                seq_times.into_iter().collect()
            }
        }
        StudioSync::TriggerBox => slots_without_triggers(&parts, tolerance_ns),
    };
    let cameras: Vec<(String, String)> = studio
        .rig
        .cameras
        .iter()
        .filter_map(|c| studio.host_of(&c.id).map(|h| (c.id.clone(), h.id.clone())))
        .collect();
    let merged = merge_parts(&cameras, &parts, &seqs, &manifest.outages, tolerance_ns);

    std::fs::create_dir_all(out.join(CAMS_DIR)).map_err(|e| StudioError::io(out, e))?;
    for (c, _) in &cameras {
        let d = out.join(CAMS_DIR).join(c);
        std::fs::create_dir_all(&d).map_err(|e| StudioError::io(&d, e))?;
    }
    let mut csv = format!("{FRAMES_HEADER}\n");
    let (mut frames, mut bytes, mut linked) = (0u64, 0u64, 0u64);
    let mut framesets_with_frames = 0u64;
    for fs in &merged {
        let mut any = false;
        for (ci, slot) in fs.frames.iter().enumerate() {
            let Some((pi, ri)) = *slot else { continue };
            let mut row = parts[pi].rows[ri].clone();
            let from = readers[pi]
                .row_path(&row)
                .map_err(|source| StudioError::Record {
                    host: parts[pi].host.clone(),
                    source,
                })?;
            let ext = Path::new(&row.file)
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("raw")
                .to_string();
            let rel = format!("{CAMS_DIR}/{}/{:08}.{ext}", cameras[ci].0, fs.studio_seq);
            let (n, hard) = link_or_copy(&from, &out.join(&rel))?;
            bytes += n;
            linked += hard as u64;
            frames += 1;
            any = true;
            row.frameset = fs.studio_seq;
            row.trigger_seq = Some(fs.studio_seq);
            row.file = rel;
            // A frameset in doubt as a whole (trigger spread, clock step): every consumer of
            // the gathered folder skips it, as the studio does. Missing and bad frames need
            // no mark: the reader already sees them.
            if !fs.flags.is_empty() {
                row.flags |= FrameFlags::OUT_OF_SYNC.0;
            }
            csv.push_str(&row.to_line());
        }
        framesets_with_frames += any as u64;
    }
    let write = |name: &str, data: &[u8]| -> Result<(), StudioError> {
        let p = out.join(name);
        parallax_capture::record::atomic::write_atomic(&p, data).map_err(|e| StudioError::io(&p, e))
    };
    write(FRAMES_FILE, csv.as_bytes())?;
    write(RIG_FILE, studio.rig.source_toml.as_bytes())?;
    write(EVENTS_FILE, b"")?;

    // Cameras as the parts recorded them, in studio rig order.
    let mut by_id: BTreeMap<String, ManifestCamera> = BTreeMap::new();
    for r in &readers {
        for c in &r.manifest().cameras {
            by_id.insert(c.id.clone(), c.clone());
        }
    }
    let cams: Vec<ManifestCamera> = cameras
        .iter()
        .filter_map(|(c, _)| by_id.remove(c))
        .collect();
    let complete = merged.iter().filter(|f| f.complete()).count();
    let incomplete: Vec<MergedFrameset> =
        merged.iter().filter(|f| !f.complete()).cloned().collect();
    let first = readers[0].manifest();
    let mut dropped: BTreeMap<String, u64> = BTreeMap::new();
    for r in &readers {
        for (k, v) in &r.manifest().counts.frames_dropped {
            *dropped.entry(k.clone()).or_default() += v;
        }
    }
    let all_stopped = readers
        .iter()
        .all(|r| r.manifest().state == SessionState::Stopped);
    let m = Manifest {
        format: MANIFEST_FORMAT.into(),
        session_id: manifest.session_id.clone(),
        kind: first.kind,
        rig_id: studio.rig.id.clone(),
        rig_file: RIG_FILE.into(),
        calibration_id: first.calibration_id.clone(),
        encoding: first.encoding.clone(),
        started_realtime_ns: readers
            .iter()
            .map(|r| r.manifest().started_realtime_ns)
            .min()
            .unwrap_or(0),
        stopped_realtime_ns: readers
            .iter()
            .filter_map(|r| r.manifest().stopped_realtime_ns)
            .max(),
        state: if all_stopped {
            SessionState::Stopped
        } else {
            SessionState::Recovered
        },
        stop_reason: (!all_stopped).then(|| {
            "gathered from host parts that did not all stop on request (see studio.json)".into()
        }),
        cameras: cams,
        counts: SessionCounts {
            frames_written: frames,
            framesets_written: framesets_with_frames,
            framesets_complete: complete as u64,
            framesets_incomplete: framesets_with_frames.saturating_sub(complete as u64),
            bytes_written: bytes,
            frames_dropped: dropped,
        },
        // `parallax studio gather …` (its CLI declares it: `studio` runs stages inside).
        command: parallax_core::command::current(),
    };
    m.store(out).map_err(|source| StudioError::Record {
        host: "gathered".into(),
        source,
    })?;
    for (p, dir) in manifest.parts.iter().zip(&dirs) {
        let d = out.join("hosts").join(format!("{}.{}", p.host, p.part));
        std::fs::create_dir_all(&d).map_err(|e| StudioError::io(&d, e))?;
        for name in [MANIFEST_FILE, EVENTS_FILE, TRIGGERS_FILE, CLOCK_FILE] {
            let from = dir.join(name);
            if from.exists() {
                std::fs::copy(&from, d.join(name)).map_err(|e| StudioError::io(&from, e))?;
            }
        }
    }
    let studio_out = StudioFileOut {
        manifest,
        framesets: merged.len(),
        framesets_complete: complete,
        incomplete: &incomplete,
    };
    let text = serde_json::to_vec_pretty(&studio_out)
        .map_err(|e| StudioError::format(out.join(STUDIO_FILE).display(), e.to_string()))?;
    write(STUDIO_FILE, &text)?;
    Ok(GatherReport {
        out: out.to_path_buf(),
        framesets: merged.len(),
        framesets_complete: complete,
        frames,
        bytes,
        linked,
        incomplete,
    })
}
