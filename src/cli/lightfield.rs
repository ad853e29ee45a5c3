//! `parallax lightfield disparity|render|volume`: light-field processing of a rectified planar
//! array (`parallax rectify` output) or of an HCI 4D light-field benchmark scene
//! (`parallax_recon::lightfield`).
//!
//! - `disparity --hci SCENE --out D` writes `D/disparity.pfm`, the centre view's disparity in
//!   the benchmark's convention (score it with the benchmark's toolkit);
//!   `disparity --rectified RDIR --out D` writes `D/disparity-<id>.pfm` for every camera of one
//!   frameset and `D/lightfield.json` (the geometry the maps refer to).
//! - `render --hci SCENE --view NNN --exclude NNN --out O` renders a view from the others
//!   (`O/view.png`, PSNR against the real view when it exists); `render --rectified RDIR
//!   --disparity D (--pose X,Y,Z | --path N) --out O` renders novel views (`O/view-KKK.png`)
//!   and `O/render.json`; poses outside the admissible volume are refused unless
//!   `--allow-extrapolation`, which renders and flags them.
//! - `volume (--rig R.toml | --grid RxC --pitch M) --scene-box H,D,FW,BW,DIST` prints the
//!   admissible observation volume (seed 003 §9.5.2) and, with `--eye-height`, how far behind
//!   the array an eye at that height can go (array height chosen for it).

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use parallax_recon::io::write_png_unit;
use parallax_recon::lightfield::dibr::{render, RenderOptions, RenderTiming, Rendered};
use parallax_recon::lightfield::disparity::{MatchOptions, Method, Partners};
use parallax_recon::lightfield::hci::{self, read_pfm, write_pfm};
use parallax_recon::lightfield::stage::{
    self, disparity_range_for_depth, inside_hull_2d_within, run_rectified_stage, score_held_out,
    HeldOutReport, LeftOut, StageOptions,
};
use parallax_recon::lightfield::volume::{self, AdmissibleVolume};
use parallax_recon::lightfield::{
    badpix_mse, crop_mask, view_disparity, DisparityMap, LfView, LightField,
};

/// The HCI benchmark's ground truth of the centre view, where a scene folder ships it.
const HCI_GT_FILE: &str = "gt_disp_lowres.pfm";
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Subcommand, Debug)]
pub enum LightfieldCommand {
    /// Disparity per view (pairs along rows and columns → merge → refinement).
    Disparity(DisparityArgs),
    /// Depth-image-based rendering of novel views.
    Render(RenderArgs),
    /// Admissible observation volume of a planar array for a scene volume.
    Volume(VolumeArgs),
}

/// Matching rung.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum Rung {
    /// Block matching on a census + AD cost (fast).
    Bm,
    /// Semi-global matching, 8 paths.
    Sgm,
}

/// Matching partners of each view.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum PartnerSet {
    /// The nearest view on each side along the row and the column.
    Nearest,
    /// Every view on the row and the column (longer baselines too).
    Line,
}

impl From<PartnerSet> for Partners {
    fn from(p: PartnerSet) -> Self {
        match p {
            PartnerSet::Nearest => Partners::Nearest,
            PartnerSet::Line => Partners::Line,
        }
    }
}

#[derive(Args, Debug, Clone)]
pub struct MatchArgs {
    #[arg(long, value_enum, default_value = "sgm")]
    pub method: Rung,
    /// Skip the colour-guided refinement and hole filling.
    #[arg(long)]
    pub no_refine: bool,
    /// Matching partners of each view. `line` by default: on HCI backgammon (3×3) it renders
    /// the centre view at 36.51 dB against 36.09 dB with `nearest`, on antinous (5×5) the
    /// centre disparity scores BadPix0.07 18.2 % against 31.9 %; it costs more matching time.
    #[arg(long, value_enum, default_value = "line")]
    pub partners: PartnerSet,
    /// Disparity range MIN,MAX in pixels per grid step (HCI: parameters.cfg's, else ±4).
    #[arg(long, value_parser = parse_pair)]
    pub disp_range: Option<(f64, f64)>,
    /// Rectified arrays: depth range NEAR,FAR in metres (the studio range by default).
    #[arg(long, value_parser = parse_pair, default_value = DEFAULT_DEPTH_RANGE_ARG)]
    pub depth_range: (f64, f64),
}

