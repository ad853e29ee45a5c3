//! `parallax recon` (train a radiance field on a dataset, optionally removing an object) and
//! `parallax bench recon` (PSNR-vs-time and removal benchmark).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use parallax_calib::calibration::folder::CalibrationFolder;
use parallax_recon::bench::{run_bench, BenchOptions};
use parallax_recon::budget::BudgetClock;
use parallax_recon::calibrated::{apply_calibration, dataset_rig};
use parallax_recon::dataset::{load_dataset, write_nerfstudio, Aabb, Dataset};
use parallax_recon::dynamic::{DynamicFill, DynamicOptions, MaskMethod};
use parallax_recon::field::ShDegree;
use parallax_recon::job::{
    run_job, CamerasUsed, InpainterChoice, ReconJobOptions, ReconMode, ReconReport, RemovalOptions,
    RenderPathOptions, RendererChoice, TrainOptions,
};
use parallax_recon::recording::{RecordingOptions, RecordingReport};
use parallax_recon::removal::{RemovalConfig, RemovalMode, RoundStart};
use parallax_recon::scene::{ProceduralScene, SceneOptions};
use parallax_recon::surface::stage::{SurfaceOptions, SurfaceTruth};

/// Framesets of the simulator-room removal benchmark: rig positions 45° apart around the object.
pub const SIM_ROOM_FRAMESETS: usize = 8;
/// Its image width (px; height 3/4 of it, the planar array's aspect).
pub const SIM_ROOM_WIDTH: u32 = 64;
/// RGB supersampling per axis of the simulator room: 4 × 4 samples approximate the pixel's area
/// integral well enough that the 9–18 cm brick and plank patterns (about a pixel at 64 px)
/// look alike from every view, as a real camera's would; with 2 × 2 their aliasing differs
/// between views and caps any multi-view fit.
const SIM_ROOM_SUPERSAMPLE: u32 = 4;
/// `--dataset` name of the simulator-room removal scene.
const SIM_ROOM: &str = "sim-room";
/// Grid of the simulator room: 64 vertices along its 6.7 m box (10 cm voxels).
const SIM_ROOM_GRID: usize = 64;

/// The simulator's room (`Scene::room`, the removable crate at the centre) seen by the planar
/// 4x2 array as it orbits the crate: `framesets` positions evenly spread over 360° of azimuth
/// (closer where a wall is near), so the background behind the crate from any one view is
/// seen from the far side — the removal goal's condition. Written as a nerfstudio dataset to
/// `dir` (the same files `parallax sim scene` writes) and read back. Training options: a grid
/// of 64 vertices along the room's 6.7 m (10 cm voxels, about a pixel at 2 m), 900 steps.
pub fn sim_room_orbit_scene(
    dir: &Path,
    width: u32,
    framesets: usize,
) -> Result<parallax_recon::bench::RemovalScene> {
    let n = framesets.max(1);
    // The first and last positions would coincide at 360°.
    sim_room_scene(dir, width, n, 360.0 * (n - 1) as f64 / n as f64)
}

