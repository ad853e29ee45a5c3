//! Grouping frames from N cameras into framesets: one frameset per trigger (when frames carry
//! the trigger sequence: trigger box, GenICam action command, software trigger) or, for
//! free-running cameras, one per instant, matching timestamps within a tolerance.
//!
//! Rules, in the order they matter:
//! * A camera contributes at most one frame to a frameset; two framesets are never merged, and a
//!   frame that arrives after its frameset was closed is counted as late and dropped, not added
//!   to another set.
//! * A frameset closes as soon as every camera has delivered (complete), as soon as every
//!   missing camera has moved past it (its frame was dropped: incomplete), when it is older than
//!   the timeout (camera gone: incomplete), or when too many are open (bounded memory: evicted).
//!   Incomplete framesets are emitted and flagged, never discarded.
//! * Every frame's exposure time is mapped onto the host monotonic clock with a per-camera
//!   [`ClockTracker`] (fitted against the trigger's host time when triggers are known, else
//!   against the dequeue time); a frameset's skew is the spread of those times.
//! * In trigger mode, a frame that arrives without a trigger sequence (hardware cameras: V4L2,
//!   GenICam software or line triggers, a trigger box pulsing trigger inputs) is assigned to a
//!   noted trigger by timing, see [`Grouper::push`]: its device-clock distance from the
//!   camera's previous frame picks the trigger at the same distance from that frame's trigger.

use std::collections::{BTreeMap, HashSet, VecDeque};

use serde::Serialize;

pub use crate::frameset::{CloseReason, FrameTiming, Frameset, Member};

use crate::clock::{ClockEstimate, ClockTracker};
use crate::skew::SkewHistogram;

/// Framesets older than this (host time since the first frame arrived) close even if frames are
/// missing: a camera that has not delivered in 2 s is gone, not late.
pub const DEFAULT_TIMEOUT_NS: i64 = 2_000_000_000;

/// Open framesets kept at most; beyond it the oldest is closed as evicted. 64 framesets of 16
/// cameras at 30 fps is 2 s of buffering, matching the timeout.
pub const DEFAULT_MAX_PENDING: usize = 64;

/// Closed framesets remembered to recognise late frames. Must exceed `DEFAULT_MAX_PENDING`.
const CLOSED_MEMORY: usize = 1024;

/// A frame may seem to arrive up to this long before its trigger's noted host time: a trigger
/// box's pulse time is mapped from the MCU clock (offset error ~0.1 ms on USB CDC), and a
/// software trigger is stamped just before its command is sent. 2 ms covers both with margin
/// while staying far below any trigger period (≥ 5 ms at 200 Hz).
pub const TRIGGER_ARRIVAL_SLACK_NS: i64 = 2_000_000;

/// How frames are matched.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum GroupingMode {
    /// By `trigger_seq`.
    Trigger,
    /// By exposure time on the host clock: frames within `tolerance_ns` of a frameset's first
    /// frame join it. Correct assignment needs peak-to-peak timestamp jitter (after clock
    /// mapping) below the tolerance, and the tolerance at most half the frame period.
    Timestamp { tolerance_ns: i64 },
}

/// Grouper settings.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GrouperConfig {
    /// Number of cameras; frames are pushed with a camera index below this.
    pub cameras: usize,
    /// Matching rule.
    pub mode: GroupingMode,
    /// See [`DEFAULT_TIMEOUT_NS`].
    pub timeout_ns: i64,
    /// See [`DEFAULT_MAX_PENDING`].
    pub max_pending: usize,
}

impl GrouperConfig {
    /// Trigger-sequence grouping with default limits.
    pub fn trigger(cameras: usize) -> Self {
        GrouperConfig {
            cameras,
            mode: GroupingMode::Trigger,
            timeout_ns: DEFAULT_TIMEOUT_NS,
            max_pending: DEFAULT_MAX_PENDING,
        }
    }

