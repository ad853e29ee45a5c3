//! Pixel-based depth-image-based rendering (seed 003 §9.6.1): forward warp of every source
//! disparity map to the target pose with a z-buffer (larger disparity wins), crack filling of
//! the warped maps, backward warp of the source colours (bilinear), and a blend with Gaussian
//! weights of the source–target distance that keeps, per pixel, only the sources that agree
//! with the nearest surface (occlusion and depth-conflict handling).
//!
//! Cost: the forward warps run in parallel over the sources, the blend in parallel over the
//! target rows; each source's mapping is reduced once to f32 terms ([`Warp`]). Per row the
//! blend runs source-major: the nearest surface over the row, then each source's conflict
//! test, back-warp and bilinear tap (four lanes at once) along the row with its terms held
//! fixed, then per pixel the photo-consistency and blend of the samples in source order (the
//! same operations in the same order as a per-pixel loop: the same result). Scratch is
//! reused across the rows of a task; nothing is allocated per pixel.
//!
//! The same render runs as WGSL kernels in `super::gpu` (feature `gpu`).

use super::{delta, ArrayGeometry, DisparityMap, LfView};
use crate::error::{ReconError, Result};
use parallax_core::ImageF32;
use rayon::prelude::*;

/// The mapping of [`super::map_pixel`] between two views, reduced to its per-pair terms in
/// f32: at 512 px an f32 position is exact to 3e-5 px, far below the bilinear tap.
#[derive(Clone, Copy, Debug)]
pub struct Warp {
    dx: f32,
    dy: f32,
    /// δz / f (1/px): the depth change along the viewing axis.
    dz_inv_f: f32,
    cx: f32,
    cy: f32,
}

impl Warp {
    /// The mapping from a view to the view offset by `dlt` (pitch units).
    pub fn new(g: &ArrayGeometry, dlt: [f64; 3]) -> Self {
        Warp {
            dx: dlt[0] as f32,
            dy: dlt[1] as f32,
            dz_inv_f: (dlt[2] * g.inv_f_px) as f32,
            cx: g.cx as f32,
            cy: g.cy as f32,
        }
    }

    /// `(δx, δy, δz/f, cx, cy)`: the terms a GPU kernel evaluates the same mapping with.
    pub fn terms(&self) -> [f32; 5] {
        [self.dx, self.dy, self.dz_inv_f, self.cx, self.cy]
    }

    /// Position and disparity there of pixel `(x, y)` with disparity `d`; `None` behind the
    /// other view (as [`super::map_pixel`]).
    #[inline(always)]
    pub fn map(&self, x: f32, y: f32, d: f32) -> Option<(f32, f32, f32)> {
        let s = 1.0 - d * self.dz_inv_f;
        if !(s > 1e-6) {
            return None;
        }
        let inv = 1.0 / s;
        Some((
            self.cx + ((x - self.cx) - d * self.dx) * inv,
            self.cy + ((y - self.cy) - d * self.dy) * inv,
            d * inv,
        ))
    }
}

/// Rendering options.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    /// Gaussian sigma of the source weights, grid steps of source–target distance.
    pub sigma_steps: f64,
    /// Sources whose weight is below this fraction of the largest are skipped.
    pub min_weight_ratio: f64,
    /// A source whose warped disparity is this many pixels of its own shift behind the
    /// nearest surface at a target pixel sees something else there (occluded): it is dropped.
    pub conflict_tol_px: f64,
    /// With three or more samples at a pixel, samples farther than this (RGB distance,
    /// values in [0, 1]) from their weighted medoid are left out of the blend.
    pub colour_tol: f32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            // One pitch: the nearest ring of cameras dominates, the next fades in smoothly.
            sigma_steps: 1.0,
            // exp(−d²/2) < 0.02 beyond 2.8 σ: such a view changes no pixel visibly.
            min_weight_ratio: 0.02,
            // One pixel: two surfaces closer than that project to the same source pixel.
            conflict_tol_px: 1.0,
            // ~20 grey levels of 255: beyond sensor noise and interpolation of one surface,
            // below the contrast of an occluding edge.
            colour_tol: 0.08,
        }
    }
}

/// Where the time of one render went (wall milliseconds).
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct RenderTiming {
    /// Forward warp of the source disparity maps (z-buffer and crack filling).
    pub forward_ms: f64,
    /// Backward colour warp, photo-consistency and blend.
    pub blend_ms: f64,
    /// Hole filling.
    pub fill_ms: f64,
}

