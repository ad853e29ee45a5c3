//! Synthetic calibration datasets with exact ground truth, from an options struct: planar
//! camera arrays looking at a chessboard moved through a volume in front of them. Used by the
//! tests (small sizes) and by `parallax bench calib` (scaling runs up to 64 cameras).

use parallax_core::{Rng, Rt};

use super::{Board, CameraSpec, Dataset, Observation, RigTolerance};
use crate::lens::Lens;

/// Corners per (camera, frame) below which FORMAT.md's generator drops the observation.
const MIN_VISIBLE_CORNERS: usize = 12;

/// What to generate.
#[derive(Clone, Debug)]
pub struct SynthOptions {
    /// Cameras on a planar grid `cols x rows` (row-major, camera 0 at the origin).
    pub cameras: usize,
    /// Cameras per grid row.
    pub grid_cols: usize,
    /// Board poses.
    pub frames: usize,
    /// Grid pitch, metres.
    pub pitch_m: f64,
    /// The true lens of camera 0; others get focal / principal-point jitter.
    pub lens: Lens,
    pub image_width: u32,
    pub image_height: u32,
    /// Per-coordinate Gaussian noise, px.
    pub noise_px: f64,
    /// Relative focal jitter between cameras (uniform ±).
    pub focal_jitter_frac: f64,
    /// Board distance range from the array, metres.
    pub distance_m: (f64, f64),
    /// Board tilt (uniform ± per axis), degrees.
    pub tilt_deg: f64,
    /// Mechanical tolerance used to perturb the true poses from the nominal grid.
    pub tolerance: RigTolerance,
    /// Seed error of `focal_estimate_px` (relative).
    pub focal_estimate_error: f64,
    pub board: Board,
    pub seed: u64,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            cameras: 4,
            grid_cols: 2,
            frames: 40,
            pitch_m: 0.12,
            lens: Lens {
                kind: crate::lens::LensModelKind::Pinhole,
                params: vec![1000.0, 1000.0, 639.5, 479.5],
            },
            image_width: 1280,
            image_height: 960,
            noise_px: 0.3,
            focal_jitter_frac: 0.01,
            distance_m: (0.8, 1.6),
            tilt_deg: 30.0,
            tolerance: RigTolerance {
                rot_deg: 1.0,
                trans_mm: 2.0,
            },
            focal_estimate_error: 0.05,
            board: Board {
                rows: 10,
                cols: 10,
                spacing_m: 0.04,
            },
            seed: 0,
        }
    }
}

/// Ground truth of a synthetic dataset.
#[derive(Clone, Debug)]
pub struct SynthTruth {
    pub lenses: Vec<Lens>,
    pub rt_cam_from_rig: Vec<Rt>,
    /// Per dataset frame index.
    pub rt_rig_from_board: Vec<Rt>,
}

