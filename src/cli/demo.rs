//! `parallax demo`: the main job end to end on a simulated rig, the way a studio runs it: a
//! capture daemon (sim backend) driven through its HTTP API, then the same commands a user
//! runs by hand (each printed before it runs), then the figures that say how well each stage
//! did:
//!
//! 1. the daemon (`parallax daemon`'s state, in-process on a loopback port): its sim cameras
//!    show the rig file's simulated studio — the calibration dance while a calibration session
//!    records, the room with its removable crate otherwise (`--sim-frames studio`);
//! 2. a calibration session recorded through the API (`POST /record/start` kind calibration,
//!    one `POST /trigger` per board pose, `POST /record/stop`);
//! 3. `calibrate --session REC` — the recording read through the recording reader, target
//!    detection, bundle adjustment with the rig file's priors, lens-model selection;
//! 4. `rectify` — held-out views (a second dance, another seed) through the common
//!    rectification, with the residual vertical disparity of corresponding corners;
//! 5. a scene session recorded through the API (the static array facing the crate), then
//!    `recon --dataset REC --calibration CAL --remove-box B` — the recording joined with the
//!    calibration (world = the calibrated rig frame), a radiance field trained on it with the
//!    crate removed. The box is what a user would draw around the crate: its place on the
//!    set's floor plan, in the rig's frame;
//! 6. `recon --surface` on the same recording and calibration: a NeuS-style SDF of the room
//!    meshed to `surface/mesh.ply` in the calibrated rig frame (`--surface-steps 0` skips it);
//! 7. the light-field stage (rectify the scene recording, disparity, a camera rendered from
//!    the others).
//!
//! The simulator's truth (written by the studio under each session's `sim-truth/`) is read
//! only at the end, to score: calibration against the true lenses and poses, held-out
//! disparity, and the PSNR of the removed region against the object-free room.

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::daemon::client::Client;
use parallax_calib::rectify::depth::{DepthBinFigures, PairDepthReport};
use parallax_calib::rectify::recording::{rectify_recording, RectificationReport, RectifyOptions};
use parallax_calib::stage::{CalibrateStageOptions, CalibrateStageReport};
use parallax_recon::job::{
    reconstruct_recording, CamerasUsed, ReconJobOptions, ReconMode, ReconReport, RemovalOptions,
};
use parallax_recon::lightfield::stage::{run_rectified_stage, StageOptions, StageReport};
use parallax_recon::recording::RecordingOptions;
use parallax_recon::surface::stage::SurfaceOptions;

/// `parallax demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Rig file of a simulated array.
    #[arg(long, default_value = "rigs/sim-planar-4x2.toml")]
    pub rig: PathBuf,
    /// Output folder (one sub-folder per stage; the daemon's sessions under `sessions/`).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Calibration target file.
    #[arg(long, default_value = "calib/targets/checkerboard-11x8-40mm.toml")]
    pub target: PathBuf,
    /// Board poses of the calibration dance: the most the session records (it stops when the
    /// daemon's live guide says done), or all of them with `--no-guide`.
    #[arg(long, default_value_t = 40)]
    pub poses: usize,
    /// Record every pose of the dance instead of stopping when the live guide says done.
    #[arg(long)]
    pub no_guide: bool,
    /// Image width of the reconstruction views, px (the recorded frames are area-averaged
    /// down to it: it must divide the rig's width by an integer).
    #[arg(long, default_value_t = 64)]
    pub recon_width: u32,
    /// Training steps of the radiance field.
    #[arg(long, default_value_t = 900)]
    pub recon_steps: usize,
    /// The light-field stage on the scene recording: its framesets rectified at 1/N of the
    /// recorded size, every camera's disparity, camera 1 rendered from the other seven
    /// (0: skip the stage).
    #[arg(long, default_value_t = DEMO_LF_DOWNSAMPLE)]
    pub lightfield_downsample: u32,
    /// Training steps of the surface stage on the scene recording (a NeuS-style SDF meshed
    /// to OUT/surface/mesh.ply in the calibrated rig frame; 0: skip the stage).
    #[arg(long, default_value_t = DEMO_SURFACE_STEPS)]
    pub surface_steps: usize,
}

/// Default of `--surface-steps`: the room's geometry at the demo's 64 px views settles within
/// a few hundred steps from the radiance-field start; more buys little at 10 cm voxels.
const DEMO_SURFACE_STEPS: usize = 300;
/// SDF vertices along the scene box's longest side (about 14 cm voxels over the 6.7 m box,
/// what a 64 px view resolves at a few metres).
const DEMO_SURFACE_GRID: usize = 48;
/// Where the surface stage writes.
const DEMO_SURFACE_DIR: &str = "surface";

/// Default of `--lightfield-downsample`: 2048×1536 frames matched at 256×192, where SGM over
/// the demo's 0.5–7 m range takes seconds per view on two cores (the 512×384 figure of issue
/// 14 is `parallax bench lightfield`'s).
const DEMO_LF_DOWNSAMPLE: u32 = 8;
/// The camera the light-field stage renders from the others: row 0, column 1 (inside the
/// outline of the other seven, on its edge).
const DEMO_LF_HELD_OUT: u32 = 1;

