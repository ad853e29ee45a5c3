//! LENSMODEL_STEREOGRAPHIC `[fx, fy, cx, cy]`: with `|p|` the norm and θ the angle off the
//! optical axis, `u = cx + fx·2x/(|p| + z)`, `v = cy + fy·2y/(|p| + z)` (image radius
//! `2f tan(θ/2)`).
//!
//! **Valid region:** every direction with θ < π, including points behind the image plane
//! (z ≤ 0), since a stereographic fisheye can see past 90°; only the backward axis itself
//! (θ = π, `|p| + z = 0`) has no image. The unprojection is closed form.

use super::{Projection, MAX_PARAMS};

/// `|p| + z`, computed without cancellation when z < 0 (`(|p| + z)(|p| − z) = x² + y²`).
#[inline(always)]
fn denom(rho2: f64, z: f64, n: f64) -> f64 {
    if z >= 0.0 {
        n + z
    } else {
        rho2 / (n - z)
    }
}

#[inline]
/// With `JAC = false` only `q` is computed (the Jacobians are left zero).
pub(super) fn project_jac<const JAC: bool>(params: &[f64], p: [f64; 3]) -> Option<Projection> {
    let [x, y, z] = p;
    if !x.is_finite() || !y.is_finite() || !z.is_finite() {
        return None;
    }
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    let rho2 = x * x + y * y;
    let n = (rho2 + z * z).sqrt();
    if !(n > 0.0) || !n.is_finite() {
        return None;
    }
    let d = denom(rho2, z, n);
    if !(d > 0.0) {
        return None;
    }
    let id = 1.0 / d;
    let (a, b) = (2.0 * x * id, 2.0 * y * id);
    let q = [cx + fx * a, cy + fy * b];
    if !q[0].is_finite() || !q[1].is_finite() {
        return None;
    }
    if !JAC {
        return Some(Projection {
            q,
            dq_dp: [[0.0; 3]; 2],
            dq_dparams: [[0.0; MAX_PARAMS]; 2],
        });
    }
    // dD/dp = (x/n, y/n, D/n) (z/n + 1 = D/n, stable for z < 0 too).
    let inn = 1.0 / n;
    let (ddx, ddy, ddz) = (x * inn, y * inn, d * inn);
    // d(2x/D)/dp = 2 e_x / D − (2x/D²) dD/dp.
    let (ga, gb) = (a * id, b * id);
    let dq_dp = [
        [fx * (2.0 * id - ga * ddx), -fx * ga * ddy, -fx * ga * ddz],
        [-fy * gb * ddx, fy * (2.0 * id - gb * ddy), -fy * gb * ddz],
    ];
    let mut dq_dparams = [[0.0; MAX_PARAMS]; 2];
    dq_dparams[0][0] = a;
    dq_dparams[0][2] = 1.0;
    dq_dparams[1][1] = b;
    dq_dparams[1][3] = 1.0;
    Some(Projection {
        q,
        dq_dp,
        dq_dparams,
    })
}

/// Closed form: with `(a, b)` the normalized pixel and `s² = (a² + b²)/4 = tan²(θ/2)`, the unit
/// ray is `(a, b, 1 − s²)/(1 + s²)`.
pub(super) fn unproject(params: &[f64], q: [f64; 2]) -> Option<[f64; 3]> {
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    if fx == 0.0 || fy == 0.0 {
        return None;
    }
    let (a, b) = ((q[0] - cx) / fx, (q[1] - cy) / fy);
    let s2 = 0.25 * (a * a + b * b);
    if !s2.is_finite() {
        return None;
    }
    let inv = 1.0 / (1.0 + s2);
    let ray = [a * inv, b * inv, (1.0 - s2) * inv];
    // For huge s² the ray is (≈0, ≈0, −1): still finite; renormalize against rounding.
    let n = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
    (n > 0.0 && n.is_finite()).then(|| [ray[0] / n, ray[1] / n, ray[2] / n])
}

/// Taylor series of `2 tan(θ/2)/θ − 1` in θ², the KB4 coefficients of a stereographic lens
/// (k1 = 1/12, k2 = 1/120, k3 = 17/20160, k4 = 31/362880).
pub(super) const KB4_TAYLOR: [f64; 4] = [1.0 / 12.0, 1.0 / 120.0, 17.0 / 20160.0, 31.0 / 362880.0];
