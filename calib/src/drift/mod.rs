//! Drift detection for a calibrated planar array while it records: on a subsample of
//! framesets, features are matched between the rectified images of adjacent cameras (the
//! common rectification of [`crate::rectify`]), each pair's disparity across its baseline is
//! tracked, and each camera's rotation relative to its calibration is estimated; a camera
//! whose estimate exceeds its tolerance on consecutive samples raises an alert.
//!
//! **Geometry.** A match gives two rig-frame rays `d_a`, `d_b` (rectified pixel → ray through
//! the calibration); with the calibrated baseline `b` the epipolar residual
//! `e = d̂_a · (b̂ × d̂_b)` is zero for a camera pair that has not moved, at any depth (so
//! camera centres off the grid by their mounting tolerance do not matter). `e · f` is the
//! across-baseline ("vertical" for a row pair) disparity in rectified pixels at full
//! resolution. A camera rotated by `m` (rig frame, `rig_from_cam ← exp(m)·rig_from_cam`) sees
//! every ray turned by `−m`, so `e` is linear in the per-camera corrections `ω_i ≈ m_i`:
//! `∂e/∂ω_a = d_a × (b̂ × d_b)`, `∂e/∂ω_b = d_b × (d_a × b̂)`. All pairs are solved together
//! (Huber-weighted least squares). Some motions leave every `e` unchanged: the whole array
//! turning, and per row (column) of cameras a common turn about the row's (column's) own
//! direction, which only moves points along the baselines. Among the solutions the data allow,
//! the one that moves the fewest cameras is reported (a group-L1 penalty): one camera knocked
//! carries its own motion. What stays ambiguous is said here rather than guessed at: a 2×2
//! array cannot tell a camera's pure nod (about the row direction) from its row neighbour's
//! opposite nod; a row of three or more can.
//!
//! **Cost.** Images are box-downscaled by an integer factor to at most
//! [`DriftOptions::work_width`] before rectification; features are Shi–Tomasi corners on a
//! grid; matching is normalised cross-correlation along the baseline over the disparity range
//! of the nearest depth, and ± [`CROSS_SEARCH_PX`] across it.

mod features;
mod recording;

use glam::{DMat3, DVec3};
use parallax_core::ImageU8;
use serde::Serialize;
use thiserror::Error;

use crate::lens::Lens;
use crate::rectify::{self, depth::adjacent_pairs, Rectification};
use crate::CalibratedCamera;
pub use features::{box_downscale, match_pair, GreyF32, Match};
pub use recording::{check_recording, RecordingDrift};

/// Every this many framesets one is checked: with [`DEFAULT_CONSECUTIVE`] = 2 a bump is
/// flagged within at most 3 × 10 = 30 framesets (the budget), 3 s at 10 Hz.
pub const DEFAULT_SUBSAMPLE: u64 = 10;

/// Samples in a row over tolerance before a camera is flagged: one sample can be spoiled (a
/// person walking through the overlap, motion blur); two in a row at the sampling rate is a
/// moved camera.
pub const DEFAULT_CONSECUTIVE: usize = 2;

/// Across-baseline disparity (px, full-resolution rectified images) a camera's rotation may
/// cause before it is flagged. Row-constrained matchers (census/SGM along rows, the light
/// field's) compare a point with the same row of the neighbour: beyond half a pixel the nearest
/// row is another row's texture. The angular tolerance is this over the rectified focal length.
pub const DISPARITY_TOLERANCE_PX: f64 = 0.5;

/// Downscaled width the matching runs at: 640 px keeps a 2048-wide camera's 0.5 px tolerance
/// at 0.16 px of the working image, several times the matcher's sub-pixel precision, and
/// a frameset of 16 cameras under ~100 ms of one core.
pub const DEFAULT_WORK_WIDTH: u32 = 640;

/// Nearest scene depth (m) the disparity search covers (the reconstruction's default range
/// starts at 0.5 m).
pub const DEFAULT_MIN_DEPTH_M: f64 = 0.5;

/// Search across the baseline (working px): ±8 px covers a rotation of
/// ±8 / f_work ≈ ±1.2° at 640 px and a 70° field; beyond that matches fail and the pair
/// reports no matches.
pub const CROSS_SEARCH_PX: i32 = 8;

/// Matches kept per pair (strongest features first): 64 pin a pair's rotation to ~1/8 of one
/// match's precision, and bound the cost.
pub const MAX_MATCHES_PER_PAIR: usize = 64;

