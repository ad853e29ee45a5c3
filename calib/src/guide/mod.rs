//! Live calibration guidance: from the target detections seen so far, per-camera coverage
//! (which cells of each image held corners, and at what board tilt), the current projection
//! uncertainty (the calibration re-solved from the views accepted so far, σ from
//! [`crate::uncertainty`]), the next board pose that lowers the worst uncertainty most, and a
//! `done` flag once every camera's worst σ over its useful region is below the target.
//!
//! **Views.** A frameset enters as one detection per camera (board corners by id, or none).
//! While the board is held still, consecutive framesets repeat the same pose with the same
//! noise; counting them as new views would shrink σ without new information, so a frameset
//! is accepted only when the board moved ([`NEW_POSE_MIN_SHIFT_FRAC`]).
//!
//! **Solve.** Every [`Guide::update`] re-solves the whole calibration from the accepted views
//! with the guide's lens model (no model ladder, no cross-validation: those are for the final
//! `parallax calibrate`), so "incremental" means per accepted view, not a recursive filter.
//!
//! **Useful region.** σ is evaluated at the centres of the coverage grid's cells: the image
//! inset by half a cell. The outermost half cell is where no whole board square can be
//! detected and what rectification crops first.
//!
//! **Next pose.** For the worst camera's worst cells, the worst cell of every other camera
//! still above the target, and a few tilts, a board is placed on that camera's line of sight
//! through the cell (at the median distance of the boards it saw, shifted until its image
//! stays inside that camera's image), projected through the current solution into every
//! camera, and added to the problem as a hypothetical view; the candidate whose covariance
//! leaves the least excess over the target (Σ over all cameras' cells of `max(σ − target, 0)²`,
//! ties by the worst σ) is suggested. The residual noise σ stays the one the real views
//! measured. Scoring by the worst σ alone (before) needed 8 + 25 poses on the 4x2 array at
//! 512 px for 0.3 px, the excess 8 + 12 (calib/tests/guide_sim.rs). [`run_guided`] runs the
//! whole loop.

use glam::{DMat3, DVec3};
use parallax_core::pose::RtJson;
use parallax_core::Rt;
use serde::Serialize;
use thiserror::Error;

use crate::calibration::{self, CalibrateOptions, Fit, WarpMode};
use crate::dataset::{Board, CameraSpec, Dataset, Observation, RigTolerance};
use crate::lens::LensModelKind;
use crate::problem::ObsData;
use crate::uncertainty;

/// The default target: a worst-case projection σ of 0.1 px.
pub const DEFAULT_TARGET_UNCERTAINTY_PX: f64 = 0.1;

/// Coverage grid (columns × rows): 8 × 6 cells of a 4:3 image are ~square, and a board filling
/// a third of the field covers about 3 × 2 of them, so each pose moves the picture visibly.
pub const GUIDE_GRID: (usize, usize) = (8, 6);

/// A frameset is a new pose when the corners it shares with the last accepted one moved by
/// more than this fraction of the image diagonal (median over the shared corners of the
/// camera that moved most): 1 % is ~25 px at 2048×1536, far above detector noise (< 1 px) and
/// below what a hand moving the board to a new place does between two previews.
pub const NEW_POSE_MIN_SHIFT_FRAC: f64 = 0.01;

/// Board tilt (deg, normal vs line of sight) from which a view counts as tilted: 15° is where
/// the focal length stops trading off against distance (the calibrator warns below 5°).
pub const TILTED_VIEW_DEG: f64 = 15.0;

/// Tilts tried for the next pose (deg) about the board's x and y axes, both signs, plus a
/// fronto-parallel one: 40° is inside the 5–60° range the dance and mrcal's advice use.
const CANDIDATE_TILTS_DEG: [f64; 2] = [0.0, 40.0];

/// Worst cells of the worst camera tried as the next pose's place.
const CANDIDATE_CELLS: usize = 3;

/// Shift iterations that move a candidate board's image inside the owner's image (the
/// mapping is close to linear, as in the simulator's dance).
const PLACE_ITERATIONS: usize = 4;

/// Margin (px) kept between a candidate board's outer corners and the image border.
const PLACE_MARGIN_PX: f64 = 4.0;

