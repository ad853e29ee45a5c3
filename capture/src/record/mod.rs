//! Crash-safe session recording and its check/repair.
//!
//! Layout of `sessions/<id>/`:
//! * `manifest.json` — [`Manifest`], replaced atomically (temp, fsync, rename, fsync dir);
//! * `rig.toml` — the rig file as loaded;
//! * `cams/<camera>/<frameset>.png|jpg|raw|pxc` — one file per frame; the number is the frameset
//!   index (unique in the session, shared by the frames of one frameset; the device sequence,
//!   which restarts after a replug, is in `frames.csv`). MJPEG is stored as received (`.jpg`),
//!   GREY8/RGB8/DEPTH16 as PNG, raw or a `.pxc` container ([`codec`]: Rice or LZ4), everything
//!   else raw (bytes as received, little-endian);
//! * `frames.csv` — one row per stored frame, appended after the frame's file is complete;
//! * `events.jsonl` — drops, unplug/replug, corrupt frames, errors, disk full.
//!
//! Crash model: after `kill -9` every row of `frames.csv` except a torn last line points at a
//! complete file (files are written before their row; rows leave the process with one `write`
//! per frameset). After a power cut, rows written since the last sync (at most
//! [`writer::SYNC_INTERVAL_NS`]) may point at missing or short files; `session check` finds and
//! drops those.
//!
//! Frame files of a frameset are encoded and written by a few threads at once
//! ([`store`]); with [`SessionOptions::direct_io`] their block-aligned bulk bypasses the page
//! cache. The crash model above holds for both: durability still comes from the periodic sync.
//!
//! Corrupt-frame policy: frames the device or backend flagged (ERROR / CORRUPT / INCOMPLETE)
//! are stored as received with their flags in `frames.csv`, logged in `events.jsonl`, and make
//! their frameset incomplete: nothing is repaired, replaced or hidden.

pub mod atomic;
pub mod check;
pub mod codec;
pub mod encode;
pub mod events;
pub mod lz4;
pub mod manifest;
pub mod reader;
pub mod rows;
pub mod store;
pub mod writer;

use std::path::Path;

use thiserror::Error;

pub use check::{check_session, CheckReport};
pub use events::{Event, EventRecord};
pub use manifest::{Manifest, ManifestCamera, SessionCounts, SessionKind, SessionState};
pub use reader::SessionReader;
pub use rows::FrameRow;
pub use writer::{ImageEncoding, SessionLayout, SessionOptions, SessionWriter};

/// Recording failures.
#[derive(Debug, Error)]
pub enum RecordError {
    /// The file system is full; the session was closed cleanly.
    #[error("{path}: disk full")]
    DiskFull { path: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A session id that is not a plain name (it would name a path).
    #[error("session id `{id}`: use letters, digits, - _ .")]
    InvalidId { id: String },
    /// A session of that id is already in the storage root.
    #[error("session `{id}` already exists in {root}")]
    SessionExists { id: String, root: String },
    /// A session directory to create in place holds files already.
    #[error("{path}: exists and is not empty")]
    DirNotEmpty { path: String },
    /// Free space is below the rig's `[storage] min_free_mb`: the session is not started.
    #[error("{root}: {free_mb} MB free, below the rig's [storage] min_free_mb = {min_free_mb}: refusing to start")]
    BelowReserve {
        root: String,
        free_mb: u64,
        min_free_mb: u64,
    },
    /// A file of the session does not parse.
    #[error("{path}: {what}")]
    Format { path: String, what: String },
    /// The request cannot be honoured (bad camera id, writer closed…).
    #[error("{0}")]
    Invalid(String),
}

impl RecordError {
    /// Wraps an I/O error on `path`, recognising a full disk.
    pub fn io(path: &Path, source: std::io::Error) -> RecordError {
        if atomic::is_disk_full(&source) {
            RecordError::DiskFull {
                path: path.display().to_string(),
            }
        } else {
            RecordError::Io {
                path: path.display().to_string(),
                source,
            }
        }
    }
}
