//! Errors of the reconstruction crate.

use std::path::PathBuf;
use thiserror::Error;

/// Everything that can fail while reading datasets, training or writing results.
#[derive(Debug, Error)]
pub enum ReconError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: bad JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: PNG decode: {message}")]
    PngDecode { path: PathBuf, message: String },
    #[error("{path}: PNG encode: {message}")]
    PngEncode { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Dataset { path: PathBuf, message: String },
    #[error("lens: {0}")]
    Lens(#[from] parallax_calib::LensError),
    #[error("invalid configuration: {0}")]
    Config(String),
    /// No Vulkan adapter (no loader, no ICD, or no device): GPU paths are unavailable.
    #[error("no GPU adapter: {0}")]
    NoGpuAdapter(String),
    #[error("GPU: {0}")]
    Gpu(String),
    /// Refused before reading: not a regular file, too large, or over the pixel budget.
    #[error(transparent)]
    Limit(#[from] parallax_core::limits::LimitError),
    /// A dataset's views cannot be joined with a calibration folder (a camera it lacks, no
    /// view of the reference camera in a frameset, a crop instead of a scaled frame).
    #[error("calibration {dir}: {message}")]
    Join { dir: PathBuf, message: String },
    /// A calibration folder that does not read.
    #[error(transparent)]
    Calibration(#[from] parallax_calib::calibration::CalibError),
    /// A rig file that does not load.
    #[error(transparent)]
    Rig(#[from] parallax_core::RigError),
    /// An external tool (e.g. Python OpenCV for the `opencv` inpainters) failed or is missing.
    #[error("external tool: {0}")]
    Tool(String),
}

impl ReconError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ReconError::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn dataset(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        ReconError::Dataset {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// Result alias for this crate.
pub type Result<T, E = ReconError> = std::result::Result<T, E>;