/// The simulator's room seen by the planar 4x2 array at `framesets` positions spread over
/// `sweep_deg` of azimuth around the crate, centred on the view from the south (40° is
/// `parallax sim scene`'s default path, 360·(n−1)/n an orbit); see [`sim_room_orbit_scene`].
pub fn sim_room_scene(
    dir: &Path,
    width: u32,
    framesets: usize,
    sweep_deg: f64,
) -> Result<parallax_recon::bench::RemovalScene> {
    use parallax_sim::session::scene::{write_scene, SceneCamera, SimSceneOptions};
    let rig = parallax_sim::session::SimSessionOptions::planar_4x2();
    let cameras = rig
        .cameras
        .iter()
        .map(|c| {
            SceneCamera::from_lens(
                &format!("cam{}", c.id),
                &c.lens,
                c.cam_from_rig,
                c.width,
                c.height,
                Some(width),
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let n = framesets.max(1);
    let opts = SimSceneOptions {
        cameras,
        framesets: n,
        moving_object: false,
        supersample: SIM_ROOM_SUPERSAMPLE,
        test_every: parallax_sim::session::scene::DEFAULT_TEST_EVERY,
        sweep_deg,
        seed: 0,
    };
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    write_scene(&opts, dir)?;
    let ds = load_dataset(dir).with_context(|| format!("loading {}", dir.display()))?;
    let bx = ds
        .removable_box
        .map(|b| b.padded(0.01))
        .context("the room dataset has no parallax_removable_box")?;
    let mut cfg = RemovalConfig::default();
    cfg.train.grid_res = SIM_ROOM_GRID;
    cfg.train.coarse_res = SIM_ROOM_GRID / 2;
    cfg.train.steps = 900;
    cfg.train.upsample_steps = vec![100];
    Ok(parallax_recon::bench::RemovalScene {
        name: format!(
            "sim room, planar 4x2 over {sweep_deg:.0} deg around the crate, {n} framesets, {width} px"
        ),
        dataset: ds,
        removal_box: bx,
        config: cfg,
    })
}

/// `parallax recon`.
#[derive(Args, Debug)]
pub struct ReconArgs {
    /// Dataset folder (nerfstudio transforms.json, Blender transforms_{train,test}.json, or an
    /// RGB-D phone session written by `parallax ingest`: RGB, depth, confidence, poses), or
    /// `procedural` / `procedural-removal` / `procedural-dynamic` (moving cube, static array of
    /// 12 cameras × `--times` framesets) for the built-in analytic scene, or `sim-room` (the
    /// simulator's room seen by the planar 4x2 array orbiting the crate, written to
    /// OUT/dataset; removes the crate).
    #[arg(long)]
    pub dataset: String,
    /// World box of the object to remove: "x0,y0,z0,x1,y1,z1" (metres). Without it, the
    /// dataset's parallax_removable_box is used only with --remove.
    #[arg(long)]
    pub remove_box: Option<String>,
    /// Remove the object given by the dataset's parallax_removable_box or user masks.
    #[arg(long)]
    pub remove: bool,
    /// Train on all inpainted views (ablation) instead of confidence-based view selection.
    #[arg(long)]
    pub no_view_selection: bool,
    /// Beyond the paper: check each inpainted pixel against the other views' depth; pixels no
    /// other view sees keep their inpainting in every selection round (helps where the
    /// background is never seen, costs where inpaintings are poor; off by default).
    #[arg(long)]
    pub multiview_check: bool,
    /// Remove moving objects: masks from temporal/multi-view inconsistency, quality-scored
    /// frame selection, then training with the masks excluded or inpainted.
    #[arg(long)]
    pub remove_dynamic: bool,
    /// What fills dynamic masks: `exclude` (masked pixels do not supervise) or `inpaint`
    /// (inpainted, trained with confidence-based view selection).
    #[arg(long, value_enum, default_value_t = DynamicFillArg::Exclude)]
    pub dynamic_fill: DynamicFillArg,
    /// How dynamic masks are found: `auto` (temporal median for static cameras, field residual
    /// otherwise), `temporal`, `field`.
    #[arg(long, value_enum, default_value_t = DynamicMethodArg::Auto)]
    pub dynamic_method: DynamicMethodArg,
    /// Also train on every frame as captured and report its scores (`naive_db`).
    #[arg(long)]
    pub dynamic_naive: bool,
    /// Framesets of `procedural-dynamic`.
    #[arg(long, default_value_t = 6)]
    pub times: usize,
    /// `sim-room`: the number of framesets (rig positions around the crate; default 8). A
    /// recording: the framesets to use, `A..B` (inclusive) or `A` (default: all).
    #[arg(long)]
    pub framesets: Option<String>,
    /// A recording: the world (= calibration rig frame) box "x0,y0,z0,x1,y1,z1" (metres);
    /// default: estimated from the cameras' fields of view over `--depth-range`.
    #[arg(long)]
    pub scene_box: Option<String>,
    /// A recording without `--scene-box`: near and far depth "NEAR,FAR" (metres) the estimated
    /// box spans in front of every camera.
    #[arg(long)]
    pub depth_range: Option<String>,
    /// A recording: view width in pixels; frames are area-averaged down by the integer factor
    /// frame width / WIDTH, which must divide both sides (default: full size).
    #[arg(long)]
    pub width: Option<u32>,
    /// Selection rounds of view selection (each drops the views below the median confidence).
    #[arg(long, default_value_t = 2)]
    pub rounds: usize,
    /// Retrain from scratch after each selection round (Weder et al.) instead of continuing.
    #[arg(long)]
    pub restart_rounds: bool,
    /// Calibration folder (`parallax calibrate --out`): each view's lens and pose come from the
    /// calibrated cameras (matched by parallax_camera_id), the rig's pose per frameset from the
    /// dataset's view of the reference camera; see parallax_recon::calibrated.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Rig file mapping the dataset's camera names to calibrated ids (default: the recording's
    /// rig.toml copy).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// 2D inpainter for removed regions: `patchmatch` (built in, textured backgrounds),
    /// OpenCV's `telea` / `ns` (binary built with `--features opencv`; python3-opencv), or
    /// `onnx` with `--onnx-model` (binary built with `--features onnx`; ONNX Runtime).
    #[arg(long, value_enum, default_value_t = InpainterArg::Patchmatch)]
    pub inpainter: InpainterArg,
    /// ONNX inpainting model for `--inpainter onnx` (LaMa's interface: image [1,3,H,W] in [0,1],
    /// mask [1,1,H,W], 1 = fill; output [1,3,H,W] in [0,1] or [0,255]).
    #[arg(long)]
    pub onnx_model: Option<PathBuf>,
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, ~/.cache/parallax-ort from
    /// tools/install-onnxruntime.sh, a Python onnxruntime package, the system library).
    #[arg(long)]
    pub onnx_runtime: Option<PathBuf>,
    /// Train (plain reconstructions: the training step's forward, backward and Adam in WGSL)
    /// and render the output and held-out views with the wgpu kernels (binary built with
    /// `--features gpu`; needs a Vulkan adapter, e.g. lavapipe from mesa-vulkan-drivers).
    /// Removal and dynamic runs train on the CPU and render on the GPU.
    #[arg(long)]
    pub gpu: bool,
    /// Also render this many cameras along a path through the training views named by
    /// `--path-views` (default: the first, middle and last training views): OUT/path/NNNN.png,
    /// _depth.png (mm) and _opacity.png. Not with --remove-dynamic.
    #[arg(long, default_value_t = 0)]
    pub render_path: usize,
    /// Comma-separated view names (train or test) the path passes through, in order.
    #[arg(long)]
    pub path_views: Option<String>,
    /// Output folder; must be empty or absent unless `--force`.
    #[arg(long, default_value = "out/recon")]
    pub out: PathBuf,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
    /// The report (metrics.json) on stdout as JSON: what `parallax recon` always prints; the
    /// flag is accepted so that every chained command takes it.
    #[arg(long)]
    pub json: bool,
    /// Seconds of training (a radiance field without removal): grid resolution, colour degree
    /// and schedule are chosen from the dataset and the measured step cost, and training stops
    /// at the budget (see parallax_recon::budget). Default 60, or none when `--steps` is given.
    /// `--grid`, `--sh`, `--steps`, `--batch` override its choices.
    #[arg(long)]
    pub time_budget: Option<f64>,
    /// The clock of `--time-budget`: `wall`, or `cpu` (process CPU seconds / threads: on a
    /// machine shared with other jobs, about what the wall clock would read alone).
    #[arg(long, value_enum, default_value = "wall")]
    pub budget_clock: BudgetClockArg,
    /// Training steps (default: as many as `--time-budget` allows; 900 for removal, dynamic
    /// removal and surfaces).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Vertices along the longest side of the scene box (default: from the time budget; 48 for
    /// removal and dynamic removal, 64 for `sim-room`).
    #[arg(long)]
    pub grid: Option<usize>,
    /// Spherical-harmonics degree of colour (0, 1 or 2; default: from the number of views with a
    /// time budget, else 0).
    #[arg(long, value_parser = clap::value_parser!(u8).range(0..=2))]
    pub sh: Option<u8>,
    /// Rays per training step.
    #[arg(long, default_value_t = 4096)]
    pub batch: usize,
    /// Train on rays spread over each pixel's area instead of its centre ray.
    #[arg(long)]
    pub pixel_jitter: bool,
    /// Rays per pixel side of the output and held-out renders (stratified, averaged).
    #[arg(long, default_value_t = parallax_recon::train::DEFAULT_RENDER_SUBPIXELS)]
    pub render_subpixels: u32,
    /// Weight of the Mip-NeRF 360 distortion loss (default: 1e-2 for a time-budgeted field,
    /// else 0; removal sets its own).
    #[arg(long)]
    pub lambda_dist: Option<f32>,
    /// Weight of the density total-variation term on touched vertices.
    #[arg(long)]
    pub lambda_tv: Option<f32>,
    /// Sample spacing along rays, voxels.
    #[arg(long)]
    pub step_ratio: Option<f32>,
    /// With a time budget: keep the dataset's scene box instead of shrinking it to what the
    /// coarse grid finds occupied.
    #[arg(long)]
    pub no_shrink: bool,
    /// Image size of the procedural datasets (width of `sim-room`).
    #[arg(long, default_value_t = 64)]
    pub size: u32,
    /// Also write the procedural dataset as nerfstudio transforms.json under OUT/dataset.
    #[arg(long)]
    pub write_dataset: bool,
    /// Reconstruct a surface instead (NeuS-style SDF, parallax_recon::surface::stage):
    /// OUT/mesh.ply, OUT/mesh.obj (the dataset's world frame and units), OUT/mesh.png,
    /// OUT/metrics.json, for every dataset kind; with --remove-box / --remove, without the
    /// object. Grid default 64, 900 steps.
    #[arg(long)]
    pub surface: bool,
}

/// `--budget-clock`.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum BudgetClockArg {
    Wall,
    Cpu,
}

impl From<BudgetClockArg> for BudgetClock {
    fn from(c: BudgetClockArg) -> Self {
        match c {
            BudgetClockArg::Wall => BudgetClock::Wall,
            BudgetClockArg::Cpu => BudgetClock::Cpu,
        }
    }
}

pub use parallax_recon::job::{DEFAULT_STEPS, DEFAULT_TIME_BUDGET_SECS};

impl ReconArgs {
    /// `--steps`, or [`DEFAULT_STEPS`].
    pub fn steps(&self) -> usize {
        self.train_options().steps()
    }

    /// `--sh` as a degree (`None` when not given).
    pub fn sh_degree(&self) -> Result<Option<ShDegree>> {
        Ok(self.train_options().sh_degree()?)
    }

    /// The training flags as the job's options.
    pub fn train_options(&self) -> TrainOptions {
        TrainOptions {
            grid: self.grid,
            steps: self.steps,
            time_budget_secs: self.time_budget,
            budget_clock: self.budget_clock.into(),
            sh: self.sh,
            batch: self.batch,
            pixel_jitter: self.pixel_jitter,
            render_subpixels: self.render_subpixels,
            lambda_dist: self.lambda_dist,
            lambda_tv: self.lambda_tv,
            step_ratio: self.step_ratio,
            no_shrink: self.no_shrink,
        }
    }

    /// `--inpainter` (with `--onnx-model`, `--onnx-runtime`).
    pub fn inpainter_choice(&self) -> Result<InpainterChoice> {
        if self.inpainter != InpainterArg::Onnx && self.onnx_model.is_some() {
            bail!(
                "--onnx-model needs --inpainter onnx (got --inpainter {})",
                self.inpainter
                    .to_possible_value()
                    .map_or("?".into(), |v| v.get_name().to_string())
            );
        }
        Ok(match self.inpainter {
            InpainterArg::Patchmatch => InpainterChoice::PatchMatch,
            InpainterArg::Telea => InpainterChoice::Telea,
            InpainterArg::Ns => InpainterChoice::NavierStokes,
            InpainterArg::Onnx => {
                let Some(model) = &self.onnx_model else {
                    bail!("--inpainter onnx needs --onnx-model M.onnx");
                };
                InpainterChoice::Onnx {
                    model: model.clone(),
                    runtime: self.onnx_runtime.clone(),
                }
            }
        })
    }
}

/// `--inpainter`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum InpainterArg {
    /// Built in (textured backgrounds).
    Patchmatch,
    /// OpenCV's Telea (binary built with `--features opencv`; python3-opencv).
    Telea,
    /// OpenCV's Navier-Stokes (`--features opencv`).
    Ns,
    /// An ONNX model, `--onnx-model` (`--features onnx`; ONNX Runtime).
    Onnx,
}

/// `--dynamic-fill`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum DynamicFillArg {
    /// Masked pixels do not supervise.
    Exclude,
    /// Masked pixels are inpainted and trained with confidence-based view selection.
    Inpaint,
}

