//! A host clock's offset to the studio clock from request/reply round trips over the engine
//! (Cristian's method with NTP's minimum-delay filter), and detection of clock steps.
//!
//! A round trip reads the local clock at send (`local_send_ns`), the studio clock once when it
//! answers (`remote_ns`) and the local clock again on receipt (`local_recv_ns`). If the two
//! legs take equally long the studio read happened at the local midpoint, so
//! `offset = midpoint − remote` (local = studio + offset), wrong by at most half the round
//! trip. Of the last [`WINDOW`] samples the one with the shortest round trip has the tightest
//! bound and gives the estimate.
//!
//! Where PTP (ptp4l/phc2sys) disciplines the host clocks, [`crate::ptp`] turns what `pmc`
//! reports into an offset with a µs bound and feeds it to the same estimator as one more
//! exchange; round trips alone are the fallback where there is no common grandmaster.

use serde::{Deserialize, Serialize};

/// Samples the estimate is taken from: at one sample per [`crate`] user's ping period (tens of
/// ms) a window of 16 spans under a second, so a drift of 100 ppm moves the offset < 0.1 ms
/// inside it, and 16 draws catch one fast round trip even on a loaded host.
pub const WINDOW: usize = 16;
/// Samples after start or a step before the estimate is called settled: a quarter window gives
/// the minimum filter a few draws.
pub const SETTLE_SAMPLES: usize = 4;
/// Smallest clock step reported. A host stepped by 5 ms must be seen; loopback and LAN round
/// trips (tens to hundreds of µs) bound a sample's error far below 1 ms, so a 1 ms jump beyond
/// that bound is no measurement noise.
pub const STEP_MIN_NS: i64 = 1_000_000;
/// Consecutive samples beyond the bound that confirm a step: one is a sample delayed on one leg
/// only (which the bound already covers, but a host pausing between its two clock reads is not
/// covered); two in a row at the same new offset are a step.
pub const STEP_CONFIRM: usize = 2;

/// One request/reply exchange.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RoundTrip {
    pub local_send_ns: i64,
    pub remote_ns: i64,
    pub local_recv_ns: i64,
}

impl RoundTrip {
    /// Round-trip time, ns (negative when the local clock stepped back during the exchange).
    pub fn delay_ns(&self) -> i64 {
        self.local_recv_ns - self.local_send_ns
    }

    /// local − remote at the studio read, assuming symmetric legs.
    pub fn offset_ns(&self) -> i64 {
        self.local_send_ns + self.delay_ns() / 2 - self.remote_ns
    }
}

/// A detected step of the local clock against the studio clock.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClockStep {
    /// New offset − old offset, ns.
    pub step_ns: i64,
    /// Local time of the last sample that still agreed with the old offset: the step happened
    /// after it, so anything timed by the local clock since then is suspect.
    pub after_local_ns: i64,
    /// Local time of the sample that confirmed it.
    pub detected_local_ns: i64,
}

/// What the estimator says now.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClockEstimate {
    /// local = studio + offset, ns.
    pub offset_ns: i64,
    /// Bound on the offset's error: half the best round trip in the window, ns.
    pub bound_ns: i64,
    /// Samples since start or the last step.
    pub samples: usize,
    /// Enough samples since start or the last step ([`SETTLE_SAMPLES`]).
    pub settled: bool,
    /// Steps seen so far.
    pub steps: usize,
}

/// The offset estimator of one host.
#[derive(Clone, Debug, Default)]
pub struct OffsetEstimator {
    window: Vec<RoundTrip>,
    /// Samples beyond the bound, waiting for confirmation.
    outliers: Vec<RoundTrip>,
    since_step: usize,
    steps: Vec<ClockStep>,
}

impl OffsetEstimator {
    pub fn new() -> Self {
        Self::default()
    }

    fn best(samples: &[RoundTrip]) -> Option<RoundTrip> {
        samples.iter().copied().min_by_key(|s| s.delay_ns())
    }

