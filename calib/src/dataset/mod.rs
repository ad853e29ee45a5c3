//! Calibration observations: the `calib-bench-dataset` JSON format
//! (`shared/bench/calib/FORMAT.md`), validated into dense, index-based structures.
//!
//! Every rejection names the thing (file, camera id, observation index, corner index) and the
//! reason; nothing here panics on bad input.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use parallax_core::pose::RtJson;
use parallax_core::Rt;
use serde::Deserialize;
use thiserror::Error;

use crate::lens::LensModelKind;

pub mod synth;
pub mod tags;

/// The format tag FORMAT.md puts in every dataset file.
pub const DATASET_FORMAT: &str = "calib-bench-dataset";

/// A corner may lie slightly outside the imager (sub-pixel detections at the border, a lens
/// model evaluated a bit past the edge); anything further than this fraction of the image
/// size outside it cannot be a detection in that image.
const OUT_OF_IMAGE_MARGIN_FRAC: f64 = 0.25;

/// FORMAT.md: a (camera, frame) pair with fewer visible corners is omitted by the generator,
/// and a homography seed needs at least 4 non-collinear points; 6 keeps a pose over-determined.
pub const MIN_CORNERS_PER_OBSERVATION: usize = 6;

/// Each board pose costs 6 unknowns; require this many measurements per unknown overall so
/// the solve is over-determined with a margin (residual-based noise estimates need it).
const MIN_MEASUREMENTS_PER_UNKNOWN: f64 = 1.5;

/// Largest board (points per observation) a file may declare: bounds the memory of every
/// observation before its corners are read.
const MAX_BOARD_POINTS: i64 = 100_000;

/// Errors reading or validating a dataset.
#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: malformed JSON: {source}{hint}")]
    Json {
        path: String,
        #[source]
        source: serde_json::Error,
        hint: String,
    },
    #[error("{path}: `format` is `{got}`, expected `{DATASET_FORMAT}`")]
    Format { path: String, got: String },
    #[error("{path}: {what}")]
    Invalid { path: String, what: String },
    #[error("{path}: camera {camera}: unknown lens model: {source}")]
    UnknownLensModel {
        path: String,
        camera: i64,
        #[source]
        source: crate::lens::LensError,
    },
    #[error(
        "{path}: too few observations for {model}: {measurements} measurements for \
         {unknowns} unknowns (need ≥ {MIN_MEASUREMENTS_PER_UNKNOWN}× as many){detail}"
    )]
    TooFewObservations {
        path: String,
        model: &'static str,
        measurements: usize,
        unknowns: usize,
        detail: String,
    },
}

/// Both formats are at version 1; a file without `format_version` is read as 1.
fn check_version(version: Option<i64>, path: &str) -> Result<(), DatasetError> {
    match version {
        Some(v) if v != 1 => Err(DatasetError::Invalid {
            path: path.to_string(),
            what: format!("format_version {v} is not supported (only 1)"),
        }),
        _ => Ok(()),
    }
}

#[derive(Deserialize)]
struct RawDataset {
    format: String,
    #[serde(default)]
    format_version: Option<i64>,
    #[serde(default)]
    name: String,
    cameras: Vec<RawCamera>,
    #[serde(default)]
    rig_tolerance: Option<RigTolerance>,
    board: RawBoard,
    #[serde(default)]
    noise_px_stdev: Option<f64>,
    observations: Vec<RawObservation>,
}

#[derive(Deserialize)]
struct RawCamera {
    id: i64,
    image_width: i64,
    image_height: i64,
    focal_estimate_px: f64,
    #[serde(default)]
    nominal_rt_cam_from_rig: Option<RtJson>,
    /// Optional per-camera lens model request (not in FORMAT.md v1; accepted for rig files).
    #[serde(default)]
    lensmodel: Option<String>,
}

#[derive(Deserialize)]
struct RawBoard {
    #[serde(rename = "type")]
    kind: String,
    rows: i64,
    cols: i64,
    spacing_m: f64,
}

#[derive(Deserialize)]
struct RawObservation {
    camera: i64,
    frame: i64,
    corners: Vec<Option<[f64; 2]>>,
}