/// `--dynamic-method`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum DynamicMethodArg {
    /// Temporal median for static cameras, field residual otherwise.
    Auto,
    Temporal,
    /// Residual of a field trained on every frame.
    Field,
}

/// `parallax bench recon`.
#[derive(Args, Debug)]
pub struct BenchReconArgs {
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Small configuration (smoke test, seconds).
    #[arg(long)]
    pub quick: bool,
    /// lego_100 folder (skipped when absent).
    /// Default: `bench/nerf/lego_100` in the shared data beside the checkout
    /// (`$PARALLAX_SHARED`, else `<workspace>/../shared`).
    #[arg(long)]
    pub lego: Option<PathBuf>,
    #[arg(long, default_value_t = 100)]
    pub eval_every: usize,
    /// Run only these parts (repeatable; default all).
    #[arg(long, value_enum)]
    pub only: Vec<BenchReconPart>,
    /// The clock of the lego runs' time budgets (`cpu` on a machine shared with other jobs).
    #[arg(long, value_enum, default_value = "wall")]
    pub budget_clock: BudgetClockArg,
}

/// A part of `parallax bench recon` (`--only`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchReconPart {
    /// Radiance fields of the procedural scene per grid and step configuration.
    Grid,
    /// Object removal on the simulator room.
    Removal,
    /// Dynamic-object removal.
    Dynamic,
    /// lego_100 under time budgets.
    Lego,
    /// SDF surfaces.
    Surface,
}

