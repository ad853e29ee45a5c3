//! The reconstruction stage as one call: a radiance field trained on a dataset — plainly
//! (against a time budget), removing an object in a box, or removing moving objects — or a
//! surface (an SDF meshed to `OUT/mesh.ply`, [`crate::surface::stage`]), its test views
//! rendered, and `OUT/metrics.json` written. `parallax recon` parses its flags into
//! [`ReconJobOptions`] and calls [`run_job`]; `parallax demo` calls [`reconstruct_recording`]
//! on the recording it made. The returned [`ReconReport`] is what metrics.json holds.
//!
//! Files under `OUT` (names are view names, `renders/<camera>/<frameset>` for a recording):
//! `renders/<view>.png|_depth.png|_opacity.png` (test views), `heldout/<view>.png` (their
//! images); with removal also `masks/`, `inpainted/` (training views) and `inpaint_only/`
//! (each test view inpainted alone, baseline (a)); with dynamic removal `dynamic_masks/` and
//! `eval_masks/`; with a render path `path/NNNN*.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::budget::{train_budgeted, BudgetClock, BudgetPlan, BudgetRequest, CurvePoint};
use crate::calibrated::AppliedCalibration;
use crate::camera::Camera;
use crate::dataset::{Aabb, Dataset, View};
use crate::dynamic::{run_dynamic, DynamicOptions, DynamicReport};
use crate::error::{ReconError, Result};
use crate::field::ShDegree;
use crate::inpaint::{Inpainter, PatchMatchInpainter};
use crate::io::{write_depth_png, write_png_unit};
use crate::metrics::{mean, psnr, ssim};
use crate::recording::{RecordingOptions, RecordingReport};
use crate::removal::{
    inpaint_only, prepare, score, train_removal_logged, RemovalConfig, RemovalCurvePoint,
    RemovalEval, RemovalMetrics, RemovalMode, RoundStart, SelectionLog,
};
use crate::surface::stage::{
    run_surface, surface_config, SurfaceOptions, SurfaceReport, SURFACE_GRID,
};
use crate::train::{Rendered, TrainConfig, Trainer};

/// Grid vertices along the scene box's longest side when neither the caller nor a time budget
/// chooses: 48 resolves a room-sized box to about 14 cm, what 64 px views of it show.
pub const DEFAULT_GRID: usize = 48;
/// Steps of removal and dynamic removal (and of a plain field given no budget) when the caller
/// does not say.
pub const DEFAULT_STEPS: usize = 900;
/// Seconds of a plain reconstruction when neither a budget nor a step count is given.
pub const DEFAULT_TIME_BUDGET_SECS: f64 = 60.0;

/// Training knobs; `None` = the job's default (or, for a plain field, the budget planner's).
#[derive(Clone, Debug, Serialize)]
pub struct TrainOptions {
    /// Vertices along the scene box's longest side ([`DEFAULT_GRID`]).
    pub grid: Option<usize>,
    /// Training steps ([`DEFAULT_STEPS`]; a plain field: as many as the budget allows).
    pub steps: Option<usize>,
    /// Seconds of training of a plain field ([`DEFAULT_TIME_BUDGET_SECS`] unless `steps`).
    pub time_budget_secs: Option<f64>,
    pub budget_clock: BudgetClock,
    /// Spherical-harmonics degree of colour (0 or 1).
    pub sh: Option<u8>,
    /// Rays per training step.
    pub batch: usize,
    /// Rays spread over each pixel's area instead of its centre ray.
    pub pixel_jitter: bool,
    /// Rays per pixel side of the output renders.
    pub render_subpixels: u32,
    pub lambda_dist: Option<f32>,
    pub lambda_tv: Option<f32>,
    pub step_ratio: Option<f32>,
    /// With a time budget: keep the dataset's scene box instead of shrinking it.
    pub no_shrink: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            grid: None,
            steps: None,
            time_budget_secs: None,
            budget_clock: BudgetClock::Wall,
            sh: None,
            batch: 4096,
            pixel_jitter: false,
            render_subpixels: crate::train::DEFAULT_RENDER_SUBPIXELS,
            lambda_dist: None,
            lambda_tv: None,
            step_ratio: None,
            no_shrink: false,
        }
    }
}

