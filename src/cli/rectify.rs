//! `parallax rectify --calibration OUT --images DIR --out RDIR [--target T.toml]`: reads
//! `OUT/camera-<id>.cameramodel` (mrcal format, `parallax_calib::cameramodel`), rectifies the
//! whole array with one common rectification and warps every frameset: `DIR/camera-<id>.png`
//! (one frameset) or a session `DIR/cams/<id>/<frame>.png` → `RDIR/<frame>/camera-<id>.png`.
//!
//! `RDIR/rectification.json` holds the rectification and the residual disparity across the
//! baseline per adjacent pair (rows for side-by-side pairs, columns for stacked pairs):
//!
//! - with `--truth truth.json` (a simulated session's exact cameras): on held-out points seen
//!   through the TRUE cameras, by depth bin (`heldout_by_depth`), each bin with (a) the common
//!   array rectification, (b) the pairwise rectification of the two cameras and (c) the floor
//!   the calibrated centres predict for the common one (a centre off its row or off the array
//!   plane by d leaves ≈ f·d/z at depth z, whatever the models); `pairs[].vertical_disparity_px`
//!   is the common figure over the studio range (0.8–6 m), beside the pairwise one and the floor;
//! - with `--target`: on the target's corners detected in these images (frames the calibration
//!   did not see), matched by corner id, each triangulated with the calibrated models for its
//!   depth and floor (`observed_by_depth`); `pairs` holds these when there is no `--truth`.
//!
//! Every bin says which rectification meets the goal (median ≤ 0.05 px, p99 ≤ 0.2 px).

use anyhow::{bail, Context, Result};
use clap::Args;
use parallax_calib::calibration::folder::CalibrationFolder;
use parallax_calib::calibration::truth::Truth;
use parallax_calib::detect::detector_with;
use parallax_calib::detect::imageio::{self, ImageSource};
use parallax_calib::rectify::depth::{
    heldout_depth_report, observed_depth_report, DepthBinFigures, PairDepthReport, Stats,
    DEPTH_BINS_M, GOAL_MEDIAN_PX, GOAL_P99_PX,
};
use parallax_calib::rectify::{
    apply_remap_u8, box_downsample_u8, rectify_array, Rectification, HALF_NORMAL_MEDIAN,
    HALF_NORMAL_P99,
};
use parallax_calib::session;
use parallax_calib::{CalibratedCamera, Target};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct RectifyArgs {
    /// Calibration folder with `camera-<id>.cameramodel` files.
    #[arg(long)]
    pub calibration: PathBuf,
    /// `camera-<id>.png` images (one frameset) or a session folder (`cams/<id>/<frame>.png`).
    #[arg(long)]
    pub images: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Target seen in the images: measure the residual disparity on its detected corners.
    #[arg(long)]
    pub target: Option<PathBuf>,
    /// Chessboard corner refinement for `--target`: gradient (default) or symmetry.
    #[arg(long, value_enum, default_value_t = super::calibrate::Refinement::Gradient)]
    pub corner_refinement: super::calibrate::Refinement,
    /// A simulated session's truth.json: measure on held-out points seen through the true
    /// cameras.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Write the rectified images at 1/N resolution (N×N block averages; the file's
    /// `rectification` describes them). The disparity figures stay in full-resolution pixels.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub downsample: u32,
}

/// Held-out points per pair and depth bin.
const HELDOUT_POINTS_PER_BIN: usize = 2000;
/// Their seed: fixed, so reruns compare.
const HELDOUT_SEED: u64 = 4242;
/// The studio range that `pairs[].vertical_disparity_px` pools (metres).
const STUDIO_RANGE_M: [f64; 2] = [0.8, 6.0];

/// Reads every `camera-<id>.cameramodel` of a calibration folder, sorted by id.
pub fn read_calibration(dir: &Path) -> Result<Vec<CalibratedCamera>> {
    Ok(CalibrationFolder::read(dir)?.cameras)
}

