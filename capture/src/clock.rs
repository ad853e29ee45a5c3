//! Online estimate of one camera's clock against a reference clock (host monotonic time, or the
//! host time at which a trigger fired).
//!
//! Model: `ref_ns = device_ns + offset_ns + drift_ns_per_s * (device_ns - origin_device_ns) / 1e9`.
//! The two unknowns (offset at the origin, drift) are fitted by recursive least squares with a
//! forgetting factor, so a slowly changing drift (temperature) is followed. The origin is moved to
//! the newest sample before every update, which keeps the regression well conditioned over hours
//! (the regressor would otherwise grow to 1e12 ns while the window spans a minute) and makes the
//! state read directly as "offset now, drift now".
//!
//! Host timestamps taken at dequeue carry a positive, variable latency; a constant part of it
//! ends up in the offset (the mapping then points at "when the host would have seen it"), and the
//! spikes are rejected by an innovation gate. A run of rejected samples means the device clock
//! jumped (reconnect, reset): the tracker restarts.

use serde::Serialize;

/// Forgetting factor: effective memory of `1 / (1 - λ)` = 4000 samples, about 2 minutes at
/// 30 fps. Long enough that 1 ms host jitter gives a drift error far below 1 ppm, short enough
/// to follow thermal drift changes.
const FORGETTING: f64 = 1.0 - 1.0 / 4000.0;

/// Prior standard deviation of the residual offset after the first sample seeds it (ns). The
/// first sample sets the offset exactly up to its jitter; 100 ms covers any host latency.
const PRIOR_OFFSET_SIGMA_NS: f64 = 1e8;

/// Prior standard deviation of the drift (ns per second). Crystal oscillators are within
/// ±100 ppm; 1000 ppm leaves a factor 10.
const PRIOR_DRIFT_SIGMA_NS_PER_S: f64 = 1e6;

/// Nominal measurement noise (ns). The least-squares solution does not depend on it (only on
/// the prior's weight relative to the data); it keeps the covariance `P`, stored in units of
/// this variance, near 1 so the update does not cancel catastrophically in f64.
const NOMINAL_NOISE_NS: f64 = 1e5;

/// Samples before the innovation gate is applied: the noise estimate needs a few to settle.
const GATE_WARMUP_SAMPLES: u64 = 30;

/// Innovations beyond this many standard deviations are rejected (scheduler spikes on host
/// timestamps). 5 sigma rejects almost nothing from Gaussian or uniform jitter.
const GATE_SIGMAS: f64 = 5.0;

/// Innovations below this are never rejected (ns): a noise estimate that has collapsed on a very
/// clean clock must not reject a 20 µs blip as an outlier.
const GATE_FLOOR_NS: f64 = 50_000.0;

/// This many rejected samples in a row means the clock stepped, not that samples are noisy.
const MAX_CONSECUTIVE_REJECTS: u32 = 20;

/// Samples before [`ClockTracker::is_ready`] says the mapping can be used for grouping.
pub const READY_SAMPLES: u64 = 10;

/// What a sample did to the tracker.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleOutcome {
    /// Used in the fit.
    Accepted,
    /// Rejected by the innovation gate (an outlier).
    Rejected,
    /// Too many rejections in a row: the tracker restarted from this sample.
    Reset,
}

/// A snapshot of the estimate, for `/status` and the manifest.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ClockEstimate {
    /// `ref_ns - device_ns` at `origin_device_ns`, ns.
    pub offset_ns: i64,
    /// Rate at which `ref - device` changes per second of device time, ns/s.
    pub drift_ns_per_s: f64,
    /// How much faster the device clock runs than the reference, ppm (positive = fast).
    pub device_fast_ppm: f64,
    /// RMS of recent accepted residuals, ns.
    pub residual_rms_ns: f64,
    /// Samples used since the last reset.
    pub samples: u64,
    /// Samples rejected as outliers since the last reset.
    pub rejected: u64,
    /// Times the tracker restarted after a clock step.
    pub resets: u64,
}

/// Online `device -> reference` clock mapping for one camera.
#[derive(Clone, Debug, Default)]
pub struct ClockTracker {
    /// Integer part of the offset, fixed by the first sample (keeps f64 residuals small).
    base_offset_ns: i64,
    /// Device time the state refers to.
    origin_device_ns: i64,
    /// Residual offset at the origin, ns (on top of `base_offset_ns`).
    offset_resid_ns: f64,
    drift_ns_per_s: f64,
    /// Covariance of (offset_resid, drift) divided by `NOMINAL_NOISE_NS²`, row-major 2x2.
    p: [f64; 4],
    /// Exponentially weighted mean squared innovation (ns²).
    noise_var: f64,
    samples: u64,
    rejected: u64,
    consecutive_rejects: u32,
    resets: u64,
}