/// A view counts with at least this many corners (FORMAT.md's generator's rule).
pub const MIN_VIEW_CORNERS: usize = crate::session::MIN_CORNERS_PER_VIEW;

/// Default board distance (m) for a suggestion before any board pose is solved: a board fills
/// a third of a ~70° field at about 2.5 board widths; used only until the first solve.
const FALLBACK_DISTANCE_BOARD_WIDTHS: f64 = 2.5;

/// Options of a [`Guide`].
#[derive(Clone, Debug)]
pub struct GuideOptions {
    /// Worst-case σ (px) every camera must reach in its useful region.
    pub target_uncertainty_px: f64,
    /// The lens model solved for (the one the final calibration is expected to use).
    pub lens_model: LensModelKind,
    pub rig_tolerance: Option<RigTolerance>,
    /// Coverage grid (columns, rows).
    pub grid: (usize, usize),
}

impl Default for GuideOptions {
    fn default() -> Self {
        GuideOptions {
            target_uncertainty_px: DEFAULT_TARGET_UNCERTAINTY_PX,
            lens_model: LensModelKind::OpenCv8,
            rig_tolerance: None,
            grid: GUIDE_GRID,
        }
    }
}

/// Errors of the guide.
#[derive(Debug, Error, PartialEq)]
pub enum GuideError {
    #[error("guide: no cameras")]
    NoCameras,
    #[error("guide: frameset has {got} camera entries, the rig has {want}")]
    CameraCount { got: usize, want: usize },
    #[error("guide: camera {camera}: {got} corner entries, the board has {want}")]
    CornerCount {
        camera: usize,
        got: usize,
        want: usize,
    },
    #[error("guide: target uncertainty {0} px must be a positive number")]
    Target(f64),
}

/// One camera's coverage.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Coverage {
    /// Grid size (columns, rows).
    pub grid: (usize, usize),
    /// Row-major corner counts per cell.
    pub corners: Vec<u32>,
    /// Row-major: largest tilt (deg) of a solved view with corners in the cell.
    pub max_tilt_deg: Vec<Option<f64>>,
    /// Fraction of cells with corners.
    pub fraction: f64,
    /// Fraction of cells with corners of a view tilted ≥ [`TILTED_VIEW_DEG`].
    pub fraction_tilted: f64,
}

/// One camera's state.
#[derive(Clone, Debug, Serialize)]
pub struct CameraGuide {
    pub camera: i64,
    /// Accepted views of this camera.
    pub views: usize,
    pub coverage: Coverage,
    /// Row-major σ (px) at the cell centres (`None` before a solve or where it fails).
    pub sigma_px: Vec<Option<f64>>,
    /// Worst σ over the useful region (px).
    pub sigma_worst_px: Option<f64>,
    pub sigma_center_px: Option<f64>,
    pub below_target: bool,
}

/// Where one camera would see the suggested board.
#[derive(Clone, Debug, Serialize)]
pub struct SuggestedView {
    pub camera: i64,
    /// Image position of the board centre (px), when in front of the camera.
    pub centre_px: Option<[f64; 2]>,
    /// Corners of the board inside the image.
    pub corners_visible: usize,
}

/// The next board pose to show.
#[derive(Clone, Debug, Serialize)]
pub struct PoseSuggestion {
    /// The camera whose worst cell it targets.
    pub camera: i64,
    /// Board centre in that camera's image: pixels and fractions of (width − 1, height − 1).
    pub centre_px: [f64; 2],
    pub centre_frac: [f64; 2],
    /// Grid cell (column, row) it targets.
    pub cell: (usize, usize),
    /// Tilt of the board normal from the line of sight (deg) and the axis tilted about
    /// (`"x"`: top/bottom edge toward the camera, `"y"`: left/right edge, `"none"`).
    pub tilt_deg: f64,
    pub tilt_axis: &'static str,
    /// Signed tilt about that axis (deg), in the camera frame (right-hand rule).
    pub tilt_signed_deg: f64,
    /// Board distance from the camera (m).
    pub distance_m: f64,
    /// The pose, rig frame (`None` before the first solve).
    pub rt_rig_from_board: Option<RtJson>,
    /// Worst σ over all cameras after adding this pose, as predicted (px).
    pub predicted_worst_sigma_px: Option<f64>,
    pub views: Vec<SuggestedView>,
}