/// Residual disparity of one adjacent pair.
#[derive(Clone, Debug, Serialize)]
pub struct PairResidual {
    pub a: u32,
    pub b: u32,
    /// `row` (side by side: vertical disparity) or `column` (stacked: horizontal).
    pub kind: &'static str,
    /// The common array rectification.
    pub vertical_disparity_px: Percentiles,
    /// The pairwise rectification of the two cameras (held-out or triangulated samples only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pairwise_vertical_disparity_px: Option<Percentiles>,
    /// What the calibrated centres predict the common rectification must leave.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub common_floor_px: Option<Percentiles>,
    /// Detected corners: the disparity their own noise leaves (each camera's corner residual
    /// RMS from `calibration.json`, mapped through lens and rectification; Gaussian), so a
    /// figure near it is detection noise, not calibration error.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_floor_px: Option<Percentiles>,
    pub points: usize,
    /// Where from: `heldout_0.8-6m` or `detected_corners`.
    pub source: &'static str,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct Percentiles {
    pub median: f64,
    pub p99: f64,
}

impl Percentiles {
    /// Median and 99th percentile (nearest rank) of `d`; NaN when empty.
    pub fn of(mut d: Vec<f64>) -> Percentiles {
        if d.is_empty() {
            return Percentiles {
                median: f64::NAN,
                p99: f64::NAN,
            };
        }
        d.sort_by(f64::total_cmp);
        let pct = |p: f64| d[((p * (d.len() - 1) as f64).round() as usize).min(d.len() - 1)];
        Percentiles {
            median: pct(0.5),
            p99: pct(0.99),
        }
    }
}

/// A frameset's corners of two cameras whose pairwise-rectified rows disagree by more than
/// this (median over the frameset) are numbered differently by the two detections: corner
/// noise leaves ≤ 0.1 px there and the array's geometric floor does not apply to a pairwise
/// rectification, while a board numbered one square off moves by a square (≥ 8 px for any
/// board the detector finds).
const NUMBERING_MISMATCH_PX: f64 = 1.0;

/// A matched corner: (frameset, corner id), real pixel in camera a, in camera b.
pub type Match = ((i64, usize), [f64; 2], [f64; 2]);

/// Matched corners of cameras `i` and `j` (same frameset, same corner id), without the
/// framesets whose two detections number the board differently (see
/// [`NUMBERING_MISMATCH_PX`]). Returns the matches and the framesets left out.
pub fn consistent_matches(
    cams: &[CalibratedCamera],
    i: usize,
    j: usize,
    points: &[BTreeMap<(i64, usize), [f64; 2]>],
) -> (Vec<Match>, Vec<i64>) {
    let all: Vec<Match> = points[i]
        .iter()
        .filter_map(|(key, &qa)| points[j].get(key).map(|&qb| (*key, qa, qb)))
        .collect();
    let Some(pair) = parallax_calib::rectify::rectify_pair(&cams[i], &cams[j]) else {
        return (all, Vec::new());
    };
    let mut by_frame: BTreeMap<i64, Vec<f64>> = BTreeMap::new();
    for (key, qa, qb) in &all {
        if let (Some(a), Some(b)) = (
            pair.rectify_point(0, &cams[i].lens, *qa),
            pair.rectify_point(1, &cams[j].lens, *qb),
        ) {
            by_frame.entry(key.0).or_default().push((a[1] - b[1]).abs());
        }
    }
    let bad: Vec<i64> = by_frame
        .into_iter()
        .filter(|(_, d)| Percentiles::of(d.clone()).median > NUMBERING_MISMATCH_PX)
        .map(|(f, _)| f)
        .collect();
    let kept = all.into_iter().filter(|m| !bad.contains(&m.0 .0)).collect();
    (kept, bad)
}

