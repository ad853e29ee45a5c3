//! Parallax capture library: the live capture pipeline and what a recording is.
//!
//! * [`pipeline`] — camera, trigger, grouping and writer threads joined by bounded queues.
//! * [`devices`] — what the pipeline captures from: a rig's opened backend, trigger and clock.
//! * [`error`] — typed request failures, each with the caller's [`Reaction`].
//! * [`grouper`] — frames from N cameras into framesets (by trigger or by timestamp).
//! * [`clock`] — per-camera device → host clock tracking; [`skew`] — skew histograms.
//! * [`trigger`] — the trigger-box line protocol, a serial transport and the simulated box.
//! * [`sink`] — live events to subscribers' bounded crossbeam queues (no async runtime).
//! * [`record`] — crash-safe session recording (writer, reader, check/repair, manifest, events).
//! * [`frameset`] — the frameset type the pipeline emits and the recorder writes.
//!
//! Depends on `parallax-core` only (no async runtime): calibration, reconstruction and export
//! read recordings through [`record::SessionReader`] without going through the binary crate.
//! The capture seams (`CaptureBackend`, `Camera`, `TriggerSource`) are core's, so simulators
//! and hardware backends implement them without depending on this crate.

pub mod clock;
pub mod devices;
pub mod error;
pub mod frameset;
pub mod grouper;
pub mod pipeline;
pub mod record;
pub mod sink;
pub mod skew;
pub mod trigger;

pub use clock::{ClockEstimate, ClockTracker};
pub use devices::{CaptureRig, RigClock};
pub use error::{PipelineError, Reaction};
pub use frameset::{CloseReason, FrameTiming, Frameset, Member};
pub use grouper::{GroupEvent, Grouper, GrouperConfig, GrouperStats, GroupingMode};
pub use parallax_core::capture::{Camera, CaptureBackend, CaptureError, TriggerSource};
pub use sink::{EventSubscription, LiveEvent, Notice};
pub use skew::SkewHistogram;