impl TrainOptions {
    /// `steps`, or [`DEFAULT_STEPS`].
    pub fn steps(&self) -> usize {
        self.steps.unwrap_or(DEFAULT_STEPS)
    }

    /// `sh` as a degree (`None` when not given).
    pub fn sh_degree(&self) -> Result<Option<ShDegree>> {
        match self.sh {
            None => Ok(None),
            Some(d) => ShDegree::from_degree(d)
                .map(Some)
                .ok_or_else(|| ReconError::Config(format!("--sh {d}: expected 0, 1 or 2"))),
        }
    }

    /// The time budget of a plain reconstruction: the one given, else
    /// [`DEFAULT_TIME_BUDGET_SECS`] unless a step count is asked for.
    pub fn time_budget_secs(&self) -> Result<Option<f64>> {
        match (self.time_budget_secs, self.steps) {
            (Some(b), _) if !(b.is_finite() && b > 0.0) => Err(ReconError::Config(format!(
                "--time-budget {b}: expected a positive number of seconds"
            ))),
            (Some(b), _) => Ok(Some(b)),
            (None, Some(_)) => Ok(None),
            (None, None) => Ok(Some(DEFAULT_TIME_BUDGET_SECS)),
        }
    }

    /// The trainer's configuration these options give.
    pub fn train_config(&self) -> Result<TrainConfig> {
        let grid = self.grid.unwrap_or(DEFAULT_GRID);
        let steps = self.steps();
        let train = TrainConfig {
            grid_res: grid,
            coarse_res: grid / 2,
            upsample_steps: vec![steps / 9],
            steps,
            batch_rays: self.batch,
            sh: self.sh_degree()?.unwrap_or(ShDegree::Zero),
            pixel_jitter: self.pixel_jitter,
            render_subpixels: self.render_subpixels.max(1),
            ..Default::default()
        };
        Ok(TrainConfig {
            lambda_dist: self.lambda_dist.unwrap_or(train.lambda_dist),
            lambda_tv: self.lambda_tv.unwrap_or(train.lambda_tv),
            step_ratio: self.step_ratio.unwrap_or(train.step_ratio),
            ..train
        })
    }
}

/// What the job does with the dataset.
#[derive(Clone, Debug)]
pub enum ReconMode {
    /// A radiance field of the whole scene, trained against a time budget.
    Field,
    /// Remove the object in `remove_box` (or given by the dataset's object masks when `None`).
    Removal(RemovalOptions),
    /// Remove moving objects.
    Dynamic {
        opts: DynamicOptions,
        /// Also train on every frame as captured and score it (`naive_db`).
        naive: bool,
    },
    /// A NeuS-style SDF meshed to `OUT/mesh.ply` ([`crate::surface::stage`]), optionally
    /// without the object in a removal box.
    Surface(SurfaceOptions),
}

/// Options of object removal.
#[derive(Clone, Debug)]
pub struct RemovalOptions {
    /// World box of the object (metres); `None`: the views' own object masks.
    pub remove_box: Option<Aabb>,
    /// Selection rounds of view selection.
    pub rounds: usize,
    /// Keep inpaintings no other view sees in every round.
    pub multiview_check: bool,
    pub round_start: RoundStart,
    /// `AllViews` (ablation) or `ViewSelection`.
    pub mode: RemovalMode,
}

impl Default for RemovalOptions {
    fn default() -> Self {
        RemovalOptions {
            remove_box: None,
            rounds: 2,
            multiview_check: false,
            round_start: RoundStart::Continue,
            mode: RemovalMode::ViewSelection,
        }
    }
}

/// The 2-D inpainter of removed regions.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum InpainterChoice {
    /// Built in (textured backgrounds).
    #[default]
    PatchMatch,
    /// OpenCV's Telea (feature `opencv`; python3-opencv at run time).
    Telea,
    /// OpenCV's Navier-Stokes (feature `opencv`).
    NavierStokes,
    /// An ONNX model (feature `onnx`): the model and, optionally, the runtime library.
    Onnx {
        model: PathBuf,
        runtime: Option<PathBuf>,
    },
}