/// Board poses of the held-out session the rectification is measured on.
const HELDOUT_POSES: usize = 2;
/// Held-out 3-D points for the disparity figure: in front of the array, 0.8–6 m.
const HELDOUT_POINTS: usize = 4000;
/// Its seed: any other than the rig's, so no view repeats the calibration's.
const HELDOUT_SEED: u64 = 4242;
/// Framesets of the scene session (the static array: the same views, new sensor noise).
const DEMO_SCENE_FRAMESETS: usize = 8;
/// Field vertices along the scene box's longest side.
const DEMO_RECON_GRID: usize = 64;
/// Depth range the scene box spans in front of the array: the studio room is about 6 m deep
/// (what a user knows of their room; the default 0.5–5 m would cut off its far wall).
const DEMO_DEPTH_RANGE_M: [f64; 2] = [0.5, 7.0];
/// Margin a user's box keeps around the crate, m (a box drawn by hand is loose).
const REMOVE_BOX_MARGIN_M: f64 = 0.05;
/// Triggers sent but not yet seen as written framesets, at most. A frame the sim drops never
/// arrives, and its frameset closes (incomplete) only when that camera's next frame moves
/// past it, i.e. after the next trigger: waiting for each frameset before the next trigger
/// would stall on a drop. Two in flight let a drop close while bounding what queues up
/// (the daemon's frame and writer queues hold far more than two framesets); a burst of drops
/// is waited out by [`IDLE_SETTLE`].
const MAX_IN_FLIGHT: u64 = 2;
/// A wait ends when nothing moved (frames received, framesets written) for this long: a
/// trigger whose frames were all dropped never becomes a frameset. The sim renders a
/// trigger's frames in one go, every camera in turn, before any arrives: the dance or the
/// studio's first room image at 2048×1536 for 8 cameras took up to a minute per trigger on a
/// loaded machine (release build, 2 cores shared with other builds; several in a debug
/// build), so a shorter wait ends while frames are still coming. A wait that ends for a real
/// loss costs this once. (The last framesets of a session are not waited on this long: see
/// [`IDLE_SETTLE`].)
const NO_PROGRESS: Duration = Duration::from_secs(300);
/// Least time between two poses of a guided calibration session: the daemon's live worker
/// takes at most one frameset per preview interval ([`crate::capture::pipeline::PREVIEW_INTERVAL`],
/// 250 ms), plus a margin for frame delivery.
pub const GUIDED_POSE_SPACING: Duration = Duration::from_millis(400);
/// Once every trigger sent has fired, how long nothing may move before the demo goes on
/// with a frameset still open (one of its frames was dropped): the next trigger, or the stop.
/// Frames of a fired trigger arrive within milliseconds, the writer's PNG encoding of a
/// 2048 px frameset within a second.
const IDLE_SETTLE: Duration = Duration::from_secs(3);
/// Poll period of `GET /status` while waiting.
const POLL: Duration = Duration::from_millis(50);

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// A daemon serving on a loopback port of this process, stopped on drop.
pub struct LocalDaemon {
    pub client: Client,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
    state: Option<Arc<crate::daemon::AppState>>,
}

impl LocalDaemon {
    /// Serves `state` on 127.0.0.1 at a free port.
    pub fn start(state: crate::daemon::AppState) -> Result<LocalDaemon> {
        let state = Arc::new(state);
        let std_listener = std::net::TcpListener::bind("127.0.0.1:0")?;
        std_listener.set_nonblocking(true)?;
        let addr = std_listener.local_addr()?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let st = state.clone();
        let thread =
            std::thread::Builder::new()
                .name("daemon".into())
                .spawn(move || -> Result<()> {
                    let rt = tokio::runtime::Builder::new_multi_thread()
                        .worker_threads(2)
                        .enable_all()
                        .build()?;
                    rt.block_on(async move {
                        let listener = tokio::net::TcpListener::from_std(std_listener)?;
                        crate::daemon::serve(listener, st, async move {
                            let _ = rx.await;
                        })
                        .await?;
                        anyhow::Ok(())
                    })
                })?;
        Ok(LocalDaemon {
            client: Client::new(addr.to_string(), None),
            stop: Some(tx),
            thread: Some(thread),
            state: Some(state),
        })
    }

    /// Stops serving and the capture threads.
    pub fn shutdown(mut self) -> Result<()> {
        self.stop_server()?;
        if let Some(Ok(s)) = self.state.take().map(Arc::try_unwrap) {
            s.pipeline.shutdown();
        }
        Ok(())
    }

    fn stop_server(&mut self) -> Result<()> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            t.join()
                .map_err(|_| anyhow::anyhow!("the daemon thread panicked"))??;
        }
        Ok(())
    }
}

impl Drop for LocalDaemon {
    fn drop(&mut self) {
        let _ = self.stop_server();
    }
}

/// One session recorded through the daemon's API, as a user records it: start, one trigger
/// per frameset (at most [`MAX_IN_FLIGHT`] not yet written, so nothing queues up and a dropped
/// frame is counted, not waited on), stop. Returns the session folder.
pub fn record_session(client: &Client, id: &str, kind: &str, triggers: usize) -> Result<PathBuf> {
    record_session_until(client, id, kind, triggers, &|_| Ok(false)).map(|(dir, _)| dir)
}

/// When the guided calibration session stopped.
#[derive(Clone, Debug)]
pub struct GuidedStop {
    /// Triggers sent (board poses shown).
    pub triggers: usize,
    /// The guide's report when it said done (`None`: it never did within the pose budget).
    pub done: Option<Value>,
    /// The guide's last report.
    pub last: Value,
}

