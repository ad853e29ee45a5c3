//! Lens models, shared by the simulator (rendering through the *true* model) and the solver.
//!
//! Names and parameter order follow mrcal (`LENSMODEL_OPENCV8`: fx fy cx cy k1 k2 p1 p2 k3 k4 k5
//! k6) so `.cameramodel` files round-trip with mrcal's tools. A point in the camera frame is
//! `p = (x, y, z)`, x right, y down, z forward, metres; a pixel is `q = (u, v)` with pixel
//! centres at integer coordinates.
//!
//! One file per model family: `pinhole`, [`opencv`] (OPENCV4/5/8/12, generic over the
//! number of coefficients), [`stereographic`], [`kb4`], [`splined`] (mrcal's configured
//! `LENSMODEL_SPLINED_STEREOGRAPHIC_…`, whose sparse control-value Jacobian does not fit
//! [`Projection`]: see [`Lens::project_jac_splined`]); `radial` holds the shared validity
//! check and 1-D solver. Dispatch is one `match` per call; the per-point math is
//! monomorphized, allocation-free and never panics (bad input gives `None`).
//!
//! **Valid region.** Every model defines where it is radially monotonic (see
//! [`Lens::valid_radius`]); `project` returns `None` outside it, so neither the solver nor a
//! renderer ever uses a fold-over region, and `unproject` only returns rays inside it.
//! Perspective models (PINHOLE, OPENCV*) need z > 0; the wide models (STEREOGRAPHIC, KB4)
//! measure validity by the angle θ off the axis and accept points behind the image plane
//! (z ≤ 0) while θ is inside their region (a 245°-diagonal fisheye sees them).

// `!(x > 0.0)` is deliberate throughout: it rejects NaN along with non-positive values.
// Index loops mirror the formulas (polynomial coefficients, Jacobian columns).
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

use serde::{Deserialize, Serialize};
use std::ops::Range;
use thiserror::Error;

pub mod kb4;
pub mod opencv;
mod pinhole;
mod radial;
pub mod splined;
pub mod stereographic;

pub use splined::{Config as SplinedConfig, SplinedProjection};

/// The largest parameter vector of any model (OPENCV12: 4 core + 12 distortion).
pub const MAX_PARAMS: usize = 16;

/// The lens models Parallax knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum LensModelKind {
    /// `[fx, fy, cx, cy]`
    Pinhole,
    /// `[fx, fy, cx, cy, k1, k2, p1, p2]`
    OpenCv4,
    /// `[fx, fy, cx, cy, k1, k2, p1, p2, k3]`
    OpenCv5,
    /// `[fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6]` (rational radial)
    OpenCv8,
    /// OPENCV8 + thin prism `s1 s2 s3 s4`
    OpenCv12,
    /// `[fx, fy, cx, cy]`, radius = 2 f tan(θ/2)
    Stereographic,
    /// Kannala–Brandt / OpenCV fisheye `[fx, fy, cx, cy, k1, k2, k3, k4]`
    Kb4,
    /// mrcal's `LENSMODEL_SPLINED_STEREOGRAPHIC_…`: `[fx, fy, cx, cy]` then `Nx·Ny` knots of
    /// `(Δu_x, Δu_y)` (see [`splined`]). Not in [`LensModelKind::ALL`] (it is configured).
    SplinedStereographic(SplinedConfig),
}

/// A projection with its analytic Jacobians.
#[derive(Clone, Copy, Debug)]
pub struct Projection {
    /// Pixel `(u, v)`.
    pub q: [f64; 2],
    /// `dq/dp`: row per pixel coordinate, column per camera-frame coordinate.
    pub dq_dp: [[f64; 3]; 2],
    /// `dq/dparams`: row per pixel coordinate; only the first `num_params()` columns are used.
    pub dq_dparams: [[f64; MAX_PARAMS]; 2],
}

/// One intrinsics column of a projection Jacobian: `(parameter index, [∂q_x, ∂q_y])`.
pub type IntrinsicColumn = (usize, [f64; 2]);

/// How far out one lens's valid region has been verified for its current parameters: the
/// largest value of the model's radial variable (r² = (x/z)² + (y/z)² for OPENCV*, θ for KB4)
/// at which the exact check passed. Validity holds on an interval `[0, edge)`, so any point
/// at or below it is valid without re-running the check; the answer is the same either way.
#[derive(Clone, Copy, Debug)]
pub struct ValidMemo {
    valid_upto: f64,
}

