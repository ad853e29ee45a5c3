//! `events.jsonl`: one JSON object per line, appended as things happen (drops, unplug, replug,
//! corrupt frames, errors, disk full). Each line is written with one `write` call, so a crash
//! leaves at most one torn last line, which `session check` cuts off.

use serde::{Deserialize, Serialize};

/// One logged event. `host_mono_ns` is when the recorder logged it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    pub host_mono_ns: i64,
    pub realtime_ns: i64,
    #[serde(flatten)]
    pub event: Event,
}

/// What happened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    Started,
    Stopped {
        reason: String,
    },
    /// Frames a camera's sequence skipped (dropped by device, driver or bus).
    SequenceGap {
        camera: String,
        after_seq: u64,
        next_seq: u64,
        missing: u64,
    },
    /// Frames dropped inside Parallax (a full queue, a late frame), with the reason.
    Dropped {
        camera: Option<String>,
        reason: String,
        count: u64,
    },
    /// A frameset closed with missing or bad frames.
    IncompleteFrameset {
        frameset: u64,
        trigger_seq: Option<u64>,
        missing: Vec<String>,
        bad: Vec<String>,
    },
    /// A frame was flagged corrupt or erroneous; stored as received (see the recording policy).
    CorruptFrame {
        camera: String,
        seq: u64,
        flags: u32,
    },
    /// The camera disappeared.
    Unplugged {
        camera: String,
    },
    /// The camera was found again by its stable identity and streams again.
    Replugged {
        camera: String,
        serial: Option<String>,
        path: String,
        gap_ns: i64,
    },
    /// The camera's clock tracker restarted.
    ClockReset {
        camera: String,
    },
    /// An error that did not stop the recording.
    Error {
        camera: Option<String>,
        message: String,
    },
    /// The disk filled; the recording stopped.
    DiskFull {
        free_bytes: Option<u64>,
    },
    /// `session check --repair` changed the session.
    Repaired {
        what: String,
    },
    /// Live calibration guidance after a newly accepted board pose.
    CalibrationGuidance {
        poses: usize,
        done: bool,
        /// Worst projection σ over every camera's useful region (px).
        worst_sigma_px: Option<f64>,
        /// The next pose to show, in words.
        next: Option<String>,
    },
    /// A camera moved beyond its drift tolerance since calibration.
    CameraDrift {
        camera: String,
        frameset: u64,
        /// Estimated rotation, rig frame (Rodrigues, degrees).
        rotation_deg: [f64; 3],
        angle_deg: f64,
        tolerance_deg: f64,
    },
}
