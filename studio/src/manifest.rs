//! The studio manifest: one session across hosts — the trigger schedule and every host's part
//! (a host that rejoins after a crash records a further part). Kept in the engine's key-value
//! store while the session runs and written as `studio.json` into the gathered folder.
//! Each part's triggers are logged by its host in `studio-triggers.jsonl` beside its recording.

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::StudioError;

/// `format` of studio manifests this code writes.
pub const STUDIO_FORMAT: &str = "parallax-studio/1";
/// File of a gathered session holding the studio manifest and the merge report.
pub const STUDIO_FILE: &str = "studio.json";
/// Per-part trigger log, in the host's session directory.
pub const TRIGGERS_FILE: &str = "studio-triggers.jsonl";
/// Largest trigger log read: a record is ~200 bytes, so 64 MiB is ~300k triggers (3 h at 30 Hz).
const MAX_TRIGGER_LOG_BYTES: u64 = 64 << 20;

/// Software triggers scheduled in studio time: trigger `first_seq + k` fires at
/// `t0_studio_ns + k · period_ns`, `k < count`. One message carries the whole schedule, so
/// hosts keep firing while the engine's server is away.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TriggerSchedule {
    pub first_seq: u64,
    pub t0_studio_ns: i64,
    pub period_ns: i64,
    pub count: u64,
}

impl TriggerSchedule {
    /// Studio time of studio trigger `seq`, if the schedule holds it.
    pub fn time_of(&self, seq: u64) -> Option<i64> {
        (seq >= self.first_seq && seq - self.first_seq < self.count)
            .then(|| self.t0_studio_ns + (seq - self.first_seq) as i64 * self.period_ns)
    }

    /// Studio trigger sequence numbers of the schedule.
    pub fn seqs(&self) -> std::ops::Range<u64> {
        self.first_seq..self.first_seq + self.count
    }
}

/// One trigger a host fired for the studio.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TriggerRecord {
    pub studio_seq: u64,
    /// The pipeline's own trigger sequence (`trigger_seq` in the part's `frames.csv`).
    pub local_seq: u64,
    /// When the studio asked for it, studio clock, ns.
    pub studio_ns: i64,
    /// When the host fired it, host clock, ns.
    pub fired_local_ns: i64,
    /// The host's offset estimate used (host = studio + offset), ns.
    pub offset_ns: i64,
    /// Why its timing cannot be trusted (a clock step between the last good estimate and it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub suspect: Option<String>,
}

impl TriggerRecord {
    /// When it fired in studio time, by the host's estimate.
    pub fn fired_studio_ns(&self) -> i64 {
        self.fired_local_ns - self.offset_ns
    }
}

/// Appends one record to a trigger log (one `write` per line, like `frames.csv`).
pub fn append_trigger(file: &mut std::fs::File, r: &TriggerRecord) -> std::io::Result<()> {
    let mut line = serde_json::to_vec(r).map_err(std::io::Error::other)?;
    line.push(b'\n');
    file.write_all(&line)
}

/// Reads a trigger log; a torn last line (a crash mid-write) is ignored, a bad line before it
/// is an error naming the line. Later records for the same studio trigger replace earlier ones
/// (a host marks records suspect by appending them again).
pub fn read_triggers(path: &Path) -> Result<Vec<TriggerRecord>, StudioError> {
    let (file, _) = parallax_core::limits::open_regular(path)
        .map_err(|e| StudioError::format(path.display(), e.to_string()))?;
    let bytes = parallax_core::limits::read_bounded(file, path, MAX_TRIGGER_LOG_BYTES)
        .map_err(|e| StudioError::format(path.display(), e.to_string()))?;
    let complete = match bytes.iter().rposition(|&b| b == b'\n') {
        Some(i) => &bytes[..=i],
        None => &[][..],
    };
    let mut by_seq: std::collections::BTreeMap<u64, TriggerRecord> = Default::default();
    for (i, line) in complete.split(|&b| b == b'\n').enumerate() {
        if line.is_empty() {
            continue;
        }
        let r: TriggerRecord = serde_json::from_slice(line).map_err(|e| {
            StudioError::format(format!("{}:{}", path.display(), i + 1), e.to_string())
        })?;
        by_seq.insert(r.studio_seq, r);
    }
    Ok(by_seq.into_values().collect())
}