/// A calibration session recorded as the live guide directs, the way a user follows
/// `parallax ctl guide`: one board pose per trigger, and before each next pose the guide is
/// let catch up with every frameset it took (`/status` `live_jobs_pending` 0) and the poses
/// are held at least [`GUIDED_POSE_SPACING`] apart (the daemon's live worker looks at most
/// once per preview interval, so a faster dance would be partly unseen); the session stops
/// when the guide says `done` (every camera's worst σ in its useful region below the daemon's
/// target), or after `max_poses`.
pub fn record_guided_session(
    client: &Client,
    id: &str,
    max_poses: usize,
) -> Result<(PathBuf, GuidedStop)> {
    let report = std::cell::RefCell::new((None::<Value>, Value::Null));
    let last_pose = std::cell::Cell::new(Instant::now());
    let check = |written: u64| -> Result<bool> {
        // Called just before each trigger after the first: hold the pose shown last.
        let held = last_pose.get().elapsed();
        if held < GUIDED_POSE_SPACING {
            std::thread::sleep(GUIDED_POSE_SPACING - held);
        }
        last_pose.set(Instant::now());
        if written == 0 {
            return Ok(false);
        }
        let t0 = Instant::now();
        let st = loop {
            let r = client.get("/status")?;
            if r.status != 200 {
                bail!("GET /status: HTTP {}: {}", r.status, r.text());
            }
            let st = r.json()?;
            let pending = st
                .get("live_jobs_pending")
                .and_then(Value::as_u64)
                .context("GET /status: no `live_jobs_pending` (daemon without --target?)")?;
            if pending == 0 || t0.elapsed() > NO_PROGRESS {
                break st;
            }
            std::thread::sleep(POLL);
        };
        let g = st.get("calibration_guide").cloned().unwrap_or(Value::Null);
        let done = g.get("done").and_then(Value::as_bool) == Some(true);
        let mut r = report.borrow_mut();
        if done && r.0.is_none() {
            r.0 = Some(g.clone());
        }
        r.1 = g;
        Ok(done)
    };
    let (dir, triggers) = record_session_until(client, id, "calibration", max_poses, &check)?;
    let (done, last) = report.into_inner();
    Ok((
        dir,
        GuidedStop {
            triggers,
            done,
            last,
        },
    ))
}

/// [`record_session`], stopping early once `stop(framesets written)` says so (asked before
/// each trigger after the first). Returns the session folder and the triggers sent.
fn record_session_until(
    client: &Client,
    id: &str,
    kind: &str,
    triggers: usize,
    stop: &dyn Fn(u64) -> Result<bool>,
) -> Result<(PathBuf, usize)> {
    let ok = |r: crate::daemon::client::HttpResponse, what: &str| -> Result<Value> {
        if !(200..300).contains(&r.status) {
            bail!("{what}: HTTP {}: {}", r.status, r.text());
        }
        r.json()
    };
    let t0 = Instant::now();
    let deadline = Instant::now() + NO_PROGRESS;
    while client.get("/readyz")?.status != 200 {
        if Instant::now() > deadline {
            bail!(
                "the daemon's cameras did not connect: {}",
                client.get("/readyz")?.text()
            );
        }
        std::thread::sleep(POLL);
    }
    let body = serde_json::json!({"id": id, "kind": kind});
    println!("\n$ curl -X POST {}/record/start -d '{body}'", client.addr);
    ok(
        client.post("/record/start", Some(&body))?,
        "POST /record/start",
    )?;
    let progress = || -> Result<(u64, u64)> {
        let st = ok(client.get("/status")?, "GET /status")?;
        let written = st
            .pointer("/recording/framesets_written")
            .and_then(Value::as_u64)
            .unwrap_or(0);
        let frames = st.get("frames_total").and_then(Value::as_u64).unwrap_or(0);
        Ok((written, frames))
    };
    // Waits until `done(written, time since anything moved)` or nothing moved for
    // NO_PROGRESS; false on the latter.
    let wait = |done: &dyn Fn(u64, Duration) -> Result<bool>| -> Result<bool> {
        let mut last = progress()?;
        let mut since = Instant::now();
        while !done(last.0, since.elapsed())? {
            if since.elapsed() > NO_PROGRESS {
                return Ok(false);
            }
            std::thread::sleep(POLL);
            let now = progress()?;
            if now != last {
                last = now;
                since = Instant::now();
            }
        }
        Ok(true)
    };
    // Every trigger sent has fired and nothing moved for IDLE_SETTLE: the framesets still open
    // lost a frame (a burst of drops can take a camera's next frames too, so waiting for the
    // next frameset would wait NO_PROGRESS); they close when that camera's next frame comes or
    // at the stop.
    let idle = |quiet: Duration| -> Result<bool> {
        if quiet <= IDLE_SETTLE {
            return Ok(false);
        }
        let st = ok(client.get("/status")?, "GET /status")?;
        Ok(st.get("triggers_queued").and_then(Value::as_u64) == Some(0))
    };
    println!(
        "$ curl -X POST {}/trigger -d '{{\"count\": 1}}'   # × {triggers}, at most {MAX_IN_FLIGHT} in flight",
        client.addr
    );
    let mut stalls = 0;
    let mut sent = 0u64;
    for k in 0..triggers as u64 {
        if !wait(&|w, quiet| Ok(w + MAX_IN_FLIGHT > k || idle(quiet)?))? {
            stalls += 1;
        }
        if k > 0 && stop(progress()?.0)? {
            break;
        }
        sent += 1;
        ok(
            client.post("/trigger", Some(&serde_json::json!({"count": 1})))?,
            "POST /trigger",
        )?;
        eprint!("\r  {id}: {}/{triggers} triggers sent", k + 1);
    }
    // Until every trigger's frameset is written, or the daemon is idle (above): the stop
    // closes what is still open (it fires what is queued and closes the sets open up to the
    // last trigger), so the session keeps it instead of waiting NO_PROGRESS on it.
    if !wait(&|w, quiet| Ok(w >= sent || idle(quiet)?))? {
        stalls += 1;
    }
    eprintln!();
    println!("$ curl -X POST {}/record/stop", client.addr);
    let summary = ok(client.post("/record/stop", None)?, "POST /record/stop")?;
    let dir = summary
        .get("dir")
        .and_then(Value::as_str)
        .context("POST /record/stop: no `dir` in the answer")?;
    println!(
        "  session {id}: {sent} triggers, {} framesets written ({} complete), {stalls} waits \
         ended without progress, {:.1} s",
        summary["framesets_written"],
        summary["framesets_complete"],
        t0.elapsed().as_secs_f64()
    );
    Ok((PathBuf::from(dir), sent as usize))
}

