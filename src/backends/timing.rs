//! Backend-independent frame timing: which instant a device timestamp marks and how to move it
//! to mid-exposure, and sequence-number accounting (gaps are drops, restarts are reconnects).
//! Pure functions: unit-tested without hardware, used by the v4l and GenICam backends.

use parallax_core::frame::FrameFlags;

/// V4L2 `V4L2_BUF_FLAG_TIMESTAMP_*` source bits (`videodev2.h`).
pub const V4L2_BUF_FLAG_TSTAMP_SRC_MASK: u32 = 0x0007_0000;
/// Timestamp taken at end of frame (the last byte arrived).
pub const V4L2_BUF_FLAG_TSTAMP_SRC_EOF: u32 = 0x0000_0000;
/// Timestamp taken at start of exposure.
pub const V4L2_BUF_FLAG_TSTAMP_SRC_SOE: u32 = 0x0001_0000;
/// `V4L2_BUF_FLAG_ERROR`: the driver saw an error in this buffer (data may be damaged).
pub const V4L2_BUF_FLAG_ERROR: u32 = 0x0000_0040;

/// Which instant of a frame a device timestamp marks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimestampSource {
    /// Start of exposure of the first row (V4L2 SOE). uvcvideo labels its timestamps SOE
    /// but, without `hwtimestamps=1`, they are the host time of the first USB packet — closer
    /// to start of readout; the daemon's skew estimate absorbs that constant.
    StartOfExposure,
    /// End of frame: the last row was read out (V4L2 EOF, the default).
    EndOfFrame,
    /// Already the middle of the exposure of the middle row (GenICam devices that say so,
    /// the simulator).
    MidExposure,
}

impl TimestampSource {
    /// From V4L2 buffer flags. Unknown source bits are read as EOF, V4L2's default.
    pub fn from_v4l2_flags(flags: u32) -> TimestampSource {
        if flags & V4L2_BUF_FLAG_TSTAMP_SRC_MASK == V4L2_BUF_FLAG_TSTAMP_SRC_SOE {
            TimestampSource::StartOfExposure
        } else {
            TimestampSource::EndOfFrame
        }
    }

    /// The `FrameFlags` bit for a timestamp of this source.
    pub fn frame_flag(self) -> FrameFlags {
        match self {
            TimestampSource::StartOfExposure => FrameFlags::TS_START_OF_EXPOSURE,
            TimestampSource::EndOfFrame => FrameFlags::TS_END_OF_FRAME,
            TimestampSource::MidExposure => FrameFlags::TS_MID_EXPOSURE,
        }
    }
}

/// Moves a timestamp to the middle of the exposure of the image's middle row.
///
/// Rolling-shutter model: row `r` of `R` exposes during `[s + r·Δ, s + r·Δ + exposure]` and is
/// read out at its end, with `readout = R·Δ` (0 for a global shutter). Then
/// * SOE marks `s`, so mid = `ts + exposure/2 + readout/2`;
/// * EOF marks the last row's readout `s + readout + exposure`, so mid = `ts − exposure/2 −
///   readout/2`.
///
/// `exposure_ns` and `readout_ns` must be ≥ 0 (negative values are clamped to 0).
pub fn mid_exposure_ns(ts_ns: i64, src: TimestampSource, exposure_ns: i64, readout_ns: i64) -> i64 {
    let half = (exposure_ns.max(0) + readout_ns.max(0)) / 2;
    match src {
        TimestampSource::StartOfExposure => ts_ns.saturating_add(half),
        TimestampSource::EndOfFrame => ts_ns.saturating_sub(half),
        TimestampSource::MidExposure => ts_ns,
    }
}

/// What one sequence number said.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SeqStep {
    /// Frames missing just before this one.
    pub dropped: u64,
    /// The counter went back (stream restarted): this frame starts a new run.
    pub restarted: bool,
    /// Same number as the previous frame (the driver repeated a buffer).
    pub duplicate: bool,
    /// Monotonic 64-bit sequence across counter wraps and restarts (never repeats, gaps kept).
    pub sequence: u64,
}

/// Counts drops from gaps in a device's frame counter (V4L2 `sequence`: 32 bits; GenICam
/// `frame_id`: 64 bits on GEV 2, see [`SequenceTracker::with_bits`]), flagged frames, restarts.
#[derive(Clone, Debug)]
pub struct SequenceTracker {
    /// Counter width mask (`u32::MAX` for V4L2).
    mask: u64,
    last: Option<u64>,
    /// 64-bit sequence of the last frame.
    last_sequence: u64,
    /// Frames seen.
    pub frames: u64,
    /// Frames missing (sum of gaps).
    pub dropped: u64,
    /// Frames the device flagged as damaged.
    pub errors: u64,
    /// Counter restarts.
    pub restarts: u64,
}

impl Default for SequenceTracker {
    /// A tracker for a 32-bit counter (V4L2).
    fn default() -> Self {
        SequenceTracker::with_bits(32)
    }
}

