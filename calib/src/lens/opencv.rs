//! LENSMODEL_OPENCV4 / 5 / 8 / 12, one implementation generic over the number of distortion
//! coefficients `N` (4, 5, 8, 12); absent coefficients are zero.
//!
//! Parameters (mrcal order): `fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4`. With
//! `a = x/z`, `b = y/z`, `t = r² = a² + b²`:
//!
//! ```text
//! s  = (1 + k1 t + k2 t² + k3 t³) / (1 + k4 t + k5 t² + k6 t³)
//! a' = a s + 2 p1 a b + p2 (t + 2a²) + s1 t + s2 t²
//! b' = b s + p1 (t + 2b²) + 2 p2 a b + s3 t + s4 t²
//! u  = fx a' + cx,   v = fy b' + cy
//! ```
//!
//! **Valid region.** The radial map `r ↦ r s(r)` must be increasing and its denominator
//! positive. With `num(t)`, `den(t)` the two cubics, `d(r s)/dr = M(t) / den(t)²` where
//! `M(t) = num·den + 2t (num'·den − num·den')` (degree ≤ 6 in `t`). A point is valid when
//! `M > 0` and `den > 0` on all of `[0, t]`, checked exactly per point with
//! `radial::positive_on`; the valid radius is the first zero of `M` or `den`. Tangential
//! and thin-prism terms are not part of the check (they are small by construction); the
//! unprojection still rejects pixels where the full 2-D map folds (Jacobian determinant ≤ 0).

use super::radial::{positive_on, solve_monotone, valid_limit};
use super::{Projection, ValidMemo, MAX_PARAMS};

/// Newton iteration cap for the 2-D undistortion. Started from the exact radial solution it
/// converges in 3-6 steps; 50 leaves room for strong tangential terms.
pub const UNPROJECT_MAX_ITERS: usize = 50;

/// Undistortion tolerance on the normalized residual, relative to `1 + r_distorted`. At
/// f = 20000 px this is 2e-10 px; one polishing step after it brings the residual to
/// rounding level.
pub const UNPROJECT_TOL: f64 = 1e-14;

/// Step halvings tried when a Newton step leaves the valid region or increases the residual.
const LINE_SEARCH_HALVINGS: usize = 30;

/// Normalized radius searched for the fold by `valid_radius` (θ = 89.994°); a lens with no
/// fold below it reports `f64::INFINITY`.
pub const VALID_RADIUS_SEARCH_CAP: f64 = 1e4;

/// Distortion coefficients in mrcal order, zero-padded to OPENCV12.
#[derive(Clone, Copy, Debug)]
pub(super) struct Coeffs {
    k: [f64; 6],
    p1: f64,
    p2: f64,
    s: [f64; 4],
}

impl Coeffs {
    #[inline(always)]
    pub(super) fn from_params<const N: usize>(params: &[f64]) -> Self {
        let g = |i: usize| {
            if i < N {
                params.get(4 + i).copied().unwrap_or(0.0)
            } else {
                0.0
            }
        };
        Coeffs {
            k: [g(0), g(1), g(4), g(5), g(6), g(7)],
            p1: g(2),
            p2: g(3),
            s: [g(8), g(9), g(10), g(11)],
        }
    }

    /// `num(t)` and `den(t)` coefficients (ascending powers).
    #[inline(always)]
    fn num_den(&self) -> ([f64; 4], [f64; 4]) {
        let k = &self.k;
        ([1.0, k[0], k[1], k[2]], [1.0, k[3], k[4], k[5]])
    }