/// The crate's box in the rig frame, as a user would draw it: its place on the set's floor
/// plan (the simulator's room) seen from where the array stands, loosened by
/// [`REMOVE_BOX_MARGIN_M`]. Axis-aligned in the rig frame, so it holds the turned crate.
fn user_remove_box(rig: &parallax_core::Rig) -> Result<String> {
    let Some((lo, hi)) = parallax_sim::session::studio::removable_box_in_rig(rig)? else {
        bail!("the studio's room has no removable object");
    };
    let a = lo.map(|v| v - REMOVE_BOX_MARGIN_M);
    let b = hi.map(|v| v + REMOVE_BOX_MARGIN_M);
    Ok(format!(
        "{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
        a[0], a[1], a[2], b[0], b[1], b[2]
    ))
}

/// Runs the whole chain.
pub fn run_demo(a: DemoArgs) -> Result<()> {
    if !a.rig.exists() {
        bail!("{}: rig file not found", a.rig.display());
    }
    let rig_file = parallax_core::Rig::load(&a.rig)?;
    let rig = s(&a.rig);
    let target = s(&a.target);
    let sessions = a.out.join("sessions");
    let calib = a.out.join("calibration");
    let heldout = a.out.join("heldout");
    let rectified = a.out.join("rectified");
    let recon = a.out.join("recon");
    if sessions.exists() {
        std::fs::remove_dir_all(&sessions).with_context(|| s(&sessions))?;
    }
    let mut times = Vec::new();

    println!(
        "$ parallax daemon --rig {rig} --storage {} --manual-trigger --sim-dance-poses {} --sim-target {target}{}   # in-process, loopback",
        s(&sessions),
        a.poses,
        if a.no_guide {
            String::new()
        } else {
            format!(" --target {target}")
        }
    );
    let t0 = Instant::now();
    let studio =
        super::daemon::studio_options(super::daemon::SimFrames::Studio, a.poses, Some(&a.target))?;
    let state = super::daemon::daemon_state(
        rig_file.clone(),
        sessions.clone(),
        1.0,
        false,
        &studio,
        |p| {
            if a.no_guide {
                return Ok(None);
            }
            Ok(Some(crate::daemon::live::LiveOptions {
                target: Some(parallax_calib::Target::load(&a.target)?),
                guide: parallax_calib::guide::GuideOptions {
                    rig_tolerance: crate::daemon::live::rig_tolerance(p.rig()),
                    ..Default::default()
                },
                calibration: None,
                drift: Default::default(),
            }))
        },
    )?;
    if state.studio.is_none() {
        bail!("{rig}: not a software-triggered simulated rig; the demo needs the sim studio");
    }
    let daemon = LocalDaemon::start(state)?;
    let (cal_session, guided) = if a.no_guide {
        let dir = record_session(&daemon.client, "calibration", "calibration", a.poses)?;
        (dir, None)
    } else {
        let (dir, stop) = record_guided_session(&daemon.client, "calibration", a.poses)?;
        (dir, Some(stop))
    };
    if let Some(g) = &guided {
        let get = |v: &Value, k: &str| v.get(k).map_or("?".to_string(), compact);
        match &g.done {
            Some(d) => println!(
                "  live guide: done after {} accepted poses (worst σ {} px ≤ target {} px); {} poses shown of at most {} (an unguided dance records all {})",
                get(d, "poses"),
                get(d, "worst_sigma_px"),
                get(d, "target_uncertainty_px"),
                g.triggers,
                a.poses,
                a.poses
            ),
            None => println!(
                "  live guide: not done after {} poses (worst σ {} px, target {} px: {})",
                g.triggers,
                get(&g.last, "worst_sigma_px"),
                get(&g.last, "target_uncertainty_px"),
                get(&g.last, "status")
            ),
        }
        std::fs::create_dir_all(&a.out).with_context(|| s(&a.out))?;
        let p = a.out.join("guided.json");
        let v = serde_json::json!({
            "poses_shown": g.triggers, "max_poses": a.poses,
            "done": g.done, "last": g.last,
        });
        std::fs::write(&p, serde_json::to_string_pretty(&v)?).with_context(|| s(&p))?;
    }
    times.push((
        "record calibration session (daemon)",
        t0.elapsed().as_secs_f64(),
    ));
    let t1 = Instant::now();
    let scene = record_session(&daemon.client, "scene", "scene", DEMO_SCENE_FRAMESETS)?;
    times.push(("record scene session (daemon)", t1.elapsed().as_secs_f64()));
    daemon.shutdown()?;

    // The stages, each as the library call its command makes: the command is built from the
    // stage's options, printed first and recorded in the stage's output.
    let t = Instant::now();
    let mut cal_opts = CalibrateStageOptions::recording(&cal_session, &a.target, &calib);
    cal_opts.rig = Some(a.rig.clone());
    let cal_run = {
        let _cmd = stage_command(super::calibrate::command_line(&cal_opts));
        super::calibrate::run_stage(&cal_opts)?
    };
    super::calibrate::print_run(&cal_run, &calib);
    times.push(("detect + calibrate", t.elapsed().as_secs_f64()));
    // Held-out views for the rectification figures: a second dance with another seed.
    println!(
        "\n$ parallax sim session --rig {rig} --out {} --target {target} --poses {HELDOUT_POSES} --seed {HELDOUT_SEED}",
        s(&heldout)
    );
    let t = Instant::now();
    super::sim::simulate_session(&super::sim::SessionArgs {
        rig: rig.clone(),
        out: heldout.clone(),
        target: Some(a.target.clone()),
        poses: HELDOUT_POSES,
        seed: Some(HELDOUT_SEED),
        noise_px: super::sim::DEFAULT_NOISE_PX,
        warp_mm: None,
        no_images: false,
        via_capture: false,
        force: true,
    })?;
    times.push(("simulate held-out views", t.elapsed().as_secs_f64()));
    let truth_dir = cal_session.join(parallax_sim::session::studio::TRUTH_DIR);
    let truth_file = truth_dir.join("truth.json");
    let t = Instant::now();
    let rect_opts = RectifyOptions {
        target: Some(a.target.clone()),
        truth: Some(truth_file.clone()),
        ..RectifyOptions::new(&calib, &heldout, &rectified)
    };
    let rect_run = {
        let _cmd = stage_command(super::rectify::command_line(&rect_opts));
        rectify_recording(&rect_opts)?
    };
    for w in &rect_run.warnings {
        tracing::warn!("{w}");
    }
    super::rectify::print_run(&rect_run, &rectified);
    times.push(("rectify", t.elapsed().as_secs_f64()));
    let remove_box = user_remove_box(&rig_file)?;
    let t = Instant::now();
    let mut job = ReconJobOptions::new(
        &recon,
        ReconMode::Removal(RemovalOptions {
            remove_box: Some(super::recon::parse_box(&remove_box)?),
            ..Default::default()
        }),
    );
    job.train.steps = Some(a.recon_steps);
    job.train.grid = Some(DEMO_RECON_GRID);
    let recording_opts = RecordingOptions {
        depth_range_m: Some(DEMO_DEPTH_RANGE_M),
        width: Some(a.recon_width),
        ..Default::default()
    };
    let recon_report = {
        let _cmd = stage_command(super::recon::command_line(
            &scene,
            &calib,
            &recording_opts,
            &job,
        ));
        reconstruct_recording(&scene, &calib, &recording_opts, &job, &|m| {
            tracing::info!("{m}")
        })
        .with_context(|| format!("reconstructing {}", scene.display()))?
    };
    super::recon::print_report(&recon_report, &recon)?;
    times.push(("reconstruct + remove object", t.elapsed().as_secs_f64()));
    let surface = if a.surface_steps > 0 {
        let t = Instant::now();
        let r = surface_stage(&scene, &calib, &a.out, &recording_opts, &a)?;
        times.push(("surface: SDF + mesh", t.elapsed().as_secs_f64()));
        Some(r)
    } else {
        None
    };
    let lightfield = if a.lightfield_downsample > 0 {
        let t = Instant::now();
        let r = lightfield_stage(&calib, &scene, &a.out, a.lightfield_downsample)?;
        times.push((
            "light field: rectify scene, disparity, render",
            t.elapsed().as_secs_f64(),
        ));
        Some(r)
    } else {
        None
    };

    println!("\n== Parallax demo: {} → {}", rig, a.out.display());
    for (name, secs) in &times {
        println!("  {name:<36} {secs:>7.1} s");
    }
    summarize(
        &cal_run.report,
        &rect_run.report,
        &recon_report,
        &calib,
        &rectified,
        &recon,
    );
    // The truth, from here on only.
    score_against_truth(&truth_dir, &calib)?;
    heldout_disparity(&truth_dir, &calib, &rectified)?;
    let removal = score_removal(&scene, &recon)?;
    if let Some(lf) = &lightfield {
        print_lightfield(lf, &a.out.join(DEMO_LF_DIR));
    }
    if let Some(ReconReport::Surface(r)) = &surface {
        let m = &r.surface.mesh;
        println!(
            "surface ({}): {} vertices, {} triangles, {} boundary edges (where it meets the scene box), held-out PSNR {} dB of the SDF renderer",
            m.path.display(),
            m.vertices,
            m.triangles,
            m.boundary_edges,
            r.surface
                .heldout_psnr_db
                .map_or("-".into(), |p| format!("{p:.2}"))
        );
    }
    println!(
        "object removal vs the object-free room (simulator truth, {} test views):",
        removal.views
    );
    println!(
        "  PSNR in the removed region   {:.2} dB inpaint only → {:.2} dB field with view selection",
        removal.inpaint_only_psnr_masked_db, removal.psnr_masked_db
    );
    println!(
        "  PSNR over the whole view     {:.2} dB",
        removal.psnr_full_db
    );
    // In metrics.json's `removal` / `inpaint_only` shape, so `parallax report` shows it.
    let scored = recon.join(parallax_report::recon::TRUTH_SCORE_FILE);
    let json = serde_json::json!({
        "scored_by": "parallax demo, against the sim studio's object-free room (sim-truth/clean)",
        "removal": {"psnr_masked_db": removal.psnr_masked_db,
                    "psnr_full_db": removal.psnr_full_db, "views": removal.views},
        "inpaint_only": {"psnr_masked_db": removal.inpaint_only_psnr_masked_db,
                         "views": removal.views},
    });
    std::fs::write(&scored, serde_json::to_string_pretty(&json)?).with_context(|| s(&scored))?;
    super::report::run(super::report::ReportArgs {
        run_dir: a.out.clone(),
        out: None,
    })?;
    Ok(())
}