impl Default for ValidMemo {
    /// Nothing verified yet.
    fn default() -> Self {
        ValidMemo {
            valid_upto: f64::NEG_INFINITY,
        }
    }
}

/// Errors building a lens.
#[derive(Debug, Error, PartialEq)]
pub enum LensError {
    #[error("unknown lens model `{0}`")]
    UnknownModel(String),
    #[error("lens model {model}: expected {expected} parameters, got {got}")]
    ParamCount {
        model: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("lens model {model}: parameter {index} ({name}) is not finite")]
    NonFinite {
        model: &'static str,
        index: usize,
        name: &'static str,
    },
    #[error("lens model `{name}`: {why}")]
    BadConfig { name: String, why: String },
    #[error("cannot convert lens model {from} to {to}")]
    Conversion {
        from: &'static str,
        to: &'static str,
    },
}

/// Parameter groups as index ranges into `Lens::params`, so a solver can lock a group.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamGroups {
    /// `fx, fy`
    pub focal: Range<usize>,
    /// `cx, cy`
    pub principal_point: Range<usize>,
    /// Everything after the core four (empty for PINHOLE and STEREOGRAPHIC).
    pub distortion: Range<usize>,
}

impl LensModelKind {
    /// Every model, in the order of the model-selection ladder.
    pub const ALL: [LensModelKind; 7] = [
        LensModelKind::Pinhole,
        LensModelKind::OpenCv4,
        LensModelKind::OpenCv5,
        LensModelKind::OpenCv8,
        LensModelKind::OpenCv12,
        LensModelKind::Stereographic,
        LensModelKind::Kb4,
    ];

    /// mrcal's name (`LENSMODEL_…`); KB4 has no mrcal equivalent and is `LENSMODEL_KB4`.
    pub fn mrcal_name(self) -> &'static str {
        match self {
            LensModelKind::Pinhole => "LENSMODEL_PINHOLE",
            LensModelKind::OpenCv4 => "LENSMODEL_OPENCV4",
            LensModelKind::OpenCv5 => "LENSMODEL_OPENCV5",
            LensModelKind::OpenCv8 => "LENSMODEL_OPENCV8",
            LensModelKind::OpenCv12 => "LENSMODEL_OPENCV12",
            LensModelKind::Stereographic => "LENSMODEL_STEREOGRAPHIC",
            LensModelKind::Kb4 => "LENSMODEL_KB4",
            LensModelKind::SplinedStereographic(c) => c.interned_name(),
        }
    }

    /// Parses mrcal's name (with or without the `LENSMODEL_` prefix, any case).
    /// A splined name needs its configuration (`…_order=3_Nx=16_Ny=12_fov_x_deg=120`).
    pub fn from_name(name: &str) -> Result<Self, LensError> {
        if let Some(cfg) = splined::parse_name(name)? {
            return Ok(LensModelKind::SplinedStereographic(cfg));
        }
        let upper = name.trim().to_ascii_uppercase();
        let bare = upper.strip_prefix("LENSMODEL_").unwrap_or(&upper);
        LensModelKind::ALL
            .into_iter()
            .find(|k| k.mrcal_name().strip_prefix("LENSMODEL_") == Some(bare))
            .ok_or_else(|| LensError::UnknownModel(name.to_string()))
    }

    /// Parameter names in order.
    pub fn param_names(self) -> &'static [&'static str] {
        const CORE: [&str; 4] = ["fx", "fy", "cx", "cy"];
        match self {
            LensModelKind::Pinhole | LensModelKind::Stereographic => &CORE,
            LensModelKind::OpenCv4 => &["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"],
            LensModelKind::OpenCv5 => &["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"],
            LensModelKind::OpenCv8 => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
            ],
            LensModelKind::OpenCv12 => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2",
                "s3", "s4",
            ],
            LensModelKind::Kb4 => &["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"],
            LensModelKind::SplinedStereographic(c) => c.interned_param_names(),
        }
    }

    /// Number of parameters.
    pub fn num_params(self) -> usize {
        match self {
            LensModelKind::SplinedStereographic(c) => c.num_params(),
            _ => self.param_names().len(),
        }
    }

    /// The splined configuration, for the splined model.
    pub fn splined(self) -> Option<SplinedConfig> {
        match self {
            LensModelKind::SplinedStereographic(c) => Some(c),
            _ => None,
        }
    }

    /// Index ranges of the focal, principal-point and distortion parameters.
    pub fn param_groups(self) -> ParamGroups {
        ParamGroups {
            focal: 0..2,
            principal_point: 2..4,
            distortion: 4..self.num_params(),
        }
    }

    /// True for the models meant for wide fields (fisheyes): STEREOGRAPHIC, KB4 and the
    /// splined stereographic. Their valid region is an angle θ off the axis and may extend
    /// past 90°.
    pub fn is_wide(self) -> bool {
        matches!(
            self,
            LensModelKind::Stereographic
                | LensModelKind::Kb4
                | LensModelKind::SplinedStereographic(_)
        )
    }

    /// True when `self`'s parameters are a prefix of `bigger`'s with the extra ones neutral at
    /// zero (the ladder PINHOLE → OPENCV4 → OPENCV5 → OPENCV8 → OPENCV12), so
    /// [`Lens::expand_to`] is exact. A model expands to itself.
    pub fn expands_to(self, bigger: LensModelKind) -> bool {
        fn rung(k: LensModelKind) -> Option<u8> {
            match k {
                LensModelKind::Pinhole => Some(0),
                LensModelKind::OpenCv4 => Some(1),
                LensModelKind::OpenCv5 => Some(2),
                LensModelKind::OpenCv8 => Some(3),
                LensModelKind::OpenCv12 => Some(4),
                LensModelKind::Stereographic
                | LensModelKind::Kb4
                | LensModelKind::SplinedStereographic(_) => None,
            }
        }
        self == bigger || matches!((rung(self), rung(bigger)), (Some(a), Some(b)) if a <= b)
    }
}

