//! Kalibr AprilGrid detection (tag36h11, 2-cell black border).
//!
//! Local-contrast threshold (biased towards light, so that a tag and the small crossing square
//! that touches its corner split apart) → 4-connected dark components → convex hull → quad →
//! the four sides refined to sub-pixel edge lines → decoding of the 6×6 data cells through the
//! quad's homography for each of the 4 rotations, nearest tag36h11 code within Hamming 2 →
//! corners as edge-line intersections; corners shared with a crossing square are X-junctions
//! and get the chessboard's saddle refinement, which is immune to the slight bending of the
//! tag's sides under lens distortion.
//!
//! Tag geometry (see `target/aprilgrid.rs`): in the tag's canonical upright image (cells 0..10,
//! col right, row down) corner k of [`Target::Aprilgrid`] is at canonical (0,0), (10,0),
//! (10,10), (0,10) for k = 0..3; a camera on the printed side sees the canonical image
//! unmirrored, so k runs clockwise on screen.

use super::saddle::SaddleFit;
use super::{
    check_size, target_name, DetectError, Detector, GrayImage, Observation, PointObservation,
};
use crate::target::{Target, TAG36H11_CODES};
use std::collections::HashMap;

/// The AprilGrid detector.
#[derive(Clone, Debug, Default)]
pub struct AprilgridDetector {}

/// Smoothing before thresholding and edge search (px): denoises without merging cells.
const SMOOTH_SIGMA_PX: f64 = 0.8;
/// Threshold tiles (px) and the neighbourhood (tiles each side) whose min/max set the
/// threshold: 8·(2·3+1) = 56 px spans a tag's 2-cell border at up to ~140 px tags.
const TILE_PX: usize = 8;
const TILE_NEIGHBOURS: usize = 3;
/// Regions whose local max − min is below this fraction of the image range are flat (not
/// classified dark).
const MIN_LOCAL_CONTRAST_FRAC: f32 = 0.1;
/// Threshold sits this fraction of the local contrast below mid-grey, so the mid-grey
/// touching point of a tag corner and its crossing square counts as light.
const THRESHOLD_BIAS_FRAC: f32 = 0.1;
/// Smallest dark component considered a tag (px): a 10-cell tag below ~12 px across cannot
/// be decoded.
const MIN_COMPONENT_PX: usize = 40;
/// A quad must cover this fraction of its component's hull (rejects blobs and L-shapes).
const MIN_QUAD_FILL: f64 = 0.85;
/// Edge search half-width as a fraction of the tag side (one cell), bounded in px.
const EDGE_SEARCH_FRAC: f64 = 0.1;
const EDGE_SEARCH_MIN_PX: f64 = 1.5;
const EDGE_SEARCH_MAX_PX: f64 = 6.0;
/// Edge points scatter about their fitted side by less than this (px) on a real tag side
/// (noise and a fisheye's bending are ~0.1–0.3 px); a quad that took in a neighbouring
/// square or a wrong outline scatters by pixels.
const MAX_EDGE_RMS_PX: f64 = 0.6;
/// Edge samples avoid this fraction of each side near the corners (corner rounding).
const EDGE_END_MARGIN: f64 = 0.12;
/// Largest accepted Hamming distance to a tag36h11 code (the family's minimum distance is
/// 11, so 2 errors never confuse two tags).
const MAX_HAMMING: u32 = 2;
/// Bits must be separated by at least this fraction of the image range (black vs white).
const MIN_BIT_CONTRAST_FRAC: f32 = 0.1;
/// Saddle refinement of an X-corner may move it at most this far from the line estimate
/// (px); further means it locked onto something else.
const SADDLE_MAX_SHIFT_PX: f64 = 1.0;
/// Saddle window as a fraction of the gap width (the X-junction's extent).
const SADDLE_WINDOW_FRAC: f64 = 0.6;

