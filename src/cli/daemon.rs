//! `parallax daemon`: runs the capture pipeline and serves the HTTP API.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::capture::pipeline::{Pipeline, PipelineConfig};
use crate::capture::registry::{open_rig_studio_following, BoxFollow};
use crate::daemon::live::LiveOptions;
use crate::daemon::{check_listen, read_token, serve, AppState, Studio, DEFAULT_LISTEN};
use clap::Args;
use parallax_core::Rig;
use parallax_sim::session::studio::{StudioOptions, StudioShow};

#[derive(Args, Debug)]
pub struct DaemonArgs {
    /// Rig file.
    #[arg(long)]
    pub rig: PathBuf,
    /// Address to listen on. Non-loopback addresses need --token-file.
    #[arg(long, default_value = DEFAULT_LISTEN)]
    pub listen: SocketAddr,
    /// File holding the bearer token every request must carry.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Storage root for sessions (default: the rig's `[storage] root`).
    #[arg(long)]
    pub storage: Option<PathBuf>,
    /// Simulated rigs only: run the virtual clock this many times faster than real time.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Fire the trigger only on POST /trigger instead of at the rig's rate.
    #[arg(long)]
    pub manual_trigger: bool,
    /// A host name (besides the bound address) that requests may name in `Host` and `Origin`,
    /// e.g. a reverse proxy's; repeatable. Requests naming any other host get 403.
    #[arg(long = "allow-host", value_parser = crate::daemon::parse_allow_host)]
    pub allow_host: Vec<String>,
    /// Write the bound address here once listening (for --listen with port 0).
    #[arg(long)]
    pub port_file: Option<PathBuf>,
    /// Calibration target (calib/targets/*.toml): during a calibration session the detector
    /// runs on the previews and /status, /events and `parallax ctl guide` give the guidance.
    #[arg(long)]
    pub target: Option<PathBuf>,
    /// Guidance says done when every camera's worst projection σ in its useful region is
    /// below this (px).
    #[arg(long, default_value_t = parallax_calib::guide::DEFAULT_TARGET_UNCERTAINTY_PX)]
    pub target_uncertainty_px: f64,
    /// Lens model the guidance solves for.
    #[arg(long, default_value = "LENSMODEL_OPENCV8")]
    pub guide_lens_model: String,
    /// Calibration folder: scene sessions are checked for cameras that moved since (drift).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Rotation (deg) beyond which a camera is flagged as moved (default: half a rectified
    /// row at full resolution).
    #[arg(long)]
    pub drift_tolerance_deg: Option<f64>,
    /// Join a studio over this engine (NATS) URL, e.g. nats://10.0.0.1:4222: the studio
    /// coordinator then starts, triggers and stops this host's recordings.
    #[cfg(feature = "cluster")]
    #[arg(long, requires = "host_id")]
    pub cluster: Option<String>,
    /// This host's id in the studio file's `[[host]]` table.
    #[cfg(feature = "cluster")]
    #[arg(long, requires = "cluster")]
    pub host_id: Option<String>,
    /// The studio's id (`[studio] id` of the studio file).
    #[cfg(feature = "cluster")]
    #[arg(long, default_value = "studio")]
    pub studio_id: String,
    /// Simulated studios on one machine only: add this offset to the clock this host shows
    /// the studio, ns.
    #[cfg(feature = "cluster")]
    #[arg(long, hide = true, default_value_t = 0, allow_negative_numbers = true)]
    pub sim_clock_offset_ns: i64,
    /// What ties this host's frames to the studio's (the studio file's `[studio] sync`):
    /// `studio-triggers` (the studio fires this host's trigger at studio times) or
    /// `trigger-box` (the studio's one trigger box pulses the cameras; its host publishes the
    /// pulses, `parallax studio box`, and frames are numbered by them). Only with --cluster.
    #[cfg(feature = "cluster")]
    #[arg(long, value_enum, default_value_t = SyncArg::StudioTriggers)]
    pub studio_sync: SyncArg,
    /// Simulated rigs following a trigger box, fault injection: the cameras miss RUN of every
    /// EVERY pulses (`RUN/EVERY`: pulses with seq % EVERY >= EVERY - RUN; a flaky input).
    #[cfg(feature = "cluster")]
    #[arg(long, hide = true, value_parser = parse_miss)]
    pub sim_miss_pulses: Option<(u64, u64)>,
    /// Simulated rigs: what the cameras show. `studio` (default): the calibration dance while a
    /// calibration session records, the room with its removable crate otherwise (and, when
    /// the rig's `[sim.moving_object]` asks for it, a ball rolling across it, one step per
    /// frameset), rendered through the rig's true lenses from its `[sim]` section; `pattern`:
    /// the diagonal test pattern with the camera / frame code, always.
    #[arg(long, value_enum, default_value_t = SimFrames::Studio)]
    pub sim_frames: SimFrames,
    /// Simulated rigs: board poses of the calibration dance (trigger k shows pose k mod N).
    #[arg(long, default_value_t = parallax_sim::dance::DanceOptions::default().n_poses)]
    pub sim_dance_poses: usize,
    /// Simulated rigs: the board the dance shows (default: the 11x8 4 cm chessboard,
    /// calib/targets/checkerboard-11x8-40mm.toml).
    #[arg(long)]
    pub sim_target: Option<PathBuf>,
}

