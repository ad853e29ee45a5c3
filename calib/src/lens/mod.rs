//! Lens models, shared by the simulator (rendering through the *true* model) and the solver.
//!
//! Names and parameter order follow mrcal (`LENSMODEL_OPENCV8`: fx fy cx cy k1 k2 p1 p2 k3 k4 k5
//! k6) so `.cameramodel` files round-trip with mrcal's tools. A point in the camera frame is
//! `p = (x, y, z)`, x right, y down, z forward, metres; a pixel is `q = (u, v)` with pixel
//! centres at integer coordinates.
//!
//! SKELETON: only PINHOLE is implemented here; the other models are being added.

use serde::{Deserialize, Serialize};
use thiserror::Error;

mod pinhole;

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
        }
    }

    /// Parses mrcal's name (with or without the `LENSMODEL_` prefix, any case).
    pub fn from_name(name: &str) -> Result<Self, LensError> {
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
        }
    }

    /// Number of parameters.
    pub fn num_params(self) -> usize {
        self.param_names().len()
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
    /// model's valid region.
    pub fn project(&self, p_in_cam: [f64; 3]) -> Option<[f64; 2]> {
        self.project_jac(p_in_cam).map(|pr| pr.q)
    }

    /// Projects with analytic Jacobians w.r.t. the point and the parameters.
    pub fn project_jac(&self, p_in_cam: [f64; 3]) -> Option<Projection> {
        match self.kind {
            LensModelKind::Pinhole => pinhole::project_jac(&self.params, p_in_cam),
            _ => todo!("lens model {:?}", self.kind),
        }
    }

    /// Unit ray in the camera frame for a pixel; `None` where the model cannot be inverted.
    pub fn unproject(&self, q: [f64; 2]) -> Option<[f64; 3]> {
        match self.kind {
            LensModelKind::Pinhole => pinhole::unproject(&self.params, q),
            _ => todo!("lens model {:?}", self.kind),
        }
    }
}
