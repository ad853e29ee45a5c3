//! Parallax capture library: what a recording is and how it is written and read.
//!
//! * [`record`] — crash-safe session recording (writer, reader, check/repair, manifest, events).
//! * [`frameset`] — the frameset type the capture pipeline emits and the recorder writes.
//!
//! Depends on `parallax-core` only (no async runtime): calibration, reconstruction and export
//! read recordings through [`record::SessionReader`] without going through the binary crate.

pub mod frameset;
pub mod record;

pub use frameset::{CloseReason, FrameTiming, Frameset, Member};
