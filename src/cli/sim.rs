//! `parallax sim session|scene|phone|bench`: simulated calibration sessions, scene datasets and
//! RGB-D phone streams with exact ground truth, and the renderer's throughput benchmark.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use parallax_calib::Target;
use parallax_core::rig::Rig;
use parallax_sim::phone::{write_phone_as, PhoneFormat, PhoneOptions};
use parallax_sim::render::BoardWarp;
use parallax_sim::session::bench::bench_session;
use parallax_sim::session::rig::rig_cameras;
use parallax_sim::session::scene::{write_scene_with, SimSceneOptions};
use parallax_sim::session::{SimSession, SimSessionOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct SimArgs {
    #[command(subcommand)]
    pub command: SimCommand,
}

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// A calibration session: the board dance rendered by every camera of a rig, with truth.
    Session(SessionArgs),
    /// A textured-room scene dataset (nerfstudio transforms.json + removal ground truth).
    Scene(SceneArgs),
    /// An RGB-D phone stream (RGB, 256x192 depth, confidence, poses).
    Phone(PhoneArgs),
    /// Renderer throughput: an N-camera, P-pose session in memory; prints frames/s.
    Bench(BenchArgs),
}

/// `--rig`: a rig file, or `planar_4x2` for the bench's array8_4x2 preset.
const PRESET_PLANAR_4X2: &str = "planar_4x2";

