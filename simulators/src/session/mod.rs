//! Simulated calibration sessions (the dance rendered by every camera, with exact truth) and
//! simulated scene datasets ([`scene`]).
//!
//! A session comes from a [`SimSessionOptions`] (COLMAP-style synthetic-dataset options);
//! [`SimSession::write`] lays it out as
//! `DIR/cams/<id>/<frame:06>.png`, `DIR/observations.json` (calib-bench-dataset: true corners
//! plus the rig's pixel noise), `DIR/truth.json` (calib-bench-truth) and
//! `DIR/truth/camera-<id>.cameramodel` (mrcal).
//!
//! [`source`] turns a session (or a scene) into a `FrameSource` for the sim backend, so it can
//! be recorded through the capture path instead (`parallax sim session --via-capture`): images
//! then live at `DIR/cams/<rig camera id>/<frameset:08>.png` and the truth files are keyed by
//! frameset index ([`SimSession::recorded_as`]).

pub mod bench;
pub mod files;
pub mod rig;
pub mod scene;
pub mod source;
pub mod studio;

use crate::dance::{self, BoardPose, DanceCamera, DanceOptions};
use crate::render::{BoardLook, BoardRenderer, BoardWarp, Imaging, RayMap};
use crate::SimError;
use files::*;
use glam::DMat3;
use parallax_calib::cameramodel::CameraModel;
use parallax_calib::{Lens, LensModelKind, Target};
use parallax_core::pose::RtJson;
use parallax_core::{ImageU8, Rng, Rt};
use rayon::prelude::*;
use serde_json::{json, Value};
use std::path::Path;

/// One simulated camera: its true lens, true pose in the rig and image size.
#[derive(Clone, Debug)]
pub struct SimCamera {
    pub id: u32,
    pub lens: Lens,
    pub cam_from_rig: Rt,
    pub width: u32,
    pub height: u32,
    /// Mechanical-design pose written as the prior (`nominal_rt_cam_from_rig`), if any.
    pub nominal_cam_from_rig: Option<Rt>,
    /// Datasheet focal length written as `focal_estimate_px`.
    pub focal_estimate_px: f64,
}

/// Everything a simulated calibration session is made from.
#[derive(Clone, Debug)]
pub struct SimSessionOptions {
    pub name: String,
    pub cameras: Vec<SimCamera>,
    pub target: Target,
    pub warp: BoardWarp,
    pub look: BoardLook,
    /// σ of the iid Gaussian noise added to each corner coordinate in observations.json (px).
    pub noise_px: f64,
    /// Optics and sensor of the rendered images (blur σ, image noise, vignetting, exposure).
    pub imaging: Imaging,
    pub dance: DanceOptions,
    /// Mechanical tolerance of the rig (written as `rig_tolerance`), if any.
    pub rig_tolerance: Option<(f64, f64)>,
    pub seed: u64,
}

/// Streams of the session's seed, so images, observations and rig jitter are independent.
const STREAM_OBSERVATIONS: u64 = 1;
const STREAM_IMAGES: u64 = 2;
const STREAM_RIG: u64 = 3;

/// The bench's studio-array lens (array8_4x2): 3 MP, ~70° HFOV, moderate OPENCV8 barrel.
pub const ARRAY_LENS_OPENCV8: [f64; 12] = [
    1450.0, 1450.0, 1024.0, 768.0, -0.12, 0.05, 2e-4, -1e-4, -0.005, 0.02, 0.004, 0.0005,
];

impl SimSessionOptions {
    /// One camera with `lens`, the 10x10 4 cm bench board, 0.3 px corner noise, 40 poses.
    pub fn mono(lens: Lens, width: u32, height: u32) -> Self {
        let f = lens.params[0];
        SimSessionOptions {
            name: "sim_mono".into(),
            cameras: vec![SimCamera {
                id: 0,
                lens,
                cam_from_rig: Rt::IDENTITY,
                width,
                height,
                nominal_cam_from_rig: None,
                focal_estimate_px: f,
            }],
            target: bench_board(),
            warp: BoardWarp::default(),
            look: BoardLook::default(),
            noise_px: 0.3,
            imaging: Imaging::default(),
            dance: DanceOptions::default(),
            rig_tolerance: None,
            seed: 0,
        }
    }

    /// The bench's `array8_4x2`: 8 cameras on a 4x2 grid with 12 cm pitch looking along +z,
    /// 2048x1536, OPENCV8 truth with per-camera jitter (focal ±1 %, principal point ±10 px),
    /// true poses = nominal within ±1° per Rodrigues component and ±2 mm of centre per axis.
    pub fn planar_4x2() -> Self {
        Self::planar_grid(4, 2, 0.12, 2048, 1536, 0)
    }