/// A rendered view.
#[derive(Clone, Debug)]
pub struct Rendered {
    pub rgb: ImageF32,
    /// Disparity of the target view (pixels per grid step), NaN in holes.
    pub disparity: Vec<f32>,
    /// Pixels no source covered (filled from their neighbours).
    pub holes: Vec<bool>,
    /// Sources used and their normalised weights.
    pub weights: Vec<(u32, f64)>,
    pub timing: RenderTiming,
}

/// Forward warp of one source disparity map to a view offset by `dlt` (pitch units):
/// z-buffer (max disparity), then one-pixel cracks are closed from their two sides (the pair
/// of opposite neighbours that agree best). NaN where nothing lands.
pub fn forward_warp(g: &ArrayGeometry, map: &DisparityMap, dlt: [f64; 3]) -> Vec<f32> {
    let (w, h) = (map.width as usize, map.height as usize);
    let warp = Warp::new(g, dlt);
    let (wmax, hmax) = ((w - 1) as f32, (h - 1) as f32);
    // Empty = −∞, so the z-test is one comparison.
    let mut zbuf = vec![f32::NEG_INFINITY; w * h];
    for (y, row) in map.disparity.chunks_exact(w).enumerate() {
        let yf = y as f32;
        for (x, &d) in row.iter().enumerate() {
            if !d.is_finite() {
                continue;
            }
            let Some((xt, yt, dt)) = warp.map(x as f32, yf, d) else {
                continue;
            };
            // The nearest pixel: round(v) ∈ [0, n−1] ⟺ v ∈ (−0.5, n−0.5), and there
            // floor(v + 0.5) is a truncating cast (no libm call per pixel).
            if !(xt > -0.5 && yt > -0.5 && xt < wmax + 0.5 && yt < hmax + 0.5) {
                continue;
            }
            let (xi, yi) = ((xt + 0.5) as usize, (yt + 0.5) as usize);
            let o = &mut zbuf[yi * w + xi];
            if dt > *o {
                *o = dt;
            }
        }
    }
    // Cracks: a stretched surface leaves single empty pixels between two warped neighbours.
    let mut out = vec![f32::NAN; w * h];
    let full = |v: f32| v > f32::NEG_INFINITY;
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let z = zbuf[i];
            if full(z) {
                out[i] = z;
                continue;
            }
            if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                continue;
            }
            let (l, r, u, b) = (zbuf[i - 1], zbuf[i + 1], zbuf[i - w], zbuf[i + w]);
            out[i] = match (full(l) && full(r), full(u) && full(b)) {
                (true, true) if (l - r).abs() <= (u - b).abs() => 0.5 * (l + r),
                (true, true) | (false, true) => 0.5 * (u + b),
                (true, false) => 0.5 * (l + r),
                (false, false) => f32::NAN,
            };
        }
    }
    out
}

/// Bilinear sample of an interleaved RGB image in f32; `None` outside `[0, w−1]×[0, h−1]`.
#[inline(always)]
fn bilinear_rgb_f32(img: &[f32], w: usize, h: usize, x: f32, y: f32) -> Option<[f32; 3]> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
        return None;
    }
    // x, y ≥ 0: truncation is the floor.
    let (x0, y0) = (x as usize, y as usize);
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let dx = if x0 + 1 < w { 3 } else { 0 };
    let dy = if y0 + 1 < h { 3 * w } else { 0 };
    let i = 3 * (y0 * w + x0);
    // Four lanes per tap where the image extends one float past the last one: the fourth
    // lane (the next pixel's red) is computed and dropped, so the three kept lanes are the
    // same arithmetic as below, in one vector operation each.
    let last = i + dy + dx;
    if last + 4 <= img.len() {
        let tap = |o: usize| -> [f32; 4] {
            let t = &img[o..o + 4];
            [t[0], t[1], t[2], t[3]]
        };
        let (a, b, c, d) = (tap(i), tap(i + dx), tap(i + dy), tap(last));
        let mut out = [0.0f32; 4];
        for k in 0..4 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bot = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bot - top) * fy;
        }
        return Some([out[0], out[1], out[2]]);
    }
    let mut out = [0.0f32; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let (a, b) = (img[i + k], img[i + dx + k]);
        let (c, d) = (img[i + dy + k], img[i + dy + dx + k]);
        let top = a + (b - a) * fx;
        let bot = c + (d - c) * fx;
        *o = top + (bot - top) * fy;
    }
    Some(out)
}

