//! Timestamps are `i64` nanoseconds; the clock is part of the *name* of every field
//! (`device_ns`, `host_mono_ns`, `realtime_ns`), never implied. The host clock readers are here so
//! capture, recording, triggers and every backend stamp with the same two functions.

/// Nanoseconds per second.
pub const NS_PER_SEC: i64 = 1_000_000_000;

/// Converts seconds (f64) to integer nanoseconds, rounding to nearest.
pub fn secs_to_ns(secs: f64) -> i64 {
    (secs * NS_PER_SEC as f64).round() as i64
}

/// Converts integer nanoseconds to seconds.
pub fn ns_to_secs(ns: i64) -> f64 {
    ns as f64 / NS_PER_SEC as f64
}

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

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn round_trip() {
        assert_eq!(secs_to_ns(1.5), 1_500_000_000);
        assert_eq!(ns_to_secs(secs_to_ns(-0.25)), -0.25);
    }
}
