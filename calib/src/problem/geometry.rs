//! Rotation with its analytic Jacobian in the Rodrigues parameterisation (mrcal's `r`).

use glam::{DMat3, DVec3};
use parallax_core::pose::rodrigues_to_matrix;

/// Below this angle (rad) `R ≈ I + [r]×` and `d(Rv)/dr ≈ −[v]×` to f64 precision of the
/// Jacobian (the exact form divides by θ²).
const SMALL_ANGLE_RAD: f64 = 1e-7;

/// Skew matrix `[v]×` (so `[v]× w = v × w`).
pub fn skew(v: DVec3) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(0.0, v.z, -v.y),
        DVec3::new(-v.z, 0.0, v.x),
        DVec3::new(v.y, -v.x, 0.0),
    )
}

/// `R(r) v` and `d(R(r) v)/dr` (columns = derivative w.r.t. r_x, r_y, r_z), given `R = R(r)`.
///
/// Closed form (Gallego & Yezzi 2015): `d(Rv)/dr = −R [v]× (r rᵀ + (Rᵀ − I)[r]×) / θ²`.
pub fn rotate_jac(r: [f64; 3], rot: &DMat3, v: DVec3) -> (DVec3, DMat3) {
    let rv = *rot * v;
    let rr = DVec3::from(r);
    let th2 = rr.length_squared();
    if th2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD {
        return (rv, -skew(v));
    }
    let outer = DMat3::from_cols(rr * rr.x, rr * rr.y, rr * rr.z);
    let m = outer + (rot.transpose() - DMat3::IDENTITY) * skew(rr);
    let d = -(*rot * skew(v) * m) * (1.0 / th2);
    (rv, d)
}

/// The factor `J(r)` of `d(R(r) v)/dr = −[R v]× J(r)`, given `R = R(r)`: independent of `v`
/// (from [`rotate_jac`], since `R [v]× = [R v]× R`, `J = R (r rᵀ + (Rᵀ − I)[r]×) / θ²`), so a
/// sum over many rotations of terms linear in `d(R v)/dr` can be formed once for every `R v`.
/// The identity below [`SMALL_ANGLE_RAD`] (there `R = I` to f64 precision of the Jacobian).
pub fn rotate_jac_factor(r: [f64; 3], rot: &DMat3) -> DMat3 {
    let rr = DVec3::from(r);
    let th2 = rr.length_squared();
    if th2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD {
        return DMat3::IDENTITY;
    }
    let outer = DMat3::from_cols(rr * rr.x, rr * rr.y, rr * rr.z);
    let m = outer + (rot.transpose() - DMat3::IDENTITY) * skew(rr);
    *rot * m * (1.0 / th2)
}

/// `R(r)` with `d(R v)/dr` factored per rotation: `d(Rv)/dr = Σ_k v_k G_k` where
/// `G_k = −R [e_k]× (r rᵀ + (Rᵀ − I)[r]×)/θ²` depends only on r (27 FMAs per point instead of
/// the 3×3 products of [`rotate_jac`]).
#[derive(Clone, Copy, Debug)]
pub struct RotJac {
    pub r: DMat3,
    g: [DMat3; 3],
}

impl RotJac {
    pub fn new(r: [f64; 3]) -> RotJac {
        let m = rot(r);
        let rr = DVec3::from(r);
        let th2 = rr.length_squared();
        let e = [DVec3::X, DVec3::Y, DVec3::Z];
        let g = if th2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD {
            e.map(|ek| -skew(ek))
        } else {
            let outer = DMat3::from_cols(rr * rr.x, rr * rr.y, rr * rr.z);
            let mm = (outer + (m.transpose() - DMat3::IDENTITY) * skew(rr)) * (1.0 / th2);
            e.map(|ek| -(m * skew(ek) * mm))
        };
        RotJac { r: m, g }
    }

    /// `(R v, d(R v)/dr)`.
    #[inline]
    pub fn apply(&self, v: DVec3) -> (DVec3, DMat3) {
        (
            self.r * v,
            self.g[0] * v.x + self.g[1] * v.y + self.g[2] * v.z,
        )
    }
}

/// Convenience: rotation matrix of `r`.
pub fn rot(r: [f64; 3]) -> DMat3 {
    rodrigues_to_matrix(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Central differences with h = 1e-6 rad: truncation ~h² ≈ 1e-12, rounding ~ε/h ≈ 1e-10.
    const FD_TOL: f64 = 1e-8;

    #[test]
    fn rotation_jacobian_matches_central_differences() {
        let v = DVec3::new(0.3, -1.2, 2.5);
        for r in [
            [0.1, -0.2, 0.3],
            [2.5, 0.4, -1.0],
            [1e-9, 0.0, 2e-9],
            [0.0; 3],
        ] {
            let (_, d) = rotate_jac(r, &rot(r), v);
            let (_, d2) = RotJac::new(r).apply(v);
            let d3 = -skew(rot(r) * v) * rotate_jac_factor(r, &rot(r));
            let small = DVec3::from(r).length() < SMALL_ANGLE_RAD;
            let e3 = (d - d3)
                .to_cols_array()
                .iter()
                .map(|x| x.abs())
                .fold(0.0, f64::max);
            // Below SMALL_ANGLE_RAD the factor is I and R = I only to O(θ).
            let tol3 = if small { SMALL_ANGLE_RAD * 10.0 } else { 1e-12 };
            assert!(
                e3 < tol3,
                "rotate_jac_factor {r:?}: |d|={e3:e} tol={tol3:e}"
            );
            assert!(
                (d - d2)
                    .to_cols_array()
                    .iter()
                    .map(|x| x.abs())
                    .fold(0.0, f64::max)
                    < 1e-12,
                "RotJac {r:?}"
            );
            for k in 0..3 {
                let h = 1e-6;
                let mut rp = r;
                let mut rm = r;
                rp[k] += h;
                rm[k] -= h;
                let fd = (rot(rp) * v - rot(rm) * v) / (2.0 * h);
                let an = d.col(k);
                let err = (fd - an).length();
                assert!(
                    err < FD_TOL,
                    "r={r:?} k={k}: analytic={an} fd={fd} |d|={err:e} tol={FD_TOL:e}"
                );
            }
        }
    }
}