/// Cross-baseline disparity of matched points per adjacent pair. `points[k]` = camera k's
/// observations: (frameset, point id) → real pixel; framesets whose two detections number the
/// board differently are left out ([`consistent_matches`]) and counted in the warning log.
pub fn pair_residuals(
    rect: &Rectification,
    cams: &[CalibratedCamera],
    points: &[BTreeMap<(i64, usize), [f64; 2]>],
    noise_px: &BTreeMap<u32, f64>,
) -> Vec<PairResidual> {
    let mut out = Vec::new();
    let n = rect.cameras.len();
    for i in 0..n {
        for j in 0..n {
            let (a, b) = (&rect.cameras[i], &rect.cameras[j]);
            let kind = if a.row == b.row && b.col == a.col + 1 {
                "row"
            } else if a.col == b.col && b.row == a.row + 1 {
                "column"
            } else {
                continue;
            };
            let (matches, bad) = consistent_matches(cams, i, j, points);
            let axis = usize::from(kind == "row");
            let noise_floor_px = match (noise_px.get(&a.id), noise_px.get(&b.id)) {
                (Some(&sa), Some(&sb)) => {
                    let var: Vec<f64> = matches
                        .iter()
                        .filter_map(|&(_, qa, qb)| {
                            let da = rect.rectified_noise_px(i, &cams[i].lens, qa, sa, axis)?;
                            let db = rect.rectified_noise_px(j, &cams[j].lens, qb, sb, axis)?;
                            Some(da * da + db * db)
                        })
                        .collect();
                    (!var.is_empty()).then(|| {
                        let sd = (var.iter().sum::<f64>() / var.len() as f64).sqrt();
                        Percentiles {
                            median: HALF_NORMAL_MEDIAN * sd,
                            p99: HALF_NORMAL_P99 * sd,
                        }
                    })
                }
                _ => None,
            };
            if !bad.is_empty() {
                tracing::warn!(
                    "pair {}-{}: framesets {bad:?} left out, the two detections number the board differently",
                    a.id,
                    b.id
                );
            }
            let d: Vec<f64> = matches
                .iter()
                .filter_map(|&(_, qa, qb)| {
                    let ra = rect.rectify_point(i, &cams[i].lens, qa)?;
                    let rb = rect.rectify_point(j, &cams[j].lens, qb)?;
                    Some(if kind == "row" {
                        (ra[1] - rb[1]).abs()
                    } else {
                        (ra[0] - rb[0]).abs()
                    })
                })
                .collect();
            let points = d.len();
            out.push(PairResidual {
                a: a.id,
                b: b.id,
                kind,
                vertical_disparity_px: Percentiles::of(d),
                pairwise_vertical_disparity_px: None,
                common_floor_px: None,
                noise_floor_px,
                points,
                source: "detected_corners",
            });
        }
    }
    out
}

#[derive(Serialize)]
struct RectificationFile<'a> {
    #[serde(flatten)]
    rectification: &'a Rectification,
    /// The images are 1/`downsample` of the rectification the figures below were measured at
    /// (full-resolution rectified pixels).
    downsample: u32,
    framesets: usize,
    /// Per adjacent pair: held-out points over the studio range with `--truth`, else the
    /// detected corners with `--target`.
    pairs: Vec<PairResidual>,
    /// With `--truth`: (a) common, (b) pairwise, (c) common floor per pair and depth bin.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    heldout_by_depth: Vec<PairDepthReport>,
    /// With `--target`: the same on the detected corners, triangulated for depth and floor.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    observed_by_depth: Vec<PairDepthReport>,
    goal_px: Percentiles,
    /// With `--target`: per adjacent pair, framesets left out because the two cameras'
    /// detections number the board differently (`[a, b, [framesets]]`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    corner_numbering_mismatches: Vec<(u32, u32, Vec<i64>)>,
    /// The command line that wrote this file (absent when not known).
    #[serde(skip_serializing_if = "Option::is_none")]
    command: Option<String>,
}