    /// A planar `ncols × nrows` array with `pitch_m`, the bench's array lens scaled to `width`.
    pub fn planar_grid(
        ncols: u32,
        nrows: u32,
        pitch_m: f64,
        width: u32,
        height: u32,
        seed: u64,
    ) -> Self {
        const ROT_TOL_DEG: f64 = 1.0;
        const TRANS_TOL_MM: f64 = 2.0;
        const FOCAL_JITTER: f64 = 0.01;
        const PP_JITTER_PX: f64 = 10.0;
        let scale = width as f64 / 2048.0;
        let mut rng = Rng::derive(seed, STREAM_RIG);
        let mut cameras = Vec::new();
        for iy in 0..nrows {
            for ix in 0..ncols {
                let id = iy * ncols + ix;
                let centre = glam::DVec3::new(ix as f64 * pitch_m, iy as f64 * pitch_m, 0.0);
                let nominal = Rt::from_rotation_translation(DMat3::IDENTITY, -centre);
                let mut p = ARRAY_LENS_OPENCV8.to_vec();
                for v in &mut p[..4] {
                    *v *= scale;
                }
                let mut actual = nominal;
                if id != 0 {
                    let fj = 1.0 + rng.range(-1.0, 1.0) * FOCAL_JITTER;
                    p[0] *= fj;
                    p[1] *= fj;
                    p[2] += rng.range(-1.0, 1.0) * PP_JITTER_PX * scale;
                    p[3] += rng.range(-1.0, 1.0) * PP_JITTER_PX * scale;
                    let r = [0; 3].map(|_| rng.range(-1.0, 1.0) * ROT_TOL_DEG.to_radians());
                    let dc = glam::DVec3::new(
                        rng.range(-1.0, 1.0),
                        rng.range(-1.0, 1.0),
                        rng.range(-1.0, 1.0),
                    ) * (TRANS_TOL_MM * 1e-3);
                    let rot = parallax_core::pose::rodrigues_to_matrix(r);
                    actual = Rt {
                        r,
                        t: (-(rot * (centre + dc))).to_array(),
                    };
                }
                cameras.push(SimCamera {
                    id,
                    // Parameter count is fixed above, and all values are finite.
                    lens: Lens {
                        kind: LensModelKind::OpenCv8,
                        params: p,
                    },
                    cam_from_rig: actual,
                    width,
                    height,
                    nominal_cam_from_rig: Some(nominal),
                    focal_estimate_px: 1500.0 * scale,
                });
            }
        }
        SimSessionOptions {
            name: format!("sim_array{}_{}x{}", ncols * nrows, ncols, nrows),
            cameras,
            target: bench_board(),
            warp: BoardWarp::default(),
            look: BoardLook::default(),
            noise_px: 0.3,
            imaging: Imaging::default(),
            dance: DanceOptions::default(),
            rig_tolerance: Some((ROT_TOL_DEG, TRANS_TOL_MM)),
            seed,
        }
    }
}

/// The bench's board: 10x10 inner corners, 4 cm squares.
pub fn bench_board() -> Target {
    Target::Chessboard {
        rows: 10,
        cols: 10,
        square_m: 0.04,
    }
}

/// The asymmetric array board the demo uses (calib/targets/checkerboard-11x8-40mm.toml): 11x8
/// inner corners, 4 cm squares. Rows + cols odd, so its square colours orient it and every
/// camera of an array numbers the corners alike (a square board cannot be oriented from one
/// image).
pub fn array_board() -> Target {
    Target::Chessboard {
        rows: 8,
        cols: 11,
        square_m: 0.04,
    }
}

/// A generated session: the dance, the truth corners and the noisy observations.
#[derive(Clone, Debug)]
pub struct SimSession {
    pub options: SimSessionOptions,
    pub board: BoardRenderer,
    pub poses: Vec<BoardPose>,
    /// Noise-free corners per (pose index, camera index); `None` = not visible.
    pub true_corners: Vec<Vec<Vec<Option<[f64; 2]>>>>,
    /// What observations.json holds (noisy, rounded, pairs with < 12 corners omitted).
    pub observations: Vec<ObservationJson>,
}

fn round_px(v: f64) -> f64 {
    (v / STORED_PRECISION_PX).round() * STORED_PRECISION_PX
}