impl BenchReconPart {
    /// The part's name in `parallax_recon::bench::BenchOptions::only`.
    pub fn name(self) -> &'static str {
        match self {
            BenchReconPart::Grid => "grid",
            BenchReconPart::Removal => "removal",
            BenchReconPart::Dynamic => "dynamic",
            BenchReconPart::Lego => "lego",
            BenchReconPart::Surface => "surface",
        }
    }
}

pub(crate) fn parse_box(s: &str) -> Result<Aabb> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--remove-box `{s}`: expected 6 numbers"))?;
    if v.len() != 6 {
        bail!("--remove-box `{s}`: expected 6 numbers, got {}", v.len());
    }
    let b = Aabb {
        min: [v[0], v[1], v[2]],
        max: [v[3], v[4], v[5]],
    };
    b.check()
        .map_err(|m| anyhow::anyhow!("--remove-box `{s}` (x0,y0,z0,x1,y1,z1): {m}"))?;
    Ok(b)
}

fn load(args: &ReconArgs) -> Result<Dataset> {
    if args.dataset == SIM_ROOM {
        return Ok(sim_room_orbit_scene(
            &args.out.join("dataset"),
            args.size,
            sim_room_framesets(args)?,
        )?
        .dataset);
    }
    let removal = args.dataset == "procedural-removal";
    let dynamic = args.dataset == "procedural-dynamic";
    if args.dataset == "procedural" || removal || dynamic {
        let scene = ProceduralScene::new(0);
        let opts = if dynamic {
            SceneOptions {
                width: args.size,
                height: args.size,
                train_views: 12,
                test_views: 6,
                times: args.times,
                with_moving: true,
                blur_every: 7,
                ..Default::default()
            }
        } else {
            SceneOptions {
                width: args.size,
                height: args.size,
                with_removable: removal,
                ..Default::default()
            }
        };
        let ds = scene.dataset(&opts)?;
        if args.write_dataset {
            write_nerfstudio(&args.out.join("dataset"), &ds)?;
        }
        return Ok(ds);
    }
    let dir = Path::new(&args.dataset);
    if crate::ingest::dataset::is_phone_session(dir) {
        return crate::ingest::dataset::load_phone_session(dir);
    }
    load_dataset(dir).with_context(|| format!("loading {}", args.dataset))
}

/// `--framesets` of `sim-room`: a count.
fn sim_room_framesets(args: &ReconArgs) -> Result<usize> {
    match &args.framesets {
        None => Ok(SIM_ROOM_FRAMESETS),
        Some(s) => s
            .parse()
            .with_context(|| format!("--framesets {s}: sim-room takes a number of framesets")),
    }
}

/// A recording (manifest.json, frames.csv) without a transforms.json: reconstructed from its
/// frames and the calibration (parallax_recon::recording). An ingested phone session has a
/// recording's files too, but carries its own poses and intrinsics.
fn is_recording(dir: &Path) -> bool {
    !crate::ingest::dataset::is_phone_session(dir)
        && dir.join("manifest.json").is_file()
        && dir.join("frames.csv").is_file()
        && !dir.join("transforms.json").is_file()
        && !dir.join("transforms_train.json").is_file()
}

