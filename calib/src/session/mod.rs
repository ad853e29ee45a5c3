//! Calibration from a recording or a folder of images (`parallax calibrate --session DIR`):
//! find every camera's images, detect the target in all of them in parallel, write the
//! observations as a FORMAT.md dataset, calibrate, and write the exports and the report.
//!
//! **Recordings.** A folder with `manifest.json` is a recording (`parallax daemon`, `parallax
//! session record`) and is read through `parallax_capture`'s reader: the frameset index of
//! `frames.csv` associates the cameras' frames (file names are not consulted), frames the
//! recorder flagged (ERROR / CORRUPT / INCOMPLETE) and framesets missing a camera are skipped,
//! files that no longer decode (a power cut before `session check`) are skipped, and all three
//! are counted in `report.json` (`recording`). PNG, JPEG and raw frames decode through
//! [`imageio`] (raw with the row's pixel format and size). Without `--rig`, the recording's
//! own `rig.toml` names the cameras and gives the focal estimates.
//!
//! **Loose folders.** `DIR/cams/<camera>/<frame>.{png,jpg,jpeg,tif,tiff}`. The frame id is the
//! last run of digits in the file name (`000012.png`, `frame_12.png` → 12); images of one
//! trigger share it across cameras.
//!
//! **Camera ids.** A dataset camera id is an integer, and with a rig file it is the camera's
//! index in the rig (`[[camera]]` order, as the simulator writes them). A camera folder is
//! named either by that integer (`cams/3/`) or by the rig camera's `id` (`cams/cam3/`, mapped
//! to its index; needs `--rig`).
//!
//! **Target points in FORMAT.md.** A dataset board is a `rows × cols` lattice of pitch
//! `spacing_m` and every observation lists `rows*cols` entries, `null` where unseen. A
//! chessboard is its own lattice. An AprilGrid's `4·N` tag corners lie on a finer lattice:
//! with tag size `s` and gap `s·ratio`, every corner coordinate is a multiple of `s/n` for the
//! smallest `n` making `n·ratio` whole (`ratio = 0.3` → `n = 10`, a 6x6 grid → 76x76 lattice).
//! The file then names each tag corner by its lattice index, the other entries are `null`,
//! and the board geometry (and mrcal's board warp, normalised over the lattice extent = the
//! outermost corners) is exact. `board.target` keeps the target's own description.
//!
//! **Partial chessboards** whose position on the board cannot be pinned down
//! (`anchored = false`) are dropped: their ids are a guess that is consistent within one
//! image but not across the cameras sharing the board pose.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use parallax_core::rig::Rig;
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};
use thiserror::Error;

use crate::calibration::{
    calibrate, CalibError, CalibrateOptions, Calibration, CameraPrior, RigPrior, ToleranceBound,
};
use crate::dataset::{Dataset, DatasetError};
use crate::detect::imageio::ImageSource;
use crate::detect::{detector_with, imageio, CornerRefinement, DetectError, Observation};
use crate::export::{self, ExportError};
use crate::report::{self, CameraMaps};
use crate::target::Target;
use crate::CalibratedCamera;

/// FORMAT.md's generator omits (camera, frame) pairs with fewer corners: a view with so few
/// corners constrains its board pose poorly and mostly adds outlier risk.
pub const MIN_CORNERS_PER_VIEW: usize = 12;

/// Largest lattice subdivision tried for an AprilGrid (`spacing_ratio` = k/n): Kalibr's grids
/// use ratios like 0.3 or 0.25; beyond 100 the lattice (and every observation) gets huge.
pub const MAX_LATTICE_DIVISIONS: usize = 100;

/// Lattice coordinates are integers to this fraction of the pitch (float round-off only).
const LATTICE_SNAP_FRAC: f64 = 1e-6;

/// Rounds of [`exclude_contradicted_views`]: each removes the views the last solve found
/// wrong as a whole; on the dome session the second round finds none new.
const MAX_EXCLUSION_ROUNDS: usize = 3;
/// A correctly numbered view fits the solved model to its corner noise (0.05–0.3 px); one
/// numbered a square off misses by the square's image size (≥ 8 px for boards the detector
/// finds), so anything beyond 2 px is not noise.
const CONTRADICTED_VIEW_MIN_PX: f64 = 0.5;
/// Relative bound for sessions with large corner noise: 10× the median view's RMS.
const CONTRADICTED_VIEW_FACTOR: f64 = 10.0;
/// A camera keeps at least this many views: below it its intrinsics rest on too little, and a
/// view that contradicts the rest is more likely the rest being wrong.
const MIN_VIEWS_KEPT: usize = 3;

/// Image extensions read from a camera folder.
const IMAGE_EXTENSIONS: [&str; 5] = ["png", "jpg", "jpeg", "tif", "tiff"];

