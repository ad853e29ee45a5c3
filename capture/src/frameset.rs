//! The frameset: frames from all cameras for one trigger or instant, as the grouper emits them
//! and the recorder writes them. Grouping itself (matching frames into framesets) stays with the
//! capture pipeline; this is the type both sides and every reader share.

use serde::Serialize;

/// The timing part of a frame, which is all grouping needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct FrameTiming {
    /// Device frame counter (gaps = drops; restarts after a reconnect).
    pub sequence: u64,
    /// Trigger that exposed the frame, when known.
    pub trigger_seq: Option<u64>,
    /// Device clock, ns.
    pub device_ns: i64,
    /// Host monotonic clock at dequeue, ns.
    pub host_mono_ns: i64,
    /// The device or a check flagged the pixels as damaged.
    pub bad: bool,
    /// First frame after a reconnect: the device clock and sequence restarted.
    pub restarted: bool,
}

/// Why a frameset was closed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CloseReason {
    /// Every camera delivered.
    Complete,
    /// Every missing camera delivered a later frame: the missing frames were dropped.
    Superseded,
    /// Older than the timeout.
    Timeout,
    /// Too many framesets open.
    Evicted,
    /// The stream ended (the grouper's `flush`).
    Flushed,
}

/// One camera's frame inside a frameset.
#[derive(Clone, Debug, PartialEq)]
pub struct Member<T> {
    /// Exposure time on the host monotonic clock, ns (mapped device time when the camera's
    /// clock tracker is ready, else the reference time the tracker would use).
    pub time_ns: i64,
    /// Whether `time_ns` came from the fitted device clock.
    pub from_device_clock: bool,
    /// The frame's timing as delivered.
    pub timing: FrameTiming,
    /// The frame itself (or whatever the caller grouped).
    pub item: T,
}

/// Frames from all cameras for one trigger or instant.
#[derive(Clone, Debug, PartialEq)]
pub struct Frameset<T> {
    /// Position in emission order, from 0.
    pub index: u64,
    /// The trigger, in trigger mode.
    pub trigger_seq: Option<u64>,
    /// Reference time of the set on the host monotonic clock, ns: the trigger's host time when
    /// known, else the first member's time.
    pub ref_ns: i64,
    /// One slot per camera; `None` = missing.
    pub members: Vec<Option<Member<T>>>,
    /// Spread (max - min) of the members' `time_ns`, ns; 0 with fewer than two members.
    pub skew_ns: i64,
    /// Why it closed.
    pub closed_by: CloseReason,
}

impl<T> Frameset<T> {
    /// Every camera delivered a frame whose pixels are not flagged bad.
    pub fn is_complete(&self) -> bool {
        self.members
            .iter()
            .all(|m| m.as_ref().is_some_and(|m| !m.timing.bad))
    }

    /// Indices of cameras with no frame in this set.
    pub fn missing(&self) -> Vec<usize> {
        (0..self.members.len())
            .filter(|&c| self.members[c].is_none())
            .collect()
    }

    /// Number of frames present.
    pub fn present(&self) -> usize {
        self.members.iter().filter(|m| m.is_some()).count()
    }
}
