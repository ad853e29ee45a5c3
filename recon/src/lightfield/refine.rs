//! Disparity refinement guided by the colour image: background hole filling, then a
//! cross (joint-bilateral) weighted median whose output is the weighted mean of the samples
//! near the median — edges follow the colour, one surface's sub-pixel noise is averaged.

use super::DisparityMap;
use parallax_core::ImageF32;
use rayon::prelude::*;

/// Refinement options.
#[derive(Clone, Debug)]
pub struct RefineOptions {
    /// Window radius, pixels.
    pub radius: usize,
    /// Spatial Gaussian sigma, pixels.
    pub sigma_space: f64,
    /// Colour Gaussian sigma (RGB distance, values in [0, 1]).
    pub sigma_colour: f64,
    /// Samples within this of the weighted median (pixels per grid step) are averaged.
    pub band: f64,
    /// Fill pixels without a disparity (from the background side) before filtering.
    pub fill_holes: bool,
}

/// Confidence given to hole-filled pixels: they vote only where nothing measured is near.
const FILLED_CONFIDENCE: f32 = 0.02;

impl RefineOptions {
    /// Defaults for a map whose hypotheses are `level_spacing` apart (pixels per grid step).
    pub fn new(level_spacing: f64) -> Self {
        RefineOptions {
            // 15×15: spans the occlusion strips of a one-step baseline at a few px disparity.
            radius: 7,
            sigma_space: 5.0,
            // ~8 grey levels of 255 per channel: the same surface, not the one across an edge.
            sigma_colour: 0.05,
            // Two hypothesis spacings: the spread of one surface's sub-pixel estimates.
            band: 2.0 * level_spacing,
            fill_holes: true,
        }
    }
}

/// Fills NaN pixels along each row with the smaller (farther) of the nearest valid values to
/// the left and right: holes are mostly occlusions, which belong to the background.
pub fn fill_background(map: &mut DisparityMap) {
    let (w, h) = (map.width as usize, map.height as usize);
    for y in 0..h {
        let row = &mut map.disparity[y * w..(y + 1) * w];
        let mut left = vec![f32::NAN; w];
        let mut last = f32::NAN;
        for x in 0..w {
            if row[x].is_finite() {
                last = row[x];
            }
            left[x] = last;
        }
        let mut right = f32::NAN;
        for x in (0..w).rev() {
            if row[x].is_finite() {
                right = row[x];
                continue;
            }
            let v = match (left[x].is_finite(), right.is_finite()) {
                (true, true) => left[x].min(right),
                (true, false) => left[x],
                (false, true) => right,
                (false, false) => f32::NAN,
            };
            row[x] = v;
            if v.is_finite() {
                map.confidence[y * w + x] = FILLED_CONFIDENCE;
            }
        }
    }
    // Rows with nothing at all: take the column's value.
    for x in 0..w {
        let col: Vec<f32> = (0..h).map(|y| map.disparity[y * w + x]).collect();
        if let Some(v) = col
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .reduce(f32::min)
        {
            for y in 0..h {
                if !map.disparity[y * w + x].is_finite() {
                    map.disparity[y * w + x] = v;
                    map.confidence[y * w + x] = FILLED_CONFIDENCE;
                }
            }
        }
    }
}

