//! Timestamps are `i64` nanoseconds; the clock is part of the *name* of every field
//! (`device_ns`, `host_mono_ns`, `realtime_ns`), never implied.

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

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn round_trip() {
        assert_eq!(secs_to_ns(1.5), 1_500_000_000);
        assert_eq!(ns_to_secs(secs_to_ns(-0.25)), -0.25);
    }
}