/// A lens: a model and its parameters (validated length, finite values).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lens {
    pub kind: LensModelKind,
    pub params: Vec<f64>,
}

impl Lens {
    /// Builds a lens, checking the parameter count and that every parameter is finite.
    pub fn new(kind: LensModelKind, params: Vec<f64>) -> Result<Self, LensError> {
        if params.len() != kind.num_params() {
            return Err(LensError::ParamCount {
                model: kind.mrcal_name(),
                expected: kind.num_params(),
                got: params.len(),
            });
        }
        if let Some(index) = params.iter().position(|v| !v.is_finite()) {
            return Err(LensError::NonFinite {
                model: kind.mrcal_name(),
                index,
                name: kind.param_names()[index],
            });
        }
        Ok(Lens { kind, params })
    }

    /// Projects a camera-frame point to a pixel. `None` behind the camera or outside the
    /// model's valid region. Computes no Jacobians; the pixel is bit-identical to
    /// [`Lens::project_jac`]'s.
    #[inline]
    pub fn project(&self, p_in_cam: [f64; 3]) -> Option<[f64; 2]> {
        self.project_memo(p_in_cam, &mut ValidMemo::default())
    }

    /// [`Lens::project`] for many points through the same parameters: `memo` remembers how
    /// far out the valid region has been verified, so most points skip the exact check.
    /// Start each batch with `ValidMemo::default()`; reuse a memo only while the parameters
    /// stay the same.
    #[inline(always)]
    pub fn project_memo(&self, p_in_cam: [f64; 3], memo: &mut ValidMemo) -> Option<[f64; 2]> {
        let params = self.params.as_slice();
        if params.len() != self.kind.num_params() {
            return None;
        }
        match self.kind {
            LensModelKind::Pinhole => pinhole::project_jac(params, p_in_cam).map(|p| p.q),
            LensModelKind::OpenCv4 => opencv::project::<4>(params, p_in_cam, memo),
            LensModelKind::OpenCv5 => opencv::project::<5>(params, p_in_cam, memo),
            LensModelKind::OpenCv8 => opencv::project::<8>(params, p_in_cam, memo),
            LensModelKind::OpenCv12 => opencv::project::<12>(params, p_in_cam, memo),
            LensModelKind::Stereographic => {
                stereographic::project_jac::<false>(params, p_in_cam).map(|p| p.q)
            }
            LensModelKind::Kb4 => kb4::project(params, p_in_cam, memo),
            LensModelKind::SplinedStereographic(c) => splined::project(&c, params, p_in_cam),
        }
    }