/// The surface stage on the scene recording: the same recording and calibration as the
/// reconstruction, an SDF meshed in the calibrated rig frame (the crate kept: the mesh is of
/// the room as recorded).
fn surface_stage(
    scene: &Path,
    calib: &Path,
    out: &Path,
    recording_opts: &RecordingOptions,
    a: &DemoArgs,
) -> Result<ReconReport> {
    let dir = out.join(DEMO_SURFACE_DIR);
    let mut job = ReconJobOptions::new(&dir, ReconMode::Surface(SurfaceOptions::default()));
    job.train.steps = Some(a.surface_steps);
    job.train.grid = Some(DEMO_SURFACE_GRID);
    let _cmd = stage_command(super::recon::command_line(
        scene,
        calib,
        recording_opts,
        &job,
    ));
    reconstruct_recording(scene, calib, recording_opts, &job, &|m| {
        tracing::info!("{m}")
    })
    .with_context(|| format!("surface of {}", scene.display()))
}

/// Where the demo's light-field stage writes: the rectified scene and the stage's output.
const DEMO_LF_RECTIFIED_DIR: &str = "rectified-scene";
const DEMO_LF_DIR: &str = "lightfield";

/// The light-field stage on the scene recording `scene`: every frameset rectified with the
/// calibration at 1/`downsample` resolution, then on the first frameset every camera's
/// disparity and camera [`DEMO_LF_HELD_OUT`] rendered from the others (its own disparity
/// estimated without it) and scored against its own rectified image.
fn lightfield_stage(
    calib: &Path,
    scene: &Path,
    out: &Path,
    downsample: u32,
) -> Result<StageReport> {
    let rect = out.join(DEMO_LF_RECTIFIED_DIR);
    let lf_out = out.join(DEMO_LF_DIR);
    let rect_opts = RectifyOptions {
        downsample,
        ..RectifyOptions::new(calib, scene, &rect)
    };
    let run = {
        let _cmd = stage_command(super::rectify::command_line(&rect_opts));
        rectify_recording(&rect_opts)?
    };
    for w in &run.warnings {
        tracing::warn!("{w}");
    }
    println!(
        "  {} cameras, {} framesets rectified to {}x{}",
        run.cameras,
        run.report.framesets,
        run.report.rectification.width,
        run.report.rectification.height
    );
    let opts = StageOptions {
        held_out: Some(DEMO_LF_HELD_OUT),
        depth_range_m: (DEMO_DEPTH_RANGE_M[0], DEMO_DEPTH_RANGE_M[1]),
        ..Default::default()
    };
    let _cmd = stage_command(super::lightfield::disparity_command_line(
        &rect, None, &opts, &lf_out,
    ));
    run_rectified_stage(&rect, None, &opts, &lf_out)
        .with_context(|| format!("light field of {}", rect.display()))
}

