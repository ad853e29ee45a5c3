//! Rectification of a recording (or of an image folder) as one call: the calibration folder's
//! cameras rectified with one common rectification, every frameset warped
//! (`DIR/camera-<id>.png` (one frameset) or a recording / `DIR/cams/<id>/<frame>.png` →
//! `OUT/<frame>/camera-<id>.png`), and the residual disparity across the baseline measured per
//! adjacent pair (rows for side-by-side pairs, columns for stacked pairs) into
//! `OUT/rectification.json` ([`RectificationReport`]):
//!
//! - with a truth file (a simulated session's exact cameras): on held-out points seen through
//!   the TRUE cameras, by depth bin (`heldout_by_depth`), each bin with (a) the common array
//!   rectification, (b) the pairwise rectification of the two cameras and (c) the floor the
//!   calibrated centres predict for the common one (a centre off its row or off the array plane
//!   by d leaves ≈ f·d/z at depth z, whatever the models); `pairs[].vertical_disparity_px` is the
//!   common figure over the studio range (0.8–6 m), beside the pairwise one and the floor;
//! - with a target: on the target's corners detected in these images (frames the calibration
//!   did not see), matched by corner id, each triangulated with the calibrated models for its
//!   depth and floor (`observed_by_depth`); `pairs` holds these when there is no truth.
//!
//! Every bin says which rectification meets the goal (median ≤ 0.05 px, p99 ≤ 0.2 px).
//! `parallax rectify` and `parallax demo` call [`rectify_recording`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;
use thiserror::Error;

use super::depth::{
    heldout_depth_report, observed_depth_report, DepthBinFigures, PairDepthReport, Stats,
    DEPTH_BINS_M, GOAL_MEDIAN_PX, GOAL_P99_PX,
};
use super::{
    apply_remap_u8, box_downsample_u8, rectify_array, Rectification, HALF_NORMAL_MEDIAN,
    HALF_NORMAL_P99,
};
use crate::calibration::folder::CalibrationFolder;
use crate::calibration::truth::Truth;
use crate::calibration::CalibError;
use crate::dataset::DatasetError;
use crate::detect::imageio::{self, ImageIoError, ImageSource};
use crate::detect::{detector_with, CornerRefinement, DetectError};
use crate::session::{self, SessionError};
use crate::{CalibratedCamera, Target, TargetError};

/// The file [`rectify_recording`] writes under its output folder.
pub const RECTIFICATION_FILE: &str = "rectification.json";

/// Options of [`rectify_recording`].
#[derive(Clone, Debug, Serialize)]
pub struct RectifyOptions {
    /// Calibration folder with `camera-<id>.cameramodel` files.
    pub calibration: PathBuf,
    /// `camera-<id>.png` images (one frameset), a recording, or a `cams/<id>/<frame>.png`
    /// folder.
    pub images: PathBuf,
    /// Output folder.
    pub out: PathBuf,
    /// Target seen in the images: measure the residual disparity on its detected corners.
    pub target: Option<PathBuf>,
    /// Chessboard corner refinement with `target`.
    pub corner_refinement: CornerRefinement,
    /// A simulated session's truth.json: measure on held-out points seen through the true
    /// cameras.
    pub truth: Option<PathBuf>,
    /// Write the rectified images at 1/N resolution (N×N block averages); the figures stay in
    /// full-resolution pixels.
    pub downsample: u32,
}

impl RectifyOptions {
    /// Every image of `images` rectified with `calibration` into `out`, nothing measured.
    pub fn new(
        calibration: impl Into<PathBuf>,
        images: impl Into<PathBuf>,
        out: impl Into<PathBuf>,
    ) -> Self {
        RectifyOptions {
            calibration: calibration.into(),
            images: images.into(),
            out: out.into(),
            target: None,
            corner_refinement: CornerRefinement::Gradient,
            truth: None,
            downsample: 1,
        }
    }
}

/// What [`rectify_recording`] did.
#[derive(Clone, Debug, Serialize)]
pub struct RectifyRun {
    /// `rectification.json`.
    pub report: RectificationReport,
    /// Cameras rectified.
    pub cameras: usize,
    /// Framesets or images skipped, framesets left out of a pair's figures.
    pub warnings: Vec<String>,
}