/// `--studio-sync`: the studio file's `[studio] sync`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SyncArg {
    StudioTriggers,
    TriggerBox,
}

/// `--sim-miss-pulses RUN/EVERY`.
pub fn parse_miss(s: &str) -> Result<(u64, u64), String> {
    let bad = || format!("`{s}`: want RUN/EVERY with 0 < RUN < EVERY, e.g. 3/16");
    let (r, e) = s.split_once('/').ok_or_else(bad)?;
    let (r, e): (u64, u64) = (r.parse().map_err(|_| bad())?, e.parse().map_err(|_| bad())?);
    if r == 0 || r >= e {
        return Err(bad());
    }
    Ok((r, e))
}

/// `--sim-frames`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimFrames {
    Studio,
    Pattern,
}

/// The studio options of `--sim-frames`, `--sim-dance-poses`, `--sim-target`.
pub fn studio_options(
    frames: SimFrames,
    dance_poses: usize,
    target: Option<&std::path::Path>,
) -> anyhow::Result<StudioOptions> {
    let mut o = StudioOptions {
        dance_poses,
        pinned: (frames == SimFrames::Pattern).then_some(StudioShow::Pattern),
        ..Default::default()
    };
    if let Some(t) = target {
        o.target = parallax_calib::Target::load(t)
            .map_err(|e| anyhow::anyhow!("--sim-target {}: {e}", t.display()))?;
    }
    Ok(o)
}

/// The daemon's state for `rig`: the rig opened (a sim rig with its studio), the pipeline
/// started, the live work (`live`: guidance / drift options for the started pipeline, or
/// none) running. `parallax daemon` and `parallax demo` build it alike.
pub fn daemon_state(
    rig: Rig,
    storage: PathBuf,
    speed: f64,
    continuous_trigger: bool,
    studio: &StudioOptions,
    live: impl FnOnce(&Pipeline) -> anyhow::Result<Option<LiveOptions>>,
) -> anyhow::Result<AppState> {
    daemon_state_following(rig, storage, speed, continuous_trigger, studio, None, live)
        .map(|(state, _)| state)
}

/// [`daemon_state`] for a rig following a studio's trigger box (`follow`): its trigger is the
/// box's pulses (fed through the returned feed), fired as they come.
pub fn daemon_state_following(
    rig: Rig,
    storage: PathBuf,
    speed: f64,
    continuous_trigger: bool,
    studio: &StudioOptions,
    follow: Option<&BoxFollow>,
    live: impl FnOnce(&Pipeline) -> anyhow::Result<Option<LiveOptions>>,
) -> anyhow::Result<(AppState, Option<crate::trigger::PulseFeed>)> {
    let (capture, control, feed) = open_rig_studio_following(&rig, studio, follow)?;
    let clock = capture.clock.clone();
    let mut cfg = PipelineConfig::new(&rig, storage);
    cfg.speed = speed;
    cfg.continuous_trigger = continuous_trigger || follow.is_some();
    cfg.trigger_paced_by_source = follow.is_some();
    let pipeline = Pipeline::start(rig, capture, cfg)?;
    let live = live(&pipeline)?
        .map(|o| crate::daemon::live::Live::start(&pipeline, o))
        .transpose()?;
    let mut state = AppState::new(pipeline, None);
    state.live = live;
    state.studio = control.map(|control| Studio { control, clock });
    Ok((state, feed))
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// A flag set by SIGINT / SIGTERM.
pub fn shutdown_flag() -> anyhow::Result<&'static AtomicBool> {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    Ok(&STOP)
}

/// systemd readiness / watchdog notification (no-op without `NOTIFY_SOCKET`).
fn sd_notify(msg: &str) {
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return;
    };
    let Ok(sock) = std::os::unix::net::UnixDatagram::unbound() else {
        return;
    };
    let bytes = path.as_encoded_bytes();
    if bytes.first() == Some(&b'@') {
        // Abstract socket namespace.
        use std::os::linux::net::SocketAddrExt;
        if let Ok(addr) = std::os::unix::net::SocketAddr::from_abstract_name(&bytes[1..]) {
            let _ = sock.send_to_addr(msg.as_bytes(), &addr);
        }
    } else {
        let _ = sock.send_to(msg.as_bytes(), &path);
    }
}

