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
use parallax_calib::rectify::Rectification;
use parallax_recon::io::{read_png, write_png_unit};
use parallax_recon::lightfield::dibr::{render, RenderOptions};
use parallax_recon::lightfield::disparity::{MatchOptions, Method};
use parallax_recon::lightfield::hci::{self, read_pfm, write_pfm};
use parallax_recon::lightfield::refine::RefineOptions;
use parallax_recon::lightfield::volume::{self, AdmissibleVolume};
use parallax_recon::lightfield::{
    crop_mask, view_disparity, ArrayGeometry, DisparityMap, LfView, LightField,
};
use serde::{Deserialize, Serialize};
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

#[derive(Args, Debug, Clone)]
pub struct MatchArgs {
    #[arg(long, value_enum, default_value = "sgm")]
    pub method: Rung,
    /// Skip the colour-guided refinement and hole filling.
    #[arg(long)]
    pub no_refine: bool,
    /// Disparity range MIN,MAX in pixels per grid step (HCI: parameters.cfg's, else ±4).
    #[arg(long, value_parser = parse_pair)]
    pub disp_range: Option<(f64, f64)>,
    /// Rectified arrays: depth range NEAR,FAR in metres (the studio range by default).
    #[arg(long, value_parser = parse_pair, default_value = "0.8,6.0")]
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
    #[command(flatten)]
    pub matching: MatchArgs,
    #[arg(long)]
    pub out: PathBuf,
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
    #[command(flatten)]
    pub matching: MatchArgs,
    #[arg(long)]
    pub out: PathBuf,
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

/// The options of a rung for a disparity range.
pub fn rung_options(rung: Rung, range: (f64, f64)) -> MatchOptions {
    let m = match rung {
        Rung::Bm => Method::Bm,
        Rung::Sgm => Method::Sgm,
    };
    MatchOptions::new(m, range.0, range.1)
}

/// Refinement options matched to the finest hypothesis spacing of `opts` on `lf`.
pub fn refine_options(lf: &LightField, opts: &MatchOptions) -> RefineOptions {
    let longest = lf
        .views
        .iter()
        .flat_map(|a| {
            lf.views
                .iter()
                .map(move |b| (a.centre[0] - b.centre[0]).hypot(a.centre[1] - b.centre[1]))
        })
        .fold(1.0f64, f64::max);
    let levels = opts.levels(longest);
    RefineOptions::new((opts.d_max - opts.d_min) / (levels.len() - 1) as f64)
}

/// A rectified frameset as a light field: views, centres in pitch units about their mean,
/// the pitch (median adjacent spacing) and the rectification's pinhole.
pub fn read_rectified(rdir: &Path, frame: Option<&str>) -> Result<(LightField, String)> {
    let rpath = rdir.join("rectification.json");
    let rect: Rectification = serde_json::from_str(
        &std::fs::read_to_string(&rpath).with_context(|| format!("reading {}", rpath.display()))?,
    )
    .with_context(|| format!("{}: not a rectification", rpath.display()))?;
    let frame = match frame {
        Some(f) => f.to_string(),
        None => {
            let mut frames: Vec<String> = std::fs::read_dir(rdir)?
                .filter_map(|e| e.ok())
                .filter(|e| e.path().is_dir())
                .filter_map(|e| e.file_name().to_str().map(str::to_string))
                .collect();
            frames.sort();
            match frames.into_iter().next() {
                Some(f) => f,
                // A single frameset: `rectify` writes its images into RDIR itself.
                None if rect
                    .cameras
                    .first()
                    .is_some_and(|c| rdir.join(format!("camera-{}.png", c.id)).is_file()) =>
                {
                    String::new()
                }
                None => bail!(
                    "{}: no frameset folder and no camera-<id>.png images",
                    rdir.display()
                ),
            }
        }
    };
    let r = rect.rect_from_rig;
    let in_rect: Vec<[f64; 3]> = rect
        .cameras
        .iter()
        .map(|c| {
            let p = c.centre_in_rig;
            [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2])
        })
        .collect();
    let mut spacing = Vec::new();
    for (i, a) in rect.cameras.iter().enumerate() {
        for (j, b) in rect.cameras.iter().enumerate() {
            if (a.row == b.row && b.col == a.col + 1) || (a.col == b.col && b.row == a.row + 1) {
                spacing.push((in_rect[i][0] - in_rect[j][0]).hypot(in_rect[i][1] - in_rect[j][1]));
            }
        }
    }
    if spacing.is_empty() {
        bail!(
            "{}: no adjacent camera pair in the rectification",
            rpath.display()
        );
    }
    spacing.sort_by(f64::total_cmp);
    let pitch = spacing[spacing.len() / 2];
    let n = in_rect.len() as f64;
    let mean = [0, 1, 2].map(|i| in_rect.iter().map(|c| c[i]).sum::<f64>() / n);
    let mut views = Vec::new();
    for (k, cam) in rect.cameras.iter().enumerate() {
        let path = rdir.join(&frame).join(format!("camera-{}.png", cam.id));
        let img = read_png(&path)
            .with_context(|| format!("reading {}", path.display()))?
            .to_unit_f32();
        let rgb = if img.channels == 3 {
            img
        } else {
            let c = img.channels as usize;
            let mut out = parallax_core::ImageF32::new(img.width, img.height, 3);
            for (o, p) in out.data.chunks_exact_mut(3).zip(img.data.chunks_exact(c)) {
                o.copy_from_slice(&[p[0]; 3]);
            }
            out
        };
        if rgb.width != rect.width || rgb.height != rect.height {
            bail!(
                "{}: {}x{}, the rectification is {}x{}",
                path.display(),
                rgb.width,
                rgb.height,
                rect.width,
                rect.height
            );
        }
        views.push(LfView {
            id: cam.id,
            centre: [0, 1, 2].map(|i| (in_rect[k][i] - mean[i]) / pitch),
            rgb,
        });
    }
    let geometry = ArrayGeometry {
        inv_f_px: 1.0 / rect.f_px,
        cx: rect.cx,
        cy: rect.cy,
        pitch_m: Some(pitch),
    };
    Ok((LightField::new(geometry, views)?, frame))
}

