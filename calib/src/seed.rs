//! Initial values for the solver from a focal-length guess.
//!
//! Per view: unproject the corners through a *seed lens* (pinhole for narrow lenses,
//! stereographic for wide ones, focal = the datasheet guess, centre = image centre), fit a
//! board→image-plane homography, decompose it into a pose and refine that pose through the
//! seed lens. Cameras are then chained to camera 0 through co-observed frames (median-like
//! consensus over the shared frames), and each frame's board pose is taken from the camera
//! that saw it best.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use glam::{DMat3, DVec3};
use parallax_core::Rt;

use crate::dataset::{Board, Dataset};
use crate::lens::{Lens, LensModelKind, ValidMemo};
use crate::problem::geometry::{rot, RotJac};
use crate::problem::State;
use crate::solve::dense;

/// Above this pinhole half-diagonal field of view (deg) a pinhole seed distorts the corner
/// geometry too much (a 35 % barrel lens at 45°): seed through a stereographic model instead,
/// whose radius 2f·tan(θ/2) grows slower, as mrcal's `seed_stereographic` does for all lenses.
pub const WIDE_SEED_HALF_FOV_DEG: f64 = 35.0;

/// Rays further than this from the optical axis (z component of the unit ray) are left out of
/// the homography: the plane projection x/z blows up near 90°.
const HOMOGRAPHY_MIN_RAY_Z: f64 = 0.2;

/// Single-pose refinement iterations (6 unknowns, converges in a handful from a homography).
const POSE_REFINE_ITERATIONS: usize = 30;

/// Single-pose refinement stops once an accepted step lowers the cost by less than this
/// fraction: the pose is then within ~1e-5 σ of its optimum, far below what a seed, a
/// re-seed or a held-out view's error can notice.
const POSE_REFINE_COST_RTOL: f64 = 1e-10;

/// A *seed* pose stops at this relative cost change instead: the pre-solve re-optimises every
/// pose (with the other views) and stops itself at a 1 % cost change, so a seed's cost
/// within 1e-6 of its basin's minimum (the pose within ~1e-3 σ) is as good as one at 1e-10;
/// the planar-ambiguity race and the re-seed checks compare costs that differ by far more.
const SEED_REFINE_COST_RTOL: f64 = 1e-6;

/// Iterations each planar-ambiguity candidate gets before the better one is refined on: from
/// a homography LM lands within a few percent of its basin's cost in 2–3 steps, while the two
/// basins differ by far more whenever the ambiguity matters.
const SEED_RACE_ITERATIONS: usize = 4;

/// The seed lens for a camera.
pub fn seed_lens(width: u32, height: u32, focal_px: f64) -> Lens {
    let half_diag = 0.5 * ((width as f64).powi(2) + (height as f64).powi(2)).sqrt();
    let wide = (half_diag / focal_px).atan().to_degrees() > WIDE_SEED_HALF_FOV_DEG;
    let kind = if wide {
        LensModelKind::Stereographic
    } else {
        LensModelKind::Pinhole
    };
    Lens {
        kind,
        params: vec![
            focal_px,
            focal_px,
            (width as f64 - 1.0) / 2.0,
            (height as f64 - 1.0) / 2.0,
        ],
    }
}

/// Unprojection used for seeding. The seed lenses have closed forms; any other lens goes
/// through [`Lens::unproject`].
pub fn unproject_for_seed(lens: &Lens, q: [f64; 2]) -> Option<DVec3> {
    let (fx, fy, cx, cy) = (
        lens.params[0],
        lens.params[1],
        lens.params[2],
        lens.params[3],
    );
    let (a, b) = ((q[0] - cx) / fx, (q[1] - cy) / fy);
    match lens.kind {
        LensModelKind::Pinhole => Some(DVec3::new(a, b, 1.0).normalize()),
        LensModelKind::Stereographic => {
            // u = 2x/(|p|+z): with (a, b) = 2 tan(θ/2)·(dir), θ = 2 atan(|ab|/2).
            let m = (a * a + b * b).sqrt();
            if m < 1e-15 {
                return Some(DVec3::Z);
            }
            let th = 2.0 * (m / 2.0).atan();
            Some(DVec3::new(a / m * th.sin(), b / m * th.sin(), th.cos()))
        }
        _ => lens.unproject(q).map(DVec3::from),
    }
}