/// Mechanical tolerance of the rig (FORMAT.md `rig_tolerance`).
#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq)]
pub struct RigTolerance {
    /// Per-component bound on the Rodrigues error, degrees.
    pub rot_deg: f64,
    /// Per-axis bound on the camera-centre displacement, millimetres.
    pub trans_mm: f64,
}

/// One camera of the dataset.
#[derive(Clone, Debug)]
pub struct CameraSpec {
    /// The dataset's camera id (file names use it: `camera-<id>.cameramodel`).
    pub id: i64,
    pub image_width: u32,
    pub image_height: u32,
    /// Datasheet focal length (px), 3–10 % off: the seed.
    pub focal_estimate_px: f64,
    /// Mechanical design pose (prior), `cam_from_rig`.
    pub nominal_rt_cam_from_rig: Option<Rt>,
    /// Lens model requested for this camera by the input, if any.
    pub lensmodel: Option<LensModelKind>,
}

/// A planar chessboard target.
#[derive(Clone, Copy, Debug)]
pub struct Board {
    pub rows: usize,
    pub cols: usize,
    pub spacing_m: f64,
}

impl Board {
    /// Number of corners.
    pub fn num_points(&self) -> usize {
        self.rows * self.cols
    }

    /// Flat-board point `index = row*cols + col` in the board frame, metres.
    pub fn point_flat(&self, index: usize) -> [f64; 3] {
        let (row, col) = (index / self.cols, index % self.cols);
        [
            col as f64 * self.spacing_m,
            row as f64 * self.spacing_m,
            0.0,
        ]
    }

    /// `d z / d (kx, ky)` of mrcal's `calobject_warp` at point `index` (FORMAT.md):
    /// `z = 4 kx xr (1 − xr) + 4 ky yr (1 − yr)`.
    pub fn warp_basis(&self, index: usize) -> [f64; 2] {
        let (row, col) = (index / self.cols, index % self.cols);
        let xr = if self.cols > 1 {
            col as f64 / (self.cols - 1) as f64
        } else {
            0.0
        };
        let yr = if self.rows > 1 {
            row as f64 / (self.rows - 1) as f64
        } else {
            0.0
        };
        [4.0 * xr * (1.0 - xr), 4.0 * yr * (1.0 - yr)]
    }

    /// Board point with warp `[kx, ky]` (metres).
    pub fn point(&self, index: usize, warp: [f64; 2]) -> [f64; 3] {
        let mut p = self.point_flat(index);
        let b = self.warp_basis(index);
        p[2] = warp[0] * b[0] + warp[1] * b[1];
        p
    }
}

/// One camera's view of one board pose.
#[derive(Clone, Debug)]
pub struct Observation {
    /// Index into [`Dataset::cameras`].
    pub camera: usize,
    /// Index into [`Dataset::frame_ids`].
    pub frame: usize,
    /// `rows*cols` entries in board-point order; `None` = not visible.
    pub corners: Vec<Option<[f64; 2]>>,
}

impl Observation {
    /// Number of visible corners.
    pub fn num_visible(&self) -> usize {
        self.corners.iter().filter(|c| c.is_some()).count()
    }
}

/// A validated dataset with dense camera and frame indices.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub name: String,
    /// Where it was read from (for messages); `<memory>` for synthetic data.
    pub source: String,
    pub cameras: Vec<CameraSpec>,
    pub rig_tolerance: Option<RigTolerance>,
    pub board: Board,
    /// Per-coordinate noise the data was made with, if the file says.
    pub noise_px_stdev: Option<f64>,
    /// The file's frame ids, sorted; observation `frame` indexes this.
    pub frame_ids: Vec<i64>,
    /// Sorted by (frame, camera).
    pub observations: Vec<Observation>,
}

impl Dataset {
    /// Reads and validates a dataset file.
    pub fn load(path: &Path) -> Result<Dataset, DatasetError> {
        let p = path.display().to_string();
        // Bounded, regular files only (a FIFO or /dev/zero is refused, not read forever).
        let text = parallax_core::limits::read_text(path).map_err(|e| DatasetError::Io {
            path: p.clone(),
            source: std::io::Error::other(e.to_string()),
        })?;
        Dataset::from_json_str(&text, &p)
    }