impl InpainterChoice {
    /// The inpainter; an error says which feature or tool it lacks.
    pub fn build(&self) -> Result<Box<dyn Inpainter>> {
        match self {
            InpainterChoice::PatchMatch => Ok(Box::new(PatchMatchInpainter::default())),
            #[cfg(feature = "onnx")]
            InpainterChoice::Onnx { model, runtime } => {
                use crate::inpaint_onnx::{OnnxInpainter, OnnxOptions};
                let inp = OnnxInpainter::load(model, runtime.as_deref(), OnnxOptions::default())
                    .map_err(|e| ReconError::Config(format!("--inpainter onnx: {e}")))?;
                Ok(Box::new(inp))
            }
            #[cfg(not(feature = "onnx"))]
            InpainterChoice::Onnx { .. } => Err(ReconError::Config(
                "--inpainter onnx: this binary was built without the `onnx` feature \
                 (cargo build --release --features onnx)"
                    .into(),
            )),
            #[cfg(feature = "opencv")]
            InpainterChoice::Telea | InpainterChoice::NavierStokes => {
                use crate::inpaint_opencv::{OpenCvInpainter, OpenCvMethod};
                let telea = *self == InpainterChoice::Telea;
                let inp = OpenCvInpainter::new(if telea {
                    OpenCvMethod::Telea
                } else {
                    OpenCvMethod::NavierStokes
                });
                if !inp.available() {
                    return Err(ReconError::Tool(format!(
                        "--inpainter {}: {} cannot import cv2 (apt-get install python3-opencv, \
                         or set PARALLAX_PYTHON)",
                        if telea { "telea" } else { "ns" },
                        inp.python.display()
                    )));
                }
                Ok(Box::new(inp))
            }
            #[cfg(not(feature = "opencv"))]
            InpainterChoice::Telea | InpainterChoice::NavierStokes => {
                Err(ReconError::Config(format!(
                    "--inpainter {}: this binary was built without the `opencv` feature \
                     (cargo build --release --features opencv)",
                    if *self == InpainterChoice::Telea {
                        "telea"
                    } else {
                        "ns"
                    }
                )))
            }
        }
    }
}

/// Where output and held-out views are rendered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RendererChoice {
    #[default]
    Cpu,
    /// The wgpu forward kernel (feature `gpu`; a Vulkan adapter).
    Gpu,
}

/// Cameras along a path through named views, rendered to `OUT/path/`.
#[derive(Clone, Debug)]
pub struct RenderPathOptions {
    pub frames: usize,
    /// View names (train or test) the path passes through; default the first, middle and last
    /// training views.
    pub through: Option<Vec<String>>,
}

/// Everything a reconstruction job needs besides its dataset.
#[derive(Clone, Debug)]
pub struct ReconJobOptions {
    pub out: PathBuf,
    pub mode: ReconMode,
    pub train: TrainOptions,
    pub inpainter: InpainterChoice,
    pub renderer: RendererChoice,
    pub render_path: Option<RenderPathOptions>,
}

impl ReconJobOptions {
    /// A job writing to `out` with every default.
    pub fn new(out: impl Into<PathBuf>, mode: ReconMode) -> Self {
        ReconJobOptions {
            out: out.into(),
            mode,
            train: TrainOptions::default(),
            inpainter: InpainterChoice::default(),
            renderer: RendererChoice::default(),
            render_path: None,
        }
    }
}

/// Where the job's cameras came from (metrics.json `cameras`).
#[derive(Clone, Debug)]
pub enum CamerasUsed {
    /// As the dataset states them (`"dataset"`).
    Dataset,
    /// A recording joined with a calibration (`{"recording": …}`).
    Recording(RecordingReport),
    /// A dataset's cameras replaced by a calibration's.
    Calibration(AppliedCalibration),
}

impl Serialize for CamerasUsed {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        match self {
            CamerasUsed::Dataset => s.serialize_str("dataset"),
            CamerasUsed::Recording(r) => {
                let mut m = s.serialize_map(Some(1))?;
                m.serialize_entry("recording", r)?;
                m.end()
            }
            CamerasUsed::Calibration(a) => a.serialize(s),
        }
    }
}

