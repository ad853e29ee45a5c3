//! Shared radial machinery: exact positivity of a polynomial on an interval (the validity
//! check every projection runs) and a safeguarded 1-D solver for monotone radial maps (the
//! first step of every iterative unprojection).
//!
//! Positivity uses the Bernstein form on `[0, t_max]`: if every Bernstein coefficient is
//! positive the polynomial is positive on the whole interval; if an end coefficient is not,
//! it is not; otherwise the interval is split in half (de Casteljau) and both halves are
//! checked. This is exact up to rounding, allocation-free, and cheap when the polynomial is
//! well away from zero (the usual case: one conversion, no split).

/// Highest polynomial degree handled (OPENCV8's monotonicity numerator is degree 6 in r²).
pub(super) const MAX_DEGREE: usize = 6;

/// Bisection depth of the positivity check. At depth d the sub-interval is `t_max / 2^d`
/// wide, so 40 levels only fail to decide when the polynomial's minimum is within ~1e-24
/// (relative) of zero, i.e. on the fold itself; undecided counts as "not positive".
const POSITIVITY_MAX_DEPTH: u32 = 40;

/// Binomial coefficients C(n, k) for n, k ≤ MAX_DEGREE.
const BINOM: [[f64; MAX_DEGREE + 1]; MAX_DEGREE + 1] = {
    let mut c = [[0.0; MAX_DEGREE + 1]; MAX_DEGREE + 1];
    let mut n = 0;
    while n <= MAX_DEGREE {
        c[n][0] = 1.0;
        let mut k = 1;
        while k <= n {
            c[n][k] = c[n - 1][k - 1] + if k < n { c[n - 1][k] } else { 0.0 };
            k += 1;
        }
        n += 1;
    }
    c
};

/// True when `p(t) = Σ coeffs[i] tⁱ > 0` for every `t ∈ [0, t_max]`. `coeffs.len()` must be
/// at most `MAX_DEGREE + 1` (longer input returns false). Non-finite input returns false.
pub(super) fn positive_on(coeffs: &[f64], t_max: f64) -> bool {
    if !(t_max >= 0.0) || !t_max.is_finite() || coeffs.is_empty() {
        return false;
    }
    // Trim exact trailing zeros: lower degree means tighter Bernstein bounds and less work.
    let mut n = coeffs.len() - 1;
    while n > 0 && coeffs[n] == 0.0 {
        n -= 1;
    }
    if n > MAX_DEGREE {
        return false;
    }
    // Scale to s ∈ [0, 1]: a_i = c_i t_maxⁱ.
    let mut a = [0.0; MAX_DEGREE + 1];
    let mut pow = 1.0;
    for i in 0..=n {
        a[i] = coeffs[i] * pow;
        pow *= t_max;
    }
    // Power → Bernstein: b_j = Σ_{i≤j} C(j,i)/C(n,i) a_i.
    let mut b = [0.0; MAX_DEGREE + 1];
    for j in 0..=n {
        let mut s = 0.0;
        for i in 0..=j {
            s += BINOM[j][i] / BINOM[n][i] * a[i];
        }
        b[j] = s;
    }
    bernstein_positive(&b, n, POSITIVITY_MAX_DEPTH)
}

fn bernstein_positive(b: &[f64; MAX_DEGREE + 1], n: usize, depth: u32) -> bool {
    if b[..=n].iter().all(|&v| v > 0.0) {
        return true;
    }
    if !(b[0] > 0.0) || !(b[n] > 0.0) || depth == 0 {
        return false;
    }
    let mut w = *b;
    let mut left = [0.0; MAX_DEGREE + 1];
    let mut right = [0.0; MAX_DEGREE + 1];
    left[0] = w[0];
    right[n] = w[n];
    for k in 1..=n {
        for i in 0..=n - k {
            w[i] = 0.5 * (w[i] + w[i + 1]);
        }
        left[k] = w[0];
        right[n - k] = w[n - k];
    }
    bernstein_positive(&left, n, depth - 1) && bernstein_positive(&right, n, depth - 1)
}

/// Iteration cap of [`solve_monotone`]: safeguarded Newton falls back to bisection, which
/// halves the bracket each step, so 200 steps reach the resolution of f64 from any bracket.
const MONOTONE_MAX_ITERS: usize = 200;