impl SimSession {
    /// Generates the dance and the observations (no rendering yet).
    pub fn new(options: SimSessionOptions) -> Result<Self, SimError> {
        if options.cameras.is_empty() {
            return Err(SimError::invalid("cameras", "at least one camera"));
        }
        for c in &options.cameras {
            Lens::new(c.lens.kind, c.lens.params.clone()).map_err(|source| SimError::Lens {
                camera: c.id,
                source,
            })?;
            if c.width < 2 || c.height < 2 {
                return Err(SimError::invalid(
                    "width/height",
                    format!("camera {}: {}x{}", c.id, c.width, c.height),
                ));
            }
        }
        if !(options.noise_px >= 0.0) {
            return Err(SimError::invalid("noise_px", "must be ≥ 0"));
        }
        let board = BoardRenderer::new(options.target.clone(), options.warp, options.look);
        let dcams: Vec<DanceCamera> = options
            .cameras
            .iter()
            .map(|c| DanceCamera {
                lens: &c.lens,
                width: c.width,
                height: c.height,
                cam_from_rig: c.cam_from_rig,
            })
            .collect();
        let mut dopts = options.dance.clone();
        dopts.seed = options.seed;
        let poses = dance::dance(&dcams, &board, &dopts)?;
        let true_corners: Vec<Vec<Vec<Option<[f64; 2]>>>> = poses
            .iter()
            .map(|p| {
                dcams
                    .iter()
                    .map(|c| {
                        dance::project_points(&board, c, &c.cam_from_rig.compose(&p.rig_from_board))
                    })
                    .collect()
            })
            .collect();
        let obs_seed = Rng::derive(options.seed, STREAM_OBSERVATIONS).next_u64();
        let mut observations = Vec::new();
        for (k, pose) in poses.iter().enumerate() {
            for (ci, cam) in options.cameras.iter().enumerate() {
                let truth = &true_corners[k][ci];
                if truth.iter().flatten().count() < dopts.min_corners {
                    continue;
                }
                let mut rng = Rng::derive(obs_seed, ((ci as u64) << 32) | pose.frame as u64);
                let corners = truth
                    .iter()
                    .map(|q| {
                        q.map(|q| {
                            [
                                round_px(q[0] + rng.gauss(options.noise_px)),
                                round_px(q[1] + rng.gauss(options.noise_px)),
                            ]
                        })
                    })
                    .collect();
                observations.push(ObservationJson {
                    camera: cam.id,
                    frame: pose.frame,
                    corners,
                });
            }
        }
        Ok(SimSession {
            options,
            board,
            poses,
            true_corners,
            observations,
        })
    }

    /// Ray map of camera `ci` (one unproject per pixel corner).
    pub fn ray_map(&self, ci: usize) -> RayMap {
        let c = &self.options.cameras[ci];
        RayMap::new(&c.lens, c.width, c.height, false)
    }

    /// Renders pose `k` through camera `ci` with `rays` from [`Self::ray_map`]: 8-bit grey.
    pub fn render(&self, ci: usize, k: usize, rays: &RayMap) -> ImageU8 {
        let cam = &self.options.cameras[ci];
        let cam_from_board = cam.cam_from_rig.compose(&self.poses[k].rig_from_board);
        let mut radiance =
            self.board
                .render_radiance(rays, &cam_from_board, &self.options.imaging, false);
        let img_seed = Rng::derive(self.options.seed, STREAM_IMAGES).next_u64();
        let stream = ((ci as u64) << 32) | self.poses[k].frame as u64;
        self.options
            .imaging
            .develop(&mut radiance, img_seed, stream)
    }

    /// The `calib-bench-dataset` file.
    pub fn dataset_file(&self) -> DatasetFile {
        let o = &self.options;
        DatasetFile {
            format: "calib-bench-dataset",
            format_version: FORMAT_VERSION,
            name: o.name.clone(),
            description: format!(
                "parallax-sim: {} camera(s), {} board poses, {:?}, seed {}",
                o.cameras.len(),
                self.poses.len(),
                o.target,
                o.seed
            ),
            pixel_convention: PIXEL_CONVENTION,
            cameras: o
                .cameras
                .iter()
                .map(|c| DatasetCamera {
                    id: c.id,
                    image_width: c.width,
                    image_height: c.height,
                    focal_estimate_px: c.focal_estimate_px,
                    nominal_rt_cam_from_rig: c.nominal_cam_from_rig.map(RtJson::from),
                })
                .collect(),
            rig_tolerance: o
                .rig_tolerance
                .map(|(rot_deg, trans_mm)| RigTolerance { rot_deg, trans_mm }),
            board: board_json(&o.target),
            noise_px_stdev: o.noise_px,
            observations: self.observations.clone(),
        }
    }

