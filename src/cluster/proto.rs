//! Subjects and messages (JSON) between the studio and its hosts.

use parallax_capture::record::SessionKind;
use parallax_studio::clock::{ClockEstimate, ClockStep};
use parallax_studio::manifest::{HostPart, TriggerSchedule};
use parallax_studio::ptp::{PtpSide, PtpStatus};
use serde::{Deserialize, Serialize};

pub fn clock_subject(studio: &str) -> String {
    format!("px.{studio}.clock")
}
pub fn ctl_subject(studio: &str, host: &str) -> String {
    format!("px.{studio}.host.{host}.ctl")
}
pub fn status_subject(studio: &str, host: &str) -> String {
    format!("px.{studio}.status.{host}")
}
pub fn status_wildcard(studio: &str) -> String {
    format!("px.{studio}.status.*")
}
/// The studio trigger box's pulses, published by `parallax studio box` (see
/// [`super::trigger_box`]).
pub fn pulse_subject(studio: &str) -> String {
    format!("px.{studio}.pulse")
}
pub fn kv_bucket(studio: &str) -> String {
    format!("px-{studio}")
}
pub const KV_ACTIVE: &str = "active";
pub fn kv_part(session: &str, host: &str, part: u32) -> String {
    format!("part.{session}.{host}.{part}")
}
pub fn kv_part_prefix(session: &str) -> String {
    format!("part.{session}.")
}

/// One pulse of the studio's trigger box.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoxPulse {
    /// The box's sequence number (from 0 at its `ARM`).
    pub seq: u64,
    /// The pulse edge on the studio clock, ns.
    pub studio_ns: i64,
}

/// What a host following the studio's trigger box saw of its pulses, in its heartbeat.
/// Counts are over the part being recorded (or, between sessions, since the last one).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoxPulses {
    /// The last pulse the host heard of (published by the box's host).
    pub last_heard: Option<u64>,
    /// The last pulse of which every camera of the host delivered its frame.
    pub last_seen: Option<u64>,
    /// Pulses with a complete frameset on this host.
    pub seen: u64,
    /// Pulses this host missed: not heard (a gap in the box's sequence), no frame of any
    /// camera within the grouping timeout, or frames of only some cameras.
    pub missed: u64,
    /// The latest missed pulses, oldest first (at most [`RECENT_MISSES`]).
    pub missed_recent: Vec<u64>,
}

/// How late a host's firing thread fired its studio triggers, in its heartbeat: lateness is
/// the host clock when the trigger was handed to the pipeline less its target (studio time +
/// the offset estimate), as the host recorded it in its trigger log. Never negative: the
/// thread waits for the target. Counts are over the part being recorded.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FireTiming {
    /// The firing thread's scheduling: `realtime` (SCHED_FIFO, the process may raise its
    /// priority: CAP_SYS_NICE or root) or `normal` (a loaded machine can delay its wake-ups by
    /// milliseconds; those triggers fire late, are logged with their real time and flagged
    /// by the merge when the hosts' spread exceeds the rig's sync tolerance).
    pub priority: String,
    /// Triggers fired in this part.
    pub fired: u64,
    /// Median and worst lateness of the latest [`RECENT_LATENESS`] triggers, ns.
    pub late_p50_ns: i64,
    pub late_max_ns: i64,
    /// Triggers of this part fired later than the rig's sync tolerance.
    pub late_beyond_tolerance: u64,
}

/// Triggers a heartbeat's [`FireTiming`] quantiles are over.
pub const RECENT_LATENESS: usize = 256;

/// Missed pulse numbers a heartbeat lists.
pub const RECENT_MISSES: usize = 32;

/// The studio clock's answer to a host's round trip.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ClockReply {
    /// The studio clock when it answered, ns.
    pub studio_ns: i64,
    /// The studio side of a PTP comparison, where the studio's ptp4l answers.
    #[serde(default)]
    pub ptp: Option<PtpSide>,
}

impl ClockReply {
    /// Parses a reply (a bare number from a studio that predates PTP).
    pub fn parse(payload: &[u8]) -> Option<ClockReply> {
        serde_json::from_slice(payload).ok().or_else(|| {
            serde_json::from_slice::<i64>(payload)
                .ok()
                .map(|studio_ns| ClockReply {
                    studio_ns,
                    ptp: None,
                })
        })
    }
}

/// What the studio asks one host.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case")]
pub enum Command {
    /// Start recording part of `session_id`; fire the schedule if there is one.
    Start {
        session_id: String,
        kind: SessionKind,
        schedule: Option<TriggerSchedule>,
    },
    /// More software triggers for the running session ("fire at t").
    Fire {
        session_id: String,
        schedule: TriggerSchedule,
    },
    Stop {
        session_id: String,
    },
    /// Answer at once (control latency).
    Ping,
}

/// A host's answer.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Reply {
    pub host: String,
    pub ok: bool,
    pub error: Option<String>,
    /// The host's clock when it answered, ns.
    pub host_ns: i64,
    pub part: Option<HostPart>,
}

/// The running session, in the key-value store: what a restarted host rejoins.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Active {
    pub session_id: String,
    pub kind: SessionKind,
    pub schedules: Vec<TriggerSchedule>,
}

/// A host's heartbeat.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HostStatus {
    pub host: String,
    pub host_ns: i64,
    pub clock: Option<ClockEstimate>,
    pub steps: Vec<ClockStep>,
    pub cameras: usize,
    pub cameras_connected: usize,
    pub session_id: Option<String>,
    pub part: Option<u32>,
    pub framesets_written: u64,
    pub triggers_fired: u64,
    pub last_studio_seq: Option<u64>,
    /// Scheduled triggers not fired yet.
    pub triggers_pending: u64,
    /// The host's ptp4l state, where it answers `pmc`.
    #[serde(default)]
    pub ptp: Option<PtpStatus>,
    /// What the clock offset comes from: `ptp` (both sides follow one grandmaster) or
    /// `round_trip` (engine round trips).
    #[serde(default)]
    pub clock_source: String,
    /// Hosts following the studio's trigger box: the pulses they saw and missed.
    #[serde(default)]
    pub box_pulses: Option<BoxPulses>,
    /// Hosts firing studio triggers: how late they fired.
    #[serde(default)]
    pub fire_timing: Option<FireTiming>,
}