/// `--render-path`'s entry in metrics.json.
#[derive(Clone, Debug, Serialize)]
pub struct RenderPathReport {
    pub frames: usize,
    pub through: Vec<String>,
    pub dir: PathBuf,
}

/// metrics.json of a plain field.
#[derive(Clone, Debug, Serialize)]
pub struct FieldReport {
    pub heldout_psnr_db: Option<f64>,
    pub heldout_ssim: Option<f64>,
    /// Wall seconds from the start of training to the end of the test renders.
    pub train_secs: f64,
    pub train_step_secs: f64,
    pub train_cpu_secs: Option<f64>,
    pub steps: usize,
    /// `"budget"` or `"steps"`.
    pub stopped_by: &'static str,
    pub plan: BudgetPlan,
    pub psnr_curve: Vec<CurvePoint>,
    pub test_views: usize,
    pub renderer: String,
    /// Where the training steps ran: `"cpu"`, or `"gpu: ADAPTER"` with `--gpu`.
    pub trainer: String,
    pub cameras: CamerasUsed,
    pub path: Option<RenderPathReport>,
    /// The command line that ran the job ([`parallax_core::command::current`]).
    pub command: Option<String>,
}

/// metrics.json of object removal.
#[derive(Clone, Debug, Serialize)]
pub struct RemovalReport {
    pub mode: RemovalMode,
    pub inpainter: String,
    pub removal_box: Option<Aabb>,
    pub train_secs: f64,
    pub steps: usize,
    /// Against the dataset's object-free truth (`None` without it, e.g. a recording).
    pub removal: Option<RemovalMetrics>,
    /// Baseline (a), each test view inpainted alone, on the same truth.
    pub inpaint_only: Option<RemovalMetrics>,
    pub selection: SelectionLog,
    pub rounds: usize,
    pub round_start: RoundStart,
    /// Held-out PSNR while training: outside the masks against the captured views, inside
    /// them against the object-free truth where the dataset has one.
    pub psnr_curve: Vec<RemovalCurvePoint>,
    pub renderer: String,
    pub cameras: CamerasUsed,
    pub path: Option<RenderPathReport>,
    pub command: Option<String>,
}

/// metrics.json of dynamic-object removal.
#[derive(Clone, Debug, Serialize)]
pub struct DynamicJobReport {
    /// `"remove_dynamic"`.
    pub mode: &'static str,
    pub inpainter: String,
    pub cameras: CamerasUsed,
    pub train_secs: f64,
    pub steps: usize,
    pub dynamic: DynamicReport,
    pub command: Option<String>,
}

/// metrics.json of a surface job.
#[derive(Clone, Debug, Serialize)]
pub struct SurfaceJobReport {
    #[serde(flatten)]
    pub surface: SurfaceReport,
    pub cameras: CamerasUsed,
    pub path: Option<RenderPathReport>,
    pub command: Option<String>,
}

/// What a job did: metrics.json.
#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
pub enum ReconReport {
    Field(FieldReport),
    Removal(RemovalReport),
    Dynamic(DynamicJobReport),
    Surface(SurfaceJobReport),
}

impl ReconReport {
    /// Where the cameras came from.
    pub fn cameras(&self) -> &CamerasUsed {
        match self {
            ReconReport::Field(r) => &r.cameras,
            ReconReport::Removal(r) => &r.cameras,
            ReconReport::Dynamic(r) => &r.cameras,
            ReconReport::Surface(r) => &r.cameras,
        }
    }

    /// Wall seconds of training (and rendering).
    pub fn train_secs(&self) -> f64 {
        match self {
            ReconReport::Field(r) => r.train_secs,
            ReconReport::Removal(r) => r.train_secs,
            ReconReport::Dynamic(r) => r.train_secs,
            ReconReport::Surface(r) => r.surface.train_secs,
        }
    }
}

/// The file [`run_job`] writes the report to, under `OUT`.
pub const METRICS_FILE: &str = "metrics.json";