    /// Parses and validates dataset JSON (FORMAT.md's `calib-bench-dataset`, or the bench's
    /// AprilGrid `calib-bench-tag-observations`, see [`tags`]); `source` names it in messages.
    pub fn from_json_str(text: &str, source: &str) -> Result<Dataset, DatasetError> {
        #[derive(Deserialize)]
        struct FormatOnly {
            format: String,
        }
        if let Ok(f) = serde_json::from_str::<FormatOnly>(text) {
            if f.format == tags::TAG_DATASET_FORMAT {
                return Dataset::from_raw(tags::to_raw(text, source)?, source);
            }
        }
        let raw: RawDataset = serde_json::from_str(text).map_err(|e| {
            let hint = if text.contains("NaN") || text.contains("Infinity") {
                " (JSON has no NaN/Infinity: non-finite corners must be `null`)".to_string()
            } else {
                String::new()
            };
            DatasetError::Json {
                path: source.to_string(),
                source: e,
                hint,
            }
        })?;
        Dataset::from_raw(raw, source)
    }

    fn from_raw(raw: RawDataset, path: &str) -> Result<Dataset, DatasetError> {
        let invalid = |what: String| DatasetError::Invalid {
            path: path.to_string(),
            what,
        };
        if raw.format != DATASET_FORMAT {
            return Err(DatasetError::Format {
                path: path.to_string(),
                got: raw.format,
            });
        }
        check_version(raw.format_version, path)?;
        if raw.board.kind != "chessboard" {
            return Err(invalid(format!(
                "board type `{}` is not supported (only `chessboard`)",
                raw.board.kind
            )));
        }
        if raw.board.rows < 2
            || raw.board.cols < 2
            || raw.board.rows * raw.board.cols > MAX_BOARD_POINTS
        {
            return Err(invalid(format!(
                "board is {}x{}: need at least 2x2 corners",
                raw.board.rows, raw.board.cols
            )));
        }
        if !(raw.board.spacing_m.is_finite() && raw.board.spacing_m > 0.0) {
            return Err(invalid(format!(
                "board spacing_m = {} must be a positive number",
                raw.board.spacing_m
            )));
        }
        let board = Board {
            rows: raw.board.rows as usize,
            cols: raw.board.cols as usize,
            spacing_m: raw.board.spacing_m,
        };
        if let Some(tol) = raw.rig_tolerance {
            let ok = |v: f64| v.is_finite() && v > 0.0;
            if !ok(tol.rot_deg) || !ok(tol.trans_mm) {
                return Err(invalid(format!(
                    "rig_tolerance {tol:?}: both bounds must be positive numbers"
                )));
            }
        }
        if let Some(n) = raw.noise_px_stdev {
            if !(n.is_finite() && n >= 0.0) {
                return Err(invalid(format!("noise_px_stdev = {n} must be ≥ 0")));
            }
        }
        if raw.cameras.is_empty() {
            return Err(invalid("no cameras".into()));
        }
        let mut cameras = Vec::with_capacity(raw.cameras.len());
        let mut index_of_id = HashMap::new();
        for (k, c) in raw.cameras.iter().enumerate() {
            if index_of_id.insert(c.id, k).is_some() {
                return Err(invalid(format!("camera id {} appears twice", c.id)));
            }
            if c.image_width <= 0
                || c.image_height <= 0
                || c.image_width > 1 << 20
                || c.image_height > 1 << 20
            {
                return Err(invalid(format!(
                    "camera {}: image size {}x{} is not a valid imager",
                    c.id, c.image_width, c.image_height
                )));
            }
            if !(c.focal_estimate_px.is_finite() && c.focal_estimate_px > 0.0) {
                return Err(invalid(format!(
                    "camera {}: focal_estimate_px = {} must be a positive number",
                    c.id, c.focal_estimate_px
                )));
            }
            let max_f = MAX_FOCAL_PER_IMAGER_SIDE * c.image_width.max(c.image_height) as f64;
            if c.focal_estimate_px > max_f {
                return Err(invalid(format!(
                    "camera {}: focal_estimate_px = {} is beyond {MAX_FOCAL_PER_IMAGER_SIDE} × the imager's longer side ({max_f} px): a field of view under 0.06°, which no board calibration can observe",
                    c.id, c.focal_estimate_px
                )));
            }
            let nominal = match &c.nominal_rt_cam_from_rig {
                Some(j) => {
                    let rt = Rt::from(j);
                    if rt.r.iter().chain(rt.t.iter()).any(|v| !v.is_finite()) {
                        return Err(invalid(format!(
                            "camera {}: nominal_rt_cam_from_rig is not finite",
                            c.id
                        )));
                    }
                    Some(rt)
                }
                None => None,
            };
            let lensmodel = match &c.lensmodel {
                Some(name) => Some(LensModelKind::from_name(name).map_err(|source| {
                    DatasetError::UnknownLensModel {
                        path: path.to_string(),
                        camera: c.id,
                        source,
                    }
                })?),
                None => None,
            };
            cameras.push(CameraSpec {
                id: c.id,
                image_width: c.image_width as u32,
                image_height: c.image_height as u32,
                focal_estimate_px: c.focal_estimate_px,
                nominal_rt_cam_from_rig: nominal,
                lensmodel,
            });
        }
        let frame_ids: Vec<i64> = raw
            .observations
            .iter()
            .map(|o| o.frame)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        let frame_index: HashMap<i64, usize> =
            frame_ids.iter().enumerate().map(|(i, &f)| (f, i)).collect();
        let npts = board.num_points();
        let mut seen = BTreeMap::new();
        let mut observations = Vec::with_capacity(raw.observations.len());
        for (k, o) in raw.observations.into_iter().enumerate() {
            let Some(&cam) = index_of_id.get(&o.camera) else {
                return Err(invalid(format!(
                    "observation {k}: camera id {} is not in `cameras` (ids: {:?})",
                    o.camera,
                    raw.cameras.iter().map(|c| c.id).collect::<Vec<_>>()
                )));
            };
            if let Some(prev) = seen.insert((o.frame, o.camera), k) {
                return Err(invalid(format!(
                    "observations {prev} and {k}: camera {} sees frame {} twice",
                    o.camera, o.frame
                )));
            }
            if o.corners.len() != npts {
                return Err(invalid(format!(
                    "observation {k} (camera {}, frame {}): {} corners, the {}x{} board has {npts}",
                    o.camera,
                    o.frame,
                    o.corners.len(),
                    board.rows,
                    board.cols
                )));
            }
            let spec = &cameras[cam];
            let (w, h) = (spec.image_width as f64, spec.image_height as f64);
            let (mx, my) = (OUT_OF_IMAGE_MARGIN_FRAC * w, OUT_OF_IMAGE_MARGIN_FRAC * h);
            for (j, c) in o.corners.iter().enumerate() {
                if let Some([u, v]) = *c {
                    if !u.is_finite() || !v.is_finite() {
                        return Err(invalid(format!(
                            "observation {k} (camera {}, frame {}): corner {j} = [{u}, {v}] is not finite",
                            o.camera, o.frame
                        )));
                    }
                    if u < -mx || v < -my || u > w - 1.0 + mx || v > h - 1.0 + my {
                        return Err(invalid(format!(
                            "observation {k} (camera {}, frame {}): corner {j} = [{u}, {v}] is far outside the {}x{} image",
                            o.camera, o.frame, spec.image_width, spec.image_height
                        )));
                    }
                }
            }
            let obs = Observation {
                camera: cam,
                frame: frame_index[&o.frame],
                corners: o.corners,
            };
            if let Some(why) = degenerate_corners(&obs) {
                return Err(invalid(format!(
                    "observation {k} (camera {}, frame {}): {why}: its board pose is undetermined",
                    o.camera, o.frame
                )));
            }
            if obs.num_visible() < MIN_CORNERS_PER_OBSERVATION {
                return Err(invalid(format!(
                    "observation {k} (camera {}, frame {}): only {} visible corners (need ≥ {MIN_CORNERS_PER_OBSERVATION})",
                    o.camera,
                    o.frame,
                    obs.num_visible()
                )));
            }
            observations.push(obs);
        }
        observations.sort_by_key(|o| (o.frame, o.camera));
        let ds = Dataset {
            name: raw.name,
            source: path.to_string(),
            cameras,
            rig_tolerance: raw.rig_tolerance,
            board,
            noise_px_stdev: raw.noise_px_stdev,
            frame_ids,
            observations,
        };
        ds.check_connected()?;
        Ok(ds)
    }

