//! Grey images in f32, box downscaling, remapping, Shi–Tomasi features and NCC matching
//! along a rectified baseline: the image side of drift detection.

use parallax_core::ImageU8;

/// Half size of the matched patch (7×7): small enough that 12 cm of baseline changes little
/// of the patch's appearance, large enough for a ~0.05 px sub-pixel peak under 1–2 DN noise.
const PATCH_R: i32 = 3;

/// Half size of the structure-tensor window of the feature score.
const TENSOR_R: i32 = 2;

/// Features are the best score of each cell of this many working pixels, so they spread
/// over the overlap instead of piling on the most textured object.
const FEATURE_CELL_PX: u32 = 16;

/// Smallest eigenvalue of the structure tensor per window pixel (DN²/px²): a gradient of
/// 4 DN/px in both directions, four times what 1 DN sensor noise gives a central difference.
const MIN_EIG_PER_PX: f32 = 16.0;

/// The best NCC must beat the best one more than 2 px away along the baseline by this much:
/// repeated texture (tiles, a fence) would otherwise match the wrong period.
const UNIQUE_MARGIN: f32 = 0.05;

/// Candidate features tried per kept match (some fail to match: occlusion, uniqueness).
const CANDIDATES_PER_MATCH: usize = 3;

/// A single-channel f32 image with a validity mask (pixels the rectification maps).
#[derive(Clone, Debug)]
pub struct GreyF32 {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
    pub valid: Vec<bool>,
}

impl GreyF32 {
    fn at(&self, x: i32, y: i32) -> f32 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Whether the `r`-neighbourhood of (x, y) is inside and valid.
    fn window_ok(&self, x: i32, y: i32, r: i32) -> bool {
        if x - r < 0 || y - r < 0 || x + r >= self.width as i32 || y + r >= self.height as i32 {
            return false;
        }
        (y - r..=y + r).all(|yy| {
            let row = yy as usize * self.width as usize;
            (x - r..=x + r).all(|xx| self.valid[row + xx as usize])
        })
    }
}

/// Mean of each `k`×`k` block (channels averaged): `width / k` × `height / k`.
pub fn box_downscale(img: &ImageU8, k: u32) -> GreyF32 {
    let k = k.max(1);
    let (w, h) = ((img.width / k).max(1), (img.height / k).max(1));
    let ch = img.channels.max(1) as usize;
    let mut data = vec![0.0f32; (w * h) as usize];
    let norm = 1.0 / (k * k * ch as u32) as f32;
    for y in 0..h {
        for x in 0..w {
            let mut s = 0u32;
            for yy in y * k..(y * k + k).min(img.height) {
                let row = (yy * img.width) as usize;
                for xx in x * k..(x * k + k).min(img.width) {
                    let p = (row + xx as usize) * ch;
                    for c in 0..ch {
                        s += img.data[p + c] as u32;
                    }
                }
            }
            data[(y * w + x) as usize] = s as f32 * norm;
        }
    }
    GreyF32 {
        width: w,
        height: h,
        valid: vec![true; data.len()],
        data,
    }
}

/// Bilinear remap of `src` through `map` (source pixel per output pixel, NaN = unmapped).
pub fn remap(src: &GreyF32, map: &[[f32; 2]], width: u32, height: u32) -> GreyF32 {
    let n = (width * height) as usize;
    let mut data = vec![0.0f32; n];
    let mut valid = vec![false; n];
    let (sw, sh) = (src.width as usize, src.height as usize);
    for (i, m) in map.iter().enumerate().take(n) {
        if !(m[0].is_finite() && m[1].is_finite()) || sw < 2 || sh < 2 {
            continue;
        }
        let x0 = (m[0].floor().max(0.0) as usize).min(sw - 2);
        let y0 = (m[1].floor().max(0.0) as usize).min(sh - 2);
        let (fx, fy) = (m[0] - x0 as f32, m[1] - y0 as f32);
        let at = |x: usize, y: usize| src.data[y * sw + x];
        let a = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
        let b = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
        data[i] = a * (1.0 - fy) + b * fy;
        valid[i] = src.valid[y0 * sw + x0]
            && src.valid[y0 * sw + x0 + 1]
            && src.valid[(y0 + 1) * sw + x0]
            && src.valid[(y0 + 1) * sw + x0 + 1];
    }
    GreyF32 {
        width,
        height,
        data,
        valid,
    }
}

/// Shi–Tomasi features: per [`FEATURE_CELL_PX`] cell the pixel with the largest smallest
/// structure-tensor eigenvalue (above [`MIN_EIG_PER_PX`]), strongest first.
pub fn features(img: &GreyF32, margin: i32) -> Vec<(i32, i32, f32)> {
    let (w, h) = (img.width as i32, img.height as i32);
    let cell = FEATURE_CELL_PX as i32;
    let (gw, gh) = ((w + cell - 1) / cell, (h + cell - 1) / cell);
    let mut best: Vec<Option<(i32, i32, f32)>> = vec![None; (gw * gh) as usize];
    let r = TENSOR_R + 1;
    let m = margin.max(r);
    let area = ((2 * TENSOR_R + 1) * (2 * TENSOR_R + 1)) as f32;
    for y in m..h - m {
        for x in m..w - m {
            if !img.window_ok(x, y, r) {
                continue;
            }
            let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
            for yy in y - TENSOR_R..=y + TENSOR_R {
                for xx in x - TENSOR_R..=x + TENSOR_R {
                    let gx = 0.5 * (img.at(xx + 1, yy) - img.at(xx - 1, yy));
                    let gy = 0.5 * (img.at(xx, yy + 1) - img.at(xx, yy - 1));
                    sxx += gx * gx;
                    sxy += gx * gy;
                    syy += gy * gy;
                }
            }
            let half = 0.5 * (sxx + syy);
            let disc = (0.25 * (sxx - syy) * (sxx - syy) + sxy * sxy).sqrt();
            let lmin = (half - disc) / area;
            if lmin < MIN_EIG_PER_PX {
                continue;
            }
            let c = ((y / cell) * gw + x / cell) as usize;
            if !matches!(best[c], Some(b) if b.2 >= lmin) {
                best[c] = Some((x, y, lmin));
            }
        }
    }
    let mut out: Vec<(i32, i32, f32)> = best.into_iter().flatten().collect();
    out.sort_by(|a, b| b.2.total_cmp(&a.2));
    out
}

