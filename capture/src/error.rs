//! Typed failures of pipeline requests, each carrying how the caller should react
//! ([`Reaction`]); the daemon answers each reaction with one HTTP status.

use std::path::PathBuf;

use serde::Serialize;
use thiserror::Error;

use crate::record::RecordError;

/// What the caller of a failed request should do about it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reaction {
    /// The request itself is wrong (a session id that is not a plain name): fix it and send it
    /// again. HTTP 400.
    FixRequest,
    /// The request does not fit the pipeline's state (already recording, not recording, the
    /// session exists, a free-running rig has no trigger): change the state first. HTTP 409.
    Conflict,
    /// A device the request needs is gone or busy (the trigger stopped, its queue is full):
    /// retry once it is back. HTTP 503.
    RetryLater,
    /// Storage is full or below the rig's `[storage] min_free_mb`: free space (or choose another
    /// storage root) first. HTTP 507.
    FreeStorage,
    /// The host failed (an I/O error, a thread that could not start or panicked): look at the
    /// logs; retrying is unlikely to help. HTTP 500.
    Internal,
}

impl RecordError {
    /// How a caller reacts to this recording failure.
    pub fn reaction(&self) -> Reaction {
        match self {
            RecordError::InvalidId { .. } => Reaction::FixRequest,
            RecordError::SessionExists { .. }
            | RecordError::DirNotEmpty { .. }
            | RecordError::Invalid(_) => Reaction::Conflict,
            RecordError::DiskFull { .. } | RecordError::BelowReserve { .. } => {
                Reaction::FreeStorage
            }
            RecordError::Io { .. } | RecordError::Format { .. } => Reaction::Internal,
        }
    }
}

/// A pipeline request that failed.
#[derive(Debug, Error)]
pub enum PipelineError {
    /// `start_recording` while a session records.
    #[error("already recording session `{session_id}`")]
    AlreadyRecording { session_id: String },
    /// `stop_recording` with nothing recording.
    #[error("not recording")]
    NotRecording,
    /// `trigger` on a free-running rig.
    #[error("rig `{rig}` is free-running: there is no trigger")]
    NoTrigger { rig: String },
    /// `trigger` while the trigger thread has more requests queued than it takes.
    #[error("trigger queue full; try again")]
    TriggerBusy,
    /// `trigger` after the trigger thread ended (arming failed or the device went away; the
    /// error events say which).
    #[error("rig `{rig}`: the trigger is not running (see the error events)")]
    TriggerStopped { rig: String },
    /// A pipeline thread could not be started.
    #[error("starting thread `{name}`: {source}")]
    Thread {
        name: String,
        #[source]
        source: std::io::Error,
    },
    /// The writer thread panicked; the session in `dir` may need `session check --repair`.
    #[error("writer thread of {} panicked", dir.display())]
    WriterPanicked { dir: PathBuf },
    /// Creating the session failed.
    #[error(transparent)]
    Record(#[from] RecordError),
    /// Closing the session failed.
    #[error("closing session {}: {source}", dir.display())]
    Closing {
        dir: PathBuf,
        #[source]
        source: RecordError,
    },
}

impl PipelineError {
    /// How the caller reacts (the daemon's HTTP status).
    pub fn reaction(&self) -> Reaction {
        match self {
            PipelineError::AlreadyRecording { .. }
            | PipelineError::NotRecording
            | PipelineError::NoTrigger { .. } => Reaction::Conflict,
            PipelineError::TriggerBusy | PipelineError::TriggerStopped { .. } => {
                Reaction::RetryLater
            }
            PipelineError::Thread { .. } | PipelineError::WriterPanicked { .. } => {
                Reaction::Internal
            }
            PipelineError::Record(e) | PipelineError::Closing { source: e, .. } => e.reaction(),
        }
    }
}