    /// Every camera must have observations, and be linked to camera 0 through frames seen by
    /// two cameras; otherwise its pose in the rig is not determined.
    fn check_connected(&self) -> Result<(), DatasetError> {
        let n = self.cameras.len();
        for (c, spec) in self.cameras.iter().enumerate() {
            if !self.observations.iter().any(|o| o.camera == c) {
                return Err(DatasetError::Invalid {
                    path: self.source.clone(),
                    what: format!("camera {} has no observations", spec.id),
                });
            }
        }
        let order = self.camera_order();
        if order.len() < n {
            let missing: Vec<i64> = (0..n)
                .filter(|c| !order.iter().any(|(k, _)| k == c))
                .map(|c| self.cameras[c].id)
                .collect();
            return Err(DatasetError::Invalid {
                path: self.source.clone(),
                what: format!(
                    "cameras {missing:?} share no board frame (directly or through other cameras) \
                     with camera {}: their rig poses are undetermined",
                    self.cameras[0].id
                ),
            });
        }
        Ok(())
    }

    /// Breadth-first order from camera 0 over the co-observation graph: `(camera, parent)`,
    /// the parent being the already-placed camera with the most shared frames.
    pub fn camera_order(&self) -> Vec<(usize, Option<usize>)> {
        let n = self.cameras.len();
        let mut frames_of = vec![BTreeSet::new(); n];
        for o in &self.observations {
            frames_of[o.camera].insert(o.frame);
        }
        let mut placed = vec![false; n];
        let mut order = vec![(0usize, None)];
        placed[0] = true;
        loop {
            let mut best: Option<(usize, usize, usize)> = None;
            for c in 0..n {
                if placed[c] {
                    continue;
                }
                for &(p, _) in &order {
                    let shared = frames_of[c].intersection(&frames_of[p]).count();
                    if shared > 0 && best.is_none_or(|b| shared > b.2) {
                        best = Some((c, p, shared));
                    }
                }
            }
            match best {
                Some((c, p, _)) => {
                    placed[c] = true;
                    order.push((c, Some(p)));
                }
                None => break,
            }
        }
        order
    }