/// Errors of a session calibration.
#[derive(Debug, Error)]
pub enum SessionError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {what}")]
    Layout { path: String, what: String },
    #[error(transparent)]
    Image(#[from] imageio::ImageIoError),
    #[error("{path}: {source}")]
    Detect {
        path: String,
        #[source]
        source: DetectError,
    },
    #[error("target: {0}")]
    Target(String),
    #[error("rig: {0}")]
    Rig(String),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Calib(#[from] CalibError),
    #[error(transparent)]
    Export(#[from] ExportError),
    #[error(transparent)]
    Recording(#[from] parallax_capture::record::RecordError),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SessionError + '_ {
    move |source| SessionError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// One camera folder of a session.
#[derive(Clone, Debug)]
pub struct SessionCamera {
    /// Folder name under `cams/`.
    pub name: String,
    /// Dataset camera id (see the module docs).
    pub id: i64,
    /// `(frame id, image)`, sorted by frame.
    pub images: Vec<(i64, ImageSource)>,
}

/// A session opened for calibration: its cameras' images and, for a recording, what was
/// skipped and the recording's own rig.
#[derive(Clone, Debug)]
pub struct Session {
    pub cameras: Vec<SessionCamera>,
    /// `Some` for a recording.
    pub recording: Option<RecordingInput>,
    /// The recording's `rig.toml`, when it has one that loads.
    pub rig: Option<Rig>,
}

/// What a recording held and what calibration left out of it (`report.json` → `recording`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct RecordingInput {
    pub session_id: String,
    /// Framesets in `frames.csv`.
    pub framesets: usize,
    /// Framesets whose frames were detected in.
    pub framesets_used: usize,
    /// Framesets skipped because a camera's frame is missing from them.
    pub incomplete_framesets_skipped: usize,
    /// Frames the recorder flagged ERROR / CORRUPT / INCOMPLETE; their framesets are skipped.
    pub corrupt_frames_skipped: usize,
    /// Framesets a studio gather flagged OUT_OF_SYNC (trigger spread, clock step): skipped.
    pub out_of_sync_framesets_skipped: usize,
    /// Frames of used framesets whose files did not decode (named in `warnings`).
    pub unreadable_frames_skipped: usize,
    pub warnings: Vec<String>,
}

impl Session {
    /// Opens `dir`: a recording when it has `manifest.json`, else a loose image folder.
    pub fn open(dir: &Path, rig: Option<&Rig>) -> Result<Session, SessionError> {
        if dir
            .join(parallax_capture::record::manifest::MANIFEST_FILE)
            .is_file()
        {
            open_recording(dir, rig)
        } else {
            Ok(Session {
                cameras: scan(dir, rig)?,
                recording: None,
                rig: None,
            })
        }
    }

    /// The rig that names the cameras: the one given, else the recording's.
    pub fn rig<'a>(&'a self, given: Option<&'a Rig>) -> Option<&'a Rig> {
        given.or(self.rig.as_ref())
    }

    /// Images over all cameras.
    pub fn images(&self) -> usize {
        self.cameras.iter().map(|c| c.images.len()).sum()
    }
}

/// Opens a recording (see the module docs).
pub fn open_recording(dir: &Path, rig: Option<&Rig>) -> Result<Session, SessionError> {
    use parallax_capture::record::SessionReader;
    let reader = SessionReader::open(dir)?;
    let m = reader.manifest();
    let own_rig = {
        let p = dir.join(&m.rig_file);
        if rig.is_none() && p.is_file() {
            Some(Rig::load(&p).map_err(|e| SessionError::Rig(format!("{}: {e}", p.display())))?)
        } else {
            None
        }
    };
    let naming = rig.or(own_rig.as_ref());
    let mut cameras: Vec<SessionCamera> = Vec::with_capacity(m.cameras.len());
    for (k, c) in m.cameras.iter().enumerate() {
        let id = match naming {
            Some(r) => camera_id_of(&c.id, Some(r)).ok_or_else(|| {
                SessionError::Rig(format!(
                    "recording camera `{}` is not a camera of rig `{}`",
                    c.id, r.id
                ))
            })?,
            None => camera_id_of(&c.id, None).unwrap_or(k as i64),
        };
        if cameras.iter().any(|o| o.id == id) {
            return Err(SessionError::Layout {
                path: dir.display().to_string(),
                what: format!("two recording cameras map to camera id {id}"),
            });
        }
        cameras.push(SessionCamera {
            name: c.id.clone(),
            id,
            images: Vec::new(),
        });
    }
    let mut input = RecordingInput {
        session_id: m.session_id.clone(),
        ..Default::default()
    };
    let ids: Vec<&str> = m.cameras.iter().map(|c| c.id.as_str()).collect();
    let (sets, counts) = reader.usable_framesets(None, &ids);
    input.framesets = counts.framesets;
    input.framesets_used = counts.used;
    input.incomplete_framesets_skipped = counts.incomplete_framesets_skipped;
    input.corrupt_frames_skipped = counts.corrupt_frames;
    input.out_of_sync_framesets_skipped = counts.out_of_sync_framesets_skipped;
    for (index, rows) in &sets {
        let frame = i64::try_from(*index).map_err(|_| SessionError::Layout {
            path: dir.display().to_string(),
            what: format!("frameset index {index} out of range"),
        })?;
        for r in rows {
            let Some(k) = m.cameras.iter().position(|c| c.id == r.camera) else {
                continue;
            };
            let src = ImageSource::of_row(dir, r).map_err(|e| SessionError::Layout {
                path: dir.display().to_string(),
                what: e.to_string(),
            })?;
            if cameras[k].images.iter().any(|(f, _)| *f == frame) {
                return Err(SessionError::Layout {
                    path: dir.display().to_string(),
                    what: format!(
                        "frames.csv: two frames of camera `{}` in frameset {frame}",
                        r.camera
                    ),
                });
            }
            cameras[k].images.push((frame, src));
        }
    }
    for c in &mut cameras {
        c.images.sort_by_key(|(f, _)| *f);
    }
    cameras.sort_by_key(|c| c.id);
    if cameras.is_empty() {
        return Err(SessionError::Layout {
            path: dir.display().to_string(),
            what: "the manifest lists no cameras".into(),
        });
    }
    Ok(Session {
        cameras,
        recording: Some(input),
        rig: own_rig,
    })
}

/// The frame id of an image file: the last run of digits in its stem.
pub fn frame_id_of(path: &Path) -> Option<i64> {
    let stem = path.file_stem()?.to_str()?;
    let digits: String = stem
        .chars()
        .rev()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

/// Camera folder name → dataset id: an integer, or a rig camera id (its rig index).
pub fn camera_id_of(name: &str, rig: Option<&Rig>) -> Option<i64> {
    if let Ok(id) = name.parse::<i64>() {
        return Some(id);
    }
    rig?.cameras
        .iter()
        .position(|c| c.id == name)
        .map(|i| i as i64)
}

/// Lists `dir/cams/*/` and their images, sorted by camera id.
pub fn scan(dir: &Path, rig: Option<&Rig>) -> Result<Vec<SessionCamera>, SessionError> {
    let cams_dir = dir.join("cams");
    let mut cams = Vec::new();
    let mut entries: Vec<PathBuf> = std::fs::read_dir(&cams_dir)
        .map_err(io_err(&cams_dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    entries.sort();
    for cdir in entries {
        let name = cdir
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        let id = camera_id_of(&name, rig).ok_or_else(|| SessionError::Layout {
            path: cdir.display().to_string(),
            what: format!(
                "camera folder `{name}` is neither an integer id nor a camera id of the rig{}",
                if rig.is_none() {
                    " (no --rig given)"
                } else {
                    ""
                }
            ),
        })?;
        let mut images: Vec<(i64, ImageSource)> = Vec::new();
        let mut files: Vec<PathBuf> = std::fs::read_dir(&cdir)
            .map_err(io_err(&cdir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            })
            .collect();
        files.sort();
        for f in files {
            let frame = frame_id_of(&f).ok_or_else(|| SessionError::Layout {
                path: f.display().to_string(),
                what: "no frame number in the file name".into(),
            })?;
            if let Some((_, other)) = images.iter().find(|(fr, _)| *fr == frame) {
                return Err(SessionError::Layout {
                    path: f.display().to_string(),
                    what: format!("frame {frame} also in {}", other.path().display()),
                });
            }
            images.push((frame, ImageSource::File(f)));
        }
        images.sort_by_key(|(f, _)| *f);
        if cams.iter().any(|c: &SessionCamera| c.id == id) {
            return Err(SessionError::Layout {
                path: cdir.display().to_string(),
                what: format!("two camera folders map to camera id {id}"),
            });
        }
        cams.push(SessionCamera { name, id, images });
    }
    cams.sort_by_key(|c| c.id);
    if cams.is_empty() {
        return Err(SessionError::Layout {
            path: cams_dir.display().to_string(),
            what: "no camera folders".into(),
        });
    }
    Ok(cams)
}

/// A target's points on a FORMAT.md lattice (see the module docs).
#[derive(Clone, Debug)]
pub struct Lattice {
    pub rows: usize,
    pub cols: usize,
    pub spacing_m: f64,
    /// Target point id → lattice index `row*cols + col`.
    pub index_of_id: Vec<usize>,
}

impl Lattice {
    /// The lattice of `target`.
    pub fn of(target: &Target) -> Result<Lattice, SessionError> {
        let (spacing_m, _) = match *target {
            Target::Chessboard { square_m, .. } => (square_m, 1),
            Target::Aprilgrid {
                tag_size_m,
                spacing_ratio,
                ..
            } => {
                let n = (1..=MAX_LATTICE_DIVISIONS)
                    .find(|&n| {
                        let k = n as f64 * spacing_ratio;
                        (k - k.round()).abs() < LATTICE_SNAP_FRAC * n as f64
                    })
                    .ok_or_else(|| {
                        SessionError::Target(format!(
                            "AprilGrid spacing_ratio {spacing_ratio} is not k/n with n ≤ \
                             {MAX_LATTICE_DIVISIONS}: its corners do not fit a FORMAT.md lattice"
                        ))
                    })?;
                (tag_size_m / n as f64, n)
            }
        };
        let pts = target.points();
        let mut rc = Vec::with_capacity(pts.len());
        for (id, p) in pts.iter().enumerate() {
            let (c, r) = (p[0] / spacing_m, p[1] / spacing_m);
            let (ci, ri) = (c.round(), r.round());
            if (c - ci).abs() > LATTICE_SNAP_FRAC
                || (r - ri).abs() > LATTICE_SNAP_FRAC
                || ci < 0.0
                || ri < 0.0
            {
                return Err(SessionError::Target(format!(
                    "point {id} at {p:?} m is off the {spacing_m} m lattice"
                )));
            }
            rc.push((ri as usize, ci as usize));
        }
        let rows = rc.iter().map(|p| p.0).max().unwrap_or(0) + 1;
        let cols = rc.iter().map(|p| p.1).max().unwrap_or(0) + 1;
        Ok(Lattice {
            rows,
            cols,
            spacing_m,
            index_of_id: rc.iter().map(|&(r, c)| r * cols + c).collect(),
        })
    }

    /// An observation as FORMAT.md corners (`rows*cols`, `None` where unseen).
    pub fn corners(&self, obs: &Observation) -> Vec<Option<[f64; 2]>> {
        let mut out = vec![None; self.rows * self.cols];
        for p in &obs.points {
            if let Some(&i) = self.index_of_id.get(p.id) {
                out[i] = Some(p.q);
            }
        }
        out
    }
}

/// What detection found in one image.
#[derive(Clone, Debug)]
pub struct ImageDetection {
    /// Index into the scanned cameras.
    pub camera: usize,
    pub frame: i64,
    pub width: u32,
    pub height: u32,
    /// `None`: target not found, or too few anchored corners.
    pub observation: Option<Observation>,
    /// A recording's frame whose file did not decode: why (naming the file). Loose folders
    /// fail on such a file instead.
    pub unreadable: Option<String>,
}

/// Detects `target` in every image of every camera (rayon, all images in parallel); calls
/// `progress` once per image done.
pub fn detect_all(
    cams: &[SessionCamera],
    target: &Target,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<ImageDetection>, SessionError> {
    detect_all_with(cams, target, CornerRefinement::default(), progress)
}

/// [`detect_all`] with a chosen chessboard corner refinement. Every image must decode.
pub fn detect_all_with(
    cams: &[SessionCamera],
    target: &Target,
    refinement: CornerRefinement,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<ImageDetection>, SessionError> {
    detect_images(cams, target, refinement, false, progress)
}

/// Detection over a [`Session`]: a recording's undecodable frames are skipped (and reported),
/// a loose folder's are errors naming the file.
pub fn detect_session(
    session: &Session,
    target: &Target,
    refinement: CornerRefinement,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<ImageDetection>, SessionError> {
    detect_images(
        &session.cameras,
        target,
        refinement,
        session.recording.is_some(),
        progress,
    )
}

fn detect_images(
    cams: &[SessionCamera],
    target: &Target,
    refinement: CornerRefinement,
    skip_unreadable: bool,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<ImageDetection>, SessionError> {
    let jobs: Vec<(usize, i64, &ImageSource)> = cams
        .iter()
        .enumerate()
        .flat_map(|(c, cam)| cam.images.iter().map(move |(f, p)| (c, *f, p)))
        .collect();
    let detector = detector_with(target, refinement);
    jobs.par_iter()
        .map(|&(camera, frame, src)| {
            let img = match imageio::load(src) {
                Ok(img) => img.to_gray(),
                Err(e) if skip_unreadable => {
                    progress();
                    return Ok(ImageDetection {
                        camera,
                        frame,
                        width: 0,
                        height: 0,
                        observation: None,
                        unreadable: Some(e.to_string()),
                    });
                }
                Err(e) => return Err(e.into()),
            };
            let obs = detector
                .detect(&img, target)
                .map_err(|source| SessionError::Detect {
                    path: src.path().display().to_string(),
                    source,
                })?
                .filter(|o| o.anchored && o.points.len() >= MIN_CORNERS_PER_VIEW);
            progress();
            Ok(ImageDetection {
                camera,
                frame,
                width: img.width,
                height: img.height,
                observation: obs,
                unreadable: None,
            })
        })
        .collect()
}

/// Per-camera inputs the dataset needs beyond the images.
#[derive(Clone, Debug)]
pub struct CameraInfo {
    pub width: u32,
    pub height: u32,
    pub focal_estimate_px: f64,
}

/// Image size of every camera (all its images must agree).
pub fn image_sizes(
    cams: &[SessionCamera],
    dets: &[ImageDetection],
) -> Result<Vec<(u32, u32)>, SessionError> {
    let mut sizes: Vec<Option<(u32, u32)>> = vec![None; cams.len()];
    for d in dets.iter().filter(|d| d.unreadable.is_none()) {
        let s = (d.width, d.height);
        match sizes[d.camera] {
            None => sizes[d.camera] = Some(s),
            Some(o) if o != s => {
                return Err(SessionError::Layout {
                    path: cams[d.camera].name.clone(),
                    what: format!(
                        "frame {} is {}x{}, other images are {}x{}",
                        d.frame, s.0, s.1, o.0, o.1
                    ),
                })
            }
            _ => {}
        }
    }
    sizes
        .into_iter()
        .zip(cams)
        .map(|(s, c)| {
            s.ok_or_else(|| SessionError::Layout {
                path: c.name.clone(),
                what: "no images".into(),
            })
        })
        .collect()
}

/// The rig camera of dataset id `id` (its rig index).
fn rig_camera(rig: &Rig, id: i64) -> Option<&parallax_core::rig::CameraSpec> {
    usize::try_from(id).ok().and_then(|i| rig.cameras.get(i))
}

/// Focal estimates from a rig's nominal lenses. Images at another resolution than the rig
/// file states are taken as scaled (binned) versions of the same optics: the focal scales by
/// the width ratio.
pub fn rig_focal_estimates(
    rig: &Rig,
    cams: &[SessionCamera],
    sizes: &[(u32, u32)],
) -> Result<Vec<f64>, SessionError> {
    cams.iter()
        .zip(sizes)
        .map(|(c, &(w, _))| {
            let rc = rig_camera(rig, c.id).ok_or_else(|| {
                SessionError::Rig(format!(
                    "camera {} (folder `{}`) is not in the rig ({} cameras)",
                    c.id,
                    c.name,
                    rig.cameras.len()
                ))
            })?;
            let lens = rc.lens.as_ref().ok_or_else(|| {
                SessionError::Rig(format!(
                    "rig camera `{}` has no nominal lens: give --focal-px",
                    rc.id
                ))
            })?;
            let f = lens.intrinsics.first().copied().unwrap_or(f64::NAN);
            Ok(f * w as f64 / rc.settings.width.max(1) as f64)
        })
        .collect()
}

/// The prior a rig file gives for the dataset's cameras (`ids` = dataset camera ids = rig
/// indices): nominal `cam_from_rig` and each camera's own tolerance (angle / distance bounds).
/// Cameras without a nominal pose or tolerance get no prior; `None` when camera 0 (the
/// solver's rig frame) has none, since every other prior is relative to it.
pub fn rig_prior(rig: &Rig, ids: &[i64]) -> Result<Option<RigPrior>, SessionError> {
    let mut cameras = Vec::new();
    for &id in ids {
        let rc = rig_camera(rig, id).ok_or_else(|| {
            SessionError::Rig(format!(
                "camera {id} is not in the rig ({} cameras)",
                rig.cameras.len()
            ))
        })?;
        let (Some(nominal), Some(tol)) = (rig.nominal_cam_from_rig(rc.index), rc.tolerance) else {
            continue;
        };
        cameras.push(CameraPrior {
            id,
            cam_from_rig: nominal,
            rot_deg: tol.rot_rad.to_degrees(),
            trans_mm: tol.trans_m * 1e3,
            bound: ToleranceBound::Norm,
        });
    }
    let has_first = ids
        .first()
        .is_some_and(|id0| cameras.iter().any(|c| c.id == *id0));
    Ok((has_first && cameras.len() > 1).then_some(RigPrior { cameras }))
}

/// The FORMAT.md dataset of a detected session.
pub fn dataset_json(
    name: &str,
    cams: &[SessionCamera],
    info: &[CameraInfo],
    target: &Target,
    lattice: &Lattice,
    dets: &[ImageDetection],
) -> Value {
    let cameras: Vec<Value> = cams
        .iter()
        .zip(info)
        .map(|(c, i)| {
            json!({"id": c.id, "image_width": i.width, "image_height": i.height,
                   "focal_estimate_px": i.focal_estimate_px})
        })
        .collect();
    let mut obs: Vec<&ImageDetection> = dets.iter().filter(|d| d.observation.is_some()).collect();
    obs.sort_by_key(|d| (d.frame, cams[d.camera].id));
    let observations: Vec<Value> = obs
        .iter()
        .filter_map(|d| {
            let o = d.observation.as_ref()?;
            Some(json!({"camera": cams[d.camera].id, "frame": d.frame,
                        "corners": lattice.corners(o)}))
        })
        .collect();
    let point_order = match target {
        Target::Chessboard { .. } => {
            "row-major: index = row*cols + col; board point = (col*spacing, row*spacing, 0)"
                .to_string()
        }
        Target::Aprilgrid { .. } => format!(
            "AprilGrid tag corners on a {}x{} lattice of pitch spacing_m (index = row*cols + col, \
             point = (col*spacing, row*spacing, 0)); entries that are no tag corner are null",
            lattice.rows, lattice.cols
        ),
    };
    json!({
        "format": crate::dataset::DATASET_FORMAT,
        "format_version": 1,
        "name": name,
        "description": "parallax calibrate --session: detected target points",
        "pixel_convention": "pixel centres at integer coordinates; (0,0) = centre of the top-left pixel",
        "cameras": cameras,
        "rig_tolerance": null,
        "board": {"type": "chessboard", "rows": lattice.rows, "cols": lattice.cols,
                  "spacing_m": lattice.spacing_m, "point_order": point_order,
                  "target": serde_json::to_value(target).unwrap_or(Value::Null)},
        "observations": observations,
    })
}

/// Per-camera detection counts.
#[derive(Clone, Debug, Serialize)]
pub struct DetectionCount {
    pub id: i64,
    pub folder: String,
    pub images: usize,
    pub detected: usize,
}

/// `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct SessionReport {
    pub format: &'static str,
    pub lensmodel: &'static str,
    /// Cross-validation evidence for the chosen model (`calibration.json` has the same).
    pub selection: crate::calibration::Selection,
    pub detection: Vec<DetectionCount>,
    /// Views left out of the final solve, with the reason.
    pub excluded_views: Vec<ExcludedView>,
    pub cameras: Vec<CameraEntry>,
    /// Dataset ids of cameras outside their mechanical tolerance.
    pub outside_tolerance: Vec<i64>,
    /// Exports that this lens model cannot be written to, even through a nearest model.
    pub skipped_exports: Vec<String>,
    /// For a recording: what it held and what was skipped.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recording: Option<RecordingInput>,
    /// Every export: written as calibrated, through a fitted nearest model (with its worst
    /// projection difference), or skipped.
    pub exports: ExportsReport,
    pub warnings: Vec<String>,
}

/// A view left out of the calibration (`report.json` → `excluded_views`).
#[derive(Clone, Debug, Serialize)]
pub struct ExcludedView {
    pub camera: i64,
    pub frame: i64,
    pub reason: &'static str,
}

/// Unreadable frames named one by one in the report; beyond it they are counted only.
const MAX_NAMED_UNREADABLE: usize = 20;

/// The recording's counts completed by detection (unreadable frames).
fn recording_input(session: &Session, dets: &[ImageDetection]) -> Option<RecordingInput> {
    let mut r = session.recording.clone()?;
    let bad: Vec<&String> = dets.iter().filter_map(|d| d.unreadable.as_ref()).collect();
    r.unreadable_frames_skipped = bad.len();
    for b in bad.iter().take(MAX_NAMED_UNREADABLE) {
        r.warnings.push(format!("skipped unreadable frame: {b}"));
    }
    if bad.len() > MAX_NAMED_UNREADABLE {
        r.warnings.push(format!(
            "… and {} more unreadable frames",
            bad.len() - MAX_NAMED_UNREADABLE
        ));
    }
    Some(r)
}

/// One camera in `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct CameraEntry {
    pub id: i64,
    pub rms_px: f64,
    pub n_corners: usize,
    pub n_outliers: usize,
    pub maps: CameraMaps,
    pub tolerance_check: Option<crate::calibration::ToleranceCheck>,
}

/// Everything a finished session run produced.
pub struct SessionOutput {
    pub calibration: Calibration,
    pub report: SessionReport,
    pub dataset: Dataset,
}

/// Options of [`run`].
pub struct SessionOptions<'a> {
    pub target: Target,
    pub rig: Option<&'a Rig>,
    /// Focal estimate (px) for cameras the rig has no lens for (or without a rig).
    pub focal_px: Option<f64>,
    pub calibrate: CalibrateOptions,
}

/// Writes `OUT/observations.json` for a detected session and returns the dataset.
pub fn write_dataset(
    out: &Path,
    name: &str,
    session: &Session,
    dets: &[ImageDetection],
    opts: &SessionOptions,
) -> Result<Dataset, SessionError> {
    let cams = &session.cameras;
    let sizes = image_sizes(cams, dets)?;
    let focal: Vec<f64> = match (session.rig(opts.rig), opts.focal_px) {
        (_, Some(f)) => vec![f; cams.len()],
        (Some(rig), None) => rig_focal_estimates(rig, cams, &sizes)?,
        (None, None) => {
            return Err(SessionError::Rig(
                "no focal estimate: give --rig (nominal lenses) or --focal-px".into(),
            ))
        }
    };
    let info: Vec<CameraInfo> = sizes
        .iter()
        .zip(&focal)
        .map(|(&(width, height), &focal_estimate_px)| CameraInfo {
            width,
            height,
            focal_estimate_px,
        })
        .collect();
    let lattice = Lattice::of(&opts.target)?;
    let v = dataset_json(name, cams, &info, &opts.target, &lattice, dets);
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let p = out.join("observations.json");
    let text = serde_json::to_string(&v).map_err(|e| SessionError::Io {
        path: p.display().to_string(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&p, &text).map_err(io_err(&p))?;
    Ok(Dataset::from_json_str(&text, &p.display().to_string())?)
}

/// One export file (or one camera of a per-camera format).
#[derive(Clone, Debug, Serialize)]
pub struct ExportEntry {
    pub format: &'static str,
    /// Camera ids it holds.
    pub cameras: Vec<i64>,
    /// The lens model written (the calibrated one, or the nearest the format has).
    pub lensmodel: &'static str,
    /// Worst projection difference (px, whole imager) of the written model against the
    /// calibrated one: 0 when written as calibrated.
    pub worst_diff_px: f64,
    pub written: bool,
    /// Why it was not written (empty when written).
    pub reason: String,
}

/// `exports.json` (and `report.json`'s `exports`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct ExportsReport {
    /// The bound above which a nearest-model conversion is not written (px).
    pub nearest_max_diff_px: f64,
    pub entries: Vec<ExportEntry>,
    /// One line per skipped export.
    pub skipped: Vec<String>,
    /// Why the folder holds cameras only (no nerfstudio `transforms.json`, no COLMAP images)
    /// and the command that writes datasets.
    pub datasets: DatasetsNote,
}

/// `exports.json`'s `datasets`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DatasetsNote {
    pub why: String,
    /// `parallax export` with this folder as the calibration (REC and DIR to fill in).
    pub command: String,
}

/// Why a calibration folder writes cameras and no dataset (README and `exports.json` say it).
pub const CAMERAS_ONLY_WHY: &str = "a calibration holds cameras, not a dataset: every file an \
    export names must exist, and the calibration's own images are of the target (none at all \
    from --observations), so the folder has no nerfstudio transforms.json and its COLMAP model \
    (colmap/) has cameras and no images; `parallax export --recording REC --calibration CAL` \
    writes complete datasets of a recording: one PNG per camera per frameset, nerfstudio \
    intrinsics per frame, COLMAP images with one rig pose per frameset";

/// Writes the exports of a calibration into `out`: `opencv/camera-<id>.yaml`, `colmap/` (a
/// COLMAP model of the cameras alone: `cameras.txt`, an `images.txt` with no image and an
/// empty `points3D.txt`, which COLMAP reads as such), `camchain.yaml` (Kalibr, with
/// `cam_overlaps` from the frames the cameras shared), and `exports.json`. No export names a
/// file that is not there: datasets with images (nerfstudio `transforms.json`, COLMAP
/// images) come from `parallax export --recording REC --calibration OUT`
/// ([`CAMERAS_ONLY_WHY`], in `exports.json`'s `datasets`). When the calibrated model has no
/// equivalent in a format, the richest model the format has is fitted to the calibrated
/// projection ([`export::nearest`]) and written if its worst difference is within
/// [`export::nearest::NEAREST_MAX_DIFF_PX`]; otherwise the export is skipped and says so.
pub fn write_exports(out: &Path, cal: &Calibration) -> Result<ExportsReport, SessionError> {
    use export::nearest::{fit_nearest, nearest_kinds, NEAREST_MAX_DIFF_PX};
    let calibrated: Vec<CalibratedCamera> = cal
        .models
        .iter()
        .zip(&cal.report.cameras)
        .map(|(m, c)| CalibratedCamera {
            id: c.id as u32,
            lens: m.lens.clone(),
            cam_from_rig: m.rt_cam_from_rig,
            width: m.image_width,
            height: m.image_height,
        })
        .collect();
    let mut frames: Vec<Vec<i64>> = vec![Vec::new(); calibrated.len()];
    for o in &cal.fit.meas.obs {
        if o.camera < frames.len() && !o.excluded {
            frames[o.camera].push(o.frame as i64);
        }
    }
    let overlaps = export::kalibr::overlaps_from_frames(&frames);
    let mut rep = ExportsReport {
        nearest_max_diff_px: NEAREST_MAX_DIFF_PX,
        datasets: DatasetsNote {
            why: CAMERAS_ONLY_WHY.to_string(),
            command: format!(
                "parallax export --recording REC --calibration {} \
                 --format nerfstudio|colmap|mrcal|opencv|kalibr --out DIR",
                out.display()
            ),
        },
        ..Default::default()
    };
    // Writes `cams` with `write`; on `Unsupported`, retries with the nearest models.
    let mut attempt = |format: &'static str,
                       cams: &[CalibratedCamera],
                       write: &dyn Fn(&[CalibratedCamera]) -> Result<(), ExportError>|
     -> Result<(), SessionError> {
        let ids: Vec<i64> = cams.iter().map(|c| c.id as i64).collect();
        let kind = cams
            .first()
            .map_or(crate::LensModelKind::Pinhole, |c| c.lens.kind);
        match write(cams) {
            Ok(()) => {
                rep.entries.push(ExportEntry {
                    format,
                    cameras: ids,
                    lensmodel: kind.mrcal_name(),
                    worst_diff_px: 0.0,
                    written: true,
                    reason: String::new(),
                });
                return Ok(());
            }
            Err(ExportError::Unsupported { .. }) => {}
            Err(e) => return Err(e.into()),
        }
        let mut why = format!("{} has no equivalent in {format}", kind.mrcal_name());
        for &target in nearest_kinds(kind) {
            let conv: Option<Vec<(CalibratedCamera, f64)>> = cams
                .iter()
                .map(|c| {
                    fit_nearest(&c.lens, target, c.width, c.height)
                        .map(|(lens, d)| (CalibratedCamera { lens, ..c.clone() }, d))
                })
                .collect();
            let Some(conv) = conv else { continue };
            let worst = conv.iter().map(|c| c.1).fold(0.0, f64::max);
            let conv: Vec<CalibratedCamera> = conv.into_iter().map(|c| c.0).collect();
            if worst > NEAREST_MAX_DIFF_PX {
                why = format!(
                    "{} has no equivalent in {format}; the nearest it has, {}, departs by {worst:.3} px (bound {NEAREST_MAX_DIFF_PX} px)",
                    kind.mrcal_name(),
                    target.mrcal_name()
                );
                continue;
            }
            match write(&conv) {
                Ok(()) => {
                    rep.entries.push(ExportEntry {
                        format,
                        cameras: ids,
                        lensmodel: target.mrcal_name(),
                        worst_diff_px: worst,
                        written: true,
                        reason: String::new(),
                    });
                    return Ok(());
                }
                Err(ExportError::Unsupported { .. }) => continue,
                Err(e) => return Err(e.into()),
            }
        }
        rep.skipped.push(format!("{format}: {why}"));
        rep.entries.push(ExportEntry {
            format,
            cameras: ids,
            lensmodel: kind.mrcal_name(),
            worst_diff_px: f64::NAN,
            written: false,
            reason: why,
        });
        Ok(())
    };
    let cv_dir = out.join("opencv");
    std::fs::create_dir_all(&cv_dir).map_err(io_err(&cv_dir))?;
    for c in &calibrated {
        let p = cv_dir.join(format!("camera-{}.yaml", c.id));
        attempt("opencv", std::slice::from_ref(c), &|cs| {
            export::opencv::write(&p, &cs[0])
        })?;
    }
    let colmap_dir = out.join("colmap");
    std::fs::create_dir_all(&colmap_dir).map_err(io_err(&colmap_dir))?;
    attempt("colmap", &calibrated, &|cs| {
        export::colmap::write_cameras(&colmap_dir, cs)
    })?;
    let kp = out.join("camchain.yaml");
    attempt("kalibr", &calibrated, &|cs| {
        export::kalibr::write_with_overlaps(&kp, cs, &overlaps)
    })?;
    let p = out.join("exports.json");
    let text = serde_json::to_string_pretty(&rep).map_err(|e| SessionError::Io {
        path: p.display().to_string(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&p, text).map_err(io_err(&p))?;
    Ok(rep)
}

/// Calibrates a detected session and writes every output into `out` (see the module docs).
pub fn calibrate_and_write(
    out: &Path,
    session: &Session,
    dets: &[ImageDetection],
    ds: Dataset,
    opts: &SessionOptions,
) -> Result<SessionOutput, SessionError> {
    let cams = &session.cameras;
    let mut copts = opts.calibrate.clone();
    if let (Some(rig), true) = (session.rig(opts.rig), copts.use_rig_prior) {
        let ids: Vec<i64> = ds.cameras.iter().map(|c| c.id).collect();
        copts.rig_prior = rig_prior(rig, &ids)?;
    }
    let (cal, ds, excluded) = exclude_contradicted_views(ds, &copts)?;
    let mut cal = cal;
    if !excluded.is_empty() {
        let list: Vec<String> = excluded
            .iter()
            .map(|v| format!("camera {} frame {}", v.camera, v.frame))
            .collect();
        cal.report.warnings.push(format!(
            "{} views excluded and the calibration re-run: the solved model contradicts each \
             as a whole (a partial board numbered from the wrong edge?): {}",
            excluded.len(),
            list.join(", ")
        ));
    }
    cal.write(out)?;
    let exports = write_exports(out, &cal)?;
    let rdir = out.join("report");
    std::fs::create_dir_all(&rdir).map_err(io_err(&rdir))?;
    let mut cameras = Vec::new();
    let mut residuals = Vec::new();
    for (c, cr) in cal.report.cameras.iter().enumerate() {
        residuals.push(report::camera_residuals(
            &cal.fit,
            c,
            cr.id,
            &ds.frame_ids,
            cr.image_width,
            cr.image_height,
        ));
        let maps = report::write_camera_maps(
            &rdir,
            cr.id,
            &cal.fit,
            c,
            cr.image_width,
            cr.image_height,
            cr.uncertainty.as_ref(),
        )?;
        cameras.push(CameraEntry {
            id: cr.id,
            rms_px: cr.rms_px,
            n_corners: cr.n_corners,
            n_outliers: cr.n_outliers,
            maps,
            tolerance_check: cr.tolerance_check.clone(),
        });
    }
    let mut counts: BTreeMap<usize, (usize, usize)> = BTreeMap::new();
    for d in dets.iter().filter(|d| d.unreadable.is_none()) {
        let e = counts.entry(d.camera).or_default();
        e.0 += 1;
        e.1 += usize::from(d.observation.is_some());
    }
    let detection = cams
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let (images, detected) = counts.get(&i).copied().unwrap_or_default();
            DetectionCount {
                id: c.id,
                folder: c.name.clone(),
                images,
                detected,
            }
        })
        .collect();
    let p = rdir.join("residuals.json");
    let text =
        serde_json::to_string(&json!({ "cameras": residuals })).map_err(|e| SessionError::Io {
            path: p.display().to_string(),
            source: std::io::Error::other(e),
        })?;
    std::fs::write(&p, text).map_err(io_err(&p))?;
    let mut excluded_views: Vec<ExcludedView> = excluded
        .iter()
        .map(|v| ExcludedView {
            camera: v.camera,
            frame: v.frame,
            reason: "contradicted: the solved model misses the whole view (a partial board \
                     numbered from the wrong edge?); calibration re-run without it",
        })
        .collect();
    excluded_views.extend(cal.report.dropped_views.iter().map(|v| ExcludedView {
        camera: v.camera,
        frame: v.frame,
        reason: "dropped by the solver: its corners contradict the other cameras' views of \
                 the same frame",
    }));
    let report = SessionReport {
        format: "parallax-calibration-report",
        excluded_views,
        lensmodel: cal.report.lensmodel,
        selection: cal.report.selection.clone(),
        detection,
        outside_tolerance: cal
            .report
            .cameras
            .iter()
            .filter(|c| {
                c.tolerance_check
                    .as_ref()
                    .is_some_and(|t| !t.within_tolerance)
            })
            .map(|c| c.id)
            .collect(),
        cameras,
        skipped_exports: exports.skipped.clone(),
        exports,
        recording: recording_input(session, dets),
        warnings: cal.report.warnings.clone(),
    };
    let p = rdir.join("report.json");
    let text = serde_json::to_string_pretty(&report).map_err(|e| SessionError::Io {
        path: p.display().to_string(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&p, text).map_err(io_err(&p))?;
    Ok(SessionOutput {
        calibration: cal,
        report,
        dataset: ds,
    })
}

/// Calibrates, then removes the views the solved model contradicts as a whole and calibrates
/// again without them, until none is new. Such a view is almost always a partial board the
/// detector numbered from the wrong edge: its corners fit a board pose of its own perfectly,
/// so only the other cameras of its frame expose it, and the solver keeps it whole (its
/// `protected_views`) or leaves it out of one solve only (`dropped_views`) — while it is in,
/// it drags the seed and the cameras that share its frame. A view counts as contradicted
/// when its RMS over all corners under the solved model exceeds both
/// [`CONTRADICTED_VIEW_MIN_PX`] and [`CONTRADICTED_VIEW_FACTOR`] × the median view's. A view
/// is kept when it is alone in its frame (nothing to contradict) or when removing it would
/// leave its camera with fewer than [`MIN_VIEWS_KEPT`]. Returns the last calibration, its
/// dataset and what was removed.
pub fn exclude_contradicted_views(
    mut ds: Dataset,
    copts: &CalibrateOptions,
) -> Result<(Calibration, Dataset, Vec<crate::calibration::ViewRef>), SessionError> {
    let mut cal = calibrate(&ds, copts)?;
    let mut excluded = Vec::new();
    for _ in 0..MAX_EXCLUSION_ROUNDS {
        let fit = &cal.fit;
        let rms: Vec<f64> = fit
            .meas
            .obs
            .iter()
            .map(|o| {
                let (sum, n) = (0..o.points.len())
                    .filter_map(|i| {
                        crate::problem::corner_residual(&fit.state, &fit.cfg, &fit.meas.board, o, i)
                    })
                    .fold((0.0, 0usize), |(s, n), r| {
                        (s + r[0] * r[0] + r[1] * r[1], n + 1)
                    });
                if n == 0 {
                    f64::INFINITY
                } else {
                    (0.5 * sum / n as f64).sqrt()
                }
            })
            .collect();
        let mut sorted: Vec<f64> = rms.iter().copied().filter(|r| r.is_finite()).collect();
        sorted.sort_by(f64::total_cmp);
        let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
        let limit = (CONTRADICTED_VIEW_FACTOR * median).max(CONTRADICTED_VIEW_MIN_PX);
        let mut views_left: BTreeMap<usize, usize> = BTreeMap::new();
        let mut views_in_frame: BTreeMap<usize, usize> = BTreeMap::new();
        for o in &ds.observations {
            *views_left.entry(o.camera).or_default() += 1;
            *views_in_frame.entry(o.frame).or_default() += 1;
        }
        // Worst first, so the per-camera floor keeps the better views.
        let mut order: Vec<usize> = (0..rms.len()).filter(|&k| rms[k] > limit).collect();
        order.sort_by(|&a, &b| rms[b].total_cmp(&rms[a]));
        let mut drop = vec![false; ds.observations.len()];
        for k in order {
            let o = &ds.observations[k];
            let left = views_left.get(&o.camera).copied().unwrap_or(0);
            let in_frame = views_in_frame.get(&o.frame).copied().unwrap_or(0);
            if left > MIN_VIEWS_KEPT && in_frame > 1 {
                views_left.insert(o.camera, left - 1);
                views_in_frame.insert(o.frame, in_frame - 1);
                drop[k] = true;
                excluded.push(crate::calibration::ViewRef {
                    camera: ds.cameras[o.camera].id,
                    frame: ds.frame_ids[o.frame],
                });
            }
        }
        if !drop.iter().any(|&d| d) {
            break;
        }
        let mut k = 0;
        ds.observations.retain(|_| {
            k += 1;
            !drop[k - 1]
        });
        // A frame left with no view has no board pose to solve for.
        let mut seen = vec![false; ds.frame_ids.len()];
        for o in &ds.observations {
            seen[o.frame] = true;
        }
        ds = ds.subset_frames(|f| seen[f]).0;
        cal = calibrate(&ds, copts)?;
    }
    Ok((cal, ds, excluded))
}

/// The dataset name: the rig's id, else the session folder's name.
pub fn session_name(dir: &Path, rig: Option<&Rig>) -> String {
    rig.map_or_else(
        || {
            dir.file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("session")
                .to_string()
        },
        |r| r.id.clone(),
    )
}

/// The whole run without progress reporting: open (recording or folder), detect, write
/// observations, calibrate, write exports and report.
pub fn run(dir: &Path, out: &Path, opts: &SessionOptions) -> Result<SessionOutput, SessionError> {
    run_with(dir, out, opts, CornerRefinement::default(), &|_| {})
}

/// Progress of [`run_with`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    /// Detection starts over this many images.
    Detecting { images: usize },
    /// One image done.
    Detected,
    /// The solve starts.
    Calibrating { cameras: usize, observations: usize },
}

/// The calibration stage: [`run`] with a corner refinement and progress callbacks.
pub fn run_with(
    dir: &Path,
    out: &Path,
    opts: &SessionOptions,
    refinement: CornerRefinement,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<SessionOutput, SessionError> {
    let session = Session::open(dir, opts.rig)?;
    progress(Progress::Detecting {
        images: session.images(),
    });
    let dets = detect_session(&session, &opts.target, refinement, &|| {
        progress(Progress::Detected)
    })?;
    let name = session_name(dir, session.rig(opts.rig));
    let ds = write_dataset(out, &name, &session, &dets, opts)?;
    progress(Progress::Calibrating {
        cameras: ds.cameras.len(),
        observations: ds.observations.len(),
    });
    calibrate_and_write(out, &session, &dets, ds, opts)
}

#[cfg(test)]
mod tests;
