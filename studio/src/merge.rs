//! The cross-host frameset merge: studio frameset `s` → one frame of every studio camera.
//!
//! A host part's rows are tied to studio framesets in one of three ways ([`PartKey`]):
//! * **studio triggers** — the host logged, per studio trigger it fired, its pipeline's own
//!   trigger sequence, and its rows carry that sequence: studio trigger `s` of camera `c` is
//!   the row of `c` with `trigger_seq == local_seq`. Exact, no timestamps involved.
//! * **trigger box** — one hardware box pulses every camera of the studio and each host's
//!   rows carry the box's pulse sequence: studio frameset `s` is box pulse `s` on every host.
//!   A pulse one host missed leaves that host's frames of it missing; nothing shifts.
//! * **studio time** — the part has neither (free-running or externally triggered cameras):
//!   each of its own framesets goes to the studio frameset nearest in studio time (its rows'
//!   times converted by the part's clock log), if within the rig's sync tolerance, each at most
//!   once.
//!
//! Timestamps judge the result: the spread of the hosts' times for a frameset (firing times,
//! frame times, all in studio time) against the rig's sync tolerance. Everything missing or
//! doubtful says why.

use std::collections::{BTreeMap, BTreeSet};

use parallax_capture::record::FrameRow;
use parallax_core::FrameFlags;
use serde::Serialize;

use crate::clocklog::ClockMap;
use crate::file::StudioSync;
use crate::manifest::{Outage, TriggerRecord};

/// How a part's rows are tied to studio framesets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PartKey {
    /// By its trigger log: studio trigger → the pipeline's trigger sequence.
    StudioTriggers,
    /// By the studio trigger box's pulse sequence in its rows' `trigger_seq`.
    TriggerBox,
    /// By studio time, through its clock log.
    StudioTime,
}

impl PartKey {
    /// The key of a part in a studio synchronised by `sync`: its trigger log (or, with one
    /// trigger box, its rows' pulse sequences) when it has one, else studio time.
    pub fn of(sync: StudioSync, triggers: &[TriggerRecord], rows: &[FrameRow]) -> PartKey {
        match sync {
            StudioSync::StudioTriggers if !triggers.is_empty() => PartKey::StudioTriggers,
            StudioSync::TriggerBox if rows.iter().any(|r| r.trigger_seq.is_some()) => {
                PartKey::TriggerBox
            }
            _ => PartKey::StudioTime,
        }
    }
}

/// One host part's recording as the merge needs it.
#[derive(Clone, Debug)]
pub struct PartRows {
    pub host: String,
    pub part: u32,
    pub rows: Vec<FrameRow>,
    pub triggers: Vec<TriggerRecord>,
    pub key: PartKey,
    /// Rig time → studio time (empty when the part has no clock log).
    pub clock: ClockMap,
}

impl PartRows {
    /// Studio time of row `ri`, if the clock log places it.
    fn row_studio_ns(&self, ri: usize) -> Option<i64> {
        self.clock
            .studio_ns(self.rows[ri].host_mono_ns)
            .map(|(t, _)| t)
    }
}

/// A camera without a usable frame in a frameset, and why.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct MissingFrame {
    pub camera: String,
    pub host: String,
    pub reason: String,
}

/// One studio frameset.
#[derive(Clone, Debug, Serialize)]
pub struct MergedFrameset {
    pub studio_seq: u64,
    /// Scheduled studio time (trigger box and studio-time framesets: the frames' median), ns.
    pub studio_ns: i64,
    /// Per studio camera (studio rig order): `(part index into the merge input, row index)`.
    #[serde(skip)]
    pub frames: Vec<Option<(usize, usize)>>,
    pub missing: Vec<MissingFrame>,
    /// Spread of the hosts' times (firing times; frame times for trigger-box and studio-time
    /// parts) in studio time, ns.
    pub trigger_spread_ns: i64,
    /// Doubts about the frameset as a whole (trigger spread beyond tolerance, clock step).
    pub flags: Vec<String>,
}