#[derive(Args, Debug)]
pub struct SessionArgs {
    /// Rig file (rigs/*.toml) or the preset `planar_4x2` (the bench's array8_4x2).
    #[arg(long)]
    pub rig: String,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Target file (calib/targets/*.toml); default: the asymmetric 11x8 4 cm chessboard
    /// (calib/targets/checkerboard-11x8-40mm.toml), which every camera numbers alike.
    #[arg(long)]
    pub target: Option<PathBuf>,
    /// Board poses.
    #[arg(long, default_value_t = 40)]
    pub poses: usize,
    /// Seed (default: the rig's `[sim] seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Corner noise σ in observations.json, px.
    #[arg(long, default_value_t = DEFAULT_NOISE_PX)]
    pub noise_px: f64,
    /// Board warp (mrcal calobject_warp) kx,ky in millimetres.
    #[arg(long, value_delimiter = ',', num_args = 2)]
    pub warp_mm: Option<Vec<f64>>,
    /// Write only the JSON and cameramodel files.
    #[arg(long)]
    pub no_images: bool,
    /// Record the images through the capture path (sim backend → pipeline → recorder): OUT
    /// becomes a recorded session (manifest.json, frames.csv, events.jsonl,
    /// cams/<rig camera id>/<frameset:08>.png) plus the truth files, keyed by frameset.
    /// Needs a software-triggered rig file.
    #[arg(long, conflicts_with = "no_images")]
    pub via_capture: bool,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
}

/// `sim session --noise-px` default: the corner noise of a sharp render, px.
pub const DEFAULT_NOISE_PX: f64 = 0.3;

#[derive(Args, Debug)]
pub struct SceneArgs {
    /// Rig file (rigs/*.toml) or `planar_4x2`.
    #[arg(long)]
    pub rig: String,
    #[arg(long)]
    pub out: PathBuf,
    /// Output width in pixels (height follows the aspect ratio); default: the rig's.
    #[arg(long)]
    pub width: Option<u32>,
    /// Rig poses along the path.
    #[arg(long, default_value_t = 5)]
    pub framesets: usize,
    /// Add an object that moves across framesets (dynamic mask per frame).
    #[arg(long)]
    pub moving_object: bool,
    /// Azimuth the rig's path sweeps around the room's centre (degrees; 40 = a short pan in
    /// front of the crate).
    #[arg(long, default_value_t = 40.0)]
    pub sweep_deg: f64,
    /// Orbit the crate: the framesets spread evenly over the full circle (overrides
    /// --sweep-deg with 360·(n−1)/n), so the background behind it is seen from the far side.
    #[arg(long)]
    pub orbit: bool,
    /// RGB supersampling per axis.
    #[arg(long, default_value_t = 2)]
    pub supersample: u32,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Record the RGB frames through the capture path (OUT becomes a recorded session with
    /// cams/<rig camera id>/<frameset:08>.png); depth, masks and clean frames and
    /// transforms.json are written by the simulator beside it. Needs a software-triggered rig.
    #[arg(long)]
    pub via_capture: bool,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
    /// Print what was written as JSON on stdout (the dataset, its views, and with
    /// `--via-capture` the recording's counts).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct PhoneArgs {
    /// Output folder (with an app format, the truth goes under OUT/sim-truth/).
    #[arg(long)]
    pub out: PathBuf,
    /// What to write: a phone app's export, read back by `parallax ingest` like a phone's, or
    /// Parallax's own layout.
    #[arg(long, value_enum, default_value_t = PhoneFormatArg::R3d)]
    pub format: PhoneFormatArg,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
    /// Print what was written as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Phone rig file (takes the first camera's lens, size and depth stream); default: an
    /// iPhone-like 640x480 camera with 256x192 depth.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// RGB width in pixels (the lens is scaled).
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub moving_object: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// `sim phone --format`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PhoneFormatArg {
    /// Record3D `.r3d` (OUT/capture.r3d): RGB, depth, confidence, timestamps.
    R3d,
    /// Record3D folder export (metadata.json, rgb/, depth/).
    Record3d,
    /// Stray Scanner (camera_matrix.csv, odometry.csv, depth/, confidence/; RGB is a video
    /// ingest does not decode).
    Stray,
    /// Parallax's own layout (rgb/, depth/, confidence/, depth_truth/, phone.json,
    /// transforms.json).
    Parallax,
}

impl From<PhoneFormatArg> for PhoneFormat {
    fn from(f: PhoneFormatArg) -> Self {
        match f {
            PhoneFormatArg::R3d => PhoneFormat::R3d,
            PhoneFormatArg::Record3d => PhoneFormat::Record3d,
            PhoneFormatArg::Stray => PhoneFormat::Stray,
            PhoneFormatArg::Parallax => PhoneFormat::Parallax,
        }
    }
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Rig file or `planar_4x2`.
    #[arg(long, default_value = PRESET_PLANAR_4X2)]
    pub rig: String,
    #[arg(long, default_value_t = 40)]
    pub poses: usize,
    /// Also PNG-encode every frame (timed separately).
    #[arg(long)]
    pub encode: bool,
}

fn session_options(rig: &str) -> Result<SimSessionOptions> {
    if rig == PRESET_PLANAR_4X2 {
        return Ok(SimSessionOptions::planar_4x2());
    }
    let r = Rig::load(rig).with_context(|| format!("loading rig {rig}"))?;
    Ok(SimSessionOptions::from_rig(&r)?)
}

fn scene_options(rig: &str, width: Option<u32>) -> Result<SimSceneOptions> {
    if rig == PRESET_PLANAR_4X2 {
        let s = SimSessionOptions::planar_4x2();
        let cams = s
            .cameras
            .iter()
            .map(|c| {
                parallax_sim::session::scene::SceneCamera::from_lens(
                    &format!("cam{}", c.id),
                    &c.lens,
                    c.cam_from_rig,
                    c.width,
                    c.height,
                    width,
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        return Ok(SimSceneOptions {
            cameras: cams,
            framesets: 5,
            moving_object: false,
            supersample: 2,
            test_every: parallax_sim::session::scene::DEFAULT_TEST_EVERY,
            sweep_deg: 40.0,
            seed: 0,
        });
    }
    let r = Rig::load(rig).with_context(|| format!("loading rig {rig}"))?;
    Ok(SimSceneOptions::from_rig(&r, width)?)
}

fn phone_options(a: &PhoneArgs) -> Result<PhoneOptions> {
    let mut o = PhoneOptions::default();
    if let Some(path) = &a.rig {
        let rig = Rig::load(path).with_context(|| format!("loading rig {}", path.display()))?;
        let cams = rig_cameras(&rig)?;
        let Some(c) = cams.first() else {
            bail!("{}: no cameras", path.display())
        };
        o.rgb_lens = c.lens.clone();
        o.rgb_width = c.width;
        o.rgb_height = c.height;
        o.imaging = c.imaging.clone();
        if let Some(d) = rig.cameras[0].depth.as_ref() {
            o.depth_width = d.width;
            o.depth_height = d.height;
            o.range_m = d.range_m;
        }
        o.seed = rig.sim.as_ref().map_or(0, |s| s.seed);
    }
    if let Some(w) = a.width {
        let s = w as f64 / o.rgb_width as f64;
        for (i, p) in o.rgb_lens.params.iter_mut().enumerate().take(4) {
            *p = if i < 2 { *p * s } else { (*p + 0.5) * s - 0.5 };
        }
        o.rgb_height = (o.rgb_height as f64 * s).round() as u32;
        o.rgb_width = w;
    }
    o.frames = a.frames;
    o.moving_object = a.moving_object;
    if a.seed != 0 {
        o.seed = a.seed;
    }
    Ok(o)
}

/// `parallax ingest --format` for a `sim phone --format`.
fn ingest_format(f: PhoneFormatArg) -> Option<&'static str> {
    match f {
        PhoneFormatArg::R3d => Some("r3d"),
        PhoneFormatArg::Record3d => Some("record3d"),
        PhoneFormatArg::Stray => Some("stray"),
        PhoneFormatArg::Parallax => None,
    }
}

/// A progress bar on stderr for a render of images (hidden when stderr is not a terminal).
fn render_bar(what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} images {{per_sec}} eta {{eta}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

fn ensure_dir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))
}

pub fn run(args: SimArgs) -> Result<()> {
    match args.command {
        SimCommand::Session(a) => simulate_session(&a),
        SimCommand::Scene(a) => {
            super::refuse_non_empty(&a.out, a.force)?;
            let mut o = scene_options(&a.rig, a.width)?;
            o.framesets = a.framesets;
            o.moving_object = a.moving_object;
            o.supersample = a.supersample;
            o.sweep_deg = if a.orbit {
                360.0 * (a.framesets.max(1) - 1) as f64 / a.framesets.max(1) as f64
            } else {
                a.sweep_deg
            };
            if let Some(s) = a.seed {
                o.seed = s;
            }
            if a.via_capture {
                return super::sim_capture::scene(&a.rig, o, &a.out, a.json);
            }
            ensure_dir(&a.out)?;
            let t = Instant::now();
            let bar = render_bar("render");
            let n = write_scene_with(&o, &a.out, &|d, total| {
                bar.set_length(total as u64);
                bar.set_position(d as u64);
            })?;
            bar.finish_and_clear();
            let transforms = a.out.join("transforms.json");
            let seconds = t.elapsed().as_secs_f64();
            if a.json {
                let v = serde_json::json!({
                    "dataset": a.out, "transforms": transforms, "views": n,
                    "framesets": o.framesets, "recording": null, "seconds": seconds,
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!("{}: {n} views in {seconds:.1} s", transforms.display());
            }
            Ok(())
        }
        SimCommand::Phone(a) => {
            super::refuse_non_empty(&a.out, a.force)?;
            let o = phone_options(&a)?;
            ensure_dir(&a.out)?;
            let t = Instant::now();
            let w = write_phone_as(&o, &a.out, a.format.into())?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&w)?);
                return Ok(());
            }
            println!(
                "{}: {} frames in {:.1} s",
                w.input.display(),
                w.frames,
                t.elapsed().as_secs_f64()
            );
            if let Some(f) = ingest_format(a.format) {
                println!(
                    "  ingest it: parallax ingest --format {f} --input {} --out SESSION (truth in {})",
                    w.input.display(),
                    w.truth.display()
                );
            }
            Ok(())
        }
        SimCommand::Bench(a) => {
            let mut o = session_options(&a.rig)?;
            o.dance.n_poses = a.poses;
            let r = bench_session(o, a.encode)?;
            let mpx = r.width as f64 * r.height as f64 * 1e-6;
            println!(
                "parallax sim bench --rig {} --poses {}{}",
                a.rig,
                a.poses,
                if a.encode { " --encode" } else { "" }
            );
            println!(
                "{} cameras x {} poses = {} frames of {}x{} ({mpx:.2} Mpx), {} threads",
                r.cameras,
                r.frames / r.cameras.max(1),
                r.frames,
                r.width,
                r.height,
                r.threads
            );
            println!(
                "dance+observations {:.2} s, ray maps {:.2} s, render {:.2} s, png {:.2} s",
                r.setup_s, r.raymap_s, r.render_s, r.encode_s
            );
            let b = r.frame_breakdown_s;
            println!(
                "one frame on one thread: radiance {:.0} ms, blur {:.0} ms, noise {:.0} ms, 8-bit {:.0} ms",
                b[0] * 1e3,
                b[1] * 1e3,
                b[2] * 1e3,
                b[3] * 1e3
            );
            println!(
                "frames/s (ray maps + render): {:.2}   ({:.1} Mpx/s)",
                r.frames_per_s(),
                r.mpx_per_s()
            );
            if a.encode {
                let total = r.raymap_s + r.render_s + r.encode_s;
                println!(
                    "frames/s including PNG encoding: {:.2}",
                    r.frames as f64 / total
                );
            }
            Ok(())
        }
    }
}

/// `parallax sim session` (and the demo's held-out views): the dance rendered by every camera
/// of the rig into `a.out`.
pub fn simulate_session(a: &SessionArgs) -> Result<()> {
    super::refuse_non_empty(&a.out, a.force)?;
    let mut o = session_options(&a.rig)?;
    o.target = match &a.target {
        Some(t) => Target::load(t)?,
        None => parallax_sim::session::array_board(),
    };
    if let Some(w) = &a.warp_mm {
        o.warp = BoardWarp {
            kx_m: w[0] * 1e-3,
            ky_m: w[1] * 1e-3,
        };
    }
    o.noise_px = a.noise_px;
    o.dance.n_poses = a.poses;
    if let Some(s) = a.seed {
        o.seed = s;
    }
    if a.via_capture {
        return super::sim_capture::session(&a.rig, o, &a.out);
    }
    ensure_dir(&a.out)?;
    let t = Instant::now();
    let s = SimSession::new(o)?;
    let n = if a.no_images {
        s.write_files(&a.out)?;
        0
    } else {
        let bar = render_bar("render");
        let n = s.write_with(&a.out, &|d, total| {
            bar.set_length(total as u64);
            bar.set_position(d as u64);
        })?;
        bar.finish_and_clear();
        n
    };
    println!(
        "{}: {} cameras, {} poses, {} observations, {n} images in {:.1} s",
        a.out.display(),
        s.options.cameras.len(),
        s.poses.len(),
        s.observations.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