impl ClockTracker {
    /// An empty tracker; the first sample seeds it.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets everything (device reconnected with a new clock), keeping the reset count.
    pub fn reset(&mut self) {
        let resets = self.resets + 1;
        *self = Self::default();
        self.resets = resets;
    }

    /// Whether enough samples are in for [`Self::to_ref`] to be trusted.
    pub fn is_ready(&self) -> bool {
        self.samples >= READY_SAMPLES
    }

    /// Feeds one pair: the device timestamp of a frame and the reference time of the same event.
    pub fn add_sample(&mut self, device_ns: i64, ref_ns: i64) -> SampleOutcome {
        if self.samples == 0 {
            self.seed(device_ns, ref_ns);
            return SampleOutcome::Accepted;
        }
        // Move the origin to this sample: offset' = offset + drift * du, P' = T P Tᵀ.
        let du_s = (device_ns - self.origin_device_ns) as f64 * 1e-9;
        self.offset_resid_ns += self.drift_ns_per_s * du_s;
        let [p00, p01, p10, p11] = self.p;
        let q01 = p01 + du_s * p11;
        let q00 = p00 + du_s * p10 + du_s * q01;
        let q10 = p10 + du_s * p11;
        self.p = [q00, q01, q10, p11];
        self.origin_device_ns = device_ns;

        // Regressor at the origin is x = [1, 0].
        let y = (ref_ns - device_ns - self.base_offset_ns) as f64;
        let innovation = y - self.offset_resid_ns;
        let predicted_var = self.p[0] * NOMINAL_NOISE_NS * NOMINAL_NOISE_NS + self.noise_var;
        if self.samples >= GATE_WARMUP_SAMPLES {
            let gate = (GATE_SIGMAS * predicted_var.max(0.0).sqrt()).max(GATE_FLOOR_NS);
            if innovation.abs() > gate {
                self.rejected += 1;
                self.consecutive_rejects += 1;
                if self.consecutive_rejects > MAX_CONSECUTIVE_REJECTS {
                    self.reset();
                    self.seed(device_ns, ref_ns);
                    return SampleOutcome::Reset;
                }
                return SampleOutcome::Rejected;
            }
        }
        self.consecutive_rejects = 0;

        let lambda = FORGETTING;
        let denom = lambda + self.p[0];
        let k0 = self.p[0] / denom;
        let k1 = self.p[2] / denom;
        self.offset_resid_ns += k0 * innovation;
        self.drift_ns_per_s += k1 * innovation;
        // P = (P - k xᵀ P) / λ with x = [1, 0]: xᵀP is P's first row.
        let [p00, p01, p10, p11] = self.p;
        self.p = [
            (p00 - k0 * p00) / lambda,
            (p01 - k0 * p01) / lambda,
            (p10 - k1 * p00) / lambda,
            (p11 - k1 * p01) / lambda,
        ];
        let w = 1.0 - lambda;
        self.noise_var = if self.samples < GATE_WARMUP_SAMPLES {
            // Plain mean while warming up: an EWMA would be dominated by its first values.
            (self.noise_var * (self.samples - 1) as f64 + innovation * innovation)
                / self.samples as f64
        } else {
            (1.0 - w) * self.noise_var + w * innovation * innovation
        };
        self.samples += 1;
        SampleOutcome::Accepted
    }

    fn seed(&mut self, device_ns: i64, ref_ns: i64) {
        self.base_offset_ns = ref_ns - device_ns;
        self.origin_device_ns = device_ns;
        self.offset_resid_ns = 0.0;
        self.drift_ns_per_s = 0.0;
        let r = NOMINAL_NOISE_NS * NOMINAL_NOISE_NS;
        self.p = [
            PRIOR_OFFSET_SIGMA_NS * PRIOR_OFFSET_SIGMA_NS / r,
            0.0,
            0.0,
            PRIOR_DRIFT_SIGMA_NS_PER_S * PRIOR_DRIFT_SIGMA_NS_PER_S / r,
        ];
        self.noise_var = 0.0;
        self.samples = 1;
        self.consecutive_rejects = 0;
    }

    /// Maps a device timestamp to the reference clock. `None` before the first sample.
    pub fn to_ref(&self, device_ns: i64) -> Option<i64> {
        if self.samples == 0 {
            return None;
        }
        let du_s = (device_ns - self.origin_device_ns) as f64 * 1e-9;
        let resid = self.offset_resid_ns + self.drift_ns_per_s * du_s;
        Some(device_ns + self.base_offset_ns + resid.round() as i64)
    }

