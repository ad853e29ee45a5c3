//! Residual disparity across the baseline, by depth, for every adjacent pair of a planar
//! array, three ways:
//!
//! - **common**: the array's common rectification from the calibrated models (what
//!   [`super::rectify_array`] gives);
//! - **pairwise**: the two cameras rectified on their own ([`super::rectify_pair`]): both
//!   centres lie on its x axis, so at any depth only calibration error is left;
//! - **common floor**: what the common rectification must leave even with perfect models —
//!   a camera centre off its row (or column) line, or off the array plane, by `d` gives a
//!   disparity across the baseline of about `f·d/z` at depth `z`. It is computed from the
//!   calibrated geometry alone (rectified pinholes at the calibrated centres), so a user with
//!   no ground truth gets it too.
//!
//! `common − floor` (signed, per point) is what calibration error adds to the common figure.
//! Samples are either held-out simulator points seen through the true cameras
//! ([`heldout_depth_report`]) or matched detected corners, triangulated with the calibrated
//! models ([`observed_depth_report`]).

use super::{centre, rectify_pair, Rectification};
use crate::CalibratedCamera;
use glam::DVec3;
use parallax_core::Rng;
use serde::{Deserialize, Serialize};

/// The goal for residual disparity after rectification (median, p99), px.
pub const GOAL_MEDIAN_PX: f64 = 0.05;
pub const GOAL_P99_PX: f64 = 0.2;

/// Depth bins of the report (metres from camera `a`, along the rectified optical axis): a
/// studio's working range in steps where the floor changes by ~2x, then the far field, where
/// the floor vanishes and only rotation and intrinsics errors remain.
pub const DEPTH_BINS_M: [[f64; 2]; 5] = [
    [0.8, 1.5],
    [1.5, 3.0],
    [3.0, 6.0],
    [6.0, 20.0],
    [1000.0, 1001.0],
];

/// Median and 99th percentile of |d|, px.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub median: f64,
    pub p99: f64,
}

impl Stats {
    /// Of the magnitudes of `d` (nearest rank); NaN when empty.
    pub fn of(d: &[f64]) -> Stats {
        let mut a: Vec<f64> = d.iter().map(|x| x.abs()).collect();
        if a.is_empty() {
            return Stats {
                median: f64::NAN,
                p99: f64::NAN,
            };
        }
        a.sort_by(f64::total_cmp);
        let pct = |p: f64| a[((p * (a.len() - 1) as f64).round() as usize).min(a.len() - 1)];
        Stats {
            median: pct(0.5),
            p99: pct(0.99),
        }
    }

    /// Within the goal ([`GOAL_MEDIAN_PX`], [`GOAL_P99_PX`]).
    pub fn meets_goal(&self) -> bool {
        self.median <= GOAL_MEDIAN_PX && self.p99 <= GOAL_P99_PX
    }
}

/// One depth bin of one pair.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DepthBinFigures {
    pub depth_m: [f64; 2],
    pub points: usize,
    /// (a) the common array rectification.
    pub common: Stats,
    /// (b) the pairwise rectification of the two cameras.
    pub pairwise: Stats,
    /// (c) the floor the calibrated centres predict for the common rectification.
    pub common_floor: Stats,
    /// common − floor per point: what calibration (or detection) error adds.
    pub common_beyond_floor: Stats,
    /// Which of `common`, `pairwise` meet the goal in this bin.
    pub meets_goal: Vec<String>,
}

/// One adjacent pair of the array.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PairDepthReport {
    pub a: u32,
    pub b: u32,
    /// `row` (side by side: vertical disparity) or `column` (stacked: horizontal).
    pub kind: String,
    /// Camera `b`'s centre minus `a`'s in the common rectified frame (mm): x, y, z. For a row
    /// pair y is the off-row offset and z the off-plane one; for a column pair x is off-column.
    pub centre_offset_mm: [f64; 3],
    pub bins: Vec<DepthBinFigures>,
}

/// A sample of a pair: real pixels in `a` and `b`, the point in the calibrated rig frame.
#[derive(Clone, Copy, Debug)]
pub struct PairSample {
    pub q_a: [f64; 2],
    pub q_b: [f64; 2],
    pub p_in_rig: [f64; 3],
}

/// One sample's (depth m, common, pairwise, floor), the last three signed px.
type Signed = (f64, f64, f64, f64);

