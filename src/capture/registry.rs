//! The backend registry: the only place in Parallax that names concrete capture backends.
//! Everything else sees `dyn CaptureBackend` / `dyn TriggerSource` and a [`RigClock`].
//!
//! Built in: `sim` (always); `v4l`, `genicam` (aravis) and `nokhwa` behind the cargo features
//! of the same names. A rig naming a backend this binary lacks (or `phone`, which is ingested
//! with `parallax ingest`, not captured live) is refused with a message saying so.
//!
//! Triggers of hardware rigs: `serial` is the trigger box ([`crate::trigger::TriggerBox`]);
//! `usb-hid` the same protocol over USB (feature `usb-trigger`); `genicam-action` GVCP action
//! commands ([`crate::backends::gvcp::ActionTrigger`], cameras armed with the rig's keys);
//! `software` is `TriggerSoftware` to every GenICam camera (UVC cameras have no software
//! trigger: such rigs are refused). Hardware frames do not carry the trigger sequence; the
//! grouper assigns them to triggers by timing (see `Grouper::push`).

use std::sync::Arc;
use std::time::Duration;

use parallax_capture::trigger::{PulseFeed, PulseFollower, PulseTarget};
use parallax_core::capture::TriggerSource;
use parallax_core::rig::{Backend, TriggerKind};
use parallax_core::time::host_mono_now_ns;
use parallax_core::Rig;
use parallax_sim::rig::{FrameSource, SimBackend};

/// The pipeline's view of a rig's devices (defined with the pipeline in `parallax-capture`).
pub use parallax_capture::devices::{CaptureRig, RigClock};

/// With this environment variable set to `1`, GenICam rigs also see aravis' in-process fake
/// camera (listed with serial `1`): a rig can be tried, and the backend tested, without hardware.
pub const GENICAM_FAKE_ENV: &str = "PARALLAX_GENICAM_FAKE";

/// Backends compiled into this binary, as rig files spell them.
pub fn built_backends() -> Vec<&'static str> {
    #[allow(unused_mut)] // pushed to only with hardware features
    let mut b = vec![Backend::Sim.name()];
    #[cfg(feature = "v4l")]
    b.push(Backend::V4l.name());
    #[cfg(feature = "genicam")]
    b.push(Backend::Genicam.name());
    #[cfg(feature = "nokhwa")]
    b.push(Backend::Nokhwa.name());
    b
}

/// The rig's trigger period, ns (`None` for free-run or no rate).
fn trigger_period_ns(rig: &Rig) -> Option<i64> {
    rig.trigger
        .rate_hz
        .filter(|_| rig.trigger.kind != TriggerKind::FreeRun)
        .map(|hz| (1e9 / hz).round() as i64)
}

/// The trigger of a hardware rig whose kind is not backend-specific (`software` is), or
/// `Ok(None)` for free-run.
fn hardware_trigger(rig: &Rig) -> anyhow::Result<Option<Box<dyn TriggerSource>>> {
    use crate::trigger::TriggerBox;
    let t = &rig.trigger;
    Ok(match t.kind {
        TriggerKind::FreeRun => None,
        TriggerKind::Serial => Some(Box::new(TriggerBox::open_serial(t)?)),
        TriggerKind::UsbHid => {
            #[cfg(feature = "usb-trigger")]
            {
                let [vid, pid] = t.usb_vid_pid.ok_or_else(|| {
                    anyhow::anyhow!("rig `{}`: usb-hid trigger without usb_vid_pid", rig.id)
                })?;
                let serial = match &t.device {
                    Some(parallax_core::rig::DeviceMatch::Serial(s)) => Some(s.as_str()),
                    _ => None,
                };
                let line = crate::trigger::usb::UsbLine::open(vid, pid, serial)?;
                Some(Box::new(TriggerBox::new(
                    line,
                    format!("usb:{vid:04x}:{pid:04x}"),
                    t.rate_hz,
                )))
            }
            #[cfg(not(feature = "usb-trigger"))]
            anyhow::bail!(
                "rig `{}`: trigger `usb-hid` needs a binary built with feature `usb-trigger`",
                rig.id
            )
        }
        TriggerKind::GenicamAction => {
            use crate::backends::gvcp::{ActionSender, ActionTrigger, GVCP_PORT};
            let keys = t.action.ok_or_else(|| {
                anyhow::anyhow!(
                    "rig `{}`: genicam-action trigger without `action` keys",
                    rig.id
                )
            })?;
            // One datagram to the camera subnet's broadcast, or to the address the rig names.
            let dest_ip = match &t.device {
                Some(parallax_core::rig::DeviceMatch::Ip(ip)) => ip.parse()?,
                _ => std::net::Ipv4Addr::BROADCAST,
            };
            let sender = ActionSender::bind((std::net::Ipv4Addr::UNSPECIFIED, 0).into())?;
            Some(Box::new(ActionTrigger::new(
                sender,
                (dest_ip, GVCP_PORT).into(),
                keys.into(),
            )))
        }
        TriggerKind::Software => anyhow::bail!(
            "rig `{}`: a software trigger reaches GenICam cameras only; use free-run or a \
             trigger box for these cameras",
            rig.id
        ),
    })
}