/// One source sample at a target pixel: colour, blend weight, warped disparity.
#[derive(Clone, Copy, Debug, Default)]
struct Sample {
    rgb: [f32; 3],
    weight: f32,
    disparity: f32,
}

/// Checks that there are sources and that every view and map is `w × h` (RGB); `(w, h)`.
pub(crate) fn check_sources(sources: &[(&LfView, &DisparityMap)]) -> Result<(usize, usize)> {
    let Some((first, _)) = sources.first() else {
        return Err(ReconError::Config("render: no source views".into()));
    };
    let (w, h) = (first.rgb.width as usize, first.rgb.height as usize);
    for (v, m) in sources {
        if v.rgb.width as usize != w
            || v.rgb.height as usize != h
            || v.rgb.channels != 3
            || m.width as usize != w
            || m.height as usize != h
        {
            return Err(ReconError::Config(format!(
                "render: view {} or its disparity map is not {w}x{h}x3",
                v.id
            )));
        }
    }
    Ok((w, h))
}

/// A target off the array plane needs a focal length.
pub(crate) fn check_target(g: &ArrayGeometry, target: [f64; 3]) -> Result<()> {
    if g.inv_f_px == 0.0 && target[2] != 0.0 {
        return Err(ReconError::Config(format!(
            "render: target z = {} needs metric geometry (a focal length); this light field has none",
            target[2]
        )));
    }
    Ok(())
}

/// The sources a render uses and their Gaussian weights.
pub(crate) struct Selection {
    /// Unnormalised weight of every source.
    pub raw: Vec<f64>,
    /// Indices of the sources above the weight floor.
    pub used: Vec<usize>,
    /// Sum of the used weights.
    pub wsum: f64,
}

/// Gaussian weights of the source–target distance (`centres` in pitch units) and the sources
/// above `min_weight_ratio` of the largest.
pub(crate) fn select_sources(
    centres: &[[f64; 3]],
    target: [f64; 3],
    opts: &RenderOptions,
) -> Selection {
    let raw: Vec<f64> = centres
        .iter()
        .map(|&c| {
            let dl = delta(c, target);
            let d2 = dl.iter().map(|a| a * a).sum::<f64>();
            (-d2 / (2.0 * opts.sigma_steps.powi(2))).exp()
        })
        .collect();
    let wmax = raw.iter().copied().fold(0.0, f64::max);
    let used: Vec<usize> = (0..centres.len())
        .filter(|&k| raw[k] >= opts.min_weight_ratio * wmax && raw[k] > 0.0)
        .collect();
    let wsum: f64 = used.iter().map(|&k| raw[k]).sum();
    Selection { raw, used, wsum }
}

/// Scratch of one blend task, reused across the rows it renders: nothing is allocated per
/// pixel, and only the row's source pointers per row.
struct RowScratch {
    /// Nearest warped disparity per pixel of the row.
    dmax: Vec<f32>,
    /// Per source (row-major `s * w + x`): its colour sample and whether it contributes.
    rgb: Vec<[f32; 3]>,
    ok: Vec<bool>,
    cand: Vec<Sample>,
    dist: Vec<f32>,
    keep: Vec<bool>,
}

impl RowScratch {
    fn new(n: usize, w: usize) -> Self {
        RowScratch {
            dmax: vec![0.0; w],
            rgb: vec![[0.0; 3]; n * w],
            ok: vec![false; n * w],
            cand: Vec::with_capacity(n),
            dist: vec![0.0; n * n],
            keep: vec![false; n],
        }
    }
}

