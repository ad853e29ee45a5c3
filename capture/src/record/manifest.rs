//! `manifest.json`: what a session is and how it ended. Rewritten atomically while recording
//! (counts every few seconds, state on stop); `session check` rebuilds it from `frames.csv` after
//! a crash.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::atomic::write_atomic;
use super::RecordError;

/// `format` of manifests this code writes.
pub const MANIFEST_FORMAT: &str = "parallax-session/1";
/// File names inside a session directory.
pub const MANIFEST_FILE: &str = "manifest.json";
pub const RIG_FILE: &str = "rig.toml";
pub const FRAMES_FILE: &str = "frames.csv";
pub const EVENTS_FILE: &str = "events.jsonl";
pub const CAMS_DIR: &str = "cams";

/// What the session is for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionKind {
    /// A scene recording.
    #[default]
    Scene,
    /// A calibration-target recording (the daemon reports coverage while it runs).
    Calibration,
}

/// Lifecycle of a session on disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionState {
    /// Being written (or the writer died: `session check` tells).
    Recording,
    /// Stopped on request; everything flushed.
    Stopped,
    /// Stopped because the disk filled; everything listed in `frames.csv` is intact.
    DiskFull,
    /// Stopped by an I/O error other than a full disk.
    Failed,
    /// The writer died; `session check --repair` rebuilt the manifest from `frames.csv`.
    Recovered,
}

/// One camera of the session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestCamera {
    pub id: String,
    pub serial: Option<String>,
    pub width: u32,
    pub height: u32,
    /// Rig-file spelling (`"GREY8"`, `"MJPEG"`, …).
    pub pixel_format: String,
}

/// Counters, as of the last manifest write.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SessionCounts {
    pub frames_written: u64,
    pub framesets_written: u64,
    pub framesets_complete: u64,
    pub framesets_incomplete: u64,
    pub bytes_written: u64,
    /// Frames that never reached the disk, by reason (`queue_full`, `sequence_gap`, …).
    pub frames_dropped: BTreeMap<String, u64>,
}

/// The manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub session_id: String,
    pub kind: SessionKind,
    pub rig_id: String,
    /// Copy of the rig file, relative to the session directory.
    pub rig_file: String,
    /// Calibration the session was recorded with, if any.
    pub calibration_id: Option<String>,
    /// Image encoding of uncompressed frames (`png`, `raw`, `rice` or `lz4`).
    pub encoding: String,
    pub started_realtime_ns: i64,
    pub stopped_realtime_ns: Option<i64>,
    pub state: SessionState,
    /// Why it stopped, in words, when it did not stop on request.
    pub stop_reason: Option<String>,
    pub cameras: Vec<ManifestCamera>,
    pub counts: SessionCounts,
    /// The command line that started the session ([`super::SessionOptions::command`]);
    /// absent when not known (older manifests, a rebuilt one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
}

impl Manifest {
    /// Reads `dir/manifest.json`.
    pub fn load(dir: &Path) -> Result<Manifest, RecordError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| RecordError::io(&path, e))?;
        serde_json::from_str(&text).map_err(|e| RecordError::Format {
            path: path.display().to_string(),
            what: e.to_string(),
        })
    }

    /// Writes `dir/manifest.json` atomically.
    pub fn store(&self, dir: &Path) -> Result<(), RecordError> {
        let path = dir.join(MANIFEST_FILE);
        let text = serde_json::to_vec_pretty(self).map_err(|e| RecordError::Format {
            path: path.display().to_string(),
            what: e.to_string(),
        })?;
        write_atomic(&path, &text).map_err(|e| RecordError::io(&path, e))
    }
}
