//! Disparity of one view against one neighbour: a census + absolute-difference cost sampled
//! along the pair's exact epipolar mapping ([`super::map_pixel`]), aggregated by a box
//! (block matching) or by semi-global matching, winner-take-all with a parabola through the
//! neighbouring levels, and a left-right consistency check against the reverse pair.

use super::{delta, luma, map_pixel, ArrayGeometry, LightField};
use crate::error::{ReconError, Result};
use rayon::prelude::*;

/// Cost aggregation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Box-filtered cost (the fast rung).
    Bm,
    /// Semi-global matching (the accurate rung).
    Sgm,
}

/// The views a view is matched against.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Partners {
    /// The nearest view on each side along the row and the column (at most four).
    Nearest,
    /// Every view on the row and the column ([`super::line_views`]).
    Line,
}

/// Matching options; [`MatchOptions::new`] gives the defaults for a disparity range.
#[derive(Clone, Debug)]
pub struct MatchOptions {
    pub method: Method,
    /// Matching partners of each view.
    pub partners: Partners,
    /// Searched disparity range, pixels per grid step (`min < max`).
    pub d_min: f64,
    pub d_max: f64,
    /// Spacing of the hypotheses in pixels of shift along the pair's baseline.
    pub step_px: f64,
    /// At most this many hypotheses per pair (wide ranges get a coarser spacing).
    pub max_levels: usize,
    /// Census window radius (≤ 3: the signature fits 48 bits).
    pub census_radius: usize,
    /// Weight of the truncated absolute difference beside the census term (both in [0, 1]).
    pub ad_weight: f32,
    /// Truncation of the absolute intensity difference (intensities in [0, 1]).
    pub ad_trunc: f32,
    /// Block-matching window radius.
    pub bm_radius: usize,
    /// Box radius applied to the cost before SGM.
    pub sgm_box_radius: usize,
    /// SGM paths: 4 (rows and columns, both ways) or 8 (plus diagonals).
    pub sgm_paths: usize,
    /// SGM penalty for a change of one level.
    pub p1: f32,
    /// SGM penalty for a larger jump, on a flat intensity.
    pub p2: f32,
    /// P2 falls towards P1 across intensity steps of this size (a possible depth edge).
    pub p2_intensity_scale: f32,
    /// Left-right check tolerance in pixels of shift; `None` disables the check.
    pub lr_tol_px: Option<f64>,
}

/// Sub-pixel spacing of the hypotheses: the equiangular fit interpolates between them, and
/// its bias grows with the spacing (0.1 px leaves 0.055 px on a textured plane, 0.05 px
/// leaves 0.03 px: inside the 0.05-px goal and the 0.07-px BadPix threshold).
pub const DEFAULT_STEP_PX: f64 = 0.05;
/// Memory bound: a 512×512 pair at 192 levels holds two ~200 MB f32 volumes.
pub const DEFAULT_MAX_LEVELS: usize = 192;
/// Half a pixel: the usual one-pixel left-right test at the sub-pixel resolution used here.
pub const DEFAULT_LR_TOL_PX: f64 = 0.5;

impl MatchOptions {
    /// Defaults for a method and a disparity range (pixels per grid step).
    pub fn new(method: Method, d_min: f64, d_max: f64) -> Self {
        MatchOptions {
            method,
            partners: Partners::Nearest,
            d_min,
            d_max,
            step_px: DEFAULT_STEP_PX,
            max_levels: DEFAULT_MAX_LEVELS,
            // 5×5 census: 24 bits, the common choice for SGM on natural images.
            census_radius: 2,
            // Census is blind to the intensity offset inside a window; a small AD term breaks
            // ties on smooth texture.
            ad_weight: 0.3,
            // Beyond 0.1 of the range two samples are simply different (occlusion, specular).
            ad_trunc: 0.1,
            // 7×7 block: enough support for a 24-bit census cost to be unique.
            bm_radius: 3,
            // 3×3: removes single-pixel cost noise without widening edges.
            sgm_box_radius: 1,
            sgm_paths: 8,
            // A census cost per pixel lies in [0, 1.3]; a one-level change (0.1 px) should cost
            // a few per cent of a mismatch, a jump a third of one.
            p1: 0.03,
            p2: 0.35,
            // About 10 grey levels of 255.
            p2_intensity_scale: 0.04,
            lr_tol_px: Some(DEFAULT_LR_TOL_PX),
        }
    }

