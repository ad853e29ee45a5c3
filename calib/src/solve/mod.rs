//! Levenberg–Marquardt over the calibration [`problem`](crate::problem), exploiting its
//! sparsity: each board pose is a 6×6 block that only couples to the cameras that saw it, so
//! the board poses are eliminated by a Schur complement and only the camera block (all
//! intrinsics, extrinsics, warp) is factored densely.
//!
//! Damping is Marquardt's `λ·diag(JᵀJ)`, which makes the iteration invariant to parameter
//! scaling (focal lengths in px and rotations in rad need no hand-tuned units); λ follows
//! Nielsen's gain-ratio rule.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

pub mod dense;

use serde::Serialize;

use crate::problem::{self, Config, Measurements, Normal, State};

/// A parameter with a zero Jacobian column still needs a positive damping term; this
/// fraction of the largest diagonal entry keeps it positive without steering real ones.
const DIAG_FLOOR_REL: f64 = 1e-12;

/// Absolute floor for a 6×6 board block (a board whose corners were all rejected).
const FRAME_DIAG_FLOOR: f64 = 1e-9;

/// λ beyond which no step can reduce the cost: the iterate is a minimum to f64 precision.
const LAMBDA_MAX: f64 = 1e16;

/// λ never drops below this (keeps the damped system positive definite under round-off).
const LAMBDA_MIN: f64 = 1e-12;

/// Options for one LM run.
#[derive(Clone, Debug)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub cost_rtol: f64,
    pub initial_lambda: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 100,
            // 1e-8 relative: a remaining cost decrease of 1e-8·χ² means the parameters sit
            // within ~0.01σ of the optimum (noise-free data: its quantisation floor sets χ²).
            cost_rtol: 1e-8,
            initial_lambda: 1e-6,
        }
    }
}

/// Why the iteration stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// An accepted step changed the cost by less than `cost_rtol`.
    CostConverged,
    /// No damped step reduces the cost: a minimum to machine precision.
    NoFurtherDecrease,
    MaxIterations,
    /// The damped system was never positive definite.
    Singular,
}

/// What an LM run did.
#[derive(Clone, Debug, Serialize)]
pub struct SolveReport {
    pub iterations: usize,
    pub cost_evaluations: usize,
    pub initial_cost: f64,
    pub final_cost: f64,
    pub termination: Termination,
    pub final_lambda: f64,
}

/// The board-pose-eliminated (Schur complement) camera system of the damped normal
/// equations: `S = U + D_c − Σ_f W_f (V_f + D_f)⁻¹ W_fᵀ`, its right-hand side, the per-frame
/// `(V_f + D_f)⁻¹`, and the damping diagonals. Locked parameters are *not* yet removed.
/// `S` is symmetric: its lower triangle is formed and mirrored into the upper one.
pub struct Reduced {
    pub s: Vec<f64>,
    pub rhs: Vec<f64>,
    pub vinv: Vec<[f64; 36]>,
    pub dcam: Vec<f64>,
    pub dframe: Vec<[f64; 6]>,
}

