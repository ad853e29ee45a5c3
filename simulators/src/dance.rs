//! The calibration "dance": board poses that cover every camera's image, corners included.
//!
//! Pose `k` is owned by camera `k mod N`, which cycles through anchors (its four image corners,
//! the centre, then the edge midpoints). For each pose the board is placed on the owner's line of
//! sight, at a distance that makes it span a random fraction of the field of view, tilted 5–60°
//! from that line of sight about a random in-plane axis, rolled a little, then shifted until its
//! image touches the anchor (within a margin). Among valid candidates (whole board in the owner's
//! image, printed side facing it) the one seen by the most cameras wins, so an array's poses are
//! shared and the extrinsics chain.
//!
//! Converging rigs (a dome: neighbouring optical axes meet at an angle) get what a person
//! walking the board around the dome does: each pose also has a partner, one of the owner's
//! nearest cameras in turn, and the board stands between the owner and the point where the two
//! optical axes pass closest, its normal along the pair's mean viewing direction, so both see
//! it. A candidate the partner sees beats one it does not. Parallel rigs (a planar array) keep
//! the plain placement: every camera already sees the owner's boards.

use crate::render::BoardRenderer;
use crate::SimError;
use glam::{DMat3, DQuat, DVec3};
use parallax_calib::{Lens, Target};
use parallax_core::{Rng, Rt};
use serde::{Deserialize, Serialize};

/// A camera as the dance sees it.
#[derive(Clone, Debug)]
pub struct DanceCamera<'a> {
    pub lens: &'a Lens,
    pub width: u32,
    pub height: u32,
    pub cam_from_rig: Rt,
}

/// Dance settings (angles in degrees).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DanceOptions {
    pub n_poses: usize,
    /// Range of the angle between the board normal and the owner's line of sight.
    pub tilt_deg: [f64; 2],
    /// Maximum roll about the board normal (keeps symmetric boards unambiguous).
    pub roll_deg: f64,
    /// Range of the fraction of the owner's horizontal field of view the board spans.
    pub fill: [f64; 2],
    /// Margin kept between the board's outer points and the image border, fraction of width.
    pub margin_frac: f64,
    /// Minimum corners for a camera to count as seeing a pose (FORMAT.md's 12).
    pub min_corners: usize,
    pub seed: u64,
}

impl Default for DanceOptions {
    fn default() -> Self {
        DanceOptions {
            n_poses: 40,
            tilt_deg: [5.0, 60.0],
            roll_deg: 20.0,
            fill: [0.3, 0.6],
            margin_frac: 0.015,
            min_corners: MIN_CORNERS,
            seed: 0,
        }
    }
}

/// FORMAT.md: a (camera, frame) pair with fewer visible corners is omitted.
pub const MIN_CORNERS: usize = 12;
/// Random candidates tried per pose before giving up.
const MAX_TRIES: usize = 400;
/// Valid candidates compared per pose (the most co-visible wins).
const CANDIDATES: usize = 6;
/// Shift iterations that push the board's image onto its anchor (the mapping is close to linear).
const ANCHOR_ITERATIONS: usize = 5;
/// Optical axes closer to parallel than this do not converge within a room (at 12 cm apart,
/// 10° meets at ~0.7 m behind the boards of a planar array, and its jitter is < 1°): the rig
/// is treated as parallel and boards are placed for the owner alone.
const CONVERGING_AXES_DEG: f64 = 10.0;
/// A partner whose axis is further than this from the owner's sees the board edge-on.
const MAX_PAIR_AXES_DEG: f64 = 100.0;
/// Partners cycled per owner: its nearest cameras (a dome's ring neighbours and the camera
/// above or below).
const PARTNERS: usize = 3;
/// Range of the board's distance from the owner, as a fraction of the distance along its
/// line of sight to where the pair's axes pass closest: nearer than that the board grows in
/// the owner's image but leaves the partner's field of view.
const PAIR_DIST_FRAC: [f64; 2] = [0.55, 1.0];

/// One board pose of the dance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoardPose {
    pub frame: u32,
    pub rig_from_board: Rt,
    /// The camera whose image this pose was placed in.
    pub owner: usize,
    /// Angle between board normal and the owner's line of sight to the board centre.
    pub tilt_deg: f64,
    /// Anchor in the owner's image, fractions of (width − 1, height − 1).
    pub anchor: [f64; 2],
}

