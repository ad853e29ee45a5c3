//! The light-field stage of a rectified recording (`parallax rectify` output): read one
//! frameset as a [`LightField`], estimate every camera's disparity, render novel views along
//! the array's middle row and, optionally, one camera from the others (its disparity estimated
//! without it) scored against its own image. [`run_rectified_stage`] is what the demo calls;
//! the `parallax lightfield` commands are built from the same pieces.

use super::dibr::{render, RenderOptions, RenderTiming, Rendered};
use super::disparity::{MatchOptions, Method, Partners};
use super::hci::write_pfm;
use super::refine::RefineOptions;
use super::{crop_mask, view_disparity, ArrayGeometry, DisparityMap, LfView, LightField};
use crate::error::{ReconError, Result};
use crate::io::{read_png, write_png_unit};
use parallax_calib::rectify::Rectification;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A rectified frameset as a light field: views, centres in pitch units about their mean, the
/// pitch (median adjacent spacing) and the rectification's pinhole. `frame` names the
/// frameset subfolder of `rdir` (default: the first; a single-frameset `rdir` holds the
/// images itself). Returns the light field and the frameset read ("" for `rdir` itself).
pub fn read_rectified(rdir: &Path, frame: Option<&str>) -> Result<(LightField, String)> {
    let rpath = rdir.join("rectification.json");
    let text = std::fs::read_to_string(&rpath).map_err(|e| ReconError::io(&rpath, e))?;
    let rect: Rectification = serde_json::from_str(&text).map_err(|e| ReconError::Json {
        path: rpath.clone(),
        source: e,
    })?;
    let frame = match frame {
        Some(f) => f.to_string(),
        None => {
            let mut frames: Vec<String> = std::fs::read_dir(rdir)
                .map_err(|e| ReconError::io(rdir, e))?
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
                None => {
                    return Err(ReconError::dataset(
                        rdir,
                        "no frameset folder and no camera-<id>.png images",
                    ))
                }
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
        return Err(ReconError::dataset(
            &rpath,
            "no adjacent camera pair in the rectification",
        ));
    }
    spacing.sort_by(f64::total_cmp);
    let pitch = spacing[spacing.len() / 2];
    let n = in_rect.len() as f64;
    let mean = [0, 1, 2].map(|i| in_rect.iter().map(|c| c[i]).sum::<f64>() / n);
    let mut views = Vec::new();
    for (k, cam) in rect.cameras.iter().enumerate() {
        let path = rdir.join(&frame).join(format!("camera-{}.png", cam.id));
        let img = read_png(&path)?.to_unit_f32();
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
            return Err(ReconError::dataset(
                &path,
                format!(
                    "{}x{}, the rectification is {}x{}",
                    rgb.width, rgb.height, rect.width, rect.height
                ),
            ));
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

/// The disparity range (pixels per grid step) of a metric light field for a depth range
/// NEAR, FAR in metres.
pub fn disparity_range_for_depth(lf: &LightField, depth_range_m: (f64, f64)) -> (f64, f64) {
    let f = 1.0 / lf.geometry.inv_f_px;
    let p = lf.geometry.pitch_m.unwrap_or(1.0);
    (f * p / depth_range_m.1, f * p / depth_range_m.0)
}

/// Refinement options matched to the finest hypothesis spacing of `opts` on `lf` (the longest
/// baseline of the array has the most levels).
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

/// A left-out view this far outside its sources' outline (grid steps) still counts as on it:
/// the edge views of a real array sit off their row by the mounting tolerance (2 mm of a
/// 120 mm pitch is 0.017), which is no extrapolation.
pub const ON_OUTLINE_TOL_STEPS: f64 = 0.05;

/// Whether `p` (x, y) lies inside the convex outline of `pts` (x, y) or at most `tol` outside
/// it: the admissible volume's slice in the array plane (seed §9.5.2) is exactly this outline.
pub fn inside_hull_2d_within(pts: &[[f64; 3]], p: [f64; 3], tol: f64) -> bool {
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

/// A view rendered from the others ([`render_left_out`]).
pub struct LeftOut {
    pub rendered: Rendered,
    /// Indices of the source views and their disparity maps.
    pub sources: Vec<usize>,
    pub maps: Vec<DisparityMap>,
    /// The render alone (forward warp, backward warp, blend, hole filling; disparity
    /// estimation not counted), wall milliseconds.
    pub render_ms: f64,
}

/// The source views of a render at `target_centre` (grid units) among the views of `lf` not
/// in `excluded`: those the blend would weigh (the renderer's own weight cut-off). Refused
/// when none is left or the target lies outside their outline (it would extrapolate).
pub fn left_out_sources(
    lf: &LightField,
    target_centre: [f64; 3],
    excluded: &[usize],
    what: &str,
) -> Result<Vec<usize>> {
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
        return Err(ReconError::Config(format!(
            "{what}: no source view left to render it from"
        )));
    }
    let hull: Vec<[f64; 3]> = sources.iter().map(|&k| lf.views[k].centre).collect();
    if !inside_hull_2d_within(&hull, target_centre, ON_OUTLINE_TOL_STEPS) {
        return Err(ReconError::Config(format!(
            "{what} lies outside the outline of the source views: rendering it would extrapolate"
        )));
    }
    Ok(sources)
}

/// Renders the view at `target_centre` (grid units) from the views of `lf` not in `excluded`
/// (indices), each source's disparity estimated here without the excluded views as matching
/// partners: what a held-out camera would have seen, from the others alone. Sources as
/// [`left_out_sources`].
pub fn render_left_out(
    lf: &LightField,
    target_centre: [f64; 3],
    excluded: &[usize],
    opts: &MatchOptions,
    ropts: Option<&RefineOptions>,
    what: &str,
) -> Result<LeftOut> {
    let sources = left_out_sources(lf, target_centre, excluded, what)?;
    let mut maps = Vec::new();
    for &k in &sources {
        maps.push(view_disparity(lf, k, excluded, opts, ropts)?);
    }
    render_from_maps(lf, target_centre, sources, maps)
}

/// [`render_left_out`] with the source maps given (one per source, in order).
pub fn render_from_maps(
    lf: &LightField,
    target_centre: [f64; 3],
    sources: Vec<usize>,
    maps: Vec<DisparityMap>,
) -> Result<LeftOut> {
    if sources.len() != maps.len() {
        return Err(ReconError::Config(format!(
            "render: {} sources, {} disparity maps",
            sources.len(),
            maps.len()
        )));
    }
    let pairs: Vec<(&LfView, &DisparityMap)> = sources
        .iter()
        .zip(&maps)
        .map(|(&k, m)| (&lf.views[k], m))
        .collect();
    let started = Instant::now();
    let rendered = render(
        &lf.geometry,
        &pairs,
        target_centre,
        &RenderOptions::default(),
    )?;
    Ok(LeftOut {
        render_ms: started.elapsed().as_secs_f64() * 1e3,
        rendered,
        sources,
        maps,
    })
}

/// Border left out of the held-out score of a rectified view, as a fraction of its width: the
/// rectified frame's edges hold pixels no source camera sees (unmapped, black) and warped
/// sources that leave the frame.
pub const RECT_EVAL_BORDER_FRAC: f64 = 0.04;

/// The score of a camera rendered from the others.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HeldOutReport {
    pub view: u32,
    pub sources: Vec<u32>,
    /// PSNR of the render against the camera's own rectified image (dB), over `eval_pixels`.
    pub psnr_db: f64,
    /// The same blend with every source's disparity replaced by its median (one fronto-parallel
    /// plane): what the estimated disparity adds over a plane sweep at one depth.
    pub flat_psnr_db: f64,
    pub eval_pixels: usize,
    pub holes_percent: f64,
    /// The render alone (wall ms): forward warp, backward warp, blend, hole filling.
    pub render_ms: f64,
    /// Where the render time went.
    pub timing: RenderTiming,
    /// Disparity estimation of the sources (0 when their maps were given) and the render.
    pub seconds: f64,
}

/// Scores a left-out render of view `t` against the view's own image: cropped by
/// [`RECT_EVAL_BORDER_FRAC`], black (unmapped) pixels of the target left out; beside it the
/// one-plane control.
pub fn score_held_out(
    lf: &LightField,
    t: usize,
    left: &LeftOut,
    seconds: f64,
) -> Result<HeldOutReport> {
    let id = lf.views[t].id;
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
    let psnr = crate::metrics::psnr(&out.rgb, target, Some(&mask))
        .ok_or_else(|| ReconError::Config(format!("camera {id}: no pixel left to score")))?;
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
    let flat_psnr = crate::metrics::psnr(&flat.rgb, target, Some(&mask)).unwrap_or(f64::NAN);
    let holes = out.holes.iter().filter(|&&h| h).count() as f64 / out.holes.len() as f64;
    Ok(HeldOutReport {
        view: id,
        sources: left.sources.iter().map(|&k| lf.views[k].id).collect(),
        psnr_db: psnr,
        flat_psnr_db: flat_psnr,
        eval_pixels,
        holes_percent: 100.0 * holes,
        render_ms: left.render_ms,
        timing: out.timing,
        seconds,
    })
}

/// Options of the light-field stage.
#[derive(Clone, Debug)]
pub struct StageOptions {
    pub method: Method,
    /// Colour-guided refinement and hole filling of every map.
    pub refine: bool,
    pub partners: Partners,
    /// Depth range NEAR, FAR (metres) the disparity search covers.
    pub depth_range_m: (f64, f64),
    /// A disparity range MIN, MAX (pixels per grid step) instead of the depth range.
    pub disparity_range: Option<(f64, f64)>,
    /// Fewer hypotheses than the default (faster, coarser before the sub-pixel fit).
    pub max_levels: Option<usize>,
    /// Novel views rendered along the array's middle row, first to last camera (0: none).
    pub path_views: usize,
    /// A camera to render from the others and score (its disparity estimated without it).
    pub held_out: Option<u32>,
}

impl Default for StageOptions {
    fn default() -> Self {
        StageOptions {
            method: Method::Sgm,
            refine: true,
            partners: Partners::Nearest,
            // The studio range the rig files are designed for.
            depth_range_m: (0.8, 6.0),
            disparity_range: None,
            max_levels: None,
            path_views: 5,
            held_out: None,
        }
    }
}

/// One camera's disparity map.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageView {
    pub id: u32,
    /// `disparity-<id>.pfm` in the stage's output folder.
    pub file: PathBuf,
    pub coverage_percent: f64,
    /// Median disparity (pixels per grid step) and the depth it means (metres).
    pub median_disparity: f64,
    pub median_depth_m: f64,
    pub seconds: f64,
}

/// One novel view along the middle row.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StagePathView {
    pub file: PathBuf,
    /// Position in the rectified array frame about the mean camera centre (metres).
    pub pose_m: [f64; 3],
    pub holes_percent: f64,
    pub render_ms: f64,
}