/// A pair with fewer matches than this says nothing this sample.
const MIN_MATCHES_PER_PAIR: usize = 8;

/// NCC a match must reach: textured 7×7 patches of the same surface seen 12 cm apart correlate
/// above 0.9 under sensor noise; 0.8 leaves room for foreshortening.
const MIN_NCC: f32 = 0.8;

/// Huber threshold of the rotation solve (px at full resolution): five times the matcher's
/// ~0.1 px precision at 640 px, so mismatches (tens of px) get linear influence.
const HUBER_PX: f64 = 0.5;

/// IRLS passes of the rotation solve (Huber weights and the attribution penalty).
const IRLS_PASSES: usize = 8;

/// Weight of the group-L1 attribution penalty, relative to the strongest data term, at one
/// tolerance of rotation. Some directions are only weakly observable (a row's common nod moves
/// a column pair's points by the second-order term −ω·x·y, ~1/20 of the first-order ones at a
/// 70° field): 5 % outweighs those, so they cannot carry matcher bias as rotation (on the
/// simulated room they did, 0.3°), and shrinks a strongly observed rotation at the tolerance
/// by ~5 %, less for larger ones (the penalty falls as 1/‖ω‖).
const ATTRIBUTION_WEIGHT: f64 = 0.05;

/// ε of the reweighted L1 (fraction of the tolerance): keeps the weight of an unmoved camera
/// finite.
const ATTRIBUTION_EPS_FRAC: f64 = 0.01;

/// Weak prior (px-equivalent weight relative to one match) keeping unobserved rotation
/// components (a camera with no matches this sample) at zero instead of singular.
const DAMPING: f64 = 1e-6;

/// Options of a [`DriftDetector`].
#[derive(Clone, Debug)]
pub struct DriftOptions {
    pub subsample: u64,
    pub consecutive: usize,
    pub work_width: u32,
    pub min_depth_m: f64,
    /// Per-camera tolerance (deg); `None`: [`DISPARITY_TOLERANCE_PX`] over the rectified focal.
    pub tolerance_deg: Option<f64>,
}

impl Default for DriftOptions {
    fn default() -> Self {
        DriftOptions {
            subsample: DEFAULT_SUBSAMPLE,
            consecutive: DEFAULT_CONSECUTIVE,
            work_width: DEFAULT_WORK_WIDTH,
            min_depth_m: DEFAULT_MIN_DEPTH_M,
            tolerance_deg: None,
        }
    }
}

/// Errors of drift detection.
#[derive(Debug, Error, PartialEq)]
pub enum DriftError {
    #[error("drift: need at least 2 calibrated cameras, got {0}")]
    TooFewCameras(usize),
    #[error("drift: the calibration's cameras are not a planar array (no common rectification)")]
    NotPlanar,
    #[error("drift: the array has no adjacent camera pairs")]
    NoPairs,
    #[error("drift: frameset {frameset}: {got} images for {want} cameras")]
    ImageCount {
        frameset: u64,
        got: usize,
        want: usize,
    },
    #[error(
        "drift: frameset {frameset}: camera {camera}: image is {got_w}x{got_h}, the calibration says {want_w}x{want_h}"
    )]
    ImageSize {
        frameset: u64,
        camera: u32,
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error("drift: {0}")]
    Options(String),
}

/// One adjacent pair in a sample.
#[derive(Clone, Debug, Serialize)]
pub struct PairDrift {
    pub a: u32,
    pub b: u32,
    /// `row` (disparity across = vertical) or `column` (horizontal).
    pub kind: &'static str,
    pub matches: usize,
    /// Median across-baseline disparity (px, full-resolution rectified), signed.
    pub disparity_px: Option<f64>,
}

/// One camera in a sample.
#[derive(Clone, Debug, Serialize)]
pub struct CameraDrift {
    pub camera: u32,
    /// Estimated rotation since calibration, rig frame (Rodrigues, deg); `None` without matches.
    pub rotation_deg: Option<[f64; 3]>,
    pub angle_deg: Option<f64>,
    pub over_tolerance: bool,
}

/// An alert: a camera moved beyond its tolerance.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DriftAlert {
    pub camera: u32,
    /// Frameset of the sample that confirmed it.
    pub frameset: u64,
    pub rotation_deg: [f64; 3],
    pub angle_deg: f64,
    pub tolerance_deg: f64,
}