/// Board (x, y) → normalized image plane (a, b) homography by normalized DLT, h33 = 1.
fn homography(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<DMat3> {
    if src.len() < 4 {
        return None;
    }
    let norm = |pts: &[[f64; 2]]| {
        let n = pts.len() as f64;
        let (mx, my) = pts
            .iter()
            .fold((0.0, 0.0), |a, p| (a.0 + p[0] / n, a.1 + p[1] / n));
        let d = pts
            .iter()
            .map(|p| ((p[0] - mx).powi(2) + (p[1] - my).powi(2)).sqrt())
            .sum::<f64>()
            / n;
        let s = if d > 0.0 {
            std::f64::consts::SQRT_2 / d
        } else {
            1.0
        };
        // T maps p → s(p − m)
        DMat3::from_cols(
            DVec3::new(s, 0.0, 0.0),
            DVec3::new(0.0, s, 0.0),
            DVec3::new(-s * mx, -s * my, 1.0),
        )
    };
    let ts = norm(src);
    let td = norm(dst);
    // Normal equations of the 8-unknown linear system.
    let mut ata = [0.0; 64];
    let mut atb = [0.0; 8];
    for (p, q) in src.iter().zip(dst) {
        let ps = ts * DVec3::new(p[0], p[1], 1.0);
        let qd = td * DVec3::new(q[0], q[1], 1.0);
        let (x, y, u, v) = (ps.x, ps.y, qd.x, qd.y);
        let rows = [
            ([x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y], u),
            ([0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y], v),
        ];
        for (r, b) in rows {
            for i in 0..8 {
                atb[i] += r[i] * b;
                for j in 0..8 {
                    ata[i * 8 + j] += r[i] * r[j];
                }
            }
        }
    }
    dense::cholesky_in_place(&mut ata, 8).ok()?;
    dense::cholesky_solve(&ata, 8, &mut atb);
    let h = DMat3::from_cols(
        DVec3::new(atb[0], atb[3], atb[6]),
        DVec3::new(atb[1], atb[4], atb[7]),
        DVec3::new(atb[2], atb[5], 1.0),
    );
    Some(td.inverse() * h * ts)
}

/// Nearest rotation to `m` (Newton iteration of the polar decomposition).
fn orthonormalize(m: DMat3) -> DMat3 {
    let mut r = m;
    for _ in 0..20 {
        let inv_t = r.inverse().transpose();
        if !inv_t.is_finite() {
            break;
        }
        r = (r + inv_t) * 0.5;
    }
    r
}

/// Pose `cam_from_board` from a board→normalized-plane homography.
fn pose_from_homography(h: DMat3) -> Option<Rt> {
    let (h1, h2, h3) = (h.col(0), h.col(1), h.col(2));
    let mut lam = 2.0 / (h1.length() + h2.length());
    if !lam.is_finite() {
        return None;
    }
    if h3.z * lam < 0.0 {
        lam = -lam;
    }
    let r1 = h1 * lam;
    let r2 = h2 * lam;
    let r3 = r1.cross(r2);
    let rmat = orthonormalize(DMat3::from_cols(r1, r2, r3));
    if rmat.determinant() < 0.5 {
        return None;
    }
    Some(Rt::from_rotation_translation(rmat, h3 * lam))
}

/// One camera's view to refine a board pose against.
pub struct PoseView<'a> {
    pub lens: &'a Lens,
    pub cam_from_rig: Rt,
    /// `(board point index, observed pixel)`.
    pub points: Vec<(usize, [f64; 2])>,
}

/// Refines `rig_from_board` against one or more views (cameras fixed) by LM; returns the
/// pose and the RMS residual per coordinate (px). Points that fail to project count as
/// large residuals.
pub fn refine_board_pose(board: &Board, warp: [f64; 2], views: &[PoseView], init: Rt) -> (Rt, f64) {
    refine_board_pose_iters(
        board,
        warp,
        views,
        init,
        POSE_REFINE_ITERATIONS,
        POSE_REFINE_COST_RTOL,
    )
}

