//! The studio's one trigger box, published (`parallax studio box`): a box pulses every
//! camera of the studio through its wiring and reports each pulse (`T <seq> <mcu_time_us>`)
//! on the serial line of the one host it is plugged into. This agent runs there: it arms the
//! box, reads every pulse, places it on the studio clock (the box's MCU → host offset from
//! the report stream, then this host's offset to the studio clock from round trips, as every
//! host measures it) and publishes it on `px.<studio>.pulse`. Every host's daemon
//! (`--studio-sync trigger-box`) numbers its cameras' frames by these pulses, so a frame's
//! `trigger_seq` is the box's pulse on every host and the studio merges by it.
//!
//! Pulses before this host's clock estimate settles are not published (counted): their studio
//! time would be off by the unsettled error. The box keeps its sequence while the agent runs;
//! restarting the agent re-arms it (sequence from 0), so a session should not span one.

use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context};
use parallax_core::capture::{CaptureError, TriggerId, TriggerSource};
use parallax_studio::clock::OffsetEstimator;
use serde::Serialize;

use super::host::{round_trip, HostClock, PING_PERIOD};
use super::proto::{self, BoxPulse};

/// Who publishes the box's pulses.
#[derive(Clone, Debug)]
pub struct BoxConfig {
    pub url: String,
    pub studio: String,
    /// This host's clock as the studio sees it (a simulated offset in tests).
    pub clock: HostClock,
}

/// Counters of a running [`BoxAgent`].
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct BoxStats {
    /// Pulses read from the box.
    pub pulses: u64,
    /// Pulses published on the studio clock.
    pub published: u64,
    /// Pulses read before this host's clock estimate settled (not published).
    pub unsettled: u64,
    /// The last pulse published.
    pub last_seq: Option<u64>,
    /// Errors reading the box (timeouts: no pulse within its wait).
    pub errors: u64,
}

#[derive(Default)]
struct Counters {
    pulses: AtomicU64,
    published: AtomicU64,
    unsettled: AtomicU64,
    last_seq: AtomicI64,
    errors: AtomicU64,
}

/// A running box publisher.
pub struct BoxAgent {
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    counters: Arc<Counters>,
    estimator: Arc<Mutex<OffsetEstimator>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl BoxAgent {
    /// Connects, starts measuring this host's offset to the studio clock, arms `source` (the
    /// box: armed with its rig rate, it pulses by itself) and publishes every pulse it reads.
    pub async fn start(cfg: BoxConfig, mut source: Box<dyn TriggerSource>) -> anyhow::Result<Self> {
        if !parallax_studio::valid_id(&cfg.studio) {
            bail!("studio id `{}`: want 1-64 of [A-Za-z0-9_-]", cfg.studio);
        }
        let client = super::connect(&cfg.url, &format!("parallax-box-{}", cfg.studio)).await?;
        let estimator = Arc::new(Mutex::new(OffsetEstimator::new()));
        let counters = Arc::new(Counters {
            last_seq: AtomicI64::new(-1),
            ..Default::default()
        });
        let stop = Arc::new(AtomicBool::new(false));
        let mut tasks = Vec::new();
        {
            let (client, clock, est) = (client.clone(), cfg.clock.clone(), estimator.clone());
            let subject = proto::clock_subject(&cfg.studio);
            tasks.push(tokio::spawn(async move {
                let mut tick = tokio::time::interval(PING_PERIOD);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                loop {
                    tick.tick().await;
                    if let Some((rt, _)) = round_trip(&client, &subject, &clock).await {
                        if let Some(step) = lock(&est).add(rt) {
                            tracing::warn!(
                                "trigger box host: clock stepped by {} µs against the studio clock",
                                step.step_ns / 1000
                            );
                        }
                    }
                }
            }));
        }
        source
            .arm()
            .map_err(|e| anyhow::anyhow!("arming the trigger box: {e}"))?;
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<TriggerId>();
        let reader = {
            let (stop, counters) = (stop.clone(), counters.clone());
            std::thread::Builder::new()
                .name("studio-trigger-box".into())
                .spawn(move || read_pulses(source, &stop, &counters, &tx))
                .context("starting the trigger box reader")?
        };
        {
            let (client, clock, est, counters) = (
                client.clone(),
                cfg.clock.clone(),
                estimator.clone(),
                counters.clone(),
            );
            let subject = proto::pulse_subject(&cfg.studio);
            tasks.push(tokio::spawn(async move {
                while let Some(id) = rx.recv().await {
                    let Some(e) = lock(&est).estimate().filter(|e| e.settled) else {
                        counters.unsettled.fetch_add(1, Ordering::Relaxed);
                        continue;
                    };
                    // Host monotonic → host clock (the simulated offset) → studio clock.
                    let p = BoxPulse {
                        seq: id.seq,
                        studio_ns: id.host_mono_ns + clock.offset_ns() - e.offset_ns,
                    };
                    let body = serde_json::to_vec(&p).unwrap_or_default();
                    if client.publish(subject.clone(), body.into()).await.is_ok() {
                        counters.published.fetch_add(1, Ordering::Relaxed);
                        counters
                            .last_seq
                            .store(i64::try_from(p.seq).unwrap_or(i64::MAX), Ordering::Relaxed);
                    }
                }
            }));
        }
        Ok(BoxAgent {
            stop,
            reader: Some(reader),
            tasks,
            counters,
            estimator,
        })
    }

    /// Counters so far.
    pub fn stats(&self) -> BoxStats {
        let c = &self.counters;
        BoxStats {
            pulses: c.pulses.load(Ordering::Relaxed),
            published: c.published.load(Ordering::Relaxed),
            unsettled: c.unsettled.load(Ordering::Relaxed),
            last_seq: u64::try_from(c.last_seq.load(Ordering::Relaxed)).ok(),
            errors: c.errors.load(Ordering::Relaxed),
        }
    }

    /// Whether this host's offset to the studio clock has settled (pulses are published).
    pub fn settled(&self) -> bool {
        lock(&self.estimator).estimate().is_some_and(|e| e.settled)
    }

    /// Stops reading the box and publishing.
    pub async fn shutdown(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(r) = self.reader.take() {
            let _ = tokio::task::spawn_blocking(move || r.join()).await;
        }
        for t in &self.tasks {
            t.abort();
        }
    }
}

impl Drop for BoxAgent {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in &self.tasks {
            t.abort();
        }
    }
}

/// Longest pause after a box error other than a timeout (a disconnected line is retried).
const ERROR_BACKOFF: Duration = Duration::from_millis(200);

fn read_pulses(
    mut source: Box<dyn TriggerSource>,
    stop: &AtomicBool,
    counters: &Counters,
    tx: &tokio::sync::mpsc::UnboundedSender<TriggerId>,
) {
    while !stop.load(Ordering::SeqCst) {
        match source.fire() {
            Ok(id) => {
                counters.pulses.fetch_add(1, Ordering::Relaxed);
                if tx.send(id).is_err() {
                    return;
                }
            }
            Err(e) => {
                counters.errors.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("trigger box: {e}");
                if !matches!(e, CaptureError::Timeout { .. }) {
                    std::thread::sleep(ERROR_BACKOFF);
                }
            }
        }
    }
}
