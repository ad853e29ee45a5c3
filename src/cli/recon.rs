//! `parallax recon` (train a radiance field on a dataset, optionally removing an object) and
//! `parallax bench recon` (PSNR-vs-time and removal benchmark).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use parallax_recon::bench::{run_bench, BenchOptions};
use parallax_recon::budget::{train_budgeted, BudgetClock, BudgetRequest};
use parallax_recon::camera::Camera;
use parallax_recon::dataset::{load_dataset, write_nerfstudio, Aabb, Dataset};
use parallax_recon::dynamic::{run_dynamic, DynamicFill, DynamicOptions, MaskMethod};
use parallax_recon::field::ShDegree;
use parallax_recon::inpaint::PatchMatchInpainter;
use parallax_recon::io::{write_depth_png, write_png_unit};
use parallax_recon::metrics::{mean, psnr, ssim};
use parallax_recon::removal::{
    inpaint_only, prepare, score, train_removal_logged, RemovalConfig, RemovalEval, RemovalMode,
    RoundStart,
};
use parallax_recon::scene::{ProceduralScene, SceneOptions};
use parallax_recon::train::Rendered;
use parallax_recon::train::{TrainConfig, Trainer};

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
    #[arg(long, default_value = "exclude")]
    pub dynamic_fill: String,
    /// How dynamic masks are found: `auto` (temporal median for static cameras, field residual
    /// otherwise), `temporal`, `field`.
    #[arg(long, default_value = "auto")]
    pub dynamic_method: String,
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
    /// dataset's view of the reference camera; see recon_calib.rs.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Rig file mapping the dataset's camera names to calibrated ids (default: the recording's
    /// rig.toml copy).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// 2D inpainter for removed regions: `patchmatch` (built in, textured backgrounds),
    /// OpenCV's `telea` / `ns` (binary built with `--features opencv`; python3-opencv), or
    /// `onnx` with `--onnx-model` (binary built with `--features onnx`; ONNX Runtime).
    #[arg(long, default_value = "patchmatch")]
    pub inpainter: String,
    /// ONNX inpainting model for `--inpainter onnx` (LaMa's interface: image [1,3,H,W] in [0,1],
    /// mask [1,1,H,W], 1 = fill; output [1,3,H,W] in [0,1] or [0,255]).
    #[arg(long)]
    pub onnx_model: Option<PathBuf>,
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, ~/.cache/parallax-ort from
    /// tools/install-onnxruntime.sh, a Python onnxruntime package, the system library).
    #[arg(long)]
    pub onnx_runtime: Option<PathBuf>,
    /// Render the output and held-out views with the wgpu kernel (binary built with
    /// `--features gpu`; needs a Vulkan adapter, e.g. lavapipe from mesa-vulkan-drivers).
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
    #[arg(long, default_value = "out/recon")]
    pub out: PathBuf,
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
    /// Spherical-harmonics degree of colour (0 or 1; default: from the number of views with a
    /// time budget, else 0).
    #[arg(long)]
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
    /// Weight of the Mip-NeRF 360 distortion loss (default: 0; removal sets its own).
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
    /// Reconstruct a surface instead (NeuS-style SDF; see recon_surface.rs): OUT/mesh.ply,
    /// OUT/mesh.obj, OUT/mesh.png, OUT/metrics.json. Grid default 64.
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

/// Steps of removal, dynamic removal and surfaces when `--steps` is not given.
pub const DEFAULT_STEPS: usize = 900;
/// `--time-budget` of a plain reconstruction when neither it nor `--steps` is given.
pub const DEFAULT_TIME_BUDGET_SECS: f64 = 60.0;

impl ReconArgs {
    /// `--steps`, or [`DEFAULT_STEPS`].
    pub fn steps(&self) -> usize {
        self.steps.unwrap_or(DEFAULT_STEPS)
    }

    /// `--sh` as a degree (`None` when not given).
    pub fn sh_degree(&self) -> Result<Option<ShDegree>> {
        match self.sh {
            None => Ok(None),
            Some(0) => Ok(Some(ShDegree::Zero)),
            Some(1) => Ok(Some(ShDegree::One)),
            Some(d) => bail!("--sh {d}: expected 0 or 1"),
        }
    }