    fn validate(&self) -> Result<()> {
        if !(self.d_max > self.d_min) || !self.d_min.is_finite() || !self.d_max.is_finite() {
            return Err(ReconError::Config(format!(
                "disparity range [{}, {}]: need finite min < max",
                self.d_min, self.d_max
            )));
        }
        if !(self.step_px > 0.0) || self.max_levels < 3 {
            return Err(ReconError::Config(format!(
                "disparity step {} px / max_levels {}: need step > 0 and ≥ 3 levels",
                self.step_px, self.max_levels
            )));
        }
        if self.census_radius == 0 || self.census_radius > 3 {
            return Err(ReconError::Config(format!(
                "census radius {}: must be 1..=3",
                self.census_radius
            )));
        }
        if self.sgm_paths != 4 && self.sgm_paths != 8 {
            return Err(ReconError::Config(format!(
                "SGM paths {}: must be 4 or 8",
                self.sgm_paths
            )));
        }
        Ok(())
    }

    /// Hypotheses for a pair whose baseline is `baseline` grid steps.
    pub fn levels(&self, baseline: f64) -> Vec<f64> {
        let span_px = (self.d_max - self.d_min) * baseline.max(1e-9);
        let n = ((span_px / self.step_px).ceil() as usize + 1).clamp(3, self.max_levels);
        (0..n)
            .map(|i| self.d_min + (self.d_max - self.d_min) * i as f64 / (n - 1) as f64)
            .collect()
    }
}

/// One view's disparity from one neighbour (NaN = rejected), confidence in [0, 1].
#[derive(Clone, Debug)]
pub struct PairDisparity {
    pub disparity: Vec<f32>,
    pub confidence: Vec<f32>,
    /// In-plane baseline length, grid steps.
    pub baseline: f64,
}

/// Disparity of view `k` of `lf` against view `j`, with the left-right check of the options.
pub fn pair_disparity(
    lf: &LightField,
    k: usize,
    j: usize,
    opts: &MatchOptions,
) -> Result<PairDisparity> {
    opts.validate()?;
    let (w, h) = (lf.width() as usize, lf.height() as usize);
    let g = &lf.geometry;
    let (ck, cj) = (lf.views[k].centre, lf.views[j].centre);
    let dkj = delta(ck, cj);
    let baseline = dkj[0].hypot(dkj[1]);
    if !(baseline > 1e-6) {
        return Err(ReconError::Config(format!(
            "views {} and {}: same centre, no baseline",
            lf.views[k].id, lf.views[j].id
        )));
    }
    let levels = opts.levels(baseline);
    let (ik, ij) = (luma(&lf.views[k].rgb), luma(&lf.views[j].rgb));
    let (mut disp, mut conf) = raw_disparity(&ik, &ij, w, h, g, dkj, &levels, opts);
    if let Some(tol) = opts.lr_tol_px {
        let djk = delta(cj, ck);
        let (back, _) = raw_disparity(&ij, &ik, w, h, g, djk, &levels, opts);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let d = disp[i];
                if !d.is_finite() {
                    continue;
                }
                let ok =
                    map_pixel(g, x as f64, y as f64, d as f64, dkj).is_some_and(|(xj, yj, dj)| {
                        let (xr, yr) = (xj.round(), yj.round());
                        if xr < 0.0 || yr < 0.0 || xr > (w - 1) as f64 || yr > (h - 1) as f64 {
                            return false;
                        }
                        let b = back[yr as usize * w + xr as usize];
                        b.is_finite() && ((dj - b as f64).abs() * baseline) <= tol
                    });
                if !ok {
                    disp[i] = f32::NAN;
                    conf[i] = 0.0;
                }
            }
        }
    }
    Ok(PairDisparity {
        disparity: disp,
        confidence: conf,
        baseline,
    })
}