    /// Total visible corners.
    pub fn num_corners(&self) -> usize {
        self.observations.iter().map(|o| o.num_visible()).sum()
    }

    /// Checks there is enough data to fit `kind` on every camera: an error names the camera
    /// and the counts.
    pub fn check_enough_for(&self, kind: LensModelKind) -> Result<(), DatasetError> {
        let measurements = 2 * self.num_corners();
        let unknowns = self.cameras.len() * kind.num_params()
            + 6 * (self.cameras.len() - 1)
            + 6 * self.frame_ids.len();
        if (measurements as f64) < MIN_MEASUREMENTS_PER_UNKNOWN * unknowns as f64 {
            return Err(DatasetError::TooFewObservations {
                path: self.source.clone(),
                model: kind.mrcal_name(),
                measurements,
                unknowns,
                detail: String::new(),
            });
        }
        for (c, spec) in self.cameras.iter().enumerate() {
            let m: usize = self
                .observations
                .iter()
                .filter(|o| o.camera == c)
                .map(|o| 2 * o.num_visible())
                .sum();
            // The camera's own intrinsics must be over-determined by its own corners.
            let u = kind.num_params();
            if (m as f64) < MIN_MEASUREMENTS_PER_UNKNOWN * (u as f64) * 4.0 {
                return Err(DatasetError::TooFewObservations {
                    path: self.source.clone(),
                    model: kind.mrcal_name(),
                    measurements: m,
                    unknowns: u,
                    detail: format!(" on camera {} alone (4× margin per camera)", spec.id),
                });
            }
        }
        Ok(())
    }