#[derive(Args, Debug)]
pub struct DisparityArgs {
    /// HCI scene folder (`input_CamNNN.png`, optional `parameters.cfg`).
    #[arg(long, conflicts_with = "rectified")]
    pub hci: Option<PathBuf>,
    /// `parallax rectify` output folder.
    #[arg(long)]
    pub rectified: Option<PathBuf>,
    /// Frameset subfolder of RDIR (default: the first).
    #[arg(long)]
    pub frame: Option<String>,
    /// HCI: write every view's map (`disparity_CamNNN.pfm`), not only the centre's.
    #[arg(long)]
    pub all_views: bool,
    /// Rectified arrays: also render this camera from the others (its disparity estimated
    /// without it) and score it against its own image (`OUT/held-out.png`).
    #[arg(long)]
    pub held_out: Option<u32>,
    /// Rectified arrays: novel views rendered along the array's middle row, first to last
    /// camera (`OUT/view-KKK.png`).
    #[arg(long, default_value_t = 0)]
    pub path_views: usize,
    /// Fewer disparity hypotheses than the default (faster, coarser before the sub-pixel fit).
    #[arg(long)]
    pub max_levels: Option<usize>,
    #[command(flatten)]
    pub matching: MatchArgs,
    #[arg(long)]
    pub out: PathBuf,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
    /// Print the report as JSON on stdout (rectified: `lightfield.json`; HCI: the maps
    /// written and their scores).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    #[arg(long, conflicts_with = "rectified")]
    pub hci: Option<PathBuf>,
    /// The view to render from the others, scored against it. HCI: index NNN = 9·row + col;
    /// rectified: a camera id (its disparity and image take no part; `--disparity` not needed).
    #[arg(long)]
    pub view: Option<u32>,
    /// HCI: views not to use (repeatable; the rendered view is always left out).
    #[arg(long)]
    pub exclude: Vec<u32>,
    #[arg(long)]
    pub rectified: Option<PathBuf>,
    #[arg(long)]
    pub frame: Option<String>,
    /// Output of `parallax lightfield disparity --rectified`.
    #[arg(long)]
    pub disparity: Option<PathBuf>,
    /// Target position X,Y,Z in metres, rectified array frame (x right, y down, z forward),
    /// relative to the mean camera centre.
    #[arg(long, value_parser = parse_triple, conflicts_with = "path")]
    pub pose: Option<[f64; 3]>,
    /// Render N views along the array's middle row, first to last camera.
    #[arg(long)]
    pub path: Option<usize>,
    /// Render poses outside the admissible volume too (flagged in render.json).
    #[arg(long)]
    pub allow_extrapolation: bool,
    /// Time the render this many times (median wall and CPU time in render.json).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Render with the wgpu DIBR kernels (binary built with `--features gpu`; needs a Vulkan
    /// adapter, e.g. lavapipe from mesa-vulkan-drivers). With `--view`, the CPU render is
    /// timed beside it and the two images compared.
    #[arg(long)]
    pub gpu: bool,
    #[command(flatten)]
    pub matching: MatchArgs,
    #[arg(long)]
    pub out: PathBuf,
    /// Write into a non-empty `--out` (e.g. the `--disparity` folder, where `parallax report`
    /// shows the render beside the maps).
    #[arg(long)]
    pub force: bool,
    /// Print `render.json` on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct VolumeArgs {
    /// Rig file: the nominal camera centres.
    #[arg(long, conflicts_with = "grid")]
    pub rig: Option<PathBuf>,
    /// A regular grid ROWSxCOLS instead of a rig (with --pitch).
    #[arg(long)]
    pub grid: Option<String>,
    /// Grid pitch, metres.
    #[arg(long, default_value_t = 0.12)]
    pub pitch: f64,
    /// Scene volume HEIGHT,DEPTH,FRONT_WIDTH,BACK_WIDTH,DISTANCE in metres (seed Fig. 9.5:
    /// standing on the floor, centred on the array, its front DISTANCE in front of it).
    #[arg(long, value_delimiter = ',', required = true)]
    pub scene_box: Vec<f64>,
    /// Eye height (m above the floor): report how far behind the array it can go, with the
    /// array height chosen for it.
    #[arg(long)]
    pub eye_height: Option<f64>,
    /// Array centre height above the floor (m); without it and with --eye-height it is chosen.
    #[arg(long)]
    pub array_height: Option<f64>,
}

fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("`{s}`: {e}"))?;
    match v.as_slice() {
        [a, b] if a < b => Ok((*a, *b)),
        _ => Err(format!("`{s}`: need MIN,MAX with MIN < MAX")),
    }
}

fn parse_triple(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("`{s}`: {e}"))?;
    match v.as_slice() {
        [a, b, c] => Ok([*a, *b, *c]),
        _ => Err(format!("`{s}`: need X,Y,Z")),
    }
}

pub fn run(cmd: LightfieldCommand) -> Result<()> {
    match cmd {
        LightfieldCommand::Disparity(a) => run_disparity(&a),
        LightfieldCommand::Render(a) => run_render(&a),
        LightfieldCommand::Volume(a) => run_volume(&a),
    }
}

/// The matching options of the arguments for a disparity range.
pub fn match_options(m: &MatchArgs, range: (f64, f64)) -> MatchOptions {
    let mut o = rung_options(m.method, range);
    o.partners = m.partners.into();
    o
}

/// The options of a rung for a disparity range.
pub fn rung_options(rung: Rung, range: (f64, f64)) -> MatchOptions {
    let m = match rung {
        Rung::Bm => Method::Bm,
        Rung::Sgm => Method::Sgm,
    };
    MatchOptions::new(m, range.0, range.1)
}

pub use parallax_recon::lightfield::stage::{read_rectified, refine_options};

/// The stage options of matching arguments (no novel views, no held-out camera).
pub fn stage_options(m: &MatchArgs) -> StageOptions {
    StageOptions {
        method: match m.method {
            Rung::Bm => Method::Bm,
            Rung::Sgm => Method::Sgm,
        },
        refine: !m.no_refine,
        partners: m.partners.into(),
        depth_range_m: m.depth_range,
        disparity_range: m.disp_range,
        max_levels: None,
        path_views: 0,
        held_out: None,
    }
}

/// The stage options of `lightfield disparity --rectified`.
pub fn disparity_stage_options(a: &DisparityArgs) -> StageOptions {
    StageOptions {
        max_levels: a.max_levels,
        path_views: a.path_views,
        held_out: a.held_out,
        ..stage_options(&a.matching)
    }
}

/// The `parallax lightfield disparity --rectified …` command that runs
/// [`run_rectified_stage`]`(rdir, frame, o, out)`, as argv (program name first). Every option
/// has a flag, so the command reproduces the stage exactly.
pub fn disparity_command_line(
    rdir: &Path,
    frame: Option<&str>,
    o: &StageOptions,
    out: &Path,
) -> Result<Vec<String>> {
    let StageOptions {
        method,
        refine,
        partners,
        depth_range_m,
        disparity_range,
        max_levels,
        path_views,
        held_out,
    } = o;
    let mut w = super::Argv::new(&["lightfield", "disparity"]);
    w.path("--rectified", rdir)?;
    if let Some(f) = frame {
        w.opt("--frame", f);
    }
    if *method != Method::Sgm {
        w.opt("--method", "bm");
    }
    if !refine {
        w.flag("--no-refine");
    }
    // Always spelled out: the CLI's default (`line`) differs from the library's (`nearest`).
    w.opt(
        "--partners",
        match partners {
            Partners::Line => "line",
            Partners::Nearest => "nearest",
        },
    );
    if let Some((a, b)) = disparity_range {
        w.opt_eq("--disp-range", format!("{a},{b}"));
    }
    if *depth_range_m != DEFAULT_DEPTH_RANGE_M {
        w.opt(
            "--depth-range",
            format!("{},{}", depth_range_m.0, depth_range_m.1),
        );
    }
    if let Some(n) = max_levels {
        w.opt("--max-levels", n);
    }
    if *path_views != 0 {
        w.opt("--path-views", path_views);
    }
    if let Some(id) = held_out {
        w.opt("--held-out", id);
    }
    w.path("--out", out)?;
    Ok(w.into_argv())
}