/// The trigger box a rig file's `[trigger]` names (`serial`, or `usb-hid` with the
/// `usb-trigger` feature), opened for `parallax studio box`.
pub fn open_trigger_box(rig: &Rig) -> anyhow::Result<Box<dyn TriggerSource>> {
    match rig.trigger.kind {
        TriggerKind::Serial | TriggerKind::UsbHid => hardware_trigger(rig)?
            .ok_or_else(|| anyhow::anyhow!("rig `{}`: no trigger box", rig.id)),
        other => anyhow::bail!(
            "rig `{}`: trigger `{}` is not a trigger box (want `serial` or `usb-hid`)",
            rig.id,
            other.name()
        ),
    }
}

/// The rig opened for `parallax daemon`: a sim rig's cameras point at the simulated studio
/// ([`parallax_sim::session::studio`]: the calibration dance during a calibration session, the
/// room otherwise, the test pattern when `opts.pinned` asks for it), whose control is returned
/// beside the devices; any other backend opens as [`open_rig`] opens it (no control).
pub fn open_rig_studio(
    rig: &Rig,
    opts: &parallax_sim::session::studio::StudioOptions,
) -> anyhow::Result<(
    CaptureRig,
    Option<parallax_sim::session::studio::StudioControl>,
)> {
    let (capture, control, _) = open_rig_studio_following(rig, opts, None)?;
    Ok((capture, control))
}

/// [`open_rig_studio`], the rig's trigger replaced by the studio's trigger box when `follow`
/// is given (see [`BoxFollow`]); the feed its pulses go into is returned with it.
pub fn open_rig_studio_following(
    rig: &Rig,
    opts: &parallax_sim::session::studio::StudioOptions,
    follow: Option<&BoxFollow>,
) -> anyhow::Result<(
    CaptureRig,
    Option<parallax_sim::session::studio::StudioControl>,
    Option<PulseFeed>,
)> {
    let is_sim = rig
        .cameras
        .first()
        .is_some_and(|c| c.backend == Backend::Sim);
    if !is_sim || rig.trigger.kind == TriggerKind::FreeRun {
        // The studio's shows are paced by the trigger; a free-running sim rig keeps the pattern.
        let (capture, feed) = open_rig_following(rig, None, follow)?;
        return Ok((capture, None, feed));
    }
    match parallax_sim::session::studio::studio(rig, opts) {
        Ok((source, control)) => {
            let (capture, feed) = open_rig_following(rig, Some(Box::new(source)), follow)?;
            Ok((capture, Some(control), feed))
        }
        Err(e) => {
            // A sim rig drawn without lenses or poses (timing tests) has nothing to render
            // a studio through.
            tracing::warn!(
                "rig `{}`: no simulated studio ({e}); the cameras show the test pattern",
                rig.id
            );
            let (capture, feed) = open_rig_following(rig, None, follow)?;
            Ok((capture, None, feed))
        }
    }
}

/// A rig whose cameras a studio's one trigger box pulses, the box's serial line on another
/// host (or beside this daemon, read by `parallax studio box`): the rig's own `[trigger]` is
/// not opened; its trigger is a [`PulseFollower`] fed the box's pulses (by the studio's
/// engine), so frames are numbered by the box's sequence. Cameras wired to the box need no
/// command per pulse; simulated cameras expose on each pulse at its time, their virtual clock
/// kept on this host's monotonic clock.
#[derive(Clone, Debug, Default)]
pub struct BoxFollow {
    /// Simulated rigs only, fault injection: the cameras miss the pulses with
    /// `seq % every >= every - run` (`(run, every)`: a flaky trigger input; tests).
    pub sim_miss: Option<(u64, u64)>,
}