/// Renders the view at `target` (pitch units, same frame as the view centres) from
/// `sources` (view, its disparity map). Errors when no source is given or sizes differ.
pub fn render(
    g: &ArrayGeometry,
    sources: &[(&LfView, &DisparityMap)],
    target: [f64; 3],
    opts: &RenderOptions,
) -> Result<Rendered> {
    let (w, h) = check_sources(sources)?;
    check_target(g, target)?;
    let centres: Vec<[f64; 3]> = sources.iter().map(|(v, _)| v.centre).collect();
    let Selection { raw, used, wsum } = select_sources(&centres, target, opts);

    let t0 = std::time::Instant::now();
    let warped: Vec<Vec<f32>> = used
        .par_iter()
        .map(|&k| forward_warp(g, sources[k].1, delta(sources[k].0.centre, target)))
        .collect();
    let forward_ms = t0.elapsed().as_secs_f64() * 1e3;

    let t1 = std::time::Instant::now();
    // Per used source: the back-warp target → source, its in-plane shift per unit of
    // disparity (the conflict test's scale), its weight and its colours.
    let back: Vec<Warp> = used
        .iter()
        .map(|&k| Warp::new(g, delta(target, sources[k].0.centre)))
        .collect();
    let inplane: Vec<f32> = used
        .iter()
        .map(|&k| {
            let b = delta(target, sources[k].0.centre);
            b[0].hypot(b[1]) as f32
        })
        .collect();
    let weight: Vec<f32> = used.iter().map(|&k| raw[k] as f32).collect();
    let colours: Vec<&[f32]> = used
        .iter()
        .map(|&k| sources[k].0.rgb.data.as_slice())
        .collect();
    let conflict_tol = opts.conflict_tol_px as f32;
    let n = used.len();
    let mut rgb = ImageF32::new(w as u32, h as u32, 3);
    let mut disp = vec![f32::NAN; w * h];
    let mut holes = vec![false; w * h];
    rgb.data
        .par_chunks_mut(3 * w)
        .zip(disp.par_chunks_mut(w))
        .zip(holes.par_chunks_mut(w))
        .enumerate()
        .for_each_init(
            || RowScratch::new(n, w),
            |sc, (y, ((crow, drow), hrow))| {
                let rows: Vec<&[f32]> = warped.iter().map(|m| &m[y * w..(y + 1) * w]).collect();
                let yf = y as f32;
                // The nearest surface per pixel, source by source (NaN never wins).
                sc.dmax.fill(f32::NEG_INFINITY);
                for r in &rows {
                    for (m, &d) in sc.dmax.iter_mut().zip(*r) {
                        if d > *m {
                            *m = d;
                        }
                    }
                }
                // Source-major: each source's samples along the row with its mapping, colours
                // and conflict scale held fixed (`ok` marks the pixels it contributes to).
                for s in 0..n {
                    let (bw, col, ip) = (&back[s], colours[s], inplane[s]);
                    let r = rows[s];
                    let samp = &mut sc.rgb[s * w..(s + 1) * w];
                    let ok = &mut sc.ok[s * w..(s + 1) * w];
                    for x in 0..w {
                        let dt = r[x];
                        ok[x] = false;
                        if !dt.is_finite() || (sc.dmax[x] - dt) * ip > conflict_tol {
                            continue;
                        }
                        let Some((xs, ys, _)) = bw.map(x as f32, yf, dt) else {
                            continue;
                        };
                        if let Some(c) = bilinear_rgb_f32(col, w, h, xs, ys) {
                            samp[x] = c;
                            ok[x] = true;
                        }
                    }
                }
                for x in 0..w {
                    if sc.dmax[x] == f32::NEG_INFINITY {
                        hrow[x] = true;
                        continue;
                    }
                    sc.cand.clear();
                    for s in 0..n {
                        if sc.ok[s * w + x] {
                            sc.cand.push(Sample {
                                rgb: sc.rgb[s * w + x],
                                weight: weight[s],
                                disparity: rows[s][x],
                            });
                        }
                    }
                    // Photo-consistency: with three or more samples, those far from the
                    // weighted medoid see an occluder or a disocclusion the disparity missed.
                    consistent(&sc.cand, opts.colour_tol, &mut sc.dist, &mut sc.keep);
                    let (mut acc, mut sw, mut sd) = ([0.0f32; 3], 0.0f32, 0.0f32);
                    for (c, &k) in sc.cand.iter().zip(&sc.keep) {
                        if !k {
                            continue;
                        }
                        for ch in 0..3 {
                            acc[ch] += c.weight * c.rgb[ch];
                        }
                        sw += c.weight;
                        sd += c.weight * c.disparity;
                    }
                    if sw > 0.0 {
                        let inv = 1.0 / sw;
                        for ch in 0..3 {
                            crow[3 * x + ch] = acc[ch] * inv;
                        }
                        drow[x] = sd * inv;
                    } else {
                        hrow[x] = true;
                    }
                }
            },
        );
    let blend_ms = t1.elapsed().as_secs_f64() * 1e3;
    let t2 = std::time::Instant::now();
    fill_holes(&mut rgb, &holes);
    let fill_ms = t2.elapsed().as_secs_f64() * 1e3;
    Ok(Rendered {
        rgb,
        disparity: disp,
        holes,
        weights: used
            .iter()
            .map(|&k| (sources[k].0.id, raw[k] / wsum))
            .collect(),
        timing: RenderTiming {
            forward_ms,
            blend_ms,
            fill_ms,
        },
    })
}

