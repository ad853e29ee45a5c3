//! Capture: grouping frames into framesets, per-camera clock tracking, skew statistics, and the
//! backend registry (the only place in Parallax that names concrete backends).

pub mod clock;
pub mod frameset;
pub mod pipeline;
pub mod registry;
pub mod simrec;
pub mod skew;

pub use clock::{ClockEstimate, ClockTracker};
pub use frameset::{
    CloseReason, FrameTiming, Frameset, GroupEvent, Grouper, GrouperConfig, GrouperStats,
    GroupingMode, Member,
};
pub use skew::SkewHistogram;

/// Host `CLOCK_MONOTONIC` now, ns (the clock `host_mono_ns` fields use). The one reader of the
/// host clock: capture, triggers and every backend stamp frames with it.
// `time_t` / `c_long` are i64 here but i32 on 32-bit targets: the casts are for those.
#[allow(clippy::unnecessary_cast)]
pub fn host_mono_now_ns() -> i64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64
}

/// Wall-clock time now, ns since the Unix epoch (for names and humans, never for sync).
pub fn realtime_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}
