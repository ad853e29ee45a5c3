//! mrcal's `LENSMODEL_SPLINED_STEREOGRAPHIC_order=…_Nx=…_Ny=…_fov_x_deg=…`: a stereographic
//! projection corrected by two B-spline surfaces.
//!
//! Parameters (mrcal's order): `fx, fy, cx, cy`, then `Nx·Ny` control points of two values
//! each, row-major with x fastest: the value at `4 + 2·(iy·Nx + ix) + c` is knot
//! `(ix, iy)`'s correction of component `c` (0 = x, 1 = y). With `u = 2 p_xy / (|p| + z)`
//! (image radius `2 tan(θ/2)`, the [stereographic](super::stereographic) plane) and `Δu(u)`
//! the splined correction,
//!
//! ```text
//! q = f ⊙ (u + Δu(u)) + c
//! ```
//!
//! **Knots.** Evenly spaced in `u`, the same spacing in x and y, centred on `u = 0`: knot `i`
//! sits at `u = (i − (N − 1)/2) / segments_per_u` with
//! `segments_per_u = (Nx − 1 − margin) / (2 u_edge)`, `u_edge = 2 tan(fov_x/4)` (the
//! horizontal half field in `u`), `margin = order − 1` (cubic splines need one whole interval
//! beyond the edge, quadratic ones half of one on each side). The vertical extent follows from
//! `Ny` at the same spacing (mrcal has no `fov_y`).
//!
//! **Patches.** Cubic (`order=3`, C²): the patch is the knot interval `[i0, i0+1)` holding
//! `ix = u·segments_per_u + (Nx−1)/2`, with control points `i0−1 … i0+2` and the uniform cubic
//! B-spline basis at `t = ix − i0`. Quadratic (`order=2`, C¹): `i0` is the nearest knot,
//! control points `i0−1 … i0+1`, `t = ix − i0 ∈ [−½, ½)`. Outside the knot domain mrcal clamps
//! `i0` to the nearest valid patch (`[1, N−3]` cubic, `[1, N−2]` quadratic) and evaluates its
//! polynomial there: continuous, quickly aphysical. We do the same, so projections agree with
//! mrcal's everywhere; [`Config::in_domain`] says whether a `u` lies inside the knots.
//!
//! **Valid region.** As STEREOGRAPHIC: every direction with θ < π. The spline need not be
//! monotonic (mrcal's docs say so too); the solver keeps it near 0 where no data is by
//! [`regularization`](crate::problem) of the control values.

use super::{LensError, Projection, MAX_PARAMS};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

/// mrcal's family name (without its configuration).
pub const FAMILY: &str = "LENSMODEL_SPLINED_STEREOGRAPHIC";

/// Control points of one patch per axis, at most (cubic: 4).
pub const MAX_RUN: usize = 4;

/// Knots per axis, at most. mrcal's own largest recommended grid is 30×20; 200 keeps the
/// parameter vector (4 + 2·200²) and the solver's dense camera block bounded.
pub const MAX_KNOTS: u16 = 200;

/// Newton iterations of the unprojection; the correction is smooth and small against the
/// identity where data was, so convergence takes a handful.
pub const UNPROJECT_MAX_ITERS: usize = 50;

/// Convergence of the unprojection in `u` (focal units): 1e-13·f is far below 1e-9 px.
pub const UNPROJECT_TOL_U: f64 = 1e-13;

/// The model's configuration (not optimised): spline order, knot grid, horizontal field.
/// Field types follow mrcal's (`uint16_t`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Config {
    /// 2 (quadratic) or 3 (cubic).
    pub order: u16,
    /// Knots across.
    pub nx: u16,
    /// Knots down.
    pub ny: u16,
    /// Horizontal field the knots span, degrees.
    pub fov_x_deg: u16,
}

