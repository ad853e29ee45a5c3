//! A simulated capture host in this process: a sim rig's pipeline (manual trigger, or
//! following the studio's trigger box), the daemon's HTTP API on its own loopback port, and
//! the host agent with its own clock offset. The studio tests and `parallax bench studio` run
//! several on one machine.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use parallax_core::Rig;
use parallax_sim::rig::FrameSource;

use super::host::{HostAgent, HostClock, HostConfig};
use crate::capture::pipeline::{Pipeline, PipelineConfig};
use crate::capture::registry::{open_rig_following, BoxFollow};
use crate::daemon::AppState;

/// What a simulated host needs.
pub struct SimHostOptions {
    pub url: String,
    pub studio: String,
    pub host: String,
    pub rig: Rig,
    /// What the cameras show (`None`: the test pattern).
    pub source: Option<Box<dyn FrameSource>>,
    pub storage: PathBuf,
    pub clock_offset_ns: i64,
    /// Follow the studio's trigger box (its pulses expose the sim cameras, as
    /// `parallax daemon --studio-sync trigger-box`); `None`: the studio fires software
    /// triggers.
    pub follow: Option<BoxFollow>,
}

/// A running simulated host.
pub struct SimHost {
    pub agent: Option<HostAgent>,
    pub app: Arc<AppState>,
    pub http: SocketAddr,
    pub clock: HostClock,
    server: tokio::task::JoinHandle<()>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
}

impl SimHost {
    pub async fn start(o: SimHostOptions) -> anyhow::Result<SimHost> {
        let (capture, pulses) = open_rig_following(&o.rig, o.source, o.follow.as_ref())?;
        let mut cfg = PipelineConfig::new(&o.rig, o.storage);
        // As the daemon: the studio fires the trigger, or the box's pulses pace it.
        cfg.continuous_trigger = pulses.is_some();
        cfg.trigger_paced_by_source = pulses.is_some();
        let rig = o.rig.clone();
        let pipeline = Pipeline::start(rig, capture, cfg)?;
        let app = Arc::new(AppState::new(pipeline, None));
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let http = listener.local_addr()?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let a = app.clone();
        let server = tokio::spawn(async move {
            let _ = crate::daemon::serve(listener, a, async move {
                let _ = rx.await;
            })
            .await;
        });
        let clock = HostClock::with_offset(o.clock_offset_ns);
        let agent = HostAgent::start(
            HostConfig {
                url: o.url,
                studio: o.studio,
                host: o.host,
                clock: clock.clone(),
                pulses,
            },
            app.clone(),
        )
        .await?;
        Ok(SimHost {
            agent: Some(agent),
            app,
            http,
            clock,
            server,
            stop: Some(tx),
        })
    }

    /// Stops the agent (finishing its part), the API and the pipeline.
    pub async fn shutdown(mut self) {
        if let Some(a) = self.agent.take() {
            a.shutdown().await;
        }
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        let _ = (&mut self.server).await;
        let mut app = self.app.clone();
        drop(self);
        // Aborted agent tasks drop their handles on their next poll.
        for _ in 0..100 {
            match Arc::try_unwrap(app) {
                Ok(s) => {
                    let _ = tokio::task::spawn_blocking(move || s.pipeline.shutdown()).await;
                    return;
                }
                Err(a) => app = a,
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
        let _ = app.pipeline.stop_recording();
    }
}