/// The guide's answer after an update.
#[derive(Clone, Debug, Serialize)]
pub struct GuideReport {
    /// Accepted board poses (framesets with at least one camera's view).
    pub poses: usize,
    pub framesets_seen: usize,
    pub lens_model: &'static str,
    /// Whether a solve succeeded (enough data for the lens model).
    pub solved: bool,
    pub noise_sigma_px: Option<f64>,
    pub target_uncertainty_px: f64,
    /// Worst σ over every camera's useful region.
    pub worst_sigma_px: Option<f64>,
    pub cameras: Vec<CameraGuide>,
    pub next_pose: Option<PoseSuggestion>,
    pub done: bool,
    /// Why not done yet, in words.
    pub status: String,
}

/// One camera's view of a pose: corners in board order (`None` unseen), or no view.
pub type View = Option<Vec<Option<[f64; 2]>>>;

/// Accumulates detections and answers with guidance.
pub struct Guide {
    cameras: Vec<CameraSpec>,
    board: Board,
    opts: GuideOptions,
    /// Accepted framesets: per camera, the corners (board order) of a view, or none.
    frames: Vec<Vec<View>>,
    seen: usize,
    fit: Option<Fit>,
}

fn cell_of(q: [f64; 2], w: u32, h: u32, grid: (usize, usize)) -> Option<usize> {
    let u = (q[0] + 0.5) / w as f64;
    let v = (q[1] + 0.5) / h as f64;
    if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
        return None;
    }
    Some((v * grid.1 as f64) as usize * grid.0 + (u * grid.0 as f64) as usize)
}