impl Config {
    /// Checks what mrcal asserts (order 2 or 3; at least `order + 1` knots per axis) plus a
    /// field in (0°, 360°) and at most [`MAX_KNOTS`] knots per axis.
    pub fn new(order: u16, nx: u16, ny: u16, fov_x_deg: u16) -> Result<Config, String> {
        if order != 2 && order != 3 {
            return Err(format!("order={order}: only 2 and 3 are supported"));
        }
        let min = order + 1;
        if nx < min || ny < min {
            return Err(format!(
                "Nx={nx} Ny={ny}: order {order} needs at least {min} knots per axis"
            ));
        }
        if nx > MAX_KNOTS || ny > MAX_KNOTS {
            return Err(format!(
                "Nx={nx} Ny={ny}: at most {MAX_KNOTS} knots per axis"
            ));
        }
        if fov_x_deg == 0 || fov_x_deg >= 360 {
            return Err(format!("fov_x_deg={fov_x_deg}: must be in (0, 360)"));
        }
        Ok(Config {
            order,
            nx,
            ny,
            fov_x_deg,
        })
    }

    /// Parses the configuration part of mrcal's name, `_order=3_Nx=16_Ny=12_fov_x_deg=120`
    /// (keys in this order, as mrcal's scanner requires).
    pub fn parse(cfg: &str) -> Result<Config, String> {
        let mut vals = [0u16; 4];
        let mut rest = cfg;
        for (i, key) in ["_order=", "_Nx=", "_Ny=", "_fov_x_deg="]
            .iter()
            .enumerate()
        {
            let r = rest
                .strip_prefix(key)
                .ok_or_else(|| format!("expected `{key}` at `{rest}`"))?;
            let end = r.find('_').unwrap_or(r.len());
            vals[i] = r[..end]
                .parse()
                .map_err(|_| format!("`{key}` wants an integer 0..65535, got `{}`", &r[..end]))?;
            rest = &r[end..];
        }
        if !rest.is_empty() {
            return Err(format!("unexpected `{rest}` after the configuration"));
        }
        Config::new(vals[0], vals[1], vals[2], vals[3])
    }

    /// mrcal's full name, `LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120`.
    pub fn name(&self) -> String {
        format!(
            "{FAMILY}_order={}_Nx={}_Ny={}_fov_x_deg={}",
            self.order, self.nx, self.ny, self.fov_x_deg
        )
    }

    /// Number of parameters: the core and two values per knot.
    pub fn num_params(&self) -> usize {
        4 + 2 * self.nx as usize * self.ny as usize
    }

    /// Control points per axis of one patch (`order + 1`).
    pub fn run(&self) -> usize {
        self.order as usize + 1
    }

    /// Knot spacing reciprocal: knots per unit of `u`.
    pub fn segments_per_u(&self) -> f64 {
        let margin = f64::from(self.order - 1);
        let th_edge_x = 0.5 * f64::from(self.fov_x_deg).to_radians();
        let u_edge_x = 2.0 * (0.5 * th_edge_x).tan();
        (f64::from(self.nx) - 1.0 - margin) / (2.0 * u_edge_x)
    }

    /// Knot positions in `u` (as mrcal's `knots_for_splined_models`): x then y.
    pub fn knots(&self) -> (Vec<f64>, Vec<f64>) {
        let s = self.segments_per_u();
        let axis = |n: u16| {
            (0..n)
                .map(|i| (f64::from(i) - 0.5 * (f64::from(n) - 1.0)) / s)
                .collect()
        };
        (axis(self.nx), axis(self.ny))
    }

    /// Half-widths `(x, y)` in `u` of the region where the spline is defined by its own
    /// patches (no extrapolation): `u_edge_x` horizontally and the same spacing vertically.
    pub fn domain_half_width_u(&self) -> [f64; 2] {
        let s = self.segments_per_u();
        let margin = f64::from(self.order - 1);
        [
            0.5 * (f64::from(self.nx) - 1.0 - margin) / s,
            0.5 * (f64::from(self.ny) - 1.0 - margin) / s,
        ]
    }

    /// True when `u` lies inside the spline's own domain (see the module docs).
    pub fn in_domain(&self, u: [f64; 2]) -> bool {
        let h = self.domain_half_width_u();
        u[0].abs() <= h[0] && u[1].abs() <= h[1]
    }

