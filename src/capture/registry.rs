//! The backend registry: the only place in Parallax that names concrete capture backends.
//! Everything else sees `dyn CaptureBackend` / `dyn TriggerSource` and a [`RigClock`].
//!
//! Built in: `sim` (always). Not built yet: `v4l` (needs libclang-dev), `genicam` (aravis,
//! needs libaravis-dev), `nokhwa`, `phone` — a rig naming them is refused with a message saying
//! so.

use std::sync::Arc;

use parallax_core::capture::{CaptureBackend, TriggerSource};
use parallax_core::rig::{Backend, TriggerKind};
use parallax_core::Rig;
use parallax_sim::rig::{FrameSource, SimBackend};

use super::host_mono_now_ns;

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

/// Backends compiled into this binary, as rig files spell them.
pub fn built_backends() -> Vec<&'static str> {
    vec![Backend::Sim.name()]
}

/// Opens the backend for every camera of `rig`. All cameras must share one backend (mixing is
/// not supported yet). `source` replaces the simulator's test pattern (scene renderers,
/// benchmarks).
pub fn open_rig(rig: &Rig, source: Option<Box<dyn FrameSource>>) -> anyhow::Result<CaptureRig> {
    let Some(first) = rig.cameras.first() else {
        anyhow::bail!("rig `{}` has no cameras", rig.id);
    };
    if let Some(other) = rig.cameras.iter().find(|c| c.backend != first.backend) {
        anyhow::bail!(
            "rig `{}`: camera `{}` uses backend `{}` but `{}` uses `{}`; one backend per rig",
            rig.id,
            other.id,
            other.backend.name(),
            first.id,
            first.backend.name()
        );
    }
    match first.backend {
        Backend::Sim => {
            let sim = match source {
                Some(s) => SimBackend::with_source(rig, s)?,
                None => SimBackend::from_rig(rig)?,
            };
            let trigger: Option<Box<dyn TriggerSource>> = match rig.trigger.kind {
                TriggerKind::FreeRun => None,
                _ => Some(Box::new(sim.trigger())),
            };
            let (a, b) = (sim.clone(), sim.clone());
            Ok(CaptureRig {
                backend: Box::new(sim),
                trigger,
                trigger_period_ns: rig
                    .trigger
                    .rate_hz
                    .filter(|_| rig.trigger.kind != TriggerKind::FreeRun)
                    .map(|hz| (1e9 / hz).round() as i64),
                clock: RigClock::Virtual {
                    now: Arc::new(move || a.now_ns()),
                    advance: Arc::new(move |dt| b.advance_ns(dt)),
                },
            })
        }
        other => anyhow::bail!(
            "rig `{}`: backend `{}` is not built into this binary (built: {}); hardware \
             backends are not implemented yet",
            rig.id,
            other.name(),
            built_backends().join(", ")
        ),
    }
}