/// Renders on the CPU reference or the wgpu kernel.
enum ViewRenderer {
    Cpu,
    #[cfg(feature = "gpu")]
    Gpu(Box<crate::gpu::GpuRenderer>),
}

impl ViewRenderer {
    fn new(choice: RendererChoice, log: &dyn Fn(&str)) -> Result<Self> {
        if choice == RendererChoice::Cpu {
            return Ok(ViewRenderer::Cpu);
        }
        #[cfg(feature = "gpu")]
        {
            let r = crate::gpu::GpuRenderer::new().map_err(|e| {
                ReconError::NoGpuAdapter(format!(
                    "--gpu: {e}; install a Vulkan driver (`apt-get install mesa-vulkan-drivers \
                     libvulkan1` gives lavapipe, a CPU Vulkan device) or drop --gpu"
                ))
            })?;
            log(&format!("rendering views on {}", r.adapter_name()));
            Ok(ViewRenderer::Gpu(Box::new(r)))
        }
        #[cfg(not(feature = "gpu"))]
        {
            let _ = log;
            Err(ReconError::Config(
                "--gpu: this binary was built without the `gpu` feature (cargo build --release \
                 --features gpu)"
                    .into(),
            ))
        }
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
            ViewRenderer::Gpu(r) => tr.render_gpu(r, cam, bg),
        }
    }
}

/// Writes one render: colour, depth (16-bit mm) and opacity PNGs.
pub fn write_render(dir: &Path, name: &str, r: &Rendered) -> Result<()> {
    write_png_unit(&dir.join(format!("{name}.png")), &r.rgb)?;
    write_depth_png(&dir.join(format!("{name}_depth.png")), &r.depth_m, 1e-3)?;
    write_png_unit(&dir.join(format!("{name}_opacity.png")), &r.opacity)?;
    Ok(())
}

/// The views a render path passes through (checked before training).
pub fn path_keys<'a>(p: &RenderPathOptions, ds: &'a Dataset) -> Result<Vec<&'a View>> {
    Ok(match &p.through {
        Some(list) => list
            .iter()
            .map(|n| {
                let n = n.trim();
                ds.train
                    .iter()
                    .chain(&ds.test)
                    .find(|v| v.name == n)
                    .ok_or_else(|| {
                        ReconError::Config(format!(
                            "--path-views: no view named `{n}` in the dataset"
                        ))
                    })
            })
            .collect::<Result<_>>()?,
        None => {
            let t = &ds.train;
            if t.is_empty() {
                return Err(ReconError::Config(
                    "--render-path: the dataset has no training views".into(),
                ));
            }
            let mut k = vec![&t[0], &t[t.len() / 2], &t[t.len() - 1]];
            k.dedup_by(|a, b| a.name == b.name);
            k
        }
    })
}

fn render_path(
    opts: &ReconJobOptions,
    ds: &Dataset,
    tr: &Trainer,
    renderer: &ViewRenderer,
) -> Result<Option<RenderPathReport>> {
    render_path_with(opts, ds, &|cam| renderer.render(tr, cam, ds.background))
}

/// `--render-path` with any renderer (the radiance field's, the SDF's).
fn render_path_with(
    opts: &ReconJobOptions,
    ds: &Dataset,
    render: &dyn Fn(&Camera) -> Result<Rendered>,
) -> Result<Option<RenderPathReport>> {
    let Some(p) = opts.render_path.as_ref().filter(|p| p.frames > 0) else {
        return Ok(None);
    };
    let keys = path_keys(p, ds)?;
    let cams: Vec<Camera> = keys.iter().map(|v| v.camera.clone()).collect();
    let dir = opts.out.join("path");
    let path = crate::camera::interpolate_path(&cams, p.frames);
    for (i, cam) in path.iter().enumerate() {
        let r = render(cam)?;
        write_render(&dir, &format!("{i:04}"), &r)?;
    }
    Ok(Some(RenderPathReport {
        frames: path.len(),
        through: keys.iter().map(|v| v.name.clone()).collect(),
        dir,
    }))
}