    /// Knot `(ix, iy)` of the patch holding `u` together with the local coordinates in the
    /// patch: `(first knot x, first knot y, tx, ty)` (mrcal's clamping).
    #[inline]
    fn patch(&self, u: [f64; 2]) -> (usize, usize, f64, f64) {
        let s = self.segments_per_u();
        let fx = u[0] * s + 0.5 * (f64::from(self.nx) - 1.0);
        let fy = u[1] * s + 0.5 * (f64::from(self.ny) - 1.0);
        let (half, hi_off) = if self.order == 3 { (0.0, 3) } else { (0.5, 2) };
        // Clamp in floating point first: mrcal truncates to int after the same rounding;
        // both give the same knot for every finite input (its lowest clamp is 1).
        let clamp = |f: f64, n: u16| -> f64 {
            let hi = f64::from(n) - f64::from(hi_off);
            (f + half).floor().clamp(1.0, hi)
        };
        let i0x = clamp(fx, self.nx);
        let i0y = clamp(fy, self.ny);
        (i0x as usize - 1, i0y as usize - 1, fx - i0x, fy - i0y)
    }

    /// Interned full name (see [`intern`]).
    pub fn interned_name(&self) -> &'static str {
        intern(*self).0
    }

    /// Interned parameter names: `fx fy cx cy`, then `dux(ix,iy) duy(ix,iy)` per knot.
    pub fn interned_param_names(&self) -> &'static [&'static str] {
        intern(*self).1
    }
}