/// `--framesets A..B` / `A`.
pub(crate) fn parse_frameset_range(s: &str) -> Result<(u64, u64)> {
    let bad = || format!("--framesets {s}: expected A..B (inclusive) or A");
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (
            a.trim().parse().with_context(bad)?,
            b.trim().parse().with_context(bad)?,
        ),
        None => {
            let a = s.trim().parse().with_context(bad)?;
            (a, a)
        }
    };
    if a > b {
        bail!("{}: the range is empty", bad());
    }
    Ok((a, b))
}

/// Recording options of `--framesets`, `--scene-box`, `--depth-range`, `--width`.
pub fn recording_options(args: &ReconArgs) -> Result<RecordingOptions> {
    let depth_range_m = match &args.depth_range {
        Some(s) => {
            let v: Vec<f64> = s
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .with_context(|| format!("--depth-range {s}: expected NEAR,FAR"))?;
            match v[..] {
                [n, f] if n > 0.0 && f > n => Some([n, f]),
                _ => bail!("--depth-range {s}: expected NEAR,FAR with 0 < NEAR < FAR"),
            }
        }
        None => None,
    };
    Ok(RecordingOptions {
        framesets: args
            .framesets
            .as_deref()
            .map(parse_frameset_range)
            .transpose()?,
        scene_box: args.scene_box.as_deref().map(parse_box).transpose()?,
        depth_range_m,
        width: args.width,
    })
}

/// Loads a recording with `--calibration` (see [`is_recording`]).
fn load_recording(args: &ReconArgs, dir: &Path) -> Result<(Dataset, RecordingReport)> {
    let Some(cal) = &args.calibration else {
        bail!(
            "{}: a recording (no transforms.json) is reconstructed with --calibration CAL \
             (the calibrated lenses and rig poses)",
            dir.display()
        );
    };
    let cams = parallax_calib::calibration::folder::CalibrationFolder::read(cal)?.cameras;
    let (ds, report) =
        parallax_recon::recording::load_recording(dir, &cams, &recording_options(args)?)
            .with_context(|| format!("loading recording {}", dir.display()))?;
    eprintln!("{}", report.summary());
    Ok((ds, report))
}

/// Runs `parallax recon`: the dataset resolved here (recordings, phone sessions, datasets,
/// the built-in scenes), the stage itself by [`parallax_recon::job::run_job`].
pub fn run_recon(args: &ReconArgs) -> Result<()> {
    super::refuse_non_empty(&args.out, args.force)?;
    if args.gpu && !cfg!(feature = "gpu") {
        bail!("--gpu: this binary was built without the `gpu` feature (cargo build --release --features gpu)");
    }
    let recording = Path::new(&args.dataset);
    let (mut ds, cameras) = if is_recording(recording) {
        let (ds, report) = load_recording(args, recording)?;
        (ds, Some(CamerasUsed::Recording(report)))
    } else {
        (load(args)?, None)
    };
    let cameras = match (&args.calibration, cameras) {
        (_, Some(c)) => c,
        (Some(dir), None) => {
            let cams = CalibrationFolder::read(dir)?.cameras;
            let rig = dataset_rig(Path::new(&args.dataset), args.rig.as_deref())?;
            let applied = apply_calibration(&mut ds, &cams, rig.as_ref(), dir)?;
            tracing::info!(
                "cameras from {}: {} views, largest pose change {:.4} deg / {:.3} mm",
                dir.display(),
                applied.views_updated,
                applied.max_pose_change_deg,
                applied.max_pose_change_mm
            );
            CamerasUsed::Calibration(applied)
        }
        (None, None) => CamerasUsed::Dataset,
    };
    let opts = job_options(args, ds.removable_box)?;
    let report = run_job(&ds, cameras, &opts, &|s| tracing::info!("{s}"))?;
    print_report(&report, &args.out)
}

/// The box to remove: `--remove-box`, else the dataset's own (`dataset_box`, padded) with
/// `--remove` and for the built-in removal scenes.
fn removal_box(args: &ReconArgs, dataset_box: Option<Aabb>) -> Result<Option<Aabb>> {
    Ok(match &args.remove_box {
        Some(s) => Some(parse_box(s)?),
        None if args.remove || args.dataset == "procedural-removal" || args.dataset == SIM_ROOM => {
            dataset_box.map(|b| b.padded(0.01))
        }
        None => None,
    })
}