/// The command of the stage about to run (`argv`, built from its options): printed, and
/// recorded by the stage in its output while the guard lives. A command that could not be
/// built is reported and none is recorded.
fn stage_command(argv: Result<Vec<String>>) -> Option<parallax_core::command::CommandGuard> {
    match argv {
        Ok(argv) => {
            println!("\n$ {}", super::shell_line(&argv));
            Some(parallax_core::command::enter(argv))
        }
        Err(e) => {
            tracing::warn!("{e:#}: the stage records no command");
            None
        }
    }
}

/// The light-field stage's figures: the held-out camera's PSNR beside the one-plane control.
fn print_lightfield(r: &StageReport, dir: &Path) {
    println!(
        "light field ({}): {}x{}, {} views, frame {}",
        dir.join("lightfield.json").display(),
        r.width,
        r.height,
        r.views.len(),
        r.frame
    );
    if let Some(h) = &r.held_out {
        println!(
            "  camera {} rendered from the other {}: PSNR {:.2} dB against its own image (one plane: {:.2} dB), holes {:.2} %, render {:.0} ms",
            h.view,
            h.sources.len(),
            h.psnr_db,
            h.flat_psnr_db,
            h.holes_percent,
            h.render_ms
        );
    }
}

/// Removal scored against the simulator's truth.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RemovalScore {
    pub views: usize,
    /// Mean over test views of the PSNR inside the removal mask recon used.
    pub psnr_masked_db: f64,
    pub psnr_full_db: f64,
    /// The same masked PSNR of baseline (a), each test view inpainted alone
    /// (`OUT/inpaint_only/`), over the same views.
    pub inpaint_only_psnr_masked_db: f64,
}