    /// Projects with analytic Jacobians w.r.t. the point and the parameters. `None` for
    /// non-finite input, behind the camera (perspective models), outside the valid region,
    /// or when `params` has the wrong length (the fields are public).
    #[inline]
    pub fn project_jac(&self, p_in_cam: [f64; 3]) -> Option<Projection> {
        self.project_jac_memo(p_in_cam, &mut ValidMemo::default())
    }

    /// [`Lens::project_jac`] with a validity memo (see [`Lens::project_memo`]). Always
    /// inlined: returned by value, the 300-byte [`Projection`] was copied on every call of
    /// the solver's inner loop (7 % of a solve in `memmove`).
    #[inline(always)]
    pub fn project_jac_memo(&self, p_in_cam: [f64; 3], memo: &mut ValidMemo) -> Option<Projection> {
        let params = self.params.as_slice();
        if params.len() != self.kind.num_params() {
            return None;
        }
        match self.kind {
            LensModelKind::Pinhole => pinhole::project_jac(params, p_in_cam),
            LensModelKind::OpenCv4 => opencv::project_jac::<4>(params, p_in_cam, memo),
            LensModelKind::OpenCv5 => opencv::project_jac::<5>(params, p_in_cam, memo),
            LensModelKind::OpenCv8 => opencv::project_jac::<8>(params, p_in_cam, memo),
            LensModelKind::OpenCv12 => opencv::project_jac::<12>(params, p_in_cam, memo),
            LensModelKind::Stereographic => stereographic::project_jac::<true>(params, p_in_cam),
            LensModelKind::Kb4 => kb4::project_jac(params, p_in_cam, memo),
            // Only the core columns fit `Projection`; the spline's are in
            // [`Lens::project_jac_splined`] / [`Lens::project_jac_sparse`].
            LensModelKind::SplinedStereographic(c) => {
                splined::project_jac(&c, params, p_in_cam).map(|s| s.proj)
            }
        }
    }

    /// The splined model's projection with its sparse control-value Jacobian; `None` for
    /// other models and where [`Lens::project_jac`] gives `None`.
    #[inline]
    pub fn project_jac_splined(&self, p_in_cam: [f64; 3]) -> Option<SplinedProjection> {
        let c = self.kind.splined()?;
        if self.params.len() != c.num_params() {
            return None;
        }
        splined::project_jac(&c, &self.params, p_in_cam)
    }

    /// Projection with the intrinsics Jacobian as `(parameter index, [∂q_x, ∂q_y])` for
    /// every column that can be non-zero: all `num_params()` columns for the dense models,
    /// the core and the patch's control values for the splined one. Allocates; the solver's
    /// inner loop uses [`Lens::project_jac_memo`] / [`Lens::project_jac_splined`].
    pub fn project_jac_sparse(
        &self,
        p_in_cam: [f64; 3],
    ) -> Option<(Projection, Vec<IntrinsicColumn>)> {
        if self.kind.splined().is_some() {
            let s = self.project_jac_splined(p_in_cam)?;
            let cols = s
                .intrinsic_columns(self.params[0], self.params[1])
                .collect();
            return Some((s.proj, cols));
        }
        let pr = self.project_jac(p_in_cam)?;
        let cols = (0..self.params.len())
            .map(|i| (i, [pr.dq_dparams[0][i], pr.dq_dparams[1][i]]))
            .collect();
        Some((pr, cols))
    }

    /// Unit ray in the camera frame for a pixel; `None` for non-finite input, a zero focal
    /// length, a pixel outside the image of the valid region, or (OPENCV*, KB4) when the
    /// iterative inversion does not converge (see [`opencv::UNPROJECT_MAX_ITERS`],
    /// [`opencv::UNPROJECT_TOL`], [`kb4::UNPROJECT_TOL_RAD`]). Closed form for PINHOLE and
    /// STEREOGRAPHIC.
    pub fn unproject(&self, q: [f64; 2]) -> Option<[f64; 3]> {
        let params = self.params.as_slice();
        if params.len() != self.kind.num_params() || !q[0].is_finite() || !q[1].is_finite() {
            return None;
        }
        match self.kind {
            LensModelKind::Pinhole => pinhole::unproject(params, q),
            LensModelKind::OpenCv4 => opencv::unproject::<4>(params, q),
            LensModelKind::OpenCv5 => opencv::unproject::<5>(params, q),
            LensModelKind::OpenCv8 => opencv::unproject::<8>(params, q),
            LensModelKind::OpenCv12 => opencv::unproject::<12>(params, q),
            LensModelKind::Stereographic => stereographic::unproject(params, q),
            LensModelKind::Kb4 => kb4::unproject(params, q),
            LensModelKind::SplinedStereographic(c) => splined::unproject(&c, params, q),
        }
    }

