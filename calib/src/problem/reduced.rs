//! One observation's blocks of the normal equations for the dense lens models, accumulated in
//! a reduced basis of each residual row.
//!
//! A corner's residual row has, besides its intrinsics (and board-warp) columns, twelve pose
//! columns: the camera's `[r, t]` (when its extrinsics are free) and the frame's `[r, t]`.
//! All twelve are one fixed linear map, per observation, of six numbers per row. With
//! `v = ∂q/∂p_cam` (the row), `w = R_c p_rig` and `c = R_c t_f`, and using
//! `d(R x)/dr = −[R x]× J(r)` ([`rotate_jac_factor`], `J` independent of `x`):
//!
//! ```text
//! z   = [a, v],  a = (w − c) × v          (w − c = R_c R_f p_board)
//! ∂q/∂r_c = J_cᵀ (a + c × v)   ∂q/∂t_c = v
//! ∂q/∂r_f = (R_c J_f)ᵀ a       ∂q/∂t_f = R_cᵀ v
//! ```
//!
//! So the observation's Gram matrix is accumulated over `ψ = [free intrinsics, warp, z]`
//! (18 wide for OPENCV8 instead of 18 + 6 frame columns), and the pose blocks of `U`, `W`,
//! `V` and the gradients follow once per observation as `P G Pᵀ` with the 12 × 6 map `P`. The
//! per-corner work drops by the 3 × 3 rotation-derivative products and the accumulation by
//! the pose columns' share; the per-observation products cost a few thousand flops against
//! the tens of thousands they save. (`w − c` keeps the frame-rotation rows free of the
//! cancellation `R_cᵀ(w × v) − t_f × R_cᵀ v` would have: `|t_f|` is several board sizes.)
//!
//! The Gram matrix is stored in chunks of [`LANES`] columns and updated by a fixed-size kernel
//! over [`BATCH`] rows (two corners) at a time, which the compiler unrolls and vectorises; the
//! padding columns stay zero.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks).
#![allow(clippy::needless_range_loop)]

use glam::{DMat3, DVec3};

use super::geometry::{rot, rotate_jac_factor, skew};
use super::{robust, Config, Layout, ObsData, State, INVALID_PROJECTION_PX};
use crate::dataset::Board;
use crate::lens::{Lens, ValidMemo, MAX_PARAMS};

/// Columns per chunk of the Gram kernel (two SSE2 / one AVX register of f64).
const LANES: usize = 4;

/// Widest reduced row: every parameter of the largest dense model, the warp, `z`.
const PSI_MAX: usize = MAX_PARAMS + 2 + 6;

const PSI_CHUNKS: usize = PSI_MAX.div_ceil(LANES);

/// Residual rows per kernel pass (two corners): each pass loads and stores the Gram matrix
/// once for this many rank-one updates.
const BATCH: usize = 4;

/// Rows of the pose map `P`: the camera's `[r, t]`, then the frame's `[r, t]`.
const POSE_ROWS: usize = 12;

/// Rotation matrix and derivative factor `J(r)` of every camera and frame of a state.
pub(super) struct PoseFactors {
    cam: Vec<(DMat3, DMat3)>,
    frame: Vec<(DMat3, DMat3)>,
}

impl PoseFactors {
    pub(super) fn new(state: &State) -> PoseFactors {
        let f = |r: [f64; 3]| {
            let m = rot(r);
            (m, rotate_jac_factor(r, &m))
        };
        PoseFactors {
            cam: state.rt_cam_from_rig.iter().map(|rt| f(rt.r)).collect(),
            frame: state.rt_rig_from_board.iter().map(|rt| f(rt.r)).collect(),
        }
    }
}

/// Every board point at the state's warp, with its warp basis, by point index.
pub(super) fn board_table(board: &Board, warp: [f64; 2]) -> Vec<(DVec3, [f64; 2])> {
    (0..board.rows * board.cols)
        .map(|j| (DVec3::from(board.point(j, warp)), board.warp_basis(j)))
        .collect()
}

type Gram = [[[f64; LANES]; PSI_CHUNKS]; PSI_MAX];

/// Up to [`BATCH`] reduced rows, stored by chunk: `y[chunk][row][lane]`.
struct Batch {
    y: [[[f64; LANES]; BATCH]; PSI_CHUNKS],
    /// IRLS weight and residual per row.
    w: [f64; BATCH],
    r: [f64; BATCH],
    n: usize,
}

impl Batch {
    #[inline(always)]
    fn set(&mut self, row: usize, col: usize, v: f64) {
        self.y[col / LANES][row][col % LANES] = v;
    }
}