impl Detector for AprilgridDetector {
    fn detect(
        &self,
        image: &GrayImage,
        target: &Target,
    ) -> Result<Option<Observation>, DetectError> {
        let Target::Aprilgrid {
            tag_rows,
            tag_cols,
            spacing_ratio,
            first_id,
            ..
        } = *target
        else {
            return Err(DetectError::WrongTarget {
                detector: "aprilgrid",
                target: target_name(target),
            });
        };
        check_size(image)?;
        let s = image.gaussian(SMOOTH_SIGMA_PX);
        let (lo, hi) = s.min_max();
        let range = hi - lo;
        if !(range > 0.0) {
            return Ok(None);
        }
        let dark = erode(&threshold(&s, range), s.width as usize, s.height as usize);
        let ntags = (tag_rows * tag_cols) as usize;
        // tag index → (hamming, corners k = 0..3)
        let mut found: HashMap<usize, (u32, [[f64; 2]; 4])> = HashMap::new();
        for comp in components(&dark, s.width as usize, s.height as usize) {
            let Some(quad) = quad_from_component(&comp, s.width as usize) else {
                continue;
            };
            let Some((code, rot, ham)) = decode(&s, &quad, range) else {
                continue;
            };
            let Some(quad) = refine_quad(&s, quad) else {
                continue;
            };
            let Some(tag) = code.checked_sub(first_id as usize).filter(|&t| t < ntags) else {
                continue;
            };
            let corners: [[f64; 2]; 4] = std::array::from_fn(|k| quad[(k + rot) % 4]);
            if found.get(&tag).is_none_or(|(h, _)| ham < *h) {
                found.insert(tag, (ham, corners));
            }
        }
        if found.is_empty() {
            return Ok(None);
        }
        let mut fits: HashMap<u32, SaddleFit> = HashMap::new();
        let mut points = Vec::new();
        for (&tag, (_, corners)) in &found {
            let (r, c) = (
                (tag as u32 / tag_cols) as i32,
                (tag as u32 % tag_cols) as i32,
            );
            let side = (0..4)
                .map(|k| dist(corners[k], corners[(k + 1) % 4]))
                .fold(f64::INFINITY, f64::min);
            for (k, &q) in corners.iter().enumerate() {
                let crossing = match k {
                    0 => (c, r - 1),
                    1 => (c - 1, r - 1),
                    2 => (c - 1, r),
                    _ => (c, r),
                };
                let has_crossing = crossing.0 >= 0
                    && crossing.1 >= 0
                    && crossing.0 < tag_cols as i32 - 1
                    && crossing.1 < tag_rows as i32 - 1;
                let mut q = q;
                if has_crossing {
                    let gap_px = spacing_ratio * side;
                    let rad = (SADDLE_WINDOW_FRAC * gap_px).clamp(1.5, 6.0);
                    let key = (rad * 4.0).round() as u32;
                    let fit = fits
                        .entry(key)
                        .or_insert_with(|| SaddleFit::new(key as f64 / 4.0));
                    if let Some(qs) = fit.refine(&s, q, key as f64 / 4.0) {
                        if dist(qs, q) <= SADDLE_MAX_SHIFT_PX {
                            q = qs;
                        }
                    }
                }
                points.push(PointObservation { id: tag * 4 + k, q });
            }
        }
        points.sort_by_key(|p| p.id);
        Ok(Some(Observation {
            points,
            anchored: true,
        }))
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Dark mask from tile-local min/max.
fn threshold(s: &GrayImage, range: f32) -> Vec<bool> {
    let (w, h) = (s.width as usize, s.height as usize);
    let (tw, th) = (w.div_ceil(TILE_PX), h.div_ceil(TILE_PX));
    let mut tmin = vec![f32::INFINITY; tw * th];
    let mut tmax = vec![f32::NEG_INFINITY; tw * th];
    for y in 0..h {
        for x in 0..w {
            let t = (y / TILE_PX) * tw + x / TILE_PX;
            let v = s.data[y * w + x];
            tmin[t] = tmin[t].min(v);
            tmax[t] = tmax[t].max(v);
        }
    }
    let n = TILE_NEIGHBOURS as isize;
    let mut lmin = vec![0.0f32; tw * th];
    let mut lmax = vec![0.0f32; tw * th];
    for ty in 0..th as isize {
        for tx in 0..tw as isize {
            let (mut a, mut b) = (f32::INFINITY, f32::NEG_INFINITY);
            for yy in (ty - n).max(0)..=(ty + n).min(th as isize - 1) {
                for xx in (tx - n).max(0)..=(tx + n).min(tw as isize - 1) {
                    let t = yy as usize * tw + xx as usize;
                    a = a.min(tmin[t]);
                    b = b.max(tmax[t]);
                }
            }
            lmin[ty as usize * tw + tx as usize] = a;
            lmax[ty as usize * tw + tx as usize] = b;
        }
    }
    let min_contrast = MIN_LOCAL_CONTRAST_FRAC * range;
    let mut dark = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let t = (y / TILE_PX) * tw + x / TILE_PX;
            let c = lmax[t] - lmin[t];
            if c < min_contrast {
                continue;
            }
            let thr = 0.5 * (lmax[t] + lmin[t]) - THRESHOLD_BIAS_FRAC * c;
            dark[y * w + x] = s.data[y * w + x] < thr;
        }
    }
    dark
}