    /// True when the radial map is increasing with a positive denominator on `[0, t]`.
    #[inline]
    pub(super) fn radial_ok<const N: usize>(&self, t: f64) -> bool {
        let (num, den) = self.num_den();
        let dnum = [num[1], 2.0 * num[2], 3.0 * num[3]];
        let dden = [den[1], 2.0 * den[2], 3.0 * den[3]];
        let mut m = [0.0; 7];
        for i in 0..4 {
            for j in 0..4 {
                m[i + j] += num[i] * den[j];
            }
        }
        for i in 0..3 {
            for j in 0..4 {
                // 2t (num'·den − num·dden): shift by one power.
                m[i + j + 1] += 2.0 * (dnum[i] * den[j] - num[j] * dden[i]);
            }
        }
        let rational = N >= 8;
        (!rational || positive_on(&den, t)) && positive_on(&m, t)
    }
}

/// The distorted normalized point and its 2x2 Jacobian w.r.t. `(a, b)`.
struct Distorted {
    ad: f64,
    bd: f64,
    /// `[[da'/da, da'/db], [db'/da, db'/db]]`
    j: [[f64; 2]; 2],
    /// Radial scale `s` and the terms needed for the parameter Jacobian.
    s: f64,
    inv_den: f64,
    t: f64,
}

#[inline(always)]
fn distort(c: &Coeffs, a: f64, b: f64) -> Distorted {
    let k = &c.k;
    let t = a * a + b * b;
    let num = 1.0 + t * (k[0] + t * (k[1] + t * k[2]));
    let den = 1.0 + t * (k[3] + t * (k[4] + t * k[5]));
    let dnum = k[0] + t * (2.0 * k[1] + t * 3.0 * k[2]);
    let dden = k[3] + t * (2.0 * k[4] + t * 3.0 * k[5]);
    let inv_den = 1.0 / den;
    let s = num * inv_den;
    // ds/dt
    let ds = (dnum - s * dden) * inv_den;
    let [s1, s2, s3, s4] = c.s;
    let (p1, p2) = (c.p1, c.p2);
    let ad = a * s + 2.0 * p1 * a * b + p2 * (t + 2.0 * a * a) + t * (s1 + s2 * t);
    let bd = b * s + p1 * (t + 2.0 * b * b) + 2.0 * p2 * a * b + t * (s3 + s4 * t);
    // d/dt of the prism terms.
    let dpa = s1 + 2.0 * s2 * t;
    let dpb = s3 + 2.0 * s4 * t;
    // dt/da = 2a, dt/db = 2b.
    let da_da = s + 2.0 * a * a * ds + 2.0 * p1 * b + 6.0 * p2 * a + 2.0 * a * dpa;
    let da_db = 2.0 * a * b * ds + 2.0 * p1 * a + 2.0 * p2 * b + 2.0 * b * dpa;
    let db_da = 2.0 * a * b * ds + 2.0 * p1 * a + 2.0 * p2 * b + 2.0 * a * dpb;
    let db_db = s + 2.0 * b * b * ds + 6.0 * p1 * b + 2.0 * p2 * a + 2.0 * b * dpb;
    Distorted {
        ad,
        bd,
        j: [[da_da, da_db], [db_da, db_db]],
        s,
        inv_den,
        t,
    }
}

/// The validity check of `project*`, answered from `memo` when `t` is at or below a radius²
/// already verified (validity on `[0, t]` only shrinks as `t` grows).
#[inline(always)]
fn valid_t<const N: usize>(c: &Coeffs, t: f64, memo: &mut ValidMemo) -> bool {
    if !t.is_finite() {
        return false;
    }
    if t <= memo.valid_upto {
        return true;
    }
    let ok = c.radial_ok::<N>(t);
    if ok {
        memo.valid_upto = t;
    }
    ok
}