/// The renders `parallax recon` wrote for its test views (`renders/<camera>/<frameset>.png`)
/// against the studio's object-free image of that camera (`sim-truth/clean/<camera>.png`,
/// area-averaged to the render's size), inside the mask recon removed
/// (`masks/<camera>/<frameset>.png`) and over the whole view.
pub fn score_removal(session: &Path, recon: &Path) -> Result<RemovalScore> {
    use parallax_recon::io::read_png;
    use parallax_recon::metrics::psnr;
    use parallax_recon::recording::downsample_area;
    let truth = session.join(parallax_sim::session::studio::TRUTH_DIR);
    let renders = recon.join("renders");
    let (mut masked, mut full, mut baseline) = (Vec::new(), Vec::new(), Vec::new());
    for cam in std::fs::read_dir(&renders).with_context(|| s(&renders))? {
        let cam = cam?.path();
        let Some(id) = cam.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        if !cam.is_dir() {
            continue;
        }
        let clean_path = truth.join("clean").join(format!("{id}.png"));
        let clean = read_png(&clean_path)
            .with_context(|| s(&clean_path))?
            .to_unit_f32();
        for f in std::fs::read_dir(&cam)? {
            let f = f?.path();
            let Some(stem) = f.file_stem().and_then(|n| n.to_str()) else {
                continue;
            };
            if stem.contains('_') || f.extension().is_none_or(|e| e != "png") {
                continue;
            }
            let render = read_png(&f).with_context(|| s(&f))?.to_unit_f32();
            let mask_path = recon.join("masks").join(&id).join(format!("{stem}.png"));
            let mask = read_png(&mask_path)
                .with_context(|| s(&mask_path))?
                .to_unit_f32();
            let factor = clean.width / render.width.max(1);
            let gt = downsample_area(&clean, factor).with_context(|| {
                format!(
                    "{}: {}x{} is not an integer multiple of the render's {}x{}",
                    clean_path.display(),
                    clean.width,
                    clean.height,
                    render.width,
                    render.height
                )
            })?;
            let gt = to_rgb(&gt);
            let render = to_rgb(&render);
            let base_path = recon
                .join("inpaint_only")
                .join(&id)
                .join(format!("{stem}.png"));
            let base = to_rgb(
                &read_png(&base_path)
                    .with_context(|| s(&base_path))?
                    .to_unit_f32(),
            );
            if let (Some(p), Some(q)) = (
                psnr(&render, &gt, Some(&mask)),
                psnr(&base, &gt, Some(&mask)),
            ) {
                masked.push(p);
                baseline.push(q);
            }
            if let Some(p) = psnr(&render, &gt, None) {
                full.push(p);
            }
        }
    }
    if masked.is_empty() {
        bail!(
            "{}: no test render with a removal mask to score",
            renders.display()
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    Ok(RemovalScore {
        views: masked.len(),
        psnr_masked_db: mean(&masked),
        psnr_full_db: mean(&full),
        inpaint_only_psnr_masked_db: mean(&baseline),
    })
}

/// Grey (1 channel) replicated to RGB; RGB as is.
fn to_rgb(img: &parallax_core::ImageF32) -> parallax_core::ImageF32 {
    if img.channels == 3 {
        return img.clone();
    }
    let mut out = parallax_core::ImageF32::new(img.width, img.height, 3);
    for (o, &v) in out.data.chunks_exact_mut(3).zip(&img.data) {
        o.fill(v);
    }
    out
}

/// Residual disparity across the baseline of every adjacent pair after the common
/// rectification built from the *calibrated* models, on held-out 3-D points projected through
/// the simulator's *true* cameras; written to RDIR/heldout_disparity.json.
fn heldout_disparity(session: &Path, calib: &Path, rectified: &Path) -> Result<()> {
    use parallax_calib::calibration::truth::Truth;
    use parallax_calib::cameramodel::CameraModel;
    use parallax_calib::rectify::{disparity_residuals, rectify_array};
    use parallax_calib::CalibratedCamera;
    let truth =
        Truth::load(&session.join("truth.json")).with_context(|| s(&session.join("truth.json")))?;
    let mut true_cams = Vec::new();
    let mut cal_cams = Vec::new();
    for t in &truth.cameras {
        let path = calib.join(format!("camera-{}.cameramodel", t.id));
        let m = CameraModel::read(&path).with_context(|| s(&path))?;
        let id = u32::try_from(t.id).context("camera id")?;
        true_cams.push(CalibratedCamera {
            id,
            lens: t.lens.clone(),
            cam_from_rig: t.rt_cam_from_rig,
            width: m.image_width,
            height: m.image_height,
        });
        cal_cams.push(CalibratedCamera {
            id,
            lens: m.lens,
            cam_from_rig: m.rt_cam_from_rig,
            width: m.image_width,
            height: m.image_height,
        });
    }
    let Some(rect) = rectify_array(&cal_cams) else {
        bail!(
            "{}: the calibrated cameras do not form a planar array",
            calib.display()
        );
    };
    let centre = cal_cams
        .iter()
        .map(|c| c.cam_from_rig.inverse().transform(glam::DVec3::ZERO))
        .sum::<glam::DVec3>()
        / cal_cams.len() as f64;
    // Near points (0.8–6 m) and points at 1 km: at finite depth the rig's true off-plane
    // centre offsets (mm) leave a vertical disparity no rectification removes, so the same
    // figure with the TRUE models is printed beside it; at 1 km only rotation and intrinsics
    // errors remain.
    let cloud = |z_lo: f64, z_hi: f64| {
        let mut rng = parallax_core::Rng::new(HELDOUT_SEED);
        (0..HELDOUT_POINTS)
            .map(|_| {
                let z = rng.range(z_lo, z_hi);
                [
                    centre.x + rng.range(-0.6, 0.6) * z,
                    centre.y + rng.range(-0.4, 0.4) * z,
                    z,
                ]
            })
            .collect::<Vec<[f64; 3]>>()
    };
    let Some(true_rect) = rectify_array(&true_cams) else {
        bail!("the true cameras do not form a planar array");
    };
    println!("rectification on held-out points (worst adjacent pair, median / p99 px):");
    let mut report = serde_json::Map::new();
    for (label, z_lo, z_hi) in [("near_0.8_6m", 0.8, 6.0), ("far_1km", 1000.0, 1001.0)] {
        let points = cloud(z_lo, z_hi);
        let cal = disparity_residuals(&rect, &true_cams, &cal_cams, &points);
        let ideal = disparity_residuals(&true_rect, &true_cams, &true_cams, &points);
        let worst = |r: &[parallax_calib::rectify::PairDisparity]| {
            r.iter().fold((0.0f64, 0.0f64), |w, p| {
                (w.0.max(p.median_px), w.1.max(p.p99_px))
            })
        };
        let (wc, wi) = (worst(&cal), worst(&ideal));
        println!(
            "  {label:<12} calibrated {:.4} / {:.4}   true models {:.4} / {:.4}",
            wc.0, wc.1, wi.0, wi.1
        );
        let pairs: Vec<Value> = cal
            .iter()
            .zip(&ideal)
            .map(|(p, q)| {
                serde_json::json!({
                    "a": p.a, "b": p.b, "kind": p.kind, "points": p.points,
                    "vertical_disparity_px": {"median": p.median_px, "p99": p.p99_px},
                    "true_models_px": {"median": q.median_px, "p99": q.p99_px},
                })
            })
            .collect();
        report.insert(label.to_string(), Value::Array(pairs));
    }
    let out = rectified.join("heldout_disparity.json");
    std::fs::write(&out, serde_json::to_string_pretty(&Value::Object(report))?)
        .with_context(|| s(&out))?;
    Ok(())
}

/// Scores the calibrated models against the simulator's exact truth (score.py's metrics).
fn score_against_truth(session: &Path, calib: &Path) -> Result<()> {
    use parallax_calib::calibration::truth::{score, Truth};
    use parallax_calib::cameramodel::CameraModel;
    use parallax_calib::dataset::Dataset;
    let observations = calib.join("observations.json");
    let ds = Dataset::load(&observations).with_context(|| s(&observations))?;
    let truth =
        Truth::load(&session.join("truth.json")).with_context(|| s(&session.join("truth.json")))?;
    let mut solved = Vec::new();
    for cam in &ds.cameras {
        let path = calib.join(format!("camera-{}.cameramodel", cam.id));
        solved.push(CameraModel::read(&path).with_context(|| s(&path))?);
    }
    let sc = score(&ds, &truth, &solved);
    println!("calibration vs simulator truth (worst camera):");
    println!("  focal error                 {:.4} %", sc.focal_err_pct);
    println!("  principal point error       {:.3} px", sc.pp_err_px);
    if let (Some(r), Some(t)) = (sc.rot_err_deg, sc.trans_err_mm) {
        println!("  extrinsics error            {r:.4} deg, {t:.3} mm");
    }
    println!(
        "  projection diff (observed)  {:.3} px worst, {:.3} px median over the imager",
        sc.diff_fit_worst_observed_px, sc.diff_fit_median_px
    );
    Ok(())
}

/// Prints the headline figures of each stage from the reports the stages returned.
fn summarize(
    cal: &CalibrateStageReport,
    rect: &RectificationReport,
    recon: &ReconReport,
    calib_dir: &Path,
    rectified: &Path,
    recon_dir: &Path,
) {
    let show = |label: &str, v: Value| println!("  {label:<44} {}", compact(&v));
    let c = &cal.calibration;
    println!(
        "calibration ({}):",
        calib_dir.join("calibration.json").display()
    );
    show("lens model", serde_json::json!(c.lensmodel));
    show("residual RMS px", serde_json::json!(c.rms_px));
    show("outliers rejected", serde_json::json!(c.n_outliers));
    show("views excluded", serde_json::json!(c.dropped_views));
    show("warnings", serde_json::json!(c.warnings));
    println!(
        "rectification ({}):",
        rectified
            .join(parallax_calib::rectify::recording::RECTIFICATION_FILE)
            .display()
    );
    show(
        "rectified focal px",
        serde_json::json!(rect.rectification.f_px),
    );
    print_depth_bins(&rect.heldout_by_depth);
    println!(
        "reconstruction ({}):",
        recon_dir.join(parallax_recon::job::METRICS_FILE).display()
    );
    if let ReconReport::Field(f) = recon {
        show("held-out PSNR dB", serde_json::json!(f.heldout_psnr_db));
    }
    // A recording carries no truth: the removal's PSNR is scored by the demo below.
    if let CamerasUsed::Recording(r) = recon.cameras() {
        show("views used", serde_json::json!(r.views));
        show(
            "incomplete framesets skipped",
            serde_json::json!(r.incomplete_framesets_skipped),
        );
    }
    show("train s", serde_json::json!(recon.train_secs()));
}

/// Worst adjacent pair per depth bin of `heldout_by_depth` (medians / p99, px): the common
/// array rectification, the pairwise one, and the floor the calibrated centres predict.
fn print_depth_bins(pairs: &[PairDepthReport]) {
    let Some(n_bins) = pairs.first().map(|p| p.bins.len()) else {
        return;
    };
    println!(
        "  vertical disparity by depth, worst pair (median / p99 px): common | pairwise | floor"
    );
    for i in 0..n_bins {
        let bins: Vec<&DepthBinFigures> = pairs.iter().filter_map(|p| p.bins.get(i)).collect();
        let Some(range) = bins.first().map(|b| b.depth_m) else {
            continue;
        };
        let worst = |f: &dyn Fn(&DepthBinFigures) -> f64| {
            bins.iter().map(|b| f(b)).fold(f64::NAN, f64::max)
        };
        println!(
            "    {:<14} {:.4} / {:.4} | {:.4} / {:.4} | {:.4} / {:.4}",
            format!("{} m", compact(&serde_json::json!(range))),
            worst(&|b| b.common.median),
            worst(&|b| b.common.p99),
            worst(&|b| b.pairwise.median),
            worst(&|b| b.pairwise.p99),
            worst(&|b| b.common_floor.median),
            worst(&|b| b.common_floor.p99),
        );
    }
}

fn compact(v: &Value) -> String {
    let text = v.to_string();
    if text.len() > 160 {
        format!("{}…", &text[..160])
    } else {
        text
    }
}
