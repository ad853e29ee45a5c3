//! The closed loop of a guided calibration session: ask the [`Guide`] for the next board pose,
//! have it shown (a person holding the board, a robot, or the simulator rendering it), feed the
//! detections back, and stop when the guide says `done` — or fail clearly when it never does.
//!
//! The loop owns no camera and no detector: `show` is the caller's, so the demo, the daemon's
//! tests and the closed-loop accuracy test all drive the same code.

use serde::Serialize;
use thiserror::Error;

use super::{Guide, GuideError, GuideReport, PoseSuggestion, View};

/// The default pose budget: twice the demo's fixed 40-pose dance. A guidance that needs more
/// than the dance it is meant to replace has failed, and the loop says so instead of running on.
pub const DEFAULT_MAX_GUIDED_POSES: usize = 80;

/// Suggestions in a row whose frameset the guide does not accept (board not found, or not
/// moved) before the loop gives up: one miss is a detector failure on an awkward pose, three
/// in a row mean the suggestions cannot be shown.
pub const MAX_REJECTED_IN_A_ROW: usize = 3;

/// Options of [`run_guided`].
#[derive(Clone, Debug)]
pub struct GuidedRunOptions {
    /// Accepted poses (the initial ones included) after which the loop fails with
    /// [`GuidedRunError::NotDone`].
    pub max_poses: usize,
    /// See [`MAX_REJECTED_IN_A_ROW`].
    pub max_rejected_in_a_row: usize,
}

impl Default for GuidedRunOptions {
    fn default() -> Self {
        GuidedRunOptions {
            max_poses: DEFAULT_MAX_GUIDED_POSES,
            max_rejected_in_a_row: MAX_REJECTED_IN_A_ROW,
        }
    }
}

/// One step of the loop: the state after a suggestion was shown.
#[derive(Clone, Debug, Serialize)]
pub struct GuidedStep {
    /// Accepted poses after this step.
    pub poses: usize,
    /// Whether the shown frameset became a new pose.
    pub accepted: bool,
    /// The worst σ the guide predicted for the suggestion (px).
    pub predicted_worst_sigma_px: Option<f64>,
    /// The worst σ after re-solving with what was actually seen (px).
    pub worst_sigma_px: Option<f64>,
}

/// A finished guided session.
#[derive(Clone, Debug, Serialize)]
pub struct GuidedRun {
    /// Poses accepted before the first suggestion.
    pub initial_poses: usize,
    /// The worst σ those poses gave (px; `None` when they did not solve).
    pub initial_worst_sigma_px: Option<f64>,
    /// Poses accepted in all (initial + guided).
    pub poses: usize,
    /// Suggestions shown (accepted or not).
    pub shown: usize,
    pub steps: Vec<GuidedStep>,
    /// The guide's last report (`done` is true).
    pub report: GuideReport,
}

/// Why a guided session stopped before `done`.
#[derive(Debug, Error)]
pub enum GuidedRunError<E: std::error::Error + 'static> {
    #[error(transparent)]
    Guide(#[from] GuideError),
    #[error("guided calibration: showing suggestion {shown} failed: {source}")]
    Show {
        shown: usize,
        #[source]
        source: E,
    },
    #[error("guided calibration: no suggestion after {poses} poses: {status}")]
    NoSuggestion { poses: usize, status: String },
    #[error(
        "guided calibration: not done after {poses} poses (budget {max_poses}); worst σ {} px; {status}",
        worst_sigma_px.map_or("unknown".to_string(), |s| format!("{s:.3}"))
    )]
    NotDone {
        poses: usize,
        max_poses: usize,
        worst_sigma_px: Option<f64>,
        status: String,
    },
    #[error(
        "guided calibration: {rejected} suggestions in a row were not accepted as new poses \
         (board not found or not moved) at {poses} poses"
    )]
    Stuck { rejected: usize, poses: usize },
}

/// Runs the loop from the guide's current state (the caller adds the initial framesets, e.g. a
/// few free poses, before calling). `show` gets each suggestion and returns what every camera
/// detected (one [`View`] per camera, as [`Guide::add_frameset`] takes them).
pub fn run_guided<E, F>(
    guide: &mut Guide,
    opts: &GuidedRunOptions,
    mut show: F,
) -> Result<GuidedRun, GuidedRunError<E>>
where
    E: std::error::Error + 'static,
    F: FnMut(&PoseSuggestion) -> Result<Vec<View>, E>,
{
    let initial_poses = guide.poses();
    let mut report = guide.update();
    let initial_worst_sigma_px = report.worst_sigma_px;
    let mut steps = Vec::new();
    let mut shown = 0;
    let mut rejected = 0;
    while !report.done {
        if guide.poses() >= opts.max_poses {
            return Err(GuidedRunError::NotDone {
                poses: guide.poses(),
                max_poses: opts.max_poses,
                worst_sigma_px: report.worst_sigma_px,
                status: report.status,
            });
        }
        let Some(next) = report.next_pose.as_ref() else {
            return Err(GuidedRunError::NoSuggestion {
                poses: guide.poses(),
                status: report.status,
            });
        };
        shown += 1;
        let views = show(next).map_err(|source| GuidedRunError::Show { shown, source })?;
        let predicted = next.predicted_worst_sigma_px;
        let accepted = guide.add_frameset(views)?;
        if accepted {
            rejected = 0;
            report = guide.update();
        } else {
            rejected += 1;
            if rejected >= opts.max_rejected_in_a_row {
                return Err(GuidedRunError::Stuck {
                    rejected,
                    poses: guide.poses(),
                });
            }
        }
        steps.push(GuidedStep {
            poses: guide.poses(),
            accepted,
            predicted_worst_sigma_px: predicted,
            worst_sigma_px: report.worst_sigma_px,
        });
    }
    Ok(GuidedRun {
        initial_poses,
        initial_worst_sigma_px,
        poses: guide.poses(),
        shown,
        steps,
        report,
    })
}