    /// Timestamp grouping with tolerance half the frame period.
    pub fn timestamp(cameras: usize, fps: f64) -> Self {
        GrouperConfig {
            cameras,
            mode: GroupingMode::Timestamp {
                tolerance_ns: (0.5e9 / fps).round() as i64,
            },
            timeout_ns: DEFAULT_TIMEOUT_NS,
            max_pending: DEFAULT_MAX_PENDING,
        }
    }
}

/// Things the grouper noticed that a recording should log.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GroupEvent {
    /// The camera's sequence jumped: `missing` frames never arrived.
    SequenceGap {
        camera: usize,
        after_seq: u64,
        next_seq: u64,
        missing: u64,
    },
    /// A frame for a frameset already closed; dropped.
    Late {
        camera: usize,
        sequence: u64,
        trigger_seq: Option<u64>,
    },
    /// A second frame from the same camera for the same trigger; dropped.
    Duplicate {
        camera: usize,
        sequence: u64,
        trigger_seq: u64,
    },
    /// A frame without a trigger sequence in trigger mode; dropped.
    Untriggered { camera: usize, sequence: u64 },
    /// The camera's clock tracker restarted (reconnect or clock step).
    ClockReset { camera: usize },
}

/// Counters over the grouper's life.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct GrouperStats {
    /// Frames pushed.
    pub frames_in: u64,
    /// Frames emitted inside framesets.
    pub frames_grouped: u64,
    /// Framesets emitted, complete (all cameras, none bad).
    pub framesets_complete: u64,
    /// Framesets emitted with a missing or bad frame.
    pub framesets_incomplete: u64,
    /// Frames missing from the sequence, per camera.
    pub sequence_gaps: Vec<u64>,
    /// Frames dropped because their set had closed.
    pub late: u64,
    /// Frames dropped as duplicates.
    pub duplicates: u64,
    /// Frames dropped for lacking a trigger sequence in trigger mode (none given and none of
    /// the noted triggers could have exposed them).
    pub untriggered: u64,
    /// Frames without a trigger sequence assigned to a noted trigger by timing.
    pub trigger_inferred: u64,
    /// Framesets closed by eviction.
    pub evicted: u64,
    /// Skew of framesets with two or more frames.
    pub skew: SkewHistogram,
}

struct Pending<T> {
    key: i64,
    trigger_seq: Option<u64>,
    first_host_ns: i64,
    members: Vec<Option<Member<T>>>,
}

/// The grouper. Push frames as they arrive (any camera order; each camera in its own order),
/// drain closed framesets with [`Grouper::drain_ready`].
pub struct Grouper<T> {
    config: GrouperConfig,
    clocks: Vec<ClockTracker>,
    last_seq: Vec<Option<u64>>,
    /// Trigger mode: highest trigger seq seen per camera. Timestamp mode: latest member time.
    cam_high: Vec<Option<i64>>,
    /// Host times of noted triggers, by seq (pruned with the pending sets).
    trigger_host_ns: BTreeMap<u64, i64>,
    /// Per camera, the trigger last assigned by timing and that frame's device time (`None`
    /// before the first frame and after a restart).
    inferred_last: Vec<Option<(u64, i64)>>,
    /// Per camera, the highest trigger assigned by timing: later frames answer later triggers.
    inferred_floor: Vec<Option<u64>>,
    uses_trigger_times: bool,
    /// Open sets keyed by trigger seq (trigger mode) or by anchor time (timestamp mode).
    pending: BTreeMap<i64, Pending<T>>,
    closed_keys: HashSet<i64>,
    /// Recently closed sets: key and which cameras they held.
    closed_order: VecDeque<(i64, Vec<bool>)>,
    now_host_ns: i64,
    next_index: u64,
    ready: VecDeque<Frameset<T>>,
    events: Vec<GroupEvent>,
    stats: GrouperStats,
}