/// Projection only (no Jacobians): the same expressions as [`project_jac`], so the pixel is
/// bit-identical.
#[inline(always)]
pub(super) fn project<const N: usize>(
    params: &[f64],
    p: [f64; 3],
    memo: &mut ValidMemo,
) -> Option<[f64; 2]> {
    let [x, y, z] = p;
    if !(z > 0.0) || !x.is_finite() || !y.is_finite() || !z.is_finite() {
        return None;
    }
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    let c = Coeffs::from_params::<N>(params);
    let iz = 1.0 / z;
    let (a, b) = (x * iz, y * iz);
    let k = &c.k;
    let t = a * a + b * b;
    if !valid_t::<N>(&c, t, memo) {
        return None;
    }
    let num = 1.0 + t * (k[0] + t * (k[1] + t * k[2]));
    let den = 1.0 + t * (k[3] + t * (k[4] + t * k[5]));
    let s = num * (1.0 / den);
    let [s1, s2, s3, s4] = c.s;
    let (p1, p2) = (c.p1, c.p2);
    let ad = a * s + 2.0 * p1 * a * b + p2 * (t + 2.0 * a * a) + t * (s1 + s2 * t);
    let bd = b * s + p1 * (t + 2.0 * b * b) + 2.0 * p2 * a * b + t * (s3 + s4 * t);
    let q = [fx * ad + cx, fy * bd + cy];
    (q[0].is_finite() && q[1].is_finite()).then_some(q)
}

#[inline(always)]
pub(super) fn project_jac<const N: usize>(
    params: &[f64],
    p: [f64; 3],
    memo: &mut ValidMemo,
) -> Option<Projection> {
    let [x, y, z] = p;
    if !(z > 0.0) || !x.is_finite() || !y.is_finite() || !z.is_finite() {
        return None;
    }
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    let c = Coeffs::from_params::<N>(params);
    let iz = 1.0 / z;
    let (a, b) = (x * iz, y * iz);
    let d = distort(&c, a, b);
    if !valid_t::<N>(&c, d.t, memo) {
        return None;
    }
    let q = [fx * d.ad + cx, fy * d.bd + cy];
    if !q[0].is_finite() || !q[1].is_finite() {
        return None;
    }
    // dq/dp = diag(f) · J · d(a,b)/dp, d(a,b)/dp = [[1/z, 0, −a/z], [0, 1/z, −b/z]].
    let mut dq_dp = [[0.0; 3]; 2];
    for (row, f) in [(0, fx), (1, fy)] {
        let (ja, jb) = (d.j[row][0], d.j[row][1]);
        dq_dp[row] = [f * ja * iz, f * jb * iz, -f * (ja * a + jb * b) * iz];
    }
    let mut dq_dparams = [[0.0; MAX_PARAMS]; 2];
    dq_dparams[0][0] = d.ad;
    dq_dparams[0][2] = 1.0;
    dq_dparams[1][1] = d.bd;
    dq_dparams[1][3] = 1.0;
    let t = d.t;
    let (t2, t3) = (t * t, t * t * t);
    // Radial numerator terms k1 k2 k3 (indices 4, 5, 8): d s/dk = tⁱ/den.
    let fa = fx * a * d.inv_den;
    let fb = fy * b * d.inv_den;
    for (col, tp) in [(4, t), (5, t2), (8, t3)] {
        if col < 4 + N {
            dq_dparams[0][col] = fa * tp;
            dq_dparams[1][col] = fb * tp;
        }
    }
    // Tangential p1 p2 (indices 6, 7).
    dq_dparams[0][6] = fx * 2.0 * a * b;
    dq_dparams[1][6] = fy * (t + 2.0 * b * b);
    dq_dparams[0][7] = fx * (t + 2.0 * a * a);
    dq_dparams[1][7] = fy * 2.0 * a * b;
    if N >= 8 {
        // Denominator k4 k5 k6 (indices 9, 10, 11): d s/dk = −s tⁱ/den.
        for (col, tp) in [(9, t), (10, t2), (11, t3)] {
            dq_dparams[0][col] = -fa * d.s * tp;
            dq_dparams[1][col] = -fb * d.s * tp;
        }
    }
    if N >= 12 {
        dq_dparams[0][12] = fx * t;
        dq_dparams[0][13] = fx * t2;
        dq_dparams[1][14] = fy * t;
        dq_dparams[1][15] = fy * t2;
    }
    Some(Projection {
        q,
        dq_dp,
        dq_dparams,
    })
}