/// Why a host was not recording for a while.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Outage {
    /// Studio time of the last sign of life before it, ns.
    pub from_studio_ns: i64,
    /// Studio time it was back (`None`: still away), ns.
    pub to_studio_ns: Option<i64>,
    pub reason: String,
}

/// Lifecycle of one host's part.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PartState {
    Recording,
    Stopped,
    /// The studio stopped hearing from the host while it recorded.
    Lost,
}

/// One host's part of the session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HostPart {
    pub host: String,
    /// 0 for the first, then one more per rejoin.
    pub part: u32,
    pub cameras: Vec<String>,
    /// Session directory on the host.
    pub dir: String,
    pub state: PartState,
    pub framesets_written: u64,
}

/// The session across the studio.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudioManifest {
    pub format: String,
    pub studio_id: String,
    pub session_id: String,
    pub rig_id: String,
    pub schedule: Option<TriggerSchedule>,
    pub parts: Vec<HostPart>,
    /// Per host, when the studio did not hear from it.
    pub outages: std::collections::BTreeMap<String, Vec<Outage>>,
}

impl StudioManifest {
    pub fn new(studio_id: &str, session_id: &str, rig_id: &str) -> Self {
        StudioManifest {
            format: STUDIO_FORMAT.into(),
            studio_id: studio_id.into(),
            session_id: session_id.into(),
            rig_id: rig_id.into(),
            schedule: None,
            parts: Vec::new(),
            outages: Default::default(),
        }
    }

    /// Inserts or replaces the part `(host, part)`.
    pub fn upsert_part(&mut self, p: HostPart) {
        match self
            .parts
            .iter_mut()
            .find(|q| q.host == p.host && q.part == p.part)
        {
            Some(q) => *q = p,
            None => {
                self.parts.push(p);
                self.parts
                    .sort_by(|a, b| (&a.host, a.part).cmp(&(&b.host, b.part)));
            }
        }
    }

    pub fn from_json(bytes: &[u8], where_: &str) -> Result<StudioManifest, StudioError> {
        let m: StudioManifest = serde_json::from_slice(bytes)
            .map_err(|e| StudioError::format(where_, e.to_string()))?;
        if m.format != STUDIO_FORMAT {
            return Err(StudioError::format(
                where_,
                format!("format `{}`, this build reads `{STUDIO_FORMAT}`", m.format),
            ));
        }
        Ok(m)
    }

    pub fn to_json(&self) -> Vec<u8> {
        // A struct of strings, numbers and maps keyed by strings always serialises.
        serde_json::to_vec_pretty(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_and_trigger_log() {
        let s = TriggerSchedule {
            first_seq: 10,
            t0_studio_ns: 1_000,
            period_ns: 100,
            count: 3,
        };
        assert_eq!(s.time_of(12), Some(1_200));
        assert_eq!(s.time_of(13), None);
        assert_eq!(s.time_of(9), None);
        let dir = std::env::temp_dir().join(format!("pxstudio-trig-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(TRIGGERS_FILE);
        let mut f = std::fs::File::create(&path).unwrap();
        let mut r = TriggerRecord {
            studio_seq: 10,
            local_seq: 0,
            studio_ns: 1_000,
            fired_local_ns: 6_000,
            offset_ns: 5_000,
            suspect: None,
        };
        append_trigger(&mut f, &r).unwrap();
        r.suspect = Some("clock step".into());
        append_trigger(&mut f, &r).unwrap();
        f.write_all(b"{\"studio_seq\": 11, \"lo").unwrap(); // torn
        let got = read_triggers(&path).unwrap();
        assert_eq!(got, vec![r.clone()]);
        assert_eq!(got[0].fired_studio_ns(), 1_000);
        std::fs::write(&path, b"garbage\n{}\n").unwrap();
        let e = read_triggers(&path).unwrap_err().to_string();
        assert!(e.contains(":1:"), "{e}");
        let m = StudioManifest::new("s", "x", "r");
        let back = StudioManifest::from_json(&m.to_json(), "t").unwrap();
        assert_eq!(back, m);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