/// Refines `map` with `guide` (RGB, same size).
pub fn refine(map: &DisparityMap, guide: &ImageF32, opts: &RefineOptions) -> DisparityMap {
    let mut src = map.clone();
    if opts.fill_holes {
        fill_background(&mut src);
    }
    let (w, h) = (map.width as usize, map.height as usize);
    let r = opts.radius as i64;
    let ks: Vec<f64> = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (dx, dy)))
        .map(|(dx, dy)| (-((dx * dx + dy * dy) as f64) / (2.0 * opts.sigma_space.powi(2))).exp())
        .collect();
    let inv_c = 1.0 / (2.0 * opts.sigma_colour.powi(2));
    let g = &guide.data;
    let rows: Vec<(Vec<f32>, Vec<f32>)> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut disp = vec![f32::NAN; w];
            let mut conf = vec![0.0f32; w];
            let mut s: Vec<(f32, f64)> = Vec::with_capacity(ks.len());
            for x in 0..w {
                s.clear();
                let pc = &g[(y * w + x) * 3..(y * w + x) * 3 + 3];
                for dy in -r..=r {
                    let yy = y as i64 + dy;
                    if yy < 0 || yy >= h as i64 {
                        continue;
                    }
                    for dx in -r..=r {
                        let xx = x as i64 + dx;
                        if xx < 0 || xx >= w as i64 {
                            continue;
                        }
                        let q = yy as usize * w + xx as usize;
                        let d = src.disparity[q];
                        if !d.is_finite() {
                            continue;
                        }
                        let qc = &g[q * 3..q * 3 + 3];
                        let dc2: f32 = (0..3).map(|k| (qc[k] - pc[k]).powi(2)).sum();
                        let wk = ks[((dy + r) * (2 * r + 1) + dx + r) as usize]
                            * (-(dc2 as f64) * inv_c).exp()
                            * src.confidence[q].max(1e-3) as f64;
                        s.push((d, wk));
                    }
                }
                if s.is_empty() {
                    continue;
                }
                s.sort_by(|a, b| a.0.total_cmp(&b.0));
                let total: f64 = s.iter().map(|v| v.1).sum();
                let mut acc = 0.0;
                let mut med = s[0].0;
                for v in &s {
                    acc += v.1;
                    if acc >= 0.5 * total {
                        med = v.0;
                        break;
                    }
                }
                let (mut sw, mut swd) = (0.0, 0.0);
                for v in &s {
                    if ((v.0 - med) as f64).abs() <= opts.band {
                        sw += v.1;
                        swd += v.1 * v.0 as f64;
                    }
                }
                disp[x] = (swd / sw) as f32;
                conf[x] = (sw / total) as f32 * src.confidence[y * w + x].max(FILLED_CONFIDENCE);
            }
            (disp, conf)
        })
        .collect();
    let mut out = DisparityMap::new(map.width, map.height);
    for (y, (d, c)) in rows.into_iter().enumerate() {
        out.disparity[y * w..(y + 1) * w].copy_from_slice(&d);
        out.confidence[y * w..(y + 1) * w].copy_from_slice(&c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edge_follows_colour_and_holes_take_the_background() {
        // Left half dark at disparity 1, right half bright at disparity 3; one outlier and a
        // hole on each side.
        let (w, h) = (32u32, 16u32);
        let mut guide = ImageF32::new(w, h, 3);
        let mut map = DisparityMap::new(w, h);
        for y in 0..h as usize {
            for x in 0..w as usize {
                let right = x >= 16;
                let v = if right { 0.9 } else { 0.1 };
                guide.data[(y * 32 + x) * 3..(y * 32 + x) * 3 + 3].copy_from_slice(&[v, v, v]);
                map.disparity[y * 32 + x] = if right { 3.0 } else { 1.0 };
                map.confidence[y * 32 + x] = 0.5;
            }
        }
        map.disparity[8 * 32 + 5] = 2.5; // outlier
        map.disparity[8 * 32 + 15] = f32::NAN; // hole at the edge (left side)
        map.disparity[4 * 32 + 20] = f32::NAN; // hole inside the right surface
        let out = refine(&map, &guide, &RefineOptions::new(0.1));
        assert!(
            (out.disparity[8 * 32 + 5] - 1.0).abs() < 1e-4,
            "outlier {}",
            out.disparity[8 * 32 + 5]
        );
        assert!(
            (out.disparity[8 * 32 + 15] - 1.0).abs() < 1e-4,
            "edge hole {}",
            out.disparity[8 * 32 + 15]
        );
        assert!(
            (out.disparity[8 * 32 + 16] - 3.0).abs() < 1e-4,
            "edge {}",
            out.disparity[8 * 32 + 16]
        );
        assert!(
            (out.disparity[4 * 32 + 20] - 3.0).abs() < 1e-4,
            "hole {}",
            out.disparity[4 * 32 + 20]
        );
        assert_eq!(out.coverage(), 1.0);
    }
}
