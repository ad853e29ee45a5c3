//! Pixel-based depth-image-based rendering (seed 003 §9.6.1): forward warp of every source
//! disparity map to the target pose with a z-buffer (larger disparity wins), crack filling of
//! the warped maps, backward warp of the source colours (bilinear), and a blend with Gaussian
//! weights of the source–target distance that keeps, per pixel, only the sources that agree
//! with the nearest surface (occlusion and depth-conflict handling).

use super::{bilinear_rgb, delta, map_pixel, ArrayGeometry, DisparityMap, LfView};
use crate::error::{ReconError, Result};
use parallax_core::ImageF32;
use rayon::prelude::*;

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
}

/// Forward warp of one source disparity map to a view offset by `dlt` (pitch units):
/// z-buffer (max disparity), then one-pixel cracks are closed from their two sides.
pub fn forward_warp(g: &ArrayGeometry, map: &DisparityMap, dlt: [f64; 3]) -> Vec<f32> {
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
pub fn render(
    g: &ArrayGeometry,
    sources: &[(&LfView, &DisparityMap)],
    target: [f64; 3],
    opts: &RenderOptions,
) -> Result<Rendered> {
    let Some((first, _)) = sources.first() else {
        return Err(ReconError::Config("render: no source views".into()));
    };
    let (w, h) = (first.rgb.width as usize, first.rgb.height as usize);
    for (v, m) in sources {
        if v.rgb.width as usize != w
            || v.rgb.height as usize != h
            || m.width as usize != w
            || m.height as usize != h
        {
            return Err(ReconError::Config(format!(
                "render: view {} or its disparity map is not {w}x{h}",
                v.id
            )));
        }
    }
    if g.inv_f_px == 0.0 && target[2] != 0.0 {
        return Err(ReconError::Config(format!(
            "render: target z = {} needs metric geometry (a focal length); this light field has none",
            target[2]
        )));
    }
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
    let wsum: f64 = used.iter().map(|&k| raw[k]).sum();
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
                    if !dt.is_finite() || ((dmax - dt) as f64) * inplane[n] > opts.conflict_tol_px {
                        continue;
                    }
                    let Some((xs, ys, _)) = map_pixel(g, x as f64, y as f64, dt as f64, back[n])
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
    Ok(Rendered {
        rgb,
        disparity: disp,
        holes,
        weights: used
            .iter()
            .map(|&k| (sources[k].0.id, raw[k] / wsum))
            .collect(),
    })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightfield::{crop_mask, synthetic};
    use crate::metrics::psnr;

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