fn write_metrics(out: &Path, report: &ReconReport) -> Result<()> {
    let path = out.join(METRICS_FILE);
    // Through a `Value`: metrics.json keeps its keys sorted, as it always has.
    let text = serde_json::to_value(report)
        .and_then(|v| serde_json::to_string_pretty(&v))
        .map_err(|source| ReconError::Json {
            path: path.clone(),
            source,
        })?;
    std::fs::write(&path, text).map_err(|e| ReconError::io(&path, e))
}

/// Runs a job on `ds` (see the module doc); `cameras` says where its cameras came from;
/// `log` gets progress lines. Writes `OUT/metrics.json` and returns its content.
pub fn run_job(
    ds: &Dataset,
    cameras: CamerasUsed,
    opts: &ReconJobOptions,
    log: &dyn Fn(&str),
) -> Result<ReconReport> {
    let renderer = ViewRenderer::new(opts.renderer, log)?;
    if let Some(p) = opts.render_path.as_ref().filter(|p| p.frames > 0) {
        if matches!(opts.mode, ReconMode::Dynamic { .. }) {
            return Err(ReconError::Config(
                "--render-path is not available with --remove-dynamic".into(),
            ));
        }
        path_keys(p, ds)?;
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| ReconError::io(&opts.out, e))?;
    let train = opts.train.train_config()?;
    if !matches!(opts.mode, ReconMode::Dynamic { .. }) {
        log(&format!(
            "dataset: {} train / {} test views, scene box {:?}",
            ds.train.len(),
            ds.test.len(),
            ds.scene_box
        ));
    }
    let report = match &opts.mode {
        ReconMode::Field => {
            ReconReport::Field(run_field(ds, cameras, opts, train, &renderer, log)?)
        }
        ReconMode::Removal(r) => {
            ReconReport::Removal(run_removal(ds, cameras, opts, r, train, &renderer)?)
        }
        ReconMode::Dynamic { opts: d, naive } => {
            ReconReport::Dynamic(run_dynamic_job(ds, cameras, opts, d, *naive, train, log)?)
        }
        ReconMode::Surface(s) => {
            if opts.renderer != RendererChoice::Cpu {
                return Err(ReconError::Config(
                    "--gpu: the SDF renderer has no GPU kernel; drop --gpu with --surface".into(),
                ));
            }
            ReconReport::Surface(run_surface_job(ds, cameras, opts, s, log)?)
        }
    };
    write_metrics(&opts.out, &report)?;
    Ok(report)
}

/// Joins `recording` with the calibration folder `calibration` ([`crate::recording`]) and
/// runs the job on it. Returns the recording's report (also in the job's `cameras`) and the
/// job's.
pub fn reconstruct_recording(
    recording: &Path,
    calibration: &Path,
    rec: &RecordingOptions,
    opts: &ReconJobOptions,
    log: &dyn Fn(&str),
) -> Result<ReconReport> {
    let cams = parallax_calib::calibration::folder::CalibrationFolder::read(calibration)?.cameras;
    let (ds, report) = crate::recording::load_recording(recording, &cams, rec)?;
    log(&report.summary());
    run_job(&ds, CamerasUsed::Recording(report), opts, log)
}