/// Adds the first `R` rows of `b` to the upper chunks of `g` (`g[a][c]` for every chunk
/// `c` holding a column `≥ a`'s chunk start) and to `gv`; `n` columns are used. The weight
/// sits on one factor of each product.
#[inline(always)]
fn gram<const R: usize>(b: &Batch, n: usize, g: &mut Gram, gv: &mut [f64; PSI_MAX]) {
    let nch = n.div_ceil(LANES);
    for a in 0..n {
        let (ca, la) = (a / LANES, a % LANES);
        let mut xa = [0.0; R];
        for i in 0..R {
            xa[i] = b.y[ca][i][la] * b.w[i];
        }
        let mut s = 0.0;
        for i in 0..R {
            s += xa[i] * b.r[i];
        }
        gv[a] += s;
        let row = &mut g[a];
        for c in ca..nch {
            let yc = &b.y[c];
            let mut acc = [0.0; LANES];
            for i in 0..R {
                for l in 0..LANES {
                    acc[l] += xa[i] * yc[i][l];
                }
            }
            for l in 0..LANES {
                row[c][l] += acc[l];
            }
        }
    }
}

/// The normal-equation blocks of one observation through a dense lens: adds its `U` block
/// into `u` (global camera block, both triangles) and `g_cam`, its frame's `V_f` (upper
/// triangle) and `g_f` into `vf`, `gf`; returns `W_o` (local × 6, row-major), the local →
/// global map ([`Layout::local_indices`] order), the cost and the invalid corners.
#[allow(clippy::too_many_arguments)]
pub(super) fn linearize_obs(
    state: &State,
    poses: &PoseFactors,
    cfg: &Config,
    layout: &Layout,
    table: &[(DVec3, [f64; 2])],
    board: &Board,
    o: &ObsData,
    lens: &Lens,
    memo: &mut ValidMemo,
    u: &mut [f64],
    g_cam: &mut [f64],
    vf: &mut [f64; 36],
    gf: &mut [f64; 6],
) -> (Vec<f64>, Vec<usize>, f64, usize) {
    let n = layout.n;
    let g = cfg.intrinsics_group[o.camera];
    let cols = &layout.group_local[g];
    let nth = cols.len();
    let has_ext = layout.ext_offset[o.camera].is_some();
    let nw = if layout.warp_offset.is_some() { 2 } else { 0 };
    let z0 = nth + nw;
    let npsi = z0 + 6;
    let (rc, jc) = &poses.cam[o.camera];
    let (rf, jf) = &poses.frame[o.frame];
    let (rc, rf) = (*rc, *rf);
    let tf = DVec3::from(state.rt_rig_from_board[o.frame].t);
    let tc = DVec3::from(state.rt_cam_from_rig[o.camera].t);
    let c = rc * tf;
    // ∂z_board/∂(warp) enters through the board normal in the camera frame.
    let normal_in_cam = rc * rf.col(2);

    let mut gram_m: Gram = [[[0.0; LANES]; PSI_CHUNKS]; PSI_MAX];
    let mut gv = [0.0; PSI_MAX];
    let mut batch = Batch {
        y: [[[0.0; LANES]; BATCH]; PSI_CHUNKS],
        w: [0.0; BATCH],
        r: [0.0; BATCH],
        n: 0,
    };
    let mut total = 0.0;
    let mut n_invalid = 0;
    for (k, &(j, q)) in o.points.iter().enumerate() {
        if !o.inlier[k] {
            continue;
        }
        let (p_b, basis) = table
            .get(j)
            .copied()
            .unwrap_or_else(|| (DVec3::from(board.point(j, state.warp)), board.warp_basis(j)));
        // The same expressions as `cost` and `corner_jac`, so the residual is bit-identical.
        let p_rig = rf * p_b + tf;
        let w = rc * p_rig;
        let p_cam = w + tc;
        let Some(pr) = lens.project_jac_memo(p_cam.to_array(), memo) else {
            n_invalid += 1;
            total += INVALID_PROJECTION_PX * INVALID_PROJECTION_PX;
            continue;
        };
        let r = [pr.q[0] - q[0], pr.q[1] - q[1]];
        let (rho, wgt) = robust(r[0] * r[0] + r[1] * r[1], cfg.huber_px);
        total += rho;
        let wmc = w - c;
        for row in 0..2 {
            let i = batch.n;
            let v = DVec3::from(pr.dq_dp[row]);
            for (a, &p) in cols.iter().enumerate() {
                batch.set(i, a, pr.dq_dparams[row][p]);
            }
            if nw == 2 {
                let dz = v.dot(normal_in_cam);
                batch.set(i, nth, dz * basis[0]);
                batch.set(i, nth + 1, dz * basis[1]);
            }
            let a = wmc.cross(v);
            for (e, val) in [a.x, a.y, a.z, v.x, v.y, v.z].into_iter().enumerate() {
                batch.set(i, z0 + e, val);
            }
            batch.w[i] = wgt;
            batch.r[i] = r[row];
            batch.n += 1;
        }
        if batch.n == BATCH {
            gram::<BATCH>(&batch, npsi, &mut gram_m, &mut gv);
            batch.n = 0;
        }
    }
    if batch.n == 2 {
        gram::<2>(&batch, npsi, &mut gram_m, &mut gv);
    }

    // The pose map P (12 × 6 on z).
    let mut p = [[0.0; 6]; POSE_ROWS];
    let put = |p: &mut [[f64; 6]; POSE_ROWS], r0: usize, c0: usize, m: DMat3| {
        for i in 0..3 {
            for j in 0..3 {
                // glam is column-major: m.col(j)[i] is row i, column j.
                p[r0 + i][c0 + j] = m.col(j)[i];
            }
        }
    };
    if has_ext {
        put(&mut p, 0, 0, jc.transpose());
        put(&mut p, 0, 3, jc.transpose() * skew(c));
        put(&mut p, 3, 3, DMat3::IDENTITY);
    }
    put(&mut p, 6, 0, (rc * *jf).transpose());
    put(&mut p, 9, 3, rc.transpose());

    let h = |a: usize, b: usize| -> f64 {
        let (a, b) = if a <= b { (a, b) } else { (b, a) };
        gram_m[a][b / LANES][b % LANES]
    };
    // X = G[:, z] Pᵀ (npsi × 12), Y = P X[z, :] (12 × 12), gp = P g_z.
    let mut x = [[0.0; POSE_ROWS]; PSI_MAX];
    for i in 0..npsi {
        let hz: [f64; 6] = std::array::from_fn(|k| h(i, z0 + k));
        for jr in 0..POSE_ROWS {
            let mut s = 0.0;
            for k in 0..6 {
                s += hz[k] * p[jr][k];
            }
            x[i][jr] = s;
        }
    }
    let mut y = [[0.0; POSE_ROWS]; POSE_ROWS];
    let mut gp = [0.0; POSE_ROWS];
    for j1 in 0..POSE_ROWS {
        for j2 in 0..POSE_ROWS {
            let mut s = 0.0;
            for k in 0..6 {
                s += p[j1][k] * x[z0 + k][j2];
            }
            y[j1][j2] = s;
        }
        let mut s = 0.0;
        for k in 0..6 {
            s += p[j1][k] * gv[z0 + k];
        }
        gp[j1] = s;
    }

    // Local columns: intrinsics and warp are ψ columns, extrinsics rows of P.
    #[derive(Clone, Copy)]
    enum Src {
        Psi(usize),
        Pose(usize),
    }
    let (idx, nl) = layout.local_indices(cfg, o.camera);
    let mut src = Vec::with_capacity(nl);
    src.extend((0..nth).map(Src::Psi));
    if has_ext {
        src.extend((0..6).map(Src::Pose));
    }
    src.extend((0..nw).map(|e| Src::Psi(nth + e)));
    let mut wl = vec![0.0; nl * 6];
    for a in 0..nl {
        let (ga, wrow) = match src[a] {
            Src::Psi(i) => (gv[i], &x[i][6..]),
            Src::Pose(j) => (gp[j], &y[j][6..]),
        };
        g_cam[idx[a]] += ga;
        wl[a * 6..a * 6 + 6].copy_from_slice(wrow);
        for b in a..nl {
            let val = match (src[a], src[b]) {
                (Src::Psi(i), Src::Psi(k)) => h(i, k),
                (Src::Psi(i), Src::Pose(j)) | (Src::Pose(j), Src::Psi(i)) => x[i][j],
                (Src::Pose(j1), Src::Pose(j2)) => y[j1][j2],
            };
            let (ia, ib) = (idx[a], idx[b]);
            u[ia * n + ib] += val;
            if ia != ib {
                u[ib * n + ia] += val;
            }
        }
    }
    for a in 0..6 {
        gf[a] += gp[6 + a];
        for b in a..6 {
            vf[a * 6 + b] += y[6 + a][6 + b];
        }
    }
    (wl, idx[..nl].to_vec(), total, n_invalid)
}
