//! Rigid transforms. `Rt` is mrcal's `rt`: a Rodrigues rotation vector (unit axis × angle,
//! radians) and a translation (metres). An `Rt` named `a_from_b` maps points in frame `b` to
//! frame `a`: `p_in_a = R(r) · p_in_b + t`.

use glam::{DMat3, DQuat, DVec3};
use serde::{Deserialize, Serialize};

/// Below this rotation angle (rad) the Rodrigues formulas switch to their Taylor series:
/// sin(θ)/θ and (1-cos θ)/θ² lose all precision near 0 in f64 at about θ < 1e-8.
const SMALL_ANGLE_RAD: f64 = 1e-8;

/// A rigid transform `a_from_b` in Rodrigues + translation form.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Rt {
    /// Rodrigues vector: unit axis × angle in radians.
    pub r: [f64; 3],
    /// Translation in metres.
    pub t: [f64; 3],
}

/// Rotation matrix from a Rodrigues vector.
pub fn rodrigues_to_matrix(r: [f64; 3]) -> DMat3 {
    let v = DVec3::from(r);
    let theta = v.length();
    if theta < SMALL_ANGLE_RAD {
        // R ≈ I + [v]x
        return DMat3::from_cols(
            DVec3::new(1.0, v.z, -v.y),
            DVec3::new(-v.z, 1.0, v.x),
            DVec3::new(v.y, -v.x, 1.0),
        );
    }
    DMat3::from_quat(DQuat::from_axis_angle(v / theta, theta))
}

/// Rodrigues vector from a rotation matrix (angle in [0, π]).
pub fn matrix_to_rodrigues(m: DMat3) -> [f64; 3] {
    let q = DQuat::from_mat3(&m).normalize();
    quat_to_rodrigues(q)
}

/// Rodrigues vector from a unit quaternion.
pub fn quat_to_rodrigues(q: DQuat) -> [f64; 3] {
    let q = if q.w < 0.0 { -q } else { q };
    let s = DVec3::new(q.x, q.y, q.z);
    let sin_half = s.length();
    if sin_half < SMALL_ANGLE_RAD {
        return (2.0 * s).to_array();
    }
    let angle = 2.0 * sin_half.atan2(q.w);
    (s * (angle / sin_half)).to_array()
}

/// Unit quaternion (w ≥ 0) from a Rodrigues vector.
pub fn rodrigues_to_quat(r: [f64; 3]) -> DQuat {
    let v = DVec3::from(r);
    let theta = v.length();
    if theta < SMALL_ANGLE_RAD {
        return DQuat::from_xyzw(v.x * 0.5, v.y * 0.5, v.z * 0.5, 1.0).normalize();
    }
    DQuat::from_axis_angle(v / theta, theta)
}

impl Rt {
    /// The identity transform.
    pub const IDENTITY: Rt = Rt {
        r: [0.0; 3],
        t: [0.0; 3],
    };

    /// From rotation matrix and translation.
    pub fn from_rotation_translation(rot: DMat3, t: DVec3) -> Self {
        Rt {
            r: matrix_to_rodrigues(rot),
            t: t.to_array(),
        }
    }

    /// Rotation matrix.
    pub fn rotation(&self) -> DMat3 {
        rodrigues_to_matrix(self.r)
    }

    /// Translation as a vector.
    pub fn translation(&self) -> DVec3 {
        DVec3::from(self.t)
    }

    /// Applies the transform: `p_in_a = R p_in_b + t`.
    pub fn transform(&self, p_in_b: DVec3) -> DVec3 {
        self.rotation() * p_in_b + self.translation()
    }

    /// `self` is `a_from_b`, `other` is `b_from_c`; returns `a_from_c`.
    pub fn compose(&self, b_from_c: &Rt) -> Rt {
        let ra = self.rotation();
        let rb = b_from_c.rotation();
        Rt::from_rotation_translation(ra * rb, ra * b_from_c.translation() + self.translation())
    }

    /// `a_from_b` → `b_from_a`.
    pub fn inverse(&self) -> Rt {
        let rt = self.rotation().transpose();
        Rt::from_rotation_translation(rt, -(rt * self.translation()))
    }

    /// Rotation angle in radians.
    pub fn angle_rad(&self) -> f64 {
        DVec3::from(self.r).length()
    }

    /// 4x4 row-major homogeneous matrix.
    pub fn to_matrix4(&self) -> [[f64; 4]; 4] {
        let m = self.rotation();
        let t = self.t;
        let mut out = [[0.0; 4]; 4];
        for (i, row) in out.iter_mut().take(3).enumerate() {
            for (j, v) in row.iter_mut().take(3).enumerate() {
                *v = m.col(j)[i];
            }
            row[3] = t[i];
        }
        out[3][3] = 1.0;
        out
    }
}

/// JSON form used by the calibration benchmark files (FORMAT.md): Rodrigues, quaternion and
/// translation of the same transform.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RtJson {
    pub rodrigues: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quaternion_wxyz: Option<[f64; 4]>,
    pub translation: [f64; 3],
}

impl From<Rt> for RtJson {
    fn from(rt: Rt) -> Self {
        let q = rodrigues_to_quat(rt.r);
        RtJson {
            rodrigues: rt.r,
            quaternion_wxyz: Some([q.w, q.x, q.y, q.z]),
            translation: rt.t,
        }
    }
}

impl From<&RtJson> for Rt {
    fn from(j: &RtJson) -> Self {
        Rt {
            r: j.rodrigues,
            t: j.translation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Round trips go through trig functions: a few ulps of π.
    const ROUNDTRIP_TOL: f64 = 1e-12;

    #[test]
    fn rodrigues_round_trip() {
        for r in [
            [0.1, -0.2, 0.3],
            [1e-12, 0.0, -1e-12],
            [3.0, 0.5, -0.2],
            [0.0, 0.0, 0.0],
        ] {
            let back = matrix_to_rodrigues(rodrigues_to_matrix(r));
            for k in 0..3 {
                assert!((back[k] - r[k]).abs() < ROUNDTRIP_TOL, "{r:?} -> {back:?}");
            }
            let q = quat_to_rodrigues(rodrigues_to_quat(r));
            for k in 0..3 {
                assert!((q[k] - r[k]).abs() < ROUNDTRIP_TOL, "{r:?} -> {q:?}");
            }
        }
    }

    #[test]
    fn compose_inverse_is_identity() {
        let a = Rt {
            r: [0.3, -0.1, 0.7],
            t: [1.0, 2.0, -0.5],
        };
        let id = a.compose(&a.inverse());
        for k in 0..3 {
            assert!(
                id.r[k].abs() < ROUNDTRIP_TOL && id.t[k].abs() < ROUNDTRIP_TOL,
                "{id:?}"
            );
        }
        let p = DVec3::new(0.2, -0.4, 3.0);
        let q = a.inverse().transform(a.transform(p));
        assert!((q - p).length() < ROUNDTRIP_TOL);
    }
}