/// What [`run_rectified_stage`] did (also written to `OUT/lightfield.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StageReport {
    pub frame: String,
    pub width: u32,
    pub height: u32,
    pub f_px: f64,
    pub cx: f64,
    pub cy: f64,
    pub pitch_m: f64,
    /// Camera id and centre (pitch units, about the mean centre).
    pub views: Vec<(u32, [f64; 3])>,
    pub method: String,
    pub refined: bool,
    /// Searched disparity range, pixels per grid step.
    pub disparity_range: (f64, f64),
    pub disparity: Vec<StageView>,
    pub path: Vec<StagePathView>,
    pub held_out: Option<HeldOutReport>,
    pub seconds: f64,
    /// The command line that ran the stage (absent when not known, e.g. in-process calls).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
}

/// The matching options of a stage on `lf`.
pub fn stage_match_options(
    lf: &LightField,
    o: &StageOptions,
) -> (MatchOptions, Option<RefineOptions>) {
    let range = o
        .disparity_range
        .unwrap_or_else(|| disparity_range_for_depth(lf, o.depth_range_m));
    let mut opts = MatchOptions::new(o.method, range.0, range.1);
    opts.partners = o.partners;
    if let Some(n) = o.max_levels {
        opts.max_levels = n;
    }
    let ropts = o.refine.then(|| refine_options(lf, &opts));
    (opts, ropts)
}