/// Adjacent pairs of a rectification: (index a, index b, kind, axis across the baseline).
pub fn adjacent_pairs(rect: &Rectification) -> Vec<(usize, usize, &'static str, usize)> {
    let mut out = Vec::new();
    for (i, a) in rect.cameras.iter().enumerate() {
        for (j, b) in rect.cameras.iter().enumerate() {
            if a.row == b.row && b.col == a.col + 1 {
                out.push((i, j, "row", 1));
            } else if a.col == b.col && b.row == a.row + 1 {
                out.push((i, j, "column", 0));
            }
        }
    }
    out
}

fn inside(q: [f64; 2], c: &CalibratedCamera) -> bool {
    q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= c.width as f64 - 1.0 && q[1] <= c.height as f64 - 1.0
}

/// The figures of pair (`i`, `j`) of the common rectification `rect` (built from
/// `calibrated`) on `samples`, binned by depth along the rectified axis from camera `i`.
pub fn pair_depth_figures(
    rect: &Rectification,
    calibrated: &[CalibratedCamera],
    i: usize,
    j: usize,
    samples: &[PairSample],
    bins_m: &[[f64; 2]],
) -> Option<PairDepthReport> {
    let (ra, rb) = (rect.cameras.get(i)?, rect.cameras.get(j)?);
    let kind = adjacent_pairs(rect)
        .into_iter()
        .find(|p| p.0 == i && p.1 == j)
        .map_or("row", |p| p.2);
    let axis = if kind == "row" { 1 } else { 0 };
    let pair = rectify_pair(&calibrated[i], &calibrated[j])?;
    let rect_from_rig = super::from_rows(&rect.rect_from_rig);
    let off = rect_from_rig * (DVec3::from(rb.centre_in_rig) - DVec3::from(ra.centre_in_rig));
    // Per sample: (depth, common, pairwise, floor), signed px.
    let per: Vec<Signed> = samples
        .iter()
        .filter_map(|s| {
            let ca = rect.rectify_point(i, &calibrated[i].lens, s.q_a)?;
            let cb = rect.rectify_point(j, &calibrated[j].lens, s.q_b)?;
            let pa = pair.rectify_point(0, &calibrated[i].lens, s.q_a)?;
            let pb = pair.rectify_point(1, &calibrated[j].lens, s.q_b)?;
            let fa = rect.project(i, s.p_in_rig)?;
            let fb = rect.project(j, s.p_in_rig)?;
            let z = (rect_from_rig * (DVec3::from(s.p_in_rig) - DVec3::from(ra.centre_in_rig))).z;
            Some((z, ca[axis] - cb[axis], pa[1] - pb[1], fa[axis] - fb[axis]))
        })
        .collect();
    let bins = bins_m
        .iter()
        .map(|&[lo, hi]| {
            let in_bin: Vec<&Signed> = per.iter().filter(|s| s.0 >= lo && s.0 < hi).collect();
            let col = |f: &dyn Fn(&Signed) -> f64| {
                Stats::of(&in_bin.iter().map(|s| f(s)).collect::<Vec<_>>())
            };
            let common = col(&|s| s.1);
            let pairwise = col(&|s| s.2);
            let mut meets = Vec::new();
            if !in_bin.is_empty() && common.meets_goal() {
                meets.push("common".to_string());
            }
            if !in_bin.is_empty() && pairwise.meets_goal() {
                meets.push("pairwise".to_string());
            }
            DepthBinFigures {
                depth_m: [lo, hi],
                points: in_bin.len(),
                common,
                pairwise,
                common_floor: col(&|s| s.3),
                common_beyond_floor: col(&|s| s.1 - s.3),
                meets_goal: meets,
            }
        })
        .collect();
    Some(PairDepthReport {
        a: ra.id,
        b: rb.id,
        kind: kind.to_string(),
        centre_offset_mm: (off * 1e3).to_array(),
        bins,
    })
}