/// Catmull-Rom weights of the 4 taps around a sample at fraction `t` ∈ [0, 1).
#[inline]
fn catmull_rom(t: f32) -> [f32; 4] {
    let (t2, t3) = (t * t, t * t * t);
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

/// Bicubic (Catmull-Rom) sample, edges clamped; `None` outside `[0, w−1]×[0, h−1]`. The
/// matcher warps with it, not bilinearly: a bilinear warp blurs by an amount that depends on
/// the sub-pixel fraction, which pulls the cost minimum towards whole-pixel shifts.
#[inline]
fn bicubic(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> Option<f32> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (wx, wy) = (
        catmull_rom((x - x0 as f64) as f32),
        catmull_rom((y - y0 as f64) as f32),
    );
    let mut acc = 0.0f32;
    for (j, wyj) in wy.iter().enumerate() {
        let yy = (y0 - 1 + j as i64).clamp(0, h as i64 - 1) as usize;
        let row = &img[yy * w..(yy + 1) * w];
        let mut r = 0.0f32;
        for (i, wxi) in wx.iter().enumerate() {
            let xx = (x0 - 1 + i as i64).clamp(0, w as i64 - 1) as usize;
            r += wxi * row[xx];
        }
        acc += wyj * r;
    }
    Some(acc)
}

/// Census signature of a row-major image at every pixel (bit set where the neighbour is
/// darker than the centre); `None` where the window leaves the image or a sample is missing.
fn census_at(img: &[f32], w: usize, h: usize, r: usize, x: usize, y: usize) -> Option<u64> {
    if x < r || y < r || x + r >= w || y + r >= h {
        return None;
    }
    let c = img[y * w + x];
    if !c.is_finite() {
        return None;
    }
    let mut bits = 0u64;
    for yy in y - r..=y + r {
        for xx in x - r..=x + r {
            if xx == x && yy == y {
                continue;
            }
            let v = img[yy * w + xx];
            if !v.is_finite() {
                return None;
            }
            bits = (bits << 1) | u64::from(v < c);
        }
    }
    Some(bits)
}

/// Cost of a missing sample (outside the neighbour's image): the worst a real match can cost,
/// so any visible hypothesis wins.
fn missing_cost(opts: &MatchOptions) -> f32 {
    1.0 + opts.ad_weight
}

/// Matching cost volume, pixel-major (`cost[p·L + l]`), and per level whether the sample was
/// inside the neighbour.
#[allow(clippy::too_many_arguments)]
fn cost_volume(
    iref: &[f32],
    iother: &[f32],
    w: usize,
    h: usize,
    g: &ArrayGeometry,
    dlt: [f64; 3],
    levels: &[f64],
    opts: &MatchOptions,
) -> Vec<f32> {
    let r = opts.census_radius;
    let bits = ((2 * r + 1) * (2 * r + 1) - 1) as f32;
    let miss = missing_cost(opts);
    let census_ref: Vec<Option<u64>> = (0..w * h)
        .into_par_iter()
        .map(|i| census_at(iref, w, h, r, i % w, i / w))
        .collect();
    let nl = levels.len();
    let per_level: Vec<Vec<f32>> = levels
        .par_iter()
        .map(|&d| {
            let mut warped = vec![f32::NAN; w * h];
            for y in 0..h {
                for x in 0..w {
                    if let Some((xo, yo, _)) = map_pixel(g, x as f64, y as f64, d, dlt) {
                        if let Some(v) = bicubic(iother, w, h, xo, yo) {
                            warped[y * w + x] = v;
                        }
                    }
                }
            }
            let mut cost = vec![miss; w * h];
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let v = warped[i];
                    if !v.is_finite() {
                        continue;
                    }
                    let ad = (v - iref[i]).abs().min(opts.ad_trunc) / opts.ad_trunc;
                    let cen = match (census_ref[i], census_at(&warped, w, h, r, x, y)) {
                        (Some(a), Some(b)) => (a ^ b).count_ones() as f32 / bits,
                        // At the border the census window is cut: rely on the AD term alone.
                        _ => ad,
                    };
                    cost[i] = cen + opts.ad_weight * ad;
                }
            }
            cost
        })
        .collect();
    let mut out = vec![0.0f32; w * h * nl];
    out.par_chunks_mut(nl).enumerate().for_each(|(p, c)| {
        for (l, v) in c.iter_mut().enumerate() {
            *v = per_level[l][p];
        }
    });
    out
}

