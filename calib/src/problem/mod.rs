//! The calibration least-squares problem: parameters, residuals, analytic Jacobians and the
//! normal equations in the block form the solver's Schur complement needs.
//!
//! Unknowns: per intrinsics group the lens parameters; per camera `c ≥ 1` its
//! `rt_cam_from_rig` (camera 0 *is* the rig frame); per frame the board pose
//! `rt_rig_from_board`; optionally the 2-parameter board warp. The *camera block* holds
//! everything but the board poses. A corner residual is `project(lens, cam_from_rig ·
//! rig_from_board · P_board) − q_observed` (px). Priors (rig design poses, distortion
//! regularisation) are extra residuals on the camera block, in units of the pixel noise.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

pub mod geometry;
mod reduced;

use glam::{DMat3, DVec3};
use parallax_core::Rt;

use crate::dataset::{Board, Dataset};
use crate::lens::{Lens, SplinedConfig, ValidMemo, MAX_PARAMS};
use geometry::{rot, rotate_jac, RotJac};

/// Largest local camera block of one observation: intrinsics + extrinsics + warp.
pub const MAX_LOCAL: usize = MAX_PARAMS + 6 + 2;

/// A corner whose projection fails (behind the camera, outside the model's domain) costs
/// as much as a residual of this many pixels, so steps that push points there are rejected.
const INVALID_PROJECTION_PX: f64 = 1e4;

/// The values being estimated.
#[derive(Clone, Debug)]
pub struct State {
    /// One lens per intrinsics group.
    pub lenses: Vec<Lens>,
    /// Per camera; `[0]` is the identity (the rig frame is camera 0).
    pub rt_cam_from_rig: Vec<Rt>,
    /// Per frame index.
    pub rt_rig_from_board: Vec<Rt>,
    /// Board warp `[kx, ky]`, metres.
    pub warp: [f64; 2],
}

/// A Gaussian prior on a camera's pose: rotation (Rodrigues vector of `R · R_nomᵀ`, which is
/// `r` itself when `R_nom = I`) and camera centre, per axis.
#[derive(Clone, Copy, Debug)]
pub struct ExtrinsicPrior {
    pub nominal: Rt,
    /// Per-component σ of the rotation error, rad.
    pub sigma_rot_rad: f64,
    /// Per-axis σ of the camera-centre displacement, metres.
    pub sigma_centre_m: f64,
}

/// A Gaussian prior pulling one intrinsic parameter toward a value.
#[derive(Clone, Copy, Debug)]
pub struct IntrinsicPrior {
    pub group: usize,
    pub param: usize,
    pub value: f64,
    pub sigma: f64,
}

/// What is optimised and how residuals are weighted.
#[derive(Clone, Debug)]
pub struct Config {
    /// Camera index → intrinsics group (cameras sharing a lens share a group).
    pub intrinsics_group: Vec<usize>,
    /// Per group, per parameter: free (true) or locked.
    pub free_intrinsics: Vec<Vec<bool>>,
    pub optimize_extrinsics: bool,
    pub optimize_frames: bool,
    pub optimize_warp: bool,
    /// Per camera (index 0 ignored).
    pub extrinsic_priors: Vec<Option<ExtrinsicPrior>>,
    pub intrinsic_priors: Vec<IntrinsicPrior>,
    /// Huber threshold on the 2-D residual norm (px), `None` = plain least squares.
    pub huber_px: Option<f64>,
    /// The pixel noise σ priors are expressed against (px).
    pub prior_pixel_sigma: f64,
}

impl Config {
    /// Everything free, one intrinsics group per camera, no priors.
    pub fn all_free(state: &State) -> Config {
        let ncam = state.rt_cam_from_rig.len();
        Config {
            intrinsics_group: (0..ncam).collect(),
            free_intrinsics: state
                .lenses
                .iter()
                .map(|l| vec![true; l.params.len()])
                .collect(),
            optimize_extrinsics: true,
            optimize_frames: true,
            optimize_warp: false,
            extrinsic_priors: vec![None; ncam],
            intrinsic_priors: Vec::new(),
            huber_px: None,
            prior_pixel_sigma: 1.0,
        }
    }
}

/// Where each camera-block parameter lives in the dense camera vector.
#[derive(Clone, Debug)]
pub struct Layout {
    pub group_offset: Vec<usize>,
    pub group_len: Vec<usize>,
    /// Per group: which of its parameters (indices within the group) sit in an
    /// observation's fixed local block ([`Layout::local_indices`]), in order: the *free*
    /// ones among all of them for the dense models, among the core four for the splined
    /// model (its control values join per observation, see [`linearize`]). A locked
    /// parameter's step is zero, so its Jacobian column would only be formed and then
    /// discarded: leaving it out changes nothing but the work (the pre-solve's geometry
    /// stages lock every intrinsic, so their local block is the 6 extrinsics, not 10+).
    pub group_local: Vec<Vec<usize>>,
    /// Per camera: offset of its 6 extrinsic parameters, `None` for camera 0 / when locked.
    pub ext_offset: Vec<Option<usize>>,
    pub warp_offset: Option<usize>,
    /// Camera-block size.
    pub n: usize,
    /// Per camera-block parameter: free.
    pub free: Vec<bool>,
}

impl Layout {
    pub fn new(state: &State, cfg: &Config) -> Layout {
        let mut n = 0;
        let mut group_offset = Vec::new();
        let mut group_len = Vec::new();
        let mut group_local = Vec::new();
        let mut free = Vec::new();
        for (g, lens) in state.lenses.iter().enumerate() {
            group_offset.push(n);
            group_len.push(lens.params.len());
            let first = free.len();
            free.extend(
                (0..lens.params.len())
                    .map(|k| cfg.free_intrinsics.get(g).and_then(|f| f.get(k)) == Some(&true)),
            );
            let local_len = if lens.kind.splined().is_some() {
                4
            } else {
                lens.params.len()
            };
            group_local.push((0..local_len).filter(|&i| free[first + i]).collect());
            n += lens.params.len();
        }
        let mut ext_offset = Vec::new();
        for c in 0..state.rt_cam_from_rig.len() {
            if c > 0 && cfg.optimize_extrinsics {
                ext_offset.push(Some(n));
                n += 6;
                free.extend([true; 6]);
            } else {
                ext_offset.push(None);
            }
        }
        let warp_offset = if cfg.optimize_warp {
            let o = n;
            n += 2;
            free.extend([true; 2]);
            Some(o)
        } else {
            None
        };
        Layout {
            group_offset,
            group_len,
            group_local,
            ext_offset,
            warp_offset,
            n,
            free,
        }
    }

