//! `parallax studio …`: several capture hosts as one studio. `rig` and `gather --manifest`
//! need no engine; `serve` (the coordinator), `start|fire|stop|status` (its HTTP API) and
//! `gather --cluster` need the `cluster` feature.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use parallax_studio::manifest::{HostPart, StudioManifest};
use parallax_studio::StudioFile;

#[derive(Args, Debug)]
pub struct StudioArgs {
    #[command(subcommand)]
    pub command: StudioCommand,
}

#[derive(Subcommand, Debug)]
pub enum StudioCommand {
    /// Write the rig file one host's daemon runs (the studio rig with that host's cameras).
    Rig {
        #[arg(long)]
        studio: PathBuf,
        #[arg(long)]
        host: String,
        /// The rig file written; an existing one is kept unless `--force`.
        #[arg(long)]
        out: PathBuf,
        /// Overwrite an existing `--out`.
        #[arg(long)]
        force: bool,
        /// Print what was written as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Copy every host's part of a session into one session folder (a recording calibrate,
    /// recon and export read like a single-host one).
    Gather(GatherArgs),
    /// Run the coordinator: studio clock, session control, the studio view over HTTP.
    #[cfg(feature = "cluster")]
    Serve(ServeArgs),
    /// Publish the studio's trigger box: run on the host its serial line is plugged into
    /// (`[trigger]` of the studio rig: `source = "serial"` or `"usb-hid"`, `rate_hz`). Arms the
    /// box and publishes every pulse on the studio clock; every daemon started with
    /// `--studio-sync trigger-box` numbers its frames by them.
    #[cfg(feature = "cluster")]
    #[command(name = "box")]
    TriggerBox(BoxArgs),
    /// Start a session on every host (through a running coordinator).
    #[cfg(feature = "cluster")]
    Start {
        #[command(flatten)]
        api: ApiArgs,
        #[arg(long)]
        session: String,
        /// Software triggers to schedule (0: none; add them with `fire`).
        #[arg(long, default_value_t = 0)]
        triggers: u64,
        /// Trigger period, ms (default: the studio rig's rate).
        #[arg(long)]
        period_ms: Option<f64>,
        #[arg(long)]
        calibration: bool,
    },
    /// Schedule more software triggers ("fire at t", studio clock).
    #[cfg(feature = "cluster")]
    Fire {
        #[command(flatten)]
        api: ApiArgs,
        #[arg(long)]
        count: u64,
        #[arg(long)]
        period_ms: Option<f64>,
        /// Studio time of the first trigger, ns (default: half a second from now).
        #[arg(long)]
        at_ns: Option<i64>,
    },
    /// Stop the running session on every host; prints the studio manifest.
    #[cfg(feature = "cluster")]
    Stop {
        #[command(flatten)]
        api: ApiArgs,
    },
    /// The studio view: hosts, clock offsets and steps, frames written, outages.
    #[cfg(feature = "cluster")]
    Status {
        #[command(flatten)]
        api: ApiArgs,
    },
}

#[derive(Args, Debug)]
pub struct GatherArgs {
    #[arg(long)]
    pub studio: PathBuf,
    /// Output session folder (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// The studio manifest as a file (a gathered session's studio.json, or `studio stop`'s).
    #[arg(long, conflicts_with = "cluster")]
    pub manifest: Option<PathBuf>,
    /// Read the studio manifest from the engine's key-value store (with --session).
    #[arg(long, requires = "session")]
    pub cluster: Option<String>,
    #[arg(long)]
    pub session: Option<String>,
    /// Where a host's session folders are readable here: `HOST=DIR` (DIR holds the host's
    /// session folders; default: the path the host reported). Repeatable.
    #[arg(long = "host-dir", value_parser = parse_host_dir)]
    pub host_dir: Vec<(String, PathBuf)>,
    /// Write into a non-empty `--out` (an earlier gather of the session: its files are
    /// rewritten, the hosts' frames linked or copied again).
    #[arg(long)]
    pub force: bool,
    /// Print the gather's report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

fn parse_host_dir(s: &str) -> Result<(String, PathBuf), String> {
    match s.split_once('=') {
        Some((h, d)) if !h.is_empty() && !d.is_empty() => Ok((h.to_string(), PathBuf::from(d))),
        _ => Err(format!("--host-dir `{s}`: want HOST=DIR")),
    }
}

#[cfg(feature = "cluster")]
#[derive(Args, Debug)]
pub struct ApiArgs {
    /// The coordinator's address.
    #[arg(long, default_value = DEFAULT_STUDIO_LISTEN, env = "PARALLAX_STUDIO")]
    pub addr: String,
    #[arg(long)]
    pub token_file: Option<PathBuf>,
}

/// The coordinator's default address: loopback, next to the daemon's 7878.
#[cfg(feature = "cluster")]
pub const DEFAULT_STUDIO_LISTEN: &str = "127.0.0.1:7879";

#[cfg(feature = "cluster")]
#[derive(Args, Debug)]
pub struct ServeArgs {
    #[arg(long)]
    pub studio: PathBuf,
    /// The engine (NATS) URL, e.g. nats://127.0.0.1:4222.
    #[arg(long)]
    pub cluster: String,
    #[arg(long, default_value = DEFAULT_STUDIO_LISTEN)]
    pub listen: std::net::SocketAddr,
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    #[arg(long = "allow-host", value_parser = crate::daemon::parse_allow_host)]
    pub allow_host: Vec<String>,
    /// Write the bound address here once listening.
    #[arg(long)]
    pub port_file: Option<PathBuf>,
}

#[cfg(feature = "cluster")]
#[derive(Args, Debug)]
pub struct BoxArgs {
    #[arg(long)]
    pub studio: PathBuf,
    /// The engine (NATS) URL.
    #[arg(long)]
    pub cluster: String,
    /// Simulated studios on one machine only: add this offset to the clock this host shows
    /// the studio, ns.
    #[arg(long, hide = true, default_value_t = 0, allow_negative_numbers = true)]
    pub sim_clock_offset_ns: i64,
    /// The box's serial device on this host, instead of the rig's `[trigger]` match (its baud
    /// and rate still apply).
    #[arg(long)]
    pub device: Option<PathBuf>,
    /// Write a line of counters (JSON) here every second (pulses read, published, unsettled).
    #[arg(long)]
    pub stats_file: Option<PathBuf>,
}

/// The folder of `part`: under `--host-dir` when given for its host, else where it reported.
pub fn part_dir(part: &HostPart, host_dirs: &[(String, PathBuf)]) -> PathBuf {
    let reported = PathBuf::from(&part.dir);
    match host_dirs.iter().find(|(h, _)| *h == part.host) {
        Some((_, root)) => match reported.file_name() {
            Some(name) => root.join(name),
            None => root.clone(),
        },
        None => reported,
    }
}

fn load_manifest(path: &Path) -> Result<StudioManifest> {
    let bytes = std::fs::read(path).with_context(|| path.display().to_string())?;
    // A gathered session's studio.json wraps the manifest.
    let v: serde_json::Value =
        serde_json::from_slice(&bytes).with_context(|| path.display().to_string())?;
    let inner = v.get("manifest").cloned().unwrap_or(v);
    Ok(StudioManifest::from_json(
        &serde_json::to_vec(&inner)?,
        &path.display().to_string(),
    )?)
}

pub fn run(a: StudioArgs) -> Result<()> {
    match a.command {
        StudioCommand::Rig {
            studio,
            host,
            out,
            force,
            json,
        } => {
            super::refuse_existing_file(&out, force)?;
            let s = StudioFile::load(&studio)?;
            let text = s.host_rig_toml(&host)?;
            crate::record::atomic::write_atomic(&out, text.as_bytes())
                .with_context(|| out.display().to_string())?;
            if json {
                let cameras = parallax_core::Rig::load(&out)
                    .with_context(|| out.display().to_string())?
                    .cameras
                    .iter()
                    .map(|c| c.id.clone())
                    .collect::<Vec<_>>();
                let v = serde_json::json!({
                    "out": out, "studio": s.id, "host": host, "cameras": cameras,
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!("{}: host `{host}` of studio `{}`", out.display(), s.id);
            }
            Ok(())
        }
        StudioCommand::Gather(g) => gather(g),
        #[cfg(feature = "cluster")]
        StudioCommand::Serve(s) => serve(s),
        #[cfg(feature = "cluster")]
        StudioCommand::TriggerBox(b) => publish_box(b),
        #[cfg(feature = "cluster")]
        StudioCommand::Start {
            api,
            session,
            triggers,
            period_ms,
            calibration,
        } => {
            let body = serde_json::json!({
                "session_id": session,
                "kind": if calibration { "calibration" } else { "scene" },
                "triggers": triggers,
                "period_ms": period_ms,
            });
            call(&api, "POST", "/session/start", Some(&body))
        }
        #[cfg(feature = "cluster")]
        StudioCommand::Fire {
            api,
            count,
            period_ms,
            at_ns,
        } => {
            let body =
                serde_json::json!({"count": count, "period_ms": period_ms, "t0_studio_ns": at_ns});
            call(&api, "POST", "/session/fire", Some(&body))
        }
        #[cfg(feature = "cluster")]
        StudioCommand::Stop { api } => call(&api, "POST", "/session/stop", None),
        #[cfg(feature = "cluster")]
        StudioCommand::Status { api } => call(&api, "GET", "/status", None),
    }
}

fn gather(g: GatherArgs) -> Result<()> {
    super::refuse_non_empty(&g.out, g.force)?;
    let studio = StudioFile::load(&g.studio)?;
    let manifest = match (&g.manifest, &g.cluster) {
        (Some(p), _) => load_manifest(p)?,
        #[cfg(feature = "cluster")]
        (None, Some(url)) => {
            let session = g.session.clone().context("--cluster needs --session")?;
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            rt.block_on(crate::cluster::studio::fetch_manifest(
                url, &studio, &session,
            ))?
        }
        #[cfg(not(feature = "cluster"))]
        (None, Some(_)) => bail!("--cluster needs a build with the `cluster` feature"),
        (None, None) => bail!("give --manifest FILE or --cluster URL --session ID"),
    };
    // `studio` runs stages inside it, so its process arguments are declared here.
    let _cmd = parallax_core::command::process_argv().map(parallax_core::command::enter);
    let report = parallax_studio::gather_into(
        &studio,
        &manifest,
        |p| part_dir(p, &g.host_dir),
        &g.out,
        g.force,
    )?;
    if g.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{}: {} framesets ({} complete), {} frames, {:.1} MB ({} hard-linked)",
        report.out.display(),
        report.framesets,
        report.framesets_complete,
        report.frames,
        report.bytes as f64 / 1e6,
        report.linked
    );
    for f in report.incomplete.iter().take(10) {
        let why: Vec<String> = f
            .missing
            .iter()
            .map(|m| format!("{}: {}", m.camera, m.reason))
            .chain(f.flags.iter().cloned())
            .collect();
        println!("  frameset {}: {}", f.studio_seq, why.join("; "));
    }
    if report.incomplete.len() > 10 {
        println!("  … {} more in studio.json", report.incomplete.len() - 10);
    }
    Ok(())
}

#[cfg(feature = "cluster")]
fn call(api: &ApiArgs, method: &str, path: &str, body: Option<&serde_json::Value>) -> Result<()> {
    let token = api
        .token_file
        .as_deref()
        .map(crate::daemon::read_token)
        .transpose()?;
    let c = crate::daemon::client::Client::new(api.addr.clone(), token);
    let r = c.request(method, path, body)?;
    println!("{}", r.text());
    if !(200..300).contains(&r.status) {
        bail!("{method} {path}: HTTP {}", r.status);
    }
    Ok(())
}

#[cfg(feature = "cluster")]
fn serve(a: ServeArgs) -> Result<()> {
    use crate::cluster::studio::{router, ApiState, Studio};
    use std::sync::atomic::Ordering;
    use std::sync::Arc;
    let token = a
        .token_file
        .as_deref()
        .map(crate::daemon::read_token)
        .transpose()?;
    crate::daemon::check_listen(&a.listen, token.as_deref())?;
    let studio = StudioFile::load(&a.studio)?;
    let stop = super::daemon::shutdown_flag()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let s = Studio::start(&a.cluster, studio).await?;
        let listener = tokio::net::TcpListener::bind(a.listen).await?;
        let bound = listener.local_addr()?;
        tracing::info!("studio `{}` on http://{bound}", s.studio().id);
        if let Some(p) = &a.port_file {
            crate::record::atomic::write_atomic(p, bound.to_string().as_bytes())?;
        }
        let state = Arc::new(ApiState { studio: s, token });
        let shutdown = async move {
            while !stop.load(Ordering::SeqCst) {
                tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            }
        };
        axum::serve(listener, router(state, bound, a.allow_host))
            .with_graceful_shutdown(shutdown)
            .await?;
        anyhow::Ok(())
    })
}

#[cfg(feature = "cluster")]
fn publish_box(a: BoxArgs) -> Result<()> {
    use crate::cluster::host::HostClock;
    use crate::cluster::trigger_box::{BoxAgent, BoxConfig};
    use std::sync::atomic::Ordering;
    let studio = StudioFile::load(&a.studio)?;
    if studio.sync != parallax_studio::StudioSync::TriggerBox {
        bail!(
            "studio `{}`: sync is not \"trigger-box\" (its hosts fire studio triggers)",
            studio.id
        );
    }
    let source: Box<dyn parallax_core::capture::TriggerSource> = match &a.device {
        Some(dev) => {
            use crate::trigger::{SerialLine, TriggerBox, DEFAULT_BAUD};
            let t = &studio.rig.trigger;
            let line = SerialLine::open(dev, t.baud.unwrap_or(DEFAULT_BAUD))
                .with_context(|| format!("opening the trigger box at {}", dev.display()))?;
            Box::new(TriggerBox::new(
                line,
                format!("trigger:{}", dev.display()),
                t.rate_hz.filter(|r| *r > 0.0),
            ))
        }
        None => crate::capture::registry::open_trigger_box(&studio.rig)?,
    };
    let stop = super::daemon::shutdown_flag()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let agent = BoxAgent::start(
            BoxConfig {
                url: a.cluster.clone(),
                studio: studio.id.clone(),
                clock: HostClock::with_offset(a.sim_clock_offset_ns),
            },
            source,
        )
        .await?;
        tracing::info!(
            "studio `{}`: publishing the trigger box's pulses",
            studio.id
        );
        let mut ticks = 0u64;
        while !stop.load(Ordering::SeqCst) {
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            ticks += 1;
            if ticks.is_multiple_of(10) {
                if let Some(p) = &a.stats_file {
                    let line = serde_json::to_string(&agent.stats())?;
                    crate::record::atomic::write_atomic(p, line.as_bytes())?;
                }
            }
        }
        let stats = agent.stats();
        agent.shutdown().await;
        println!("{}", serde_json::to_string(&stats)?);
        anyhow::Ok(())
    })
}