/// `--depth-range`'s default: the studio range the rig files are designed for.
const DEFAULT_DEPTH_RANGE_M: (f64, f64) = (0.8, 6.0);
/// [`DEFAULT_DEPTH_RANGE_M`] as the flag spells it.
const DEFAULT_DEPTH_RANGE_ARG: &str = "0.8,6.0";

/// One HCI map `lightfield disparity --hci` wrote (`--json`).
#[derive(Serialize)]
struct HciMap {
    view: u32,
    file: PathBuf,
    seconds: f64,
    /// Against the scene's ground truth, where it ships one (15-px border, missing as 0).
    badpix_007_percent: Option<f64>,
    badpix_003_percent: Option<f64>,
    mse_x100: Option<f64>,
}

fn run_disparity(a: &DisparityArgs) -> Result<()> {
    super::refuse_non_empty(&a.out, a.force)?;
    match (&a.hci, &a.rectified) {
        (Some(dir), None) => {
            if a.held_out.is_some() || a.path_views > 0 {
                bail!("--held-out and --path-views are for --rectified arrays (HCI: `lightfield render --hci`)");
            }
            let scene = hci::read_scene(dir)?;
            let lf = &scene.light_field;
            let range = a
                .matching
                .disp_range
                .unwrap_or_else(|| scene.disparity_range());
            let opts = match_options(&a.matching, range);
            let ropts = (!a.matching.no_refine).then(|| refine_options(lf, &opts));
            std::fs::create_dir_all(&a.out)?;
            let centre = lf.index_of(hci::CENTRE_VIEW).with_context(|| {
                format!("{}: no input_Cam040.png (the centre view)", dir.display())
            })?;
            let ks: Vec<usize> = if a.all_views {
                (0..lf.views.len()).collect()
            } else {
                vec![centre]
            };
            let mut written = Vec::new();
            for k in ks {
                let t = Instant::now();
                let map = view_disparity(lf, k, &[], &opts, ropts.as_ref())?;
                let name = if k == centre && !a.all_views {
                    "disparity.pfm".to_string()
                } else {
                    format!("disparity_Cam{:03}.pfm", lf.views[k].id)
                };
                write_pfm(&a.out.join(&name), map.width, map.height, &map.disparity)?;
                if k == centre && a.all_views {
                    write_pfm(
                        &a.out.join("disparity.pfm"),
                        map.width,
                        map.height,
                        &map.disparity,
                    )?;
                }
                let mut entry = HciMap {
                    view: lf.views[k].id,
                    file: a.out.join(&name),
                    seconds: t.elapsed().as_secs_f64(),
                    badpix_007_percent: None,
                    badpix_003_percent: None,
                    mse_x100: None,
                };
                if !a.json {
                    println!(
                        "view {:03}: {} ({:.1} s)",
                        entry.view,
                        entry.file.display(),
                        entry.seconds
                    );
                }
                // The benchmark's own score where its ground truth lies beside the views.
                let gt_path = dir.join(HCI_GT_FILE);
                if k == centre && gt_path.is_file() {
                    let (gw, gh, gt) = read_pfm(&gt_path)?;
                    if (gw, gh) == (map.width, map.height) {
                        let filled: Vec<f32> = map
                            .disparity
                            .iter()
                            .map(|d| if d.is_finite() { *d } else { 0.0 })
                            .collect();
                        let (w, h) = (gw as usize, gh as usize);
                        let b = hci::EVAL_BORDER_PX;
                        if let (Some((b7, mse)), Some((b3, _))) = (
                            badpix_mse(&filled, &gt, w, h, b, 0.07),
                            badpix_mse(&filled, &gt, w, h, b, 0.03),
                        ) {
                            (
                                entry.badpix_007_percent,
                                entry.badpix_003_percent,
                                entry.mse_x100,
                            ) = (Some(b7), Some(b3), Some(mse));
                            if !a.json {
                                println!(
                                    "  against {}: BadPix0.07 {b7:.2} %, BadPix0.03 {b3:.2} %, MSE×100 {mse:.3} (15-px border, missing pixels as 0)",
                                    gt_path.display()
                                );
                            }
                        }
                    }
                }
                written.push(entry);
            }
            if a.json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&serde_json::json!({ "views": written }))?
                );
            }
            Ok(())
        }
        (None, Some(rdir)) => {
            let r = run_rectified_stage(
                rdir,
                a.frame.as_deref(),
                &disparity_stage_options(a),
                &a.out,
            )?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&r)?);
                return Ok(());
            }
            for v in &r.disparity {
                println!(
                    "camera {}: {} ({:.1} s, coverage {:.1} %, median depth {:.2} m)",
                    v.id,
                    v.file.display(),
                    v.seconds,
                    v.coverage_percent,
                    v.median_depth_m
                );
            }
            if let Some(h) = &r.held_out {
                println!(
                    "camera {} from {} others: PSNR {:.2} dB (one-plane control {:.2} dB), holes {:.2} %",
                    h.view,
                    h.sources.len(),
                    h.psnr_db,
                    h.flat_psnr_db,
                    h.holes_percent
                );
            }
            println!("  wrote {}", a.out.join("lightfield.json").display());
            Ok(())
        }
        _ => bail!("give --hci SCENE_DIR or --rectified RDIR"),
    }
}