/// Reads a simulator truth.json: the true camera of every calibrated one, in the same order.
fn read_truth(path: &Path, cams: &[CalibratedCamera]) -> Result<Vec<CalibratedCamera>> {
    let truth = Truth::load(path).with_context(|| format!("loading {}", path.display()))?;
    cams.iter()
        .map(|c| {
            let t = truth
                .cameras
                .iter()
                .find(|t| t.id == i64::from(c.id))
                .with_context(|| format!("{}: no camera {}", path.display(), c.id))?;
            Ok(CalibratedCamera {
                id: c.id,
                lens: t.lens.clone(),
                cam_from_rig: t.rt_cam_from_rig,
                width: c.width,
                height: c.height,
            })
        })
        .collect()
}

/// Pools the bins of `r` inside `range` into one pair line.
fn pooled(r: &PairDepthReport, range: [f64; 2], source: &'static str) -> PairResidual {
    let bins: Vec<_> = r
        .bins
        .iter()
        .filter(|b| b.depth_m[0] >= range[0] && b.depth_m[1] <= range[1] && b.points > 0)
        .collect();
    // Pooling percentiles exactly needs the samples; the bins hold equal point counts, so the
    // worst bin is the conservative pooled figure.
    let worst = |f: &dyn Fn(&DepthBinFigures) -> Stats| {
        bins.iter().fold(
            Percentiles {
                median: 0.0,
                p99: 0.0,
            },
            |w, b| Percentiles {
                median: w.median.max(f(b).median),
                p99: w.p99.max(f(b).p99),
            },
        )
    };
    PairResidual {
        a: r.a,
        b: r.b,
        kind: if r.kind == "row" { "row" } else { "column" },
        vertical_disparity_px: worst(&|b| b.common),
        pairwise_vertical_disparity_px: Some(worst(&|b| b.pairwise)),
        common_floor_px: Some(worst(&|b| b.common_floor)),
        noise_floor_px: None,
        points: bins.iter().map(|b| b.points).sum(),
        source,
    }
}

/// Prints one line per pair and bin, and which rectification meets the goal.
fn print_depth_report(title: &str, report: &[PairDepthReport]) {
    println!("  {title} (|disparity across the baseline| median / p99 px; goal {GOAL_MEDIAN_PX} / {GOAL_P99_PX}):");
    for r in report {
        println!(
            "    {} pair {}-{} (centre offset {:.2}, {:.2}, {:.2} mm):",
            r.kind, r.a, r.b, r.centre_offset_mm[0], r.centre_offset_mm[1], r.centre_offset_mm[2]
        );
        for b in r.bins.iter().filter(|b| b.points > 0) {
            println!(
                "      {:>6.1}-{:<6.1} m  common {:.4} / {:.4}  pairwise {:.4} / {:.4}  floor {:.4} / {:.4}  beyond floor {:.4} / {:.4}  ({} pts) meets: {}",
                b.depth_m[0],
                b.depth_m[1],
                b.common.median,
                b.common.p99,
                b.pairwise.median,
                b.pairwise.p99,
                b.common_floor.median,
                b.common_floor.p99,
                b.common_beyond_floor.median,
                b.common_beyond_floor.p99,
                b.points,
                if b.meets_goal.is_empty() {
                    "none".to_string()
                } else {
                    b.meets_goal.join(", ")
                }
            );
        }
    }
}