    /// The time budget of a plain reconstruction: `--time-budget`, else
    /// [`DEFAULT_TIME_BUDGET_SECS`] unless `--steps` asks for a step count.
    pub fn time_budget_secs(&self) -> Result<Option<f64>> {
        match (self.time_budget, self.steps) {
            (Some(b), _) if !(b.is_finite() && b > 0.0) => {
                bail!("--time-budget {b}: expected a positive number of seconds")
            }
            (Some(b), _) => Ok(Some(b)),
            (None, Some(_)) => Ok(None),
            (None, None) => Ok(Some(DEFAULT_TIME_BUDGET_SECS)),
        }
    }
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
    /// Run only these parts: grid, removal, dynamic, lego, surface (repeatable; default all).
    #[arg(long)]
    pub only: Vec<String>,
    /// The clock of the lego runs' time budgets (`cpu` on a machine shared with other jobs).
    #[arg(long, value_enum, default_value = "wall")]
    pub budget_clock: BudgetClockArg,
}

pub(super) fn make_inpainter(
    args: &ReconArgs,
) -> Result<Box<dyn parallax_recon::inpaint::Inpainter>> {
    let name = args.inpainter.as_str();
    if name != "onnx" && args.onnx_model.is_some() {
        bail!("--onnx-model needs --inpainter onnx (got --inpainter {name})");
    }
    match name {
        "patchmatch" => Ok(Box::new(PatchMatchInpainter::default())),
        #[cfg(feature = "onnx")]
        "onnx" => {
            use parallax_recon::inpaint_onnx::{OnnxInpainter, OnnxOptions};
            let Some(model) = &args.onnx_model else {
                bail!("--inpainter onnx needs --onnx-model M.onnx");
            };
            let inp =
                OnnxInpainter::load(model, args.onnx_runtime.as_deref(), OnnxOptions::default())
                    .map_err(|e| anyhow::anyhow!("--inpainter onnx: {e}"))?;
            Ok(Box::new(inp))
        }
        #[cfg(not(feature = "onnx"))]
        "onnx" => bail!(
            "--inpainter onnx: this binary was built without the `onnx` feature \
             (cargo build --release --features onnx)"
        ),
        #[cfg(feature = "opencv")]
        "telea" | "ns" => {
            use parallax_recon::inpaint_opencv::{OpenCvInpainter, OpenCvMethod};
            let inp = OpenCvInpainter::new(if name == "telea" {
                OpenCvMethod::Telea
            } else {
                OpenCvMethod::NavierStokes
            });
            if !inp.available() {
                bail!(
                    "--inpainter {name}: {} cannot import cv2 (apt-get install python3-opencv, or \
                     set PARALLAX_PYTHON)",
                    inp.python.display()
                );
            }
            Ok(Box::new(inp))
        }
        #[cfg(not(feature = "opencv"))]
        "telea" | "ns" => bail!(
            "--inpainter {name}: this binary was built without the `opencv` feature \
             (cargo build --release --features opencv)"
        ),
        other => bail!("--inpainter `{other}`: expected patchmatch, telea, ns or onnx"),
    }
}