/// HCI: renders view `target` of the scene from the other views (minus `exclude`), each with
/// its own estimated disparity. Returns the image and, when the real view exists, the PSNR
/// over the benchmark's 15-px-cropped frame.
pub fn hci_render(
    scene: &hci::HciScene,
    target: u32,
    exclude: &[u32],
    m: &MatchArgs,
    gpu: bool,
) -> Result<(Rendered, Option<f64>)> {
    let lf = &scene.light_field;
    let range = m.disp_range.unwrap_or_else(|| scene.disparity_range());
    let (row, col) = (target / hci::GRID, target % hci::GRID);
    let half = (hci::GRID / 2) as f64;
    let target_centre = [col as f64 - half, row as f64 - half, 0.0];
    let mut excluded: Vec<usize> = exclude.iter().filter_map(|&id| lf.index_of(id)).collect();
    if let Some(t) = lf.index_of(target) {
        excluded.push(t);
    }
    let left = render_left_out(
        lf,
        target_centre,
        &excluded,
        range,
        m,
        &format!("view {target:03}"),
    )?;
    let out = if gpu {
        let pairs: Vec<(&LfView, &DisparityMap)> = left
            .sources
            .iter()
            .zip(&left.maps)
            .map(|(&k, m)| (&lf.views[k], m))
            .collect();
        let mut r = Renderer::new(true, &pairs)?;
        let g = r.render(&lf.geometry, target_centre)?;
        let (worst, n) = render_difference(&g, &left.rendered, GPU_CPU_DIFF_TOL);
        // On stderr: with `--json` stdout holds the one JSON document.
        eprintln!(
            "{}: {n} pixels differ from the CPU render by > {GPU_CPU_DIFF_TOL} (largest {worst:.2e})",
            r.describe()
        );
        g
    } else {
        left.rendered
    };
    let psnr = lf.index_of(target).and_then(|t| {
        let mask = crop_mask(lf.width(), lf.height(), hci::EVAL_BORDER_PX);
        parallax_recon::metrics::psnr(&out.rgb, &lf.views[t].rgb, Some(&mask))
    });
    Ok((out, psnr))
}

/// [`stage::render_left_out`] with the options of the matching arguments.
pub fn render_left_out(
    lf: &LightField,
    target_centre: [f64; 3],
    excluded: &[usize],
    range: (f64, f64),
    m: &MatchArgs,
    what: &str,
) -> Result<LeftOut> {
    let opts = match_options(m, range);
    let ropts = (!m.no_refine).then(|| refine_options(lf, &opts));
    Ok(stage::render_left_out(
        lf,
        target_centre,
        excluded,
        &opts,
        ropts.as_ref(),
        what,
    )?)
}

/// Whether `p` (x, y) lies inside or on the convex outline of `pts` (x, y): the admissible
/// volume's slice in the array plane (seed §9.5.2) is exactly this outline.
fn inside_hull_2d(pts: &[[f64; 3]], p: [f64; 3]) -> bool {
    inside_hull_2d_within(pts, p, 1e-9)
}

#[derive(Serialize)]
struct RenderedPose {
    file: String,
    pose_m: [f64; 3],
    admissible: bool,
    holes_percent: f64,
    render_ms: f64,
}

/// `render.json` of a render along poses (`--pose` / `--path`).
#[derive(Serialize)]
struct PosesFile {
    /// The command line that rendered them (see `parallax_core::command`).
    #[serde(skip_serializing_if = "Option::is_none")]
    command: Option<String>,
    views: Vec<RenderedPose>,
}

/// Writes `O/render.json` and, with `--json`, prints it.
fn write_render_json(a: &RenderArgs, v: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(v)?;
    let p = a.out.join("render.json");
    std::fs::write(&p, &text).with_context(|| p.display().to_string())?;
    if a.json {
        println!("{text}");
    }
    Ok(())
}

/// The DIBR renderer of a `render` command: the CPU reference, or (`--gpu`) the wgpu kernels
/// with the sources uploaded once.
pub enum Renderer<'a> {
    Cpu(Vec<(&'a LfView, &'a DisparityMap)>),
    #[cfg(feature = "gpu")]
    Gpu(Box<GpuRender>),
}

/// The wgpu DIBR kernels with their sources on the device.
#[cfg(feature = "gpu")]
pub struct GpuRender {
    dibr: parallax_recon::lightfield::gpu::GpuDibr,
    sources: parallax_recon::lightfield::gpu::GpuSources,
}

/// The GPU renderer with `pairs` uploaded.
#[cfg(feature = "gpu")]
fn gpu_renderer<'a>(pairs: &[(&'a LfView, &'a DisparityMap)]) -> Result<Renderer<'a>> {
    let dibr = parallax_recon::lightfield::gpu::GpuDibr::new()?;
    let sources = dibr.upload(pairs)?;
    Ok(Renderer::Gpu(Box::new(GpuRender { dibr, sources })))
}

/// Without the `gpu` feature there is no GPU renderer ([`check_gpu_flag`] says so first).
#[cfg(not(feature = "gpu"))]
fn gpu_renderer<'a>(_pairs: &[(&'a LfView, &'a DisparityMap)]) -> Result<Renderer<'a>> {
    check_gpu_flag(true)?;
    bail!("--gpu: no GPU renderer in this build")
}

/// Refuses `--gpu` in a binary built without the `gpu` feature, before any work.
pub fn check_gpu_flag(gpu: bool) -> Result<()> {
    if gpu && !cfg!(feature = "gpu") {
        bail!("--gpu: this binary was built without the `gpu` feature (cargo build --release --features gpu)");
    }
    Ok(())
}

impl<'a> Renderer<'a> {
    /// The CPU renderer, or with `gpu` the GPU one (the sources uploaded here).
    pub fn new(gpu: bool, pairs: &[(&'a LfView, &'a DisparityMap)]) -> Result<Self> {
        check_gpu_flag(gpu)?;
        if gpu {
            gpu_renderer(pairs)
        } else {
            Ok(Renderer::Cpu(pairs.to_vec()))
        }
    }

    /// Renders the view at `target` (pitch units) with the default options.
    pub fn render(
        &mut self,
        g: &parallax_recon::lightfield::ArrayGeometry,
        target: [f64; 3],
    ) -> Result<Rendered> {
        let ro = RenderOptions::default();
        Ok(match self {
            Renderer::Cpu(pairs) => render(g, pairs, target, &ro)?,
            #[cfg(feature = "gpu")]
            Renderer::Gpu(r) => r.dibr.render(&mut r.sources, g, target, &ro)?,
        })
    }

