//! LENSMODEL_KB4 (Kannala–Brandt, = OpenCV's `cv2.fisheye`) `[fx, fy, cx, cy, k1, k2, k3, k4]`:
//! with `ρ = √(x² + y²)` and `θ = atan2(ρ, z)`,
//!
//! ```text
//! θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)
//! u = fx · (θ_d/ρ) · x + cx,   v = fy · (θ_d/ρ) · y + cy
//! ```
//!
//! For z > 0 this is exactly OpenCV's `(θ_d/r)·x/z` with `r = ρ/z`; using `atan2` extends it
//! past 90°.
//!
//! **Valid region:** θ below the first zero of `dθ_d/dθ = 1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸`
//! (checked exactly per point with `radial::positive_on` on `[0, θ²]`) and θ < π.

use super::radial::{positive_on, solve_monotone, valid_limit};
use super::{Projection, ValidMemo, MAX_PARAMS};
use std::f64::consts::PI;

/// Below `ρ/z` = 1e-4 the near-axis quantities `θ/ρ` and `(dF/dρ)/ρ` use their Taylor series
/// (error O((ρ/z)⁴) = 1e-16 relative) instead of formulas that divide by ρ.
const AXIS_SERIES_RATIO: f64 = 1e-4;

/// Tolerance of the θ solve in the unprojection, on θ_d (radians): 4 ulp at θ_d ≈ 2, i.e.
/// 2e-11 px at f = 20000 px.
pub const UNPROJECT_TOL_RAD: f64 = 1e-15;

#[inline(always)]
fn ks(params: &[f64]) -> [f64; 4] {
    [params[4], params[5], params[6], params[7]]
}

#[inline(always)]
fn dthetad_coeffs(k: &[f64; 4]) -> [f64; 5] {
    [1.0, 3.0 * k[0], 5.0 * k[1], 7.0 * k[2], 9.0 * k[3]]
}

/// θ_d(θ)/θ and dθ_d/dθ at t = θ².
#[inline(always)]
fn poly(k: &[f64; 4], t: f64) -> (f64, f64) {
    let p = 1.0 + t * (k[0] + t * (k[1] + t * (k[2] + t * k[3])));
    let dp = 1.0 + t * (3.0 * k[0] + t * (5.0 * k[1] + t * (7.0 * k[2] + t * 9.0 * k[3])));
    (p, dp)
}

#[inline(always)]
fn theta_ok(k: &[f64; 4], theta: f64) -> bool {
    theta < PI && positive_on(&dthetad_coeffs(k), theta * theta)
}

/// [`theta_ok`], answered from `memo` when θ is at or below an angle already verified
/// (validity on `[0, θ]` only shrinks as θ grows).
#[inline(always)]
fn theta_ok_memo(k: &[f64; 4], theta: f64, memo: &mut ValidMemo) -> bool {
    if theta <= memo.valid_upto {
        return true;
    }
    let ok = theta_ok(k, theta);
    if ok {
        memo.valid_upto = theta;
    }
    ok
}

/// Projection only (no Jacobians): the same expressions as [`project_jac`], so the pixel is
/// bit-identical.
#[inline]
pub(super) fn project(params: &[f64], p: [f64; 3], memo: &mut ValidMemo) -> Option<[f64; 2]> {
    let [x, y, z] = p;
    if !x.is_finite() || !y.is_finite() || !z.is_finite() {
        return None;
    }
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    let k = ks(params);
    let rho2 = x * x + y * y;
    let rho = rho2.sqrt();
    let n2 = rho2 + z * z;
    if !(n2 > 0.0) || !n2.is_finite() {
        return None;
    }
    let theta = rho.atan2(z);
    if !theta_ok_memo(&k, theta, memo) {
        return None;
    }
    let t = theta * theta;
    let pk = 1.0 + t * (k[0] + t * (k[1] + t * (k[2] + t * k[3])));
    let ratio = if z > 0.0 && rho < AXIS_SERIES_RATIO * z {
        let iz = 1.0 / z;
        let w = rho2 * iz * iz;
        (1.0 - w / 3.0) * iz
    } else {
        theta / rho
    };
    let big_f = ratio * pk;
    let q = [fx * big_f * x + cx, fy * big_f * y + cy];
    (q[0].is_finite() && q[1].is_finite()).then_some(q)
}

#[inline]
pub(super) fn project_jac(params: &[f64], p: [f64; 3], memo: &mut ValidMemo) -> Option<Projection> {
    let [x, y, z] = p;
    if !x.is_finite() || !y.is_finite() || !z.is_finite() {
        return None;
    }
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    let k = ks(params);
    let rho2 = x * x + y * y;
    let rho = rho2.sqrt();
    let n2 = rho2 + z * z;
    if !(n2 > 0.0) || !n2.is_finite() {
        return None;
    }
    let theta = rho.atan2(z);
    if !theta_ok_memo(&k, theta, memo) {
        return None;
    }
    let t = theta * theta;
    let (pk, dthd) = poly(&k, t);
    // ratio = θ/ρ; big_f = θ_d/ρ; g = (∂F/∂ρ)/ρ.
    let (ratio, g) = if z > 0.0 && rho < AXIS_SERIES_RATIO * z {
        let iz = 1.0 / z;
        let w = rho2 * iz * iz;
        (
            (1.0 - w / 3.0) * iz,
            2.0 * (k[0] - 1.0 / 3.0) * iz * iz * iz,
        )
    } else {
        let ratio = theta / rho;
        let big_f = ratio * pk;
        (ratio, (dthd * z / n2 - big_f) / rho2)
    };
    let big_f = ratio * pk;
    let df_dz = -dthd / n2;
    let q = [fx * big_f * x + cx, fy * big_f * y + cy];
    if !q[0].is_finite() || !q[1].is_finite() {
        return None;
    }
    let gxy = g * x * y;
    let dq_dp = [
        [fx * (big_f + g * x * x), fx * gxy, fx * x * df_dz],
        [fy * gxy, fy * (big_f + g * y * y), fy * y * df_dz],
    ];
    let mut dq_dparams = [[0.0; MAX_PARAMS]; 2];
    dq_dparams[0][0] = big_f * x;
    dq_dparams[0][2] = 1.0;
    dq_dparams[1][1] = big_f * y;
    dq_dparams[1][3] = 1.0;
    // ∂θ_d/∂k_i = θ^(2i+1), so ∂u/∂k_i = fx x (θ/ρ) t^i.
    let (ux, vy) = (fx * x * ratio, fy * y * ratio);
    let mut tp = t;
    for col in 4..8 {
        dq_dparams[0][col] = ux * tp;
        dq_dparams[1][col] = vy * tp;
        tp *= t;
    }
    Some(Projection {
        q,
        dq_dp,
        dq_dparams,
    })
}