/// The light-field stage on one frameset of a rectified recording `rdir`: every camera's
/// disparity (`OUT/disparity-<id>.pfm`, PFM, pixels per grid step), `path_views` novel views
/// along the middle row (`OUT/view-KKK.png`), with `held_out` that camera rendered from the
/// others (`OUT/held-out.png`, scored), and `OUT/lightfield.json` (the report). Errors on a
/// folder that is no rectified light field, a held-out id that is not a camera or that lies
/// outside the others' outline.
pub fn run_rectified_stage(
    rdir: &Path,
    frame: Option<&str>,
    o: &StageOptions,
    out: &Path,
) -> Result<StageReport> {
    let started = Instant::now();
    let (lf, frame) = read_rectified(rdir, frame)?;
    if o.disparity_range.is_none()
        && !(o.depth_range_m.0 > 0.0 && o.depth_range_m.1 > o.depth_range_m.0)
    {
        return Err(ReconError::Config(format!(
            "depth range {:?} m: need 0 < near < far",
            o.depth_range_m
        )));
    }
    let (opts, ropts) = stage_match_options(&lf, o);
    std::fs::create_dir_all(out).map_err(|e| ReconError::io(out, e))?;
    let g = lf.geometry;
    let pitch = g.pitch_m.unwrap_or(1.0);
    let fp = pitch / g.inv_f_px;
    let mut maps = Vec::new();
    let mut disparity = Vec::new();
    for k in 0..lf.views.len() {
        let t = Instant::now();
        let map = view_disparity(&lf, k, &[], &opts, ropts.as_ref())?;
        let file = out.join(format!("disparity-{}.pfm", lf.views[k].id));
        write_pfm(&file, map.width, map.height, &map.disparity)?;
        let mut v: Vec<f32> = map
            .disparity
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .collect();
        v.sort_by(f32::total_cmp);
        let median = v.get(v.len() / 2).map_or(f64::NAN, |&d| d as f64);
        disparity.push(StageView {
            id: lf.views[k].id,
            file,
            coverage_percent: 100.0 * map.coverage(),
            median_disparity: median,
            median_depth_m: if median > 0.0 {
                fp / median
            } else {
                f64::INFINITY
            },
            seconds: t.elapsed().as_secs_f64(),
        });
        maps.push(map);
    }
    // Novel views along the middle row: in the array plane, inside the cameras' outline.
    let (x0, x1) = lf
        .views
        .iter()
        .map(|v| v.centre[0])
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    let all: Vec<usize> = (0..lf.views.len()).collect();
    let mut path = Vec::new();
    for i in 0..o.path_views {
        let t = if o.path_views == 1 {
            0.5
        } else {
            i as f64 / (o.path_views - 1) as f64
        };
        let target = [x0 + t * (x1 - x0), 0.0, 0.0];
        let left = render_from_maps(&lf, target, all.clone(), maps.clone())?;
        let file = out.join(format!("view-{i:03}.png"));
        write_png_unit(&file, &left.rendered.rgb)?;
        let h = &left.rendered.holes;
        path.push(StagePathView {
            file,
            pose_m: target.map(|c| c * pitch),
            holes_percent: 100.0 * h.iter().filter(|&&b| b).count() as f64 / h.len() as f64,
            render_ms: left.render_ms,
        });
    }
    let held_out = match o.held_out {
        None => None,
        Some(id) => {
            let t = lf.index_of(id).ok_or_else(|| {
                ReconError::Config(format!(
                    "held-out camera {id}: not in the rectified frameset (cameras {:?})",
                    lf.views.iter().map(|v| v.id).collect::<Vec<_>>()
                ))
            })?;
            let t0 = Instant::now();
            let left = render_left_out(
                &lf,
                lf.views[t].centre,
                &[t],
                &opts,
                ropts.as_ref(),
                &format!("camera {id}"),
            )?;
            let report = score_held_out(&lf, t, &left, t0.elapsed().as_secs_f64())?;
            write_png_unit(&out.join("held-out.png"), &left.rendered.rgb)?;
            Some(report)
        }
    };
    let report = StageReport {
        frame,
        width: lf.width(),
        height: lf.height(),
        f_px: 1.0 / g.inv_f_px,
        cx: g.cx,
        cy: g.cy,
        pitch_m: pitch,
        views: lf.views.iter().map(|v| (v.id, v.centre)).collect(),
        method: format!("{:?}", o.method).to_lowercase(),
        refined: o.refine,
        disparity_range: (opts.d_min, opts.d_max),
        disparity,
        path,
        held_out,
        seconds: started.elapsed().as_secs_f64(),
        command: parallax_core::command::current(),
    };
    let json = out.join("lightfield.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| ReconError::Json {
        path: json.clone(),
        source: e,
    })?;
    std::fs::write(&json, text).map_err(|e| ReconError::io(&json, e))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightfield::synthetic::{self, SyntheticArray};
    use parallax_calib::rectify::RectifiedCamera;

    /// A `parallax rectify`-style folder of a small synthetic array: rectification.json (the
    /// common orientation = the rig frame) and one 8-bit `camera-<id>.png` per camera.
    fn write_rectified(o: &SyntheticArray, dir: &Path) -> LightField {
        let (lf, _) = synthetic::render(o).unwrap();
        let ident = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let cameras = lf
            .views
            .iter()
            .map(|v| RectifiedCamera {
                id: v.id,
                rect_from_cam: ident,
                centre_in_rig: v.centre.map(|c| c * o.pitch_m),
                row: v.id as usize / o.cols,
                col: v.id as usize % o.cols,
            })
            .collect();
        let rect = Rectification {
            rect_from_rig: ident,
            f_px: 1.0 / lf.geometry.inv_f_px,
            cx: lf.geometry.cx,
            cy: lf.geometry.cy,
            width: o.width,
            height: o.height,
            cameras,
        };
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(
            dir.join("rectification.json"),
            serde_json::to_string(&rect).unwrap(),
        )
        .unwrap();
        for v in &lf.views {
            write_png_unit(&dir.join(format!("camera-{}.png", v.id)), &v.rgb).unwrap();
        }
        lf
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("parallax-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Held-out bar at 96×72 from 5 sources: measured 34.3 dB; 3 dB margin for other seeds.
    const STAGE_HELD_OUT_PSNR_DB: f64 = 31.0;
    /// What the estimated disparity must add over one plane on this scene: measured 4.2 dB
    /// (30.2 dB through one plane); half of it.
    const STAGE_GAIN_OVER_PLANE_DB: f64 = 2.0;
    /// Median depth of every camera's map against the distance of the scene's centre: measured
    /// 2.41–2.44 m for 2.3 m (the median pixel lies on the floor behind the centre).
    const MEDIAN_DEPTH_REL_TOL: f64 = 0.15;

    /// The stage on a small rectified recording: every camera gets a map that covers the
    /// frame at the scene's depth, novel views along the middle row are rendered, the held-out
    /// camera is rendered from the others and beats the one-plane control, and the report on
    /// disk is the one returned.
    #[test]
    fn stage_runs_on_a_rectified_recording() {
        let o = SyntheticArray {
            rows: 2,
            cols: 3,
            width: 96,
            height: 72,
            jitter_m: 0.001,
            ..Default::default()
        };
        let (rdir, out) = (tmp("lf-stage-rect"), tmp("lf-stage-out"));
        let lf = write_rectified(&o, &rdir);
        let opts = StageOptions {
            max_levels: Some(64),
            path_views: 3,
            held_out: Some(1),
            ..Default::default()
        };
        let r = run_rectified_stage(&rdir, None, &opts, &out).unwrap();
        assert_eq!(r.frame, "");
        assert_eq!(r.disparity.len(), lf.views.len());
        // The pitch is the median adjacent spacing: each centre is off by up to jitter_m per
        // axis, a spacing by up to 2·√2 of it.
        let (pitch, tol) = (o.pitch_m, 2.0 * std::f64::consts::SQRT_2 * o.jitter_m);
        assert!(
            (r.pitch_m - pitch).abs() <= tol,
            "pitch {} m vs {pitch} m, tol {tol} m",
            r.pitch_m
        );
        for v in &r.disparity {
            assert!(v.file.is_file(), "{}", v.file.display());
            assert!(
                v.coverage_percent > 90.0,
                "camera {}: coverage {:.1} %",
                v.id,
                v.coverage_percent
            );
            // The scene's centre is distance_m from the array; its median depth is near it.
            assert!(
                (v.median_depth_m - o.distance_m).abs() < MEDIAN_DEPTH_REL_TOL * o.distance_m,
                "camera {}: median depth {:.2} m, scene at {:.2} m",
                v.id,
                v.median_depth_m,
                o.distance_m
            );
        }
        assert_eq!(r.path.len(), 3);
        for p in &r.path {
            assert!(p.file.is_file() && p.holes_percent < 5.0, "{p:?}");
        }
        let h = r.held_out.as_ref().unwrap();
        assert!(
            h.psnr_db >= STAGE_HELD_OUT_PSNR_DB && h.psnr_db >= h.flat_psnr_db + STAGE_GAIN_OVER_PLANE_DB,
            "held-out camera 1: {:.2} dB, one-plane control {:.2} dB, bars {STAGE_HELD_OUT_PSNR_DB} dB and +{STAGE_GAIN_OVER_PLANE_DB} dB",
            h.psnr_db,
            h.flat_psnr_db
        );
        assert_eq!(h.sources.len(), 5);
        let back: StageReport =
            serde_json::from_str(&std::fs::read_to_string(out.join("lightfield.json")).unwrap())
                .unwrap();
        assert_eq!(back.disparity.len(), r.disparity.len());
        assert_eq!(back.held_out.map(|h| h.view), Some(1));
        // A camera that is not there, and a folder that is no rectification, are refused.
        let bad = StageOptions {
            held_out: Some(99),
            path_views: 0,
            ..opts.clone()
        };
        assert!(run_rectified_stage(&rdir, None, &bad, &out).is_err());
        assert!(run_rectified_stage(&out, None, &opts, &tmp("lf-stage-none")).is_err());
        let _ = std::fs::remove_dir_all(&rdir);
        let _ = std::fs::remove_dir_all(&out);
    }
}