    /// "CPU", or the GPU adapter with the upload time.
    pub fn describe(&self) -> String {
        match self {
            Renderer::Cpu(_) => "CPU".into(),
            #[cfg(feature = "gpu")]
            Renderer::Gpu(r) => format!(
                "GPU {} (sources uploaded in {:.1} ms)",
                r.dibr.adapter_name(),
                r.sources.upload_ms
            ),
        }
    }
}

/// Largest colour difference between two renders and the pixels differing by more than
/// `tol` (or in hole status).
pub fn render_difference(a: &Rendered, b: &Rendered, tol: f32) -> (f32, usize) {
    let (mut worst, mut n) = (0f32, 0usize);
    for p in 0..a.holes.len() {
        let d = (0..3)
            .map(|c| (a.rgb.data[3 * p + c] - b.rgb.data[3 * p + c]).abs())
            .fold(0f32, f32::max);
        worst = worst.max(d);
        n += usize::from(d > tol || a.holes[p] != b.holes[p]);
    }
    (worst, n)
}

/// Colour difference (of [0, 1]) beyond which a GPU pixel counts as different from the CPU's
/// in the printed comparison: a tenth of a grey level of 255.
pub const GPU_CPU_DIFF_TOL: f32 = 4e-4;

fn run_render(a: &RenderArgs) -> Result<()> {
    check_gpu_flag(a.gpu)?;
    super::refuse_non_empty(&a.out, a.force)?;
    std::fs::create_dir_all(&a.out)?;
    if let Some(dir) = &a.hci {
        let scene = hci::read_scene(dir)?;
        let view = a.view.unwrap_or(hci::CENTRE_VIEW);
        let (out, psnr) = hci_render(&scene, view, &a.exclude, &a.matching, a.gpu)?;
        let p = a.out.join("view.png");
        write_png_unit(&p, &out.rgb)?;
        let holes = out.holes.iter().filter(|&&h| h).count() as f64 / out.holes.len() as f64;
        let file = serde_json::json!({
            "command": parallax_core::command::current(),
            "view": view,
            "exclude": a.exclude,
            "sources": out.weights.len(),
            "psnr_db": psnr,
            "holes_percent": 100.0 * holes,
        });
        write_render_json(a, &file)?;
        if a.json {
            return Ok(());
        }
        match psnr {
            Some(db) => println!(
                "{}: view {view:03} from {} sources, PSNR {db:.2} dB (15-px crop), holes {:.2} %",
                p.display(),
                out.weights.len(),
                100.0 * holes
            ),
            None => println!(
                "{}: view {view:03} from {} sources, holes {:.2} %",
                p.display(),
                out.weights.len(),
                100.0 * holes
            ),
        }
        return Ok(());
    }
    let Some(rdir) = &a.rectified else {
        bail!("give --hci SCENE_DIR, or --rectified RDIR with --disparity D or --view ID");
    };
    let (lf, _) = read_rectified(rdir, a.frame.as_deref())?;
    if let Some(id) = a.view {
        return render_rectified_view(&lf, id, a);
    }
    let Some(ddir) = &a.disparity else {
        bail!("--rectified needs --disparity D (the maps to render from), or --view ID to render a camera from the others");
    };
    let pitch = lf.geometry.pitch_m.unwrap_or(1.0);
    let mut maps = Vec::new();
    for v in &lf.views {
        let p = ddir.join(format!("disparity-{}.pfm", v.id));
        let (w, h, d) = read_pfm(&p)?;
        if (w, h) != (lf.width(), lf.height()) {
            bail!(
                "{}: {w}x{h}, the views are {}x{}",
                p.display(),
                lf.width(),
                lf.height()
            );
        }
        let mut m = DisparityMap::new(w, h);
        m.disparity = d;
        m.confidence.fill(1.0);
        maps.push(m);
    }
    let poses_m: Vec<[f64; 3]> = match (a.pose, a.path) {
        (Some(p), None) => vec![p],
        (None, Some(n)) if n > 0 => {
            let xs = lf.views.iter().map(|v| v.centre[0]);
            let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                (a.min(x), b.max(x))
            });
            (0..n)
                .map(|i| {
                    let t = if n == 1 {
                        0.5
                    } else {
                        i as f64 / (n - 1) as f64
                    };
                    [(x0 + t * (x1 - x0)) * pitch, 0.0, 0.0]
                })
                .collect()
        }
        _ => bail!("give --pose X,Y,Z or --path N (N > 0)"),
    };
    let vol = scene_volume(&lf, &maps)?;
    let sources: Vec<(&LfView, &DisparityMap)> = lf.views.iter().zip(&maps).collect();
    let mut renderer = Renderer::new(a.gpu, &sources)?;
    if !a.json {
        println!("renderer: {}", renderer.describe());
    }
    let mut report = Vec::new();
    for (i, pose) in poses_m.iter().enumerate() {
        let centres_m: Vec<[f64; 3]> = lf
            .views
            .iter()
            .map(|v| v.centre.map(|c| c * pitch))
            .collect();
        let admissible = if pose[2].abs() < 1e-12 {
            inside_hull_2d(&centres_m, *pose)
        } else {
            vol.as_ref().is_some_and(|v| v.contains(*pose))
        };
        if !admissible && !a.allow_extrapolation {
            bail!("pose {pose:?} m lies outside the admissible observation volume (would extrapolate); pass --allow-extrapolation to render it flagged");
        }
        let t = Instant::now();
        let out = renderer.render(&lf.geometry, pose.map(|c| c / pitch))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let file = format!("view-{i:03}.png");
        write_png_unit(&a.out.join(&file), &out.rgb)?;
        let holes = out.holes.iter().filter(|&&h| h).count() as f64 / out.holes.len() as f64;
        if !a.json {
            println!(
                "{file}: pose {pose:?} m, admissible {admissible}, holes {:.2} %, {ms:.1} ms",
                100.0 * holes
            );
        }
        report.push(RenderedPose {
            file,
            pose_m: *pose,
            admissible,
            holes_percent: 100.0 * holes,
            render_ms: ms,
        });
    }
    write_render_json(
        a,
        &PosesFile {
            command: parallax_core::command::current(),
            views: report,
        },
    )
}