/// What one checked frameset showed.
#[derive(Clone, Debug, Serialize)]
pub struct DriftSample {
    pub frameset: u64,
    pub pairs: Vec<PairDrift>,
    pub cameras: Vec<CameraDrift>,
    /// Alerts raised by this sample (each camera is alerted once until [`DriftDetector::reset`]).
    pub alerts: Vec<DriftAlert>,
}

/// Running state for `/status`.
#[derive(Clone, Debug, Serialize)]
pub struct DriftStatus {
    pub samples: u64,
    pub subsample: u64,
    pub tolerance_deg: f64,
    pub last: Option<DriftSample>,
    pub alerts: Vec<DriftAlert>,
}

/// The detector for one calibration.
pub struct DriftDetector {
    cams: Vec<CalibratedCamera>,
    factor: u32,
    rect: Rectification,
    maps: Vec<Vec<[f32; 2]>>,
    pairs: Vec<(usize, usize, &'static str, usize)>,
    f_full: f64,
    tol_rad: f64,
    opts: DriftOptions,
    over: Vec<usize>,
    alerts: Vec<DriftAlert>,
    samples: u64,
    last: Option<DriftSample>,
}

/// `lens` seen through a box downscale by `k` (pixel centres at integers: old pixel
/// `k·i + (k−1)/2` is new pixel `i`). Every lens model here starts with fx fy cx cy and keeps
/// its distortion in normalised coordinates.
fn scaled_lens(lens: &Lens, k: u32) -> Lens {
    let mut l = lens.clone();
    let kf = k as f64;
    l.params[0] /= kf;
    l.params[1] /= kf;
    l.params[2] = (l.params[2] - (kf - 1.0) / 2.0) / kf;
    l.params[3] = (l.params[3] - (kf - 1.0) / 2.0) / kf;
    l
}

fn rot_from_rows(r: &[[f64; 3]; 3]) -> DMat3 {
    crate::export::rot_from_rows(*r)
}

impl DriftDetector {
    /// A detector for a calibrated planar array (`cameras` as in a calibration folder).
    pub fn new(cameras: Vec<CalibratedCamera>, opts: DriftOptions) -> Result<Self, DriftError> {
        if cameras.len() < 2 {
            return Err(DriftError::TooFewCameras(cameras.len()));
        }
        if opts.subsample == 0 || opts.consecutive == 0 || opts.work_width < 32 {
            return Err(DriftError::Options(format!(
                "subsample {} and consecutive {} must be ≥ 1, work width {} ≥ 32",
                opts.subsample, opts.consecutive, opts.work_width
            )));
        }
        if !(opts.min_depth_m > 0.0) {
            return Err(DriftError::Options(format!(
                "min depth {} m must be positive",
                opts.min_depth_m
            )));
        }
        let wmax = cameras.iter().map(|c| c.width).max().unwrap_or(1);
        let factor = wmax.div_ceil(opts.work_width).max(1);
        let work: Vec<CalibratedCamera> = cameras
            .iter()
            .map(|c| CalibratedCamera {
                id: c.id,
                lens: scaled_lens(&c.lens, factor),
                cam_from_rig: c.cam_from_rig,
                width: c.width / factor,
                height: c.height / factor,
            })
            .collect();
        let rect = rectify::rectify_array(&work).ok_or(DriftError::NotPlanar)?;
        let pairs = adjacent_pairs(&rect);
        if pairs.is_empty() {
            return Err(DriftError::NoPairs);
        }
        let maps = (0..work.len()).map(|k| rect.remap(k, &work[k])).collect();
        let f_full = rect.f_px * factor as f64;
        let tol_rad = match opts.tolerance_deg {
            Some(t) if t > 0.0 => t.to_radians(),
            Some(t) => {
                return Err(DriftError::Options(format!(
                    "tolerance {t}° must be positive"
                )))
            }
            None => DISPARITY_TOLERANCE_PX / f_full,
        };
        let n = cameras.len();
        Ok(DriftDetector {
            cams: cameras,
            factor,
            rect,
            maps,
            pairs,
            f_full,
            tol_rad,
            opts,
            over: vec![0; n],
            alerts: Vec::new(),
            samples: 0,
            last: None,
        })
    }

    /// Whether frameset `index` is one of the checked ones.
    pub fn due(&self, index: u64) -> bool {
        index.is_multiple_of(self.opts.subsample)
    }

    /// Camera ids in the order [`Self::process`] takes images.
    pub fn camera_ids(&self) -> Vec<u32> {
        self.cams.iter().map(|c| c.id).collect()
    }

    pub fn tolerance_deg(&self) -> f64 {
        self.tol_rad.to_degrees()
    }

