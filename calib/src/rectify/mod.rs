//! Rectification: one common rectification for a planar camera array (common orientation
//! and focal length; rows of horizontally adjacent cameras share image rows, columns of
//! vertically adjacent cameras share image columns), and pairwise rectification of any two
//! cameras. Remap tables come from the calibrated lens models (undistortion included) and are
//! applied with bilinear sampling on the CPU.
//!
//! Array frame: the plane fitted to the camera centres gives z (its normal, pointing along
//! the cameras' mean optical axis); x is the row direction, fitted from the centres by
//! pooling the within-row scatter and the (90°-turned) within-column scatter; y = z × x.

pub mod depth;
pub mod recording;

use crate::CalibratedCamera;
use glam::{DMat3, DVec3};
use serde::{Deserialize, Serialize};

/// A rectified camera: same centre as the real one, the common orientation, pinhole K.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RectifiedCamera {
    pub id: u32,
    /// Rotation rect ← real camera (row-major).
    pub rect_from_cam: [[f64; 3]; 3],
    /// Camera centre in the rig frame (metres).
    pub centre_in_rig: [f64; 3],
    /// Grid cell (row, column) in the array; pairwise rectification uses (0, 0), (0, 1).
    pub row: usize,
    pub col: usize,
}

/// A rectification of several cameras with a common pinhole K.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Rectification {
    /// Rotation rect ← rig (row-major).
    pub rect_from_rig: [[f64; 3]; 3],
    pub f_px: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
    pub cameras: Vec<RectifiedCamera>,
}

/// Step of the central differences that map corner noise into rectified pixels: small against
/// the lens' variation (distortion changes over tens of pixels), large against round-off.
pub const NOISE_PROPAGATION_STEP_PX: f64 = 0.5;

/// Median of |N(0, 1)|: the median |disparity| that Gaussian noise of unit σ leaves.
pub const HALF_NORMAL_MEDIAN: f64 = 0.674_489_750_196_082;
/// 99th percentile of |N(0, 1)|.
pub const HALF_NORMAL_P99: f64 = 2.575_829_303_548_901;

/// Cameras whose in-plane offsets differ by less than this fraction of the median
/// neighbour spacing share a row (or column): mounting tolerance, not the next row.
const SAME_LINE_FRAC: f64 = 0.3;

fn rows_of(m: DMat3) -> [[f64; 3]; 3] {
    crate::export::rot_rows(m)
}
fn from_rows(r: &[[f64; 3]; 3]) -> DMat3 {
    crate::export::rot_from_rows(*r)
}