    /// Observation indices per frame index.
    pub fn observations_by_frame(&self) -> Vec<Vec<usize>> {
        let mut out = vec![Vec::new(); self.frame_ids.len()];
        for (k, o) in self.observations.iter().enumerate() {
            out[o.frame].push(k);
        }
        out
    }

    /// A copy keeping only the observations whose frame index satisfies `keep`, with frames
    /// renumbered densely. Returns the dataset and, per new frame index, the old one.
    pub fn subset_frames(&self, keep: impl Fn(usize) -> bool) -> (Dataset, Vec<usize>) {
        let kept: Vec<usize> = (0..self.frame_ids.len()).filter(|&f| keep(f)).collect();
        let new_of: HashMap<usize, usize> = kept.iter().enumerate().map(|(n, &o)| (o, n)).collect();
        let observations = self
            .observations
            .iter()
            .filter_map(|o| {
                new_of.get(&o.frame).map(|&nf| Observation {
                    camera: o.camera,
                    frame: nf,
                    corners: o.corners.clone(),
                })
            })
            .collect();
        let ds = Dataset {
            frame_ids: kept.iter().map(|&f| self.frame_ids[f]).collect(),
            observations,
            ..self.clone()
        };
        (ds, kept)
    }
}

/// A focal estimate beyond this many times the imager's longer side is refused: 1000× is a
/// field of view of 0.06° (the narrowest set here, ext_longfocal, is 5× its 4096-px side).
pub const MAX_FOCAL_PER_IMAGER_SIDE: f64 = 1000.0;

/// The visible corners of a view are degenerate when their image spread across the line
/// they span is below this fraction of the spread along it: corners on one line to 0.1 % of
/// their extent (a board seen 0.06° from edge-on) cannot fix a board pose.
pub const DEGENERATE_SPREAD_RATIO: f64 = 1e-3;

/// ... and below this absolute spread (px) all corners are one point.
pub const DEGENERATE_SPREAD_MIN_PX: f64 = 1e-6;