/// Box mean of a pixel-major volume over a (2r+1)² window (clamped at the borders).
fn box_filter(vol: &[f32], w: usize, h: usize, nl: usize, r: usize) -> Vec<f32> {
    if r == 0 {
        return vol.to_vec();
    }
    // Horizontal pass, then vertical; each a running sum per level.
    let mut tmp = vec![0.0f32; vol.len()];
    tmp.par_chunks_mut(w * nl).enumerate().for_each(|(y, row)| {
        let src = &vol[y * w * nl..(y + 1) * w * nl];
        let mut acc = vec![0.0f32; nl];
        let mut cnt = 0usize;
        for x in 0..=r.min(w - 1) {
            for l in 0..nl {
                acc[l] += src[x * nl + l];
            }
            cnt += 1;
        }
        for x in 0..w {
            for l in 0..nl {
                row[x * nl + l] = acc[l] / cnt as f32;
            }
            if x + r + 1 < w {
                for l in 0..nl {
                    acc[l] += src[(x + r + 1) * nl + l];
                }
                cnt += 1;
            }
            if x >= r {
                for l in 0..nl {
                    acc[l] -= src[(x - r) * nl + l];
                }
                cnt -= 1;
            }
        }
    });
    let mut out = vec![0.0f32; vol.len()];
    let stride = w * nl;
    // Vertical pass: columns of pixels, in parallel over chunks of the row width.
    out.par_chunks_mut(stride).enumerate().for_each(|(y, row)| {
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
        let inv = 1.0 / (y1 - y0 + 1) as f32;
        for yy in y0..=y1 {
            let src = &tmp[yy * stride..(yy + 1) * stride];
            for (o, s) in row.iter_mut().zip(src) {
                *o += s;
            }
        }
        for o in row.iter_mut() {
            *o *= inv;
        }
    });
    out
}

/// One SGM path update: `lcur = c + min(lprev, lprev±1 + P1, min(lprev) + P2) − min(lprev)`.
#[inline]
fn sgm_step(c: &[f32], lprev: Option<&[f32]>, p1: f32, p2: f32, lcur: &mut [f32]) {
    let Some(lp) = lprev else {
        lcur.copy_from_slice(c);
        return;
    };
    let nl = c.len();
    let m = lp.iter().copied().fold(f32::INFINITY, f32::min);
    let jump = m + p2;
    for l in 0..nl {
        let mut best = lp[l];
        if l > 0 {
            best = best.min(lp[l - 1] + p1);
        }
        if l + 1 < nl {
            best = best.min(lp[l + 1] + p1);
        }
        lcur[l] = c[l] + best.min(jump) - m;
    }
}