/// What `render --rectified RDIR --view ID` writes to `O/render.json`.
#[derive(Serialize)]
struct HeldOutFile {
    /// The command line that rendered it (see `parallax_core::command`).
    #[serde(skip_serializing_if = "Option::is_none")]
    command: Option<String>,
    #[serde(flatten)]
    report: HeldOutReport,
    /// Renders timed again after the first (`--repeat`): the median wall time of one and
    /// the median process CPU time of one (user + system, all threads), ms. On a loaded
    /// machine the CPU time is the figure to compare: wall time includes waiting for a core.
    repeats: usize,
    render_median_ms: f64,
    render_cpu_ms: f64,
    /// The source maps: estimated here without the held-out camera, or the folder of an
    /// earlier such run they were read from.
    maps_from: String,
    /// With `--gpu`: the GPU render's figures (the PSNR above is then the GPU render's).
    #[serde(skip_serializing_if = "Option::is_none")]
    gpu: Option<GpuFigures>,
}

/// The GPU render beside the CPU one (`render --view ID --gpu`).
#[derive(Serialize)]
struct GpuFigures {
    adapter: String,
    render_median_ms: f64,
    render_cpu_ms: f64,
    timing: RenderTiming,
    /// Largest colour difference from the CPU render, and pixels differing by more than
    /// [`GPU_CPU_DIFF_TOL`] (or in hole status).
    max_abs_diff_vs_cpu: f32,
    pixels_differing: usize,
}

/// User + system CPU seconds of this process so far (all threads).
pub fn process_cpu_secs() -> f64 {
    // SAFETY: getrusage writes one rusage struct into the zeroed value we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return f64::NAN;
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

/// Renders `target` with `r` `repeats` times: median wall ms and median process CPU ms of one
/// render (all threads, the GPU driver's included), and the timing breakdown of the median one.
pub fn time_renders(
    r: &mut Renderer,
    g: &parallax_recon::lightfield::ArrayGeometry,
    target: [f64; 3],
    repeats: usize,
) -> Result<(f64, f64, RenderTiming)> {
    let mut runs = Vec::new();
    for _ in 0..repeats.max(1) {
        let (t, c0) = (Instant::now(), process_cpu_secs());
        let out = r.render(g, target)?;
        runs.push((
            t.elapsed().as_secs_f64() * 1e3,
            (process_cpu_secs() - c0) * 1e3,
            out.timing,
        ));
    }
    let mid = runs.len() / 2;
    let mut cpu: Vec<f64> = runs.iter().map(|r| r.1).collect();
    cpu.sort_by(f64::total_cmp);
    runs.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok((runs[mid].0, cpu[mid], runs[mid].2))
}

/// The source maps an earlier `render --rectified --view ID --out D` wrote
/// (`D/source-disparity-<id>.pfm`, estimated without camera ID), checked against `D/render.json`
/// (same camera, same sources as this light field would use).
fn reuse_held_out_maps(lf: &LightField, t: usize, d: &Path, what: &str) -> Result<LeftOut> {
    let id = lf.views[t].id;
    let jp = d.join("render.json");
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&jp).with_context(|| format!("reading {}", jp.display()))?,
    )
    .with_context(|| format!("{}: bad JSON", jp.display()))?;
    if v["view"].as_u64() != Some(id as u64) {
        bail!(
            "{}: maps of a render of camera {}, not {id}: only maps estimated without camera {id} may render it",
            jp.display(),
            v["view"]
        );
    }
    let sources = stage::left_out_sources(lf, lf.views[t].centre, &[t], what)?;
    let ids: Vec<u64> = sources.iter().map(|&k| lf.views[k].id as u64).collect();
    let theirs: Vec<u64> = v["sources"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_u64()).collect())
        .unwrap_or_default();
    if ids != theirs {
        bail!(
            "{}: sources {theirs:?}, this frameset renders camera {id} from {ids:?}",
            jp.display()
        );
    }
    let mut maps = Vec::new();
    for &k in &sources {
        let p = d.join(format!("source-disparity-{}.pfm", lf.views[k].id));
        let (w, h, data) = read_pfm(&p)?;
        if (w, h) != (lf.width(), lf.height()) {
            bail!(
                "{}: {w}x{h}, the views are {}x{}",
                p.display(),
                lf.width(),
                lf.height()
            );
        }
        let mut m = DisparityMap::new(w, h);
        m.disparity = data;
        m.confidence.fill(1.0);
        maps.push(m);
    }
    Ok(stage::render_from_maps(
        lf,
        lf.views[t].centre,
        sources,
        maps,
    )?)
}