fn cell_centre(i: usize, w: u32, h: u32, grid: (usize, usize)) -> [f64; 2] {
    let (cx, cy) = (i % grid.0, i / grid.0);
    [
        (cx as f64 + 0.5) / grid.0 as f64 * w as f64 - 0.5,
        (cy as f64 + 0.5) / grid.1 as f64 * h as f64 - 0.5,
    ]
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// Board tilt (deg) of `cam_from_board`: the normal against the line of sight to the centre.
fn tilt_deg(cam_from_board: &Rt, board: &Board) -> f64 {
    let n = cam_from_board.rotation().col(2);
    let centre = cam_from_board.transform(board_centre(board));
    n.dot(centre.normalize())
        .abs()
        .clamp(0.0, 1.0)
        .acos()
        .to_degrees()
}

fn board_centre(board: &Board) -> DVec3 {
    DVec3::new(
        (board.cols - 1) as f64 * board.spacing_m / 2.0,
        (board.rows - 1) as f64 * board.spacing_m / 2.0,
        0.0,
    )
}

impl Guide {
    /// A guide for `cameras` (dataset camera specs: ids, sizes, focal estimates, nominal poses)
    /// and `board`.
    pub fn new(
        cameras: Vec<CameraSpec>,
        board: Board,
        opts: GuideOptions,
    ) -> Result<Guide, GuideError> {
        if cameras.is_empty() {
            return Err(GuideError::NoCameras);
        }
        if !(opts.target_uncertainty_px > 0.0 && opts.target_uncertainty_px.is_finite()) {
            return Err(GuideError::Target(opts.target_uncertainty_px));
        }
        Ok(Guide {
            cameras,
            board,
            opts,
            frames: Vec::new(),
            seen: 0,
            fit: None,
        })
    }

    /// Accepted board poses.
    pub fn poses(&self) -> usize {
        self.frames.len()
    }

    /// Offers one frameset's detections (per camera: `board.num_points()` corners, `None`
    /// where unseen; `None` for a camera without a view). Views with fewer than
    /// [`MIN_VIEW_CORNERS`] corners are ignored. Returns whether the frameset was accepted as
    /// a new pose (see the module docs).
    pub fn add_frameset(
        &mut self,
        views: Vec<Option<Vec<Option<[f64; 2]>>>>,
    ) -> Result<bool, GuideError> {
        if views.len() != self.cameras.len() {
            return Err(GuideError::CameraCount {
                got: views.len(),
                want: self.cameras.len(),
            });
        }
        let npts = self.board.num_points();
        for (c, v) in views.iter().enumerate() {
            if let Some(v) = v {
                if v.len() != npts {
                    return Err(GuideError::CornerCount {
                        camera: c,
                        got: v.len(),
                        want: npts,
                    });
                }
            }
        }
        self.seen += 1;
        let views: Vec<Option<Vec<Option<[f64; 2]>>>> = views
            .into_iter()
            .map(|v| v.filter(|v| v.iter().flatten().count() >= MIN_VIEW_CORNERS))
            .collect();
        if views.iter().all(|v| v.is_none()) {
            return Ok(false);
        }
        if let Some(last) = self.frames.last() {
            if !self.moved(last, &views) {
                return Ok(false);
            }
        }
        self.frames.push(views);
        Ok(true)
    }

    /// Whether the board moved between `last` and `next` (see [`NEW_POSE_MIN_SHIFT_FRAC`]).
    fn moved(
        &self,
        last: &[Option<Vec<Option<[f64; 2]>>>],
        next: &[Option<Vec<Option<[f64; 2]>>>],
    ) -> bool {
        let mut shared_any = false;
        for (c, (a, b)) in last.iter().zip(next).enumerate() {
            let (Some(a), Some(b)) = (a, b) else {
                // A camera that sees the board now and did not before (or the reverse): moved.
                if a.is_some() != b.is_some() {
                    return true;
                }
                continue;
            };
            let mut d: Vec<f64> = a
                .iter()
                .zip(b)
                .filter_map(|(p, q)| Some((p.as_ref()?, q.as_ref()?)))
                .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
                .collect();
            let Some(m) = median(&mut d) else {
                return true;
            };
            shared_any = true;
            let spec = &self.cameras[c];
            let diag = (spec.image_width as f64).hypot(spec.image_height as f64);
            if m > NEW_POSE_MIN_SHIFT_FRAC * diag {
                return true;
            }
        }
        !shared_any
    }

    /// The accepted views as a dataset (frame ids = accepted pose index).
    pub fn dataset(&self) -> Dataset {
        let mut observations = Vec::new();
        for (f, views) in self.frames.iter().enumerate() {
            for (c, v) in views.iter().enumerate() {
                if let Some(v) = v {
                    observations.push(Observation {
                        camera: c,
                        frame: f,
                        corners: v.clone(),
                    });
                }
            }
        }
        Dataset {
            name: "live-guide".into(),
            source: "<live>".into(),
            cameras: self.cameras.clone(),
            rig_tolerance: self.opts.rig_tolerance,
            board: self.board,
            noise_px_stdev: None,
            frame_ids: (0..self.frames.len() as i64).collect(),
            observations,
        }
    }

    /// Re-solves from the accepted views and computes coverage, σ, the next pose and `done`.
    pub fn update(&mut self) -> GuideReport {
        let ds = self.dataset();
        let enough = !self.frames.is_empty()
            && ds.check_enough_for(self.opts.lens_model).is_ok()
            && (0..self.cameras.len()).all(|c| ds.observations.iter().any(|o| o.camera == c));
        self.fit = None;
        if enough {
            let opts = CalibrateOptions {
                lens_model: Some(self.opts.lens_model),
                warp: WarpMode::Off,
                uncertainty: false,
                cv_folds: 0,
                ..Default::default()
            };
            if let Ok(cal) = calibration::calibrate(&ds, &opts) {
                self.fit = Some(cal.fit);
            }
        }
        self.report()
    }

    fn report(&self) -> GuideReport {
        let grid = self.opts.grid;
        let ncells = grid.0 * grid.1;
        let cov = self.fit.as_ref().and_then(uncertainty::covariance);
        let sigmas: Vec<Vec<Option<f64>>> = match (&self.fit, &cov) {
            (Some(fit), Some(cov)) => (0..self.cameras.len())
                .map(|c| self.sigma_grid(fit, cov, c))
                .collect(),
            _ => vec![vec![None; ncells]; self.cameras.len()],
        };
        let mut cameras = Vec::new();
        for (c, spec) in self.cameras.iter().enumerate() {
            let coverage = self.coverage(c);
            let sig = &sigmas[c];
            let worst = if sig.iter().all(|s| s.is_some()) {
                sig.iter().flatten().copied().reduce(f64::max)
            } else {
                None
            };
            let centre = self.fit.as_ref().zip(cov.as_ref()).and_then(|(fit, cov)| {
                let q = [
                    (spec.image_width as f64 - 1.0) / 2.0,
                    (spec.image_height as f64 - 1.0) / 2.0,
                ];
                sigma_at(fit, cov, c, q)
            });
            cameras.push(CameraGuide {
                camera: spec.id,
                views: self.frames.iter().filter(|f| f[c].is_some()).count(),
                coverage,
                sigma_px: sig.clone(),
                sigma_worst_px: worst,
                sigma_center_px: centre,
                below_target: worst.is_some_and(|w| w <= self.opts.target_uncertainty_px),
            });
        }
        let worst_sigma_px = if cameras.iter().all(|c| c.sigma_worst_px.is_some()) {
            cameras
                .iter()
                .filter_map(|c| c.sigma_worst_px)
                .reduce(f64::max)
        } else {
            None
        };
        let done = self.fit.is_some() && cameras.iter().all(|c| c.below_target);
        let next_pose = if done {
            None
        } else {
            self.suggest(&cameras, cov.as_ref())
        };
        let status = if done {
            format!(
                "done: every camera's worst σ ≤ {} px after {} poses",
                self.opts.target_uncertainty_px,
                self.frames.len()
            )
        } else if self.fit.is_none() {
            let missing: Vec<i64> = cameras
                .iter()
                .filter(|c| c.views == 0)
                .map(|c| c.camera)
                .collect();
            if missing.is_empty() {
                format!(
                    "{} poses: not enough views yet to solve {}",
                    self.frames.len(),
                    self.opts.lens_model.mrcal_name()
                )
            } else {
                format!("cameras {missing:?} have not seen the board yet")
            }
        } else {
            let over: Vec<String> = cameras
                .iter()
                .filter(|c| !c.below_target)
                .map(|c| match c.sigma_worst_px {
                    Some(s) => format!("{}: {s:.3} px", c.camera),
                    None => format!("{}: unknown", c.camera),
                })
                .collect();
            format!(
                "above the {} px target: {}",
                self.opts.target_uncertainty_px,
                over.join(", ")
            )
        };
        GuideReport {
            poses: self.frames.len(),
            framesets_seen: self.seen,
            lens_model: self.opts.lens_model.mrcal_name(),
            solved: self.fit.is_some(),
            noise_sigma_px: self.fit.as_ref().map(|f| f.sigma2().sqrt()),
            target_uncertainty_px: self.opts.target_uncertainty_px,
            worst_sigma_px,
            cameras,
            next_pose,
            done,
            status,
        }
    }

    fn sigma_grid(&self, fit: &Fit, cov: &uncertainty::Covariance, c: usize) -> Vec<Option<f64>> {
        let spec = &self.cameras[c];
        let grid = self.opts.grid;
        (0..grid.0 * grid.1)
            .map(|i| {
                let q = cell_centre(i, spec.image_width, spec.image_height, grid);
                sigma_at(fit, cov, c, q)
            })
            .collect()
    }

    /// Corner counts per cell and the largest solved tilt per cell.
    fn coverage(&self, c: usize) -> Coverage {
        let spec = &self.cameras[c];
        let grid = self.opts.grid;
        let n = grid.0 * grid.1;
        let mut corners = vec![0u32; n];
        let mut max_tilt: Vec<Option<f64>> = vec![None; n];
        for (f, views) in self.frames.iter().enumerate() {
            let Some(v) = &views[c] else { continue };
            let tilt = self.fit.as_ref().and_then(|fit| {
                let rb = fit.state.rt_rig_from_board.get(f)?;
                Some(tilt_deg(
                    &fit.state.rt_cam_from_rig[c].compose(rb),
                    &self.board,
                ))
            });
            for q in v.iter().flatten() {
                if let Some(cell) = cell_of(*q, spec.image_width, spec.image_height, grid) {
                    corners[cell] += 1;
                    if let Some(t) = tilt {
                        max_tilt[cell] = Some(max_tilt[cell].map_or(t, |m: f64| m.max(t)));
                    }
                }
            }
        }
        let frac =
            |pred: &dyn Fn(usize) -> bool| (0..n).filter(|&i| pred(i)).count() as f64 / n as f64;
        Coverage {
            grid,
            fraction: frac(&|i| corners[i] > 0),
            fraction_tilted: frac(&|i| max_tilt[i].is_some_and(|t| t >= TILTED_VIEW_DEG)),
            corners,
            max_tilt_deg: max_tilt,
        }
    }

    /// The next pose (see the module docs); without a solve, the emptiest cell of the
    /// least-covered camera, tilted, without a rig pose.
    fn suggest(
        &self,
        cams: &[CameraGuide],
        cov: Option<&uncertainty::Covariance>,
    ) -> Option<PoseSuggestion> {
        let grid = self.opts.grid;
        let (Some(fit), Some(cov)) = (self.fit.as_ref(), cov) else {
            let c = (0..cams.len()).min_by(|&a, &b| {
                (cams[a].views, cams[a].coverage.fraction)
                    .partial_cmp(&(cams[b].views, cams[b].coverage.fraction))
                    .unwrap_or(std::cmp::Ordering::Equal)
            })?;
            let cell = (0..grid.0 * grid.1).min_by_key(|&i| cams[c].coverage.corners[i])?;
            let spec = &self.cameras[c];
            let q = cell_centre(cell, spec.image_width, spec.image_height, grid);
            let w = self.board.cols.max(self.board.rows) as f64 * self.board.spacing_m;
            return Some(PoseSuggestion {
                camera: spec.id,
                centre_px: q,
                centre_frac: frac_of(q, spec),
                cell: (cell % grid.0, cell / grid.0),
                tilt_deg: CANDIDATE_TILTS_DEG[1],
                tilt_axis: "y",
                tilt_signed_deg: CANDIDATE_TILTS_DEG[1],
                distance_m: FALLBACK_DISTANCE_BOARD_WIDTHS * w,
                rt_rig_from_board: None,
                predicted_worst_sigma_px: None,
                views: Vec::new(),
            });
        };
        // Places: the worst camera's worst cells, and the worst cell of every other camera
        // above the target (a pose aimed at one camera of an array is seen by its neighbours,
        // and the one that helps most may be aimed at another).
        let worst_first = |c: usize| {
            let sig = &cams[c].sigma_px;
            let mut cells: Vec<usize> = (0..grid.0 * grid.1).collect();
            cells.sort_by(|&a, &b| {
                sig[b]
                    .unwrap_or(f64::INFINITY)
                    .total_cmp(&sig[a].unwrap_or(f64::INFINITY))
            });
            cells
        };
        let c0 = (0..cams.len()).max_by(|&a, &b| {
            cams[a]
                .sigma_worst_px
                .unwrap_or(f64::INFINITY)
                .total_cmp(&cams[b].sigma_worst_px.unwrap_or(f64::INFINITY))
        })?;
        let mut places: Vec<(usize, usize)> = worst_first(c0)
            .into_iter()
            .take(CANDIDATE_CELLS)
            .map(|cell| (c0, cell))
            .collect();
        for (c, cam) in cams.iter().enumerate() {
            if c != c0 && !cam.below_target {
                places.extend(worst_first(c).into_iter().take(1).map(|cell| (c, cell)));
            }
        }
        let target = self.opts.target_uncertainty_px;
        let mut best: Option<((f64, f64), PoseSuggestion)> = None;
        for (c, cell) in places {
            let distance = self.median_distance(fit, c);
            for (axis, signed) in tilt_candidates() {
                let Some((rig_from_board, centre_px)) =
                    self.place(fit, c, cell, axis, signed, distance)
                else {
                    continue;
                };
                let (views, obs) = self.predicted_views(fit, &rig_from_board);
                if obs.is_empty() {
                    continue;
                }
                let Some(pred) = self.predicted_score(fit, cov, &rig_from_board, obs, target)
                else {
                    continue;
                };
                if best
                    .as_ref()
                    .is_some_and(|(b, _)| b.0 < pred.0 || (b.0 == pred.0 && b.1 <= pred.1))
                {
                    continue;
                }
                let spec = &self.cameras[c];
                best = Some((
                    pred,
                    PoseSuggestion {
                        camera: spec.id,
                        centre_px,
                        centre_frac: frac_of(centre_px, spec),
                        cell: (cell % grid.0, cell / grid.0),
                        tilt_deg: signed.abs(),
                        tilt_axis: if signed == 0.0 { "none" } else { axis },
                        tilt_signed_deg: signed,
                        distance_m: distance,
                        rt_rig_from_board: Some(RtJson::from(rig_from_board)),
                        predicted_worst_sigma_px: Some(pred.1),
                        views,
                    },
                ));
            }
        }
        best.map(|(_, s)| s)
    }

    /// Median distance (m) from camera `c` to the centres of the boards solved so far (all
    /// cameras' boards when `c` saw none).
    fn median_distance(&self, fit: &Fit, c: usize) -> f64 {
        let rc = &fit.state.rt_cam_from_rig[c];
        let mut d: Vec<f64> = fit
            .state
            .rt_rig_from_board
            .iter()
            .map(|rb| rc.compose(rb).transform(board_centre(&self.board)).length())
            .filter(|d| d.is_finite() && *d > 0.0)
            .collect();
        median(&mut d).unwrap_or_else(|| {
            FALLBACK_DISTANCE_BOARD_WIDTHS
                * self.board.cols.max(self.board.rows) as f64
                * self.board.spacing_m
        })
    }

    /// A board on camera `c`'s line of sight through `cell`, tilted `signed_deg` about `axis`,
    /// at `distance`, shifted so that its image stays inside camera `c`'s image. Returns
    /// `rig_from_board` and the board centre's pixel.
    fn place(
        &self,
        fit: &Fit,
        c: usize,
        cell: usize,
        axis: &str,
        signed_deg: f64,
        distance: f64,
    ) -> Option<(Rt, [f64; 2])> {
        let spec = &self.cameras[c];
        let (w, h) = (spec.image_width as f64, spec.image_height as f64);
        let lens = &fit.state.lenses[fit.cfg.intrinsics_group[c]];
        let cam_from_rig = fit.state.rt_cam_from_rig[c];
        let mut target = cell_centre(cell, spec.image_width, spec.image_height, self.opts.grid);
        let tilt = match axis {
            "x" => DMat3::from_rotation_x(signed_deg.to_radians()),
            _ => DMat3::from_rotation_y(signed_deg.to_radians()),
        };
        let mut out = None;
        for _ in 0..PLACE_ITERATIONS {
            let ray = crate::seed::unproject_for_seed(lens, target)?.normalize();
            // Board z along the line of sight (chessboards face the camera from +z, mrcal's
            // convention), its x as close to the camera's x as that allows.
            let z = ray;
            let x = (DVec3::X - DVec3::X.dot(z) * z).normalize();
            let y = z.cross(x);
            let rot = DMat3::from_cols(x, y, z) * tilt;
            let centre_in_cam = ray * distance;
            let t = centre_in_cam - rot * board_centre(&self.board);
            let cam_from_board = Rt::from_rotation_translation(rot, t);
            let pts: Vec<[f64; 2]> = (0..self.board.num_points())
                .filter_map(|j| {
                    lens.project(
                        cam_from_board
                            .transform(DVec3::from(self.board.point_flat(j)))
                            .to_array(),
                    )
                })
                .collect();
            if pts.len() < self.board.num_points() {
                return None;
            }
            let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
            for p in &pts {
                for k in 0..2 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            let rig_from_board = cam_from_rig.inverse().compose(&cam_from_board);
            out = Some((rig_from_board, lens.project(centre_in_cam.to_array())?));
            let size = [w, h];
            let mut shift = [0.0; 2];
            for k in 0..2 {
                if hi[k] - lo[k] > size[k] - 1.0 - 2.0 * PLACE_MARGIN_PX {
                    return out; // bigger than the image: keep it centred on the cell
                }
                if lo[k] < PLACE_MARGIN_PX {
                    shift[k] = PLACE_MARGIN_PX - lo[k];
                } else if hi[k] > size[k] - 1.0 - PLACE_MARGIN_PX {
                    shift[k] = size[k] - 1.0 - PLACE_MARGIN_PX - hi[k];
                }
            }
            if shift == [0.0, 0.0] {
                break;
            }
            target = [target[0] + shift[0], target[1] + shift[1]];
        }
        out
    }

    /// Where every camera would see a board at `rig_from_board` (current solution), and the
    /// hypothetical observations (views with enough corners inside the image).
    fn predicted_views(
        &self,
        fit: &Fit,
        rig_from_board: &Rt,
    ) -> (Vec<SuggestedView>, Vec<ObsData>) {
        let mut views = Vec::new();
        let mut obs = Vec::new();
        for (c, spec) in self.cameras.iter().enumerate() {
            let lens = &fit.state.lenses[fit.cfg.intrinsics_group[c]];
            let cam_from_board = fit.state.rt_cam_from_rig[c].compose(rig_from_board);
            let (w, h) = (spec.image_width as f64, spec.image_height as f64);
            let points: Vec<(usize, [f64; 2])> = (0..self.board.num_points())
                .filter_map(|j| {
                    let p = cam_from_board.transform(DVec3::from(self.board.point_flat(j)));
                    if !(p.z > 0.0) {
                        return None;
                    }
                    let q = lens.project(p.to_array())?;
                    (q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= w - 1.0 && q[1] <= h - 1.0)
                        .then_some((j, q))
                })
                .collect();
            let centre = cam_from_board.transform(board_centre(&self.board));
            views.push(SuggestedView {
                camera: spec.id,
                centre_px: if centre.z > 0.0 {
                    lens.project(centre.to_array())
                } else {
                    None
                },
                corners_visible: points.len(),
            });
            if points.len() >= MIN_VIEW_CORNERS {
                obs.push(ObsData {
                    camera: c,
                    frame: fit.state.rt_rig_from_board.len(),
                    inlier: vec![true; points.len()],
                    excluded: false,
                    points,
                });
            }
        }
        (views, obs)
    }

    /// With the hypothetical view added (the residual noise σ kept at the measured one): the
    /// excess over the target, Σ over every camera's cells of `max(σ − target, 0)²`, and the
    /// worst σ. The excess rewards a pose for every cell of every camera it brings toward the
    /// target, so arrays get poses their cameras share; minimising the worst σ alone moves one
    /// camera's worst cell per pose.
    fn predicted_score(
        &self,
        fit: &Fit,
        cov: &uncertainty::Covariance,
        rig_from_board: &Rt,
        obs: Vec<ObsData>,
        target: f64,
    ) -> Option<(f64, f64)> {
        let mut f2 = fit.clone();
        f2.state.rt_rig_from_board.push(*rig_from_board);
        f2.meas.obs.extend(obs);
        let mut cov2 = uncertainty::covariance(&f2)?;
        cov2.sigma2 = cov.sigma2;
        let mut worst: Option<f64> = None;
        let mut excess = 0.0;
        for c in 0..self.cameras.len() {
            for s in self.sigma_grid(&f2, &cov2, c) {
                let s = s?;
                worst = Some(worst.map_or(s, |w: f64| w.max(s)));
                excess += (s - target).max(0.0).powi(2);
            }
        }
        worst.map(|w| (excess, w))
    }
}

fn tilt_candidates() -> Vec<(&'static str, f64)> {
    let mut out = vec![("x", CANDIDATE_TILTS_DEG[0])];
    for &t in &CANDIDATE_TILTS_DEG[1..] {
        for axis in ["x", "y"] {
            out.push((axis, t));
            out.push((axis, -t));
        }
    }
    out
}

fn frac_of(q: [f64; 2], spec: &CameraSpec) -> [f64; 2] {
    [
        q[0] / (spec.image_width as f64 - 1.0).max(1.0),
        q[1] / (spec.image_height as f64 - 1.0).max(1.0),
    ]
}

fn sigma_at(fit: &Fit, cov: &uncertainty::Covariance, c: usize, q: [f64; 2]) -> Option<f64> {
    let lens = &fit.state.lenses[fit.cfg.intrinsics_group[c]];
    let v = crate::seed::unproject_for_seed(lens, q)?;
    let s = uncertainty::projection_sigma(fit, cov, c, v.normalize());
    s.is_finite().then_some(s)
}

mod run;
pub use run::{
    run_guided, GuidedRun, GuidedRunError, GuidedRunOptions, GuidedStep, DEFAULT_MAX_GUIDED_POSES,
    MAX_REJECTED_IN_A_ROW,
};

#[cfg(test)]
mod tests;
