//! The simulated capture backend: the core capture traits on a deterministic virtual clock.
//!
//! `SimBackend::from_rig(&rig)` turns every `backend = "sim"` camera of a rig file into a
//! simulated device with the rig's `[sim]` truth (clock offset and drift, trigger latency and
//! jitter, host latency, drops, bursts, corruption, unplug schedule). Nothing sleeps: time
//! only moves when the trigger fires (one trigger period per `fire`), when a camera waits for
//! a frame that will arrive (`next_frame` advances the clock to its arrival), or when the
//! caller calls [`SimBackend::advance_ns`]. The timing model is documented in `world.rs`.
//!
//! Pixels come from a [`FrameSource`]; [`TestPattern`] is the built-in one.

mod backend;
mod source;
mod world;

pub use backend::{SimBackend, SimCameraHandle, SimError, SimTrigger};
pub use source::{FrameSource, RenderRequest, TestPattern};
pub use world::REALTIME_EPOCH_NS;