impl<T> Grouper<T> {
    /// A grouper for `config.cameras` cameras.
    pub fn new(config: GrouperConfig) -> Self {
        let n = config.cameras;
        Grouper {
            clocks: vec![ClockTracker::new(); n],
            last_seq: vec![None; n],
            cam_high: vec![None; n],
            trigger_host_ns: BTreeMap::new(),
            inferred_last: vec![None; n],
            inferred_floor: vec![None; n],
            uses_trigger_times: false,
            pending: BTreeMap::new(),
            closed_keys: HashSet::new(),
            closed_order: VecDeque::new(),
            now_host_ns: i64::MIN,
            next_index: 0,
            ready: VecDeque::new(),
            events: Vec::new(),
            stats: GrouperStats {
                sequence_gaps: vec![0; n],
                ..Default::default()
            },
            config,
        }
    }

    /// The settings.
    pub fn config(&self) -> &GrouperConfig {
        &self.config
    }

    /// Tells the grouper when trigger `seq` fired (host monotonic ns). From then on clocks are
    /// fitted against trigger times, which carry far less jitter than dequeue times.
    pub fn note_trigger(&mut self, seq: u64, host_mono_ns: i64) {
        self.uses_trigger_times = true;
        self.trigger_host_ns.insert(seq, host_mono_ns);
        self.now_host_ns = self.now_host_ns.max(host_mono_ns);
        // Bounded: keep the triggers of open sets plus a margin for frames still in flight.
        while self.trigger_host_ns.len() > 4 * self.config.max_pending.max(1) {
            self.trigger_host_ns.pop_first();
        }
    }

    /// One camera's clock estimate.
    pub fn clock(&self, camera: usize) -> Option<ClockEstimate> {
        self.clocks.get(camera).and_then(|c| c.estimate())
    }

    /// Counters so far.
    pub fn stats(&self) -> &GrouperStats {
        &self.stats
    }

    /// Number of open framesets.
    pub fn pending_len(&self) -> usize {
        self.pending.len()
    }