/// The live work the flags ask for (`None`: neither guidance nor drift).
fn live_options(
    a: &DaemonArgs,
    pipeline: &Pipeline,
) -> anyhow::Result<Option<crate::daemon::live::LiveOptions>> {
    use parallax_calib::calibration::folder::CalibrationFolder;
    use parallax_calib::drift::DriftOptions;
    use parallax_calib::guide::GuideOptions;
    if a.target.is_none() && a.calibration.is_none() {
        return Ok(None);
    }
    let target = a
        .target
        .as_deref()
        .map(parallax_calib::Target::load)
        .transpose()?;
    let lens_model = parallax_calib::LensModelKind::from_name(&a.guide_lens_model)?;
    let calibration = a
        .calibration
        .as_deref()
        .map(|d| CalibrationFolder::read(d).map(|f| f.cameras))
        .transpose()?;
    Ok(Some(crate::daemon::live::LiveOptions {
        target,
        guide: GuideOptions {
            target_uncertainty_px: a.target_uncertainty_px,
            lens_model,
            rig_tolerance: crate::daemon::live::rig_tolerance(pipeline.rig()),
            ..Default::default()
        },
        calibration,
        drift: DriftOptions {
            tolerance_deg: a.drift_tolerance_deg,
            ..Default::default()
        },
    }))
}

pub fn run(a: DaemonArgs) -> anyhow::Result<()> {
    let token = a.token_file.as_deref().map(read_token).transpose()?;
    check_listen(&a.listen, token.as_deref())?;
    let rig = Rig::load(&a.rig)?;
    let storage = a
        .storage
        .clone()
        .unwrap_or_else(|| rig.storage.root.clone());
    let studio = studio_options(a.sim_frames, a.sim_dance_poses, a.sim_target.as_deref())?;
    #[allow(unused_mut)]
    let mut continuous_trigger = !a.manual_trigger;
    #[allow(unused_mut)]
    let mut follow: Option<BoxFollow> = None;
    #[cfg(feature = "cluster")]
    if a.cluster.is_some() {
        match a.studio_sync {
            // The studio fires this host's trigger.
            SyncArg::StudioTriggers => continuous_trigger = false,
            // The studio's box pulses the cameras: its pulses are this host's triggers.
            SyncArg::TriggerBox => {
                follow = Some(BoxFollow {
                    sim_miss: a.sim_miss_pulses,
                })
            }
        }
    }
    let (mut state, _feed) = daemon_state_following(
        rig,
        storage,
        a.speed,
        continuous_trigger,
        &studio,
        follow.as_ref(),
        |p| live_options(&a, p),
    )?;
    state.token = token;
    state.allow_hosts = a.allow_host.clone();
    let state = Arc::new(state);
    let stop = shutdown_flag()?;

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let result = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind(a.listen).await?;
        let bound = listener.local_addr()?;
        tracing::info!("listening on http://{bound}");
        if let Some(p) = &a.port_file {
            crate::record::atomic::write_atomic(p, bound.to_string().as_bytes())?;
        }
        #[cfg(feature = "cluster")]
        let agent = match (&a.cluster, &a.host_id) {
            (Some(url), Some(host)) => Some(
                crate::cluster::host::HostAgent::start(
                    crate::cluster::host::HostConfig {
                        url: url.clone(),
                        studio: a.studio_id.clone(),
                        host: host.clone(),
                        clock: crate::cluster::host::HostClock::with_offset(a.sim_clock_offset_ns),
                        pulses: _feed.clone(),
                    },
                    state.clone(),
                )
                .await?,
            ),
            _ => None,
        };
        sd_notify("READY=1");
        let watchdog_us: Option<u64> = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|v| v.parse().ok());
        let shutdown = async move {
            let mut ticks = 0u64;
            loop {
                tokio::time::sleep(Duration::from_millis(100)).await;
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                ticks += 1;
                if let Some(us) = watchdog_us {
                    // Ping at half the watchdog period.
                    if ticks * 100_000 >= us / 2 {
                        sd_notify("WATCHDOG=1");
                        ticks = 0;
                    }
                }
            }
            sd_notify("STOPPING=1");
        };
        serve(listener, state.clone(), shutdown).await?;
        #[cfg(feature = "cluster")]
        if let Some(agent) = agent {
            agent.shutdown().await;
        }
        anyhow::Ok(())
    });
    // Finish a recording in progress and stop the capture threads.
    match Arc::try_unwrap(state) {
        Ok(s) => s.pipeline.shutdown(),
        Err(s) => {
            let _ = s.pipeline.stop_recording();
        }
    }
    result
}