fn run_field(
    ds: &Dataset,
    cameras: CamerasUsed,
    opts: &ReconJobOptions,
    train: TrainConfig,
    renderer: &ViewRenderer,
    log: &dyn Fn(&str),
) -> Result<FieldReport> {
    let t = &opts.train;
    let (train, trainer) = gpu_training(train, renderer, log)?;
    let t0 = Instant::now();
    let req = BudgetRequest {
        budget_secs: t.time_budget_secs()?,
        clock: t.budget_clock,
        grid: t.grid,
        sh: t.sh_degree()?,
        steps: t.steps,
        batch: Some(t.batch),
        shrink: !t.no_shrink,
        lambda_dist: t.lambda_dist,
        ..Default::default()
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
    let run = train_budgeted(ds, &train, &req, eval, log);
    let tr = run.trainer;
    let secs = t0.elapsed().as_secs_f64();
    #[cfg(feature = "gpu")]
    let trainer = match &tr.gpu_fallback {
        Some(why) => {
            log(&format!(
                "GPU training stopped at {why}; the CPU trained the rest"
            ));
            format!("{trainer}, then cpu from {why}")
        }
        None => trainer,
    };
    let renders_dir = opts.out.join("renders");
    let (mut ps, mut ss) = (Vec::new(), Vec::new());
    for v in &ds.test {
        let r = renderer.render(&tr, &v.camera, ds.background)?;
        let gt = v.composited(ds.background);
        ps.push(psnr(&r.rgb, &gt, None));
        ss.push(ssim(&r.rgb, &gt, None));
        write_render(&renders_dir, &v.name, &r)?;
        write_png_unit(
            &opts.out.join("heldout").join(format!("{}.png", v.name)),
            &gt,
        )?;
    }
    let path = render_path(opts, ds, &tr, renderer)?;
    Ok(FieldReport {
        heldout_psnr_db: mean(ps),
        heldout_ssim: mean(ss),
        train_secs: secs,
        train_step_secs: run.train_secs,
        train_cpu_secs: run.train_cpu_secs,
        steps: run.steps,
        stopped_by: run.stopped_by,
        plan: run.plan,
        psnr_curve: run.curve,
        test_views: ds.test.len(),
        renderer: renderer.name(),
        trainer,
        cameras,
        path,
        command: parallax_core::command::current(),
    })
}

/// With `--gpu` (the wgpu renderer chosen) a plain field also trains on the GPU
/// ([`crate::gpu_train`]); returns the configuration and where it trains.
#[cfg_attr(not(feature = "gpu"), allow(unused_variables))]
fn gpu_training(
    train: TrainConfig,
    renderer: &ViewRenderer,
    log: &dyn Fn(&str),
) -> Result<(TrainConfig, String)> {
    match renderer {
        ViewRenderer::Cpu => Ok((train, "cpu".into())),
        #[cfg(feature = "gpu")]
        ViewRenderer::Gpu(_) => {
            crate::gpu_train::GpuTraining::supports(&train)?;
            let gpu = crate::gpu_train::GpuTraining::new()?;
            let name = format!("gpu: {}", gpu.adapter_name());
            log(&format!("training on {}", gpu.adapter_name()));
            Ok((
                TrainConfig {
                    gpu: Some(gpu),
                    ..train
                },
                name,
            ))
        }
    }
}

fn run_removal(
    ds: &Dataset,
    cameras: CamerasUsed,
    opts: &ReconJobOptions,
    r: &RemovalOptions,
    train: TrainConfig,
    renderer: &ViewRenderer,
) -> Result<RemovalReport> {
    let t0 = Instant::now();
    let cfg = RemovalConfig {
        train: TrainConfig {
            lambda_depth: RemovalConfig::default().train.lambda_depth,
            lambda_dist: RemovalConfig::default().train.lambda_dist,
            ..train
        },
        rounds: r.rounds,
        multiview_check: r.multiview_check,
        round_start: r.round_start,
        ..Default::default()
    };
    let inp = opts.inpainter.build()?;
    let bx = r.remove_box;
    let prep = prepare(ds, bx.as_ref(), inp.as_ref(), &cfg.mask)?;
    let out = &opts.out;
    let masks_dir = out.join("masks");
    for (v, m) in ds
        .train
        .iter()
        .chain(&ds.test)
        .zip(prep.train_masks.iter().chain(&prep.test_masks))
    {
        write_png_unit(&masks_dir.join(format!("{}.png", v.name)), m)?;
    }
    for (v, (rgb, _)) in ds.train.iter().zip(&prep.inpainted) {
        write_png_unit(&out.join("inpainted").join(format!("{}.png", v.name)), rgb)?;
    }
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
            let rd = tr.render(&v.camera, ds.background);
            out_db.push(psnr(&rd.rgb, &v.composited(ds.background), Some(o)));
            if let Some(clean) = &v.clean_rgb {
                in_db.push(psnr(&rd.rgb, clean, Some(m)));
            }
        }
        (mean(out_db).unwrap_or(f64::NAN), mean(in_db))
    };
    let total_steps = cfg.train.steps
        + match (r.mode, cfg.round_start) {
            (RemovalMode::ViewSelection, RoundStart::Restart) => cfg.rounds * cfg.round_steps,
            _ => 0,
        };
    let ev = RemovalEval {
        every: (total_steps / crate::budget::CURVE_POINTS).max(1),
        eval: &heldout,
    };
    let (tr, sel, psnr_curve) = train_removal_logged(
        ds,
        &prep,
        &cfg,
        r.mode,
        (!ds.test.is_empty()).then_some(&ev),
    );
    let secs = t0.elapsed().as_secs_f64();
    let renders = ds
        .test
        .iter()
        .map(|v| renderer.render(&tr, &v.camera, ds.background))
        .collect::<Result<Vec<_>>>()?;
    let renders_dir = out.join("renders");
    for (v, rd) in ds.test.iter().zip(&renders) {
        write_render(&renders_dir, &v.name, rd)?;
        write_png_unit(
            &out.join("heldout").join(format!("{}.png", v.name)),
            &v.composited(ds.background),
        )?;
    }
    // Baseline (a), each test view inpainted in its own mask, written beside the field's
    // renders so a dataset without truth (a recording) can be scored afterwards.
    let a = inpaint_only(ds, &prep.test_masks, inp.as_ref())?;
    for (v, (rgb, _)) in ds.test.iter().zip(&a) {
        write_png_unit(
            &out.join("inpaint_only").join(format!("{}.png", v.name)),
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
    let path = render_path(opts, ds, &tr, renderer)?;
    Ok(RemovalReport {
        mode: r.mode,
        inpainter: inp.name().to_string(),
        removal_box: bx,
        train_secs: secs,
        steps: opts.train.steps(),
        removal: field_metrics,
        inpaint_only: baseline,
        selection: sel,
        rounds: cfg.rounds,
        round_start: cfg.round_start,
        psnr_curve,
        renderer: renderer.name(),
        cameras,
        path,
        command: parallax_core::command::current(),
    })
}

fn run_dynamic_job(
    ds: &Dataset,
    cameras: CamerasUsed,
    opts: &ReconJobOptions,
    d: &DynamicOptions,
    naive: bool,
    train: TrainConfig,
    log: &dyn Fn(&str),
) -> Result<DynamicJobReport> {
    let t0 = Instant::now();
    let inp = opts.inpainter.build()?;
    let run = run_dynamic(ds, &train, d, inp.as_ref(), naive, log)?;
    let secs = t0.elapsed().as_secs_f64();
    let out = &opts.out;
    let masks_dir = out.join("dynamic_masks");
    for (v, m) in ds.train.iter().zip(&run.masks.masks) {
        write_png_unit(&masks_dir.join(format!("{}.png", v.name)), m)?;
    }
    let renders_dir = out.join("renders");
    for (v, r) in ds.test.iter().zip(&run.renders) {
        write_render(&renders_dir, &v.name, r)?;
    }
    for (v, m) in ds.test.iter().zip(&run.eval_masks) {
        write_png_unit(&out.join("eval_masks").join(format!("{}.png", v.name)), m)?;
    }
    Ok(DynamicJobReport {
        mode: "remove_dynamic",
        inpainter: inp.name().to_string(),
        cameras,
        train_secs: secs,
        steps: opts.train.steps(),
        dynamic: run.report,
        command: parallax_core::command::current(),
    })
}

fn run_surface_job(
    ds: &Dataset,
    cameras: CamerasUsed,
    opts: &ReconJobOptions,
    s: &SurfaceOptions,
    log: &dyn Fn(&str),
) -> Result<SurfaceJobReport> {
    let t = &opts.train;
    let cfg = surface_config(
        t.grid.unwrap_or(SURFACE_GRID),
        t.steps(),
        t.batch,
        t.sh_degree()?.unwrap_or(ShDegree::Zero),
        s.init_steps,
    )?;
    let inp = opts.inpainter.build()?;
    let (surface, tr) = run_surface(ds, cfg, s, inp.as_ref(), &opts.out, &write_render, log)?;
    let path = render_path_with(opts, ds, &|cam| Ok(tr.render(cam, ds.background)))?;
    Ok(SurfaceJobReport {
        surface,
        cameras,
        path,
        command: parallax_core::command::current(),
    })
}