/// One-pixel erosion (4-neighbourhood): cuts the thin neck where a tag's corner touches its
/// crossing square, which the threshold bias alone does not always open under blur. Tag
/// borders (2 cells) and crossing squares (3 cells) survive; the edge search starts from the
/// shrunken outline and looks outward.
fn erode(dark: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut out = vec![false; w * h];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w - 1 {
            let i = y * w + x;
            out[i] = dark[i] && dark[i - 1] && dark[i + 1] && dark[i - w] && dark[i + w];
        }
    }
    out
}

/// 4-connected dark components (pixel indices), at least `MIN_COMPONENT_PX` large and not
/// touching the image border (a cut tag cannot be decoded reliably).
fn components(dark: &[bool], w: usize, h: usize) -> Vec<Vec<usize>> {
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !dark[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut comp = Vec::new();
        let mut touches = false;
        while let Some(i) = stack.pop() {
            comp.push(i);
            let (x, y) = (i % w, i / w);
            if x == 0 || y == 0 || x == w - 1 || y == h - 1 {
                touches = true;
                continue;
            }
            for j in [i - 1, i + 1, i - w, i + w] {
                if dark[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        // Huge components are background, not tags.
        if !touches && comp.len() >= MIN_COMPONENT_PX && comp.len() < w * h / 4 {
            out.push(comp);
        }
    }
    out
}

fn cross3(o: [i64; 2], a: [i64; 2], b: [i64; 2]) -> i64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Convex hull (Andrew's monotone chain), counter-clockwise in maths orientation.
fn hull(mut p: Vec<[i64; 2]>) -> Vec<[i64; 2]> {
    p.sort_unstable();
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let mut lower: Vec<[i64; 2]> = Vec::new();
    for &q in &p {
        while lower.len() >= 2 && cross3(lower[lower.len() - 2], lower[lower.len() - 1], q) <= 0 {
            lower.pop();
        }
        lower.push(q);
    }
    let mut upper: Vec<[i64; 2]> = Vec::new();
    for &q in p.iter().rev() {
        while upper.len() >= 2 && cross3(upper[upper.len() - 2], upper[upper.len() - 1], q) <= 0 {
            upper.pop();
        }
        upper.push(q);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

fn poly_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    0.5 * (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum::<f64>()
}

/// A quad (clockwise on screen: positive shoelace area in image coordinates) approximating the
/// component's outline.
fn quad_from_component(comp: &[usize], w: usize) -> Option<[[f64; 2]; 4]> {
    let set: std::collections::HashSet<usize> = comp.iter().copied().collect();
    let boundary: Vec<[i64; 2]> = comp
        .iter()
        .filter(|&&i| {
            [i - 1, i + 1, i - w, i + w]
                .iter()
                .any(|j| !set.contains(j))
        })
        .map(|&i| [(i % w) as i64, (i / w) as i64])
        .collect();
    let hp: Vec<[f64; 2]> = hull(boundary)
        .into_iter()
        .map(|q| [q[0] as f64, q[1] as f64])
        .collect();
    if hp.len() < 4 {
        return None;
    }
    let n = hp.len();
    let (mut a, mut b, mut best) = (0, 0, -1.0);
    for i in 0..n {
        for j in i + 1..n {
            let d = dist(hp[i], hp[j]);
            if d > best {
                (a, b, best) = (i, j, d);
            }
        }
    }
    let line_dist = |q: [f64; 2]| {
        let (p0, p1) = (hp[a], hp[b]);
        ((p1[0] - p0[0]) * (q[1] - p0[1]) - (p1[1] - p0[1]) * (q[0] - p0[0])) / best
    };
    // Farthest points on each side of the diagonal a–b (hull order keeps them between).
    let c =
        (a + 1..b).max_by(|&x, &y| line_dist(hp[x]).abs().total_cmp(&line_dist(hp[y]).abs()))?;
    let d = (b + 1..n)
        .chain(0..a)
        .max_by(|&x, &y| line_dist(hp[x]).abs().total_cmp(&line_dist(hp[y]).abs()))?;
    let mut quad = [hp[a], hp[c], hp[b], hp[d]];
    let qa = poly_area(&quad);
    let ha = poly_area(&hp);
    if !(qa.abs() >= MIN_QUAD_FILL * ha.abs()) || qa.abs() < MIN_COMPONENT_PX as f64 {
        return None;
    }
    if qa < 0.0 {
        quad.swap(1, 3);
    }
    Some(quad)
}

/// Fits each side to sub-pixel edge points and intersects adjacent sides.
fn refine_quad(s: &GrayImage, quad: [[f64; 2]; 4]) -> Option<[[f64; 2]; 4]> {
    let centre = [
        quad.iter().map(|q| q[0]).sum::<f64>() / 4.0,
        quad.iter().map(|q| q[1]).sum::<f64>() / 4.0,
    ];
    let mut lines = [([0.0f64; 2], [0.0f64; 2]); 4];
    for k in 0..4 {
        let (a, b) = (quad[k], quad[(k + 1) % 4]);
        let len = dist(a, b);
        if len < 4.0 {
            return None;
        }
        let t = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
        let mut nrm = [-t[1], t[0]];
        let side_mid = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])];
        if (side_mid[0] - centre[0]) * nrm[0] + (side_mid[1] - centre[1]) * nrm[1] < 0.0 {
            nrm = [-nrm[0], -nrm[1]];
        }
        let reach = (EDGE_SEARCH_FRAC * len).clamp(EDGE_SEARCH_MIN_PX, EDGE_SEARCH_MAX_PX);
        // The hull of the thresholded, eroded pixels lies ~2 px inside the edge: centre the search outward.
        let (o_lo, o_hi) = (-reach + 1.0, reach + 2.0);
        let nsamp = ((len / 1.5) as usize).max(6);
        let mut pts = Vec::new();
        for i in 0..nsamp {
            let u = EDGE_END_MARGIN + (1.0 - 2.0 * EDGE_END_MARGIN) * i as f64 / (nsamp - 1) as f64;
            let base = [a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])];
            if let Some(o) = edge_offset(s, base, nrm, o_lo, o_hi) {
                pts.push([base[0] + o * nrm[0], base[1] + o * nrm[1]]);
            }
        }
        if pts.len() < 4 {
            return None;
        }
        let line = fit_line(&pts);
        let (p, d) = line;
        let rms = (pts
            .iter()
            .map(|q| ((q[0] - p[0]) * d[1] - (q[1] - p[1]) * d[0]).powi(2))
            .sum::<f64>()
            / pts.len() as f64)
            .sqrt();
        if rms > MAX_EDGE_RMS_PX {
            return None;
        }
        lines[k] = line;
    }
    let mut out = [[0.0; 2]; 4];
    for k in 0..4 {
        // Corner k lies between side k−1 (ending at k) and side k (starting at k).
        out[k] = intersect(lines[(k + 3) % 4], lines[k])?;
        if dist(out[k], quad[k]) > 0.25 * dist(quad[k], quad[(k + 2) % 4]) {
            return None;
        }
    }
    Some(out)
}

/// Step along the profile (px).
const PROFILE_STEP_PX: f64 = 0.25;

/// Offset along `n` (dark inside → light outside) where the profile rises through its own
/// mid-level (halfway between the dark and light plateaus it spans; the tag-wide levels are
/// biased by shading and blur). A blurred step passes its midpoint at the edge, and there the
/// image's curvature vanishes, so linear interpolation between samples is nearly exact (the
/// derivative's peak is not: it is flat between bilinear samples).
fn edge_offset(s: &GrayImage, base: [f64; 2], n: [f64; 2], lo: f64, hi: f64) -> Option<f64> {
    let m = ((hi - lo) / PROFILE_STEP_PX) as usize + 1;
    let v: Vec<f32> = (0..m)
        .map(|i| {
            let o = lo + i as f64 * PROFILE_STEP_PX;
            s.sample(base[0] + o * n[0], base[1] + o * n[1])
        })
        .collect();
    let (lo_v, hi_v) = v
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let mid = 0.5 * (lo_v + hi_v);
    // The steepest rising crossing of `mid` (noise can add spurious shallow ones).
    let mut best: Option<(f64, f32)> = None;
    for i in 0..m - 1 {
        if v[i] < mid && v[i + 1] >= mid {
            let slope = v[i + 1] - v[i];
            let t = ((mid - v[i]) / slope) as f64;
            if best.is_none_or(|(_, bs)| slope > bs) {
                best = Some((lo + (i as f64 + t) * PROFILE_STEP_PX, slope));
            }
        }
    }
    best.map(|(o, _)| o)
}

/// Total-least-squares line: (point, unit direction).
fn fit_line(p: &[[f64; 2]]) -> ([f64; 2], [f64; 2]) {
    let n = p.len() as f64;
    let c = [
        p.iter().map(|q| q[0]).sum::<f64>() / n,
        p.iter().map(|q| q[1]).sum::<f64>() / n,
    ];
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for q in p {
        let (dx, dy) = (q[0] - c[0], q[1] - c[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let ang = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    (c, [ang.cos(), ang.sin()])
}

fn intersect(l1: ([f64; 2], [f64; 2]), l2: ([f64; 2], [f64; 2])) -> Option<[f64; 2]> {
    let (p, d) = l1;
    let (q, e) = l2;
    let den = d[0] * e[1] - d[1] * e[0];
    if den.abs() < 1e-9 {
        return None;
    }
    let t = ((q[0] - p[0]) * e[1] - (q[1] - p[1]) * e[0]) / den;
    Some([p[0] + t * d[0], p[1] + t * d[1]])
}

/// Homography (row-major 3×3, h22 = 1) mapping `src[i]` to `dst[i]`.
#[allow(clippy::needless_range_loop)] // index loops mirror the maths
pub(crate) fn homography(src: [[f64; 2]; 4], dst: [[f64; 2]; 4]) -> Option<[f64; 9]> {
    let mut a = [[0.0f64; 9]; 8];
    for i in 0..4 {
        let ([x, y], [u, v]) = (src[i], dst[i]);
        a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
        a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
    }
    for col in 0..8 {
        let piv = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        for i in 0..8 {
            if i != col {
                let f = a[i][col] / a[col][col];
                for j in col..9 {
                    a[i][j] -= f * a[col][j];
                }
            }
        }
    }
    let mut h = [0.0; 9];
    for i in 0..8 {
        h[i] = a[i][8] / a[i][i];
    }
    h[8] = 1.0;
    Some(h)
}

pub(crate) fn apply_h(h: &[f64; 9], p: [f64; 2]) -> [f64; 2] {
    let w = h[6] * p[0] + h[7] * p[1] + h[8];
    [
        (h[0] * p[0] + h[1] * p[1] + h[2]) / w,
        (h[3] * p[0] + h[4] * p[1] + h[5]) / w,
    ]
}

/// Canonical cells per tag side (6 data + 2·2 border).
const CELLS: f64 = 10.0;

/// Decodes the quad: (code index, rotation ρ such that corner k = quad[(k + ρ) % 4], Hamming).
fn decode(s: &GrayImage, quad: &[[f64; 2]; 4], range: f32) -> Option<(usize, usize, u32)> {
    let canon = [[0.0, 0.0], [CELLS, 0.0], [CELLS, CELLS], [0.0, CELLS]];
    // The cell reading is rotation-independent; read once with ρ = 0, then rotate the bits.
    let h = homography(canon, *quad)?;
    let cell = |c: f64, r: f64| -> f32 {
        // Mean of a 3×3 pattern inside the cell: robust to a bit of blur and misfit.
        let mut acc = 0.0;
        for dy in [-0.25, 0.0, 0.25] {
            for dx in [-0.25, 0.0, 0.25] {
                let q = apply_h(&h, [c + 0.5 + dx, r + 0.5 + dy]);
                acc += s.sample(q[0], q[1]);
            }
        }
        acc / 9.0
    };
    // Black level: the inner border ring (cells 1 and 8), away from the tag's outer edge.
    let mut black = Vec::new();
    for i in 1..9 {
        for (c, r) in [(i, 1), (i, 8), (1, i), (8, i)] {
            black.push(cell(c as f64, r as f64));
        }
    }
    let mut data = [0.0f32; 36];
    for r in 0..6 {
        for c in 0..6 {
            data[r * 6 + c] = cell(c as f64 + 2.0, r as f64 + 2.0);
        }
    }
    black.sort_by(f32::total_cmp);
    let black_level = black[black.len() / 2];
    let mut sorted = data;
    sorted.sort_by(f32::total_cmp);
    // White level: the brightest data cells (every valid tag36h11 code has white bits).
    let white_level = sorted[30];
    if !(white_level - black_level > MIN_BIT_CONTRAST_FRAC * range) {
        return None;
    }
    let thr = 0.5 * (white_level + black_level);
    let mut best: Option<(usize, usize, u32)> = None;
    for rot in 0..4 {
        // With corner k = quad[(k + ρ) % 4], canonical (c, r) of the tag is read at the cell
        // reached by rotating ρ quarter turns.
        let mut word = 0u64;
        for r in 0..6 {
            for c in 0..6 {
                let (cc, rr) = match rot {
                    0 => (c, r),
                    1 => (5 - r, c),
                    2 => (5 - c, 5 - r),
                    _ => (r, 5 - c),
                };
                if data[rr * 6 + cc] > thr {
                    word |= 1 << (35 - (r * 6 + c));
                }
            }
        }
        for (id, &code) in TAG36H11_CODES.iter().enumerate() {
            let d = (code ^ word).count_ones();
            if d <= MAX_HAMMING && best.is_none_or(|b| d < b.2) {
                best = Some((id, rot, d));
            }
        }
    }
    best
}