/// The job's options from the flags, for a dataset whose own removable box is `dataset_box`.
pub fn job_options(args: &ReconArgs, dataset_box: Option<Aabb>) -> Result<ReconJobOptions> {
    let mut train = args.train_options();
    if args.dataset == SIM_ROOM {
        train.grid = Some(args.grid.unwrap_or(SIM_ROOM_GRID));
    }
    let bx = removal_box(args, dataset_box)?;
    let removing = bx.is_some() || args.remove;
    let mode = if args.surface {
        if args.remove_dynamic {
            bail!("--surface cannot be combined with --remove-dynamic");
        }
        let procedural = args.dataset == "procedural" || args.dataset == "procedural-removal";
        ReconMode::Surface(SurfaceOptions {
            remove_box: bx,
            remove_masked: args.remove && bx.is_none(),
            init_steps: None,
            // The built-in scene's surfaces are analytic: the mesh is scored against them.
            truth: procedural.then(|| SurfaceTruth {
                scene: ProceduralScene::new(0),
                with_removable: args.dataset == "procedural-removal" && !removing,
            }),
        })
    } else if args.remove_dynamic {
        if removing {
            bail!("--remove-dynamic cannot be combined with --remove / --remove-box");
        }
        ReconMode::Dynamic {
            opts: DynamicOptions {
                fill: match args.dynamic_fill {
                    DynamicFillArg::Exclude => DynamicFill::Exclude,
                    DynamicFillArg::Inpaint => DynamicFill::Inpaint,
                },
                method: match args.dynamic_method {
                    DynamicMethodArg::Auto => MaskMethod::Auto,
                    DynamicMethodArg::Temporal => MaskMethod::Temporal,
                    DynamicMethodArg::Field => MaskMethod::FieldResidual,
                },
                ..Default::default()
            },
            naive: args.dynamic_naive,
        }
    } else if removing {
        ReconMode::Removal(RemovalOptions {
            remove_box: bx,
            rounds: args.rounds,
            multiview_check: args.multiview_check,
            round_start: if args.restart_rounds {
                RoundStart::Restart
            } else {
                RoundStart::Continue
            },
            mode: if args.no_view_selection {
                RemovalMode::AllViews
            } else {
                RemovalMode::ViewSelection
            },
        })
    } else {
        ReconMode::Field
    };
    // Checked before any training: a bad inpainter choice fails fast.
    let inpainter = args.inpainter_choice()?;
    Ok(ReconJobOptions {
        out: args.out.clone(),
        mode,
        train,
        inpainter,
        renderer: if args.gpu {
            RendererChoice::Gpu
        } else {
            RendererChoice::Cpu
        },
        render_path: (args.render_path > 0).then(|| render_path_options(args)),
    })
}

/// The `parallax recon --dataset RECORDING --calibration CAL …` command that runs
/// [`parallax_recon::job::reconstruct_recording`]`(recording, calibration, rec, job)`, as
/// argv (program name first): only flags that differ from the defaults. Fails for options no
/// flag sets (dynamic-removal thresholds other than the defaults, a path view whose name holds
/// a comma): a wrong command is worse than none.
pub fn command_line(
    recording: &Path,
    calibration: &Path,
    rec: &RecordingOptions,
    job: &ReconJobOptions,
) -> Result<Vec<String>> {
    let RecordingOptions {
        framesets,
        scene_box,
        depth_range_m,
        width,
    } = rec;
    let ReconJobOptions {
        out,
        mode,
        train,
        inpainter,
        renderer,
        render_path,
    } = job;
    let TrainOptions {
        grid,
        steps,
        time_budget_secs,
        budget_clock,
        sh,
        batch,
        pixel_jitter,
        render_subpixels,
        lambda_dist,
        lambda_tv,
        step_ratio,
        no_shrink,
    } = train;
    let boxed = |b: &Aabb| {
        format!(
            "{},{},{},{},{},{}",
            b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]
        )
    };
    let mut w = super::Argv::new(&["recon"]);
    w.path("--dataset", recording)?;
    w.path("--calibration", calibration)?;
    match framesets {
        Some((a, b)) if a == b => w.opt("--framesets", a),
        Some((a, b)) => w.opt("--framesets", format!("{a}..{b}")),
        None => {}
    }
    if let Some(b) = scene_box {
        w.opt_eq("--scene-box", boxed(b));
    }
    if let Some([n, f]) = depth_range_m {
        w.opt("--depth-range", format!("{n},{f}"));
    }
    if let Some(px) = width {
        w.opt("--width", px);
    }
    match mode {
        ReconMode::Field => {}
        ReconMode::Surface(SurfaceOptions {
            remove_box,
            remove_masked,
            init_steps,
            truth,
        }) => {
            if init_steps.is_some() || truth.is_some() {
                bail!("recon: the surface's start steps and analytic truth have no flag");
            }
            w.flag("--surface");
            match remove_box {
                Some(b) => w.opt_eq("--remove-box", boxed(b)),
                None if *remove_masked => w.flag("--remove"),
                None => {}
            }
        }
        ReconMode::Removal(RemovalOptions {
            remove_box,
            rounds,
            multiview_check,
            round_start,
            mode,
        }) => {
            match remove_box {
                Some(b) => w.opt_eq("--remove-box", boxed(b)),
                None => w.flag("--remove"),
            }
            if *rounds != RemovalOptions::default().rounds {
                w.opt("--rounds", rounds);
            }
            if *multiview_check {
                w.flag("--multiview-check");
            }
            if *round_start == RoundStart::Restart {
                w.flag("--restart-rounds");
            }
            if *mode == RemovalMode::AllViews {
                w.flag("--no-view-selection");
            }
        }
        ReconMode::Dynamic { opts, naive } => {
            let mut rest = opts.clone();
            rest.fill = DynamicOptions::default().fill;
            rest.method = DynamicOptions::default().method;
            if format!("{rest:?}") != format!("{:?}", DynamicOptions::default()) {
                bail!("recon: dynamic-removal thresholds other than the defaults have no flag");
            }
            w.flag("--remove-dynamic");
            if opts.fill == DynamicFill::Inpaint {
                w.opt("--dynamic-fill", "inpaint");
            }
            match opts.method {
                MaskMethod::Auto => {}
                MaskMethod::Temporal => w.opt("--dynamic-method", "temporal"),
                MaskMethod::FieldResidual => w.opt("--dynamic-method", "field"),
            }
            if *naive {
                w.flag("--dynamic-naive");
            }
        }
    }
    let d = TrainOptions::default();
    if let Some(n) = grid {
        w.opt("--grid", n);
    }
    if let Some(n) = steps {
        w.opt("--steps", n);
    }
    if let Some(b) = time_budget_secs {
        w.opt("--time-budget", b);
    }
    if *budget_clock == BudgetClock::Cpu {
        w.opt("--budget-clock", "cpu");
    }
    if let Some(n) = sh {
        w.opt("--sh", n);
    }
    if *batch != d.batch {
        w.opt("--batch", batch);
    }
    if *pixel_jitter {
        w.flag("--pixel-jitter");
    }
    if *render_subpixels != d.render_subpixels {
        w.opt("--render-subpixels", render_subpixels);
    }
    for (name, v) in [
        ("--lambda-dist", lambda_dist),
        ("--lambda-tv", lambda_tv),
        ("--step-ratio", step_ratio),
    ] {
        if let Some(x) = v {
            w.opt(name, x);
        }
    }
    if *no_shrink {
        w.flag("--no-shrink");
    }
    match inpainter {
        InpainterChoice::PatchMatch => {}
        InpainterChoice::Telea => w.opt("--inpainter", "telea"),
        InpainterChoice::NavierStokes => w.opt("--inpainter", "ns"),
        InpainterChoice::Onnx { model, runtime } => {
            w.opt("--inpainter", "onnx");
            w.path("--onnx-model", model)?;
            if let Some(r) = runtime {
                w.path("--onnx-runtime", r)?;
            }
        }
    }
    if *renderer == RendererChoice::Gpu {
        w.flag("--gpu");
    }
    if let Some(p) = render_path {
        if p.frames == 0 {
            bail!("recon: a render path of 0 frames has no flag (give none)");
        }
        w.opt("--render-path", p.frames);
        if let Some(names) = &p.through {
            if names.iter().any(|n| n.contains(',') || n.trim() != n) {
                bail!("recon: a path view name with a comma or outer spaces has no flag");
            }
            w.opt("--path-views", names.join(","));
        }
    }
    w.path("--out", out)?;
    Ok(w.into_argv())
}

