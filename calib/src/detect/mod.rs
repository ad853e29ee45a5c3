//! Calibration-target detection: chessboards and Kalibr AprilGrids, pure Rust.
//!
//! **Why our own detectors.** `crate-probes.md` measured the Rust candidates: `chess-corners`
//! 2.1 (2 min build) finds corners but not the grid, its ordering or orientation, so the
//! hard half would still be ours; `aprilgrid` 0.8 detects Kalibr grids well but takes 8 min to
//! build, too slow for CI on 2 shared cores. Both detectors here use only the image buffers of
//! `parallax-core` and build in seconds.
//!
//! * [`ChessboardDetector`]: Hessian saddle response → ring test (exactly four colour changes
//!   around the point, giving the two edge directions) → grid growth along the edges with
//!   local (quadratic-aware) extrapolation, so strong distortion and partial views work →
//!   pruning of grown corners that disagree with their neighbours, and rejection of grids
//!   whose cells are not the board's squares (a sheared lattice basis under strong
//!   foreshortening) → sub-pixel refinement on a smoothed crop around each corner → ids (see
//!   [`ChessboardOrientation`] for the numbering rule; a placement on the board must agree
//!   with the printed colours to count as anchored).
//!
//! Cost (800x600, 9x6 board, one thread): a separable blur and the saddle response over the
//! whole image, then work per response maximum (a one-step quadratic fit on pixels, the ring
//! test) and per corner (crop, blur, refinement); `tests/detect_speed.rs` times it.
//! * [`AprilgridDetector`]: local-contrast threshold → dark connected components → quads →
//!   tag36h11 decoding (4 rotations, Hamming ≤ 2) → edge-line refinement of the tag sides and
//!   corners as line intersections → corner ids `tag·4 + k` as in [`Target::Aprilgrid`].
//!
//! Pixel convention: (0, 0) is the centre of the top-left pixel (OpenCV's and FORMAT.md's).

mod aprilgrid;
mod chessboard;
mod filter;
pub mod imageio;
mod saddle;
pub mod synth;

pub use aprilgrid::AprilgridDetector;
pub use chessboard::{ChessboardDetector, ChessboardOrientation, CornerRefinement};
pub use filter::GrayImage;

use crate::target::Target;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// One detected target point: its id (as in [`Target::point`]) and its sub-pixel image position.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointObservation {
    pub id: usize,
    /// Pixel (u, v), pixel centres at integers.
    pub q: [f64; 2],
}

/// Everything a detector found of one target in one image.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Detected points, sorted by id, each id at most once.
    pub points: Vec<PointObservation>,
    /// True when the ids are absolute board ids. A partial chessboard whose position on the
    /// board cannot be pinned down (no board edge seen along an axis) is numbered from the
    /// board's first row/column along that axis and has `anchored = false`: its ids are
    /// consistent within the image (a rigid in-plane shift of the board, absorbed by the
    /// board pose) but not across cameras.
    pub anchored: bool,
}

impl Observation {
    /// Point positions indexed by id (`None` where unobserved), length `target.num_points()`.
    pub fn dense(&self, target: &Target) -> Vec<Option<[f64; 2]>> {
        let mut out = vec![None; target.num_points()];
        for p in &self.points {
            if let Some(slot) = out.get_mut(p.id) {
                *slot = Some(p.q);
            }
        }
        out
    }
}

/// Errors of detection.
#[derive(Debug, Error, PartialEq)]
pub enum DetectError {
    #[error("{detector} detector cannot detect a {target} target")]
    WrongTarget {
        detector: &'static str,
        target: &'static str,
    },
    #[error("image is {width}x{height}, too small to detect anything (need ≥ {min}x{min})")]
    TooSmall { width: u32, height: u32, min: u32 },
}

/// A target detector. `Ok(None)` when the target is not found (not an error).
pub trait Detector: Send + Sync {
    fn detect(
        &self,
        image: &GrayImage,
        target: &Target,
    ) -> Result<Option<Observation>, DetectError>;
}

/// The default detector for a target. Chessboards are numbered by their printed colours where
/// those decide (rows + cols odd), so every camera of an array gives a corner the same id.
pub fn detector_for(target: &Target) -> Box<dyn Detector> {
    detector_with(target, CornerRefinement::default())
}

/// [`detector_for`] with a chosen chessboard corner refinement (AprilGrids ignore it).
pub fn detector_with(target: &Target, refinement: CornerRefinement) -> Box<dyn Detector> {
    match target {
        Target::Chessboard { .. } => Box::new(ChessboardDetector {
            orientation: ChessboardOrientation::Colour,
            refinement,
        }),
        Target::Aprilgrid { .. } => Box::new(AprilgridDetector::default()),
    }
}

fn target_name(target: &Target) -> &'static str {
    match target {
        Target::Chessboard { .. } => "chessboard",
        Target::Aprilgrid { .. } => "aprilgrid",
    }
}

/// Smallest image side the detectors accept: below this no 3x3 grid of corners fits.
const MIN_IMAGE_SIDE: u32 = 16;

fn check_size(image: &GrayImage) -> Result<(), DetectError> {
    if image.width < MIN_IMAGE_SIDE || image.height < MIN_IMAGE_SIDE {
        return Err(DetectError::TooSmall {
            width: image.width,
            height: image.height,
            min: MIN_IMAGE_SIDE,
        });
    }
    Ok(())
}