/// Renders camera `id` of a rectified frameset from the other cameras (their disparity
/// estimated without it, or read back with `--disparity D` from an earlier such run) and
/// scores it against its own rectified image: the light field's held-out figure on a real
/// array. Writes `O/view.png`, `O/source-disparity-<id>.pfm` and `O/render.json`.
fn render_rectified_view(lf: &LightField, id: u32, a: &RenderArgs) -> Result<()> {
    let Some(t) = lf.index_of(id) else {
        let ids: Vec<u32> = lf.views.iter().map(|v| v.id).collect();
        bail!("--view {id}: no such camera in the rectified frameset (cameras {ids:?})");
    };
    let what = format!("camera {id}");
    let started = Instant::now();
    let (left, maps_from) = match &a.disparity {
        Some(d) => (
            reuse_held_out_maps(lf, t, d, &what)?,
            d.display().to_string(),
        ),
        None => {
            let range = a
                .matching
                .disp_range
                .unwrap_or_else(|| disparity_range_for_depth(lf, a.matching.depth_range));
            (
                render_left_out(lf, lf.views[t].centre, &[t], range, &a.matching, &what)?,
                "estimated without the held-out camera".to_string(),
            )
        }
    };
    let seconds = started.elapsed().as_secs_f64();
    let mut left = left;
    let target = lf.views[t].centre;
    let (gpu, gpu_line) = if a.gpu {
        let pairs: Vec<(&LfView, &DisparityMap)> = left
            .sources
            .iter()
            .zip(&left.maps)
            .map(|(&k, m)| (&lf.views[k], m))
            .collect();
        let mut r = Renderer::new(true, &pairs)?;
        let (wall, cpu, timing) = time_renders(&mut r, &lf.geometry, target, a.repeat)?;
        let out = r.render(&lf.geometry, target)?;
        let (worst, differ) = render_difference(&out, &left.rendered, GPU_CPU_DIFF_TOL);
        let line = format!(
            "render on the {} (median of {}): {wall:.1} ms wall, {cpu:.1} ms CPU (forward warp {:.1} ms, backward warp + blend + read-back {:.1} ms, hole fill {:.1} ms); {differ} pixels differ from the CPU render by > {GPU_CPU_DIFF_TOL} (largest {worst:.2e})",
            r.describe(),
            a.repeat.max(1),
            timing.forward_ms,
            timing.blend_ms,
            timing.fill_ms
        );
        let fig = GpuFigures {
            adapter: r.describe(),
            render_median_ms: wall,
            render_cpu_ms: cpu,
            timing,
            max_abs_diff_vs_cpu: worst,
            pixels_differing: differ,
        };
        left.render_ms = wall;
        left.rendered = out;
        (Some(fig), Some(line))
    } else {
        (None, None)
    };
    let report = score_held_out(lf, t, &left, seconds)?;
    let pairs: Vec<(&LfView, &DisparityMap)> = left
        .sources
        .iter()
        .zip(&left.maps)
        .map(|(&k, m)| (&lf.views[k], m))
        .collect();
    let (render_median_ms, render_cpu_ms, timing) = time_renders(
        &mut Renderer::new(false, &pairs)?,
        &lf.geometry,
        target,
        a.repeat,
    )?;
    std::fs::create_dir_all(&a.out)?;
    write_png_unit(&a.out.join("view.png"), &left.rendered.rgb)?;
    for (&k, m) in left.sources.iter().zip(&left.maps) {
        let p = a
            .out
            .join(format!("source-disparity-{}.pfm", lf.views[k].id));
        write_pfm(&p, m.width, m.height, &m.disparity)?;
    }
    let file = HeldOutFile {
        command: parallax_core::command::current(),
        report,
        repeats: a.repeat.max(1),
        render_median_ms,
        render_cpu_ms,
        maps_from,
        gpu,
    };
    write_render_json(a, &file)?;
    if a.json {
        return Ok(());
    }
    let r = &file.report;
    println!(
        "{}: camera {id} from {} others, PSNR {:.2} dB (one-plane control {:.2} dB) over {} pixels, holes {:.2} %, {seconds:.1} s",
        a.out.join("view.png").display(),
        r.sources.len(),
        r.psnr_db,
        r.flat_psnr_db,
        r.eval_pixels,
        r.holes_percent
    );
    println!(
        "render {}x{} (median of {}): {render_median_ms:.1} ms wall, {render_cpu_ms:.1} ms CPU (forward warp {:.1} ms, backward warp + blend {:.1} ms, hole fill {:.1} ms)",
        lf.width(),
        lf.height(),
        file.repeats,
        timing.forward_ms,
        timing.blend_ms,
        timing.fill_ms
    );
    if let Some(line) = gpu_line {
        println!("{line}");
    }
    Ok(())
}

/// The admissible volume of a rectified light field (metres, array frame about the mean
/// centre) for the scene its disparity maps see: the frustum of the central view between the
/// nearest and farthest measured depth (1st / 99th percentile of disparity). `None` when the
/// maps reach infinity (disparity ≤ 0): no finite scene, only in-plane poses are judged.
fn scene_volume(lf: &LightField, maps: &[DisparityMap]) -> Result<Option<AdmissibleVolume>> {
    let mut d: Vec<f32> = maps
        .iter()
        .flat_map(|m| m.disparity.iter().copied())
        .filter(|v| v.is_finite())
        .collect();
    if d.is_empty() {
        return Ok(None);
    }
    d.sort_by(f32::total_cmp);
    let (lo, hi) = (d[d.len() / 100] as f64, d[d.len() * 99 / 100] as f64);
    if !(lo > 0.0) {
        return Ok(None);
    }
    let g = &lf.geometry;
    let (f, p) = (1.0 / g.inv_f_px, g.pitch_m.unwrap_or(1.0));
    let (w, h) = (lf.width() as f64, lf.height() as f64);
    let mut pts = Vec::new();
    for z in [f * p / hi, f * p / lo] {
        for (u, v) in [
            (0.0, 0.0),
            (w - 1.0, 0.0),
            (0.0, h - 1.0),
            (w - 1.0, h - 1.0),
        ] {
            pts.push([(u - g.cx) / f * z, (v - g.cy) / f * z, z]);
        }
    }
    let centres: Vec<[f64; 3]> = lf
        .views
        .iter()
        .map(|v| [v.centre[0] * p, v.centre[1] * p, 0.0])
        .collect();
    Ok(Some(AdmissibleVolume::new(&centres, &pts)?))
}

/// What `volume` computes: the array height used, the volume, its extent on the array axis
/// and how far back an eye at `--eye-height` may go.
struct VolumeFigures {
    array_height: f64,
    volume: AdmissibleVolume,
    axis: Option<(f64, f64)>,
    /// `Some(Some(z))`: the eye can go back to z ≤ 0; `Some(None)`: not admissible at the
    /// array plane; `None`: no `--eye-height`.
    eye_back: Option<Option<f64>>,
}

fn run_volume(a: &VolumeArgs) -> Result<()> {
    let f = volume_figures(a)?;
    let (hc, vol) = (f.array_height, &f.volume);
    println!("array centre at {hc:.3} m; {} half-spaces (x right, y up from the floor, z forward from the array, metres)", vol.half_spaces.len());
    if let Some((t0, t1)) = f.axis {
        println!("on the array axis: z from {t0:.3} to {t1:.3} m");
    }
    if let (Some(eye), Some(back)) = (a.eye_height, f.eye_back) {
        match back {
            Some(t0) => println!("an eye at {eye:.2} m can go back to z = {t0:.3} m"),
            None => println!("an eye at {eye:.2} m is not admissible at the array plane"),
        }
    }
    for hs in &vol.half_spaces {
        println!(
            "  {:+.5} x {:+.5} y {:+.5} z <= {:+.5}",
            hs.n[0], hs.n[1], hs.n[2], hs.c
        );
    }
    Ok(())
}