/// Why a rectification failed.
#[derive(Debug, Error)]
pub enum RectifyError {
    #[error(transparent)]
    Calibration(#[from] CalibError),
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Image(#[from] ImageIoError),
    #[error("{path}: {source}")]
    Target {
        path: String,
        #[source]
        source: TargetError,
    },
    #[error("{path}: {source}")]
    Truth {
        path: String,
        #[source]
        source: DatasetError,
    },
    #[error("detecting in {path}: {source}")]
    Detect {
        path: String,
        #[source]
        source: DetectError,
    },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Inputs that cannot be rectified together (fewer than two cameras, a frame of another
    /// size than calibrated, no images, ...).
    #[error("{0}")]
    Input(String),
}

/// Held-out points per pair and depth bin.
const HELDOUT_POINTS_PER_BIN: usize = 2000;
/// Their seed: fixed, so reruns compare.
const HELDOUT_SEED: u64 = 4242;
/// The studio range that `pairs[].vertical_disparity_px` pools (metres).
const STUDIO_RANGE_M: [f64; 2] = [0.8, 6.0];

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
    let Some(pair) = super::rectify_pair(&cams[i], &cams[j]) else {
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
    warnings: &mut Vec<String>,
) -> Vec<PairResidual> {
    let mut out = Vec::new();
    for (i, j, kind, _) in crate::rectify::depth::adjacent_pairs(rect) {
        let (a, b) = (&rect.cameras[i], &rect.cameras[j]);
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
            warnings.push(format!(
                    "pair {}-{}: framesets {bad:?} left out, the two detections number the board differently",
                    a.id,
                    b.id
                ));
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
    out
}

/// `rectification.json`: what [`rectify_recording`] wrote and measured.
#[derive(Clone, Debug, Serialize)]
pub struct RectificationReport {
    /// The rectification of the written images.
    #[serde(flatten)]
    pub rectification: Rectification,
    /// The images are 1/`downsample` of the rectification the figures below were measured at
    /// (full-resolution rectified pixels).
    pub downsample: u32,
    pub framesets: usize,
    /// Per adjacent pair: held-out points over the studio range with `--truth`, else the
    /// detected corners with `--target`.
    pub pairs: Vec<PairResidual>,
    /// With `--truth`: (a) common, (b) pairwise, (c) common floor per pair and depth bin.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub heldout_by_depth: Vec<PairDepthReport>,
    /// With `--target`: the same on the detected corners, triangulated for depth and floor.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub observed_by_depth: Vec<PairDepthReport>,
    pub goal_px: Percentiles,
    /// With `--target`: per adjacent pair, framesets left out because the two cameras'
    /// detections number the board differently (`[a, b, [framesets]]`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub corner_numbering_mismatches: Vec<(u32, u32, Vec<i64>)>,
    /// The command line that wrote this file (absent when not known).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
}

/// Reads a simulator truth.json: the true camera of every calibrated one, in the same order.
fn read_truth(
    path: &Path,
    cams: &[CalibratedCamera],
) -> Result<Vec<CalibratedCamera>, RectifyError> {
    let truth = Truth::load(path).map_err(|source| RectifyError::Truth {
        path: path.display().to_string(),
        source,
    })?;
    cams.iter()
        .map(|c| {
            let t = truth
                .cameras
                .iter()
                .find(|t| t.id == i64::from(c.id))
                .ok_or_else(|| {
                    RectifyError::Input(format!("{}: no camera {}", path.display(), c.id))
                })?;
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

/// Framesets of the images folder: frameset id → camera id → image. A recording or a
/// `cams/<id>/<frame>.*` folder is read as `parallax calibrate --session` reads it
/// (`parallax_calib::session::Session`); else the folder's `camera-<id>.<ext>` files are one
/// frameset.
fn framesets(
    dir: &Path,
    warnings: &mut Vec<String>,
) -> Result<BTreeMap<i64, BTreeMap<u32, ImageSource>>, RectifyError> {
    let mut out: BTreeMap<i64, BTreeMap<u32, ImageSource>> = BTreeMap::new();
    if dir.join("cams").is_dir() || dir.join("manifest.json").is_file() {
        let s = session::Session::open(dir, None)?;
        if let Some(r) = &s.recording {
            if r.corrupt_frames_skipped + r.incomplete_framesets_skipped > 0 {
                warnings.push(format!(
                    "{}: skipped {} incomplete framesets and {} corrupt frames",
                    dir.display(),
                    r.incomplete_framesets_skipped,
                    r.corrupt_frames_skipped
                ));
            }
        }
        for c in s.cameras {
            let id = u32::try_from(c.id)
                .map_err(|_| RectifyError::Input(format!("camera id {}", c.id)))?;
            for (f, p) in c.images {
                out.entry(f).or_default().insert(id, p);
            }
        }
        return Ok(out);
    }
    let io = |source| RectifyError::Io {
        path: dir.display().to_string(),
        source,
    };
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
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
                return Err(RectifyError::Input(format!(
                    "{}: two images of camera {id}",
                    dir.display()
                )));
            }
        }
    }
    Ok(out)
}

/// Extensions of the single-frameset layout (`camera-<id>.<ext>`).
const IMAGE_EXTENSIONS: [&str; 5] = ["png", "jpg", "jpeg", "tif", "tiff"];

/// Rectifies `opts.images` with `opts.calibration` into `opts.out` and measures it (see the
/// module doc).
pub fn rectify_recording(opts: &RectifyOptions) -> Result<RectifyRun, RectifyError> {
    let mut warnings = Vec::new();
    let folder = CalibrationFolder::read(&opts.calibration)?;
    let cams = folder.cameras;
    if cams.len() < 2 {
        return Err(RectifyError::Input(format!(
            "{}: need at least 2 camera-<id>.cameramodel files",
            opts.calibration.display()
        )));
    }
    let rect = rectify_array(&cams).ok_or_else(|| {
        RectifyError::Input(format!(
            "{}: rectification failed (the cameras do not form a planar array)",
            opts.calibration.display()
        ))
    })?;
    let target = opts
        .target
        .as_ref()
        .map(|p| {
            Target::load(p).map_err(|source| RectifyError::Target {
                path: p.display().to_string(),
                source,
            })
        })
        .transpose()?;
    let detector = target
        .as_ref()
        .map(|t| detector_with(t, opts.corner_refinement));
    let sets = framesets(&opts.images, &mut warnings)?;
    if sets.is_empty() {
        return Err(RectifyError::Input(format!(
            "{}: no images",
            opts.images.display()
        )));
    }
    let io = |p: &Path| {
        let path = p.display().to_string();
        move |source| RectifyError::Io { path, source }
    };
    std::fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
    let single = sets.len() == 1 && !opts.images.join("cams").is_dir();
    let mut points: Vec<BTreeMap<(i64, usize), [f64; 2]>> = vec![BTreeMap::new(); cams.len()];
    let maps: Vec<Vec<[f32; 2]>> = cams
        .iter()
        .enumerate()
        .map(|(k, c)| rect.remap(k, c))
        .collect();
    for (&frame, images) in &sets {
        let odir = if single {
            opts.out.clone()
        } else {
            opts.out.join(format!("{frame:06}"))
        };
        std::fs::create_dir_all(&odir).map_err(io(&odir))?;
        for (k, cam) in cams.iter().enumerate() {
            let Some(src) = images.get(&cam.id) else {
                warnings.push(format!(
                    "frameset {frame}: no image of camera {}, skipped",
                    cam.id
                ));
                continue;
            };
            let img = imageio::load(src)?;
            let (w, h, ch) = (img.width, img.height, img.channels);
            if (w, h) != (cam.width, cam.height) {
                return Err(RectifyError::Input(format!(
                    "{}: {w}x{h}, calibration says {}x{}",
                    src.path().display(),
                    cam.width,
                    cam.height
                )));
            }
            let out = apply_remap_u8(&img.to_u8(), w, h, ch, &maps[k]);
            let dst = odir.join(format!("camera-{}.png", cam.id));
            let (out, ow, oh) =
                box_downsample_u8(&out, rect.width, rect.height, ch, opts.downsample);
            imageio::save_png_u8(&dst, ow, oh, ch, &out)?;
            if let (Some(t), Some(d)) = (&target, &detector) {
                let found = d
                    .detect(&img.to_gray(), t)
                    .map_err(|source| RectifyError::Detect {
                        path: src.path().display().to_string(),
                        source,
                    })?;
                if let Some(o) = found.filter(|o| o.anchored) {
                    for p in o.points {
                        points[k].insert((frame, p.id), p.q);
                    }
                }
            }
        }
    }
    let mut pairs = if target.is_some() {
        pair_residuals(
            &rect,
            &cams,
            &points,
            &folder.residual_rms_px,
            &mut warnings,
        )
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
        super::depth::adjacent_pairs(&rect)
            .into_iter()
            .filter_map(|(i, j, _, _)| {
                let bad = consistent_matches(&cams, i, j, &points).1;
                (!bad.is_empty()).then(|| (cams[i].id, cams[j].id, bad))
            })
            .collect()
    } else {
        Vec::new()
    };
    let heldout_by_depth = match &opts.truth {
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
    let written = rect.downsampled(opts.downsample);
    if !heldout_by_depth.is_empty() {
        pairs = heldout_by_depth
            .iter()
            .map(|r| pooled(r, STUDIO_RANGE_M, "heldout_0.8-6m"))
            .collect();
    }
    let report = RectificationReport {
        rectification: written,
        downsample: opts.downsample,
        framesets: sets.len(),
        pairs,
        heldout_by_depth,
        observed_by_depth,
        goal_px: Percentiles {
            median: GOAL_MEDIAN_PX,
            p99: GOAL_P99_PX,
        },
        corner_numbering_mismatches,
        command: parallax_core::command::current(),
    };
    let path = opts.out.join(RECTIFICATION_FILE);
    let text = serde_json::to_string_pretty(&report).map_err(|e| RectifyError::Io {
        path: path.display().to_string(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&path, text).map_err(io(&path))?;
    Ok(RectifyRun {
        report,
        cameras: cams.len(),
        warnings,
    })
}