/// The job's report on stdout: metrics.json, or for dynamic removal its headline figures.
pub fn print_report(report: &ReconReport, out: &Path) -> Result<()> {
    let metrics = out.join(parallax_recon::job::METRICS_FILE);
    match report {
        ReconReport::Dynamic(d) => {
            let r = &d.dynamic;
            println!(
                "{}",
                serde_json::to_string_pretty(&serde_json::json!({
                    "naive_db": r.naive_db,
                    "masked_db": r.masked_db,
                    "iou": r.iou,
                    "iou_grown": r.iou_grown,
                    "frames_kept": r.frames_kept,
                    "frames_total": r.frames_total,
                    "dropped": r.dropped,
                    "temporal_frames": r.temporal_frames,
                    "field_residual_frames": r.field_residual_frames,
                    "psnr_full_db": r.masked.psnr_full_db,
                    "metrics": metrics,
                }))?
            );
        }
        _ => println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::to_value(report)?)?
        ),
    }
    Ok(())
}

/// `--render-path`, `--path-views`.
fn render_path_options(args: &ReconArgs) -> RenderPathOptions {
    RenderPathOptions {
        frames: args.render_path,
        through: args
            .path_views
            .as_ref()
            .map(|l| l.split(',').map(|n| n.trim().to_string()).collect()),
    }
}

/// Runs `parallax bench recon`.
pub fn run_bench_recon(
    args: &BenchReconArgs,
    out: &mut super::bench_out::BenchResults,
) -> Result<()> {
    let want_removal = args.only.is_empty() || args.only.contains(&BenchReconPart::Removal);
    let removal_scene = if want_removal && !args.quick {
        let dir =
            std::env::temp_dir().join(format!("parallax_bench_sim_room_{}", std::process::id()));
        eprintln!("removal: rendering the simulator room to {}", dir.display());
        let sc = sim_room_orbit_scene(&dir, SIM_ROOM_WIDTH, SIM_ROOM_FRAMESETS)?;
        let _ = std::fs::remove_dir_all(&dir);
        Some(sc)
    } else {
        None
    };
    let opts = BenchOptions {
        quick: args.quick,
        lego_dir: Some(
            args.lego
                .clone()
                .unwrap_or_else(|| parallax_core::shared_dir().join("bench/nerf/lego_100")),
        ),
        eval_every: args.eval_every,
        only: args.only.iter().map(|p| p.name().to_string()).collect(),
        removal_scene,
        budget_clock: args.budget_clock.into(),
    };
    let report = run_bench(&opts, &|s| eprintln!("{s}"))?;
    bench_recon_curves(&report, out);
    out.data = serde_json::to_value(&report)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for r in report.runs.iter().chain(report.lego_runs.iter()) {
            println!(
                "{:<16} {}x{} grid {:>3} step {:.1}: {:6.2} dB  SSIM {:.4}  {:6.1} s  {} steps",
                r.name,
                r.width,
                r.height,
                r.grid_res,
                r.step_ratio,
                r.heldout_psnr_db,
                r.heldout_ssim,
                r.train_secs,
                r.steps
            );
        }
        if let Some(d) = &report.dynamic {
            println!(
                "dynamic (masked PSNR): naive {:?} dB, masked {:?} dB, inpaint {:?} dB, IoU {:?}, field-residual IoU {:?}",
                d.naive_db, d.masked_db, d.inpaint_db, d.iou, d.iou_field_residual
            );
        }
        if let Some(sf) = &report.surface {
            super::recon_surface::print_surface_rows(sf);
        }
        if let Some(rm) = &report.removal {
            println!(
                "removal (masked PSNR): inpaint-only {:?} dB, all views {:?} dB, view selection {:?} dB",
                rm.inpaint_only_db, rm.all_views_db, rm.view_selection_db
            );
        }
    }
    Ok(())
}