/// [`refine_board_pose`] with at most `max_iterations` LM iterations.
fn refine_board_pose_iters(
    board: &Board,
    warp: [f64; 2],
    views: &[PoseView],
    init: Rt,
    max_iterations: usize,
    cost_rtol: f64,
) -> (Rt, f64) {
    let eval = |pose: &Rt, with_jac: bool| {
        let rj = RotJac::new(pose.r);
        let rf = rj.r;
        let mut cost = 0.0;
        let mut n = 0usize;
        let mut h = [0.0; 36];
        let mut g = [0.0; 6];
        for v in views {
            let rc = rot(v.cam_from_rig.r);
            let rct = rc.transpose();
            let mut memo = ValidMemo::default();
            for &(j, q) in &v.points {
                n += 1;
                let p_b = DVec3::from(board.point(j, warp));
                let p_rig = rf * p_b + DVec3::from(pose.t);
                let p_cam = rc * p_rig + DVec3::from(v.cam_from_rig.t);
                if !with_jac {
                    match v.lens.project_memo(p_cam.to_array(), &mut memo) {
                        Some(p) => {
                            cost += (p[0] - q[0]) * (p[0] - q[0]);
                            cost += (p[1] - q[1]) * (p[1] - q[1]);
                        }
                        None => cost += 1e8,
                    }
                    continue;
                }
                let Some(pr) = v.lens.project_jac_memo(p_cam.to_array(), &mut memo) else {
                    cost += 1e8;
                    continue;
                };
                let (_, drdr) = rj.apply(p_b);
                let drdrt = drdr.transpose();
                for row in 0..2 {
                    let r = pr.q[row] - q[row];
                    cost += r * r;
                    let dq_drig = rct * DVec3::from(pr.dq_dp[row]);
                    let dr = drdrt * dq_drig;
                    let jrow = [dr.x, dr.y, dr.z, dq_drig.x, dq_drig.y, dq_drig.z];
                    for a in 0..6 {
                        g[a] += jrow[a] * r;
                        for b in a..6 {
                            h[a * 6 + b] += jrow[a] * jrow[b];
                        }
                    }
                }
            }
        }
        for a in 0..6 {
            for b in 0..a {
                h[a * 6 + b] = h[b * 6 + a];
            }
        }
        (cost, n, h, g)
    };
    let mut pose = init;
    let (mut cost, n, mut h, mut g) = eval(&pose, true);
    let mut lambda = 1e-3;
    for _ in 0..max_iterations {
        let mut improved = false;
        for attempt in 0..12 {
            let mut a = h;
            for k in 0..6 {
                a[k * 6 + k] += lambda * h[k * 6 + k].max(1e-9);
            }
            let mut d = [-g[0], -g[1], -g[2], -g[3], -g[4], -g[5]];
            if dense::cholesky_in_place(&mut a, 6).is_err() {
                lambda *= 10.0;
                continue;
            }
            dense::cholesky_solve(&a, 6, &mut d);
            let cand = Rt {
                r: [pose.r[0] + d[0], pose.r[1] + d[1], pose.r[2] + d[2]],
                t: [pose.t[0] + d[3], pose.t[1] + d[4], pose.t[2] + d[5]],
            };
            // The first try is usually accepted: evaluate it with the Jacobian the next
            // iteration needs; retries after a rejection only need the cost.
            let e = eval(&cand, attempt == 0);
            if e.0 < cost {
                let rel = (cost - e.0) / cost.max(f64::MIN_POSITIVE);
                pose = cand;
                lambda = (lambda * 0.3).max(1e-12);
                improved = rel > cost_rtol;
                if attempt == 0 {
                    (cost, h, g) = (e.0, e.2, e.3);
                } else if improved {
                    let e = eval(&pose, true);
                    (cost, h, g) = (e.0, e.2, e.3);
                } else {
                    cost = e.0;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let rms = (cost / (2 * n.max(1)) as f64).sqrt();
    (pose, rms)
}

/// Seeds `cam_from_board` for one observation through `lens`. Tries the homography pose and
/// its planar-ambiguity mirror, returning the better refined one and its RMS (px).
pub fn seed_view_pose(
    lens: &Lens,
    board: &Board,
    points: &[(usize, [f64; 2])],
) -> Option<(Rt, f64)> {
    let mut src = Vec::new();
    let mut dst = Vec::new();
    for &(j, q) in points {
        let Some(v) = unproject_for_seed(lens, q) else {
            continue;
        };
        if v.z < HOMOGRAPHY_MIN_RAY_Z {
            continue;
        }
        let p = board.point_flat(j);
        src.push([p[0], p[1]]);
        dst.push([v.x / v.z, v.y / v.z]);
    }
    let h = homography(&src, &dst)?;
    let pose = pose_from_homography(h)?;
    let views = [PoseView {
        lens,
        cam_from_rig: Rt::IDENTITY,
        points: points.to_vec(),
    }];
    let view = |p: Rt, iters: usize| {
        refine_board_pose_iters(board, [0.0, 0.0], &views, p, iters, SEED_REFINE_COST_RTOL)
    };
    // Both solutions of the planar ambiguity race for a few iterations; only the winner is
    // refined to convergence (the loser sits in another basin, far above it).
    let best = view(pose, SEED_RACE_ITERATIONS);
    let alt = view(mirror_pose(&pose, board), SEED_RACE_ITERATIONS);
    let winner = if alt.1 < best.1 { alt } else { best };
    Some(view(winner.0, POSE_REFINE_ITERATIONS))
}

/// The other solution of the planar pose ambiguity: the board normal reflected about the
/// line of sight to the board centre, the centre kept in place.
pub fn mirror_pose(cam_from_board: &Rt, board: &Board) -> Rt {
    let r = cam_from_board.rotation();
    let centre_b = DVec3::new(
        (board.cols - 1) as f64 * board.spacing_m / 2.0,
        (board.rows - 1) as f64 * board.spacing_m / 2.0,
        0.0,
    );
    let centre_c = r * centre_b + cam_from_board.translation();
    let d = centre_c.normalize();
    let n = r.col(2);
    let n2 = 2.0 * n.dot(d) * d - n;
    let axis = n.cross(n2);
    let s = axis.length();
    let c = n.dot(n2);
    let delta = if s < 1e-12 {
        DMat3::IDENTITY
    } else {
        DMat3::from_axis_angle(axis / s, s.atan2(c))
    };
    let r2 = delta * r;
    let t2 = centre_c - r2 * centre_b;
    Rt::from_rotation_translation(r2, t2)
}

/// Per observation seed `cam_from_board` and its RMS, or `None` if no pose was found.
pub fn seed_all_views(ds: &Dataset, lenses: &[Lens]) -> Vec<Option<(Rt, f64)>> {
    ds.observations
        .iter()
        .map(|o| {
            let pts: Vec<(usize, [f64; 2])> = o
                .corners
                .iter()
                .enumerate()
                .filter_map(|(j, c)| c.map(|q| (j, q)))
                .collect();
            seed_view_pose(&lenses[o.camera], &ds.board, &pts)
        })
        .collect()
}

/// Distance between two poses for consensus: rotation angle (rad) + translation (scaled by
/// the board size so a 1 % translation disagreement weighs like 0.01 rad).
fn pose_distance(a: &Rt, b: &Rt, scale_m: f64) -> f64 {
    let d = a.compose(&b.inverse());
    d.angle_rad() + (DVec3::from(a.t) - DVec3::from(b.t)).length() / scale_m
}

/// The candidate with the smallest summed distance to the others (a robust "median").
fn medoid(cands: &[Rt], scale_m: f64) -> Option<Rt> {
    cands
        .iter()
        .map(|c| {
            (
                cands
                    .iter()
                    .map(|o| pose_distance(c, o, scale_m))
                    .sum::<f64>(),
                *c,
            )
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|x| x.1)
}

/// Builds the initial [`State`]: per-camera lenses as given, extrinsics chained through
/// co-observed frames, board poses from the best-seen camera. Views without a seed are
/// covered by another camera of their frame or, failing that, by the neighbouring frame.
pub fn seed_state(ds: &Dataset, lenses: &[Lens], views: &[Option<(Rt, f64)>]) -> State {
    let ncam = ds.cameras.len();
    let nf = ds.frame_ids.len();
    let scale = ds.board.spacing_m * (ds.board.rows.max(ds.board.cols) as f64);
    let by_frame = ds.observations_by_frame();
    // (camera, frame) -> observation index
    let mut obs_of = vec![vec![None; nf]; ncam];
    for (k, o) in ds.observations.iter().enumerate() {
        obs_of[o.camera][o.frame] = Some(k);
    }
    let mut cam_from_rig = vec![Rt::IDENTITY; ncam];
    for (c, parent) in ds.camera_order() {
        let Some(p) = parent else { continue };
        let mut cands = Vec::new();
        for f in 0..nf {
            if let (Some(kc), Some(kp)) = (obs_of[c][f], obs_of[p][f]) {
                if let (Some((c_b, _)), Some((p_b, _))) = (views[kc], views[kp]) {
                    // c_from_rig = c_from_board · board_from_p · p_from_rig
                    cands.push(c_b.compose(&p_b.inverse()).compose(&cam_from_rig[p]));
                }
            }
        }
        if let Some(m) = medoid(&cands, scale) {
            cam_from_rig[c] = m;
        } else if let Some(n) = ds.cameras[c].nominal_rt_cam_from_rig {
            cam_from_rig[c] = n;
        }
    }
    let mut rig_from_board = vec![None; nf];
    for f in 0..nf {
        let best = by_frame[f]
            .iter()
            .filter_map(|&k| views[k].map(|(pose, rms)| (k, pose, rms)))
            .max_by(|a, b| {
                let na = ds.observations[a.0].num_visible() as f64 / (1.0 + a.2);
                let nb = ds.observations[b.0].num_visible() as f64 / (1.0 + b.2);
                na.total_cmp(&nb)
            });
        if let Some((k, pose, _)) = best {
            let c = ds.observations[k].camera;
            rig_from_board[f] = Some(cam_from_rig[c].inverse().compose(&pose));
        }
    }
    // Frames with no seeded view borrow the nearest seeded frame's pose.
    let fallback: Vec<Rt> = (0..nf)
        .map(|f| {
            rig_from_board[f].unwrap_or_else(|| {
                (1..nf)
                    .flat_map(|d| [f.checked_sub(d), Some(f + d)])
                    .flatten()
                    .find_map(|g| rig_from_board.get(g).copied().flatten())
                    .unwrap_or(Rt {
                        r: [0.0; 3],
                        t: [0.0, 0.0, 1.0],
                    })
            })
        })
        .collect();
    State {
        lenses: lenses.to_vec(),
        rt_cam_from_rig: cam_from_rig,
        rt_rig_from_board: fallback,
        warp: [0.0, 0.0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Noise-free pinhole view: the seed must land on the truth to numerical precision of
    /// the refinement (1e-9 m / rad after a converged 6-DOF LM).
    const POSE_TOL: f64 = 1e-7;

    #[test]
    fn seeds_a_pinhole_view_exactly() {
        let board = Board {
            rows: 6,
            cols: 8,
            spacing_m: 0.03,
        };
        let lens = Lens::new(LensModelKind::Pinhole, vec![900.0, 900.0, 640.0, 480.0]).unwrap();
        let truth = Rt {
            r: [0.4, -0.3, 0.2],
            t: [-0.1, -0.05, 0.7],
        };
        let pts: Vec<(usize, [f64; 2])> = (0..board.num_points())
            .filter_map(|j| {
                lens.project(truth.transform(DVec3::from(board.point_flat(j))).to_array())
                    .map(|q| (j, q))
            })
            .collect();
        // Seed through a lens 8 % off, then refine through the right one.
        let guess = Lens::new(LensModelKind::Pinhole, vec![830.0, 830.0, 639.5, 479.5]).unwrap();
        let (p0, _) = seed_view_pose(&guess, &board, &pts).unwrap();
        let (pose, rms) = refine_board_pose(
            &board,
            [0.0; 2],
            &[PoseView {
                lens: &lens,
                cam_from_rig: Rt::IDENTITY,
                points: pts.clone(),
            }],
            p0,
        );
        assert!(rms < 1e-6, "rms={rms}");
        for k in 0..3 {
            assert!(
                (pose.r[k] - truth.r[k]).abs() < POSE_TOL,
                "{pose:?} vs {truth:?}"
            );
            assert!(
                (pose.t[k] - truth.t[k]).abs() < POSE_TOL,
                "{pose:?} vs {truth:?}"
            );
        }
        // The mirror of the mirror is the pose itself.
        let back = mirror_pose(&mirror_pose(&truth, &board), &board);
        for k in 0..3 {
            assert!((back.r[k] - truth.r[k]).abs() < POSE_TOL, "{back:?}");
        }
    }
}