/// How long a following rig's trigger waits for the box's next pulse before it reports a
/// timeout event (the box stopped, or its publisher is gone): a second, many periods of any
/// rig, and few events while the box is off.
pub const FOLLOW_PULSE_WAIT: Duration = Duration::from_secs(1);

/// A simulated rig's cameras on the studio box's pulses.
struct SimPulses {
    trigger: parallax_sim::rig::SimTrigger,
    miss: Option<(u64, u64)>,
}

impl PulseTarget for SimPulses {
    fn arm(&mut self) -> Result<(), parallax_core::capture::CaptureError> {
        self.trigger.arm()
    }
    fn pulse(&mut self, seq: u64, t_ns: i64) -> Result<(), parallax_core::capture::CaptureError> {
        if let Some((run, every)) = self.miss.filter(|&(_, e)| e > 0) {
            if seq % every >= every.saturating_sub(run) {
                return Ok(());
            }
        }
        self.trigger.fire_pulse(seq, t_ns).map(|_| ())
    }
}

/// [`open_rig`], following the studio's trigger box when `follow` is given.
pub fn open_rig_following(
    rig: &Rig,
    source: Option<Box<dyn FrameSource>>,
    follow: Option<&BoxFollow>,
) -> anyhow::Result<(CaptureRig, Option<PulseFeed>)> {
    let Some(f) = follow else {
        return Ok((open_rig(rig, source)?, None));
    };
    if rig.trigger.kind == TriggerKind::FreeRun {
        anyhow::bail!(
            "rig `{}`: free-running cameras cannot follow a trigger box; give the rig the box's \
             [trigger] (source and rate_hz)",
            rig.id
        );
    }
    let name = "studio-trigger-box";
    let is_sim = rig
        .cameras
        .first()
        .is_some_and(|c| c.backend == Backend::Sim);
    if !is_sim {
        let mut capture = open_rig_devices(rig, source, false)?;
        let (feed, follower) = PulseFollower::new(name, FOLLOW_PULSE_WAIT, None);
        capture.trigger = Some(Box::new(follower));
        return Ok((capture, Some(feed)));
    }
    let sim = match source {
        Some(s) => SimBackend::with_source(rig, s)?,
        None => SimBackend::from_rig(rig)?,
    };
    let target = SimPulses {
        trigger: sim.trigger(),
        miss: f.sim_miss,
    };
    let (feed, follower) = PulseFollower::new(name, FOLLOW_PULSE_WAIT, Some(Box::new(target)));
    let (a, b) = (sim.clone(), sim.clone());
    let capture = CaptureRig {
        backend: Box::new(sim),
        trigger: Some(Box::new(follower)),
        trigger_period_ns: trigger_period_ns(rig),
        // Real time: reading the clock lets the world's time catch up with this host's
        // monotonic clock, so frames land at their pulses' times and are delivered as they
        // arrive (the grouping thread reads the clock every tick).
        clock: RigClock::Virtual {
            now: Arc::new(move || {
                a.advance_to(host_mono_now_ns());
                a.now_ns()
            }),
            advance: Arc::new(move |_: i64| b.advance_to(host_mono_now_ns())),
        },
    };
    Ok((capture, Some(feed)))
}

/// Opens the backend for every camera of `rig`. All cameras must share one backend (mixing is
/// not supported yet). `source` replaces the simulator's test pattern (scene renderers,
/// benchmarks).
pub fn open_rig(rig: &Rig, source: Option<Box<dyn FrameSource>>) -> anyhow::Result<CaptureRig> {
    open_rig_devices(rig, source, true)
}