    /// Forgets alerts and streaks (a new recording).
    pub fn reset(&mut self) {
        self.over.iter_mut().for_each(|o| *o = 0);
        self.alerts.clear();
        self.samples = 0;
        self.last = None;
    }

    pub fn status(&self) -> DriftStatus {
        DriftStatus {
            samples: self.samples,
            subsample: self.opts.subsample,
            tolerance_deg: self.tolerance_deg(),
            last: self.last.clone(),
            alerts: self.alerts.clone(),
        }
    }

    /// Checks one frameset: `images[k]` is camera `k`'s image (calibration order, `None` when
    /// missing or flagged). Grey or RGB 8-bit, at the calibrated size.
    pub fn process(
        &mut self,
        frameset: u64,
        images: &[Option<&ImageU8>],
    ) -> Result<DriftSample, DriftError> {
        if images.len() != self.cams.len() {
            return Err(DriftError::ImageCount {
                frameset,
                got: images.len(),
                want: self.cams.len(),
            });
        }
        for (c, img) in self.cams.iter().zip(images) {
            if let Some(img) = img {
                if img.width != c.width || img.height != c.height {
                    return Err(DriftError::ImageSize {
                        frameset,
                        camera: c.id,
                        got_w: img.width,
                        got_h: img.height,
                        want_w: c.width,
                        want_h: c.height,
                    });
                }
            }
        }
        let rectified: Vec<Option<GreyF32>> = images
            .iter()
            .enumerate()
            .map(|(k, img)| {
                img.map(|img| {
                    let small = box_downscale(img, self.factor);
                    features::remap(&small, &self.maps[k], self.rect.width, self.rect.height)
                })
            })
            .collect();
        let dmax = self.max_disparity_work_px();
        // (camera a, camera b, ray a, ray b, unit baseline) per match.
        let mut rows: Vec<(usize, usize, DVec3, DVec3, DVec3)> = Vec::new();
        let mut pairs = Vec::new();
        for &(a, b, kind, axis) in &self.pairs {
            let (Some(ia), Some(ib)) = (&rectified[a], &rectified[b]) else {
                pairs.push(PairDrift {
                    a: self.cams[a].id,
                    b: self.cams[b].id,
                    kind,
                    matches: 0,
                    disparity_px: None,
                });
                continue;
            };
            let matches = features::match_pair(
                ia,
                ib,
                axis,
                dmax,
                CROSS_SEARCH_PX,
                MAX_MATCHES_PER_PAIR,
                MIN_NCC,
            );
            let base = self.centre(b) - self.centre(a);
            let bhat = base.normalize();
            let mut e: Vec<f64> = Vec::new();
            let start = rows.len();
            for m in &matches {
                let (da, db) = (self.ray(m.a), self.ray(m.b));
                e.push(da.dot(bhat.cross(db)) * self.f_full);
                rows.push((a, b, da, db, bhat));
            }
            if matches.len() < MIN_MATCHES_PER_PAIR {
                rows.truncate(start);
            }
            e.sort_by(f64::total_cmp);
            pairs.push(PairDrift {
                a: self.cams[a].id,
                b: self.cams[b].id,
                kind,
                matches: matches.len(),
                disparity_px: (matches.len() >= MIN_MATCHES_PER_PAIR).then(|| e[e.len() / 2]),
            });
        }
        let omega = self.solve(&rows);
        self.samples += 1;
        let mut cameras = Vec::new();
        let mut alerts = Vec::new();
        for (k, w) in omega.iter().enumerate() {
            let Some(w) = w else {
                // No evidence this sample: the streak neither grows nor breaks.
                cameras.push(CameraDrift {
                    camera: self.cams[k].id,
                    rotation_deg: None,
                    angle_deg: None,
                    over_tolerance: false,
                });
                continue;
            };
            let over = w.length() > self.tol_rad;
            self.over[k] = if over { self.over[k] + 1 } else { 0 };
            let rot = (*w * 1.0f64.to_degrees()).to_array();
            let angle = w.length().to_degrees();
            if self.over[k] >= self.opts.consecutive
                && !self.alerts.iter().any(|a| a.camera == self.cams[k].id)
            {
                let alert = DriftAlert {
                    camera: self.cams[k].id,
                    frameset,
                    rotation_deg: rot,
                    angle_deg: angle,
                    tolerance_deg: self.tolerance_deg(),
                };
                self.alerts.push(alert.clone());
                alerts.push(alert);
            }
            cameras.push(CameraDrift {
                camera: self.cams[k].id,
                rotation_deg: Some(rot),
                angle_deg: Some(angle),
                over_tolerance: over,
            });
        }
        let sample = DriftSample {
            frameset,
            pairs,
            cameras,
            alerts,
        };
        self.last = Some(sample.clone());
        Ok(sample)
    }

