//! Histogram of frameset skew (spread of the member frames' exposure times on the common clock).
//!
//! Fixed bucket edges from 1 µs (hardware trigger) to 50 ms (free-run at low rates), so
//! histograms from different runs and rigs compare directly and export as a Prometheus histogram.

use serde::Serialize;

/// Upper bucket edges, ns. Spans hardware-trigger jitter (µs) to free-run half periods (ms).
pub const SKEW_BUCKETS_NS: [i64; 16] = [
    1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 200_000, 500_000, 1_000_000, 2_000_000,
    5_000_000, 10_000_000, 16_700_000, 33_400_000, 50_000_000,
];

/// Counts of framesets per skew bucket; the last count is the overflow (> 50 ms).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SkewHistogram {
    /// `counts[i]` = framesets with `SKEW_BUCKETS_NS[i-1] < skew <= SKEW_BUCKETS_NS[i]`;
    /// `counts[16]` = above the last edge.
    pub counts: Vec<u64>,
    /// Sum of all recorded skews, ns (for the mean and Prometheus `_sum`).
    pub sum_ns: i128,
    /// Largest skew recorded, ns.
    pub max_ns: i64,
}

impl Default for SkewHistogram {
    fn default() -> Self {
        SkewHistogram {
            counts: vec![0; SKEW_BUCKETS_NS.len() + 1],
            sum_ns: 0,
            max_ns: 0,
        }
    }
}

impl SkewHistogram {
    /// An empty histogram.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records one frameset's skew (ns, clamped at 0).
    pub fn record(&mut self, skew_ns: i64) {
        let skew_ns = skew_ns.max(0);
        let i = SKEW_BUCKETS_NS
            .iter()
            .position(|&edge| skew_ns <= edge)
            .unwrap_or(SKEW_BUCKETS_NS.len());
        self.counts[i] += 1;
        self.sum_ns += skew_ns as i128;
        self.max_ns = self.max_ns.max(skew_ns);
    }

    /// Number of framesets recorded.
    pub fn count(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Upper edge of the bucket holding quantile `q` in [0, 1], ns; `None` when empty. The
    /// overflow bucket reports the maximum seen.
    pub fn quantile_upper_ns(&self, q: f64) -> Option<i64> {
        let n = self.count();
        if n == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * n as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Some(SKEW_BUCKETS_NS.get(i).copied().unwrap_or(self.max_ns));
            }
        }
        Some(self.max_ns)
    }

    /// Adds another histogram's counts to this one.
    pub fn merge(&mut self, other: &SkewHistogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.sum_ns += other.sum_ns;
        self.max_ns = self.max_ns.max(other.max_ns);
    }

    /// Prometheus text exposition of this histogram under `name` (in seconds).
    pub fn to_prometheus(&self, name: &str, help: &str) -> String {
        let mut out = format!("# HELP {name} {help}\n# TYPE {name} histogram\n");
        let mut cumulative = 0;
        for (i, edge) in SKEW_BUCKETS_NS.iter().enumerate() {
            cumulative += self.counts[i];
            out += &format!(
                "{name}_bucket{{le=\"{}\"}} {cumulative}\n",
                ns_as_secs_text(*edge)
            );
        }
        out += &format!("{name}_bucket{{le=\"+Inf\"}} {}\n", self.count());
        out += &format!("{name}_sum {}\n", self.sum_ns as f64 * 1e-9);
        out += &format!("{name}_count {}\n", self.count());
        out
    }
}

/// Exact decimal seconds for a non-negative ns count (`1000` -> `"0.000001"`), so bucket labels
/// do not carry float noise.
fn ns_as_secs_text(ns: i64) -> String {
    let text = format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000);
    text.trim_end_matches('0').trim_end_matches('.').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_and_quantiles() {
        let mut h = SkewHistogram::new();
        for s in [0, 1_000, 1_001, 40_000, 40_000, 60_000_000] {
            h.record(s);
        }
        assert_eq!(h.count(), 6);
        assert_eq!(
            h.counts[0], 2,
            "0 and 1 µs fall in the first bucket: {:?}",
            h.counts
        );
        assert_eq!(h.counts[1], 1);
        assert_eq!(h.counts[5], 2);
        assert_eq!(h.counts[16], 1);
        assert_eq!(h.quantile_upper_ns(0.5), Some(2_000));
        assert_eq!(h.quantile_upper_ns(0.8), Some(50_000));
        assert_eq!(h.quantile_upper_ns(1.0), Some(60_000_000));
        let text = h.to_prometheus("skew_seconds", "skew");
        assert!(
            text.contains("skew_seconds_bucket{le=\"0.000001\"} 2\n"),
            "{text}"
        );
        assert!(
            text.contains("skew_seconds_bucket{le=\"+Inf\"} 6\n"),
            "{text}"
        );
        assert!(text.contains("skew_seconds_count 6\n"), "{text}");
    }
}