/// Eigenvectors of a symmetric 3×3 (Jacobi), sorted by ascending eigenvalue.
#[allow(clippy::needless_range_loop)] // index loops mirror the maths
fn sym_eigen(a: DMat3) -> [DVec3; 3] {
    let mut m = [[0.0f64; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a.col(j)[i];
        }
    }
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..50 {
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if m[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = 0.5 * (2.0 * m[p][q]).atan2(m[q][q] - m[p][p]);
            let (c, s) = (theta.cos(), theta.sin());
            for k in 0..3 {
                let (mkp, mkq) = (m[k][p], m[k][q]);
                m[k][p] = c * mkp - s * mkq;
                m[k][q] = s * mkp + c * mkq;
            }
            for k in 0..3 {
                let (mpk, mqk) = (m[p][k], m[q][k]);
                m[p][k] = c * mpk - s * mqk;
                m[q][k] = s * mpk + c * mqk;
            }
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let mut idx = [0, 1, 2];
    idx.sort_by(|&a, &b| m[a][a].total_cmp(&m[b][b]));
    idx.map(|k| DVec3::new(v[0][k], v[1][k], v[2][k]))
}

fn centre(cam: &CalibratedCamera) -> DVec3 {
    let r = cam.cam_from_rig.rotation();
    -(r.transpose() * cam.cam_from_rig.translation())
}

/// Groups sorted 1-D coordinates into lines separated by more than `gap`.
fn cluster(coords: &[f64], gap: f64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..coords.len()).collect();
    order.sort_by(|&a, &b| coords[a].total_cmp(&coords[b]));
    let mut label = vec![0; coords.len()];
    let mut cur = 0;
    for w in 0..order.len() {
        if w > 0 && coords[order[w]] - coords[order[w - 1]] > gap {
            cur += 1;
        }
        label[order[w]] = cur;
    }
    label
}

fn common_intrinsics(cams: &[CalibratedCamera]) -> (f64, u32, u32) {
    let f = cams
        .iter()
        .map(|c| 0.5 * (c.lens.params[0] + c.lens.params[1]))
        .sum::<f64>()
        / cams.len().max(1) as f64;
    let w = cams.iter().map(|c| c.width).max().unwrap_or(0);
    let h = cams.iter().map(|c| c.height).max().unwrap_or(0);
    (f, w, h)
}

fn build(
    cams: &[CalibratedCamera],
    rect_from_rig: DMat3,
    cells: &[(usize, usize)],
) -> Rectification {
    let (f, w, h) = common_intrinsics(cams);
    Rectification {
        rect_from_rig: rows_of(rect_from_rig),
        f_px: f,
        cx: 0.5 * (w as f64 - 1.0),
        cy: 0.5 * (h as f64 - 1.0),
        width: w,
        height: h,
        cameras: cams
            .iter()
            .zip(cells)
            .map(|(c, &(row, col))| RectifiedCamera {
                id: c.id,
                rect_from_cam: rows_of(rect_from_rig * c.cam_from_rig.rotation().transpose()),
                centre_in_rig: centre(c).to_array(),
                row,
                col,
            })
            .collect(),
    }
}

/// The common rectification of a planar array (≥ 2 cameras).
pub fn rectify_array(cams: &[CalibratedCamera]) -> Option<Rectification> {
    if cams.len() < 2 {
        return None;
    }
    let cs: Vec<DVec3> = cams.iter().map(centre).collect();
    let mean = cs.iter().copied().sum::<DVec3>() / cs.len() as f64;
    let mut cov = DMat3::ZERO;
    for c in &cs {
        let d = *c - mean;
        cov += DMat3::from_cols(d * d.x, d * d.y, d * d.z);
    }
    let axis = cams
        .iter()
        .map(|c| c.cam_from_rig.rotation().transpose() * DVec3::Z)
        .sum::<DVec3>()
        .normalize();
    let right = cams
        .iter()
        .map(|c| c.cam_from_rig.rotation().transpose() * DVec3::X)
        .sum::<DVec3>()
        .normalize();
    let ev = sym_eigen(cov);
    // A line of cameras has no plane: take the normal closest to the optical axis.
    let mut z = if cams.len() >= 3 && ev[1].length() > 0.0 {
        ev[0]
    } else {
        (axis - axis.dot(ev[2]) * ev[2]).normalize()
    };
    if z.dot(axis) < 0.0 {
        z = -z;
    }
    let x0 = (right - right.dot(z) * z).normalize();
    let y0 = z.cross(x0);
    let inplane: Vec<(f64, f64)> = cs
        .iter()
        .map(|c| ((*c - mean).dot(x0), (*c - mean).dot(y0)))
        .collect();
    // Median nearest-neighbour spacing sets the line-clustering gap.
    let mut nn: Vec<f64> = inplane
        .iter()
        .enumerate()
        .map(|(i, a)| {
            inplane
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, b)| (a.0 - b.0).hypot(a.1 - b.1))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    nn.sort_by(f64::total_cmp);
    let gap = SAME_LINE_FRAC * nn[nn.len() / 2];
    let row_label = cluster(&inplane.iter().map(|p| p.1).collect::<Vec<_>>(), gap);
    let col_label = cluster(&inplane.iter().map(|p| p.0).collect::<Vec<_>>(), gap);
    // Pooled scatter: within rows along x, within columns along y (turned by 90°).
    let mut s = [[0.0f64; 2]; 2];
    for (labels, turn) in [(&row_label, false), (&col_label, true)] {
        let nl = labels.iter().max().map_or(0, |m| m + 1);
        for l in 0..nl {
            let members: Vec<&(f64, f64)> = inplane
                .iter()
                .zip(labels.iter())
                .filter(|(_, &k)| k == l)
                .map(|(p, _)| p)
                .collect();
            if members.len() < 2 {
                continue;
            }
            let m = members.len() as f64;
            let (mx, my) = (
                members.iter().map(|p| p.0).sum::<f64>() / m,
                members.iter().map(|p| p.1).sum::<f64>() / m,
            );
            for p in members {
                let (mut dx, mut dy) = (p.0 - mx, p.1 - my);
                if turn {
                    (dx, dy) = (dy, -dx);
                }
                s[0][0] += dx * dx;
                s[0][1] += dx * dy;
                s[1][1] += dy * dy;
            }
        }
    }
    let ang = 0.5 * (2.0 * s[0][1]).atan2(s[0][0] - s[1][1]);
    let mut x = (x0 * ang.cos() + y0 * ang.sin()).normalize();
    if x.dot(right) < 0.0 {
        x = -x;
    }
    let y = z.cross(x);
    let rect_from_rig = DMat3::from_cols(x, y, z).transpose();
    let cells: Vec<(usize, usize)> = row_label.into_iter().zip(col_label).collect();
    Some(build(cams, rect_from_rig, &cells))
}

/// Pairwise (epipolar) rectification of cameras `a` and `b`: x along the baseline a → b,
/// z the mean optical axis made orthogonal to it. Corresponding points share image rows.
pub fn rectify_pair(a: &CalibratedCamera, b: &CalibratedCamera) -> Option<Rectification> {
    let base = centre(b) - centre(a);
    if !(base.length() > 0.0) {
        return None;
    }
    let x = base.normalize();
    let axis = (a.cam_from_rig.rotation().transpose() * DVec3::Z
        + b.cam_from_rig.rotation().transpose() * DVec3::Z)
        .normalize();
    let z = (axis - axis.dot(x) * x).normalize();
    let y = z.cross(x);
    let rect_from_rig = DMat3::from_cols(x, y, z).transpose();
    Some(build(
        &[a.clone(), b.clone()],
        rect_from_rig,
        &[(0, 0), (0, 1)],
    ))
}

impl Rectification {
    /// Rectified pixel of a rig-frame point in camera `k` (`None` behind it).
    pub fn project(&self, k: usize, p_in_rig: [f64; 3]) -> Option<[f64; 2]> {
        let cam = self.cameras.get(k)?;
        let p = from_rows(&self.rect_from_rig)
            * (DVec3::from(p_in_rig) - DVec3::from(cam.centre_in_rig));
        if !(p.z > 0.0) {
            return None;
        }
        Some([
            self.f_px * p.x / p.z + self.cx,
            self.f_px * p.y / p.z + self.cy,
        ])
    }

    /// Rectified pixel of a real (distorted) pixel `q` of camera `k` through its lens.
    pub fn rectify_point(&self, k: usize, lens: &crate::Lens, q: [f64; 2]) -> Option<[f64; 2]> {
        let ray = DVec3::from(lens.unproject(q)?);
        let p = from_rows(&self.cameras.get(k)?.rect_from_cam) * ray;
        if !(p.z > 0.0) {
            return None;
        }
        Some([
            self.f_px * p.x / p.z + self.cx,
            self.f_px * p.y / p.z + self.cy,
        ])
    }

    /// Standard deviation (px) of rectified coordinate `axis` (0 = x, 1 = y) of camera `k` at
    /// real pixel `q` when `q` carries isotropic noise `sigma_px` per coordinate: the noise
    /// mapped through the lens and the rectifying rotation (central differences over
    /// [`NOISE_PROPAGATION_STEP_PX`]).
    pub fn rectified_noise_px(
        &self,
        k: usize,
        lens: &crate::Lens,
        q: [f64; 2],
        sigma_px: f64,
        axis: usize,
    ) -> Option<f64> {
        let h = NOISE_PROPAGATION_STEP_PX;
        let mut g2 = 0.0;
        for d in 0..2 {
            let (mut a, mut b) = (q, q);
            a[d] += h;
            b[d] -= h;
            let g = (self.rectify_point(k, lens, a)?[axis] - self.rectify_point(k, lens, b)?[axis])
                / (2.0 * h);
            g2 += g * g;
        }
        Some(sigma_px * g2.sqrt())
    }

    /// Remap table for camera `k`: for each rectified pixel, the source pixel (NaN where the
    /// lens cannot see it). Row-major `width·height` pairs.
    pub fn remap(&self, k: usize, cam: &CalibratedCamera) -> Vec<[f32; 2]> {
        let Some(rc) = self.cameras.get(k) else {
            return Vec::new();
        };
        let cam_from_rect = from_rows(&rc.rect_from_cam).transpose();
        let (w, h) = (self.width as usize, self.height as usize);
        let mut out = vec![[f32::NAN; 2]; w * h];
        for v in 0..h {
            for u in 0..w {
                let ray = DVec3::new(
                    (u as f64 - self.cx) / self.f_px,
                    (v as f64 - self.cy) / self.f_px,
                    1.0,
                );
                if let Some(q) = cam.lens.project((cam_from_rect * ray).to_array()) {
                    if q[0] >= 0.0
                        && q[1] >= 0.0
                        && q[0] <= cam.width as f64 - 1.0
                        && q[1] <= cam.height as f64 - 1.0
                    {
                        out[v * w + u] = [q[0] as f32, q[1] as f32];
                    }
                }
            }
        }
        out
    }
}

impl Rectification {
    /// The same rectification at 1/`n` of the resolution: what [`box_downsample_u8`] of an
    /// image rectified by `self` shows (focal / n; pixel centres at integers, so
    /// c' = (c + 0.5) / n − 0.5; the size rounded down to whole n×n blocks).
    pub fn downsampled(&self, n: u32) -> Rectification {
        let n = n.max(1);
        let s = 1.0 / n as f64;
        Rectification {
            f_px: self.f_px * s,
            cx: (self.cx + 0.5) * s - 0.5,
            cy: (self.cy + 0.5) * s - 0.5,
            width: self.width / n,
            height: self.height / n,
            ..self.clone()
        }
    }
}

/// Averages `n`×`n` blocks of an interleaved 8-bit image (`channels` samples per pixel);
/// a partial last block column or row is dropped. Returns the image and its size.
pub fn box_downsample_u8(
    src: &[u8],
    width: u32,
    height: u32,
    channels: u32,
    n: u32,
) -> (Vec<u8>, u32, u32) {
    let n = n.max(1) as usize;
    let (w, ch) = (width as usize, channels as usize);
    let (ow, oh) = (width as usize / n, height as usize / n);
    let mut out = vec![0u8; ow * oh * ch];
    let area = (n * n) as u32;
    for y in 0..oh {
        for x in 0..ow {
            for c in 0..ch {
                let mut sum = 0u32;
                for dy in 0..n {
                    let row = (y * n + dy) * w;
                    for dx in 0..n {
                        sum += src[(row + x * n + dx) * ch + c] as u32;
                    }
                }
                out[(y * ow + x) * ch + c] = ((sum + area / 2) / area) as u8;
            }
        }
    }
    (out, ow as u32, oh as u32)
}

/// Applies a remap table to an interleaved 8-bit image (`channels` samples per pixel) with
/// bilinear sampling; unmapped pixels are 0.
pub fn apply_remap_u8(
    src: &[u8],
    src_w: u32,
    src_h: u32,
    channels: u32,
    map: &[[f32; 2]],
) -> Vec<u8> {
    let (sw, sh, ch) = (src_w as usize, src_h as usize, channels as usize);
    let mut out = vec![0u8; map.len() * ch];
    for (i, m) in map.iter().enumerate() {
        if !(m[0].is_finite() && m[1].is_finite()) {
            continue;
        }
        let x0 = (m[0].floor() as usize).min(sw.saturating_sub(2));
        let y0 = (m[1].floor() as usize).min(sh.saturating_sub(2));
        let (fx, fy) = (m[0] - x0 as f32, m[1] - y0 as f32);
        for c in 0..ch {
            let at = |x: usize, y: usize| src[(y * sw + x) * ch + c] as f32;
            let a = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
            let b = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
            out[i * ch + c] = (a * (1.0 - fy) + b * fy).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// Residual disparity across the baseline of one adjacent pair.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PairDisparity {
    pub a: u32,
    pub b: u32,
    /// "row" (vertical disparity measured) or "column" (horizontal).
    pub kind: String,
    pub median_px: f64,
    pub p99_px: f64,
    pub points: usize,
}

/// Median and 99th percentile of |disparity across the baseline| per adjacent pair:
/// row pairs (same row, adjacent columns) measure vertical disparity, column pairs
/// horizontal. Points are projected through the TRUE cameras `truth` to real pixels, then
/// rectified with the calibrated lenses `calibrated` (pass the truth twice for the
/// rectification's own residual).
pub fn disparity_residuals(
    rect: &Rectification,
    truth: &[CalibratedCamera],
    calibrated: &[CalibratedCamera],
    points_in_rig: &[[f64; 3]],
) -> Vec<PairDisparity> {
    let mut out = Vec::new();
    for (i, j, kind, _) in depth::adjacent_pairs(rect) {
        let (a, b) = (&rect.cameras[i], &rect.cameras[j]);
        let mut d: Vec<f64> = points_in_rig
            .iter()
            .filter_map(|&p| {
                let qa = truth[i]
                    .lens
                    .project(truth[i].cam_from_rig.transform(p.into()).to_array())?;
                let qb = truth[j]
                    .lens
                    .project(truth[j].cam_from_rig.transform(p.into()).to_array())?;
                let inside = |q: [f64; 2], c: &CalibratedCamera| {
                    q[0] >= 0.0
                        && q[1] >= 0.0
                        && q[0] <= c.width as f64 - 1.0
                        && q[1] <= c.height as f64 - 1.0
                };
                if !inside(qa, &truth[i]) || !inside(qb, &truth[j]) {
                    return None;
                }
                let ra = rect.rectify_point(i, &calibrated[i].lens, qa)?;
                let rb = rect.rectify_point(j, &calibrated[j].lens, qb)?;
                Some(if kind == "row" {
                    (ra[1] - rb[1]).abs()
                } else {
                    (ra[0] - rb[0]).abs()
                })
            })
            .collect();
        if d.is_empty() {
            continue;
        }
        d.sort_by(f64::total_cmp);
        let pct = |p: f64| d[((p * (d.len() - 1) as f64).round() as usize).min(d.len() - 1)];
        out.push(PairDisparity {
            a: a.id,
            b: b.id,
            kind: kind.to_string(),
            median_px: pct(0.5),
            p99_px: pct(0.99),
            points: d.len(),
        });
    }
    out
}