/// What `D/lightfield.json` records: the geometry the maps refer to.
#[derive(Serialize, Deserialize)]
struct LightfieldFile {
    frame: String,
    f_px: f64,
    cx: f64,
    cy: f64,
    pitch_m: f64,
    /// Camera id and centre (pitch units, about the mean centre).
    views: Vec<(u32, [f64; 3])>,
    method: String,
    refined: bool,
    disparity_range: (f64, f64),
    /// The command line that wrote this file (absent when not known).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    command: Option<String>,
}

fn rectified_range(lf: &LightField, m: &MatchArgs) -> (f64, f64) {
    if let Some(r) = m.disp_range {
        return r;
    }
    let f = 1.0 / lf.geometry.inv_f_px;
    let p = lf.geometry.pitch_m.unwrap_or(1.0);
    (f * p / m.depth_range.1, f * p / m.depth_range.0)
}

/// Disparity of every view of a rectified frameset into `out` (the stage the demo runs on
/// its rectified recording); returns the light field and the maps.
pub fn rectified_disparity_stage(
    rdir: &Path,
    frame: Option<&str>,
    m: &MatchArgs,
    out: &Path,
) -> Result<(LightField, Vec<DisparityMap>)> {
    let (lf, frame) = read_rectified(rdir, frame)?;
    let range = rectified_range(&lf, m);
    let opts = rung_options(m.method, range);
    let ropts = (!m.no_refine).then(|| refine_options(&lf, &opts));
    std::fs::create_dir_all(out)?;
    let mut maps = Vec::new();
    for k in 0..lf.views.len() {
        let t = Instant::now();
        let map = view_disparity(&lf, k, &[], &opts, ropts.as_ref())?;
        let p = out.join(format!("disparity-{}.pfm", lf.views[k].id));
        write_pfm(&p, map.width, map.height, &map.disparity)?;
        println!(
            "camera {}: {} ({:.1} s, coverage {:.1} %)",
            lf.views[k].id,
            p.display(),
            t.elapsed().as_secs_f64(),
            100.0 * map.coverage()
        );
        maps.push(map);
    }
    let file = LightfieldFile {
        frame,
        f_px: 1.0 / lf.geometry.inv_f_px,
        cx: lf.geometry.cx,
        cy: lf.geometry.cy,
        pitch_m: lf.geometry.pitch_m.unwrap_or(f64::NAN),
        views: lf.views.iter().map(|v| (v.id, v.centre)).collect(),
        method: format!("{:?}", m.method).to_lowercase(),
        refined: !m.no_refine,
        disparity_range: range,
        command: parallax_core::command::current(),
    };
    std::fs::write(
        out.join("lightfield.json"),
        serde_json::to_string_pretty(&file)?,
    )?;
    Ok((lf, maps))
}