/// Solves `h(x) = target` for `x ∈ [0, x_cap]` on the increasing branch of `h` that starts
/// at `h(0) = 0`. `eval(x)` returns `Some((h(x), h'(x)))` when `x` is inside the valid
/// (monotone) region and `None` outside it; validity must be monotone in `x` (valid on
/// `[0, x_valid)`). `x0` is the first guess. Returns `None` when `target` lies beyond what
/// the valid branch reaches below `x_cap`, or on non-finite input.
///
/// The result has `|h(x) − target| ≤ tol` or is the smallest bracket f64 can represent.
pub(super) fn solve_monotone<F>(eval: F, target: f64, x0: f64, x_cap: f64, tol: f64) -> Option<f64>
where
    F: Fn(f64) -> Option<(f64, f64)>,
{
    if !target.is_finite() || !(target >= 0.0) {
        return None;
    }
    if target == 0.0 {
        return Some(0.0);
    }
    // Bracket: h(lo) < target on the valid branch; hi is invalid or has h(hi) ≥ target.
    let (h0, dh0) = eval(0.0)?;
    if !(dh0 > 0.0) || h0 != 0.0 {
        return None;
    }
    let mut lo = 0.0;
    let mut hi = x_cap;
    let mut hi_valid_above = false;
    // Newton steps start from the last valid point (quadratic convergence from either side);
    // a step that leaves the bracket is replaced by bisection.
    let mut last = (0.0, h0, dh0);
    let mut x = if x0 > 0.0 && x0 < x_cap {
        x0
    } else {
        0.5 * x_cap
    };
    for _ in 0..MONOTONE_MAX_ITERS {
        match eval(x) {
            Some((h, dh)) if h.is_finite() && dh > 0.0 => {
                if (h - target).abs() <= tol {
                    return Some(x);
                }
                if h < target {
                    lo = x;
                } else {
                    hi = x;
                    hi_valid_above = true;
                }
                last = (x, h, dh);
            }
            _ => hi = x,
        }
        if !(hi > lo) || hi - lo <= f64::EPSILON * hi {
            break;
        }
        let newton = last.0 + (target - last.1) / last.2;
        x = if newton > lo && newton < hi && newton.is_finite() {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if x <= lo || x >= hi {
            break;
        }
    }
    // Converged to a bracket without meeting the tolerance: accept only when the upper end
    // is a valid point above the target (a root lies in the bracket), not a fold or the cap.
    if hi_valid_above {
        Some(0.5 * (lo + hi))
    } else {
        None
    }
}

/// Largest `x ∈ [0, x_cap]` with `valid(x)` true, for a predicate valid on `[0, x_valid)`;
/// `x_cap` itself when valid there. Bisection to f64 resolution.
pub(super) fn valid_limit<F: Fn(f64) -> bool>(valid: F, x_cap: f64) -> f64 {
    if valid(x_cap) {
        return x_cap;
    }
    let (mut lo, mut hi) = (0.0_f64, x_cap);
    while hi - lo > f64::EPSILON * hi {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if valid(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positivity_matches_roots() {
        // (t − 2)² + 0.01 > 0 everywhere; 1 − t has its root at 1.
        let sq = [4.01, -4.0, 1.0];
        assert!(positive_on(&sq, 10.0));
        let lin = [1.0, -1.0];
        assert!(positive_on(&lin, 0.999_999));
        assert!(!positive_on(&lin, 1.000_001));
        // Dips below zero only inside (1.9, 2.1): ends positive, interior negative.
        let dip = [3.99, -4.0, 1.0];
        assert!(positive_on(&dip, 1.8));
        assert!(!positive_on(&dip, 3.0));
        assert!(!positive_on(&[f64::NAN, 1.0], 1.0));
        let limit = valid_limit(|t| positive_on(&lin, t), 10.0);
        assert!((limit - 1.0).abs() <= 1e-15, "limit={limit}");
    }

    #[test]
    fn monotone_solver_finds_root_and_rejects_beyond_fold() {
        // h(x) = x − x³/3 increases on [0, 1) up to h(1) = 2/3.
        let eval = |x: f64| {
            let dh = 1.0 - x * x;
            (dh > 0.0).then_some((x - x * x * x / 3.0, dh))
        };
        let x = solve_monotone(eval, 0.5, 0.5, 10.0, 1e-15).unwrap();
        let h = x - x * x * x / 3.0;
        assert!((h - 0.5).abs() <= 1e-15, "h={h}");
        assert!(solve_monotone(eval, 0.7, 0.7, 10.0, 1e-15).is_none());
    }
}