/// Builds [`Reduced`]; `None` when a board block is not positive definite.
pub fn reduce(
    normal: &Normal,
    cfg: &Config,
    frames_obs: &[Vec<usize>],
    lambda: f64,
) -> Option<Reduced> {
    let n = normal.layout.n;
    let nf = normal.v.len();
    let mut s = normal.u.clone();
    let maxdiag = (0..n).map(|i| s[i * n + i]).fold(0.0f64, f64::max);
    let floor = (maxdiag * DIAG_FLOOR_REL).max(f64::MIN_POSITIVE);
    let mut dcam = vec![0.0; n];
    for (i, d) in dcam.iter_mut().enumerate() {
        *d = lambda * s[i * n + i].max(floor);
        s[i * n + i] += *d;
    }
    let mut rhs: Vec<f64> = normal.g_cam.iter().map(|g| -g).collect();
    let mut vinv = vec![[0.0; 36]; nf];
    let mut dframe = vec![[0.0; 6]; nf];
    if cfg.optimize_frames {
        for f in 0..nf {
            let mut vd = normal.v[f];
            for a in 0..6 {
                let d = lambda * vd[a * 6 + a].max(FRAME_DIAG_FLOOR);
                dframe[f][a] = d;
                vd[a * 6 + a] += d;
            }
            vinv[f] = dense::inverse6(&vd)?;
            // Y_o = W_o V⁻¹ for every observation of the frame, then S −= Y_o1 W_o2ᵀ.
            let ys: Vec<Vec<f64>> = frames_obs[f]
                .iter()
                .map(|&o| {
                    let nl = normal.local[o].len();
                    let w = &normal.w[o];
                    let mut y = vec![0.0; nl * 6];
                    for a in 0..nl {
                        for b in 0..6 {
                            let mut acc = 0.0;
                            for k in 0..6 {
                                acc += w[a * 6 + k] * vinv[f][k * 6 + b];
                            }
                            y[a * 6 + b] = acc;
                        }
                    }
                    y
                })
                .collect();
            let gf = &normal.g_frame[f];
            for (i1, &o1) in frames_obs[f].iter().enumerate() {
                let idx1 = &normal.local[o1];
                let nl1 = idx1.len();
                let y1 = &ys[i1];
                for a in 0..nl1 {
                    let mut acc = 0.0;
                    for k in 0..6 {
                        acc += y1[a * 6 + k] * gf[k];
                    }
                    rhs[idx1[a]] += acc;
                }
                for &o2 in frames_obs[f].iter() {
                    let idx2 = &normal.local[o2];
                    let nl2 = idx2.len();
                    let w2 = &normal.w[o2];
                    for a in 0..nl1 {
                        let ya = &y1[a * 6..a * 6 + 6];
                        let ia = idx1[a];
                        let srow = ia * n;
                        for b in 0..nl2 {
                            // The lower triangle only, mirrored below: the upper one is its
                            // transpose, and the Cholesky factor reads only the lower.
                            if idx2[b] > ia {
                                continue;
                            }
                            let wb = &w2[b * 6..b * 6 + 6];
                            let mut acc = 0.0;
                            for k in 0..6 {
                                acc += ya[k] * wb[k];
                            }
                            s[srow + idx2[b]] -= acc;
                        }
                    }
                }
            }
        }
        for i in 0..n {
            for j in i + 1..n {
                s[i * n + j] = s[j * n + i];
            }
        }
    }
    Some(Reduced {
        s,
        rhs,
        vinv,
        dcam,
        dframe,
    })
}

/// The damped Gauss–Newton step via the Schur complement. Returns
/// `(δ_camera, δ_frames, predicted cost decrease)`.
pub fn schur_step(
    normal: &Normal,
    cfg: &Config,
    frames_obs: &[Vec<usize>],
    lambda: f64,
) -> Option<(Vec<f64>, Vec<[f64; 6]>, f64)> {
    let n = normal.layout.n;
    let nf = normal.v.len();
    let Reduced {
        mut s,
        mut rhs,
        vinv,
        mut dcam,
        dframe,
    } = reduce(normal, cfg, frames_obs, lambda)?;
    for i in 0..n {
        if !normal.layout.free[i] {
            for j in 0..n {
                s[i * n + j] = 0.0;
                s[j * n + i] = 0.0;
            }
            s[i * n + i] = 1.0;
            rhs[i] = 0.0;
            dcam[i] = 0.0;
        }
    }
    dense::cholesky_in_place(&mut s, n).ok()?;
    let mut dc = rhs;
    dense::cholesky_solve(&s, n, &mut dc);
    let mut df = vec![[0.0; 6]; nf];
    if cfg.optimize_frames {
        for f in 0..nf {
            let mut r = [0.0; 6];
            for b in 0..6 {
                r[b] = -normal.g_frame[f][b];
            }
            for &o in &frames_obs[f] {
                let idx = &normal.local[o];
                let nl = idx.len();
                let w = &normal.w[o];
                for a in 0..nl {
                    let d = dc[idx[a]];
                    if d != 0.0 {
                        for b in 0..6 {
                            r[b] -= w[a * 6 + b] * d;
                        }
                    }
                }
            }
            for a in 0..6 {
                let mut acc = 0.0;
                for b in 0..6 {
                    acc += vinv[f][a * 6 + b] * r[b];
                }
                df[f][a] = acc;
            }
        }
    }
    // Predicted decrease of Σr² for the damped step: −δᵀg + λ δᵀDδ (D the damping diagonal,
    // λ folded in above) — from (H + D)δ = −g.
    let mut pred = 0.0;
    for i in 0..n {
        pred += -dc[i] * normal.g_cam[i] + dc[i] * dcam[i] * dc[i];
    }
    if cfg.optimize_frames {
        for f in 0..nf {
            for a in 0..6 {
                pred += -df[f][a] * normal.g_frame[f][a] + df[f][a] * dframe[f][a] * df[f][a];
            }
        }
    }
    if dc.iter().chain(df.iter().flatten()).any(|v| !v.is_finite()) {
        return None;
    }
    Some((dc, df, pred))
}