fn parse_box(s: &str) -> Result<Aabb> {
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

/// Where the output and held-out views are rendered (`--gpu`: the wgpu forward kernel).
enum ViewRenderer {
    Cpu,
    #[cfg(feature = "gpu")]
    Gpu(Box<parallax_recon::gpu::GpuRenderer>),
}

impl ViewRenderer {
    fn new(gpu: bool) -> Result<Self> {
        if !gpu {
            return Ok(ViewRenderer::Cpu);
        }
        #[cfg(feature = "gpu")]
        {
            let r = parallax_recon::gpu::GpuRenderer::new().map_err(|e| {
                anyhow::anyhow!(
                    "--gpu: {e}; install a Vulkan driver (`apt-get install mesa-vulkan-drivers \
                     libvulkan1` gives lavapipe, a CPU Vulkan device) or drop --gpu"
                )
            })?;
            tracing::info!("rendering views on {}", r.adapter_name());
            Ok(ViewRenderer::Gpu(Box::new(r)))
        }
        #[cfg(not(feature = "gpu"))]
        bail!("--gpu: this binary was built without the `gpu` feature (cargo build --release --features gpu)")
    }

    fn name(&self) -> String {
        match self {
            ViewRenderer::Cpu => "cpu".into(),
            #[cfg(feature = "gpu")]
            ViewRenderer::Gpu(r) => format!("gpu: {}", r.adapter_name()),
        }
    }

    fn render(&self, tr: &Trainer, cam: &Camera, bg: [f32; 3]) -> Result<Rendered> {
        match self {
            ViewRenderer::Cpu => Ok(tr.render(cam, bg)),
            #[cfg(feature = "gpu")]
            ViewRenderer::Gpu(r) => Ok(tr.render_gpu(r, cam, bg)?),
        }
    }
}

/// Writes one render: colour, depth (16-bit mm) and opacity PNGs.
fn write_render(dir: &Path, name: &str, r: &Rendered) -> Result<()> {
    write_png_unit(&dir.join(format!("{name}.png")), &r.rgb)?;
    write_depth_png(&dir.join(format!("{name}_depth.png")), &r.depth_m, 1e-3)?;
    write_png_unit(&dir.join(format!("{name}_opacity.png")), &r.opacity)?;
    Ok(())
}

/// The views `--render-path` passes through (validated before training).
fn path_keys<'a>(
    args: &ReconArgs,
    ds: &'a Dataset,
) -> Result<Vec<&'a parallax_recon::dataset::View>> {
    Ok(match &args.path_views {
        Some(list) => list
            .split(',')
            .map(|n| {
                let n = n.trim();
                ds.train
                    .iter()
                    .chain(&ds.test)
                    .find(|v| v.name == n)
                    .with_context(|| format!("--path-views: no view named `{n}` in the dataset"))
            })
            .collect::<Result<_>>()?,
        None => {
            let t = &ds.train;
            if t.is_empty() {
                bail!("--render-path: the dataset has no training views");
            }
            let mut k = vec![&t[0], &t[t.len() / 2], &t[t.len() - 1]];
            k.dedup_by(|a, b| a.name == b.name);
            k
        }
    })
}

/// `--render-path`: cameras interpolated through the named views, rendered to OUT/path.
fn render_path(
    args: &ReconArgs,
    ds: &Dataset,
    tr: &Trainer,
    renderer: &ViewRenderer,
) -> Result<serde_json::Value> {
    if args.render_path == 0 {
        return Ok(serde_json::Value::Null);
    }
    let keys = path_keys(args, ds)?;
    let cams: Vec<Camera> = keys.iter().map(|v| v.camera.clone()).collect();
    let dir = args.out.join("path");
    let path = parallax_recon::camera::interpolate_path(&cams, args.render_path);
    for (i, cam) in path.iter().enumerate() {
        let r = renderer.render(tr, cam, ds.background)?;
        write_render(&dir, &format!("{i:04}"), &r)?;
    }
    Ok(serde_json::json!({
        "frames": path.len(),
        "through": keys.iter().map(|v| v.name.clone()).collect::<Vec<_>>(),
        "dir": dir,
    }))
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
/// frames and the calibration (parallax_recon::recording).
fn is_recording(dir: &Path) -> bool {
    dir.join("manifest.json").is_file()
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

/// Loads a recording with `--calibration` (see [`is_recording`]).
fn load_recording(args: &ReconArgs, dir: &Path) -> Result<(Dataset, serde_json::Value)> {
    let Some(cal) = &args.calibration else {
        bail!(
            "{}: a recording (no transforms.json) is reconstructed with --calibration CAL              (the calibrated lenses and rig poses)",
            dir.display()
        );
    };
    let cams = parallax_calib::calibration::folder::CalibrationFolder::read(cal)?.cameras;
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
    let opts = parallax_recon::recording::RecordingOptions {
        framesets: args
            .framesets
            .as_deref()
            .map(parse_frameset_range)
            .transpose()?,
        scene_box: args.scene_box.as_deref().map(parse_box).transpose()?,
        depth_range_m,
        width: args.width,
    };
    let (ds, report) = parallax_recon::recording::load_recording(dir, &cams, &opts)
        .with_context(|| format!("loading recording {}", dir.display()))?;
    eprintln!(
        "recording {}: {} of {} framesets used ({} incomplete, {} with flagged frames, {} out of sync skipped), {} views; scene box {:?} ({})",
        report.session_id,
        report.framesets_used,
        report.framesets,
        report.incomplete_framesets_skipped,
        report.corrupt_framesets_skipped,
        report.out_of_sync_framesets_skipped,
        report.views,
        report.scene_box,
        report.scene_box_source
    );
    Ok((ds, serde_json::to_value(&report)?))
}

fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(v)?)
        .with_context(|| format!("writing {}", path.display()))
}