/// Marks in `keep[..cand.len()]` which samples agree with the weighted medoid (the sample
/// minimising the weighted sum of RGB distances to the others) within `tol`; all of them when
/// fewer than three. `dist` is scratch of at least `cand.len()²`.
fn consistent(cand: &[Sample], tol: f32, dist: &mut [f32], keep: &mut [bool]) {
    let n = cand.len();
    if n < 3 {
        keep[..n].fill(true);
        return;
    }
    // The common case, one surface: every sample within tol/2 of the plain mean puts every
    // pair within tol, so whichever sample the medoid is, all agree with it — the same
    // answer as below at n distances without square roots instead of n² with them.
    let inv_n = 1.0 / n as f32;
    let mean = [0, 1, 2].map(|c| cand.iter().map(|s| s.rgb[c]).sum::<f32>() * inv_n);
    let half2 = 0.25 * tol * tol;
    if cand.iter().all(|s| {
        (s.rgb[0] - mean[0]).powi(2) + (s.rgb[1] - mean[1]).powi(2) + (s.rgb[2] - mean[2]).powi(2)
            <= half2
    }) {
        keep[..n].fill(true);
        return;
    }
    // The symmetric distance table once: n(n−1)/2 square roots.
    for a in 0..n {
        dist[a * n + a] = 0.0;
        for b in a + 1..n {
            let (p, q) = (cand[a].rgb, cand[b].rgb);
            let e = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
            dist[a * n + b] = e;
            dist[b * n + a] = e;
        }
    }
    let (mut medoid, mut best) = (0usize, f32::INFINITY);
    for m in 0..n {
        let row = &dist[m * n..(m + 1) * n];
        let cost: f32 = row.iter().zip(cand).map(|(d, c)| c.weight * d).sum();
        if cost < best {
            best = cost;
            medoid = m;
        }
    }
    let row = &dist[medoid * n..(medoid + 1) * n];
    for (k, d) in keep.iter_mut().zip(row) {
        *k = *d <= tol;
    }
}

/// Most passes of hole diffusion; wider holes keep the last value reached.
const HOLE_FILL_PASSES: usize = 64;