/// Generates a dataset and its truth. Frames no camera sees are skipped (so the dataset may
/// have fewer frames than asked).
pub fn generate(opt: &SynthOptions) -> (Dataset, SynthTruth) {
    let mut rng = Rng::new(opt.seed);
    let ncols = opt.grid_cols.max(1);
    let mut lenses = Vec::with_capacity(opt.cameras);
    let mut rt_cam_from_rig = Vec::with_capacity(opt.cameras);
    let mut cameras = Vec::with_capacity(opt.cameras);
    let rot_tol = opt.tolerance.rot_deg.to_radians();
    let trans_tol = opt.tolerance.trans_mm * 1e-3;
    for c in 0..opt.cameras {
        let centre_nom = [
            (c % ncols) as f64 * opt.pitch_m,
            (c / ncols) as f64 * opt.pitch_m,
            0.0,
        ];
        let nominal = Rt {
            r: [0.0; 3],
            t: [-centre_nom[0], -centre_nom[1], -centre_nom[2]],
        };
        let truth = if c == 0 {
            Rt::IDENTITY
        } else {
            let r = [
                rng.range(-rot_tol, rot_tol),
                rng.range(-rot_tol, rot_tol),
                rng.range(-rot_tol, rot_tol),
            ];
            let centre = glam::DVec3::from(centre_nom)
                + glam::DVec3::new(
                    rng.range(-trans_tol, trans_tol),
                    rng.range(-trans_tol, trans_tol),
                    rng.range(-trans_tol, trans_tol),
                );
            let rot = parallax_core::pose::rodrigues_to_matrix(r);
            Rt {
                r,
                t: (-(rot * centre)).to_array(),
            }
        };
        let mut params = opt.lens.params.clone();
        if c > 0 {
            let s = 1.0 + rng.range(-opt.focal_jitter_frac, opt.focal_jitter_frac);
            params[0] *= s;
            params[1] *= s;
            params[2] += rng.range(-5.0, 5.0);
            params[3] += rng.range(-5.0, 5.0);
        }
        lenses.push(Lens {
            kind: opt.lens.kind,
            params,
        });
        rt_cam_from_rig.push(truth);
        cameras.push(CameraSpec {
            id: c as i64,
            image_width: opt.image_width,
            image_height: opt.image_height,
            focal_estimate_px: opt.lens.params[0] * (1.0 + opt.focal_estimate_error),
            nominal_rt_cam_from_rig: Some(nominal),
            lensmodel: None,
        });
    }
    // Boards in front of the array's centre, spread so each camera sees most of them.
    let array_w = (ncols.min(opt.cameras) - 1) as f64 * opt.pitch_m;
    let array_h = ((opt.cameras + ncols - 1) / ncols - 1) as f64 * opt.pitch_m;
    let board_w = (opt.board.cols - 1) as f64 * opt.board.spacing_m;
    let board_h = (opt.board.rows - 1) as f64 * opt.board.spacing_m;
    let hfov_half = (opt.image_width as f64 / 2.0 / opt.lens.params[0]).atan();
    let vfov_half = (opt.image_height as f64 / 2.0 / opt.lens.params[1]).atan();
    let tilt = opt.tilt_deg.to_radians();
    let mut frame_ids = Vec::new();
    let mut board_poses = Vec::new();
    let mut observations = Vec::new();
    for f in 0..opt.frames {
        let z = rng.range(opt.distance_m.0, opt.distance_m.1);
        let cx = array_w / 2.0 + rng.range(-0.6, 0.6) * z * hfov_half.tan();
        let cy = array_h / 2.0 + rng.range(-0.6, 0.6) * z * vfov_half.tan();
        let r = [
            rng.range(-tilt, tilt),
            rng.range(-tilt, tilt),
            rng.range(-0.3, 0.3),
        ];
        let rot = parallax_core::pose::rodrigues_to_matrix(r);
        let centre_in_board = glam::DVec3::new(board_w / 2.0, board_h / 2.0, 0.0);
        let t = glam::DVec3::new(cx, cy, z) - rot * centre_in_board;
        let rig_from_board = Rt { r, t: t.to_array() };
        let frame_index = frame_ids.len();
        let mut any = false;
        for c in 0..opt.cameras {
            let cam_from_board = rt_cam_from_rig[c].compose(&rig_from_board);
            let rot_cb = cam_from_board.rotation();
            let t_cb = cam_from_board.translation();
            let mut corners = Vec::with_capacity(opt.board.num_points());
            for j in 0..opt.board.num_points() {
                let p = rot_cb * glam::DVec3::from(opt.board.point_flat(j)) + t_cb;
                let q = lenses[c].project(p.to_array()).and_then(|q| {
                    let q = [
                        q[0] + rng.gauss(opt.noise_px),
                        q[1] + rng.gauss(opt.noise_px),
                    ];
                    let inside = q[0] >= 0.0
                        && q[1] >= 0.0
                        && q[0] <= opt.image_width as f64 - 1.0
                        && q[1] <= opt.image_height as f64 - 1.0;
                    inside.then_some(q)
                });
                corners.push(q);
            }
            if corners.iter().filter(|c| c.is_some()).count() >= MIN_VISIBLE_CORNERS {
                observations.push(Observation {
                    camera: c,
                    frame: frame_index,
                    corners,
                });
                any = true;
            }
        }
        if any {
            frame_ids.push(f as i64);
            board_poses.push(rig_from_board);
        }
    }
    let ds = Dataset {
        name: format!("synth_{}x{}", opt.cameras, opt.frames),
        source: "<synthetic>".into(),
        cameras,
        rig_tolerance: Some(opt.tolerance),
        board: opt.board,
        noise_px_stdev: Some(opt.noise_px),
        frame_ids,
        observations,
    };
    (
        ds,
        SynthTruth {
            lenses,
            rt_cam_from_rig,
            rt_rig_from_board: board_poses,
        },
    )
}
