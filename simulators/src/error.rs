//! Errors of the simulators.

use thiserror::Error;

/// What went wrong while simulating or writing simulated data.
#[derive(Debug, Error)]
pub enum SimError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: PNG encoding failed: {message}")]
    Png { path: String, message: String },
    #[error("{path}: JSON encoding failed: {source}")]
    Json {
        path: String,
        source: serde_json::Error,
    },
    #[error("camera {camera}: {source}")]
    Lens {
        camera: u32,
        source: parallax_calib::LensError,
    },
    #[error("option `{field}`: {reason}")]
    InvalidOption { field: &'static str, reason: String },
    #[error("cameramodel: {0}")]
    CameraModel(String),
    #[error("dance: {0}")]
    Dance(String),
}

impl SimError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.display().to_string(),
            source,
        }
    }

    pub(crate) fn invalid(field: &'static str, reason: impl Into<String>) -> Self {
        SimError::InvalidOption {
            field,
            reason: reason.into(),
        }
    }
}
