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

pub use parallax_core::time::{host_mono_now_ns, realtime_now_ns};