impl MergedFrameset {
    /// Every camera has a good frame and nothing is in doubt.
    pub fn complete(&self) -> bool {
        self.missing.is_empty() && self.flags.is_empty()
    }
}

fn outage_at(outages: Option<&Vec<Outage>>, t: i64) -> Option<&Outage> {
    outages?
        .iter()
        .find(|o| o.from_studio_ns <= t && o.to_studio_ns.is_none_or(|to| t <= to))
}

fn median(xs: &mut [i64]) -> Option<i64> {
    crate::quantile(xs, 0.5)
}

/// One of a studio-time part's own framesets, placed in studio time.
#[derive(Clone, Debug)]
struct TimedFrameset {
    /// Median studio time of its rows, ns.
    studio_ns: i64,
    part: usize,
    /// camera → row index.
    rows: BTreeMap<String, usize>,
}

/// Per host: its studio-time parts' framesets, sorted by studio time.
type TimedByHost<'a> = BTreeMap<&'a str, Vec<TimedFrameset>>;
/// Per host: its studio-time parts that no clock log places.
type UnplacedByHost<'a> = BTreeMap<&'a str, Vec<u32>>;

/// The studio-time parts' framesets placed in studio time, and the parts that cannot be.
fn timed_framesets(parts: &[PartRows]) -> (TimedByHost<'_>, UnplacedByHost<'_>) {
    let mut by_host: BTreeMap<&str, Vec<TimedFrameset>> = BTreeMap::new();
    let mut unplaced: BTreeMap<&str, Vec<u32>> = BTreeMap::new();
    for (pi, p) in parts.iter().enumerate() {
        if p.key != PartKey::StudioTime {
            continue;
        }
        let list = by_host.entry(p.host.as_str()).or_default();
        let mut own: BTreeMap<u64, Vec<usize>> = BTreeMap::new();
        for (ri, r) in p.rows.iter().enumerate() {
            own.entry(r.frameset).or_default().push(ri);
        }
        let mut placed_any = false;
        for ris in own.values() {
            let mut ts: Vec<i64> = ris.iter().filter_map(|&ri| p.row_studio_ns(ri)).collect();
            let Some(t) = median(&mut ts) else { continue };
            placed_any = true;
            let mut rows = BTreeMap::new();
            for &ri in ris {
                rows.entry(p.rows[ri].camera.clone()).or_insert(ri);
            }
            list.push(TimedFrameset {
                studio_ns: t,
                part: pi,
                rows,
            });
        }
        if !placed_any && !p.rows.is_empty() {
            unplaced.entry(p.host.as_str()).or_default().push(p.part);
        }
    }
    for list in by_host.values_mut() {
        list.sort_by_key(|f| f.studio_ns);
    }
    (by_host, unplaced)
}

/// The studio framesets of a studio without studio triggers: the trigger box's pulses seen
/// by any trigger-box part (studio time: the median of their frames' studio times, 0 where no
/// clock log places them), else clusters of the studio-time parts' framesets — the earliest
/// frameset not yet taken opens one, and each other host's first frameset within `tolerance_ns`
/// after it joins. Sorted; `(studio_seq, studio_ns)`.
pub fn slots_without_triggers(parts: &[PartRows], tolerance_ns: i64) -> Vec<(u64, i64)> {
    let mut pulses: BTreeMap<u64, Vec<i64>> = BTreeMap::new();
    for p in parts.iter().filter(|p| p.key == PartKey::TriggerBox) {
        for (ri, r) in p.rows.iter().enumerate() {
            if let Some(s) = r.trigger_seq {
                let e = pulses.entry(s).or_default();
                e.extend(p.row_studio_ns(ri));
            }
        }
    }
    if !pulses.is_empty() {
        return pulses
            .into_iter()
            .map(|(s, mut ts)| (s, median(&mut ts).unwrap_or(0)))
            .collect();
    }
    let (by_host, _) = timed_framesets(parts);
    let mut events: Vec<(i64, &str)> = by_host
        .iter()
        .flat_map(|(h, l)| l.iter().map(move |f| (f.studio_ns, *h)))
        .collect();
    events.sort();
    let mut slots = Vec::new();
    let mut taken = vec![false; events.len()];
    for i in 0..events.len() {
        if taken[i] {
            continue;
        }
        let (t0, h0) = events[i];
        taken[i] = true;
        let mut hosts: BTreeSet<&str> = BTreeSet::from([h0]);
        for j in i + 1..events.len() {
            let (t, h) = events[j];
            if t - t0 > tolerance_ns {
                break;
            }
            if !taken[j] && hosts.insert(h) {
                taken[j] = true;
            }
        }
        slots.push((slots.len() as u64, t0));
    }
    slots
}