/// Inverts the distortion: an exact radial solve (monotone branch only) seeds a damped 2-D
/// Newton iteration on the full map, kept inside the valid region.
pub(super) fn unproject<const N: usize>(params: &[f64], q: [f64; 2]) -> Option<[f64; 3]> {
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    if fx == 0.0 || fy == 0.0 {
        return None;
    }
    let (ad, bd) = ((q[0] - cx) / fx, (q[1] - cy) / fy);
    if !ad.is_finite() || !bd.is_finite() {
        return None;
    }
    let c = Coeffs::from_params::<N>(params);
    let rd = ad.hypot(bd);
    let scale = 1.0 + rd;
    let tol = UNPROJECT_TOL * scale;

    // Radial seed: r s(r) = r_d on [0, fold).
    let radial = |r: f64| {
        let t = r * r;
        if !c.radial_ok::<N>(t) {
            return None;
        }
        let (num, den) = c.num_den();
        let n = 1.0 + t * (num[1] + t * (num[2] + t * num[3]));
        let dn = num[1] + t * (2.0 * num[2] + t * 3.0 * num[3]);
        let m = 1.0 + t * (den[1] + t * (den[2] + t * den[3]));
        let dm = den[1] + t * (2.0 * den[2] + t * 3.0 * den[3]);
        let s = n / m;
        let ds = (dn - s * dm) / m;
        Some((r * s, s + 2.0 * t * ds))
    };
    let r0 = solve_monotone(radial, rd, rd, VALID_RADIUS_SEARCH_CAP, tol)?;
    let (mut a, mut b) = if rd > 0.0 {
        (ad * r0 / rd, bd * r0 / rd)
    } else {
        (0.0, 0.0)
    };

    let residual = |a: f64, b: f64| {
        let d = distort(&c, a, b);
        (d.ad - ad, d.bd - bd, d)
    };
    let (mut ea, mut eb, mut d) = residual(a, b);
    let mut err = ea.hypot(eb);
    let mut converged = false;
    for _ in 0..UNPROJECT_MAX_ITERS {
        if !err.is_finite() {
            return None;
        }
        let was_converged = converged;
        converged = err <= tol;
        if was_converged {
            break;
        }
        let [[j00, j01], [j10, j11]] = d.j;
        let det = j00 * j11 - j01 * j10;
        if !(det > 0.0) {
            // The full map folds here: no unique inverse.
            return None;
        }
        let sa = (j11 * ea - j01 * eb) / det;
        let sb = (j00 * eb - j10 * ea) / det;
        let mut step = 1.0;
        let mut improved = false;
        for _ in 0..LINE_SEARCH_HALVINGS {
            let (na, nb) = (a - step * sa, b - step * sb);
            let t = na * na + nb * nb;
            if t.is_finite() && c.radial_ok::<N>(t) {
                let (nea, neb, nd) = residual(na, nb);
                let nerr = nea.hypot(neb);
                if nerr < err || (converged && nerr <= err) {
                    (a, b, ea, eb, d, err) = (na, nb, nea, neb, nd, nerr);
                    improved = true;
                    break;
                }
            }
            step *= 0.5;
        }
        if !improved {
            // Rounding floor (or a failed polish): done if within tolerance.
            break;
        }
    }
    if !(err <= tol) {
        return None;
    }
    let n = (a * a + b * b + 1.0).sqrt();
    Some([a / n, b / n, 1.0 / n])
}

/// Normalized radius up to which the radial map is monotone (see the module docs);
/// `f64::INFINITY` when there is no fold below [`VALID_RADIUS_SEARCH_CAP`].
pub(super) fn valid_radius<const N: usize>(params: &[f64]) -> f64 {
    let c = Coeffs::from_params::<N>(params);
    let r = valid_limit(|r| c.radial_ok::<N>(r * r), VALID_RADIUS_SEARCH_CAP);
    if r >= VALID_RADIUS_SEARCH_CAP {
        f64::INFINITY
    } else {
        r
    }
}