    /// Edge of the valid (radially monotonic) region in the model's own radial variable:
    /// - PINHOLE: `f64::INFINITY` (normalized radius; any z > 0 is valid);
    /// - OPENCV*: the normalized radius `r = |(x/z, y/z)|` at the first zero of
    ///   `d(r·s(r))/dr` or of the rational denominator, found by bisection on the same exact
    ///   predicate `project` uses; `f64::INFINITY` if none below
    ///   [`opencv::VALID_RADIUS_SEARCH_CAP`];
    /// - KB4: the angle θ (radians) at the first zero of `dθ_d/dθ`, at most π;
    /// - STEREOGRAPHIC: π (radians).
    ///
    /// Points strictly inside it project; the edge itself does not.
    pub fn valid_radius(&self) -> f64 {
        let params = self.params.as_slice();
        if params.len() != self.kind.num_params() {
            return 0.0;
        }
        match self.kind {
            LensModelKind::Pinhole => f64::INFINITY,
            LensModelKind::OpenCv4 => opencv::valid_radius::<4>(params),
            LensModelKind::OpenCv5 => opencv::valid_radius::<5>(params),
            LensModelKind::OpenCv8 => opencv::valid_radius::<8>(params),
            LensModelKind::OpenCv12 => opencv::valid_radius::<12>(params),
            LensModelKind::Stereographic | LensModelKind::SplinedStereographic(_) => {
                std::f64::consts::PI
            }
            LensModelKind::Kb4 => kb4::valid_theta(params),
        }
    }

    /// [`Lens::valid_radius`] as an angle θ off the optical axis (radians): `atan(r)` for the
    /// perspective models, θ itself for the wide ones.
    pub fn valid_angle_rad(&self) -> f64 {
        let r = self.valid_radius();
        if self.kind.is_wide() {
            r
        } else {
            r.atan()
        }
    }

    /// True when the camera-frame point lies inside the valid region (the check `project`
    /// makes; a point there may still project outside the image).
    pub fn is_in_valid_region(&self, p_in_cam: [f64; 3]) -> bool {
        self.project(p_in_cam).is_some()
    }

    /// The same lens in a bigger model of the ladder PINHOLE → OPENCV4 → OPENCV5 → OPENCV8 →
    /// OPENCV12, the extra coefficients zero (identical projection). Errors for other pairs.
    pub fn expand_to(&self, bigger: LensModelKind) -> Result<Lens, LensError> {
        if !self.kind.expands_to(bigger) || self.params.len() != self.kind.num_params() {
            return Err(LensError::Conversion {
                from: self.kind.mrcal_name(),
                to: bigger.mrcal_name(),
            });
        }
        let mut params = self.params.clone();
        params.resize(bigger.num_params(), 0.0);
        Lens::new(bigger, params)
    }

    /// A KB4 seed for a STEREOGRAPHIC lens (same fx fy cx cy): the least-squares fit of
    /// `θ_d(θ)` to `2 tan(θ/2)` over θ ∈ [0, `theta_max_rad`] (the field the data covers;
    /// `theta_max_rad` ≤ 2.5 rad keeps the fit monotone); when the fit is degenerate
    /// (`theta_max_rad` ≈ 0 or not finite) the Taylor coefficients of `2 tan(θ/2)` are used,
    /// which are exact near the axis. A KB4 lens is returned unchanged; other models error.
    pub fn to_kb4_seed(&self, theta_max_rad: f64) -> Result<Lens, LensError> {
        let err = || LensError::Conversion {
            from: self.kind.mrcal_name(),
            to: LensModelKind::Kb4.mrcal_name(),
        };
        match self.kind {
            LensModelKind::Kb4 => Ok(self.clone()),
            LensModelKind::Stereographic if self.params.len() == 4 => {
                let k = kb4::fit_radial(|th| 2.0 * (0.5 * th).tan(), theta_max_rad)
                    .unwrap_or(stereographic::KB4_TAYLOR);
                let mut params = self.params.clone();
                params.extend_from_slice(&k);
                Lens::new(LensModelKind::Kb4, params)
            }
            _ => Err(err()),
        }
    }
}