/// Observation indices per frame.
pub fn frames_obs(meas: &Measurements, nframes: usize) -> Vec<Vec<usize>> {
    let mut out = vec![Vec::new(); nframes];
    for (k, o) in meas.obs.iter().enumerate() {
        out[o.frame].push(k);
    }
    out
}

/// Runs LM from `state`; returns the final state and a report. Never fails: a problem that
/// cannot move reports `Singular` with the input state.
pub fn solve(
    state: &State,
    cfg: &Config,
    meas: &Measurements,
    opt: &LmOptions,
) -> (State, SolveReport) {
    let fo = frames_obs(meas, state.rt_rig_from_board.len());
    let mut state = state.clone();
    let mut normal = problem::linearize(&state, cfg, meas);
    let initial_cost = normal.cost;
    let mut cost = normal.cost;
    let mut lambda = opt.initial_lambda;
    let mut nu = 2.0;
    let mut evals = 1;
    let mut termination = Termination::MaxIterations;
    let mut iterations = 0;
    'outer: for it in 1..=opt.max_iterations {
        iterations = it;
        let mut first_try = true;
        let mut relinearized = false;
        loop {
            let Some((dc, df, pred)) = schur_step(&normal, cfg, &fo, lambda) else {
                lambda *= nu;
                nu *= 2.0;
                if lambda > LAMBDA_MAX {
                    termination = Termination::Singular;
                    break 'outer;
                }
                continue;
            };
            let cand = problem::apply_step(&state, cfg, &normal.layout, &dc, &df);
            // The first try of an iteration is usually accepted: evaluate it by linearising
            // (its cost comes with it, and the next iteration needs the linearisation);
            // retries after a rejection only need the cost. So does a step predicted to end
            // the run (its decrease below `cost_rtol`): when it does, the linearisation at
            // the final state would go unused.
            let predicted_last = pred < opt.cost_rtol * cost;
            let (new_cost, cand_normal) = if first_try && !predicted_last {
                let nn = problem::linearize(&cand, cfg, meas);
                (nn.cost, Some(nn))
            } else {
                (problem::cost(&cand, cfg, meas), None)
            };
            first_try = false;
            evals += 1;
            if new_cost.is_finite() && new_cost < cost {
                let rho = if pred > 0.0 {
                    (cost - new_cost) / pred
                } else {
                    1.0
                };
                lambda =
                    (lambda * (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3))).max(LAMBDA_MIN);
                nu = 2.0;
                let rel = (cost - new_cost) / cost.max(f64::MIN_POSITIVE);
                state = cand;
                cost = new_cost;
                if let Some(nn) = cand_normal {
                    normal = nn;
                    relinearized = true;
                }
                if rel < opt.cost_rtol {
                    termination = Termination::CostConverged;
                    break 'outer;
                }
                break;
            }
            lambda *= nu;
            nu *= 2.0;
            if lambda > LAMBDA_MAX {
                termination = Termination::NoFurtherDecrease;
                break 'outer;
            }
        }
        if !relinearized {
            normal = problem::linearize(&state, cfg, meas);
        }
        cost = normal.cost;
    }
    (
        state,
        SolveReport {
            iterations,
            cost_evaluations: evals,
            initial_cost,
            final_cost: cost,
            termination,
            final_lambda: lambda,
        },
    )
}