    /// The current estimate; `None` before the first sample.
    pub fn estimate(&self) -> Option<ClockEstimate> {
        if self.samples == 0 {
            return None;
        }
        // d(ref)/d(device) = 1 + drift/1e9; the device runs fast by 1/slope - 1.
        let slope = 1.0 + self.drift_ns_per_s * 1e-9;
        Some(ClockEstimate {
            offset_ns: self.base_offset_ns + self.offset_resid_ns.round() as i64,
            drift_ns_per_s: self.drift_ns_per_s,
            device_fast_ppm: (1.0 / slope - 1.0) * 1e6,
            residual_rms_ns: self.noise_var.max(0.0).sqrt(),
            samples: self.samples,
            rejected: self.rejected,
            resets: self.resets,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_core::Rng;

    /// A device clock `fast_ppm` fast with an offset, sampled at 30 fps against a reference
    /// with uniform jitter of `jitter_ns` peak-to-peak and rare large spikes.
    fn run(
        fast_ppm: f64,
        jitter_ns: f64,
        minutes: f64,
        seed: u64,
    ) -> (ClockTracker, Vec<(i64, i64)>) {
        let mut rng = Rng::new(seed);
        let mut tracker = ClockTracker::new();
        let period_ns = 1e9 / 30.0;
        let n = (minutes * 60.0 * 30.0) as usize;
        let device_offset_ns = 123_456_789_000i64;
        let mut truth = Vec::new();
        for i in 0..n {
            let t_ref = 5_000_000_000.0 + i as f64 * period_ns;
            let device_ns = device_offset_ns + (t_ref * (1.0 + fast_ppm * 1e-6)).round() as i64;
            let mut ref_ns = t_ref + rng.uniform() * jitter_ns;
            if i % 500 == 499 {
                ref_ns += 20e6; // 20 ms scheduler spike
            }
            tracker.add_sample(device_ns, ref_ns.round() as i64);
            truth.push((device_ns, t_ref.round() as i64));
        }
        (tracker, truth)
    }

    #[test]
    fn tracks_50_ppm_over_ten_minutes() {
        let jitter_ns = 1e6;
        let (tracker, truth) = run(50.0, jitter_ns, 10.0, 7);
        let est = tracker.estimate().unwrap();
        /// 1 ms uniform jitter over a 4000-sample window gives a slope error near 0.05 ppm
        /// (measured 0.001-0.08 along the run); 3x margin.
        const DRIFT_TOL_PPM: f64 = 0.25;
        let d = (est.device_fast_ppm - 50.0).abs();
        assert!(
            d <= DRIFT_TOL_PPM,
            "drift: ours={} ref=50 |d|={d} tol={DRIFT_TOL_PPM}",
            est.device_fast_ppm
        );
        // The mapping must point at the true time plus the mean latency (jitter/2).
        let (device_ns, t_ref) = *truth.last().unwrap();
        let mapped = tracker.to_ref(device_ns).unwrap();
        let err = (mapped - t_ref) as f64 - jitter_ns / 2.0;
        /// Offset error: σ(uniform 1 ms) / √window ≈ 5 µs; 4x margin.
        const OFFSET_TOL_NS: f64 = 20_000.0;
        assert!(
            err.abs() <= OFFSET_TOL_NS,
            "offset: err={err} ns tol={OFFSET_TOL_NS}"
        );
        assert!(est.rejected >= 30, "spikes rejected: {}", est.rejected);
        assert_eq!(est.resets, 0);
    }

    #[test]
    fn tracks_slow_device_and_clean_reference() {
        let (tracker, truth) = run(-80.0, 2_000.0, 3.0, 1);
        let est = tracker.estimate().unwrap();
        const DRIFT_TOL_PPM: f64 = 0.01;
        let d = (est.device_fast_ppm + 80.0).abs();
        assert!(
            d <= DRIFT_TOL_PPM,
            "drift: ours={} ref=-80 |d|={d} tol={DRIFT_TOL_PPM}",
            est.device_fast_ppm
        );
        let (device_ns, t_ref) = truth[truth.len() / 2];
        let err = (tracker.to_ref(device_ns).unwrap() - t_ref) as f64 - 1_000.0;
        /// Mid-run the forgetting window has moved on, so the extrapolation error includes
        /// the drift error times 90 s; 0.01 ppm * 90 s = 0.9 µs, plus jitter.
        const MID_TOL_NS: f64 = 5_000.0;
        assert!(
            err.abs() <= MID_TOL_NS,
            "mid-run err={err} tol={MID_TOL_NS}"
        );
    }

    #[test]
    fn restarts_after_clock_step() {
        let mut tracker = ClockTracker::new();
        let period = 33_333_333i64;
        for i in 0..200 {
            tracker.add_sample(i * period, 1_000_000 + i * period);
        }
        // Device clock restarts at zero (reconnect without telling us).
        let mut outcomes = Vec::new();
        for i in 0..100 {
            outcomes.push(tracker.add_sample(i * period, 1_000_000 + (200 + i) * period));
        }
        assert!(
            outcomes.contains(&SampleOutcome::Reset),
            "no reset: {outcomes:?}"
        );
        let mapped = tracker.to_ref(99 * period).unwrap();
        let want = 1_000_000 + 299 * period;
        assert!(
            (mapped - want).abs() <= 1_000,
            "after reset: ours={mapped} ref={want}"
        );
    }
}
