//! The cross-host frameset merge: studio trigger `s` → one frameset of every studio camera.
//!
//! Each host logs, per studio trigger it fired, its pipeline's own trigger sequence; its
//! recording's rows carry that sequence. So studio trigger `s` of camera `c` is the row of
//! `c` with `trigger_seq == local_seq` in the part of `c`'s host that fired `s` — exact, no
//! timestamps involved. Timestamps judge the result instead: the spread of the hosts' firing
//! times (in studio time, by their offset estimates) against the rig's sync tolerance.
//! Everything missing or doubtful says why.

use std::collections::BTreeMap;

use parallax_capture::record::FrameRow;
use parallax_core::FrameFlags;
use serde::Serialize;

use crate::manifest::{Outage, TriggerRecord};

/// One host part's recording as the merge needs it.
#[derive(Clone, Debug)]
pub struct PartRows {
    pub host: String,
    pub part: u32,
    pub rows: Vec<FrameRow>,
    pub triggers: Vec<TriggerRecord>,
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
    /// Scheduled studio time, ns.
    pub studio_ns: i64,
    /// Per studio camera (studio rig order): `(part index into the merge input, row index)`.
    #[serde(skip)]
    pub frames: Vec<Option<(usize, usize)>>,
    pub missing: Vec<MissingFrame>,
    /// Spread of the firing hosts' trigger times in studio time, ns.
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

/// Merges `parts` over the studio triggers `seqs` (with their scheduled studio times).
/// `cameras`: every studio camera with its host, studio rig order. `tolerance_ns`: the
/// largest trigger spread that still makes one frameset (the rig's sync tolerance).
pub fn merge_parts(
    cameras: &[(String, String)],
    parts: &[PartRows],
    seqs: &[(u64, i64)],
    outages: &BTreeMap<String, Vec<Outage>>,
    tolerance_ns: i64,
) -> Vec<MergedFrameset> {
    // (part, local trigger seq, camera) → row index.
    let mut rows: BTreeMap<(usize, u64, &str), usize> = BTreeMap::new();
    for (pi, p) in parts.iter().enumerate() {
        for (ri, r) in p.rows.iter().enumerate() {
            if let Some(t) = r.trigger_seq {
                rows.entry((pi, t, r.camera.as_str())).or_insert(ri);
            }
        }
    }
    // (host, studio seq) → (part, trigger record); a later part wins (it is the rejoined one).
    let mut fired: BTreeMap<(&str, u64), (usize, &TriggerRecord)> = BTreeMap::new();
    for (pi, p) in parts.iter().enumerate() {
        for t in &p.triggers {
            fired.insert((p.host.as_str(), t.studio_seq), (pi, t));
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
        let mut fired_at: BTreeMap<&str, i64> = BTreeMap::new();
        for (ci, (camera, host)) in cameras.iter().enumerate() {
            let miss = |reason: String| MissingFrame {
                camera: camera.clone(),
                host: host.clone(),
                reason,
            };
            let Some(&(pi, t)) = fired.get(&(host.as_str(), seq)) else {
                let reason = match outage_at(outages.get(host), studio_ns) {
                    Some(o) => format!("host `{host}` away: {}", o.reason),
                    None => format!("host `{host}` did not fire studio trigger {seq}"),
                };
                fs.missing.push(miss(reason));
                continue;
            };
            fired_at.insert(host.as_str(), t.fired_studio_ns());
            if let Some(why) = &t.suspect {
                let flag = format!("host `{host}`: {why}");
                if !fs.flags.contains(&flag) {
                    fs.flags.push(flag);
                }
            }
            match rows.get(&(pi, t.local_seq, camera.as_str())) {
                None => fs.missing.push(miss(format!(
                    "no frame stored for host trigger {} (part {})",
                    t.local_seq, parts[pi].part
                ))),
                Some(&ri) => {
                    let flags = FrameFlags(parts[pi].rows[ri].flags);
                    if flags.is_bad() {
                        fs.missing
                            .push(miss(format!("frame flagged bad (flags {:#x})", flags.0)));
                    }
                    fs.frames[ci] = Some((pi, ri));
                }
            }
        }
        if let (Some(lo), Some(hi)) = (fired_at.values().min(), fired_at.values().max()) {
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
        };
        b0.triggers[1].suspect = Some("clock step".into());
        let b1 = PartRows {
            host: "B".into(),
            part: 1,
            rows: vec![row("b0", 0, 0, FrameFlags::CORRUPT.0)],
            triggers: vec![trig(3, 0, -7, 0)],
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
}