/// Solves θ_d(θ) = |(a, b)| for θ on the monotone branch (safeguarded Newton), then builds
/// the ray `(sin θ · â, sin θ · b̂, cos θ)`.
pub(super) fn unproject(params: &[f64], q: [f64; 2]) -> Option<[f64; 3]> {
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    if fx == 0.0 || fy == 0.0 {
        return None;
    }
    let (a, b) = ((q[0] - cx) / fx, (q[1] - cy) / fy);
    if !a.is_finite() || !b.is_finite() {
        return None;
    }
    let k = ks(params);
    let thd = a.hypot(b);
    if thd == 0.0 {
        return Some([0.0, 0.0, 1.0]);
    }
    let eval = |theta: f64| {
        if !theta_ok(&k, theta) {
            return None;
        }
        let (pk, dp) = poly(&k, theta * theta);
        Some((theta * pk, dp))
    };
    let theta = solve_monotone(eval, thd, thd.min(0.5 * PI), PI, UNPROJECT_TOL_RAD)?;
    let (st, ct) = theta.sin_cos();
    Some([st * a / thd, st * b / thd, ct])
}

/// θ (radians) up to which θ_d is increasing, capped at π (see the module docs).
pub(super) fn valid_theta(params: &[f64]) -> f64 {
    let k = ks(params);
    // `theta_ok` is false at π itself, so search the largest representable θ below it.
    let cap = PI * (1.0 - f64::EPSILON);
    let th = valid_limit(|th| theta_ok(&k, th), cap);
    if th >= cap {
        PI
    } else {
        th
    }
}

/// Least-squares KB4 distortion `[k1..k4]` whose `θ_d(θ)` best matches `radius(θ)` (an image
/// radius in focal units) over θ ∈ [0, θ_max], sampled at `FIT_SAMPLES` angles. `None` when the
/// normal equations are singular (θ_max ≈ 0) or the input is not finite.
pub(super) fn fit_radial(radius: impl Fn(f64) -> f64, theta_max: f64) -> Option<[f64; 4]> {
    /// Enough samples to pin a degree-9 odd polynomial many times over.
    const FIT_SAMPLES: usize = 64;
    if !(theta_max > 0.0) || !theta_max.is_finite() {
        return None;
    }
    // Basis θ³, θ⁵, θ⁷, θ⁹ against radius(θ) − θ; columns scaled by θ_max^(2i+1) so the
    // normal matrix stays well conditioned.
    let mut ata = [[0.0; 4]; 4];
    let mut atb = [0.0; 4];
    for s in 1..=FIT_SAMPLES {
        let u = s as f64 / FIT_SAMPLES as f64;
        let theta = u * theta_max;
        let target = radius(theta) / theta_max - u;
        if !target.is_finite() {
            return None;
        }
        let basis = [u.powi(3), u.powi(5), u.powi(7), u.powi(9)];
        for i in 0..4 {
            atb[i] += basis[i] * target;
            for j in 0..4 {
                ata[i][j] += basis[i] * basis[j];
            }
        }
    }
    let sol = solve4(ata, atb)?;
    let mut k = [0.0; 4];
    let t = theta_max * theta_max;
    let mut tp = t;
    for i in 0..4 {
        k[i] = sol[i] / tp;
        tp *= t;
    }
    k.iter().all(|v| v.is_finite()).then_some(k)
}

/// Gaussian elimination with partial pivoting on a 4x4 system.
fn solve4(mut m: [[f64; 4]; 4], mut rhs: [f64; 4]) -> Option<[f64; 4]> {
    /// Pivots below this (relative to the largest entry) mean a singular fit.
    const PIVOT_REL_MIN: f64 = 1e-14;
    let scale = m.iter().flatten().fold(0.0_f64, |acc, v| acc.max(v.abs()));
    if !(scale > 0.0) {
        return None;
    }
    for col in 0..4 {
        let piv = (col..4).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))?;
        if !(m[piv][col].abs() > PIVOT_REL_MIN * scale) {
            return None;
        }
        m.swap(col, piv);
        rhs.swap(col, piv);
        for row in col + 1..4 {
            let f = m[row][col] / m[col][col];
            for c in col..4 {
                m[row][c] -= f * m[col][c];
            }
            rhs[row] -= f * rhs[col];
        }
    }
    let mut x = [0.0; 4];
    for row in (0..4).rev() {
        let mut s = rhs[row];
        for c in row + 1..4 {
            s -= m[row][c] * x[c];
        }
        x[row] = s / m[row][row];
    }
    Some(x)
}