/// Framesets of the images folder: frameset id → camera id → image. A recording or a
/// `cams/<id>/<frame>.*` folder is read as `parallax calibrate --session` reads it
/// (`parallax_calib::session::Session`); else the folder's `camera-<id>.<ext>` files are one
/// frameset.
fn framesets(dir: &Path) -> Result<BTreeMap<i64, BTreeMap<u32, ImageSource>>> {
    let mut out: BTreeMap<i64, BTreeMap<u32, ImageSource>> = BTreeMap::new();
    if dir.join("cams").is_dir() || dir.join("manifest.json").is_file() {
        let s = session::Session::open(dir, None)?;
        if let Some(r) = &s.recording {
            if r.corrupt_frames_skipped + r.incomplete_framesets_skipped > 0 {
                tracing::warn!(
                    "{}: skipped {} incomplete framesets and {} corrupt frames",
                    dir.display(),
                    r.incomplete_framesets_skipped,
                    r.corrupt_frames_skipped
                );
            }
        }
        for c in s.cameras {
            let id = u32::try_from(c.id).with_context(|| format!("camera id {}", c.id))?;
            for (f, p) in c.images {
                out.entry(f).or_default().insert(id, p);
            }
        }
        return Ok(out);
    }
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        let (Some(stem), Some(ext)) = (
            path.file_stem().and_then(|n| n.to_str()),
            path.extension().and_then(|n| n.to_str()),
        ) else {
            continue;
        };
        if !IMAGE_EXTENSIONS.contains(&ext.to_ascii_lowercase().as_str()) {
            continue;
        }
        if let Some(id) = stem
            .strip_prefix("camera-")
            .and_then(|r| r.parse::<u32>().ok())
        {
            if out
                .entry(0)
                .or_default()
                .insert(id, path.clone().into())
                .is_some()
            {
                bail!("{}: two images of camera {id}", dir.display());
            }
        }
    }
    Ok(out)
}

/// Extensions of the single-frameset layout (`camera-<id>.<ext>`).
const IMAGE_EXTENSIONS: [&str; 5] = ["png", "jpg", "jpeg", "tif", "tiff"];

