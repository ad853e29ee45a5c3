//! What the pipeline captures from: a rig's devices opened through their backend, and the clock
//! their frames are stamped on. The root crate's backend registry (`parallax::capture::registry`,
//! the only place that names concrete backends) builds a [`CaptureRig`]; the pipeline sees only
//! the core capture traits ([`CaptureBackend`], [`Camera`](parallax_core::capture::Camera),
//! [`TriggerSource`]).

use std::sync::Arc;

use parallax_core::capture::{CaptureBackend, TriggerSource};
use parallax_core::time::host_mono_now_ns;

/// Which clock frames' `host_mono_ns` are on, and who moves it.
#[derive(Clone)]
pub enum RigClock {
    /// Real host `CLOCK_MONOTONIC`; cameras block in `next_frame`.
    Host,
    /// A simulator's virtual clock: `now` reads it, `advance` lets time pass (free-run rigs),
    /// a trigger `fire` moves it one trigger period. Cameras are polled with a zero timeout.
    Virtual {
        now: Arc<dyn Fn() -> i64 + Send + Sync>,
        advance: Arc<dyn Fn(i64) + Send + Sync>,
    },
}

impl RigClock {
    /// The clock's current time, ns.
    pub fn now_ns(&self) -> i64 {
        match self {
            RigClock::Host => host_mono_now_ns(),
            RigClock::Virtual { now, .. } => now(),
        }
    }

    /// Whether this is a simulator's clock.
    pub fn is_virtual(&self) -> bool {
        matches!(self, RigClock::Virtual { .. })
    }
}

/// Devices of a rig, opened through their backend.
pub struct CaptureRig {
    pub backend: Box<dyn CaptureBackend>,
    /// The rig trigger; `None` for free-run rigs.
    pub trigger: Option<Box<dyn TriggerSource>>,
    /// Trigger period from the rig file, ns (`None` for free-run).
    pub trigger_period_ns: Option<i64>,
    pub clock: RigClock,
}