/// Zero-mean patch of `img` around (x, y) and its norm.
fn patch(img: &GreyF32, x: i32, y: i32) -> (Vec<f32>, f32) {
    let mut p = Vec::with_capacity(((2 * PATCH_R + 1) * (2 * PATCH_R + 1)) as usize);
    for yy in y - PATCH_R..=y + PATCH_R {
        for xx in x - PATCH_R..=x + PATCH_R {
            p.push(img.at(xx, yy));
        }
    }
    let mean = p.iter().sum::<f32>() / p.len() as f32;
    p.iter_mut().for_each(|v| *v -= mean);
    let norm = p.iter().map(|v| v * v).sum::<f32>().sqrt();
    (p, norm)
}

fn ncc(pa: &[f32], na: f32, img: &GreyF32, x: i32, y: i32) -> Option<f32> {
    if !img.window_ok(x, y, PATCH_R) {
        return None;
    }
    let n = pa.len() as f32;
    let (mut s, mut s2, mut sab) = (0.0f32, 0.0f32, 0.0f32);
    let mut k = 0;
    for yy in y - PATCH_R..=y + PATCH_R {
        for xx in x - PATCH_R..=x + PATCH_R {
            let v = img.at(xx, yy);
            s += v;
            s2 += v * v;
            sab += pa[k] * v;
            k += 1;
        }
    }
    let var = (s2 - s * s / n).max(0.0);
    let nb = var.sqrt();
    (na > 0.0 && nb > 0.0).then(|| sab / (na * nb))
}

/// A correspondence: working rectified pixels in a and b, and its NCC.
#[derive(Clone, Copy, Debug)]
pub struct Match {
    pub a: [f64; 2],
    pub b: [f64; 2],
    /// Normalised cross-correlation of the match (≥ the matcher's minimum).
    pub ncc: f32,
}

/// Vertex offset of a parabola through (−1, l), (0, c), (1, r), within ±0.5.
fn parabola(l: f32, c: f32, r: f32) -> f64 {
    let den = l - 2.0 * c + r;
    if den >= 0.0 {
        return 0.0;
    }
    (0.5 * (l - r) / den).clamp(-0.5, 0.5) as f64
}

/// Matches features of `a` in `b`. `across` is the axis across the baseline (1 for a row
/// pair: b is to the right, a point at x in a is at x − d in b; 0 for a column pair: b is
/// below). `dmax` bounds the disparity, the cross-axis search is ±`cross` px.
pub fn match_pair(
    a: &GreyF32,
    b: &GreyF32,
    across: usize,
    dmax: i32,
    cross: i32,
    max_matches: usize,
    min_ncc: f32,
) -> Vec<Match> {
    let feats = features(a, PATCH_R + 1);
    let mut out = Vec::new();
    for &(x, y, _) in feats.iter().take(max_matches * CANDIDATES_PER_MATCH) {
        if out.len() >= max_matches {
            break;
        }
        let (pa, na) = patch(a, x, y);
        // Scores over the search window: index [d + 2][c + cross].
        let nd = (dmax + 3) as usize;
        let nc = (2 * cross + 1) as usize;
        let mut sc = vec![f32::NEG_INFINITY; nd * nc];
        let pos = |d: i32, c: i32| -> (i32, i32) {
            if across == 1 {
                (x - d, y + c)
            } else {
                (x + c, y - d)
            }
        };
        for d in -2..=dmax {
            for c in -cross..=cross {
                let (bx, by) = pos(d, c);
                if let Some(v) = ncc(&pa, na, b, bx, by) {
                    sc[(d + 2) as usize * nc + (c + cross) as usize] = v;
                }
            }
        }
        let Some((bi, &best)) = sc.iter().enumerate().max_by(|p, q| p.1.total_cmp(q.1)) else {
            continue;
        };
        if best < min_ncc {
            continue;
        }
        let (di, ci) = (bi / nc, bi % nc);
        // Peak must be interior (a border peak may be a cut-off slope).
        if di == 0 || di + 1 >= nd || ci == 0 || ci + 1 >= nc {
            continue;
        }
        let second = sc
            .iter()
            .enumerate()
            .filter(|(i, _)| (i / nc).abs_diff(di) > 2)
            .map(|(_, &v)| v)
            .fold(f32::NEG_INFINITY, f32::max);
        if best - second < UNIQUE_MARGIN {
            continue;
        }
        let at = |d: usize, c: usize| sc[d * nc + c];
        let (l, r) = (at(di - 1, ci), at(di + 1, ci));
        let (u, dn) = (at(di, ci - 1), at(di, ci + 1));
        if ![l, r, u, dn].iter().all(|v| v.is_finite()) {
            continue;
        }
        let dd = di as f64 - 2.0 + parabola(l, best, r);
        let cc = ci as f64 - cross as f64 + parabola(u, best, dn);
        let qb = if across == 1 {
            [x as f64 - dd, y as f64 + cc]
        } else {
            [x as f64 + cc, y as f64 - dd]
        };
        out.push(Match {
            a: [x as f64, y as f64],
            b: qb,
            ncc: best,
        });
    }
    out
}