/// Names of configured models as `&'static str`, so every report field and error that holds
/// a model name keeps its type. Each distinct configuration is built and leaked once per
/// process (a few KiB for the largest grid); a process sees a handful of configurations.
fn intern(cfg: Config) -> (&'static str, &'static [&'static str]) {
    type Table = HashMap<Config, (&'static str, &'static [&'static str])>;
    static TABLE: OnceLock<Mutex<Table>> = OnceLock::new();
    let table = TABLE.get_or_init(|| Mutex::new(HashMap::new()));
    let mut t = match table.lock() {
        Ok(t) => t,
        // A panic while holding the lock cannot leave a half-written entry (insert is the
        // last step), so the table is still consistent.
        Err(poisoned) => poisoned.into_inner(),
    };
    *t.entry(cfg).or_insert_with(|| {
        let name: &'static str = Box::leak(cfg.name().into_boxed_str());
        let mut names: Vec<&'static str> = vec!["fx", "fy", "cx", "cy"];
        for iy in 0..cfg.ny {
            for ix in 0..cfg.nx {
                for c in ["dux", "duy"] {
                    names.push(Box::leak(format!("{c}({ix},{iy})").into_boxed_str()));
                }
            }
        }
        (name, Box::leak(names.into_boxed_slice()))
    })
}

/// Parses a name that starts with `LENSMODEL_SPLINED_STEREOGRAPHIC` (prefix case-insensitive,
/// the configuration as mrcal writes it). `Ok(None)` when the name is another family.
pub(super) fn parse_name(name: &str) -> Result<Option<Config>, LensError> {
    let t = name.trim();
    let bare_family = &FAMILY["LENSMODEL_".len()..];
    let upper = t.to_ascii_uppercase();
    let rest = if upper.starts_with(FAMILY) {
        &t[FAMILY.len()..]
    } else if upper.starts_with(bare_family) {
        &t[bare_family.len()..]
    } else {
        return Ok(None);
    };
    Config::parse(rest)
        .map(Some)
        .map_err(|why| LensError::BadConfig {
            name: name.to_string(),
            why,
        })
}

/// Uniform B-spline basis of one axis at local coordinate `t` (see the module docs) and its
/// derivative in `t`; entries past `order + 1` are zero.
#[inline(always)]
fn basis(order: u16, t: f64) -> ([f64; MAX_RUN], [f64; MAX_RUN]) {
    if order == 3 {
        let (t2, t3) = (t * t, t * t * t);
        let s = 1.0 - t;
        (
            [
                s * s * s / 6.0,
                (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
                (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
                t3 / 6.0,
            ],
            [
                -0.5 * s * s,
                1.5 * t2 - 2.0 * t,
                -1.5 * t2 + t + 0.5,
                0.5 * t2,
            ],
        )
    } else {
        let (a, b) = (0.5 - t, 0.5 + t);
        (
            [0.5 * a * a, 0.75 - t * t, 0.5 * b * b, 0.0],
            [-a, -2.0 * t, b, 0.0],
        )
    }
}

/// The spline correction at `u`: `Δu`, `∂Δu/∂u` (row per component, column per `u` axis),
/// the patch's first parameter index and the per-control-point weights (row-major, `jy`
/// then `jx`).
struct Sample {
    du: [f64; 2],
    ddu_du: [[f64; 2]; 2],
    first: usize,
    w: [[f64; MAX_RUN]; MAX_RUN],
}

#[inline(always)]
fn sample(cfg: &Config, params: &[f64], u: [f64; 2]) -> Sample {
    let (kx, ky, tx, ty) = cfg.patch(u);
    let (bx, dbx) = basis(cfg.order, tx);
    let (by, dby) = basis(cfg.order, ty);
    let run = cfg.run();
    let stride = 2 * cfg.nx as usize;
    let first = 4 + 2 * (ky * cfg.nx as usize + kx);
    let mut du = [0.0; 2];
    let mut d_dtx = [0.0; 2];
    let mut d_dty = [0.0; 2];
    let mut w = [[0.0; MAX_RUN]; MAX_RUN];
    for jy in 0..run {
        let row = first + jy * stride;
        for jx in 0..run {
            let c = [params[row + 2 * jx], params[row + 2 * jx + 1]];
            w[jy][jx] = by[jy] * bx[jx];
            let (wx, wy) = (by[jy] * dbx[jx], dby[jy] * bx[jx]);
            for k in 0..2 {
                du[k] += w[jy][jx] * c[k];
                d_dtx[k] += wx * c[k];
                d_dty[k] += wy * c[k];
            }
        }
    }
    let s = cfg.segments_per_u();
    Sample {
        du,
        ddu_du: [[d_dtx[0] * s, d_dty[0] * s], [d_dtx[1] * s, d_dty[1] * s]],
        first,
        w,
    }
}

/// `|p| + z` without cancellation when z < 0 (as STEREOGRAPHIC).
#[inline(always)]
fn denom(rho2: f64, z: f64, n: f64) -> f64 {
    if z >= 0.0 {
        n + z
    } else {
        rho2 / (n - z)
    }
}

/// The stereographic plane point `u` of `p` and `∂u/∂p`; `None` on the backward axis or for
/// non-finite input.
#[inline(always)]
fn stereo_u(p: [f64; 3]) -> Option<([f64; 2], [[f64; 3]; 2])> {
    let [x, y, z] = p;
    if !x.is_finite() || !y.is_finite() || !z.is_finite() {
        return None;
    }
    let rho2 = x * x + y * y;
    let n = (rho2 + z * z).sqrt();
    if !(n > 0.0) || !n.is_finite() {
        return None;
    }
    let d = denom(rho2, z, n);
    if !(d > 0.0) {
        return None;
    }
    let id = 1.0 / d;
    let u = [2.0 * x * id, 2.0 * y * id];
    if !u[0].is_finite() || !u[1].is_finite() {
        return None;
    }
    // dD/dp = (x/n, y/n, D/n); d(2x/D)/dp = 2 e_x / D − (2x/D²) dD/dp.
    let inn = 1.0 / n;
    let (ddx, ddy, ddz) = (x * inn, y * inn, d * inn);
    let (ga, gb) = (u[0] * id, u[1] * id);
    let du_dp = [
        [2.0 * id - ga * ddx, -ga * ddy, -ga * ddz],
        [-gb * ddx, 2.0 * id - gb * ddy, -gb * ddz],
    ];
    Some((u, du_dp))
}

/// Projection only.
#[inline]
pub(super) fn project(cfg: &Config, params: &[f64], p: [f64; 3]) -> Option<[f64; 2]> {
    let (u, _) = stereo_u(p)?;
    let s = sample(cfg, params, u);
    let q = [
        params[0] * (u[0] + s.du[0]) + params[2],
        params[1] * (u[1] + s.du[1]) + params[3],
    ];
    (q[0].is_finite() && q[1].is_finite()).then_some(q)
}

/// A projection with the Jacobian w.r.t. the control values in sparse form: each control
/// point of the patch moves only its own component, `∂q_x/∂(dux at knot) = fx·w`,
/// `∂q_y/∂(duy at knot) = fy·w`.
#[derive(Clone, Copy, Debug)]
pub struct SplinedProjection {
    /// Pixel, `dq/dp`, and the core columns `fx fy cx cy` in `dq_dparams[..][..4]` (the rest
    /// zero).
    pub proj: Projection,
    /// Parameter index of the patch's first control point's x value.
    pub first: usize,
    /// Parameter-index step between rows of the patch (`2·Nx`).
    pub stride: usize,
    /// Control points per axis (`order + 1`).
    pub run: usize,
    /// Basis weights, `w[jy][jx]`.
    pub w: [[f64; MAX_RUN]; MAX_RUN],
}

impl SplinedProjection {
    /// Every non-zero intrinsics column: `(parameter index, [∂q_x, ∂q_y])`.
    pub fn intrinsic_columns(
        &self,
        fx: f64,
        fy: f64,
    ) -> impl Iterator<Item = (usize, [f64; 2])> + '_ {
        let core =
            (0..4).map(move |i| (i, [self.proj.dq_dparams[0][i], self.proj.dq_dparams[1][i]]));
        let ctrl = (0..self.run).flat_map(move |jy| {
            (0..self.run).flat_map(move |jx| {
                let i = self.first + jy * self.stride + 2 * jx;
                let w = self.w[jy][jx];
                [(i, [fx * w, 0.0]), (i + 1, [0.0, fy * w])]
            })
        });
        core.chain(ctrl)
    }
}

/// Projection with Jacobians.
#[inline]
pub(super) fn project_jac(cfg: &Config, params: &[f64], p: [f64; 3]) -> Option<SplinedProjection> {
    let (u, du_dp) = stereo_u(p)?;
    let s = sample(cfg, params, u);
    let (fx, fy) = (params[0], params[1]);
    let g = [u[0] + s.du[0], u[1] + s.du[1]];
    let q = [fx * g[0] + params[2], fy * g[1] + params[3]];
    if !q[0].is_finite() || !q[1].is_finite() {
        return None;
    }
    // dg/dp = (I + dΔu/du) du/dp.
    let a = [
        [1.0 + s.ddu_du[0][0], s.ddu_du[0][1]],
        [s.ddu_du[1][0], 1.0 + s.ddu_du[1][1]],
    ];
    let mut dq_dp = [[0.0; 3]; 2];
    for (r, f) in [(0, fx), (1, fy)] {
        for k in 0..3 {
            dq_dp[r][k] = f * (a[r][0] * du_dp[0][k] + a[r][1] * du_dp[1][k]);
        }
    }
    let mut dq_dparams = [[0.0; MAX_PARAMS]; 2];
    dq_dparams[0][0] = g[0];
    dq_dparams[0][2] = 1.0;
    dq_dparams[1][1] = g[1];
    dq_dparams[1][3] = 1.0;
    Some(SplinedProjection {
        proj: Projection {
            q,
            dq_dp,
            dq_dparams,
        },
        first: s.first,
        stride: 2 * cfg.nx as usize,
        run: cfg.run(),
        w: s.w,
    })
}

/// Solves `u + Δu(u) = (q − c)/f` by Newton's method from the stereographic inverse, then
/// unprojects `u` stereographically. `None` when the iteration does not converge within
/// [`UNPROJECT_MAX_ITERS`] to [`UNPROJECT_TOL_U`] or the correction's Jacobian is singular.
pub(super) fn unproject(cfg: &Config, params: &[f64], q: [f64; 2]) -> Option<[f64; 3]> {
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    if fx == 0.0 || fy == 0.0 {
        return None;
    }
    let target = [(q[0] - cx) / fx, (q[1] - cy) / fy];
    if !target[0].is_finite() || !target[1].is_finite() {
        return None;
    }
    let mut u = target;
    let mut converged = false;
    for _ in 0..UNPROJECT_MAX_ITERS {
        let s = sample(cfg, params, u);
        let r = [u[0] + s.du[0] - target[0], u[1] + s.du[1] - target[1]];
        let a = [
            [1.0 + s.ddu_du[0][0], s.ddu_du[0][1]],
            [s.ddu_du[1][0], 1.0 + s.ddu_du[1][1]],
        ];
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        if !(det.abs() > 0.0) || !det.is_finite() {
            return None;
        }
        let step = [
            (a[1][1] * r[0] - a[0][1] * r[1]) / det,
            (a[0][0] * r[1] - a[1][0] * r[0]) / det,
        ];
        u = [u[0] - step[0], u[1] - step[1]];
        if !u[0].is_finite() || !u[1].is_finite() {
            return None;
        }
        if step[0].abs().max(step[1].abs()) <= UNPROJECT_TOL_U * (1.0 + u[0].abs().max(u[1].abs()))
        {
            converged = true;
            break;
        }
    }
    if !converged {
        return None;
    }
    // Stereographic inverse of u: (u, 1 − |u|²/4) / (1 + |u|²/4), normalised.
    let s2 = 0.25 * (u[0] * u[0] + u[1] * u[1]);
    let inv = 1.0 / (1.0 + s2);
    let ray = [u[0] * inv, u[1] * inv, (1.0 - s2) * inv];
    let n = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
    (n > 0.0 && n.is_finite()).then(|| [ray[0] / n, ray[1] / n, ray[2] / n])
}

/// Control values whose correction makes the splined model approximate a radial profile
/// `radius(θ)` (image radius in focal units, e.g. KB4's `θ_d`): the target at each knot is
/// the radial difference `radius(θ(u)) − |u|` along `u/|u|`. B-splines do not interpolate
/// their control points, so one correction pass on the knot lattice (`c = 2t − B t`, `B` the
/// basis' value stencil at a knot) makes the spline's values at the knots match the targets
/// to second order for smooth targets. A seed for the solver, not a fit: knots whose θ is
/// past `theta_max_rad` get the value at `theta_max_rad` (bounded outside the data).
pub fn fit_radial(cfg: &Config, radius: impl Fn(f64) -> f64, theta_max_rad: f64) -> Vec<f64> {
    let (kx, ky) = cfg.knots();
    let target = |ux: f64, uy: f64| -> [f64; 2] {
        let m = ux.hypot(uy);
        if !(m > 0.0) {
            return [0.0, 0.0];
        }
        let theta = (2.0 * (0.5 * m).atan()).min(theta_max_rad);
        let m_used = 2.0 * (0.5 * theta).tan();
        let d = radius(theta) - m_used;
        if !d.is_finite() {
            return [0.0, 0.0];
        }
        [d * ux / m, d * uy / m]
    };
    let (nx, ny) = (cfg.nx as usize, cfg.ny as usize);
    let mut t = vec![[0.0; 2]; nx * ny];
    for iy in 0..ny {
        for ix in 0..nx {
            t[iy * nx + ix] = target(kx[ix], ky[iy]);
        }
    }
    // Uniform B-spline value at a knot: cubic (1, 4, 1)/6 per axis, quadratic (1, 6, 1)/8 at
    // mid-knot points; one correction c = t + (t − B t) brings it to second order.
    let stencil: [f64; 3] = if cfg.order == 3 {
        [1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0]
    } else {
        [1.0 / 8.0, 6.0 / 8.0, 1.0 / 8.0]
    };
    let at = |v: &[[f64; 2]], ix: isize, iy: isize| -> [f64; 2] {
        let cx = ix.clamp(0, nx as isize - 1) as usize;
        let cy = iy.clamp(0, ny as isize - 1) as usize;
        v[cy * nx + cx]
    };
    let mut params = vec![0.0; 2 * nx * ny];
    for iy in 0..ny {
        for ix in 0..nx {
            let mut b = [0.0; 2];
            for (dy, wy) in stencil.iter().enumerate() {
                for (dx, wx) in stencil.iter().enumerate() {
                    let v = at(
                        &t,
                        ix as isize + dx as isize - 1,
                        iy as isize + dy as isize - 1,
                    );
                    b[0] += wy * wx * v[0];
                    b[1] += wy * wx * v[1];
                }
            }
            let k = iy * nx + ix;
            params[2 * k] = 2.0 * t[k][0] - b[0];
            params[2 * k + 1] = 2.0 * t[k][1] - b[1];
        }
    }
    params
}