/// Runs `parallax recon`.
pub fn run_recon(args: &ReconArgs) -> Result<()> {
    let renderer = ViewRenderer::new(args.gpu)?;
    let recording = Path::new(&args.dataset);
    let (mut ds, cameras) = if is_recording(recording) {
        let (ds, report) = load_recording(args, recording)?;
        (ds, Some(report))
    } else {
        (load(args)?, None)
    };
    let cameras = match (&args.calibration, cameras) {
        (_, Some(report)) => serde_json::json!({ "recording": report }),
        (Some(dir), None) => {
            let cams = super::rectify::read_calibration(dir)?;
            let rig =
                super::recon_calib::dataset_rig(Path::new(&args.dataset), args.rig.as_deref())?;
            let applied = super::recon_calib::apply_calibration(&mut ds, &cams, rig.as_ref(), dir)?;
            tracing::info!(
                "cameras from {}: {} views, largest pose change {:.4} deg / {:.3} mm",
                dir.display(),
                applied.views_updated,
                applied.max_pose_change_deg,
                applied.max_pose_change_mm
            );
            serde_json::to_value(&applied)?
        }
        (None, None) => serde_json::json!("dataset"),
    };
    if args.render_path > 0 {
        path_keys(args, &ds)?;
    }
    std::fs::create_dir_all(&args.out)?;
    let grid = args.grid.unwrap_or(if args.dataset == SIM_ROOM {
        SIM_ROOM_GRID
    } else {
        48
    });
    let steps = args.steps();
    let train = TrainConfig {
        grid_res: grid,
        coarse_res: grid / 2,
        upsample_steps: vec![steps / 9],
        steps,
        batch_rays: args.batch,
        sh: args.sh_degree()?.unwrap_or(ShDegree::Zero),
        pixel_jitter: args.pixel_jitter,
        render_subpixels: args.render_subpixels.max(1),
        ..Default::default()
    };
    let train = TrainConfig {
        lambda_dist: args.lambda_dist.unwrap_or(train.lambda_dist),
        lambda_tv: args.lambda_tv.unwrap_or(train.lambda_tv),
        step_ratio: args.step_ratio.unwrap_or(train.step_ratio),
        ..train
    };
    let bx = match &args.remove_box {
        Some(s) => Some(parse_box(s)?),
        None if args.remove || args.dataset == "procedural-removal" || args.dataset == SIM_ROOM => {
            ds.removable_box.map(|b| b.padded(0.01))
        }
        None => None,
    };
    let removing = bx.is_some() || args.remove;
    if args.surface {
        return super::recon_surface::run_recon_surface(args, &ds, bx, cameras);
    }
    if args.remove_dynamic {
        if removing {
            bail!("--remove-dynamic cannot be combined with --remove / --remove-box");
        }
        if args.render_path > 0 {
            bail!("--render-path is not available with --remove-dynamic");
        }
        return run_recon_dynamic(args, &ds, train, cameras);
    }
    tracing::info!(
        "dataset: {} train / {} test views, scene box {:?}",
        ds.train.len(),
        ds.test.len(),
        ds.scene_box
    );
    let t0 = Instant::now();
    let renders_dir = args.out.join("renders");
    if !removing {
        let req = BudgetRequest {
            budget_secs: args.time_budget_secs()?,
            clock: args.budget_clock.into(),
            grid: args.grid,
            sh: args.sh_degree()?,
            steps: args.steps,
            batch: Some(args.batch),
            shrink: !args.no_shrink,
        };
        let heldout = |tr: &Trainer| -> f64 {
            let ps = ds.test.iter().map(|v| {
                psnr(
                    &tr.render(&v.camera, ds.background).rgb,
                    &v.composited(ds.background),
                    None,
                )
            });
            mean(ps.collect::<Vec<_>>()).unwrap_or(f64::NAN)
        };
        let eval: Option<&dyn Fn(&Trainer) -> f64> = if ds.test.is_empty() {
            None
        } else {
            Some(&heldout)
        };
        let run = train_budgeted(&ds, &train, &req, eval, &|s| tracing::info!("{s}"));
        let tr = run.trainer;
        let secs = t0.elapsed().as_secs_f64();
        let (mut ps, mut ss) = (Vec::new(), Vec::new());
        for v in &ds.test {
            let r = renderer.render(&tr, &v.camera, ds.background)?;
            let gt = v.composited(ds.background);
            ps.push(psnr(&r.rgb, &gt, None));
            ss.push(ssim(&r.rgb, &gt, None));
            write_render(&renders_dir, &v.name, &r)?;
            write_png_unit(
                &args.out.join("heldout").join(format!("{}.png", v.name)),
                &gt,
            )?;
        }
        let metrics = serde_json::json!({
            "command": parallax_core::command::current(),
            "heldout_psnr_db": mean(ps),
            "heldout_ssim": mean(ss),
            "train_secs": secs,
            "train_step_secs": run.train_secs,
            "train_cpu_secs": run.train_cpu_secs,
            "steps": run.steps,
            "stopped_by": run.stopped_by,
            "plan": run.plan,
            "psnr_curve": run.curve,
            "test_views": ds.test.len(),
            "renderer": renderer.name(),
            "cameras": cameras,
            "path": render_path(args, &ds, &tr, &renderer)?,
        });
        write_json(&args.out.join("metrics.json"), &metrics)?;
        println!("{}", serde_json::to_string_pretty(&metrics)?);
        return Ok(());
    }
    let cfg = RemovalConfig {
        train: TrainConfig {
            lambda_depth: RemovalConfig::default().train.lambda_depth,
            lambda_dist: RemovalConfig::default().train.lambda_dist,
            ..train
        },
        rounds: args.rounds,
        multiview_check: args.multiview_check,
        round_start: if args.restart_rounds {
            RoundStart::Restart
        } else {
            RoundStart::Continue
        },
        ..Default::default()
    };
    let inp = make_inpainter(args)?;
    let prep = prepare(&ds, bx.as_ref(), inp.as_ref(), &cfg.mask)?;
    let masks_dir = args.out.join("masks");
    for (v, m) in ds
        .train
        .iter()
        .chain(&ds.test)
        .zip(prep.train_masks.iter().chain(&prep.test_masks))
    {
        write_png_unit(&masks_dir.join(format!("{}.png", v.name)), m)?;
    }
    for (v, (rgb, _)) in ds.train.iter().zip(&prep.inpainted) {
        write_png_unit(
            &args.out.join("inpainted").join(format!("{}.png", v.name)),
            rgb,
        )?;
    }
    let mode = if args.no_view_selection {
        RemovalMode::AllViews
    } else {
        RemovalMode::ViewSelection
    };
    // The held-out curve: PSNR outside the masks against the captured views (what the field
    // reconstructs, available on every dataset) and inside them against the object-free
    // truth where the dataset has one, as many points as a budgeted run's curve.
    let outside: Vec<parallax_core::ImageF32> = prep
        .test_masks
        .iter()
        .map(|m| {
            let mut o = m.clone();
            o.data.iter_mut().for_each(|x| *x = 1.0 - *x);
            o
        })
        .collect();
    let heldout = |tr: &Trainer| -> (f64, Option<f64>) {
        let (mut out_db, mut in_db) = (Vec::new(), Vec::new());
        for ((v, m), o) in ds.test.iter().zip(&prep.test_masks).zip(&outside) {
            let r = tr.render(&v.camera, ds.background);
            out_db.push(psnr(&r.rgb, &v.composited(ds.background), Some(o)));
            if let Some(clean) = &v.clean_rgb {
                in_db.push(psnr(&r.rgb, clean, Some(m)));
            }
        }
        (mean(out_db).unwrap_or(f64::NAN), mean(in_db))
    };
    let total_steps = cfg.train.steps
        + match (mode, cfg.round_start) {
            (RemovalMode::ViewSelection, RoundStart::Restart) => cfg.rounds * cfg.round_steps,
            _ => 0,
        };
    let ev = RemovalEval {
        every: (total_steps / parallax_recon::budget::CURVE_POINTS).max(1),
        eval: &heldout,
    };
    let (tr, sel, curve) =
        train_removal_logged(&ds, &prep, &cfg, mode, (!ds.test.is_empty()).then_some(&ev));
    let secs = t0.elapsed().as_secs_f64();
    let renders = ds
        .test
        .iter()
        .map(|v| renderer.render(&tr, &v.camera, ds.background))
        .collect::<Result<Vec<_>>>()?;
    for (v, r) in ds.test.iter().zip(&renders) {
        write_render(&renders_dir, &v.name, r)?;
        write_png_unit(
            &args.out.join("heldout").join(format!("{}.png", v.name)),
            &v.composited(ds.background),
        )?;
    }
    // Baseline (a), each test view inpainted in its own mask, written beside the field's
    // renders so a dataset without truth (a recording) can be scored afterwards.
    let a = inpaint_only(&ds, &prep.test_masks, inp.as_ref())?;
    for (v, (rgb, _)) in ds.test.iter().zip(&a) {
        write_png_unit(
            &args
                .out
                .join("inpaint_only")
                .join(format!("{}.png", v.name)),
            rgb,
        )?;
    }
    let has_gt = ds.test.iter().all(|v| v.clean_rgb.is_some()) && !ds.test.is_empty();
    let (field_metrics, baseline) = if has_gt {
        let preds: Vec<_> = renders
            .iter()
            .map(|r| (r.rgb.clone(), Some(r.depth_m.clone())))
            .collect();
        (
            Some(score(&ds.test, &preds, &prep.test_masks)?),
            Some(score(&ds.test, &a, &prep.test_masks)?),
        )
    } else {
        (None, None)
    };
    let metrics = serde_json::json!({
        "command": parallax_core::command::current(),
        "mode": mode,
        "inpainter": inp.name(),
        "removal_box": bx,
        "train_secs": secs,
        "steps": args.steps(),
        "removal": field_metrics,
        "inpaint_only": baseline,
        "selection": sel,
        "rounds": cfg.rounds,
        "round_start": cfg.round_start,
        "psnr_curve": curve,
        "renderer": renderer.name(),
        "cameras": cameras,
        "path": render_path(args, &ds, &tr, &renderer)?,
    });
    write_json(&args.out.join("metrics.json"), &metrics)?;
    println!("{}", serde_json::to_string_pretty(&metrics)?);
    Ok(())
}

