//! Capture in the composition root: the backend registry (the only place in Parallax that names
//! concrete backends) and simulated recordings through the live pipeline. Grouping, clocks,
//! skew and the pipeline itself live in the `parallax-capture` library, re-exported here so
//! `parallax::capture::…` paths keep working.

pub mod registry;
pub mod simrec;

pub use parallax_capture::{clock, pipeline, skew};

/// Frameset types and grouping (`parallax_capture::frameset` and `parallax_capture::grouper`).
pub mod frameset {
    pub use parallax_capture::frameset::*;
    pub use parallax_capture::grouper::*;
}

pub use clock::{ClockEstimate, ClockTracker};
pub use frameset::{
    CloseReason, FrameTiming, Frameset, GroupEvent, Grouper, GrouperConfig, GrouperStats,
    GroupingMode, Member,
};
pub use skew::SkewHistogram;

pub use parallax_core::time::{host_mono_now_ns, realtime_now_ns};