/// Fills hole pixels with the mean of their filled 4-neighbours, pass by pass inwards. Each
/// pass reads the state before it (the fill does not depend on the scan order) and visits only
/// the pixels still unfilled.
pub(crate) fn fill_holes(rgb: &mut ImageF32, holes: &[bool]) {
    let (w, h) = (rgb.width as usize, rgb.height as usize);
    let mut known: Vec<bool> = holes.iter().map(|&b| !b).collect();
    let mut todo: Vec<usize> = (0..w * h).filter(|&i| holes[i]).collect();
    let mut changed: Vec<(usize, [f32; 3])> = Vec::new();
    for _ in 0..HOLE_FILL_PASSES {
        if todo.is_empty() {
            break;
        }
        changed.clear();
        let data = &rgb.data;
        todo.retain(|&i| {
            let (x, y) = (i % w, i / w);
            let mut acc = [0.0f32; 3];
            let mut n = 0;
            let nb = [
                (x > 0).then(|| i - 1),
                (x + 1 < w).then(|| i + 1),
                (y > 0).then(|| i - w),
                (y + 1 < h).then(|| i + w),
            ];
            for j in nb.into_iter().flatten() {
                if known[j] {
                    for ch in 0..3 {
                        acc[ch] += data[3 * j + ch];
                    }
                    n += 1;
                }
            }
            if n == 0 {
                return true;
            }
            changed.push((i, acc.map(|a| a / n as f32)));
            false
        });
        if changed.is_empty() {
            break;
        }
        for &(i, c) in &changed {
            rgb.data[3 * i..3 * i + 3].copy_from_slice(&c);
            known[i] = true;
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightfield::{crop_mask, synthetic};
    use crate::metrics::psnr;

    /// The per-pixel formulation the optimised renderer replaced (f64 mapping, one medoid
    /// pass over all pairs, full-image hole passes): the parity reference.
    mod reference {
        use super::super::RenderOptions;
        use crate::lightfield::{
            bilinear_rgb, delta, map_pixel, ArrayGeometry, DisparityMap, LfView,
        };
        use parallax_core::ImageF32;
        use rayon::prelude::*;

        pub(super) fn forward_warp(
            g: &ArrayGeometry,
            map: &DisparityMap,
            dlt: [f64; 3],
        ) -> Vec<f32> {
            let (w, h) = (map.width as usize, map.height as usize);
            let mut out = vec![f32::NAN; w * h];
            for y in 0..h {
                for x in 0..w {
                    let d = map.disparity[y * w + x];
                    if !d.is_finite() {
                        continue;
                    }
                    let Some((xt, yt, dt)) = map_pixel(g, x as f64, y as f64, d as f64, dlt) else {
                        continue;
                    };
                    let (xi, yi) = (xt.round(), yt.round());
                    if xi < 0.0 || yi < 0.0 || xi > (w - 1) as f64 || yi > (h - 1) as f64 {
                        continue;
                    }
                    let o = &mut out[yi as usize * w + xi as usize];
                    if !(o.is_finite() && *o >= dt as f32) {
                        *o = dt as f32;
                    }
                }
            }
            // Cracks: a stretched surface leaves single empty pixels between two warped neighbours.
            let src = out.clone();
            for y in 1..h.saturating_sub(1) {
                for x in 1..w.saturating_sub(1) {
                    let i = y * w + x;
                    if src[i].is_finite() {
                        continue;
                    }
                    let pairs = [(src[i - 1], src[i + 1]), (src[i - w], src[i + w])];
                    let best = pairs
                        .iter()
                        .filter(|(a, b)| a.is_finite() && b.is_finite())
                        .min_by(|p, q| (p.0 - p.1).abs().total_cmp(&(q.0 - q.1).abs()));
                    if let Some((a, b)) = best {
                        out[i] = 0.5 * (a + b);
                    }
                }
            }
            out
        }

        /// Renders the view at `target` (pitch units, same frame as the view centres) from
        /// `sources` (view, its disparity map). Errors when no source is given or sizes differ.
        pub(super) fn render(
            g: &ArrayGeometry,
            sources: &[(&LfView, &DisparityMap)],
            target: [f64; 3],
            opts: &RenderOptions,
        ) -> (ImageF32, Vec<f32>, Vec<bool>) {
            let (w, h) = (
                sources[0].0.rgb.width as usize,
                sources[0].0.rgb.height as usize,
            );
            let raw: Vec<f64> = sources
                .iter()
                .map(|(v, _)| {
                    let dl = delta(v.centre, target);
                    let d2 = dl.iter().map(|a| a * a).sum::<f64>();
                    (-d2 / (2.0 * opts.sigma_steps.powi(2))).exp()
                })
                .collect();
            let wmax = raw.iter().copied().fold(0.0, f64::max);
            let used: Vec<usize> = (0..sources.len())
                .filter(|&k| raw[k] >= opts.min_weight_ratio * wmax && raw[k] > 0.0)
                .collect();
            let warped: Vec<Vec<f32>> = used
                .par_iter()
                .map(|&k| forward_warp(g, sources[k].1, delta(sources[k].0.centre, target)))
                .collect();
            let back: Vec<[f64; 3]> = used
                .iter()
                .map(|&k| delta(target, sources[k].0.centre))
                .collect();
            let inplane: Vec<f64> = back.iter().map(|b| b[0].hypot(b[1])).collect();
            let mut rgb = ImageF32::new(w as u32, h as u32, 3);
            let mut disp = vec![f32::NAN; w * h];
            let mut holes = vec![false; w * h];
            rgb.data
                .par_chunks_mut(3 * w)
                .zip(disp.par_chunks_mut(w))
                .zip(holes.par_chunks_mut(w))
                .enumerate()
                .for_each(|(y, ((crow, drow), hrow))| {
                    let mut cand: Vec<([f32; 3], f64, f32)> = Vec::with_capacity(used.len());
                    let mut keep: Vec<bool> = Vec::with_capacity(used.len());
                    for x in 0..w {
                        let i = y * w + x;
                        let dmax = warped
                            .iter()
                            .map(|m| m[i])
                            .filter(|d| d.is_finite())
                            .fold(f32::NEG_INFINITY, f32::max);
                        if !dmax.is_finite() {
                            hrow[x] = true;
                            continue;
                        }
                        cand.clear();
                        for (n, &k) in used.iter().enumerate() {
                            let dt = warped[n][i];
                            if !dt.is_finite()
                                || ((dmax - dt) as f64) * inplane[n] > opts.conflict_tol_px
                            {
                                continue;
                            }
                            let Some((xs, ys, _)) =
                                map_pixel(g, x as f64, y as f64, dt as f64, back[n])
                            else {
                                continue;
                            };
                            if let Some(c) = bilinear_rgb(&sources[k].0.rgb, xs, ys) {
                                cand.push((c, raw[k], dt));
                            }
                        }
                        // Photo-consistency: with three or more samples, those far from the weighted
                        // medoid see an occluder or a disocclusion the disparity missed.
                        consistent(&cand, opts.colour_tol, &mut keep);
                        let (mut acc, mut sw, mut sd) = ([0.0f64; 3], 0.0, 0.0);
                        for (j, (c, wk, dt)) in cand.iter().enumerate() {
                            if !keep[j] {
                                continue;
                            }
                            for ch in 0..3 {
                                acc[ch] += wk * c[ch] as f64;
                            }
                            sw += wk;
                            sd += wk * *dt as f64;
                        }
                        if sw > 0.0 {
                            for ch in 0..3 {
                                crow[3 * x + ch] = (acc[ch] / sw) as f32;
                            }
                            drow[x] = (sd / sw) as f32;
                        } else {
                            hrow[x] = true;
                        }
                    }
                });
            fill_holes(&mut rgb, &holes);
            (rgb, disp, holes)
        }

        /// Marks in `keep` which samples agree with the weighted medoid (the sample minimising the
        /// weighted sum of RGB distances to the others) within `tol`; all of them when fewer than
        /// three.
        fn consistent(cand: &[([f32; 3], f64, f32)], tol: f32, keep: &mut Vec<bool>) {
            keep.clear();
            if cand.len() < 3 {
                keep.resize(cand.len(), true);
                return;
            }
            let dist = |a: &[f32; 3], b: &[f32; 3]| {
                ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
            };
            let (mut medoid, mut best) = (0usize, f64::INFINITY);
            for (m, cm) in cand.iter().enumerate() {
                let cost: f64 = cand.iter().map(|c| c.1 * dist(&cm.0, &c.0) as f64).sum();
                if cost < best {
                    best = cost;
                    medoid = m;
                }
            }
            keep.extend(cand.iter().map(|c| dist(&c.0, &cand[medoid].0) <= tol));
        }

        /// Most passes of hole diffusion; wider holes keep the last value reached.
        const HOLE_FILL_PASSES: usize = 64;

        /// Fills hole pixels with the mean of their filled 4-neighbours, pass by pass inwards.
        fn fill_holes(rgb: &mut ImageF32, holes: &[bool]) {
            let (w, h) = (rgb.width as usize, rgb.height as usize);
            let mut known: Vec<bool> = holes.iter().map(|&b| !b).collect();
            for _ in 0..HOLE_FILL_PASSES {
                let mut changed = Vec::new();
                for y in 0..h {
                    for x in 0..w {
                        let i = y * w + x;
                        if known[i] {
                            continue;
                        }
                        let mut acc = [0.0f32; 3];
                        let mut n = 0;
                        let nb = [
                            (x > 0).then(|| i - 1),
                            (x + 1 < w).then(|| i + 1),
                            (y > 0).then(|| i - w),
                            (y + 1 < h).then(|| i + w),
                        ];
                        for j in nb.into_iter().flatten() {
                            if known[j] {
                                for ch in 0..3 {
                                    acc[ch] += rgb.data[3 * j + ch];
                                }
                                n += 1;
                            }
                        }
                        if n > 0 {
                            changed.push((i, acc.map(|a| a / n as f32)));
                        }
                    }
                }
                if changed.is_empty() {
                    break;
                }
                for (i, c) in changed {
                    rgb.data[3 * i..3 * i + 3].copy_from_slice(&c);
                    known[i] = true;
                }
            }
        }
    }

    /// Parity of the optimised renderer with the reference: f32 instead of f64 positions move
    /// a bilinear tap by < 1e-4 px, i.e. < 1e-4 of a colour step; a z-test or rounding tie
    /// decided the other way changes one pixel's sample set, allowed on a few pixels.
    const PARITY_TOL: f32 = 1e-3;
    /// Pixels allowed beyond PARITY_TOL (ties at ±0.5 px rounding and equal-cost medoids).
    const PARITY_MAX_DIFFERENT_FRAC: f64 = 1e-3;

    #[test]
    fn optimised_render_matches_the_reference() {
        let opts = synthetic::SyntheticArray {
            jitter_m: 0.002,
            ..Default::default()
        };
        let (lf, maps) = synthetic::render(&opts).unwrap();
        let g = lf.geometry;
        for held in [4usize, 1] {
            let sources: Vec<(&LfView, &DisparityMap)> = (0..lf.views.len())
                .filter(|&k| k != held)
                .map(|k| (&lf.views[k], &maps[k]))
                .collect();
            // Off a camera too (between views, in front of the array).
            for target in [lf.views[held].centre, [0.3, -0.2, 0.4]] {
                let ro = RenderOptions::default();
                let out = render(&g, &sources, target, &ro).unwrap();
                let (rgb, disp, holes) = reference::render(&g, &sources, target, &ro);
                let n = holes.len();
                let mut differ = 0usize;
                let mut worst = 0.0f32;
                for p in 0..n {
                    let dc = (0..3)
                        .map(|c| (out.rgb.data[3 * p + c] - rgb.data[3 * p + c]).abs())
                        .fold(0.0f32, f32::max);
                    let dd = if disp[p].is_finite() || out.disparity[p].is_finite() {
                        (out.disparity[p] - disp[p]).abs()
                    } else {
                        0.0
                    };
                    let e = dc.max(if dd.is_nan() { f32::INFINITY } else { dd });
                    worst = worst.max(dc);
                    differ += usize::from(e > PARITY_TOL || out.holes[p] != holes[p]);
                }
                assert!(
                    (differ as f64) <= PARITY_MAX_DIFFERENT_FRAC * n as f64,
                    "held {held} target {target:?}: {differ} of {n} pixels differ by > {PARITY_TOL} (worst colour {worst:e}); allowed {:.0}",
                    PARITY_MAX_DIFFERENT_FRAC * n as f64
                );
            }
        }
    }

    /// The goal for warping with the true disparity.
    const TRUE_DISPARITY_PSNR_DB: f64 = 35.0;

    #[test]
    fn true_disparity_reproduces_a_held_out_view() {
        let opts = synthetic::SyntheticArray {
            jitter_m: 0.002,
            ..Default::default()
        };
        let (lf, maps) = synthetic::render(&opts).unwrap();
        let held = 4; // centre of 3×3
        let sources: Vec<(&LfView, &DisparityMap)> = (0..lf.views.len())
            .filter(|&k| k != held)
            .map(|k| (&lf.views[k], &maps[k]))
            .collect();
        let out = render(
            &lf.geometry,
            &sources,
            lf.views[held].centre,
            &RenderOptions::default(),
        )
        .unwrap();
        // Leave out the border a one-step shift uncovers (max disparity + the bilinear tap).
        let dmax = maps
            .iter()
            .flat_map(|m| m.disparity.iter())
            .fold(0.0f32, |a, &b| a.max(b));
        let border = dmax.ceil() as usize + 1;
        let mask = crop_mask(lf.width(), lf.height(), border);
        let p = psnr(&out.rgb, &lf.views[held].rgb, Some(&mask)).unwrap();
        // The plain mean of the unwarped neighbours, the baseline geometry must beat.
        let mut mean = ImageF32::new(lf.width(), lf.height(), 3);
        for (v, _) in &sources {
            for (m, s) in mean.data.iter_mut().zip(&v.rgb.data) {
                *m += s / sources.len() as f32;
            }
        }
        let p_mean = psnr(&mean, &lf.views[held].rgb, Some(&mask)).unwrap();
        assert!(
            p >= TRUE_DISPARITY_PSNR_DB,
            "DIBR with true disparity: {p:.2} dB (plain mean {p_mean:.2} dB), goal {TRUE_DISPARITY_PSNR_DB}"
        );
        let holes = out.holes.iter().filter(|&&h| h).count();
        assert!(holes < out.holes.len() / 50, "{holes} holes");
    }

    #[test]
    fn z_target_needs_metric_geometry() {
        let g = ArrayGeometry {
            inv_f_px: 0.0,
            cx: 1.0,
            cy: 1.0,
            pitch_m: None,
        };
        let v = LfView {
            id: 0,
            centre: [0.0; 3],
            rgb: ImageF32::new(3, 3, 3),
        };
        let m = DisparityMap::new(3, 3);
        assert!(render(&g, &[(&v, &m)], [0.0, 0.0, 0.5], &RenderOptions::default()).is_err());
        assert!(render(&g, &[], [0.0; 3], &RenderOptions::default()).is_err());
    }
}