/// Sum over the SGM paths of the path costs, pixel-major.
fn sgm_aggregate(
    cost: &[f32],
    img: &[f32],
    w: usize,
    h: usize,
    nl: usize,
    opts: &MatchOptions,
) -> Vec<f32> {
    let p2_at = |a: f32, b: f32| {
        let e = (-(a - b).abs() / opts.p2_intensity_scale).exp();
        opts.p1 + (opts.p2 - opts.p1) * e
    };
    let mut dirs: Vec<(i64, i64)> = vec![(1, 0), (-1, 0), (0, 1), (0, -1)];
    if opts.sgm_paths == 8 {
        dirs.extend([(1, 1), (-1, 1), (1, -1), (-1, -1)]);
    }
    let stride = w * nl;
    let mut sum = vec![0.0f32; cost.len()];
    for (dx, dy) in dirs {
        if dy == 0 {
            sum.par_chunks_mut(stride)
                .enumerate()
                .for_each(|(y, srow)| {
                    let mut prev = vec![0.0f32; nl];
                    let mut cur = vec![0.0f32; nl];
                    let xs: Vec<usize> = if dx > 0 {
                        (0..w).collect()
                    } else {
                        (0..w).rev().collect()
                    };
                    for (n, &x) in xs.iter().enumerate() {
                        let p = y * w + x;
                        let c = &cost[p * nl..(p + 1) * nl];
                        if n == 0 {
                            sgm_step(c, None, 0.0, 0.0, &mut cur);
                        } else {
                            let xp = (x as i64 - dx) as usize;
                            let p2 = p2_at(img[p], img[y * w + xp]);
                            sgm_step(c, Some(&prev), opts.p1, p2, &mut cur);
                        }
                        for (s, v) in srow[x * nl..(x + 1) * nl].iter_mut().zip(&cur) {
                            *s += v;
                        }
                        std::mem::swap(&mut prev, &mut cur);
                    }
                });
        } else {
            let mut prev = vec![0.0f32; stride];
            let mut cur = vec![0.0f32; stride];
            let ys: Vec<usize> = if dy > 0 {
                (0..h).collect()
            } else {
                (0..h).rev().collect()
            };
            for (n, &y) in ys.iter().enumerate() {
                let yp = (y as i64 - dy) as usize;
                let srow = &mut sum[y * stride..(y + 1) * stride];
                cur.par_chunks_mut(nl)
                    .zip(srow.par_chunks_mut(nl))
                    .enumerate()
                    .for_each(|(x, (lc, s))| {
                        let p = y * w + x;
                        let c = &cost[p * nl..(p + 1) * nl];
                        let xp = x as i64 - dx;
                        if n == 0 || xp < 0 || xp >= w as i64 {
                            sgm_step(c, None, 0.0, 0.0, lc);
                        } else {
                            let xp = xp as usize;
                            let p2 = p2_at(img[p], img[yp * w + xp]);
                            sgm_step(c, Some(&prev[xp * nl..(xp + 1) * nl]), opts.p1, p2, lc);
                        }
                        for (a, v) in s.iter_mut().zip(lc.iter()) {
                            *a += v;
                        }
                    });
                std::mem::swap(&mut prev, &mut cur);
            }
        }
    }
    sum
}

/// Winner-take-all with an equiangular fit through the neighbouring levels; confidence from the
/// margin to the best hypothesis outside the winner's ±1 levels. A winner whose match falls
/// outside the neighbour's image is rejected.
#[allow(clippy::too_many_arguments)]
fn winner(
    agg: &[f32],
    w: usize,
    h: usize,
    g: &ArrayGeometry,
    dlt: [f64; 3],
    levels: &[f64],
) -> (Vec<f32>, Vec<f32>) {
    let nl = levels.len();
    let step = (levels[nl - 1] - levels[0]) / (nl - 1) as f64;
    let out: Vec<(f32, f32)> = (0..w * h)
        .into_par_iter()
        .map(|p| {
            let c = &agg[p * nl..(p + 1) * nl];
            let (mut lb, mut cb) = (0usize, f32::INFINITY);
            for (l, &v) in c.iter().enumerate() {
                if v < cb {
                    cb = v;
                    lb = l;
                }
            }
            let second = c
                .iter()
                .enumerate()
                .filter(|(l, _)| l.abs_diff(lb) > 1)
                .map(|(_, &v)| v)
                .fold(f32::INFINITY, f32::min);
            let mut d = levels[lb];
            if lb > 0 && lb + 1 < nl {
                // Equiangular (V) fit: census and AD costs grow like |shift| near the minimum,
                // where a parabola is biased towards the nearest level.
                let (a, b, c0) = (c[lb - 1] as f64, c[lb + 1] as f64, cb as f64);
                let den = (a - c0).max(b - c0);
                if den > 1e-12 {
                    d += step * (0.5 * (a - b) / den).clamp(-0.5, 0.5);
                }
            }
            let (x, y) = ((p % w) as f64, (p / w) as f64);
            let inside = map_pixel(g, x, y, d, dlt).is_some_and(|(xo, yo, _)| {
                xo >= 0.0 && yo >= 0.0 && xo <= (w - 1) as f64 && yo <= (h - 1) as f64
            });
            if !inside {
                return (f32::NAN, 0.0);
            }
            let conf = if second.is_finite() && second > 0.0 {
                (1.0 - cb / second).clamp(0.0, 1.0)
            } else {
                0.0
            };
            (d as f32, conf)
        })
        .collect();
    out.into_iter().unzip()
}