    /// Largest disparity (working px) of a point at the nearest depth for the widest pair.
    fn max_disparity_work_px(&self) -> i32 {
        let widest = self
            .pairs
            .iter()
            .map(|&(a, b, _, _)| (self.centre(b) - self.centre(a)).length())
            .fold(0.0f64, f64::max);
        (self.rect.f_px * widest / self.opts.min_depth_m).ceil() as i32 + 1
    }

    fn centre(&self, k: usize) -> DVec3 {
        DVec3::from(self.rect.cameras[k].centre_in_rig)
    }

    /// Rig-frame unit ray of a rectified (working) pixel.
    fn ray(&self, q: [f64; 2]) -> DVec3 {
        let r = &self.rect;
        let d = DVec3::new((q[0] - r.cx) / r.f_px, (q[1] - r.cy) / r.f_px, 1.0);
        (rot_from_rows(&r.rect_from_rig).transpose() * d).normalize()
    }

    /// Per-camera rotation (rig frame, rad) in the median gauge; `None` for cameras no usable
    /// pair constrains.
    fn solve(&self, rows: &[(usize, usize, DVec3, DVec3, DVec3)]) -> Vec<Option<DVec3>> {
        let n = self.cams.len();
        let dim = 3 * n;
        let mut seen = vec![false; n];
        for r in rows {
            seen[r.0] = true;
            seen[r.1] = true;
        }
        let mut x = vec![0.0; dim];
        let f = self.f_full;
        for _ in 0..IRLS_PASSES {
            let mut h = vec![0.0; dim * dim];
            let mut g = vec![0.0; dim];
            for &(a, b, da, db, bhat) in rows {
                let ja = da.cross(bhat.cross(db)) * f;
                let jb = db.cross(da.cross(bhat)) * f;
                let e0 = da.dot(bhat.cross(db)) * f;
                let wa = DVec3::new(x[3 * a], x[3 * a + 1], x[3 * a + 2]);
                let wb = DVec3::new(x[3 * b], x[3 * b + 1], x[3 * b + 2]);
                let r = e0 + ja.dot(wa) + jb.dot(wb);
                let wgt = if r.abs() > HUBER_PX {
                    HUBER_PX / r.abs()
                } else {
                    1.0
                };
                let idx = [3 * a, 3 * a + 1, 3 * a + 2, 3 * b, 3 * b + 1, 3 * b + 2];
                let j = [ja.x, ja.y, ja.z, jb.x, jb.y, jb.z];
                for p in 0..6 {
                    g[idx[p]] += wgt * j[p] * e0;
                    for q in 0..6 {
                        h[idx[p] * dim + idx[q]] += wgt * j[p] * j[q];
                    }
                }
            }
            // Attribution: the data leave the array's common rotation (and, per row or column
            // of cameras, the rotation about the axis across it) free; of those solutions the
            // one with the fewest moved cameras is taken: a group-L1 penalty Σ‖ω_i‖, as
            // reweighted least squares (weight μ / (‖ω_i‖ + ε) on camera i).
            let scale = (0..dim)
                .map(|i| h[i * dim + i])
                .fold(0.0, f64::max)
                .max(1.0);
            for i in 0..n {
                let wi = DVec3::new(x[3 * i], x[3 * i + 1], x[3 * i + 2]).length();
                let pen = ATTRIBUTION_WEIGHT * scale * self.tol_rad
                    / (wi + ATTRIBUTION_EPS_FRAC * self.tol_rad)
                    + DAMPING * scale;
                for ax in 0..3 {
                    h[(3 * i + ax) * dim + 3 * i + ax] += pen;
                }
            }
            if crate::solve::dense::cholesky_in_place(&mut h, dim).is_err() {
                return vec![None; n];
            }
            let mut rhs: Vec<f64> = g.iter().map(|v| -v).collect();
            crate::solve::dense::cholesky_solve(&h, dim, &mut rhs);
            x = rhs;
        }
        let est: Vec<DVec3> = (0..n)
            .map(|i| DVec3::new(x[3 * i], x[3 * i + 1], x[3 * i + 2]))
            .collect();
        (0..n).map(|i| seen[i].then(|| est[i])).collect()
    }
}

#[cfg(test)]
mod tests;