    /// Closed framesets, oldest first.
    pub fn drain_ready(&mut self) -> impl Iterator<Item = Frameset<T>> + '_ {
        self.ready.drain(..)
    }

    /// Events since the last call.
    pub fn take_events(&mut self) -> Vec<GroupEvent> {
        std::mem::take(&mut self.events)
    }

    /// Adds one frame from camera `camera` (< `config.cameras`; others are ignored).
    ///
    /// In trigger mode a frame without `trigger_seq` is assigned to a trigger noted with
    /// [`Self::note_trigger`] (the frameset member's `timing.trigger_seq` then holds it, and
    /// `stats().trigger_inferred` counts it). Only triggers later than the camera's previous
    /// frame's and noted no later than the frame's arrival (+ [`TRIGGER_ARRIVAL_SLACK_NS`])
    /// qualify. After a previous frame, the one whose host time is closest to that frame's
    /// trigger time plus the device-clock time between the two frames wins, so a trigger the
    /// camera missed is skipped, not shifted onto every later frame. The first frame after a
    /// (re)start takes the latest qualifying trigger: this assumes trigger-to-delivery latency
    /// below one trigger period for that frame only. A frame no trigger qualifies for is
    /// dropped as untriggered.
    pub fn push(&mut self, camera: usize, mut timing: FrameTiming, item: T) {
        if camera >= self.config.cameras {
            return;
        }
        self.stats.frames_in += 1;
        self.now_host_ns = self.now_host_ns.max(timing.host_mono_ns);
        self.track_sequence(camera, &timing);
        if timing.restarted {
            self.inferred_last[camera] = None;
        }
        if self.config.mode == GroupingMode::Trigger && timing.trigger_seq.is_none() {
            if let Some(seq) = self.infer_trigger(camera, &timing) {
                timing.trigger_seq = Some(seq);
                self.stats.trigger_inferred += 1;
            }
        }

        // Reference time for the clock fit and the fallback member time.
        let trigger_ref = timing
            .trigger_seq
            .and_then(|s| self.trigger_host_ns.get(&s).copied());
        let ref_ns = if self.uses_trigger_times {
            trigger_ref
        } else {
            Some(timing.host_mono_ns)
        };
        let clock = &mut self.clocks[camera];
        let mapped = if clock.is_ready() {
            clock.to_ref(timing.device_ns)
        } else {
            None
        };
        if let Some(r) = ref_ns {
            if clock.add_sample(timing.device_ns, r) == crate::clock::SampleOutcome::Reset {
                self.events.push(GroupEvent::ClockReset { camera });
            }
        }
        let member = Member {
            time_ns: mapped.or(ref_ns).unwrap_or(timing.host_mono_ns),
            from_device_clock: mapped.is_some(),
            timing,
            item,
        };
        match self.config.mode {
            GroupingMode::Trigger => self.push_trigger(camera, member),
            GroupingMode::Timestamp { tolerance_ns } => {
                self.push_timestamp(camera, member, tolerance_ns)
            }
        }
        self.enforce_limits();
    }

    /// Closes framesets older than the timeout at host time `now_host_ns` (call periodically
    /// so a vanished camera does not hold sets open).
    pub fn advance(&mut self, now_host_ns: i64) {
        self.now_host_ns = self.now_host_ns.max(now_host_ns);
        let deadline = self.now_host_ns - self.config.timeout_ns;
        let expired: Vec<i64> = self
            .pending
            .iter()
            .filter(|(_, p)| p.first_host_ns < deadline)
            .map(|(k, _)| *k)
            .collect();
        for k in expired {
            self.close(k, CloseReason::Timeout);
        }
    }

    /// Closes every open frameset keyed at or below `key` (in trigger mode the key is the
    /// trigger sequence): a recording's end, when its last triggers' sets must close with
    /// what arrived rather than wait for a later trigger to supersede them.
    pub fn flush_through(&mut self, key: i64) {
        let keys: Vec<i64> = self.pending.range(..=key).map(|(k, _)| *k).collect();
        for k in keys {
            self.close(k, CloseReason::Flushed);
        }
    }

    /// Closes every open frameset (end of stream).
    pub fn flush(&mut self) {
        let keys: Vec<i64> = self.pending.keys().copied().collect();
        for k in keys {
            self.close(k, CloseReason::Flushed);
        }
    }

    fn infer_trigger(&mut self, camera: usize, timing: &FrameTiming) -> Option<u64> {
        let lo = self.inferred_floor[camera].map_or(0, |s| s + 1);
        let latest_ok = timing.host_mono_ns + TRIGGER_ARRIVAL_SLACK_NS;
        let mut qualifying = self
            .trigger_host_ns
            .range(lo..)
            .filter(|(_, &t)| t <= latest_ok)
            .map(|(&s, &t)| (s, t));
        let predicted = self.inferred_last[camera].and_then(|(prev_seq, prev_device_ns)| {
            let prev_trigger_ns = self.trigger_host_ns.get(&prev_seq)?;
            Some(prev_trigger_ns + (timing.device_ns - prev_device_ns))
        });
        let chosen = match predicted {
            Some(p) => qualifying.min_by_key(|&(_, t)| (t - p).abs()),
            None => qualifying.next_back(),
        };
        let (seq, _) = chosen?;
        self.inferred_last[camera] = Some((seq, timing.device_ns));
        self.inferred_floor[camera] = Some(seq);
        Some(seq)
    }

    fn track_sequence(&mut self, camera: usize, timing: &FrameTiming) {
        if timing.restarted {
            self.last_seq[camera] = None;
            if self.clocks[camera].estimate().is_some() {
                self.clocks[camera].reset();
                self.events.push(GroupEvent::ClockReset { camera });
            }
            if !matches!(self.config.mode, GroupingMode::Trigger) {
                self.cam_high[camera] = None;
            }
        }
        if let Some(prev) = self.last_seq[camera] {
            if timing.sequence > prev + 1 {
                let missing = timing.sequence - prev - 1;
                self.stats.sequence_gaps[camera] += missing;
                self.events.push(GroupEvent::SequenceGap {
                    camera,
                    after_seq: prev,
                    next_seq: timing.sequence,
                    missing,
                });
            }
        }
        self.last_seq[camera] = Some(timing.sequence);
    }

    fn push_trigger(&mut self, camera: usize, member: Member<T>) {
        let Some(seq) = member.timing.trigger_seq else {
            self.stats.untriggered += 1;
            self.events.push(GroupEvent::Untriggered {
                camera,
                sequence: member.timing.sequence,
            });
            return;
        };
        let key = seq as i64;
        if self.closed_keys.contains(&key) || self.is_forgotten(key) {
            self.late(camera, &member);
            return;
        }
        let n = self.config.cameras;
        let trigger_host = self.trigger_host_ns.get(&seq).copied();
        let host_ns = member.timing.host_mono_ns;
        let p = self.pending.entry(key).or_insert_with(|| Pending {
            key,
            trigger_seq: Some(seq),
            first_host_ns: trigger_host.unwrap_or(host_ns).min(host_ns),
            members: (0..n).map(|_| None).collect(),
        });
        if p.members[camera].is_some() {
            self.stats.duplicates += 1;
            self.events.push(GroupEvent::Duplicate {
                camera,
                sequence: member.timing.sequence,
                trigger_seq: seq,
            });
            return;
        }
        p.members[camera] = Some(member);
        let complete = p.members.iter().all(|m| m.is_some());
        let prev_high = self.cam_high[camera];
        self.cam_high[camera] = Some(prev_high.map_or(key, |h| h.max(key)));
        if complete {
            self.close(key, CloseReason::Complete);
        }
        // Sets below this seq that were waiting on this camera may now be superseded.
        let candidates: Vec<i64> = self.pending.range(..key).map(|(k, _)| *k).collect();
        for k in candidates {
            if self.superseded(k) {
                self.close(k, CloseReason::Superseded);
            }
        }
    }

    fn push_timestamp(&mut self, camera: usize, member: Member<T>, tolerance_ns: i64) {
        let t = member.time_ns;
        // Closest open set without this camera, within tolerance.
        let best = self
            .pending
            .range(t - tolerance_ns..=t + tolerance_ns)
            .filter(|(_, p)| p.members[camera].is_none())
            .min_by_key(|(k, _)| (*k - t).abs())
            .map(|(k, _)| *k);
        let key = match best {
            Some(k) => k,
            None => {
                // A closed set this frame would have joined: it is late, not a new instant.
                let late = self
                    .closed_order
                    .iter()
                    .any(|(k, had)| (k - t).abs() <= tolerance_ns && !had[camera]);
                if late {
                    self.late(camera, &member);
                    return;
                }
                let mut k = t;
                while self.pending.contains_key(&k) {
                    k += 1; // two cameras with the exact same time; keys stay unique
                }
                let n = self.config.cameras;
                self.pending.insert(
                    k,
                    Pending {
                        key: k,
                        trigger_seq: None,
                        first_host_ns: member.timing.host_mono_ns,
                        members: (0..n).map(|_| None).collect(),
                    },
                );
                k
            }
        };
        let complete = match self.pending.get_mut(&key) {
            Some(p) => {
                p.members[camera] = Some(member);
                p.members.iter().all(|m| m.is_some())
            }
            None => false,
        };
        self.cam_high[camera] = Some(self.cam_high[camera].map_or(t, |h| h.max(t)));
        if complete {
            self.close(key, CloseReason::Complete);
        }
        let candidates: Vec<i64> = self
            .pending
            .range(..t - tolerance_ns)
            .map(|(k, _)| *k)
            .collect();
        for k in candidates {
            if self.superseded(k) {
                self.close(k, CloseReason::Superseded);
            }
        }
    }

    /// Every missing camera has delivered past this set.
    fn superseded(&self, key: i64) -> bool {
        let Some(p) = self.pending.get(&key) else {
            return false;
        };
        let margin = match self.config.mode {
            GroupingMode::Trigger => 0,
            GroupingMode::Timestamp { tolerance_ns } => tolerance_ns,
        };
        p.members
            .iter()
            .enumerate()
            .all(|(c, m)| m.is_some() || self.cam_high[c].is_some_and(|h| h > key + margin))
    }

    fn is_forgotten(&self, key: i64) -> bool {
        // Trigger seqs below every remembered closed one (and not open) are long gone.
        self.closed_order.len() >= CLOSED_MEMORY
            && !self.pending.contains_key(&key)
            && self.closed_order.iter().all(|(k, _)| key < *k)
    }

    fn late(&mut self, camera: usize, member: &Member<T>) {
        self.stats.late += 1;
        self.events.push(GroupEvent::Late {
            camera,
            sequence: member.timing.sequence,
            trigger_seq: member.timing.trigger_seq,
        });
    }

    fn enforce_limits(&mut self) {
        while self.pending.len() > self.config.max_pending {
            let Some(&k) = self.pending.keys().next() else {
                break;
            };
            self.stats.evicted += 1;
            self.close(k, CloseReason::Evicted);
        }
    }

    fn close(&mut self, key: i64, reason: CloseReason) {
        let Some(p) = self.pending.remove(&key) else {
            return;
        };
        self.closed_keys.insert(p.key);
        self.closed_order
            .push_back((p.key, p.members.iter().map(|m| m.is_some()).collect()));
        while self.closed_order.len() > CLOSED_MEMORY {
            if let Some((old, _)) = self.closed_order.pop_front() {
                self.closed_keys.remove(&old);
            }
        }
        let times: Vec<i64> = p.members.iter().flatten().map(|m| m.time_ns).collect();
        let skew_ns = match (times.iter().min(), times.iter().max()) {
            (Some(lo), Some(hi)) => hi - lo,
            _ => 0,
        };
        let trigger_host = p
            .trigger_seq
            .and_then(|s| self.trigger_host_ns.get(&s).copied());
        let ref_ns = trigger_host
            .or_else(|| p.members.iter().flatten().map(|m| m.time_ns).next())
            .unwrap_or(p.first_host_ns);
        if times.len() >= 2 {
            self.stats.skew.record(skew_ns);
        }
        let set = Frameset {
            index: self.next_index,
            trigger_seq: p.trigger_seq,
            ref_ns: match self.config.mode {
                GroupingMode::Trigger => ref_ns,
                GroupingMode::Timestamp { .. } => p.key,
            },
            members: p.members,
            skew_ns,
            closed_by: reason,
        };
        self.next_index += 1;
        self.stats.frames_grouped += set.present() as u64;
        if set.is_complete() {
            self.stats.framesets_complete += 1;
        } else {
            self.stats.framesets_incomplete += 1;
        }
        self.ready.push_back(set);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timing(seq: u64, trig: Option<u64>, t: i64) -> FrameTiming {
        FrameTiming {
            sequence: seq,
            trigger_seq: trig,
            device_ns: t,
            host_mono_ns: t,
            bad: false,
            restarted: false,
        }
    }

    #[test]
    fn trigger_mode_complete_superseded_late_duplicate() {
        let mut g = Grouper::new(GrouperConfig::trigger(3));
        let p = 33_000_000;
        // Trigger 0: all three. Trigger 1: camera 2 drops. Trigger 2: all three.
        for (cam, seq, trig) in [(0, 0, 0), (1, 0, 0), (2, 0, 0), (0, 1, 1), (1, 1, 1)] {
            g.push(cam, timing(seq, Some(trig), trig as i64 * p), ());
        }
        let sets: Vec<_> = g.drain_ready().collect();
        assert_eq!(sets.len(), 1);
        assert!(sets[0].is_complete());
        g.push(2, timing(2, Some(2), 2 * p), ());
        let sets: Vec<_> = g.drain_ready().collect();
        assert_eq!(
            sets.len(),
            1,
            "trigger 1 closes once camera 2 moved past it"
        );
        assert_eq!(sets[0].trigger_seq, Some(1));
        assert_eq!(sets[0].missing(), vec![2]);
        assert_eq!(sets[0].closed_by, CloseReason::Superseded);
        // Late frame for trigger 1, duplicate for trigger 2.
        g.push(2, timing(3, Some(1), p), ());
        g.push(2, timing(4, Some(2), 2 * p), ());
        assert_eq!(g.stats().late, 1);
        assert_eq!(g.stats().duplicates, 1);
        let events = g.take_events();
        assert!(events.contains(&GroupEvent::SequenceGap {
            camera: 2,
            after_seq: 0,
            next_seq: 2,
            missing: 1
        }));
        g.flush();
        let sets: Vec<_> = g.drain_ready().collect();
        assert_eq!(sets.len(), 1);
        assert_eq!(sets[0].closed_by, CloseReason::Flushed);
        assert_eq!(sets[0].present(), 1);
    }

    /// Hardware cameras deliver frames without trigger sequence numbers: each is assigned to
    /// the trigger that exposed it, through jittered trigger stamps, varying delivery latency,
    /// device clocks with offset and drift, delivery slower than a trigger period, triggers a
    /// camera missed, a frame lost in transport and a camera restart with a new clock.
    #[test]
    fn frames_without_trigger_seq_are_assigned_by_timing() {
        let mut rng = parallax_core::Rng::new(7);
        let period_ns = 33_333_333_i64;
        let triggers = 40u64;
        // (camera, trigger) pairs that never produce a frame: camera 1 misses two triggers,
        // camera 0's frame for trigger 20 is lost in transport, camera 1 is replugged around 30.
        let absent = [(1, 7), (1, 8), (0, 20), (1, 30)];
        let restart_at = 31u64;
        enum Ev {
            Trigger(u64, i64),
            Frame(usize, FrameTiming, u64),
        }
        let mut evs: Vec<(i64, Ev)> = Vec::new();
        let mut seqs = [0u64; 2];
        for k in 0..triggers {
            let fired_ns = 1_000_000_000 + k as i64 * period_ns;
            // Stamp jitter: host scheduling between the stamp and the command.
            let stamped_ns = fired_ns - rng.range(0.0, 1.0e6) as i64;
            evs.push((stamped_ns, Ev::Trigger(k, stamped_ns)));
            for cam in 0..2usize {
                let restarted = cam == 1 && k == restart_at;
                if restarted {
                    seqs[1] = 0;
                }
                if absent.contains(&(cam, k)) {
                    if cam == 0 {
                        seqs[0] += 1; // lost in transport: the device counted it
                    }
                    continue;
                }
                let exposed_ns = fired_ns + rng.range(0.1e6, 1.5e6) as i64;
                // Camera 0's delivery slows past a trigger period from trigger 5 on (a shared
                // link): only the device-clock spacing, not "the latest trigger", still works.
                let latency_ns = match (cam, k >= 5) {
                    (0, true) => 45.0e6,
                    (0, false) => 20.0e6,
                    _ => 12.0e6,
                } + rng.range(-2.0e6, 2.0e6);
                let arrival_ns = exposed_ns + latency_ns as i64;
                let (offset_ns, ppm) = match (cam, k >= restart_at) {
                    (0, _) => (-5_000_000_000, 50.0),
                    (_, false) => (123_456_789, -30.0),
                    (_, true) => (9_000_000, -30.0),
                };
                let device_ns = offset_ns + (exposed_ns as f64 * (1.0 + ppm * 1e-6)) as i64;
                let t = FrameTiming {
                    sequence: seqs[cam],
                    trigger_seq: None,
                    device_ns,
                    host_mono_ns: arrival_ns,
                    bad: false,
                    restarted,
                };
                seqs[cam] += 1;
                evs.push((arrival_ns, Ev::Frame(cam, t, k)));
            }
        }
        evs.sort_by_key(|(t, _)| *t);
        let mut g = Grouper::new(GrouperConfig::trigger(2));
        for (_, ev) in evs {
            match ev {
                Ev::Trigger(seq, t) => g.note_trigger(seq, t),
                Ev::Frame(cam, t, truth) => g.push(cam, t, truth),
            }
        }
        g.flush();
        let sets: Vec<_> = g.drain_ready().collect();
        let present: usize = sets.iter().map(|s| s.present()).sum();
        let want_frames = 2 * triggers as usize - absent.len();
        assert_eq!(present, want_frames, "every frame grouped");
        assert_eq!(g.stats().trigger_inferred as usize, want_frames);
        assert_eq!(g.stats().untriggered, 0);
        for s in &sets {
            for m in s.members.iter().flatten() {
                assert_eq!(
                    s.trigger_seq,
                    Some(m.item),
                    "frame of trigger {} grouped under trigger {:?}",
                    m.item,
                    s.trigger_seq
                );
            }
            let k = s.trigger_seq.unwrap_or(u64::MAX);
            let want_missing: Vec<usize> = absent
                .iter()
                .filter(|(_, t)| *t == k)
                .map(|(c, _)| *c)
                .collect();
            assert_eq!(s.missing(), want_missing, "trigger {k}");
        }
        assert_eq!(sets.len(), triggers as usize);
    }

    #[test]
    fn timeout_and_eviction_bound_open_sets() {
        let mut cfg = GrouperConfig::trigger(2);
        cfg.max_pending = 4;
        let mut g = Grouper::new(cfg);
        // Camera 1 is gone: every set waits on it.
        for i in 0..10u64 {
            g.push(0, timing(i, Some(i), i as i64 * 1_000_000), ());
        }
        assert_eq!(g.pending_len(), 4);
        assert_eq!(g.stats().evicted, 6);
        g.advance(10_000_000 + DEFAULT_TIMEOUT_NS);
        assert_eq!(g.pending_len(), 0);
        let sets: Vec<_> = g.drain_ready().collect();
        assert_eq!(sets.len(), 10);
        assert!(sets
            .iter()
            .all(|s| !s.is_complete() && s.missing() == vec![1]));
        let timeouts = sets
            .iter()
            .filter(|s| s.closed_by == CloseReason::Timeout)
            .count();
        assert_eq!(timeouts, 4);
    }

    #[test]
    fn timestamp_mode_never_merges_two_frames_of_one_camera() {
        let period = 33_333_333;
        let mut g = Grouper::new(GrouperConfig::timestamp(2, 30.0));
        // Camera 0 delivers two consecutive frames before camera 1 shows up.
        g.push(0, timing(0, None, 0), 'a');
        g.push(0, timing(1, None, period), 'b');
        g.push(1, timing(0, None, 1_000_000), 'c');
        g.push(1, timing(1, None, period + 1_000_000), 'd');
        let sets: Vec<_> = g.drain_ready().collect();
        assert_eq!(sets.len(), 2);
        let items: Vec<Vec<char>> = sets
            .iter()
            .map(|s| s.members.iter().flatten().map(|m| m.item).collect())
            .collect();
        assert_eq!(items, vec![vec!['a', 'c'], vec!['b', 'd']]);
        assert_eq!(sets[0].skew_ns, 1_000_000);
        assert_eq!(g.stats().skew.count(), 2);
    }
}