fn volume_figures(a: &VolumeArgs) -> Result<VolumeFigures> {
    let [height, depth, front, back, distance] = a.scene_box.as_slice() else {
        bail!("--scene-box needs HEIGHT,DEPTH,FRONT_WIDTH,BACK_WIDTH,DISTANCE");
    };
    let scene = volume::trapezoid_scene(*height, *depth, *front, *back, *distance);
    // The array: a grid, or a rig's nominal centres (x right, y up: the rig's y is down).
    let (rows, cols, centres_rel): (usize, usize, Vec<[f64; 2]>) = if let Some(g) = &a.grid {
        let (r, c) = g
            .split_once('x')
            .with_context(|| format!("--grid `{g}`: need ROWSxCOLS"))?;
        let (r, c): (usize, usize) = (r.parse()?, c.parse()?);
        let pts = volume::grid_centres(r, c, a.pitch, 0.0)
            .into_iter()
            .map(|p| [p[0], p[1]])
            .collect();
        (r, c, pts)
    } else if let Some(rp) = &a.rig {
        let rig = parallax_core::rig::Rig::load(rp)
            .with_context(|| format!("loading {}", rp.display()))?;
        let mut pts = Vec::new();
        for k in 0..rig.cameras.len() {
            let rt = rig.nominal_cam_from_rig(k).with_context(|| {
                format!(
                    "{}: camera {} has no nominal pose",
                    rp.display(),
                    rig.cameras[k].id
                )
            })?;
            let c = rt.inverse().translation();
            pts.push([c.x, -c.y]);
        }
        let n = pts.len() as f64;
        let m = [
            pts.iter().map(|p| p[0]).sum::<f64>() / n,
            pts.iter().map(|p| p[1]).sum::<f64>() / n,
        ];
        (
            0,
            0,
            pts.into_iter()
                .map(|p| [p[0] - m[0], p[1] - m[1]])
                .collect(),
        )
    } else {
        bail!("give --rig R.toml or --grid ROWSxCOLS");
    };
    let at =
        |hc: f64| -> Vec<[f64; 3]> { centres_rel.iter().map(|p| [p[0], p[1] + hc, 0.0]).collect() };
    let hc = match (a.array_height, a.eye_height) {
        (Some(h), _) => h,
        (None, Some(eye)) if rows > 0 => {
            volume::deepest_eye_position(rows, cols, a.pitch, &scene, [0.0, eye])?.1
        }
        (None, Some(eye)) => best_height(&at, &scene, eye)?,
        (None, None) => 0.5 * height,
    };
    let vol = AdmissibleVolume::new(&at(hc), &scene)?;
    let axis = vol.line_interval([0.0, hc, 0.0], [0.0, 0.0, 1.0]);
    let eye_back =
        a.eye_height.map(
            |eye| match vol.line_interval([0.0, eye, 0.0], [0.0, 0.0, 1.0]) {
                Some((t0, _)) if t0 <= 0.0 => Some(t0),
                _ => None,
            },
        );
    Ok(VolumeFigures {
        array_height: hc,
        volume: vol,
        axis,
        eye_back,
    })
}

/// The array height that lets an eye at `eye` go furthest back, for a rig's centres (scan).
fn best_height(at: &dyn Fn(f64) -> Vec<[f64; 3]>, scene: &[[f64; 3]], eye: f64) -> Result<f64> {
    let top = scene.iter().map(|p| p[1]).fold(0.0, f64::max);
    const SCAN: usize = 2000;
    let mut best = (f64::INFINITY, 0.5 * top);
    for i in 0..=SCAN {
        let hc = top * i as f64 / SCAN as f64;
        let vol = AdmissibleVolume::new(&at(hc), scene)?;
        if let Some((t0, t1)) = vol.line_interval([0.0, eye, 0.0], [0.0, 0.0, 1.0]) {
            if t0 <= 0.0 && t1 >= 0.0 && t0 < best.0 {
                best = (t0, hc);
            }
        }
    }
    if !best.0.is_finite() {
        bail!("an eye at {eye} m is admissible at no array height");
    }
    Ok(best.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(rig: Option<PathBuf>, grid: Option<&str>) -> VolumeArgs {
        VolumeArgs {
            rig,
            grid: grid.map(str::to_string),
            pitch: 0.12,
            // Seed 003 Fig. 9.5's scene box.
            scene_box: vec![2.0, 3.0, 1.4, 3.0, 2.0],
            eye_height: Some(1.8),
            array_height: None,
        }
    }

    /// `volume --rig` on a rig whose nominal centres form a 2x4 grid at 120 mm equals `volume
    /// --grid 2x4 --pitch 0.12`: the rig's centres (y down) are read into the same frame (y up
    /// about their mean), and the height scan finds the grid's analytic best height. The scan
    /// steps 1 mm over the 2 m scene, so the eye's reach agrees to that order.
    #[test]
    fn volume_of_a_rig_matches_its_grid() {
        let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("rigs/sim-planar-4x2.toml");
        let from_rig = volume_figures(&args(Some(rig), None)).unwrap();
        let from_grid = volume_figures(&args(None, Some("2x4"))).unwrap();
        let (r, g) = (
            from_rig.eye_back.flatten().unwrap(),
            from_grid.eye_back.flatten().unwrap(),
        );
        assert!((r - g).abs() < 2e-3, "eye reach: rig {r} m vs grid {g} m");
        let (ra, ga) = (from_rig.axis.unwrap(), from_grid.axis.unwrap());
        assert!(
            (ra.0 - ga.0).abs() < 5e-3 && (ra.1 - ga.1).abs() < 5e-3,
            "axis: rig {ra:?} vs grid {ga:?}"
        );
        assert!(r < 0.0, "an eye at 1.8 m behind a 2x4 array: {r}");
    }
}