    /// The `calib-bench-truth` file.
    pub fn truth_file(&self) -> TruthFile {
        let o = &self.options;
        TruthFile {
            format: "calib-bench-truth",
            format_version: FORMAT_VERSION,
            name: o.name.clone(),
            rig_frame: "camera 0 frame (x right, y down, z forward)",
            cameras: o
                .cameras
                .iter()
                .map(|c| TruthCamera {
                    id: c.id,
                    lensmodel: c.lens.kind.mrcal_name(),
                    intrinsics: c.lens.params.clone(),
                    image_width: c.width,
                    image_height: c.height,
                    rt_cam_from_rig: c.cam_from_rig.into(),
                })
                .collect(),
            board_warp: BoardWarpJson {
                model: WARP_MODEL,
                kx_m: o.warp.kx_m,
                ky_m: o.warp.ky_m,
            },
            board_poses: self
                .poses
                .iter()
                .map(|p| BoardPoseJson {
                    frame: p.frame,
                    rt_rig_from_board: p.rig_from_board.into(),
                })
                .collect(),
            noise: NoiseJson {
                pixel_stdev: o.noise_px,
                distribution: "iid gaussian per coordinate",
                outlier_frac: 0.0,
                outlier_px: 0.0,
                n_outliers_injected: 0,
                stored_precision_px: STORED_PRECISION_PX,
            },
        }
    }

    /// Writes the JSON files and the cameramodels (no images).
    pub fn write_files(&self, dir: &Path) -> Result<(), SimError> {
        create_dir(&dir.join("truth"))?;
        write_json(&dir.join("observations.json"), &self.dataset_file())?;
        write_json(&dir.join("truth.json"), &self.truth_file())?;
        for c in &self.options.cameras {
            let p = dir
                .join("truth")
                .join(format!("camera-{}.cameramodel", c.id));
            CameraModel {
                lens: c.lens.clone(),
                rt_cam_from_rig: c.cam_from_rig,
                image_width: c.width,
                image_height: c.height,
            }
            .write(&p)
            .map_err(|e| SimError::CameraModel(e.to_string()))?;
        }
        Ok(())
    }

    /// Writes everything: files, then `cams/<id>/<frame:06>.png` for every camera and pose
    /// (one ray map per camera, frames in parallel). Returns the number of images written.
    pub fn write(&self, dir: &Path) -> Result<usize, SimError> {
        self.write_with(dir, &|_, _| {})
    }

    /// [`Self::write`], calling `progress(images written, images in all)` after each image
    /// (from the rendering threads).
    pub fn write_with(
        &self,
        dir: &Path,
        progress: &(dyn Fn(usize, usize) + Sync),
    ) -> Result<usize, SimError> {
        self.write_files(dir)?;
        let total = self.options.cameras.len() * self.poses.len();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let mut n = 0;
        for (ci, cam) in self.options.cameras.iter().enumerate() {
            let cdir = dir.join("cams").join(cam.id.to_string());
            create_dir(&cdir)?;
            let rays = self.ray_map(ci);
            (0..self.poses.len()).into_par_iter().try_for_each(|k| {
                let img = self.render(ci, k, &rays);
                write_png_u8(&cdir.join(format!("{:06}.png", self.poses[k].frame)), &img)?;
                let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(d, total);
                Ok::<(), SimError>(())
            })?;
            n += self.poses.len();
        }
        Ok(n)
    }
}

/// FORMAT.md `board` object (chessboard as the bench writes it; AprilGrid with its fields).
pub fn board_json(target: &Target) -> BoardJson {
    let (kind, v) = match *target {
        Target::Chessboard {
            rows,
            cols,
            square_m,
        } => (
            "chessboard",
            json!({"rows": rows, "cols": cols, "spacing_m": square_m,
                   "point_order": "row-major: index = row*cols + col; board point = (col*spacing, row*spacing, 0)"}),
        ),
        Target::Aprilgrid {
            tag_rows,
            tag_cols,
            tag_size_m,
            spacing_ratio,
            first_id,
        } => (
            "aprilgrid",
            json!({"tag_rows": tag_rows, "tag_cols": tag_cols, "tag_size_m": tag_size_m,
                   "spacing_ratio": spacing_ratio, "first_id": first_id,
                   "point_order": "index = tag_id*4 + k; k = 0 (x0+s,y0), 1 (x0,y0), 2 (x0,y0+s), 3 (x0+s,y0+s)"}),
        ),
    };
    let fields = match v {
        Value::Object(m) => m,
        _ => serde_json::Map::new(),
    };
    BoardJson {
        kind: kind.into(),
        fields,
    }
}