fn degenerate_corners(o: &Observation) -> Option<String> {
    let pts: Vec<[f64; 2]> = o.corners.iter().flatten().copied().collect();
    if pts.len() < 3 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p[0]).sum::<f64>() / n,
        pts.iter().map(|p| p[1]).sum::<f64>() / n,
    );
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &pts {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let (sxx, sxy, syy) = (sxx / n, sxy / n, syy / n);
    let half = 0.5 * (sxx + syy);
    let disc = (0.25 * (sxx - syy).powi(2) + sxy * sxy).sqrt();
    let (major, minor) = ((half + disc).max(0.0).sqrt(), (half - disc).max(0.0).sqrt());
    if major < DEGENERATE_SPREAD_MIN_PX {
        return Some(format!(
            "all {} visible corners are at one point",
            pts.len()
        ));
    }
    if minor < DEGENERATE_SPREAD_RATIO * major {
        return Some(format!(
            "its {} visible corners lie on one line (spread {minor:.3e} px across it, {major:.1} px along)",
            pts.len()
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn minimal(obs: &str, cams: &str) -> String {
        format!(
            r#"{{"format":"calib-bench-dataset","format_version":1,"name":"t",
            "cameras":[{cams}],"rig_tolerance":null,
            "board":{{"type":"chessboard","rows":2,"cols":3,"spacing_m":0.04}},
            "noise_px_stdev":0.3,"observations":[{obs}]}}"#
        )
    }
    const CAM0: &str = r#"{"id":0,"image_width":640,"image_height":480,"focal_estimate_px":500.0}"#;
    const GOOD_CORNERS: &str = "[[1,2],[3,4],[5,6],[1,8],[3,10],[5,12]]";

    #[test]
    fn reads_a_minimal_dataset() {
        let text = minimal(
            &format!(r#"{{"camera":0,"frame":7,"corners":{GOOD_CORNERS}}}"#),
            CAM0,
        );
        let ds = Dataset::from_json_str(&text, "t.json").unwrap();
        assert_eq!(ds.frame_ids, vec![7]);
        assert_eq!(ds.observations[0].num_visible(), 6);
        assert_eq!(ds.board.point(5, [0.0, 0.0]), [0.08, 0.04, 0.0]);
    }

    #[test]
    fn refuses_degenerate_inputs() {
        let one_point = "[[5,5],[5,5],[5,5],[5,5],[5,5],[5,5]]";
        let e = err_of(&minimal(
            &format!(r#"{{"camera":0,"frame":0,"corners":{one_point}}}"#),
            CAM0,
        ));
        assert!(
            e.contains("at one point") && e.contains("observation 0"),
            "{e}"
        );
        let colinear = "[[1,2],[3,4],[5,6],[7,8],[9,10],[11,12]]";
        let e = err_of(&minimal(
            &format!(r#"{{"camera":0,"frame":0,"corners":{colinear}}}"#),
            CAM0,
        ));
        assert!(e.contains("one line"), "{e}");
        let huge_f = r#"{"id":0,"image_width":640,"image_height":480,"focal_estimate_px":1e300}"#;
        let e = err_of(&minimal(
            &format!(r#"{{"camera":0,"frame":0,"corners":{GOOD_CORNERS}}}"#),
            huge_f,
        ));
        assert!(
            e.contains("focal_estimate_px") && e.contains("0.06°"),
            "{e}"
        );
    }

    fn err_of(text: &str) -> String {
        match Dataset::from_json_str(text, "t.json") {
            Ok(_) => panic!("expected an error for {text}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn rejects_bad_inputs_with_reasons() {
        let e = err_of("{ not json");
        assert!(e.contains("malformed JSON"), "{e}");
        let e = err_of(&minimal(
            r#"{"camera":0,"frame":0,"corners":[[NaN,1],[3,4],[5,6],[7,8],[9,10],[11,12]]}"#,
            CAM0,
        ));
        assert!(e.contains("NaN"), "{e}");
        let e = err_of(&minimal(
            &format!(r#"{{"camera":3,"frame":0,"corners":{GOOD_CORNERS}}}"#),
            CAM0,
        ));
        assert!(e.contains("camera id 3"), "{e}");
        let e = err_of(&minimal(
            r#"{"camera":0,"frame":0,"corners":[[1,2],[3,4],[5,6],[7,8],[9,10],[11,1e300]]}"#,
            CAM0,
        ));
        assert!(e.contains("far outside"), "{e}");
        let e = err_of(&minimal(
            r#"{"camera":0,"frame":0,"corners":[[1,2],[3,4]]}"#,
            CAM0,
        ));
        assert!(e.contains("2 corners"), "{e}");
        let e = err_of(&minimal(
            &format!(r#"{{"camera":0,"frame":0,"corners":{GOOD_CORNERS}}}"#),
            r#"{"id":0,"image_width":640,"image_height":480,"focal_estimate_px":500.0,"lensmodel":"LENSMODEL_FOO"}"#,
        ));
        assert!(e.contains("unknown lens model"), "{e}");
        let two = format!("{CAM0},{}", CAM0.replace("\"id\":0", "\"id\":1"));
        let e = err_of(&minimal(
            &format!(
                r#"{{"camera":0,"frame":0,"corners":{GOOD_CORNERS}}},{{"camera":1,"frame":1,"corners":{GOOD_CORNERS}}}"#
            ),
            &two,
        ));
        assert!(e.contains("share no board frame"), "{e}");
    }

    #[test]
    fn too_few_observations_names_the_model() {
        let text = minimal(
            &format!(r#"{{"camera":0,"frame":0,"corners":{GOOD_CORNERS}}}"#),
            CAM0,
        );
        let ds = Dataset::from_json_str(&text, "t.json").unwrap();
        let e = ds
            .check_enough_for(LensModelKind::OpenCv8)
            .unwrap_err()
            .to_string();
        assert!(e.contains("LENSMODEL_OPENCV8"), "{e}");
    }
}
