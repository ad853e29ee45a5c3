//! `parallax bench studio`, trigger-box mode: one simulated box (the trigger-box firmware on
//! a pty, `SimulatedMcu`) read by the box agent (`parallax studio box`, here in this
//! process), and N simulated hosts following its pulses (`--studio-sync trigger-box`: each
//! pulse exposes the host's sim camera at the pulse's edge as the host places it on its own
//! clock). A real box exposes every camera at one instant through its wiring; what software
//! adds is where each host *stamps* that instant: the box's MCU → box host offset (from its
//! reports), the box host → studio offset and the studio → host offset (round trips). So
//! trigger skew here is measured from the frames' timestamps against the box's own pulse
//! log (the firmware's clock runs on this machine's `CLOCK_MONOTONIC`, so its edges are
//! exact): per pulse, the spread of the hosts' frame times, and each frame's distance from
//! the edge. Beside them, how old a pulse is when a subscriber hears it (what a host must
//! wait before it can number its frames).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use futures_util::StreamExt;
use parallax_core::time::host_mono_now_ns;
use parallax_core::{Rig, Rng};
use parallax_studio::{quantile, StudioFile};

use super::BenchStudioArgs;
use crate::capture::registry::BoxFollow;
use crate::cluster::host::HostClock;
use crate::cluster::proto::{self, BoxPulse};
use crate::cluster::server::NatsServer;
use crate::cluster::simhost::{SimHost, SimHostOptions};
use crate::cluster::studio::Studio;
use crate::cluster::trigger_box::{BoxAgent, BoxConfig};
use crate::record::{SessionKind, SessionReader};
use crate::trigger::{McuOptions, SerialLine, SimulatedMcu, TriggerBox, DEFAULT_BAUD};

/// Longest wait for the hosts to hear the box and to see the pulses asked for (a bound so a
/// broken studio fails instead of hanging; not a measurement).
const PATIENCE: Duration = Duration::from_secs(120);

/// Trigger-box figures for one host count.
pub struct BoxResult {
    /// Pulses inside every host's part.
    pub pulses: usize,
    /// Of those, pulses with a frame from every host.
    pub complete: usize,
    /// Per pulse: spread of the hosts' frame times, ns.
    pub skew_p50: Option<i64>,
    pub skew_p99: Option<i64>,
    pub skew_max: Option<i64>,
    /// Per frame: its time less its pulse's edge, ns (the sim camera stamps mid-exposure, so
    /// half the exposure is the ideal).
    pub edge_p50: Option<i64>,
    pub edge_p99: Option<i64>,
    pub edge_min: Option<i64>,
    /// Per pulse: heard by a subscriber this long after its edge, ns.
    pub age_p50: Option<i64>,
    pub age_p99: Option<i64>,
    /// Half the cameras' exposure, ns (the ideal frame − edge).
    pub ideal_edge_ns: i64,
}

/// The box studio's rig: `n` 96x8 GREY8 cameras on a serial trigger box at `rate_hz`, exact
/// sim (no drops, no jitter, no latency), 1 ms exposure.
fn box_rig(n: usize, rate_hz: f64) -> Result<Rig> {
    let mut t = format!(
        "[rig]\nid = \"bench-box\"\nsync_tolerance_us = 1000.0\nrig_frame = \"free\"\n\
         [storage]\nroot = \"sessions\"\nmin_free_mb = 64\n\
         [trigger]\nsource = \"serial\"\nserial = \"SIM-BOX\"\nbaud = {DEFAULT_BAUD}\nrate_hz = {rate_hz:.3}\n\
         [sim]\nseed = 1\ndrop_rate = 0.0\ncorrupt_rate = 0.0\n",
    );
    for i in 0..n {
        t.push_str(&format!(
            "[[camera]]\nid = \"c{i:02}\"\nbackend = \"sim\"\nserial = \"SIM-BOXB-{i:02}\"\nresolution = [96, 8]\npixel_format = \"GREY8\"\n\
             fps = {rate_hz:.3}\nexposure_us = 1000.0\ncam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}.0, 0.0, 0.0] }}\n",
            i * 100
        ));
    }
    Ok(Rig::parse(&t, "bench-box.toml")?)
}

fn box_studio_text(n: usize) -> String {
    let mut t = String::from(
        "[studio]\nid = \"benchbox\"\nrig = \"bench-box.toml\"\nsync = \"trigger-box\"\n",
    );
    for i in 0..n {
        t.push_str(&format!(
            "[[host]]\nid = \"h{i:02}\"\ncameras = [\"c{i:02}\"]\n"
        ));
    }
    t
}

