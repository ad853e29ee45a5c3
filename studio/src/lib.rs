//! Several capture hosts as one studio, without the messaging engine: the studio file (which
//! cameras live on which host), clock-offset estimation from round trips, PTP offsets read
//! from linuxptp, per-part clock logs, the cross-host frameset merge (by studio trigger,
//! trigger-box pulse or studio time), the studio manifest (every host's part of a session)
//! and `gather` (the parts copied into one session folder that calibration, reconstruction
//! and export read like a single-host recording).
//!
//! The engine glue (NATS/JetStream) lives in the root crate behind its `cluster` feature; every
//! decision it takes is a function here, so it is tested without a server.

pub mod clock;
pub mod clocklog;
pub mod file;
pub mod gather;
pub mod manifest;
pub mod merge;
pub mod ptp;

use thiserror::Error;

pub use clock::{ClockEstimate, OffsetEstimator, RoundTrip};
pub use file::{HostSpec, StudioFile, StudioSync};
pub use gather::{gather, gather_into, GatherReport};
pub use manifest::{HostPart, Outage, StudioManifest, TriggerRecord};
pub use manifest::{PartState, TriggerSchedule};
pub use merge::{
    merge_parts, slots_without_triggers, MergedFrameset, MissingFrame, PartKey, PartRows,
};

/// Studio failures.
#[derive(Debug, Error)]
pub enum StudioError {
    /// A studio file, manifest or trigger log does not parse or violates a rule.
    #[error("{path}: {what}")]
    Format { path: String, what: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A host's recorded part cannot be read.
    #[error("host `{host}`: {source}")]
    Record {
        host: String,
        #[source]
        source: parallax_capture::record::RecordError,
    },
    #[error("rig: {0}")]
    Rig(#[from] parallax_core::rig::RigError),
    /// The request cannot be honoured (unknown host, output exists…).
    #[error("{0}")]
    Invalid(String),
}

impl StudioError {
    pub(crate) fn format(path: impl std::fmt::Display, what: impl Into<String>) -> StudioError {
        StudioError::Format {
            path: path.to_string(),
            what: what.into(),
        }
    }

    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> StudioError {
        StudioError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

/// Host ids and session ids: `[A-Za-z0-9_-]`, 1..=64 characters (they become NATS subject
/// tokens, key-value keys and folder names, so no dots, spaces or slashes).
pub fn valid_id(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

/// The `q`-quantile (0..=1, nearest rank) of `xs`; `None` when empty. Sorts `xs`.
pub fn quantile(xs: &mut [i64], q: f64) -> Option<i64> {
    if xs.is_empty() {
        return None;
    }
    xs.sort_unstable();
    let i = ((xs.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    Some(xs[i])
}

#[cfg(test)]
mod tests {
    #[test]
    fn quantile_nearest_rank() {
        let mut v = vec![5, 1, 4, 2, 3];
        assert_eq!(super::quantile(&mut v, 0.5), Some(3));
        assert_eq!(super::quantile(&mut v, 1.0), Some(5));
        assert_eq!(super::quantile(&mut v, 0.0), Some(1));
        assert_eq!(super::quantile(&mut [], 0.5), None);
    }
}
