//! Disparity merging across the neighbours of one view (seed 003 §9.3): a pixel occluded in
//! one neighbour was rejected by that pair's left-right check, or disagrees with the others,
//! and is taken from the pairs that see it.

use super::disparity::{PairDisparity, DEFAULT_LR_TOL_PX};
use super::DisparityMap;

/// Pair estimates within this many pixels of shift (on their own baseline) of the weighted
/// median agree: the left-right tolerance, so two pairs that pass their checks on the same
/// surface always agree.
pub const MERGE_TOL_PX: f64 = DEFAULT_LR_TOL_PX;

/// Merges the pair estimates of one view. Each estimate weighs its confidence times its
/// baseline (a longer baseline measures the same disparity more finely); the result is the
/// weighted mean of the estimates that agree with the weighted median. Confidence = mean
/// confidence of those times the share of the total weight they hold.
pub fn merge(estimates: &[PairDisparity], width: u32, height: u32) -> DisparityMap {
    let mut out = DisparityMap::new(width, height);
    let n = width as usize * height as usize;
    let mut cand: Vec<(f64, f64, f64, f64)> = Vec::with_capacity(estimates.len());
    for p in 0..n {
        cand.clear();
        for e in estimates {
            let d = e.disparity[p];
            if d.is_finite() {
                let c = e.confidence[p].max(1e-3) as f64;
                cand.push((d as f64, c * e.baseline, e.baseline, c));
            }
        }
        if cand.is_empty() {
            continue;
        }
        cand.sort_by(|a, b| a.0.total_cmp(&b.0));
        let total: f64 = cand.iter().map(|c| c.1).sum();
        let mut acc = 0.0;
        let mut median = cand[0].0;
        for c in &cand {
            acc += c.1;
            if acc >= 0.5 * total {
                median = c.0;
                break;
            }
        }
        let (mut sw, mut swd, mut sc, mut k) = (0.0, 0.0, 0.0, 0usize);
        for c in &cand {
            if (c.0 - median).abs() * c.2 <= MERGE_TOL_PX {
                sw += c.1;
                swd += c.1 * c.0;
                sc += c.3;
                k += 1;
            }
        }
        out.disparity[p] = (swd / sw) as f32;
        out.confidence[p] = ((sc / k as f64) * (sw / total)) as f32;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn est(d: &[f32], c: &[f32], baseline: f64) -> PairDisparity {
        PairDisparity {
            disparity: d.to_vec(),
            confidence: c.to_vec(),
            baseline,
        }
    }

    #[test]
    fn occluded_pair_is_outvoted_and_missing_pair_is_filled() {
        let nan = f32::NAN;
        // Pixel 0: three pairs agree on ~2, one (occluded) says 0.5.
        // Pixel 1: only one pair has a value.  Pixel 2: none.
        let e = [
            est(&[2.0, nan, nan], &[0.5, 0.0, 0.0], 1.0),
            est(&[2.1, 3.0, nan], &[0.5, 0.4, 0.0], 1.0),
            est(&[0.5, nan, nan], &[0.9, 0.0, 0.0], 1.0),
            est(&[2.05, nan, nan], &[0.5, 0.0, 0.0], 2.0),
        ];
        let m = merge(&e, 3, 1);
        assert!(
            (m.disparity[0] - 2.04).abs() < 0.03,
            "merged {}",
            m.disparity[0]
        );
        assert!(
            m.confidence[0] > 0.0 && m.confidence[0] < 0.5,
            "conf {}",
            m.confidence[0]
        );
        assert_eq!(m.disparity[1], 3.0);
        assert!(m.disparity[2].is_nan());
    }
}