/// Disparity of `iref` against `iother` (offset `dlt`) without the left-right check.
#[allow(clippy::too_many_arguments)]
fn raw_disparity(
    iref: &[f32],
    iother: &[f32],
    w: usize,
    h: usize,
    g: &ArrayGeometry,
    dlt: [f64; 3],
    levels: &[f64],
    opts: &MatchOptions,
) -> (Vec<f32>, Vec<f32>) {
    let nl = levels.len();
    let cost = cost_volume(iref, iother, w, h, g, dlt, levels, opts);
    let agg = match opts.method {
        Method::Bm => box_filter(&cost, w, h, nl, opts.bm_radius),
        Method::Sgm => {
            let c = box_filter(&cost, w, h, nl, opts.sgm_box_radius);
            drop(cost);
            sgm_aggregate(&c, iref, w, h, nl, opts)
        }
    };
    winner(&agg, w, h, g, dlt, levels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightfield::{LfView, LightField};
    use parallax_core::ImageF32;

    /// A band-limited random texture: a sum of seeded sinusoids, so shifted views sample it
    /// exactly at sub-pixel offsets.
    pub(crate) fn texture(seed: u64) -> impl Fn(f64, f64) -> f32 {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let waves: Vec<[f64; 4]> = (0..24)
            .map(|_| {
                let f = 0.05 + 0.35 * next();
                let a = next() * std::f64::consts::TAU;
                [
                    f * a.cos(),
                    f * a.sin(),
                    next() * std::f64::consts::TAU,
                    0.5 + next(),
                ]
            })
            .collect();
        let norm: f64 = waves.iter().map(|w| w[3]).sum();
        move |x, y| {
            let v: f64 = waves
                .iter()
                .map(|w| w[3] * (w[0] * x + w[1] * y + w[2]).sin())
                .sum();
            (0.5 + 0.45 * v / norm) as f32
        }
    }

    fn plane_pair(d_true: f64) -> LightField {
        let (w, h) = (96u32, 64u32);
        let tex = texture(7);
        let view = |dx: f64, id: u32| {
            let mut img = ImageF32::new(w, h, 3);
            for y in 0..h {
                for x in 0..w {
                    // View at +dx grid steps sees the plane shifted by −dx·d.
                    let v = tex(x as f64 + dx * d_true, y as f64);
                    let i = ((y * w + x) * 3) as usize;
                    img.data[i..i + 3].copy_from_slice(&[v, v, v]);
                }
            }
            LfView {
                id,
                centre: [dx, 0.0, 0.0],
                rgb: img,
            }
        };
        let geometry = ArrayGeometry {
            inv_f_px: 0.0,
            cx: 47.5,
            cy: 31.5,
            pitch_m: None,
        };
        LightField::new(geometry, vec![view(0.0, 0), view(1.0, 1)]).unwrap()
    }

    /// Sub-pixel accuracy the issue asks of a textured fronto-parallel plane (the default,
    /// SGM rung).
    const PLANE_TOL_PX: f64 = 0.05;
    /// The block-matching rung has no path smoothing: its worst pixel on this plane is
    /// 0.052 px (median 0.008); a 10 % margin over the SGM goal.
    const PLANE_TOL_BM_PX: f64 = 0.055;

    #[test]
    fn fronto_parallel_plane_is_exact_to_five_hundredths() {
        let d_true = 2.37;
        let lf = plane_pair(d_true);
        for method in [Method::Sgm, Method::Bm] {
            let opts = MatchOptions::new(method, 0.0, 5.0);
            let pd = pair_disparity(&lf, 0, 1, &opts).unwrap();
            let (w, h) = (96usize, 64usize);
            let mut errs = Vec::new();
            let mut rejected = 0usize;
            // Interior: away from the census/box windows and the columns the shift uncovers.
            for y in 6..h - 6 {
                for x in 6..w - 10 {
                    let d = pd.disparity[y * w + x];
                    if d.is_finite() {
                        errs.push((d as f64 - d_true).abs());
                    } else {
                        rejected += 1;
                    }
                }
            }
            errs.sort_by(f64::total_cmp);
            let worst = errs.last().copied().unwrap_or(f64::NAN);
            let median = errs[errs.len() / 2];
            let tol = if method == Method::Sgm {
                PLANE_TOL_PX
            } else {
                PLANE_TOL_BM_PX
            };
            assert!(
                worst <= tol && rejected == 0,
                "{method:?}: median |d−{d_true}|={median:.4} max={worst:.4} tol={tol} rejected={rejected}"
            );
        }
    }

    #[test]
    fn lr_check_rejects_the_occluded_strip() {
        // A near square in front of a far plane: the background strip the square hides in the
        // right view has no match there and must be rejected (or at least not take the square's).
        let (w, h) = (96u32, 64u32);
        let (far, near) = (1.0, 4.0);
        let (bg, fg) = (texture(3), texture(11));
        let in_sq = |x: f64, y: f64| (40.0..64.0).contains(&x) && (20.0..44.0).contains(&y);
        let view = |dx: f64, id: u32| {
            let mut img = ImageF32::new(w, h, 3);
            for y in 0..h {
                for x in 0..w {
                    let (xf, yf) = (x as f64 + dx * near, y as f64);
                    let v = if in_sq(xf, yf) {
                        fg(xf, yf)
                    } else {
                        bg(x as f64 + dx * far, yf)
                    };
                    let i = ((y * w + x) * 3) as usize;
                    img.data[i..i + 3].copy_from_slice(&[v, v, v]);
                }
            }
            LfView {
                id,
                centre: [dx, 0.0, 0.0],
                rgb: img,
            }
        };
        let geometry = ArrayGeometry {
            inv_f_px: 0.0,
            cx: 47.5,
            cy: 31.5,
            pitch_m: None,
        };
        let lf = LightField::new(geometry, vec![view(0.0, 0), view(1.0, 1)]).unwrap();
        let opts = MatchOptions::new(Method::Sgm, 0.0, 6.0);
        let pd = pair_disparity(&lf, 0, 1, &opts).unwrap();
        // Background pixels just left of the square are hidden in view 1 (shift 4 vs 1 → 3 px:
        // x = 37..39). The window costs fatten the square by one pixel (x = 39 takes its
        // disparity in both views, so no left-right test can see it); the rest of the strip
        // must not keep a wrong disparity.
        let mut wrong_accepted = 0;
        for y in 24..40 {
            for x in 37..39 {
                let d = pd.disparity[y * 96 + x];
                if d.is_finite() && (d as f64 - far).abs() > 0.5 {
                    wrong_accepted += 1;
                }
            }
        }
        assert_eq!(
            wrong_accepted, 0,
            "occluded background accepted with a wrong disparity"
        );
        // Visible pixels keep their disparity.
        let d = pd.disparity[30 * 96 + 50] as f64;
        assert!((d - near).abs() < 0.1, "square: {d} vs {near}");
        let d = pd.disparity[10 * 96 + 20] as f64;
        assert!((d - far).abs() < 0.1, "background: {d} vs {far}");
    }

    #[test]
    fn bad_options_are_refused() {
        let lf = plane_pair(1.0);
        let mut o = MatchOptions::new(Method::Bm, 2.0, 1.0);
        assert!(pair_disparity(&lf, 0, 1, &o).is_err());
        o = MatchOptions::new(Method::Sgm, 0.0, 1.0);
        o.sgm_paths = 5;
        assert!(pair_disparity(&lf, 0, 1, &o).is_err());
    }
}