impl SequenceTracker {
    /// A tracker for a counter of `bits` bits (1..=64) that wraps to 0.
    pub fn with_bits(bits: u32) -> SequenceTracker {
        let bits = bits.clamp(1, 64);
        SequenceTracker {
            mask: if bits == 64 {
                u64::MAX
            } else {
                (1u64 << bits) - 1
            },
            last: None,
            last_sequence: 0,
            frames: 0,
            dropped: 0,
            errors: 0,
            restarts: 0,
        }
    }

    /// Accounts the frame with device counter `seq`; `error` when the device flagged it.
    /// A forward jump of half the counter range or more is taken as the counter going back (a
    /// restart): no device drops that many frames in a row.
    pub fn observe(&mut self, seq: u64, error: bool) -> SeqStep {
        let seq = seq & self.mask;
        self.frames += 1;
        if error {
            self.errors += 1;
        }
        let Some(last) = self.last else {
            self.last = Some(seq);
            self.last_sequence = seq;
            return SeqStep {
                sequence: self.last_sequence,
                ..SeqStep::default()
            };
        };
        self.last = Some(seq);
        let step = seq.wrapping_sub(last) & self.mask;
        if step == 0 {
            return SeqStep {
                duplicate: true,
                sequence: self.last_sequence,
                ..SeqStep::default()
            };
        }
        if step > self.mask / 2 {
            self.restarts += 1;
            self.last_sequence += 1;
            return SeqStep {
                restarted: true,
                sequence: self.last_sequence,
                ..SeqStep::default()
            };
        }
        let dropped = step - 1;
        self.dropped += dropped;
        self.last_sequence += step;
        SeqStep {
            dropped,
            sequence: self.last_sequence,
            ..SeqStep::default()
        }
    }

    /// Forgets the last counter value (after STREAMOFF/STREAMON), keeping the counts and the
    /// 64-bit sequence running.
    pub fn restart(&mut self) {
        if self.last.take().is_some() {
            self.last_sequence += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mid_exposure_from_soe_and_eof_agree() {
        // Truth: first row starts exposing at 1_000_000 ns, 8 ms exposure, 20 ms readout.
        let (s, e, r) = (1_000_000i64, 8_000_000i64, 20_000_000i64);
        let mid_truth = s + r / 2 + e / 2;
        let soe = mid_exposure_ns(s, TimestampSource::StartOfExposure, e, r);
        let eof = mid_exposure_ns(s + r + e, TimestampSource::EndOfFrame, e, r);
        assert_eq!(soe, mid_truth);
        assert_eq!(eof, mid_truth);
        assert_eq!(
            mid_exposure_ns(mid_truth, TimestampSource::MidExposure, e, r),
            mid_truth
        );
        // Global shutter: half the exposure.
        assert_eq!(
            mid_exposure_ns(s, TimestampSource::StartOfExposure, e, 0),
            s + e / 2
        );
        // Negative durations are clamped, not added.
        assert_eq!(mid_exposure_ns(s, TimestampSource::EndOfFrame, -5, -5), s);
    }

    #[test]
    fn v4l2_source_bits() {
        assert_eq!(
            TimestampSource::from_v4l2_flags(0x0001_2001),
            TimestampSource::StartOfExposure
        );
        assert_eq!(
            TimestampSource::from_v4l2_flags(0x2001),
            TimestampSource::EndOfFrame
        );
        assert_eq!(
            TimestampSource::StartOfExposure.frame_flag(),
            FrameFlags::TS_START_OF_EXPOSURE
        );
    }

    #[test]
    fn gaps_restarts_duplicates_and_wrap() {
        let mut t = SequenceTracker::default();
        let steps: Vec<SeqStep> = [10u64, 11, 14, 14, 15, 2, 3]
            .iter()
            .map(|&s| t.observe(s, s == 15))
            .collect();
        let dropped: Vec<u64> = steps.iter().map(|s| s.dropped).collect();
        assert_eq!(dropped, [0, 0, 2, 0, 0, 0, 0]);
        assert!(steps[3].duplicate && steps[5].restarted);
        let seq: Vec<u64> = steps.iter().map(|s| s.sequence).collect();
        assert_eq!(seq, [10, 11, 14, 14, 15, 16, 17]);
        assert_eq!((t.frames, t.dropped, t.errors, t.restarts), (7, 2, 1, 1));

        let mut w = SequenceTracker::default();
        w.observe(u32::MAX as u64 - 1, false);
        let a = w.observe(u32::MAX as u64, false);
        let b = w.observe(1, false); // 0 was dropped across the wrap
        assert_eq!((a.dropped, b.dropped, b.restarted), (0, 1, false));
        assert_eq!(b.sequence, u32::MAX as u64 + 2);

        // A 16-bit counter (GEV 1 block id) wraps at 65535.
        let mut g = SequenceTracker::with_bits(16);
        g.observe(65534, false);
        let c = g.observe(2, false);
        assert_eq!((c.dropped, c.restarted), (3, false));
        let mut l = SequenceTracker::with_bits(64);
        l.observe(5, false);
        assert_eq!(l.observe(9, false).dropped, 3);
    }
}