/// Held-out simulator points: per adjacent pair and depth bin, `per_bin` points at uniformly
/// drawn pixels of camera `a`'s common rectified image and depths in the bin, kept where both
/// TRUE cameras see them; their real pixels come from the true models, the point passing
/// between the calibrated and the true rig frame through camera `a` (so the two rig frames
/// need not agree). `rect` is the common
/// rectification of `calibrated`; `truth[k]` is the true camera of `calibrated[k]`.
pub fn heldout_depth_report(
    rect: &Rectification,
    truth: &[CalibratedCamera],
    calibrated: &[CalibratedCamera],
    bins_m: &[[f64; 2]],
    per_bin: usize,
    seed: u64,
) -> Vec<PairDepthReport> {
    let mut rng = Rng::new(seed);
    let mut out = Vec::new();
    let rig_from_rect = super::from_rows(&rect.rect_from_rig).transpose();
    for (i, j, _, _) in adjacent_pairs(rect) {
        let (ti, tj) = (&truth[i], &truth[j]);
        let mut samples = Vec::new();
        for &[lo, hi] in bins_m {
            let mut kept = 0;
            // Draws per bin before giving up (the pair's overlap is most of the image).
            for _ in 0..per_bin * 4 {
                if kept == per_bin {
                    break;
                }
                let u = rng.range(0.0, rect.width as f64 - 1.0);
                let v = rng.range(0.0, rect.height as f64 - 1.0);
                let z = rng.range(lo, hi);
                let ray = DVec3::new((u - rect.cx) / rect.f_px, (v - rect.cy) / rect.f_px, 1.0);
                // Drawn in the calibrated rectified frame of camera `a`, carried to the true
                // rig frame through camera `a` itself.
                let p_cal = centre(&calibrated[i]) + rig_from_rect * (ray * z);
                let p_in_a = calibrated[i].cam_from_rig.transform(p_cal);
                let p_true = ti.cam_from_rig.inverse().transform(p_in_a);
                let Some(q_a) = ti.lens.project(p_in_a.to_array()) else {
                    continue;
                };
                let Some(q_b) = tj
                    .lens
                    .project(tj.cam_from_rig.transform(p_true).to_array())
                else {
                    continue;
                };
                if !inside(q_a, ti) || !inside(q_b, tj) {
                    continue;
                }
                samples.push(PairSample {
                    q_a,
                    q_b,
                    p_in_rig: p_cal.to_array(),
                });
                kept += 1;
            }
        }
        if let Some(r) = pair_depth_figures(rect, calibrated, i, j, &samples, bins_m) {
            out.push(r);
        }
    }
    out
}

/// Midpoint triangulation of real pixels `q_a`, `q_b` with the calibrated cameras (rig frame).
pub fn triangulate(
    a: &CalibratedCamera,
    b: &CalibratedCamera,
    q_a: [f64; 2],
    q_b: [f64; 2],
) -> Option<DVec3> {
    let (ca, cb) = (centre(a), centre(b));
    let da = a.cam_from_rig.rotation().transpose() * DVec3::from(a.lens.unproject(q_a)?);
    let db = b.cam_from_rig.rotation().transpose() * DVec3::from(b.lens.unproject(q_b)?);
    let (da, db) = (da.normalize(), db.normalize());
    let w = ca - cb;
    let (bb, d, e) = (da.dot(db), da.dot(w), db.dot(w));
    let den = 1.0 - bb * bb;
    if !(den > 1e-12) {
        return None;
    }
    let (s, t) = ((bb * e - d) / den, (e - bb * d) / den);
    if !(s > 0.0 && t > 0.0) {
        return None;
    }
    Some(0.5 * ((ca + da * s) + (cb + db * t)))
}

/// Matched detected corners per pair: `matches(i, j)` gives (q_a, q_b) of the points both
/// cameras saw; each is triangulated with the calibrated models for its depth and its floor.
pub fn observed_depth_report(
    rect: &Rectification,
    calibrated: &[CalibratedCamera],
    matches: impl Fn(usize, usize) -> Vec<([f64; 2], [f64; 2])>,
    bins_m: &[[f64; 2]],
) -> Vec<PairDepthReport> {
    adjacent_pairs(rect)
        .into_iter()
        .filter_map(|(i, j, _, _)| {
            let samples: Vec<PairSample> = matches(i, j)
                .into_iter()
                .filter_map(|(q_a, q_b)| {
                    let p = triangulate(&calibrated[i], &calibrated[j], q_a, q_b)?;
                    Some(PairSample {
                        q_a,
                        q_b,
                        p_in_rig: p.to_array(),
                    })
                })
                .collect();
            pair_depth_figures(rect, calibrated, i, j, &samples, bins_m)
        })
        .collect()
}