/// Anchor order: corners first so 5 poses per camera already cover all four corners.
const ANCHORS: [[f64; 2]; 9] = [
    [0.0, 0.0],
    [1.0, 1.0],
    [1.0, 0.0],
    [0.0, 1.0],
    [0.5, 0.5],
    [0.5, 0.0],
    [1.0, 0.5],
    [0.5, 1.0],
    [0.0, 0.5],
];

/// True when the printed face is on the board's +z side (AprilGrid, see calib's `aprilgrid`),
/// false when on the −z side (chessboards, mrcal's convention: board frame ≈ camera frame).
pub fn printed_on_positive_z(target: &Target) -> bool {
    matches!(target, Target::Aprilgrid { .. })
}

/// Projects the board's points into a camera; `None` for a point outside the image, behind the
/// camera or on a board whose printed side faces away.
pub fn project_points(
    board: &BoardRenderer,
    cam: &DanceCamera,
    cam_from_board: &Rt,
) -> Vec<Option<[f64; 2]>> {
    let n = board.target.num_points();
    let board_from_cam = cam_from_board.inverse();
    let cam_z_in_board = board_from_cam.t[2];
    let facing = if printed_on_positive_z(&board.target) {
        cam_z_in_board > 0.0
    } else {
        cam_z_in_board < 0.0
    };
    let (w, h) = (cam.width as f64, cam.height as f64);
    (0..n)
        .map(|id| {
            if !facing {
                return None;
            }
            let p = board.point(id)?;
            let q = cam
                .lens
                .project(cam_from_board.transform(DVec3::from(p)).to_array())?;
            (q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= w - 1.0 && q[1] <= h - 1.0).then_some(q)
        })
        .collect()
}

/// Horizontal field of view (rad) of a camera, from the rays at the middle row's ends.
fn hfov_rad(cam: &DanceCamera) -> Option<f64> {
    let cy = (cam.height as f64 - 1.0) / 2.0;
    let a = DVec3::from(cam.lens.unproject([0.0, cy])?);
    let b = DVec3::from(cam.lens.unproject([cam.width as f64 - 1.0, cy])?);
    Some(a.angle_between(b))
}

/// For each camera of a converging rig, its nearest cameras (up to [`PARTNERS`]) whose optical
/// axes meet its own at [`CONVERGING_AXES_DEG`]–[`MAX_PAIR_AXES_DEG`] in front of both, each
/// with the point (owner's frame) midway between the axes where they pass closest. Empty lists
/// for a parallel rig.
fn converging_partners(cameras: &[DanceCamera]) -> Vec<Vec<(usize, DVec3)>> {
    let pose = |c: &DanceCamera| {
        let rig_from_cam = c.cam_from_rig.inverse();
        (
            rig_from_cam.transform(DVec3::ZERO),
            rig_from_cam.rotation() * DVec3::Z,
        )
    };
    let posed: Vec<(DVec3, DVec3)> = cameras.iter().map(pose).collect();
    (0..cameras.len())
        .map(|o| {
            let (co, ao) = posed[o];
            let mut near: Vec<(f64, usize, DVec3)> = (0..cameras.len())
                .filter(|&p| p != o)
                .filter_map(|p| {
                    let (cp, ap) = posed[p];
                    let angle = ao.angle_between(ap).to_degrees();
                    if !(CONVERGING_AXES_DEG..=MAX_PAIR_AXES_DEG).contains(&angle) {
                        return None;
                    }
                    // Closest approach of the lines co + s·ao and cp + t·ap.
                    let w = co - cp;
                    let (b, d, e) = (ao.dot(ap), ao.dot(w), ap.dot(w));
                    let den = 1.0 - b * b;
                    let (s, t) = ((b * e - d) / den, (e - b * d) / den);
                    if !(s > 0.0 && t > 0.0) {
                        return None;
                    }
                    let x_in_rig = 0.5 * ((co + ao * s) + (cp + ap * t));
                    let x_in_owner = cameras[o].cam_from_rig.transform(x_in_rig);
                    Some((co.distance(cp), p, x_in_owner))
                })
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            near.into_iter()
                .take(PARTNERS)
                .map(|(_, p, x)| (p, x))
                .collect()
        })
        .collect()
}