fn run_recon_dynamic(
    args: &ReconArgs,
    ds: &Dataset,
    train: TrainConfig,
    cameras: serde_json::Value,
) -> Result<()> {
    let fill = match args.dynamic_fill.as_str() {
        "exclude" => DynamicFill::Exclude,
        "inpaint" => DynamicFill::Inpaint,
        other => bail!("--dynamic-fill `{other}`: expected exclude or inpaint"),
    };
    let method = match args.dynamic_method.as_str() {
        "auto" => MaskMethod::Auto,
        "temporal" => MaskMethod::Temporal,
        "field" => MaskMethod::FieldResidual,
        other => bail!("--dynamic-method `{other}`: expected auto, temporal or field"),
    };
    let opts = DynamicOptions {
        fill,
        method,
        ..Default::default()
    };
    let t0 = Instant::now();
    let inp = make_inpainter(args)?;
    let run = run_dynamic(ds, &train, &opts, inp.as_ref(), args.dynamic_naive, &|s| {
        tracing::info!("{s}")
    })?;
    let secs = t0.elapsed().as_secs_f64();
    let masks_dir = args.out.join("dynamic_masks");
    for (v, m) in ds.train.iter().zip(&run.masks.masks) {
        write_png_unit(&masks_dir.join(format!("{}.png", v.name)), m)?;
    }
    let renders_dir = args.out.join("renders");
    for (v, r) in ds.test.iter().zip(&run.renders) {
        write_render(&renders_dir, &v.name, r)?;
    }
    for (v, m) in ds.test.iter().zip(&run.eval_masks) {
        write_png_unit(
            &args.out.join("eval_masks").join(format!("{}.png", v.name)),
            m,
        )?;
    }
    let metrics = serde_json::json!({
        "command": parallax_core::command::current(),
        "mode": "remove_dynamic",
        "inpainter": inp.name(),
        "cameras": cameras,
        "train_secs": secs,
        "steps": args.steps(),
        "dynamic": run.report,
    });
    write_json(&args.out.join("metrics.json"), &metrics)?;
    let r = &run.report;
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
            "metrics": args.out.join("metrics.json"),
        }))?
    );
    Ok(())
}

/// Runs `parallax bench recon`.
pub fn run_bench_recon(
    args: &BenchReconArgs,
    out: &mut super::bench_out::BenchResults,
) -> Result<()> {
    let want_removal = args.only.is_empty() || args.only.iter().any(|p| p == "removal");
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
        only: args.only.clone(),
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