    /// Adds one exchange. Returns the step it confirmed, if any. Exchanges with a negative
    /// round trip (the clock stepped back mid-exchange) are dropped.
    pub fn add(&mut self, s: RoundTrip) -> Option<ClockStep> {
        if s.delay_ns() < 0 {
            return None;
        }
        let Some(best) = Self::best(&self.window) else {
            self.window.push(s);
            self.since_step = 1;
            return None;
        };
        let bound = best.delay_ns() / 2 + s.delay_ns() / 2 + STEP_MIN_NS;
        if (s.offset_ns() - best.offset_ns()).abs() <= bound {
            self.outliers.clear();
            self.push(s);
            return None;
        }
        self.outliers.push(s);
        let agree = self.outliers.windows(2).all(|w| {
            (w[0].offset_ns() - w[1].offset_ns()).abs()
                <= w[0].delay_ns() / 2 + w[1].delay_ns() / 2 + STEP_MIN_NS
        });
        if !agree {
            // Two outliers that disagree with each other: keep only the newest.
            self.outliers.drain(..self.outliers.len() - 1);
            return None;
        }
        if self.outliers.len() < STEP_CONFIRM {
            return None;
        }
        let fresh = std::mem::take(&mut self.outliers);
        let new_best = Self::best(&fresh).unwrap_or(s);
        // The step happened after the last sample that rules the new offset out. A slow
        // sample (half its round trip wider than the step) agrees with both offsets: it may
        // have been taken after the step (a loaded host's round trips stretch to many ms), so
        // it does not place the step; with none that rules it out, the step may be as old as
        // the window.
        let after_local_ns = self
            .window
            .iter()
            .filter(|w| {
                (w.offset_ns() - new_best.offset_ns()).abs()
                    > w.delay_ns() / 2 + new_best.delay_ns() / 2
            })
            .map(|w| w.local_recv_ns)
            .max()
            .or_else(|| self.window.iter().map(|w| w.local_send_ns).min())
            .unwrap_or(s.local_send_ns);
        let step = ClockStep {
            step_ns: new_best.offset_ns() - best.offset_ns(),
            after_local_ns,
            detected_local_ns: s.local_recv_ns,
        };
        self.window = fresh;
        self.since_step = self.window.len();
        self.steps.push(step);
        Some(step)
    }

    fn push(&mut self, s: RoundTrip) {
        self.window.push(s);
        if self.window.len() > WINDOW {
            self.window.remove(0);
        }
        self.since_step += 1;
    }

    /// The current estimate; `None` before the first sample.
    pub fn estimate(&self) -> Option<ClockEstimate> {
        let best = Self::best(&self.window)?;
        Some(ClockEstimate {
            offset_ns: best.offset_ns(),
            bound_ns: best.delay_ns() / 2,
            samples: self.since_step,
            settled: self.since_step >= SETTLE_SAMPLES,
            steps: self.steps.len(),
        })
    }