/// Generates the dance for `cameras` (rig frame = camera 0 unless the poses say otherwise).
pub fn dance(
    cameras: &[DanceCamera],
    board: &BoardRenderer,
    opts: &DanceOptions,
) -> Result<Vec<BoardPose>, SimError> {
    if cameras.is_empty() {
        return Err(SimError::invalid(
            "cameras",
            "the dance needs at least one camera",
        ));
    }
    if !(opts.tilt_deg[0] >= 0.0 && opts.tilt_deg[0] <= opts.tilt_deg[1] && opts.tilt_deg[1] < 85.0)
    {
        return Err(SimError::invalid(
            "tilt_deg",
            format!("{:?} is not 0 ≤ lo ≤ hi < 85", opts.tilt_deg),
        ));
    }
    if !(opts.fill[0] > 0.0 && opts.fill[0] <= opts.fill[1] && opts.fill[1] < 1.0) {
        return Err(SimError::invalid(
            "fill",
            format!("{:?} is not 0 < lo ≤ hi < 1", opts.fill),
        ));
    }
    let pts: Vec<DVec3> = (0..board.target.num_points())
        .filter_map(|i| board.point(i).map(DVec3::from))
        .collect();
    let centre_in_board = pts.iter().copied().sum::<DVec3>() / pts.len().max(1) as f64;
    let (lo, hi) = board.target.printed_extent();
    let board_size_m = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let face = if printed_on_positive_z(&board.target) {
        DMat3::from_rotation_x(std::f64::consts::PI)
    } else {
        DMat3::IDENTITY
    };
    let partners = converging_partners(cameras);
    let mut poses = Vec::with_capacity(opts.n_poses);
    for k in 0..opts.n_poses {
        let owner = k % cameras.len();
        let round = k / cameras.len();
        let anchor = ANCHORS[round % ANCHORS.len()];
        let cam = &cameras[owner];
        // (partner index, point where the two optical axes pass closest, in the owner's frame,
        // half the angle between the pair's viewing directions there).
        let pair = partners[owner]
            .get(round % partners[owner].len().max(1))
            .map(|&(p, x_in_owner)| {
                let p_centre = cam
                    .cam_from_rig
                    .transform(cameras[p].cam_from_rig.inverse().transform(DVec3::ZERO));
                let half = 0.5 * x_in_owner.angle_between(x_in_owner - p_centre);
                (p, x_in_owner, p_centre, half)
            });
        let hfov = hfov_rad(cam).ok_or_else(|| {
            SimError::Dance(format!(
                "camera {owner}: lens cannot unproject the image edges"
            ))
        })?;
        let mut rng = Rng::derive(opts.seed, k as u64);
        let (w, h) = (cam.width as f64, cam.height as f64);
        let margin = opts.margin_frac * w;
        let mut best: Option<((bool, usize), Rt, f64)> = None;
        let mut n_valid = 0;
        for _ in 0..MAX_TRIES {
            let fill = rng.range(opts.fill[0], opts.fill[1]);
            let mut dist_m = board_size_m / (2.0 * (0.5 * fill * hfov).tan());
            let mut tilt_hi = opts.tilt_deg[1];
            if let Some((_, x, _, half)) = pair {
                dist_m = x.length() * rng.range(PAIR_DIST_FRAC[0], PAIR_DIST_FRAC[1]);
                // Each camera of the pair already sees the board `half` off its normal.
                tilt_hi = (tilt_hi - half.to_degrees()).max(opts.tilt_deg[0]);
            }
            let tilt = rng.range(opts.tilt_deg[0], tilt_hi).to_radians();
            let axis_angle = rng.range(0.0, std::f64::consts::TAU);
            let roll = rng.range(-opts.roll_deg, opts.roll_deg).to_radians();
            let tilt_axis = DVec3::new(axis_angle.cos(), axis_angle.sin(), 0.0);
            let orient = DMat3::from_quat(DQuat::from_axis_angle(tilt_axis, tilt))
                * DMat3::from_rotation_z(roll)
                * face;
            // Aim the board centre at the anchor, then shift until its image bbox touches it.
            let mut q = [anchor[0] * (w - 1.0), anchor[1] * (h - 1.0)];
            q = [
                q[0].clamp(0.25 * w, 0.75 * w),
                q[1].clamp(0.25 * h, 0.75 * h),
            ];
            let mut pose = None;
            for _ in 0..ANCHOR_ITERATIONS {
                let Some(ray) = cam.lens.unproject(q).map(DVec3::from) else {
                    break;
                };
                let mut los = DMat3::from_quat(DQuat::from_rotation_arc(DVec3::Z, ray));
                if let Some((_, _, p_centre, _)) = pair {
                    // Face the pair: normal along the mean of the two viewing directions.
                    let at = ray * dist_m;
                    let mean_dir = (ray + (at - p_centre).normalize()).normalize();
                    los = DMat3::from_quat(DQuat::from_rotation_arc(DVec3::Z, mean_dir));
                }
                let rot = los * orient;
                let t = ray * dist_m - rot * centre_in_board;
                let cam_from_board = Rt::from_rotation_translation(rot, t);
                let proj: Vec<Option<[f64; 2]>> = pts
                    .iter()
                    .map(|p| cam.lens.project(cam_from_board.transform(*p).to_array()))
                    .collect();
                if proj.iter().any(|p| p.is_none()) {
                    break;
                }
                let us = proj.iter().flatten().map(|p| p[0]);
                let vs = proj.iter().flatten().map(|p| p[1]);
                let (u0, u1) = (
                    us.clone().fold(f64::MAX, f64::min),
                    us.fold(f64::MIN, f64::max),
                );
                let (v0, v1) = (
                    vs.clone().fold(f64::MAX, f64::min),
                    vs.fold(f64::MIN, f64::max),
                );
                let shift = |a: f64, lo: f64, hi: f64, size: f64| -> f64 {
                    if a == 0.0 {
                        margin - lo
                    } else if a == 1.0 {
                        size - 1.0 - margin - hi
                    } else {
                        0.5 * (size - 1.0) - 0.5 * (lo + hi)
                    }
                };
                let du = shift(anchor[0], u0, u1, w);
                let dv = shift(anchor[1], v0, v1, h);
                pose = Some((cam_from_board, ray, rot));
                q = [q[0] + du, q[1] + dv];
            }
            let Some((cam_from_board, ray, rot)) = pose else {
                continue;
            };
            // The final pose must hold the whole board inside the owner's image.
            let own = project_points(board, cam, &cam_from_board);
            let inside = own.iter().all(|p| {
                p.is_some_and(|q| {
                    q[0] >= 0.5 * margin
                        && q[1] >= 0.5 * margin
                        && q[0] <= w - 1.0 - 0.5 * margin
                        && q[1] <= h - 1.0 - 0.5 * margin
                })
            });
            if !inside {
                continue;
            }
            let normal = rot * DVec3::Z;
            let tilt_deg = normal.dot(ray).abs().clamp(0.0, 1.0).acos().to_degrees();
            let rig_from_board = cam.cam_from_rig.inverse().compose(&cam_from_board);
            let sees = |c: &DanceCamera| {
                let cfb = c.cam_from_rig.compose(&rig_from_board);
                project_points(board, c, &cfb).iter().flatten().count() >= opts.min_corners
            };
            let seen_by = cameras.iter().filter(|c| sees(c)).count();
            let partner_sees = pair.is_none_or(|(p, ..)| sees(&cameras[p]));
            let score = (partner_sees, seen_by);
            if best.as_ref().is_none_or(|b| score > b.0) {
                best = Some((score, rig_from_board, tilt_deg));
            }
            n_valid += 1;
            if n_valid >= CANDIDATES {
                break;
            }
        }
        let (_, rig_from_board, tilt_deg) = best.ok_or_else(|| {
            SimError::Dance(format!(
                "pose {k}: no board placement fits camera {owner}'s image at anchor {anchor:?} \
                 in {MAX_TRIES} tries (board too large for the field of view?)"
            ))
        })?;
        poses.push(BoardPose {
            frame: k as u32,
            rig_from_board,
            owner,
            tilt_deg,
            anchor,
        });
    }
    Ok(poses)
}