pub fn run(args: RectifyArgs) -> Result<()> {
    let folder = CalibrationFolder::read(&args.calibration)?;
    let cams = folder.cameras;
    if cams.len() < 2 {
        bail!(
            "{}: need at least 2 camera-<id>.cameramodel files",
            args.calibration.display()
        );
    }
    let rect = rectify_array(&cams).context("rectification failed")?;
    let target = args
        .target
        .as_ref()
        .map(|p| Target::load(p).with_context(|| format!("loading {}", p.display())))
        .transpose()?;
    let refinement: parallax_calib::detect::CornerRefinement = args.corner_refinement.into();
    let detector = target.as_ref().map(|t| detector_with(t, refinement));
    let sets = framesets(&args.images)?;
    if sets.is_empty() {
        bail!("{}: no images", args.images.display());
    }
    std::fs::create_dir_all(&args.out)?;
    let single = sets.len() == 1 && !args.images.join("cams").is_dir();
    let mut points: Vec<BTreeMap<(i64, usize), [f64; 2]>> = vec![BTreeMap::new(); cams.len()];
    let maps: Vec<Vec<[f32; 2]>> = cams
        .iter()
        .enumerate()
        .map(|(k, c)| rect.remap(k, c))
        .collect();
    for (&frame, images) in &sets {
        let odir = if single {
            args.out.clone()
        } else {
            args.out.join(format!("{frame:06}"))
        };
        std::fs::create_dir_all(&odir)?;
        for (k, cam) in cams.iter().enumerate() {
            let Some(src) = images.get(&cam.id) else {
                tracing::warn!("frameset {frame}: no image of camera {}, skipped", cam.id);
                continue;
            };
            let img = imageio::load(src)?;
            let (w, h, ch) = (img.width, img.height, img.channels);
            if (w, h) != (cam.width, cam.height) {
                bail!(
                    "{}: {w}x{h}, calibration says {}x{}",
                    src.path().display(),
                    cam.width,
                    cam.height
                );
            }
            let out = apply_remap_u8(&img.to_u8(), w, h, ch, &maps[k]);
            let dst = odir.join(format!("camera-{}.png", cam.id));
            let (out, ow, oh) =
                box_downsample_u8(&out, rect.width, rect.height, ch, args.downsample);
            imageio::save_png_u8(&dst, ow, oh, ch, &out)?;
            if let (Some(t), Some(d)) = (&target, &detector) {
                let found = d
                    .detect(&img.to_gray(), t)
                    .with_context(|| format!("detecting in {}", src.path().display()))?;
                if let Some(o) = found.filter(|o| o.anchored) {
                    for p in o.points {
                        points[k].insert((frame, p.id), p.q);
                    }
                }
            }
        }
    }
    let mut pairs = if target.is_some() {
        pair_residuals(&rect, &cams, &points, &folder.residual_rms_px)
    } else {
        Vec::new()
    };
    let observed_by_depth = if target.is_some() {
        observed_depth_report(
            &rect,
            &cams,
            |i, j| {
                consistent_matches(&cams, i, j, &points)
                    .0
                    .into_iter()
                    .map(|(_, qa, qb)| (qa, qb))
                    .collect()
            },
            &DEPTH_BINS_M,
        )
    } else {
        Vec::new()
    };
    let corner_numbering_mismatches: Vec<(u32, u32, Vec<i64>)> = if target.is_some() {
        parallax_calib::rectify::depth::adjacent_pairs(&rect)
            .into_iter()
            .filter_map(|(i, j, _, _)| {
                let bad = consistent_matches(&cams, i, j, &points).1;
                (!bad.is_empty()).then(|| (cams[i].id, cams[j].id, bad))
            })
            .collect()
    } else {
        Vec::new()
    };
    let heldout_by_depth = match &args.truth {
        Some(path) => {
            let truth = read_truth(path, &cams)?;
            heldout_depth_report(
                &rect,
                &truth,
                &cams,
                &DEPTH_BINS_M,
                HELDOUT_POINTS_PER_BIN,
                HELDOUT_SEED,
            )
        }
        None => Vec::new(),
    };
    let written = rect.downsampled(args.downsample);
    if !heldout_by_depth.is_empty() {
        pairs = heldout_by_depth
            .iter()
            .map(|r| pooled(r, STUDIO_RANGE_M, "heldout_0.8-6m"))
            .collect();
    }
    std::fs::write(
        args.out.join("rectification.json"),
        serde_json::to_string_pretty(&RectificationFile {
            command: parallax_core::command::current(),
            rectification: &written,
            downsample: args.downsample,
            framesets: sets.len(),
            pairs: pairs.clone(),
            heldout_by_depth: heldout_by_depth.clone(),
            observed_by_depth: observed_by_depth.clone(),
            goal_px: Percentiles {
                median: GOAL_MEDIAN_PX,
                p99: GOAL_P99_PX,
            },
            corner_numbering_mismatches: corner_numbering_mismatches.clone(),
        })?,
    )?;
    println!(
        "rectified {} cameras x {} framesets to {}x{} f={:.2} px → {}",
        cams.len(),
        sets.len(),
        written.width,
        written.height,
        written.f_px,
        args.out.display()
    );
    for p in &pairs {
        let floor = p.noise_floor_px.map_or(String::new(), |f| {
            format!(
                "; corner-noise floor median {:.4} px p99 {:.4} px",
                f.median, f.p99
            )
        });
        println!(
            "  {} pair {}-{} ({}): disparity across the baseline median {:.4} px p99 {:.4} px ({} points){floor}",
            p.kind, p.a, p.b, p.source, p.vertical_disparity_px.median, p.vertical_disparity_px.p99, p.points
        );
    }
    if !heldout_by_depth.is_empty() {
        print_depth_report(
            "held-out points through the true cameras",
            &heldout_by_depth,
        );
    }
    if !observed_by_depth.is_empty() {
        print_depth_report("detected corners, triangulated", &observed_by_depth);
    }
    for (a, b, f) in &corner_numbering_mismatches {
        println!("  pair {a}-{b}: framesets {f:?} left out (the two detections number the board differently)");
    }
    Ok(())
}