    /// Global camera-block indices of an observation's local parameters
    /// `[free intrinsics of its group, its extrinsics, warp]` (for the splined model only
    /// its free core: see [`Layout::group_local`]).
    pub fn local_indices(&self, cfg: &Config, camera: usize) -> ([usize; MAX_LOCAL], usize) {
        let mut idx = [0usize; MAX_LOCAL];
        let g = cfg.intrinsics_group[camera];
        let mut k = 0;
        for &i in &self.group_local[g] {
            idx[k] = self.group_offset[g] + i;
            k += 1;
        }
        if let Some(o) = self.ext_offset[camera] {
            for i in 0..6 {
                idx[k] = o + i;
                k += 1;
            }
        }
        if let Some(o) = self.warp_offset {
            idx[k] = o;
            idx[k + 1] = o + 1;
            k += 2;
        }
        (idx, k)
    }
}

/// The observations in solver form, with per-corner inlier flags.
#[derive(Clone, Debug)]
pub struct Measurements {
    pub board: Board,
    /// Per observation: camera, frame, visible `(point index, q)`.
    pub obs: Vec<ObsData>,
}

#[derive(Clone, Debug)]
pub struct ObsData {
    pub camera: usize,
    pub frame: usize,
    pub points: Vec<(usize, [f64; 2])>,
    /// Parallel to `points`: used in the fit.
    pub inlier: Vec<bool>,
    /// The whole view is left out (its corner ids contradict the other cameras' views of the
    /// same frame); outlier passes never bring it back.
    pub excluded: bool,
}

impl Measurements {
    pub fn from_dataset(ds: &Dataset) -> Measurements {
        let obs = ds
            .observations
            .iter()
            .map(|o| {
                let points: Vec<(usize, [f64; 2])> = o
                    .corners
                    .iter()
                    .enumerate()
                    .filter_map(|(j, c)| c.map(|q| (j, q)))
                    .collect();
                ObsData {
                    camera: o.camera,
                    frame: o.frame,
                    inlier: vec![true; points.len()],
                    excluded: false,
                    points,
                }
            })
            .collect();
        Measurements {
            board: ds.board,
            obs,
        }
    }

    pub fn num_inliers(&self) -> usize {
        self.obs
            .iter()
            .map(|o| o.inlier.iter().filter(|&&b| b).count())
            .sum()
    }
}

/// Precomputed rotation matrices of a state.
struct Rots {
    cam: Vec<RotJac>,
    frame: Vec<RotJac>,
}

impl Rots {
    fn new(s: &State) -> Rots {
        Rots {
            cam: s
                .rt_cam_from_rig
                .iter()
                .map(|rt| RotJac::new(rt.r))
                .collect(),
            frame: s
                .rt_rig_from_board
                .iter()
                .map(|rt| RotJac::new(rt.r))
                .collect(),
        }
    }
}

/// Residual of one corner (px), or `None` when the projection fails.
pub fn corner_residual(
    state: &State,
    cfg: &Config,
    board: &Board,
    o: &ObsData,
    k: usize,
) -> Option<[f64; 2]> {
    let (j, q) = o.points[k];
    let p_b = DVec3::from(board.point(j, state.warp));
    let p_rig = state.rt_rig_from_board[o.frame].transform(p_b);
    let p_cam = state.rt_cam_from_rig[o.camera].transform(p_rig);
    let lens = &state.lenses[cfg.intrinsics_group[o.camera]];
    lens.project(p_cam.to_array())
        .map(|p| [p[0] - q[0], p[1] - q[1]])
}

/// Every corner's residual (px) in observation order, inliers or not; `None` where the
/// projection fails. The same values as [`corner_residual`], with each rotation built once.
pub fn residuals(state: &State, cfg: &Config, meas: &Measurements) -> Vec<Vec<Option<[f64; 2]>>> {
    let rots_cam: Vec<DMat3> = state.rt_cam_from_rig.iter().map(|rt| rot(rt.r)).collect();
    let rots_frame: Vec<DMat3> = state.rt_rig_from_board.iter().map(|rt| rot(rt.r)).collect();
    let mut memos = vec![ValidMemo::default(); state.lenses.len()];
    meas.obs
        .iter()
        .map(|o| {
            let (rf, rc) = (&rots_frame[o.frame], &rots_cam[o.camera]);
            let tf = DVec3::from(state.rt_rig_from_board[o.frame].t);
            let tc = DVec3::from(state.rt_cam_from_rig[o.camera].t);
            let g = cfg.intrinsics_group[o.camera];
            let (lens, memo) = (&state.lenses[g], &mut memos[g]);
            o.points
                .iter()
                .map(|&(j, q)| {
                    let p_b = DVec3::from(meas.board.point(j, state.warp));
                    let p_cam = *rc * (*rf * p_b + tf) + tc;
                    lens.project_memo(p_cam.to_array(), memo)
                        .map(|p| [p[0] - q[0], p[1] - q[1]])
                })
                .collect()
        })
        .collect()
}