/// The curves of `parallax bench recon`: held-out PSNR against training time per run (grid
/// runs, lego), and removal's masked PSNR per mode beside inpainting alone.
fn bench_recon_curves(
    report: &parallax_recon::bench::BenchReport,
    out: &mut super::bench_out::BenchResults,
) {
    use super::bench_out::{pt, Curve};
    for (id, title, runs) in [
        (
            "psnr-grid",
            "radiance field: held-out PSNR while training, per configuration",
            &report.runs,
        ),
        (
            "psnr-lego",
            "lego_100: held-out PSNR while training, per time budget",
            &report.lego_runs,
        ),
    ] {
        // CPU seconds when every point has them (a shared machine), else wall seconds.
        let cpu = runs
            .iter()
            .all(|r| r.curve.iter().all(|p| p.train_cpu_secs.is_some()));
        let mut c = Curve::new(
            id,
            title,
            if cpu {
                "training CPU s"
            } else {
                "training s (wall)"
            },
            "held-out PSNR dB",
            false,
        );
        c.note = "Each run's evaluation points (evaluation time not counted); a configuration \
                  is better where its curve lies up and to the left."
            .into();
        for r in runs {
            let pts = r
                .curve
                .iter()
                .map(|p| {
                    let t = if cpu {
                        p.train_cpu_secs.unwrap_or(f64::NAN)
                    } else {
                        p.train_secs
                    };
                    pt(t, p.heldout_psnr_db, format!("step {}", p.step))
                })
                .collect();
            c.series(
                &format!("{} ({}x{}, grid {})", r.name, r.width, r.height, r.grid_res),
                false,
                pts,
            );
        }
        out.curve(c);
    }
    if let Some(sf) = &report.surface {
        let mut c = Curve::new(
            "surface-chamfer",
            "surfaces on the procedural scene: Chamfer distance to the true surfaces while training",
            "training s (wall)",
            "mean Chamfer distance, voxels of the final grid",
            true,
        );
        c.note = "The NeuS SDF's mesh and the radiance field's density level set, measured the \
                  same way (both directions, against points on the analytic surfaces the \
                  training views see); lower and to the left is better. The SDF's seconds \
                  include its radiance-field start (`init_secs` in the row)."
            .into();
        for r in sf.rows.iter().filter(|r| r.geometry.is_some()) {
            let pts = r
                .curve
                .iter()
                .filter_map(|p| {
                    p.chamfer_mean_vox
                        .map(|v| pt(p.train_secs, v, format!("step {}", p.step)))
                })
                .collect();
            c.series(
                &format!("{} ({}, grid {})", r.name, r.method, r.grid_res),
                r.method == "density",
                pts,
            );
        }
        out.curve(c);
    }
    for (id, rm) in [
        ("removal-room", &report.removal),
        ("removal-procedural", &report.removal_procedural),
    ] {
        let Some(rm) = rm else { continue };
        let mut c = Curve::new(
            id,
            &format!("object removal on {}: masked PSNR per mode", rm.scene),
            "training s (wall)",
            "PSNR in the mask against the object-free truth, dB",
            false,
        );
        c.note =
            "Inpainting each view alone (no training) is the reference the field must beat.".into();
        let db = |v: Option<f64>| v.unwrap_or(f64::NAN);
        c.series(
            "inpaint only (reference)",
            true,
            vec![pt(0.0, db(rm.inpaint_only_db), rm.inpainter.clone())],
        );
        c.series(
            "all views",
            false,
            vec![pt(
                rm.train_secs_all_views,
                db(rm.all_views_db),
                "all views",
            )],
        );
        c.series(
            "view selection",
            false,
            vec![pt(
                rm.train_secs_view_selection,
                db(rm.view_selection_db),
                "view selection",
            )],
        );
        out.curve(c);
    }
}

#[cfg(test)]
mod box_tests {
    use super::parse_box;

    /// Issue 13 case 10: NaN, infinite, inverted or empty boxes are refused, not reordered.
    #[test]
    fn remove_box_refuses_nan_inverted_and_huge() {
        assert!(parse_box("-1,-1,-1,1,1,1").is_ok());
        for bad in [
            "nan,-1,-1,1,1,1",
            "-1,-1,-1,inf,1,1",
            "1,1,1,-1,-1,-1",
            "0,0,0,0,1,1",
            "-1e300,-1,-1,1,1,1",
        ] {
            let e = parse_box(bad).unwrap_err().to_string();
            assert!(e.contains("--remove-box"), "{bad}: {e}");
        }
    }
}
