//! A part's clock log: how its frames' timestamps map to studio time, for the host parts that
//! have no studio trigger to merge by (free-running or externally triggered cameras) and to
//! judge the spread of those that do.
//!
//! A frame row's `host_mono_ns` is on the rig clock (the host's `CLOCK_MONOTONIC` for real
//! cameras, the simulator's virtual clock for sim rigs). The host agent appends, a few times a
//! second while a part records, one [`ClockRecord`]: the rig clock and the host clock read
//! together, and the host's offset to the studio clock then (`host = studio + offset`). So a
//! rig time `t` is studio time `t + (host − rig) − offset` of the record nearest to it.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::StudioError;

/// Per-part clock log, in the host's session directory.
pub const CLOCK_FILE: &str = "studio-clock.jsonl";
/// Largest clock log read: a record is ~100 bytes at 5 Hz, so 64 MiB is ~37 h.
const MAX_CLOCK_LOG_BYTES: u64 = 64 << 20;
/// A row farther than this from every record of its part is not placed in studio time: the
/// host logs at 5 Hz, so 2 s without a record means the agent was not running then (a crash,
/// a stall), and the offset of then is unknown.
pub const MAX_RECORD_GAP_NS: i64 = 2_000_000_000;

/// One reading of the host's clocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClockRecord {
    /// The rig clock (the clock of the rows' `host_mono_ns`), ns.
    pub rig_ns: i64,
    /// The host clock the studio offset is of, read right after `rig_ns`, ns.
    pub host_ns: i64,
    /// host = studio + offset, ns (the host's estimate then).
    pub offset_ns: i64,
    /// The estimate's error bound, ns.
    pub bound_ns: i64,
}

/// Appends one record (one `write` per line, like the trigger log).
pub fn append_clock(file: &mut std::fs::File, r: &ClockRecord) -> std::io::Result<()> {
    use std::io::Write;
    let mut line = serde_json::to_vec(r).map_err(std::io::Error::other)?;
    line.push(b'\n');
    file.write_all(&line)
}

/// Reads a JSON-lines log: a torn last line (a crash mid-write) is ignored, a bad line before
/// it is an error naming the line.
pub(crate) fn read_jsonl<T: serde::de::DeserializeOwned>(
    path: &Path,
    max_bytes: u64,
) -> Result<Vec<T>, StudioError> {
    let (file, _) = parallax_core::limits::open_regular(path)
        .map_err(|e| StudioError::format(path.display(), e.to_string()))?;
    let bytes = parallax_core::limits::read_bounded(file, path, max_bytes)
        .map_err(|e| StudioError::format(path.display(), e.to_string()))?;
    let complete = match bytes.iter().rposition(|&b| b == b'\n') {
        Some(i) => &bytes[..=i],
        None => &[][..],
    };
    let mut out = Vec::new();
    for (i, line) in complete.split(|&b| b == b'\n').enumerate() {
        if line.is_empty() {
            continue;
        }
        out.push(serde_json::from_slice(line).map_err(|e| {
            StudioError::format(format!("{}:{}", path.display(), i + 1), e.to_string())
        })?);
    }
    Ok(out)
}

/// Reads a clock log.
pub fn read_clock(path: &Path) -> Result<ClockMap, StudioError> {
    Ok(ClockMap::new(read_jsonl(path, MAX_CLOCK_LOG_BYTES)?))
}

/// Rig time → studio time for one part.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ClockMap {
    /// Sorted by `rig_ns`.
    records: Vec<ClockRecord>,
}

impl ClockMap {
    pub fn new(mut records: Vec<ClockRecord>) -> ClockMap {
        records.sort_by_key(|r| r.rig_ns);
        ClockMap { records }
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Studio time of rig time `rig_ns` and its error bound, by the record nearest in rig
    /// time; `None` when no record is within [`MAX_RECORD_GAP_NS`].
    pub fn studio_ns(&self, rig_ns: i64) -> Option<(i64, i64)> {
        let i = self.records.partition_point(|r| r.rig_ns < rig_ns);
        let near = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| self.records.get(j))
            .min_by_key(|r| (r.rig_ns - rig_ns).abs())?;
        if (near.rig_ns - rig_ns).abs() > MAX_RECORD_GAP_NS {
            return None;
        }
        Some((
            rig_ns + (near.host_ns - near.rig_ns) - near.offset_ns,
            near.bound_ns,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_by_the_nearest_record_and_refuses_gaps() {
        // Rig clock 1 s behind the host clock, host 5 ms ahead of the studio; the offset
        // estimate moves to 6 ms at rig time 10 s.
        let rec = |rig_ns: i64, offset_ns: i64| ClockRecord {
            rig_ns,
            host_ns: rig_ns + 1_000_000_000,
            offset_ns,
            bound_ns: 50_000,
        };
        let m = ClockMap::new(vec![rec(10_000_000_000, 6_000_000), rec(0, 5_000_000)]);
        assert_eq!(m.studio_ns(1_000), Some((1_000 + 995_000_000, 50_000)));
        assert_eq!(
            m.studio_ns(9_000_000_000),
            Some((9_000_000_000 + 994_000_000, 50_000))
        );
        assert_eq!(m.studio_ns(-MAX_RECORD_GAP_NS - 1), None);
        assert_eq!(
            m.studio_ns(5_000_000_000),
            None,
            "between records, 5 s off both"
        );
        assert_eq!(ClockMap::default().studio_ns(0), None);

        let dir = std::env::temp_dir().join(format!("pxstudio-clock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(CLOCK_FILE);
        let mut f = std::fs::File::create(&path).unwrap();
        append_clock(&mut f, &rec(0, 5_000_000)).unwrap();
        std::io::Write::write_all(&mut f, b"{\"rig_ns\": 1").unwrap(); // torn
        assert_eq!(
            read_clock(&path).unwrap(),
            ClockMap::new(vec![rec(0, 5_000_000)])
        );
        std::fs::write(&path, b"{}\n").unwrap();
        let e = read_clock(&path).unwrap_err().to_string();
        assert!(e.contains(":1:"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