/// One corner's residual and Jacobian blocks.
pub struct CornerJac {
    pub r: [f64; 2],
    /// The corner in the camera frame (the splined model's control-value columns are
    /// evaluated there).
    pub p_cam: [f64; 3],
    /// Columns: the observation's local camera parameters (see [`Layout::local_indices`]).
    pub jc: [[f64; MAX_LOCAL]; 2],
    /// Columns: the frame pose `[r, t]`.
    pub jf: [[f64; 6]; 2],
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn corner_jac(
    state: &State,
    rots: &Rots,
    cfg: &Config,
    layout: &Layout,
    board: &Board,
    o: &ObsData,
    k: usize,
    memo: &mut ValidMemo,
) -> Option<CornerJac> {
    let (j, q) = o.points[k];
    let rjf = &rots.frame[o.frame];
    let rjc = &rots.cam[o.camera];
    let (rf, rc) = (&rjf.r, &rjc.r);
    let frame = &state.rt_rig_from_board[o.frame];
    let cam = &state.rt_cam_from_rig[o.camera];
    let p_b = DVec3::from(board.point(j, state.warp));
    let (rp_b, d_rig_drf) = rjf.apply(p_b);
    let p_rig = rp_b + DVec3::from(frame.t);
    let (rp_rig, d_cam_drc) = if layout.ext_offset[o.camera].is_some() {
        rjc.apply(p_rig)
    } else {
        (*rc * p_rig, DMat3::ZERO)
    };
    let p_cam = rp_rig + DVec3::from(cam.t);
    let g = cfg.intrinsics_group[o.camera];
    let pr = state.lenses[g].project_jac_memo(p_cam.to_array(), memo)?;
    let mut out = CornerJac {
        r: [pr.q[0] - q[0], pr.q[1] - q[1]],
        p_cam: p_cam.to_array(),
        jc: [[0.0; MAX_LOCAL]; 2],
        jf: [[0.0; 6]; 2],
    };
    let cols = &layout.group_local[g];
    for row in 0..2 {
        let dq_dp = DVec3::from(pr.dq_dp[row]);
        for (a, &i) in cols.iter().enumerate() {
            out.jc[row][a] = pr.dq_dparams[row][i];
        }
        let mut k2 = cols.len();
        if layout.ext_offset[o.camera].is_some() {
            let dr = d_cam_drc.transpose() * dq_dp;
            out.jc[row][k2..k2 + 3].copy_from_slice(&dr.to_array());
            out.jc[row][k2 + 3..k2 + 6].copy_from_slice(&dq_dp.to_array());
            k2 += 6;
        }
        // dq/dp_rig = dq/dp_cam · R_c
        let dq_drig = rc.transpose() * dq_dp;
        if layout.warp_offset.is_some() {
            let basis = board.warp_basis(j);
            let dz = dq_drig.dot(rf.col(2));
            out.jc[row][k2] = dz * basis[0];
            out.jc[row][k2 + 1] = dz * basis[1];
        }
        let dfr = d_rig_drf.transpose() * dq_drig;
        out.jf[row][..3].copy_from_slice(&dfr.to_array());
        out.jf[row][3..].copy_from_slice(&dq_drig.to_array());
    }
    Some(out)
}

/// Public access to one corner's Jacobian (tests, uncertainty).
pub fn corner_jacobian(
    state: &State,
    cfg: &Config,
    layout: &Layout,
    board: &Board,
    o: &ObsData,
    k: usize,
) -> Option<CornerJac> {
    corner_jac(
        state,
        &Rots::new(state),
        cfg,
        layout,
        board,
        o,
        k,
        &mut ValidMemo::default(),
    )
}

/// Huber weight and cost for a squared residual norm `s`.
fn robust(s: f64, huber: Option<f64>) -> (f64, f64) {
    match huber {
        Some(d) if s > d * d => {
            let n = s.sqrt();
            (2.0 * d * n - d * d, d / n)
        }
        _ => (s, 1.0),
    }
}

/// A prior residual row: value and its sparse camera-block Jacobian.
struct PriorRow {
    r: f64,
    j: Vec<(usize, f64)>,
}

/// mrcal's share of the total cost that regularisation is sized to take, split evenly
/// between its regularisation types (distortion, centre pixel): 0.5 % / 2 (mrcal 2.2's
/// `optimizer_callback`; checked against `mrcal.optimizer_callback` on this machine).
const SPLINE_REG_COST_SHARE: f64 = 0.005 / 2.0;

/// The control value mrcal treats as "normal" for a splined model when sizing its
/// regularisation (`u` units): 0.2, which its authors chose to suppress curl in the field.
const SPLINE_REG_NORMAL_VALUE: f64 = 0.2;

/// mrcal weights each knot's tangential correction this many times its radial one, so noise
/// does not put curl into the vector field ("right" in the camera stays "right" in pixels).
const SPLINE_REG_TANGENTIAL_FACTOR: f64 = 10.0;

/// mrcal's regularisation of the splined models' control values, row for row: at each knot
/// `(ix, iy)` with direction `û ∝ (2ix − Nx + 1, 2iy − Ny + 1)` (the knot's position from the
/// centre; `(1, 0)` and isotropic at a centre knot) two rows `s·(Δu·û)` (radial) and
/// `10·s·(Δu × û)` (tangential), with `s² = N_meas · 1 px² · 0.005/2 / (N_reg · 0.2²)`:
/// `N_meas` the board measurements as mrcal counts them (two per board slot of every view
/// used, missing and rejected corners included: the problem `.cameramodel`'s
/// `optimization_inputs` hands mrcal), `N_reg` the rows over all splined groups. In px-equivalent units like
/// mrcal's (not scaled by the prior σ): the same cost, so the same optimum. Only for groups
/// whose control values are free; mrcal's centre-pixel term applies to a free core, which the
/// splined fit locks (its recipe), so it is not added.
fn spline_regularization_rows(
    state: &State,
    layout: &Layout,
    meas: &Measurements,
) -> Vec<PriorRow> {
    let groups: Vec<(usize, SplinedConfig)> = state
        .lenses
        .iter()
        .enumerate()
        .filter_map(|(g, l)| l.kind.splined().map(|c| (g, c)))
        .filter(|&(g, _)| {
            let o = layout.group_offset[g];
            (4..layout.group_len[g]).any(|i| layout.free[o + i])
        })
        .collect();
    if groups.is_empty() {
        return Vec::new();
    }
    let n_reg: usize = groups
        .iter()
        .map(|(_, c)| 2 * c.nx as usize * c.ny as usize)
        .sum();
    // mrcal counts every board slot of every view (missing and rejected corners carry
    // weight −1 but stay in its measurement vector): rows·cols·2 per view used.
    let n_views = meas.obs.iter().filter(|o| !o.excluded).count();
    let n_meas = 2 * meas.board.rows * meas.board.cols * n_views;
    let scale = (n_meas as f64 * SPLINE_REG_COST_SHARE
        / (n_reg as f64 * SPLINE_REG_NORMAL_VALUE * SPLINE_REG_NORMAL_VALUE))
        .sqrt();
    let mut rows = Vec::with_capacity(n_reg);
    for (g, c) in groups {
        let params = &state.lenses[g].params;
        let off = layout.group_offset[g];
        let (nx, ny) = (c.nx as usize, c.ny as usize);
        for iy in 0..ny {
            for ix in 0..nx {
                let mut u = [
                    (2 * ix) as f64 - nx as f64 + 1.0,
                    (2 * iy) as f64 - ny as f64 + 1.0,
                ];
                let centre = 2 * ix + 1 == nx && 2 * iy + 1 == ny;
                if centre {
                    u = [1.0, 0.0];
                } else {
                    let m = u[0].hypot(u[1]);
                    u = [u[0] / m, u[1] / m];
                }
                let i = 4 + 2 * (iy * nx + ix);
                let d = [params[i], params[i + 1]];
                let st = if centre {
                    scale
                } else {
                    scale * SPLINE_REG_TANGENTIAL_FACTOR
                };
                rows.push(PriorRow {
                    r: scale * (d[0] * u[0] + d[1] * u[1]),
                    j: vec![(off + i, scale * u[0]), (off + i + 1, scale * u[1])],
                });
                rows.push(PriorRow {
                    r: st * (d[0] * u[1] - d[1] * u[0]),
                    j: vec![(off + i, st * u[1]), (off + i + 1, -st * u[0])],
                });
            }
        }
    }
    rows
}

fn prior_rows(state: &State, cfg: &Config, layout: &Layout, meas: &Measurements) -> Vec<PriorRow> {
    let mut rows = spline_regularization_rows(state, layout, meas);
    let s = cfg.prior_pixel_sigma;
    for p in &cfg.intrinsic_priors {
        let v = state.lenses[p.group].params[p.param];
        rows.push(PriorRow {
            r: (v - p.value) / p.sigma * s,
            j: vec![(layout.group_offset[p.group] + p.param, s / p.sigma)],
        });
    }
    for (c, prior) in cfg.extrinsic_priors.iter().enumerate() {
        let (Some(p), Some(o)) = (prior, layout.ext_offset.get(c).copied().flatten()) else {
            continue;
        };
        let rt = &state.rt_cam_from_rig[c];
        // Rotation error vector: r − r_nom (exact for R_nom = I; first order otherwise).
        let wr = s / p.sigma_rot_rad;
        for a in 0..3 {
            rows.push(PriorRow {
                r: (rt.r[a] - p.nominal.r[a]) * wr,
                j: vec![(o + a, wr)],
            });
        }
        // Camera centre c = −Rᵀ t = −R(−r) t.
        let neg_r = [-rt.r[0], -rt.r[1], -rt.r[2]];
        let rinv = rot(neg_r);
        let t = DVec3::from(rt.t);
        let (rt_t, d_dnegr) = rotate_jac(neg_r, &rinv, t);
        let centre = -rt_t;
        let nominal_centre = -(rot(p.nominal.r).transpose() * DVec3::from(p.nominal.t));
        // dc/dr = −d(R(u) t)/du · du/dr = +d_dnegr ; dc/dt = −R(−r)
        let wc = s / p.sigma_centre_m;
        for a in 0..3 {
            let mut j = Vec::with_capacity(6);
            for b in 0..3 {
                j.push((o + b, d_dnegr.col(b)[a] * wc));
            }
            for b in 0..3 {
                j.push((o + 3 + b, -rinv.col(b)[a] * wc));
            }
            rows.push(PriorRow {
                r: (centre[a] - nominal_centre[a]) * wc,
                j,
            });
        }
    }
    rows
}

/// Total cost `Σ ρ(|r|²) + Σ prior²` (the ½ is left out everywhere).
pub fn cost(state: &State, cfg: &Config, meas: &Measurements) -> f64 {
    let layout = Layout::new(state, cfg);
    let rots = Rots::new(state);
    let mut total = 0.0;
    let mut memos = vec![ValidMemo::default(); state.lenses.len()];
    for o in &meas.obs {
        let rf = &rots.frame[o.frame].r;
        let rc = &rots.cam[o.camera].r;
        let tf = DVec3::from(state.rt_rig_from_board[o.frame].t);
        let tc = DVec3::from(state.rt_cam_from_rig[o.camera].t);
        let g = cfg.intrinsics_group[o.camera];
        let lens = &state.lenses[g];
        let memo = &mut memos[g];
        for (k, &(j, q)) in o.points.iter().enumerate() {
            if !o.inlier[k] {
                continue;
            }
            let p_b = DVec3::from(meas.board.point(j, state.warp));
            let p_cam = *rc * (*rf * p_b + tf) + tc;
            let s = match lens.project_memo(p_cam.to_array(), memo) {
                Some(p) => (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2),
                None => INVALID_PROJECTION_PX * INVALID_PROJECTION_PX,
            };
            total += robust(s, cfg.huber_px).0;
        }
    }
    for row in prior_rows(state, cfg, &layout, meas) {
        total += row.r * row.r;
    }
    total
}

/// The Gauss–Newton normal equations `JᵀJ δ = −Jᵀr` in block form.
#[derive(Clone, Debug)]
pub struct Normal {
    pub layout: Layout,
    /// Camera block `U = J_cᵀ J_c` (n × n, row-major), priors included.
    pub u: Vec<f64>,
    pub g_cam: Vec<f64>,
    /// Per frame `V_f = J_fᵀ J_f` (6×6 row-major) and gradient.
    pub v: Vec<[f64; 36]>,
    pub g_frame: Vec<[f64; 6]>,
    /// Per observation: `W_o = J_cᵀ J_f` (local × 6, row-major) and its local→global map
    /// (one entry per local row; longer than [`MAX_LOCAL`] for the splined model, whose
    /// observation touches the control values of every patch its corners fall in).
    pub w: Vec<Vec<f64>>,
    pub local: Vec<Vec<usize>>,
    /// Cost at the linearisation point.
    pub cost: f64,
    /// Inlier corners whose projection failed.
    pub n_invalid: usize,
}

/// One residual row of a splined observation: IRLS weight, residual, frame-pose row, and the
/// camera-block row as (global index, value).
type SparseRow = (f64, f64, [f64; 6], Vec<(usize, f64)>);

/// [`linearize`]'s accumulation for one observation through a splined lens: the local
/// block is the observation's fixed columns (core, extrinsics, warp) plus the control values
/// of every patch its inlier corners fall in (each corner touches `(order+1)²` knots, one
/// component per residual row). Accumulates `U` (scattered into the global camera block),
/// `g`, `W_o`, `V_f`, `g_f`; returns (cost, invalid corners).
#[allow(clippy::too_many_arguments)]
fn linearize_obs_splined(
    state: &State,
    rots: &Rots,
    cfg: &Config,
    layout: &Layout,
    meas: &Measurements,
    o: &ObsData,
    u: &mut [f64],
    g_cam: &mut [f64],
    vf: &mut [f64; 36],
    gf: &mut [f64; 6],
    w_out: &mut Vec<Vec<f64>>,
    local_out: &mut Vec<Vec<usize>>,
) -> (f64, usize) {
    let n = layout.n;
    let g = cfg.intrinsics_group[o.camera];
    let lens = &state.lenses[g];
    let (fx, fy) = (lens.params[0], lens.params[1]);
    let off = layout.group_offset[g];
    let (base_idx, nb) = layout.local_indices(cfg, o.camera);
    let mut total = 0.0;
    let mut n_invalid = 0;
    let mut memo = ValidMemo::default();
    let mut rows: Vec<SparseRow> = Vec::new();
    for k in 0..o.points.len() {
        if !o.inlier[k] {
            continue;
        }
        let cj = corner_jac(state, rots, cfg, layout, &meas.board, o, k, &mut memo);
        let sp = cj.as_ref().and_then(|c| lens.project_jac_splined(c.p_cam));
        let (Some(cj), Some(sp)) = (cj, sp) else {
            n_invalid += 1;
            total += INVALID_PROJECTION_PX * INVALID_PROJECTION_PX;
            continue;
        };
        let s2 = cj.r[0] * cj.r[0] + cj.r[1] * cj.r[1];
        let (rho, wgt) = robust(s2, cfg.huber_px);
        total += rho;
        for row in 0..2 {
            let mut j: Vec<(usize, f64)> = (0..nb).map(|a| (base_idx[a], cj.jc[row][a])).collect();
            let f = if row == 0 { fx } else { fy };
            for jy in 0..sp.run {
                for jx in 0..sp.run {
                    let i = sp.first + jy * sp.stride + 2 * jx + row;
                    j.push((off + i, f * sp.w[jy][jx]));
                }
            }
            rows.push((wgt, cj.r[row], cj.jf[row], j));
        }
    }
    // Local map: the fixed columns, then the touched control values in index order.
    let mut idx: Vec<usize> = base_idx[..nb].to_vec();
    let mut ctrl: Vec<usize> = rows
        .iter()
        .flat_map(|(_, _, _, j)| j[nb..].iter().map(|&(i, _)| i))
        .collect();
    ctrl.sort_unstable();
    ctrl.dedup();
    idx.extend_from_slice(&ctrl);
    let nl = idx.len();
    let pos = |gi: usize, a: usize| -> usize {
        if a < nb {
            a
        } else {
            // Present by construction.
            nb + ctrl.binary_search(&gi).unwrap_or(0)
        }
    };
    let mut ul = vec![0.0; nl * nl];
    let mut gl = vec![0.0; nl];
    let mut wl = vec![0.0; nl * 6];
    let mut loc: Vec<(usize, f64)> = Vec::new();
    for (wgt, r, jf, j) in &rows {
        loc.clear();
        loc.extend(j.iter().enumerate().map(|(a, &(gi, v))| (pos(gi, a), v)));
        for &(a, va) in &loc {
            let x = va * wgt;
            gl[a] += x * r;
            for &(b, vb) in &loc {
                ul[a * nl + b] += x * vb;
            }
            for c in 0..6 {
                wl[a * 6 + c] += x * jf[c];
            }
        }
        for a in 0..6 {
            let x = jf[a] * wgt;
            gf[a] += x * r;
            for b in a..6 {
                vf[a * 6 + b] += x * jf[b];
            }
        }
    }
    for a in 0..nl {
        g_cam[idx[a]] += gl[a];
        for b in 0..nl {
            u[idx[a] * n + idx[b]] += ul[a * nl + b];
        }
    }
    w_out.push(wl);
    local_out.push(idx);
    (total, n_invalid)
}

/// Linearises the problem at `state`.
pub fn linearize(state: &State, cfg: &Config, meas: &Measurements) -> Normal {
    let layout = Layout::new(state, cfg);
    let rots = Rots::new(state);
    let n = layout.n;
    let nf = state.rt_rig_from_board.len();
    let mut u = vec![0.0; n * n];
    let mut g_cam = vec![0.0; n];
    let mut v = vec![[0.0; 36]; nf];
    let mut g_frame = vec![[0.0; 6]; nf];
    let mut w = Vec::with_capacity(meas.obs.len());
    let mut local = Vec::with_capacity(meas.obs.len());
    let mut total = 0.0;
    let mut n_invalid = 0;
    let mut memos = vec![ValidMemo::default(); state.lenses.len()];
    let poses = reduced::PoseFactors::new(state);
    let table = reduced::board_table(&meas.board, state.warp);
    for o in &meas.obs {
        if state.lenses[cfg.intrinsics_group[o.camera]]
            .kind
            .splined()
            .is_some()
        {
            let (cost_o, invalid_o) = linearize_obs_splined(
                state,
                &rots,
                cfg,
                &layout,
                meas,
                o,
                &mut u,
                &mut g_cam,
                &mut v[o.frame],
                &mut g_frame[o.frame],
                &mut w,
                &mut local,
            );
            total += cost_o;
            n_invalid += invalid_o;
            continue;
        }
        let g = cfg.intrinsics_group[o.camera];
        let (wl, idx, cost_o, invalid_o) = reduced::linearize_obs(
            state,
            &poses,
            cfg,
            &layout,
            &table,
            &meas.board,
            o,
            &state.lenses[g],
            &mut memos[g],
            &mut u,
            &mut g_cam,
            &mut v[o.frame],
            &mut g_frame[o.frame],
        );
        total += cost_o;
        n_invalid += invalid_o;
        w.push(wl);
        local.push(idx);
    }
    for vf in v.iter_mut() {
        for a in 0..6 {
            for b in 0..a {
                vf[a * 6 + b] = vf[b * 6 + a];
            }
        }
    }
    for row in prior_rows(state, cfg, &layout, meas) {
        total += row.r * row.r;
        for &(a, ja) in &row.j {
            g_cam[a] += ja * row.r;
            for &(b, jb) in &row.j {
                u[a * n + b] += ja * jb;
            }
        }
    }
    Normal {
        layout,
        u,
        g_cam,
        v,
        g_frame,
        w,
        local,
        cost: total,
        n_invalid,
    }
}

/// Applies a step: camera block `dc` (layout order) and per-frame `df`.
pub fn apply_step(
    state: &State,
    cfg: &Config,
    layout: &Layout,
    dc: &[f64],
    df: &[[f64; 6]],
) -> State {
    let mut s = state.clone();
    for (g, lens) in s.lenses.iter_mut().enumerate() {
        for (i, p) in lens.params.iter_mut().enumerate() {
            *p += dc[layout.group_offset[g] + i];
        }
    }
    for (c, rt) in s.rt_cam_from_rig.iter_mut().enumerate() {
        if let Some(o) = layout.ext_offset[c] {
            for a in 0..3 {
                rt.r[a] += dc[o + a];
                rt.t[a] += dc[o + 3 + a];
            }
        }
    }
    if let Some(o) = layout.warp_offset {
        s.warp[0] += dc[o];
        s.warp[1] += dc[o + 1];
    }
    if cfg.optimize_frames {
        for (f, rt) in s.rt_rig_from_board.iter_mut().enumerate() {
            for a in 0..3 {
                rt.r[a] += df[f][a];
                rt.t[a] += df[f][3 + a];
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lens::LensModelKind;

    /// Central differences, h scaled per parameter: relative agreement this good means the
    /// analytic Jacobian has no missing term (a missing term is O(1) relative).
    const JAC_REL_TOL: f64 = 1e-5;

    /// One lens per model family, parameters mild enough to stay in the valid region.
    fn test_lenses() -> Vec<Lens> {
        let core = [800.0, 810.0, 320.0, 240.0];
        let with = |kind, extra: &[f64]| {
            let mut p = core.to_vec();
            p.extend_from_slice(extra);
            Lens::new(kind, p).unwrap()
        };
        vec![
            with(LensModelKind::Pinhole, &[]),
            with(LensModelKind::OpenCv4, &[-0.1, 0.02, 1e-3, -2e-3]),
            with(LensModelKind::OpenCv5, &[-0.1, 0.02, 1e-3, -2e-3, 0.01]),
            with(
                LensModelKind::OpenCv8,
                &[-0.1, 0.02, 1e-3, -2e-3, 0.01, 0.05, 0.01, 0.002],
            ),
            with(
                LensModelKind::OpenCv12,
                &[
                    -0.1, 0.02, 1e-3, -2e-3, 0.01, 0.05, 0.01, 0.002, 1e-3, -1e-3, 2e-3, 5e-4,
                ],
            ),
            with(LensModelKind::Stereographic, &[]),
            with(LensModelKind::Kb4, &[0.05, -0.01, 0.002, -1e-4]),
        ]
    }

    fn test_state() -> (State, Measurements, Config) {
        test_state_with(
            Lens::new(LensModelKind::Pinhole, vec![800.0, 810.0, 320.0, 240.0]).unwrap(),
        )
    }

    fn test_state_with(lens: Lens) -> (State, Measurements, Config) {
        let board = Board {
            rows: 3,
            cols: 4,
            spacing_m: 0.05,
        };
        let state = State {
            lenses: vec![lens.clone(), lens],
            rt_cam_from_rig: vec![
                Rt::IDENTITY,
                Rt {
                    r: [0.02, -0.03, 0.01],
                    t: [-0.1, 0.01, 0.002],
                },
            ],
            rt_rig_from_board: vec![Rt {
                r: [0.3, -0.2, 0.1],
                t: [-0.05, -0.04, 1.0],
            }],
            warp: [0.002, -0.001],
        };
        let obs = (0..2)
            .map(|c| ObsData {
                camera: c,
                frame: 0,
                points: (0..12).map(|j| (j, [300.0 + j as f64, 200.0])).collect(),
                inlier: vec![true; 12],
                excluded: false,
            })
            .collect();
        let mut cfg = Config::all_free(&state);
        cfg.optimize_warp = true;
        (state, Measurements { board, obs }, cfg)
    }

    #[test]
    fn corner_jacobian_matches_central_differences() {
        for lens in test_lenses() {
            corner_jacobian_check(lens);
        }
    }

    fn corner_jacobian_check(lens: Lens) {
        let kind = lens.kind;
        let (state, meas, cfg) = test_state_with(lens);
        let layout = Layout::new(&state, &cfg);
        for o in &meas.obs {
            let (idx, nl) = layout.local_indices(&cfg, o.camera);
            for k in [0, 5, 11] {
                let cj = corner_jacobian(&state, &cfg, &layout, &meas.board, o, k).unwrap();
                // camera block
                for (a, &gi) in idx.iter().enumerate().take(nl) {
                    let h = if gi < 8 { 1e-3 } else { 1e-6 };
                    let mut dc = vec![0.0; layout.n];
                    dc[gi] = h;
                    let df = vec![[0.0; 6]];
                    let sp = apply_step(&state, &cfg, &layout, &dc, &df);
                    dc[gi] = -h;
                    let sm = apply_step(&state, &cfg, &layout, &dc, &df);
                    let rp = corner_residual(&sp, &cfg, &meas.board, o, k).unwrap();
                    let rm = corner_residual(&sm, &cfg, &meas.board, o, k).unwrap();
                    for row in 0..2 {
                        let fd = (rp[row] - rm[row]) / (2.0 * h);
                        let an = cj.jc[row][a];
                        let tol = JAC_REL_TOL * (1.0 + an.abs().max(fd.abs()));
                        assert!(
                            (fd - an).abs() <= tol,
                            "{kind:?} cam {} param {gi} row {row}: analytic={an} fd={fd} tol={tol:e}",
                            o.camera
                        );
                    }
                }
                // frame block
                for a in 0..6 {
                    let h = 1e-6;
                    let dc = vec![0.0; layout.n];
                    let mut df = vec![[0.0; 6]];
                    df[0][a] = h;
                    let sp = apply_step(&state, &cfg, &layout, &dc, &df);
                    df[0][a] = -h;
                    let sm = apply_step(&state, &cfg, &layout, &dc, &df);
                    let rp = corner_residual(&sp, &cfg, &meas.board, o, k).unwrap();
                    let rm = corner_residual(&sm, &cfg, &meas.board, o, k).unwrap();
                    for row in 0..2 {
                        let fd = (rp[row] - rm[row]) / (2.0 * h);
                        let an = cj.jf[row][a];
                        let tol = JAC_REL_TOL * (1.0 + an.abs().max(fd.abs()));
                        assert!(
                            (fd - an).abs() <= tol,
                            "{kind:?} frame param {a} row {row}: analytic={an} fd={fd} tol={tol:e}"
                        );
                    }
                }
            }
        }
    }

    /// The dense observations' blocks are formed in a reduced basis (`reduced.rs`): they
    /// must equal the sums of the per-corner Jacobian products of [`corner_jacobian`] (whose
    /// columns the central-difference test checks), for every dense model, with the warp,
    /// camera 1's extrinsics and Huber weights in play.
    #[test]
    fn dense_normal_equations_match_the_corner_jacobians() {
        /// The same products summed in another basis: rounding of a few ulps of the largest
        /// term, bounded per entry by Cauchy–Schwarz from the diagonals.
        const BLOCK_REL_TOL: f64 = 1e-10;
        for lens in test_lenses() {
            let kind = lens.kind;
            let (state, meas, mut cfg) = test_state_with(lens);
            // The test corners sit tens of pixels from the projections: Huber weights < 1.
            cfg.huber_px = Some(0.5);
            let normal = linearize(&state, &cfg, &meas);
            let layout = &normal.layout;
            let n = layout.n;
            let mut u = vec![0.0; n * n];
            let mut g = vec![0.0; n];
            let mut v = [0.0; 36];
            let mut gf = [0.0; 6];
            let (mut cost, mut wr2) = (0.0, 0.0);
            let mut ws = Vec::new();
            for o in &meas.obs {
                let (idx, nl) = layout.local_indices(&cfg, o.camera);
                let mut wo = vec![0.0; nl * 6];
                for k in 0..o.points.len() {
                    let cj = corner_jacobian(&state, &cfg, layout, &meas.board, o, k).unwrap();
                    let (rho, wgt) = robust(cj.r[0] * cj.r[0] + cj.r[1] * cj.r[1], cfg.huber_px);
                    cost += rho;
                    for row in 0..2 {
                        let (jc, jf, r) = (&cj.jc[row], &cj.jf[row], cj.r[row]);
                        wr2 += wgt * r * r;
                        for a in 0..nl {
                            g[idx[a]] += wgt * jc[a] * r;
                            for b in 0..nl {
                                u[idx[a] * n + idx[b]] += wgt * jc[a] * jc[b];
                            }
                            for b in 0..6 {
                                wo[a * 6 + b] += wgt * jc[a] * jf[b];
                            }
                        }
                        for a in 0..6 {
                            gf[a] += wgt * jf[a] * r;
                            for b in 0..6 {
                                v[a * 6 + b] += wgt * jf[a] * jf[b];
                            }
                        }
                    }
                }
                ws.push((idx[..nl].to_vec(), wo));
            }
            let close = |what: &str, got: f64, want: f64, scale: f64| {
                let tol = BLOCK_REL_TOL * scale;
                assert!(
                    (got - want).abs() <= tol,
                    "{kind:?} {what}: linearize={got} corner sums={want} tol={tol:e}"
                );
            };
            close("cost", normal.cost, cost, cost);
            for i in 0..n {
                close(
                    &format!("g[{i}]"),
                    normal.g_cam[i],
                    g[i],
                    (u[i * n + i] * wr2).sqrt(),
                );
                for j in 0..n {
                    let scale = (u[i * n + i] * u[j * n + j]).sqrt();
                    close(
                        &format!("U[{i},{j}]"),
                        normal.u[i * n + j],
                        u[i * n + j],
                        scale,
                    );
                }
            }
            for a in 0..6 {
                close(
                    &format!("g_f[{a}]"),
                    normal.g_frame[0][a],
                    gf[a],
                    (v[a * 7] * wr2).sqrt(),
                );
                for b in 0..6 {
                    let scale = (v[a * 7] * v[b * 7]).sqrt();
                    close(
                        &format!("V[{a},{b}]"),
                        normal.v[0][a * 6 + b],
                        v[a * 6 + b],
                        scale,
                    );
                }
            }
            for (o, (idx, wo)) in ws.iter().enumerate() {
                assert_eq!(&normal.local[o], idx, "{kind:?} obs {o}: local map");
                for (a, &ia) in idx.iter().enumerate() {
                    for b in 0..6 {
                        let scale = (u[ia * n + ia] * v[b * 7]).sqrt();
                        close(
                            &format!("W[{o}][{a},{b}]"),
                            normal.w[o][a * 6 + b],
                            wo[a * 6 + b],
                            scale,
                        );
                    }
                }
            }
        }
    }

    /// Locked intrinsics are left out of the observations' local blocks. The normal
    /// equations must be the full ones with those rows and columns zeroed (the same sums in
    /// the same order, so bit for bit), and the damped step the one the full blocks give
    /// once the solver drops the locked rows (as it did before they were left out).
    #[test]
    fn locked_intrinsics_leave_the_normal_equations_and_step_unchanged() {
        /// Same products, same summation order: only the damping floor (a fraction of the
        /// largest diagonal, which may be a locked one in the full system) can differ, and
        /// it never binds here, so the steps agree to rounding.
        const STEP_REL_TOL: f64 = 1e-9;
        let lens = test_lenses().swap_remove(3);
        assert_eq!(lens.kind, LensModelKind::OpenCv8);
        let (state, meas, full_cfg) = test_state_with(lens);
        let mut cfg = full_cfg.clone();
        // Group 0: the core and two distortion terms locked; group 1: everything locked
        // (the pre-solve's geometry stages).
        for i in [0, 1, 2, 3, 6, 9] {
            cfg.free_intrinsics[0][i] = false;
        }
        cfg.free_intrinsics[1].iter_mut().for_each(|f| *f = false);
        let full = linearize(&state, &full_cfg, &meas);
        let part = linearize(&state, &cfg, &meas);
        let layout = &part.layout;
        assert_eq!(layout.group_local[0], vec![4, 5, 7, 8, 10, 11]);
        assert!(layout.group_local[1].is_empty());
        assert_eq!(
            part.local[1].len(),
            6 + 2,
            "camera 1: extrinsics and warp only"
        );
        let n = layout.n;
        for i in 0..n {
            let want = if layout.free[i] { full.g_cam[i] } else { 0.0 };
            assert_eq!(part.g_cam[i], want, "g[{i}]");
            for j in 0..n {
                let want = if layout.free[i] && layout.free[j] {
                    full.u[i * n + j]
                } else {
                    0.0
                };
                assert_eq!(part.u[i * n + j], want, "U[{i},{j}]");
            }
        }
        assert_eq!(part.v, full.v);
        assert_eq!(part.g_frame, full.g_frame);
        assert_eq!(part.cost, full.cost);
        let fo = crate::solve::frames_obs(&meas, state.rt_rig_from_board.len());
        let mut old = full.clone();
        old.layout.free = layout.free.clone();
        for lambda in [0.0, 1e-3] {
            let (dc0, df0, p0) = crate::solve::schur_step(&old, &cfg, &fo, lambda).unwrap();
            let (dc1, df1, p1) = crate::solve::schur_step(&part, &cfg, &fo, lambda).unwrap();
            let scale = dc0
                .iter()
                .chain(df0.iter().flatten())
                .fold(0.0f64, |m, v| m.max(v.abs()));
            for (a, b) in dc0
                .iter()
                .chain(df0.iter().flatten())
                .zip(dc1.iter().chain(df1.iter().flatten()))
            {
                assert!(
                    (a - b).abs() <= STEP_REL_TOL * scale,
                    "λ={lambda}: step {a} vs {b}"
                );
            }
            for i in (0..n).filter(|&i| !layout.free[i]) {
                assert_eq!(dc1[i], 0.0, "locked parameter {i} moved");
            }
            assert!(
                (p0 - p1).abs() <= STEP_REL_TOL * p0.abs(),
                "λ={lambda}: {p0} vs {p1}"
            );
        }
    }

    /// A splined lens (cubic, 6×5 knots over 100°) with small seeded control values.
    fn splined_lens() -> Lens {
        let kind = LensModelKind::from_name(
            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=6_Ny=5_fov_x_deg=100",
        )
        .unwrap();
        let mut p = vec![800.0, 810.0, 320.0, 240.0];
        let mut x: u64 = 12345;
        for _ in 4..kind.num_params() {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            p.push(((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.02);
        }
        Lens::new(kind, p).unwrap()
    }

    /// The splined observations' sparse blocks: `g = Jᵀr` must be half the central
    /// difference of the cost (corners and mrcal's regularisation) in every camera-block
    /// parameter (a wrong or missing control-value column changes it).
    #[test]
    fn splined_gradient_matches_central_differences() {
        let (state, meas, cfg) = test_state_with(splined_lens());
        let normal = linearize(&state, &cfg, &meas);
        let layout = &normal.layout;
        assert!(
            normal.local.iter().any(|l| l.len() > MAX_LOCAL),
            "the splined observations use wide local blocks"
        );
        let df = vec![[0.0; 6]];
        for i in 0..layout.n {
            // Intrinsics enter linearly or smoothly; poses in radians/metres.
            let h = if i < 2 { 1e-3 } else { 1e-6 };
            let mut dc = vec![0.0; layout.n];
            dc[i] = h;
            let cp = cost(&apply_step(&state, &cfg, layout, &dc, &df), &cfg, &meas);
            dc[i] = -h;
            let cm = cost(&apply_step(&state, &cfg, layout, &dc, &df), &cfg, &meas);
            let fd = (cp - cm) / (4.0 * h);
            let an = normal.g_cam[i];
            let tol = JAC_REL_TOL * (1.0 + an.abs().max(fd.abs()));
            assert!(
                (fd - an).abs() <= tol,
                "splined param {i}: analytic g={an} numeric={fd} tol={tol:e}"
            );
        }
    }

    /// mrcal's regularisation terms of a small splined problem (stored by
    /// `tools/splined_vectors.py` from `mrcal.optimizer_callback`): ours, row for row, for
    /// the same control values and number of board measurements. Same f64 formula: 1e-12.
    #[test]
    fn spline_regularization_matches_mrcal() {
        const REG_REL_TOL: f64 = 1e-12;
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/data/splined_vectors.json"
        );
        let text = std::fs::read_to_string(path).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let reg = &v["regularization"];
        let kind = LensModelKind::from_name(reg["lensmodel"].as_str().unwrap()).unwrap();
        let params: Vec<f64> = serde_json::from_value(reg["intrinsics"].clone()).unwrap();
        let want: Vec<f64> = serde_json::from_value(reg["regularization"].clone()).unwrap();
        let n_board = reg["board_measurements"].as_u64().unwrap() as usize;
        // One view holding n_board / 2 corners: the count mrcal scales against.
        let board = Board {
            rows: 1,
            cols: n_board / 2,
            spacing_m: 0.01,
        };
        let state = State {
            lenses: vec![Lens::new(kind, params).unwrap()],
            rt_cam_from_rig: vec![Rt::IDENTITY],
            rt_rig_from_board: vec![Rt::IDENTITY],
            warp: [0.0; 2],
        };
        let meas = Measurements {
            board,
            obs: vec![ObsData {
                camera: 0,
                frame: 0,
                points: (0..n_board / 2).map(|j| (j, [0.0, 0.0])).collect(),
                inlier: vec![true; n_board / 2],
                excluded: false,
            }],
        };
        let mut cfg = Config::all_free(&state);
        for f in cfg.free_intrinsics[0].iter_mut().take(4) {
            *f = false;
        }
        let layout = Layout::new(&state, &cfg);
        let rows = spline_regularization_rows(&state, &layout, &meas);
        assert_eq!(rows.len(), want.len());
        for (i, (row, w)) in rows.iter().zip(&want).enumerate() {
            let tol = REG_REL_TOL * w.abs().max(1e-3);
            assert!(
                (row.r - w).abs() <= tol,
                "regularisation row {i}: ours={} mrcal={w} tol={tol:e}",
                row.r
            );
        }
    }

    #[test]
    fn prior_jacobian_matches_central_differences() {
        let (state, meas, mut cfg) = test_state();
        cfg.extrinsic_priors[1] = Some(ExtrinsicPrior {
            nominal: Rt {
                r: [0.0; 3],
                t: [-0.12, 0.0, 0.0],
            },
            sigma_rot_rad: 0.01,
            sigma_centre_m: 0.002,
        });
        let layout = Layout::new(&state, &cfg);
        let rows = prior_rows(&state, &cfg, &layout, &meas);
        assert_eq!(rows.len(), 6);
        let o = layout.ext_offset[1].unwrap();
        for b in 0..6 {
            let h = 1e-7;
            let mut dc = vec![0.0; layout.n];
            dc[o + b] = h;
            let rp = prior_rows(
                &apply_step(&state, &cfg, &layout, &dc, &[[0.0; 6]]),
                &cfg,
                &layout,
                &meas,
            );
            dc[o + b] = -h;
            let rm = prior_rows(
                &apply_step(&state, &cfg, &layout, &dc, &[[0.0; 6]]),
                &cfg,
                &layout,
                &meas,
            );
            for (i, row) in rows.iter().enumerate() {
                let fd = (rp[i].r - rm[i].r) / (2.0 * h);
                let an: f64 = row
                    .j
                    .iter()
                    .filter(|(k, _)| *k == o + b)
                    .map(|(_, v)| v)
                    .sum();
                let tol = JAC_REL_TOL * (1.0 + an.abs().max(fd.abs()));
                assert!(
                    (fd - an).abs() <= tol,
                    "row {i} col {b}: analytic={an} fd={fd} tol={tol:e}"
                );
            }
        }
    }
}