    /// Every step detected, oldest first.
    pub fn steps(&self) -> &[ClockStep] {
        &self.steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_core::Rng;

    /// Exchanges against a studio clock with local = studio + `offset(t)`, legs of 20..20+jitter µs.
    fn exchange(rng: &mut Rng, studio_ns: i64, offset_ns: i64, jitter_us: f64) -> RoundTrip {
        let up = 20_000 + (rng.uniform() * jitter_us * 1e3) as i64;
        let down = 20_000 + (rng.uniform() * jitter_us * 1e3) as i64;
        RoundTrip {
            local_send_ns: studio_ns - up + offset_ns,
            remote_ns: studio_ns,
            local_recv_ns: studio_ns + down + offset_ns,
        }
    }

    #[test]
    fn estimates_within_half_the_best_round_trip() {
        let mut rng = Rng::new(7);
        let offset = -3_217_000_123;
        let mut e = OffsetEstimator::new();
        for k in 0..40 {
            assert!(e
                .add(exchange(&mut rng, k * 50_000_000, offset, 400.0))
                .is_none());
        }
        let est = e.estimate().unwrap();
        let err = (est.offset_ns - offset).abs();
        assert!(
            est.settled && err <= est.bound_ns,
            "err {err} bound {}",
            est.bound_ns
        );
        // The minimum filter beats the mean half round trip (20 µs legs + 200 µs mean jitter each).
        assert!(est.bound_ns < 220_000, "bound {}", est.bound_ns);
    }

    #[test]
    fn detects_a_5ms_step_and_settles_on_the_new_offset() {
        let mut rng = Rng::new(11);
        let mut e = OffsetEstimator::new();
        let mut steps = Vec::new();
        for k in 0..60i64 {
            let offset = if k < 30 { 1_000_000 } else { 6_000_000 };
            if let Some(s) = e.add(exchange(&mut rng, k * 50_000_000, offset, 300.0)) {
                steps.push((k, s));
            }
        }
        assert_eq!(steps.len(), 1, "{steps:?}");
        let (k, s) = steps[0];
        assert_eq!(k, 30 + STEP_CONFIRM as i64 - 1);
        assert!((s.step_ns - 5_000_000).abs() < 400_000, "{s:?}");
        // The step is placed after the last pre-step sample.
        assert!(s.after_local_ns < 30 * 50_000_000 + 1_000_000, "{s:?}");
        let est = e.estimate().unwrap();
        assert!(
            est.settled && (est.offset_ns - 6_000_000).abs() <= est.bound_ns,
            "{est:?}"
        );
    }

    /// Under load a round trip can take longer than twice the step: such a sample, taken
    /// after the step, still agrees with the old offset within its bound and joins the
    /// window. It must not move the step's "after" past triggers timed since the step
    /// (their frames would merge unflagged).
    #[test]
    fn a_slow_sample_after_the_step_does_not_hide_it() {
        let mut rng = Rng::new(5);
        let mut e = OffsetEstimator::new();
        let mut steps = Vec::new();
        for k in 0..40i64 {
            let offset = if k < 30 { 1_000_000 } else { 6_000_000 };
            let mut s = exchange(&mut rng, k * 50_000_000, offset, 100.0);
            if k == 30 {
                // 12 ms round trip: bound 6 ms + 1 ms, wider than the 5 ms step.
                s.local_send_ns -= 6_000_000;
                s.local_recv_ns += 6_000_000;
            }
            if let Some(st) = e.add(s) {
                steps.push((k, st));
            }
        }
        assert_eq!(steps.len(), 1, "{steps:?}");
        let (k, st) = steps[0];
        assert_eq!(k, 32, "the slow sample agreed; two tight ones confirm");
        // Sample 29 (local ≈ 29·50 ms + 1 ms) is the last that rules the new offset out.
        let last_good_recv = 29 * 50_000_000 + 1_000_000 + 200_000;
        assert!(
            st.after_local_ns <= last_good_recv,
            "after_local_ns {} > sample 29's receipt {last_good_recv}: triggers timed between \
             the step and the slow sample would go unflagged",
            st.after_local_ns
        );
        assert!(st.after_local_ns >= 29 * 50_000_000, "{st:?}");
    }

    #[test]
    fn single_slow_or_wild_samples_are_no_step() {
        let mut rng = Rng::new(3);
        let mut e = OffsetEstimator::new();
        for k in 0..50i64 {
            let mut s = exchange(&mut rng, k * 50_000_000, 0, 200.0);
            if k % 10 == 5 {
                // One host pause between reads: looks like a 9 ms offset once.
                s.local_recv_ns += 18_000_000;
                s.local_send_ns += 18_000_000;
            }
            if k == 20 {
                s.local_recv_ns = s.local_send_ns - 1; // clock went back mid-exchange
            }
            assert!(e.add(s).is_none(), "sample {k}");
        }
        assert!(e.estimate().unwrap().offset_ns.abs() < 200_000);
    }
}