/// [`open_rig`]; `with_trigger` false leaves a hardware rig's trigger device unopened (a
/// follower replaces it).
fn open_rig_devices(
    rig: &Rig,
    source: Option<Box<dyn FrameSource>>,
    with_trigger: bool,
) -> anyhow::Result<CaptureRig> {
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
                _ if !with_trigger => None,
                _ => Some(Box::new(sim.trigger())),
            };
            let (a, b) = (sim.clone(), sim.clone());
            Ok(CaptureRig {
                backend: Box::new(sim),
                trigger,
                trigger_period_ns: trigger_period_ns(rig),
                clock: RigClock::Virtual {
                    now: Arc::new(move || a.now_ns()),
                    advance: Arc::new(move |dt| b.advance_ns(dt)),
                },
            })
        }
        #[cfg(feature = "genicam")]
        Backend::Genicam => {
            use crate::backends::genicam::GenicamBackend;
            let wants_fake = std::env::var(GENICAM_FAKE_ENV).is_ok_and(|v| v == "1");
            let mut backend = if wants_fake {
                GenicamBackend::with_fake_camera()
            } else {
                GenicamBackend::new()
            };
            if let (TriggerKind::GenicamAction, Some(a)) = (rig.trigger.kind, rig.trigger.action) {
                backend = backend.with_action_keys(a.device_key, a.group_key, a.group_mask);
            }
            let trigger: Option<Box<dyn TriggerSource>> = match rig.trigger.kind {
                TriggerKind::Software => Some(Box::new(backend.software_trigger())),
                _ if with_trigger => hardware_trigger(rig)?,
                _ => None,
            };
            Ok(CaptureRig {
                backend: Box::new(backend),
                trigger,
                trigger_period_ns: trigger_period_ns(rig),
                clock: RigClock::Host,
            })
        }
        #[cfg(feature = "v4l")]
        Backend::V4l => Ok(CaptureRig {
            backend: Box::new(crate::backends::v4l::V4lBackend::new()),
            trigger: if with_trigger {
                hardware_trigger(rig)?
            } else {
                None
            },
            trigger_period_ns: trigger_period_ns(rig),
            clock: RigClock::Host,
        }),
        #[cfg(feature = "nokhwa")]
        Backend::Nokhwa => Ok(CaptureRig {
            backend: Box::new(crate::backends::nokhwa::NokhwaBackend::new()),
            trigger: if with_trigger {
                hardware_trigger(rig)?
            } else {
                None
            },
            trigger_period_ns: trigger_period_ns(rig),
            clock: RigClock::Host,
        }),
        Backend::Phone => anyhow::bail!(
            "rig `{}`: phones are not captured live; record on the phone and import with \
             `parallax ingest`",
            rig.id
        ),
        #[allow(unreachable_patterns)] // every backend built in: nothing left
        other => anyhow::bail!(
            "rig `{}`: backend `{}` is not built into this binary (built: {}); rebuild with \
             `--features {}`",
            rig.id,
            other.name(),
            built_backends().join(", "),
            other.name()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig(backend: &str, device: &str, trigger: &str) -> Rig {
        let text = format!(
            "[rig]\nid = \"r\"\nsync_tolerance_us = 100.0\n\n[trigger]\nsource = \"{trigger}\"\n\
             rate_hz = 10.0\n\n[[camera]]\nid = \"c0\"\nbackend = \"{backend}\"\n{device}\n\
             resolution = [64, 48]\npixel_format = \"GREY8\"\nfps = 10.0\nexposure_us = 1000.0\n"
        );
        Rig::parse(&text, "test.toml").unwrap_or_else(|e| panic!("{e}"))
    }

    fn refusal(r: &Rig) -> String {
        match open_rig(r, None) {
            Ok(_) => panic!("rig `{}` opened; want a refusal", r.id),
            Err(e) => format!("{e:#}"),
        }
    }

    /// A backend this binary lacks is refused naming the feature that builds it.
    #[cfg(not(feature = "v4l"))]
    #[test]
    fn missing_backend_names_its_feature() {
        let r = rig(
            "v4l",
            "by_id = \"/dev/v4l/by-id/usb-cam0-video-index0\"",
            "free-run",
        );
        let msg = refusal(&r);
        assert!(msg.contains("--features v4l"), "{msg}");
        assert!(!built_backends().contains(&"v4l"));
    }

    /// UVC cameras have no software trigger: such a rig is refused, not silently free-run.
    #[cfg(feature = "v4l")]
    #[test]
    fn v4l_software_trigger_is_refused() {
        let r = rig(
            "v4l",
            "by_id = \"/dev/v4l/by-id/usb-cam0-video-index0\"",
            "software",
        );
        let msg = refusal(&r);
        assert!(msg.contains("software trigger"), "{msg}");
    }
}