fn run_disparity(a: &DisparityArgs) -> Result<()> {
    match (&a.hci, &a.rectified) {
        (Some(dir), None) => {
            let scene = hci::read_scene(dir)?;
            let lf = &scene.light_field;
            let range = a
                .matching
                .disp_range
                .unwrap_or_else(|| scene.disparity_range());
            let opts = rung_options(a.matching.method, range);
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
                println!(
                    "view {:03}: {} ({:.1} s)",
                    lf.views[k].id,
                    a.out.join(&name).display(),
                    t.elapsed().as_secs_f64()
                );
            }
            Ok(())
        }
        (None, Some(rdir)) => {
            rectified_disparity_stage(rdir, a.frame.as_deref(), &a.matching, &a.out).map(|_| ())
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
) -> Result<(parallax_recon::lightfield::dibr::Rendered, Option<f64>)> {
    let lf = &scene.light_field;
    let range = m.disp_range.unwrap_or_else(|| scene.disparity_range());
    let (row, col) = (target / hci::GRID, target % hci::GRID);
    let half = (hci::GRID / 2) as f64;
    let target_centre = [col as f64 - half, row as f64 - half, 0.0];
    let mut excluded: Vec<usize> = exclude.iter().filter_map(|&id| lf.index_of(id)).collect();
    if let Some(t) = lf.index_of(target) {
        excluded.push(t);
    }
    let out = render_left_out(
        lf,
        target_centre,
        &excluded,
        range,
        m,
        &format!("view {target:03}"),
    )?
    .rendered;
    let psnr = lf.index_of(target).and_then(|t| {
        let mask = crop_mask(lf.width(), lf.height(), hci::EVAL_BORDER_PX);
        parallax_recon::metrics::psnr(&out.rgb, &lf.views[t].rgb, Some(&mask))
    });
    Ok((out, psnr))
}

/// Renders the view at `target_centre` (grid units) from the views of `lf` not in `excluded`
/// (indices), each source's disparity estimated here without the excluded views as matching
/// partners: what a held-out camera would have seen, from the others alone. Only the sources
/// the blend would weigh are matched (the renderer's own weight cut-off); a target outside
/// their outline is refused (it would extrapolate).
pub fn render_left_out(
    lf: &LightField,
    target_centre: [f64; 3],
    excluded: &[usize],
    range: (f64, f64),
    m: &MatchArgs,
    what: &str,
) -> Result<LeftOut> {
    let opts = rung_options(m.method, range);
    let ropts = (!m.no_refine).then(|| refine_options(lf, &opts));
    let ropt = RenderOptions::default();
    let weight = |k: usize| {
        let c = lf.views[k].centre;
        let d2 = (c[0] - target_centre[0]).powi(2) + (c[1] - target_centre[1]).powi(2);
        (-d2 / (2.0 * ropt.sigma_steps.powi(2))).exp()
    };
    let candidates: Vec<usize> = (0..lf.views.len())
        .filter(|k| !excluded.contains(k))
        .collect();
    let wmax = candidates.iter().map(|&k| weight(k)).fold(0.0, f64::max);
    let sources: Vec<usize> = candidates
        .into_iter()
        .filter(|&k| weight(k) >= ropt.min_weight_ratio * wmax)
        .collect();
    if sources.is_empty() {
        bail!("{what}: no source view left to render it from");
    }
    let hull: Vec<[f64; 3]> = sources.iter().map(|&k| lf.views[k].centre).collect();
    if !inside_hull_2d_within(&hull, target_centre, ON_OUTLINE_TOL_STEPS) {
        bail!(
            "{what} lies outside the outline of the source views: rendering it would extrapolate"
        );
    }
    let mut maps = Vec::new();
    for &k in &sources {
        maps.push(view_disparity(lf, k, excluded, &opts, ropts.as_ref())?);
    }
    let pairs: Vec<(&LfView, &DisparityMap)> = sources
        .iter()
        .zip(&maps)
        .map(|(&k, m)| (&lf.views[k], m))
        .collect();
    let started = Instant::now();
    let rendered = render(&lf.geometry, &pairs, target_centre, &ropt)?;
    Ok(LeftOut {
        render_ms: started.elapsed().as_secs_f64() * 1e3,
        rendered,
        sources,
        maps,
    })
}

/// A left-out view this far outside its sources' outline (grid steps) still counts as on it:
/// the edge views of a real array sit off their row by the mounting tolerance (2 mm of a
/// 120 mm pitch is 0.017), which is no extrapolation.
const ON_OUTLINE_TOL_STEPS: f64 = 0.05;

/// A view rendered from the others ([`render_left_out`]).
pub struct LeftOut {
    pub rendered: parallax_recon::lightfield::dibr::Rendered,
    /// Indices of the source views and their estimated disparity maps.
    pub sources: Vec<usize>,
    pub maps: Vec<DisparityMap>,
    /// The blend alone (disparity estimation not counted).
    pub render_ms: f64,
}

/// Whether `p` (x, y) lies inside or on the convex outline of `pts` (x, y): the admissible
/// volume's slice in the array plane (seed §9.5.2) is exactly this outline.
fn inside_hull_2d(pts: &[[f64; 3]], p: [f64; 3]) -> bool {
    inside_hull_2d_within(pts, p, 1e-9)
}

/// [`inside_hull_2d`], counting `p` inside when it is at most `tol` outside the outline.
fn inside_hull_2d_within(pts: &[[f64; 3]], p: [f64; 3], tol: f64) -> bool {
    if pts.len() < 3 {
        return pts
            .iter()
            .any(|q| (q[0] - p[0]).hypot(q[1] - p[1]) < tol.max(1e-9));
    }
    // p is inside iff no line through two source centres has p strictly on one side with all
    // the centres on the other.
    for a in pts {
        for b in pts {
            let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
            if ex.hypot(ey) < 1e-12 {
                continue;
            }
            let len = ex.hypot(ey);
            // Signed distance from the line a→b.
            let side = |q: &[f64; 3]| (ex * (q[1] - a[1]) - ey * (q[0] - a[0])) / len;
            let sp = side(&p);
            if pts.iter().all(|q| side(q) >= -1e-9) && sp < -tol {
                return false;
            }
        }
    }
    true
}

#[derive(Serialize)]
struct RenderedPose {
    file: String,
    pose_m: [f64; 3],
    admissible: bool,
    holes_percent: f64,
    render_ms: f64,
}

fn run_render(a: &RenderArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    if let Some(dir) = &a.hci {
        let scene = hci::read_scene(dir)?;
        let view = a.view.unwrap_or(hci::CENTRE_VIEW);
        let (out, psnr) = hci_render(&scene, view, &a.exclude, &a.matching)?;
        let p = a.out.join("view.png");
        write_png_unit(&p, &out.rgb)?;
        let holes = out.holes.iter().filter(|&&h| h).count() as f64 / out.holes.len() as f64;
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
        let out = render(
            &lf.geometry,
            &sources,
            pose.map(|c| c / pitch),
            &RenderOptions::default(),
        )?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let file = format!("view-{i:03}.png");
        write_png_unit(&a.out.join(&file), &out.rgb)?;
        let holes = out.holes.iter().filter(|&&h| h).count() as f64 / out.holes.len() as f64;
        println!(
            "{file}: pose {pose:?} m, admissible {admissible}, holes {:.2} %, {ms:.1} ms",
            100.0 * holes
        );
        report.push(RenderedPose {
            file,
            pose_m: *pose,
            admissible,
            holes_percent: 100.0 * holes,
            render_ms: ms,
        });
    }
    std::fs::write(
        a.out.join("render.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(())
}

/// Border left out of the held-out score of a rectified view, as a fraction of its width: the
/// rectified frame's edges hold pixels no source camera sees (unmapped, black) and warped
/// sources that leave the frame.
const RECT_EVAL_BORDER_FRAC: f64 = 0.04;

/// What `render --rectified RDIR --view ID` writes to `O/render.json`.
#[derive(Serialize)]
struct HeldOutRender {
    view: u32,
    sources: Vec<u32>,
    /// PSNR of the render against the camera's own rectified image (dB), over `eval_pixels`.
    psnr_db: f64,
    /// The same blend with every source's disparity replaced by its median (one fronto-parallel
    /// plane): what the estimated disparity adds over a plane sweep at one depth.
    flat_psnr_db: f64,
    eval_pixels: usize,
    holes_percent: f64,
    /// The blend alone.
    render_ms: f64,
    /// Disparity estimation of the sources and the blend.
    seconds: f64,
}

/// Renders camera `id` of a rectified frameset from the other cameras (their disparity
/// estimated without it) and scores it against its own rectified image: the light field's
/// held-out figure on a real array.
fn render_rectified_view(lf: &LightField, id: u32, a: &RenderArgs) -> Result<()> {
    let Some(t) = lf.index_of(id) else {
        let ids: Vec<u32> = lf.views.iter().map(|v| v.id).collect();
        bail!("--view {id}: no such camera in the rectified frameset (cameras {ids:?})");
    };
    let range = rectified_range(lf, &a.matching);
    let what = format!("camera {id}");
    let started = Instant::now();
    let left = render_left_out(lf, lf.views[t].centre, &[t], range, &a.matching, &what)?;
    let seconds = started.elapsed().as_secs_f64();
    let out = &left.rendered;
    let target = &lf.views[t].rgb;
    let border = (RECT_EVAL_BORDER_FRAC * lf.width() as f64).ceil() as usize;
    let mut mask = crop_mask(lf.width(), lf.height(), border);
    // Rectified pixels the camera itself cannot see are written black: not scored.
    for (m, p) in mask.data.iter_mut().zip(target.data.chunks_exact(3)) {
        if p.iter().all(|&v| v <= 0.0) {
            *m = 0.0;
        }
    }
    let eval_pixels = mask.data.iter().filter(|&&m| m > 0.0).count();
    let psnr = parallax_recon::metrics::psnr(&out.rgb, target, Some(&mask))
        .with_context(|| format!("{what}: no pixel left to score"))?;
    // The one-plane control: each source's disparity map replaced by its median.
    let flat_maps: Vec<DisparityMap> = left
        .maps
        .iter()
        .map(|map| {
            let mut v: Vec<f32> = map
                .disparity
                .iter()
                .copied()
                .filter(|d| d.is_finite())
                .collect();
            v.sort_by(f32::total_cmp);
            let mut flat = DisparityMap::new(map.width, map.height);
            flat.disparity
                .fill(v.get(v.len() / 2).copied().unwrap_or(0.0));
            flat.confidence.fill(1.0);
            flat
        })
        .collect();
    let pairs: Vec<(&LfView, &DisparityMap)> = left
        .sources
        .iter()
        .zip(&flat_maps)
        .map(|(&k, m)| (&lf.views[k], m))
        .collect();
    let flat = render(
        &lf.geometry,
        &pairs,
        lf.views[t].centre,
        &RenderOptions::default(),
    )?;
    let flat_psnr =
        parallax_recon::metrics::psnr(&flat.rgb, target, Some(&mask)).unwrap_or(f64::NAN);
    std::fs::create_dir_all(&a.out)?;
    write_png_unit(&a.out.join("view.png"), &out.rgb)?;
    let holes = out.holes.iter().filter(|&&h| h).count() as f64 / out.holes.len() as f64;
    let report = HeldOutRender {
        view: id,
        sources: left.sources.iter().map(|&k| lf.views[k].id).collect(),
        psnr_db: psnr,
        flat_psnr_db: flat_psnr,
        eval_pixels,
        holes_percent: 100.0 * holes,
        render_ms: left.render_ms,
        seconds,
    };
    std::fs::write(
        a.out.join("render.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    println!(
        "{}: camera {id} from {} others, PSNR {psnr:.2} dB (one-plane control {flat_psnr:.2} dB) over {eval_pixels} pixels, holes {:.2} %, {seconds:.1} s",
        a.out.join("view.png").display(),
        report.sources.len(),
        100.0 * holes
    );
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