async fn wait_view(
    studio: &Studio,
    what: &str,
    ok: impl Fn(&crate::cluster::studio::StudioView) -> bool,
) -> Result<()> {
    let deadline = tokio::time::Instant::now() + PATIENCE;
    while !ok(&studio.view()) {
        if tokio::time::Instant::now() > deadline {
            bail!("trigger-box bench: {what}: not after {PATIENCE:?}");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Ok(())
}

/// Runs the box studio of `n` hosts until every host has seen `a.pulses` pulses whole.
pub async fn bench_box(a: &BenchStudioArgs, bin: &Path, n: usize, dir: &Path) -> Result<BoxResult> {
    let server = NatsServer::start(bin, &dir.join("nats"))?;
    let url = server.url();
    let rig = box_rig(n, a.box_rate_hz)?;
    let ideal_edge_ns = rig
        .cameras
        .first()
        .map_or(0, |c| (c.settings.exposure_us * 1e3).round() as i64 / 2);
    let studio = StudioFile::parse(&box_studio_text(n), &dir.join("studio.toml"), rig)?;
    let coordinator = Studio::start(&url, studio.clone()).await?;
    let mut rng = Rng::new(a.seed ^ 0xb0c5);
    let mut offset = || ((rng.uniform() * 2.0 - 1.0) * a.offset_spread_ms * 1e6) as i64;

    let mcu = SimulatedMcu::spawn(McuOptions::default()).context("starting the simulated box")?;
    let line = SerialLine::open(mcu.path(), DEFAULT_BAUD)
        .with_context(|| format!("opening the simulated box at {}", mcu.path().display()))?;
    let source = TriggerBox::new(line, "trigger:bench-box", Some(a.box_rate_hz));
    let agent = BoxAgent::start(
        BoxConfig {
            url: url.clone(),
            studio: studio.id.clone(),
            clock: HostClock::with_offset(offset()),
        },
        Box::new(source),
    )
    .await?;
    let mut hosts = Vec::new();
    for h in &studio.hosts {
        let text = studio.host_rig_toml(&h.id)?;
        let host_rig = Rig::parse(&text, format!("{}.toml", h.id))?;
        hosts.push(
            SimHost::start(SimHostOptions {
                url: url.clone(),
                studio: studio.id.clone(),
                host: h.id.clone(),
                rig: host_rig,
                source: None,
                storage: dir.join("storage").join(&h.id),
                clock_offset_ns: offset(),
                follow: Some(BoxFollow::default()),
            })
            .await?,
        );
    }
    coordinator.wait_settled(Duration::from_secs(20)).await?;
    wait_view(&coordinator, "every host hears the box", |v| {
        v.hosts.iter().all(|h| h.last_pulse.is_some())
    })
    .await?;

    // A subscriber of its own: when each pulse is heard, on this machine's clock.
    let client = crate::cluster::connect(&url, "bench-box-ear").await?;
    let mut sub = client.subscribe(proto::pulse_subject(&studio.id)).await?;
    client.flush().await?;
    let heard: Arc<Mutex<BTreeMap<u64, i64>>> = Default::default();
    let ear = {
        let heard = heard.clone();
        tokio::spawn(async move {
            while let Some(m) = sub.next().await {
                let t = host_mono_now_ns();
                if let Ok(p) = serde_json::from_slice::<BoxPulse>(&m.payload) {
                    heard
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .entry(p.seq)
                        .or_insert(t);
                }
            }
        })
    };
    let period_ns = (1e9 / a.box_rate_hz).round() as i64;
    coordinator
        .start_session("bench-box", SessionKind::Scene, 0, period_ns)
        .await?;
    let want = a.pulses;
    wait_view(&coordinator, "every host sees the pulses asked for", |v| {
        v.hosts.iter().all(|h| {
            h.status
                .as_ref()
                .and_then(|s| s.box_pulses.as_ref())
                .is_some_and(|b| b.seen >= want)
        })
    })
    .await?;
    let (manifest, answers) = coordinator.stop_session().await?;
    if let Some(bad) = answers
        .iter()
        .find(|x| !x.reply.as_ref().is_ok_and(|r| r.ok))
    {
        bail!("host {} did not stop: {:?}", bad.host, bad.reply);
    }
    ear.abort();
    agent.shutdown().await;
    for h in hosts {
        h.shutdown().await;
    }
    let log = mcu.shutdown();
    let heard = std::mem::take(&mut *heard.lock().unwrap_or_else(|e| e.into_inner()));
    drop(server);

    let edges: BTreeMap<u64, i64> = log.edges_host_mono_ns().into_iter().collect();
    // Pulse → host → frame time; only pulses inside every host's part count (a start or
    // stop reaches the hosts at slightly different pulses).
    let mut frames: BTreeMap<u64, BTreeMap<String, i64>> = BTreeMap::new();
    let (mut lo, mut hi) = (0u64, u64::MAX);
    for p in &manifest.parts {
        let r = SessionReader::open(Path::new(&p.dir))
            .with_context(|| format!("reading host {}'s part at {}", p.host, p.dir))?;
        let seqs: Vec<u64> = r.rows().iter().filter_map(|x| x.trigger_seq).collect();
        let (Some(&first), Some(&last)) = (seqs.iter().min(), seqs.iter().max()) else {
            bail!("host {}'s part holds no frame of a pulse", p.host);
        };
        lo = lo.max(first);
        hi = hi.min(last);
        for row in r.rows() {
            if let Some(seq) = row.trigger_seq {
                frames
                    .entry(seq)
                    .or_default()
                    .insert(p.host.clone(), row.host_mono_ns);
            }
        }
    }
    let (mut skew, mut edge, mut age) = (Vec::new(), Vec::new(), Vec::new());
    let (mut pulses, mut complete) = (0, 0);
    for seq in lo..=hi {
        let Some(&edge_ns) = edges.get(&seq) else {
            continue;
        };
        pulses += 1;
        if let Some(&t) = heard.get(&seq) {
            age.push(t - edge_ns);
        }
        let Some(by_host) = frames.get(&seq) else {
            continue;
        };
        edge.extend(by_host.values().map(|t| t - edge_ns));
        if by_host.len() == n {
            complete += 1;
            let (min, max) = (by_host.values().min(), by_host.values().max());
            if let (Some(min), Some(max)) = (min, max) {
                skew.push(max - min);
            }
        }
    }
    Ok(BoxResult {
        pulses,
        complete,
        skew_p50: quantile(&mut skew, 0.5),
        skew_p99: quantile(&mut skew, 0.99),
        skew_max: quantile(&mut skew, 1.0),
        edge_p50: quantile(&mut edge, 0.5),
        edge_p99: quantile(&mut edge, 0.99),
        edge_min: quantile(&mut edge, 0.0),
        age_p50: quantile(&mut age, 0.5),
        age_p99: quantile(&mut age, 0.99),
        ideal_edge_ns,
    })
}