/// Where one host's frames of one studio frameset come from.
enum Source<'a> {
    Trigger(usize, &'a TriggerRecord),
    Box,
    Time(usize),
    Missing(String),
}

/// Merges `parts` over the studio framesets `seqs` (with their studio times).
/// `cameras`: every studio camera with its host, studio rig order. `tolerance_ns`: the
/// largest spread of the hosts' times that still makes one frameset (the rig's sync
/// tolerance); studio-time parts are matched within it.
pub fn merge_parts(
    cameras: &[(String, String)],
    parts: &[PartRows],
    seqs: &[(u64, i64)],
    outages: &BTreeMap<String, Vec<Outage>>,
    tolerance_ns: i64,
) -> Vec<MergedFrameset> {
    // (part, local trigger seq, camera) → row index, for studio-trigger parts.
    let mut rows: BTreeMap<(usize, u64, &str), usize> = BTreeMap::new();
    // (host, box pulse, camera) → (part, row); a later part wins (the rejoined one).
    let mut pulses: BTreeMap<(&str, u64, &str), (usize, usize)> = BTreeMap::new();
    for (pi, p) in parts.iter().enumerate() {
        for (ri, r) in p.rows.iter().enumerate() {
            let Some(t) = r.trigger_seq else { continue };
            match p.key {
                PartKey::StudioTriggers => {
                    rows.entry((pi, t, r.camera.as_str())).or_insert(ri);
                }
                PartKey::TriggerBox => {
                    pulses.insert((p.host.as_str(), t, r.camera.as_str()), (pi, ri));
                }
                PartKey::StudioTime => {}
            }
        }
    }
    // (host, studio seq) → (part, trigger record); a later part wins (it is the rejoined one).
    let mut fired: BTreeMap<(&str, u64), (usize, &TriggerRecord)> = BTreeMap::new();
    for (pi, p) in parts.iter().enumerate() {
        if p.key != PartKey::StudioTriggers {
            continue;
        }
        for t in &p.triggers {
            fired.insert((p.host.as_str(), t.studio_seq), (pi, t));
        }
    }
    let has = |host: &str, key: PartKey| parts.iter().any(|p| p.host == host && p.key == key);
    let (timed, unplaced) = timed_framesets(parts);
    // Studio-time framesets already merged: (host, index into `timed[host]`).
    let mut used: BTreeSet<(&str, usize)> = BTreeSet::new();
    let mut hosts: Vec<&str> = Vec::new();
    for (_, h) in cameras {
        if !hosts.contains(&h.as_str()) {
            hosts.push(h.as_str());
        }
    }
    let mut out = Vec::with_capacity(seqs.len());
    for &(seq, studio_ns) in seqs {
        let mut fs = MergedFrameset {
            studio_seq: seq,
            studio_ns,
            frames: vec![None; cameras.len()],
            missing: Vec::new(),
            trigger_spread_ns: 0,
            flags: Vec::new(),
        };
        let mut at: BTreeMap<&str, i64> = BTreeMap::new();
        let mut source: BTreeMap<&str, Source> = BTreeMap::new();
        let away = |host: &str, default: String| match outage_at(outages.get(host), studio_ns) {
            Some(o) => format!("host `{host}` away: {}", o.reason),
            None => default,
        };
        // Triggered and trigger-box hosts first: their times are the frameset's reference.
        for &host in &hosts {
            if let Some(&(pi, t)) = fired.get(&(host, seq)) {
                at.insert(host, t.fired_studio_ns());
                if let Some(why) = &t.suspect {
                    fs.flags.push(format!("host `{host}`: {why}"));
                }
                source.insert(host, Source::Trigger(pi, t));
            } else if has(host, PartKey::TriggerBox) {
                let mut ts: Vec<i64> = pulses
                    .range((host, seq, "")..)
                    .take_while(|((h, s, _), _)| *h == host && *s == seq)
                    .filter_map(|(_, &(pi, ri))| parts[pi].row_studio_ns(ri))
                    .collect();
                if let Some(t) = median(&mut ts) {
                    at.insert(host, t);
                }
                source.insert(host, Source::Box);
            } else if has(host, PartKey::StudioTriggers) && !has(host, PartKey::StudioTime) {
                source.insert(
                    host,
                    Source::Missing(away(
                        host,
                        format!("host `{host}` did not fire studio trigger {seq}"),
                    )),
                );
            }
        }
        let mut refs: Vec<i64> = at.values().copied().collect();
        let reference = median(&mut refs).unwrap_or(studio_ns);
        for &host in &hosts {
            if source.contains_key(host) {
                continue;
            }
            let list = timed.get(host).map(Vec::as_slice).unwrap_or_default();
            let i = list.partition_point(|f| f.studio_ns < reference);
            let near = [i.checked_sub(1), Some(i)]
                .into_iter()
                .flatten()
                .filter(|&j| j < list.len() && !used.contains(&(host, j)))
                .min_by_key(|&j| (list[j].studio_ns - reference).abs());
            let src = match near {
                Some(j) if (list[j].studio_ns - reference).abs() <= tolerance_ns => {
                    used.insert((host, j));
                    at.insert(host, list[j].studio_ns);
                    Source::Time(j)
                }
                _ if list.is_empty() && unplaced.contains_key(host) => Source::Missing(away(
                    host,
                    format!(
                        "host `{host}` part(s) {:?} have no trigger log and no clock log: their \
                         frames cannot be placed in studio time",
                        unplaced[host]
                    ),
                )),
                near => Source::Missing(away(
                    host,
                    match near {
                        Some(j) => format!(
                            "host `{host}` has no frameset within the sync tolerance {} µs of \
                             studio time {} ns (nearest unmerged {} µs off)",
                            tolerance_ns / 1000,
                            reference,
                            (list[j].studio_ns - reference) / 1000
                        ),
                        None => {
                            format!("host `{host}` has no frameset near studio time {reference} ns")
                        }
                    },
                )),
            };
            source.insert(host, src);
        }
        for (ci, (camera, host)) in cameras.iter().enumerate() {
            let miss = |reason: String| MissingFrame {
                camera: camera.clone(),
                host: host.clone(),
                reason,
            };
            let found = match &source[host.as_str()] {
                Source::Missing(why) => Err(why.clone()),
                Source::Trigger(pi, t) => rows
                    .get(&(*pi, t.local_seq, camera.as_str()))
                    .map(|&ri| (*pi, ri))
                    .ok_or_else(|| {
                        format!(
                            "no frame stored for host trigger {} (part {})",
                            t.local_seq, parts[*pi].part
                        )
                    }),
                Source::Box => pulses
                    .get(&(host.as_str(), seq, camera.as_str()))
                    .copied()
                    .ok_or_else(|| {
                        away(
                            host,
                            format!("no frame of trigger-box pulse {seq} stored on `{host}`"),
                        )
                    }),
                Source::Time(j) => {
                    let f = &timed[host.as_str()][*j];
                    f.rows.get(camera).map(|&ri| (f.part, ri)).ok_or_else(|| {
                        format!(
                            "no frame in host frameset {} (part {}) at studio time {} ns",
                            f.rows
                                .values()
                                .next()
                                .map_or(0, |&ri| parts[f.part].rows[ri].frameset),
                            parts[f.part].part,
                            f.studio_ns
                        )
                    })
                }
            };
            match found {
                Err(reason) => fs.missing.push(miss(reason)),
                Ok((pi, ri)) => {
                    let flags = FrameFlags(parts[pi].rows[ri].flags);
                    if flags.is_bad() {
                        fs.missing
                            .push(miss(format!("frame flagged bad (flags {:#x})", flags.0)));
                    }
                    fs.frames[ci] = Some((pi, ri));
                }
            }
        }
        if let (Some(lo), Some(hi)) = (at.values().min(), at.values().max()) {
            fs.trigger_spread_ns = hi - lo;
            if hi - lo > tolerance_ns {
                fs.flags.push(format!(
                    "trigger spread {} µs across hosts exceeds the sync tolerance {} µs",
                    (hi - lo) / 1000,
                    tolerance_ns / 1000
                ));
            }
        }
        out.push(fs);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(camera: &str, frameset: u64, trigger_seq: u64, flags: u32) -> FrameRow {
        FrameRow {
            frameset,
            camera: camera.into(),
            seq: frameset,
            trigger_seq: Some(trigger_seq),
            device_ns: 0,
            host_mono_ns: 0,
            realtime_ns: 0,
            exposure_us: 1.0,
            gain_db: 0.0,
            flags,
            width: 4,
            height: 4,
            pixel_format: "GREY8".into(),
            file: format!("cams/{camera}/{frameset:08}.png"),
        }
    }

    fn trig(seq: u64, local: u64, offset: i64, jitter: i64) -> TriggerRecord {
        TriggerRecord {
            studio_seq: seq,
            local_seq: local,
            studio_ns: seq as i64 * 1000,
            fired_local_ns: seq as i64 * 1000 + offset + jitter,
            offset_ns: offset,
            suspect: None,
        }
    }

    #[test]
    fn merges_by_trigger_and_explains_every_gap() {
        let cams: Vec<(String, String)> = [("a0", "A"), ("a1", "A"), ("b0", "B")]
            .iter()
            .map(|(c, h)| (c.to_string(), h.to_string()))
            .collect();
        // Host A: triggers 0..4 as local 0..4, frame of a1 at local 2 dropped.
        let mut a = PartRows {
            host: "A".into(),
            part: 0,
            rows: vec![],
            triggers: (0..4).map(|s| trig(s, s, 5_000_000, 0)).collect(),
            key: PartKey::StudioTriggers,
            clock: ClockMap::default(),
        };
        for s in 0..4 {
            a.rows.push(row("a0", s, s, 0));
            if s != 2 {
                a.rows.push(row("a1", s, s, 0));
            }
        }
        // Host B: died after trigger 1; rejoined as part 1 for trigger 3 (local seq 0 again),
        // its clock 2 ms off at trigger 0 (flagged), suspect at trigger 1.
        let mut b0 = PartRows {
            host: "B".into(),
            part: 0,
            rows: vec![row("b0", 0, 0, 0), row("b0", 1, 1, 0)],
            triggers: vec![trig(0, 0, -7, 2_000_000), trig(1, 1, -7, 0)],
            key: PartKey::StudioTriggers,
            clock: ClockMap::default(),
        };
        b0.triggers[1].suspect = Some("clock step".into());
        let b1 = PartRows {
            host: "B".into(),
            part: 1,
            rows: vec![row("b0", 0, 0, FrameFlags::CORRUPT.0)],
            triggers: vec![trig(3, 0, -7, 0)],
            key: PartKey::StudioTriggers,
            clock: ClockMap::default(),
        };
        let mut outages = BTreeMap::new();
        outages.insert(
            "B".to_string(),
            vec![Outage {
                from_studio_ns: 1500,
                to_studio_ns: Some(2500),
                reason: "no heartbeat".into(),
            }],
        );
        let seqs: Vec<(u64, i64)> = (0..4).map(|s| (s, s as i64 * 1000)).collect();
        let m = merge_parts(&cams, &[a, b0, b1], &seqs, &outages, 100_000);
        assert_eq!(m.len(), 4);
        assert!(
            m[0].missing.is_empty() && m[0].flags.len() == 1,
            "{:?}",
            m[0]
        );
        assert!(m[0].flags[0].contains("spread 2000 µs"), "{:?}", m[0].flags);
        assert_eq!(m[0].frames, vec![Some((0, 0)), Some((0, 1)), Some((1, 0))]);
        assert!(
            m[1].missing.is_empty() && m[1].flags == ["host `B`: clock step"],
            "{:?}",
            m[1]
        );
        assert_eq!(m[2].missing.len(), 2, "{:?}", m[2]);
        assert!(m[2].missing[0]
            .reason
            .contains("no frame stored for host trigger 2"));
        assert!(
            m[2].missing[1].reason.contains("away: no heartbeat"),
            "{:?}",
            m[2]
        );
        assert_eq!(m[3].frames[2], Some((2, 0)));
        assert!(m[3].missing[0].reason.contains("flagged bad"), "{:?}", m[3]);
        assert!(!m.iter().any(MergedFrameset::complete));
    }

    /// A clock log where the rig clock runs `rig_behind_ns` behind the host clock and the host
    /// is `offset_ns` ahead of the studio, one record every 200 ms over ±`span_ns` of rig time.
    fn clock(rig_behind_ns: i64, offset_ns: i64, span_ns: i64) -> ClockMap {
        let n = span_ns / 200_000_000;
        ClockMap::new(
            (-n..=n)
                .map(|k| crate::clocklog::ClockRecord {
                    rig_ns: k * 200_000_000,
                    host_ns: k * 200_000_000 + rig_behind_ns,
                    offset_ns,
                    bound_ns: 100_000,
                })
                .collect(),
        )
    }

    /// A row on the rig clock at `rig_ns`.
    fn timed_row(camera: &str, frameset: u64, rig_ns: i64, trigger_seq: Option<u64>) -> FrameRow {
        FrameRow {
            trigger_seq,
            host_mono_ns: rig_ns,
            ..row(camera, frameset, 0, 0)
        }
    }

    /// Trigger spread of the studio-trigger test below: the triggered host fires within
    /// 1 ms, the free-running one exposes every 33.3 ms, so a 10 ms tolerance admits exactly
    /// one of its frames per trigger.
    const TOL_NS: i64 = 10_000_000;

    #[test]
    fn free_running_part_merges_by_studio_time_through_its_clock_log() {
        let cams: Vec<(String, String)> = [("a0", "A"), ("c0", "C"), ("c1", "C")]
            .iter()
            .map(|(c, h)| (c.to_string(), h.to_string()))
            .collect();
        // Host A: studio triggers every 100 ms from studio time 1 s, host clock 5 ms ahead.
        let period = 100_000_000;
        let seqs: Vec<(u64, i64)> = (0..8)
            .map(|s| (s, 1_000_000_000 + s as i64 * period))
            .collect();
        let a = PartRows {
            host: "A".into(),
            part: 0,
            rows: (0..8).map(|s| row("a0", s, s, 0)).collect(),
            triggers: seqs
                .iter()
                .map(|&(s, t)| TriggerRecord {
                    studio_seq: s,
                    local_seq: s,
                    studio_ns: t,
                    fired_local_ns: t + 5_000_000 + 300_000,
                    offset_ns: 5_000_000,
                    suspect: None,
                })
                .collect(),
            key: PartKey::StudioTriggers,
            clock: ClockMap::default(),
        };
        // Host C: free-running at 30 Hz, no trigger log. Its host clock is 40 ms behind the
        // studio and its rig clock 3 s behind its host clock: studio = rig + 3 s + 40 ms.
        // It started late: its first frame is after studio trigger 0, so that one lacks it.
        let rig_from_studio = |t: i64| t - 3_000_000_000 - 40_000_000;
        let frame_period = 33_333_333;
        let mut c_rows = Vec::new();
        for k in 0..24u64 {
            // Frame k at studio time 1.102 s + (k − 1)·33.3 ms: frame 3(s − 1) + 1 is 2 ms after
            // trigger s ≥ 1, the others ≥ 31 ms from any trigger; frame 0 is 69 ms after
            // trigger 0. Camera c1 misses frame 7.
            let t = 1_102_000_000 + (k as i64 - 1) * frame_period;
            c_rows.push(timed_row("c0", k, rig_from_studio(t), None));
            if k != 7 {
                c_rows.push(timed_row("c1", k, rig_from_studio(t) + 150_000, None));
            }
        }
        let c = PartRows {
            host: "C".into(),
            part: 0,
            rows: c_rows,
            triggers: vec![],
            key: PartKey::of(StudioSync::StudioTriggers, &[], &[]),
            clock: clock(3_000_000_000, -40_000_000, 4_000_000_000),
        };
        assert_eq!(c.key, PartKey::StudioTime);
        let parts = [a, c];
        let m = merge_parts(&cams, &parts, &seqs, &BTreeMap::new(), TOL_NS);
        assert!(m[0].missing.iter().all(|f| f.host == "C"), "{:?}", m[0]);
        assert!(
            m[0].missing[0].reason.contains("within the sync tolerance"),
            "{:?}",
            m[0]
        );
        for fs in &m[1..] {
            let s = fs.studio_seq;
            let k = 3 * (s - 1) + 1;
            let c0 = fs.frames[1].map(|(pi, ri)| parts[pi].rows[ri].frameset);
            assert_eq!(c0, Some(k), "trigger {s}: {fs:?}");
            let spread = fs.trigger_spread_ns;
            assert!(
                (spread - 1_700_000).abs() <= 200_000,
                "trigger {s}: spread {spread} ns, want 2 ms − 0.3 ms (|d| ≤ 0.2 ms)"
            );
            if k == 7 {
                assert!(
                    fs.missing.len() == 1 && fs.missing[0].reason.contains("no frame in host"),
                    "{fs:?}"
                );
            } else {
                assert!(fs.complete(), "trigger {s}: {fs:?}");
            }
        }
        // Without a clock log the part cannot be placed, and says so.
        let mut blind = parts.clone();
        blind[1].clock = ClockMap::default();
        let m = merge_parts(&cams, &blind, &seqs, &BTreeMap::new(), TOL_NS);
        assert!(
            m[3].missing[0]
                .reason
                .contains("no trigger log and no clock log"),
            "{:?}",
            m[3]
        );
    }

    #[test]
    fn trigger_box_pulse_missed_on_one_host_is_missing_not_shifted() {
        let cams: Vec<(String, String)> = [("a0", "A"), ("b0", "B"), ("b1", "B")]
            .iter()
            .map(|(c, h)| (c.to_string(), h.to_string()))
            .collect();
        // One box pulses every 10 ms. Host A saw pulses 0..6; host B missed pulse 3, so its
        // own frameset numbering runs one behind from there.
        let pulse = |p: u64| p as i64 * 10_000_000;
        let a_rows: Vec<FrameRow> = (0..6)
            .map(|p| timed_row("a0", p, pulse(p) + 1_000_000, Some(p)))
            .collect();
        let mut b_rows = Vec::new();
        for (own, p) in [0u64, 1, 2, 4, 5].into_iter().enumerate() {
            for cam in ["b0", "b1"] {
                // B's rig clock is 7 ms ahead of the studio.
                b_rows.push(timed_row(cam, own as u64, pulse(p) + 7_000_000, Some(p)));
            }
        }
        let key_a = PartKey::of(StudioSync::TriggerBox, &[], &a_rows);
        let parts = [
            PartRows {
                host: "A".into(),
                part: 0,
                rows: a_rows,
                triggers: vec![],
                key: key_a,
                clock: clock(0, 1_000_000, 1_000_000_000),
            },
            PartRows {
                host: "B".into(),
                part: 0,
                key: PartKey::of(StudioSync::TriggerBox, &[], &b_rows),
                rows: b_rows,
                triggers: vec![],
                clock: clock(0, 7_000_000, 1_000_000_000),
            },
        ];
        assert_eq!(
            (parts[0].key, parts[1].key),
            (PartKey::TriggerBox, PartKey::TriggerBox)
        );
        let seqs = slots_without_triggers(&parts, TOL_NS);
        assert_eq!(seqs, (0..6).map(|p| (p, pulse(p))).collect::<Vec<_>>());
        let m = merge_parts(&cams, &parts, &seqs, &BTreeMap::new(), TOL_NS);
        for fs in &m {
            let p = fs.studio_seq;
            if p == 3 {
                assert_eq!(fs.missing.len(), 2, "{fs:?}");
                assert!(
                    fs.missing
                        .iter()
                        .all(|f| f.host == "B"
                            && f.reason.contains("no frame of trigger-box pulse 3")),
                    "{fs:?}"
                );
                assert_eq!(fs.frames[0], Some((0, 3)));
                continue;
            }
            assert!(fs.complete(), "pulse {p}: {fs:?}");
            for (ci, slot) in fs.frames.iter().enumerate() {
                let (pi, ri) = slot.unwrap();
                let r = &parts[pi].rows[ri];
                assert_eq!(r.trigger_seq, Some(p), "pulse {p} camera {ci}: {r:?}");
            }
            assert_eq!(fs.trigger_spread_ns, 0, "{fs:?}");
        }
    }

    #[test]
    fn studio_time_only_clusters_hosts_within_tolerance() {
        // Two externally triggered hosts, no trigger logs: frames at 40 ms steps, host B 3 ms
        // after host A; B misses one, and A has a stray frame 20 ms after its 2nd.
        let cams: Vec<(String, String)> = [("a0", "A"), ("b0", "B")]
            .iter()
            .map(|(c, h)| (c.to_string(), h.to_string()))
            .collect();
        let t = |k: i64| 100_000_000 + k * 40_000_000;
        let mut a_rows: Vec<FrameRow> = (0..5)
            .map(|k| timed_row("a0", k as u64, t(k), None))
            .collect();
        a_rows.push(timed_row("a0", 5, t(1) + 20_000_000, None));
        let b_rows: Vec<FrameRow> = [0i64, 1, 3, 4]
            .iter()
            .enumerate()
            .map(|(own, &k)| timed_row("b0", own as u64, t(k) + 3_000_000, None))
            .collect();
        let parts = [
            PartRows {
                host: "A".into(),
                part: 0,
                rows: a_rows,
                triggers: vec![],
                key: PartKey::StudioTime,
                clock: clock(0, 0, 1_000_000_000),
            },
            PartRows {
                host: "B".into(),
                part: 0,
                rows: b_rows,
                triggers: vec![],
                key: PartKey::StudioTime,
                clock: clock(0, 0, 1_000_000_000),
            },
        ];
        let seqs = slots_without_triggers(&parts, TOL_NS);
        let want: Vec<i64> = vec![t(0), t(1), t(1) + 20_000_000, t(2), t(3), t(4)];
        assert_eq!(seqs.iter().map(|s| s.1).collect::<Vec<_>>(), want);
        let m = merge_parts(&cams, &parts, &seqs, &BTreeMap::new(), TOL_NS);
        let complete: Vec<u64> = m
            .iter()
            .filter(|f| f.complete())
            .map(|f| f.studio_seq)
            .collect();
        assert_eq!(complete, vec![0, 1, 4, 5], "{m:?}");
        assert!(
            m[2].missing[0].host == "B" && m[3].missing[0].host == "B",
            "{m:?}"
        );
        assert_eq!(
            m[4].frames[1].map(|(pi, ri)| parts[pi].rows[ri].frameset),
            Some(2)
        );
    }
}
