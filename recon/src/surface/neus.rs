//! NeuS volume rendering of the SDF grid: fused per-ray forward and backward kernels.
//!
//! Points along `o + t d` (unit `d`) come from a coarse march every `step_m`, refined into
//! `refine` sub-steps wherever a coarse section may hold the zero crossing (its end-point SDFs
//! change sign or one of them is within one coarse step of zero): the importance sampling near
//! the surface. Consecutive points `p_k, p_{k+1}` bound section `k`, whose discrete opacity is
//! NeuS's `α_k = max((Φ_s(f_k) - Φ_s(f_{k+1})) / Φ_s(f_k), 0)` with `Φ_s(x) = sigmoid(s x)`,
//! evaluated as `1 - exp(ln Φ_s(f_{k+1}) - ln Φ_s(f_k))` so deep inside the surface (both Φ
//! underflow) it stays exact. Weights `w_k = T_k α_k`, `T_k = Π_{j<k}(1 - α_j)`; outputs
//! colour `Σ w_k c_k + T bg` (`c_k` at `p_k`), depth `Σ w_k t̄_k` (section midpoints), opacity.
//!
//! Backward: `∂L/∂α_k = T_k (g_k - U_k)` with `g_k = ∂L/∂w_k` and the suffix
//! `U_{k-1} = α_k g_k + (1 - α_k) U_k`, `U_last = ∂L/∂(bg share)`, which needs no division by
//! `1 - α`. Then `∂α_k/∂f_k = r s σ(-s f_k)`, `∂α_k/∂f_{k+1} = -r s σ(-s f_{k+1})`,
//! `∂α_k/∂ln s = r s (f_k σ(-s f_k) - f_{k+1} σ(-s f_{k+1}))` with `r = 1 - α_k`.

use crate::field::{Field, ShDegree, COLOUR_OFFSET};
use crate::render::{GradSink, RayGrads, RayOutput};

use super::sdf_field::SdfField;

/// Sampling parameters of one ray.
#[derive(Clone, Copy, Debug)]
pub struct NeusMarch {
    /// Coarse step, metres.
    pub step_m: f32,
    /// Sub-steps of a coarse section near the zero crossing (1 = no refinement).
    pub refine: usize,
    /// Stop once transmittance falls below this (0 = never).
    pub min_transmittance: f32,
    /// Offset of the first coarse point, in steps, [0, 1).
    pub jitter: f32,
    pub bg: [f32; 3],
}

/// One point of a ray; the section it starts is described by `alpha`, `trans`, `rgb`.
#[derive(Clone, Copy, Debug, Default)]
pub struct NeusPoint {
    pub t: f32,
    /// SDF, metres.
    pub f: f32,
    /// Opacity of the section starting here (0 for the last point).
    pub alpha: f32,
    /// Transmittance before the section.
    pub trans: f32,
    /// Colour at the point (computed only where `alpha > 0`).
    pub rgb: [f32; 3],
    /// Midpoint distance of the section.
    pub t_mid: f32,
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `ln sigmoid(x) = -softplus(-x)`, stable for large |x|.
#[inline]
fn ln_sigmoid(x: f32) -> f32 {
    if x < -15.0 {
        x
    } else {
        -(-x).exp().ln_1p()
    }
}

/// Entry/exit of the ray in the field's box.
pub fn box_span(field: &Field, o: [f32; 3], d: [f32; 3]) -> Option<(f32, f32)> {
    let (mut t0, mut t1) = (f32::NEG_INFINITY, f32::INFINITY);
    for k in 0..3 {
        let inv = 1.0 / d[k];
        let a = (field.aabb_min[k] - o[k]) * inv;
        let b = (field.aabb_max[k] - o[k]) * inv;
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t1 > t0.max(0.0)).then_some((t0.max(0.0), t1))
}

#[inline]
fn corners(field: &Field, inv: [f32; 3], p: [f32; 3]) -> ([usize; 8], [f32; 8]) {
    let g = [0, 1, 2].map(|k| (p[k] - field.aabb_min[k]) * inv[k]);
    field.corners(g)
}

#[inline]
fn inv_cell(field: &Field) -> [f32; 3] {
    let c = field.cell_m();
    [1.0 / c[0], 1.0 / c[1], 1.0 / c[2]]
}

#[inline]
fn sdf(field: &Field, inv: [f32; 3], p: [f32; 3]) -> f32 {
    let (b, w) = corners(field, inv, p);
    let mut acc = 0.0;
    for c in 0..8 {
        acc += w[c] * field.data[b[c]];
    }
    acc
}

#[inline]
fn basis(sh: ShDegree, d: [f32; 3]) -> [f32; crate::field::SH_MAX_COEFFS] {
    sh.basis(d)
}

/// The ray's points: the coarse march with refinement near the zero crossing.
fn march_points(
    field: &Field,
    inv: [f32; 3],
    o: [f32; 3],
    d: [f32; 3],
    m: &NeusMarch,
    pts: &mut Vec<NeusPoint>,
) {
    pts.clear();
    let Some((t0, t1)) = box_span(field, o, d) else {
        return;
    };
    let at = |t: f32| {
        sdf(
            field,
            inv,
            [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]],
        )
    };
    let mut t = t0 + m.jitter * m.step_m;
    if t >= t1 {
        return;
    }
    let mut f = at(t);
    pts.push(NeusPoint {
        t,
        f,
        ..Default::default()
    });
    let sub = m.refine.max(1);
    loop {
        let tn = t + m.step_m;
        if tn >= t1 {
            break;
        }
        let fnext = at(tn);
        let near = (f > 0.0) != (fnext > 0.0) || f.abs().min(fnext.abs()) < m.step_m;
        if near && sub > 1 {
            let h = m.step_m / sub as f32;
            for j in 1..sub {
                let tj = t + h * j as f32;
                pts.push(NeusPoint {
                    t: tj,
                    f: at(tj),
                    ..Default::default()
                });
            }
        }
        pts.push(NeusPoint {
            t: tn,
            f: fnext,
            ..Default::default()
        });
        t = tn;
        f = fnext;
    }
}

/// Opacity of a section and `r = 1 - α` (or 1 when α is clamped to 0).
#[inline]
fn section_alpha(s: f32, f0: f32, f1: f32) -> (f32, f32) {
    let lr = ln_sigmoid(s * f1) - ln_sigmoid(s * f0);
    if lr >= 0.0 {
        (0.0, 1.0)
    } else {
        let r = lr.exp();
        (1.0 - r, r)
    }
}

/// Renders one ray, storing its points for [`backward`].
pub fn forward(
    field: &SdfField,
    o: [f32; 3],
    d: [f32; 3],
    m: &NeusMarch,
    pts: &mut Vec<NeusPoint>,
) -> RayOutput {
    let inv = inv_cell(&field.grid);
    march_points(&field.grid, inv, o, d, m, pts);
    forward_points(field, o, d, m, pts)
}

/// The section loop of [`forward`] over given points (their `t` and `f` set).
fn forward_points(
    field: &SdfField,
    o: [f32; 3],
    d: [f32; 3],
    m: &NeusMarch,
    pts: &mut Vec<NeusPoint>,
) -> RayOutput {
    let g = &field.grid;
    let inv = inv_cell(g);
    let s = field.s_per_m();
    let nsh = g.sh.coeffs();
    let bs = basis(g.sh, d);
    let mut trans = 1.0f32;
    let (mut rgb, mut depth) = ([0f32; 3], 0f32);
    let mut used = pts.len();
    for k in 0..pts.len().saturating_sub(1) {
        let (f0, f1) = (pts[k].f, pts[k + 1].f);
        let (alpha, _) = section_alpha(s, f0, f1);
        let t_next = pts[k + 1].t;
        let p = &mut pts[k];
        p.alpha = alpha;
        p.trans = trans;
        p.t_mid = 0.5 * (p.t + t_next);
        if alpha > 0.0 {
            let pos = [o[0] + p.t * d[0], o[1] + p.t * d[1], o[2] + p.t * d[2]];
            let (b, w) = corners(g, inv, pos);
            let w_k = trans * alpha;
            for ch in 0..3 {
                let mut z = 0.0;
                for c in 0..8 {
                    let v = &g.data[b[c] + COLOUR_OFFSET + ch * nsh..];
                    let mut acc = 0.0;
                    for (j, bj) in bs.iter().enumerate().take(nsh) {
                        acc += bj * v[j];
                    }
                    z += w[c] * acc;
                }
                let col = sigmoid(z);
                p.rgb[ch] = col;
                rgb[ch] += w_k * col;
            }
            depth += w_k * p.t_mid;
            trans *= 1.0 - alpha;
            if trans < m.min_transmittance {
                used = k + 2;
                break;
            }
        }
    }
    pts.truncate(used);
    if let Some(last) = pts.last_mut() {
        last.alpha = 0.0;
        last.trans = trans;
    }
    RayOutput {
        rgb: [0, 1, 2].map(|c| rgb[c] + trans * m.bg[c]),
        depth_t: depth,
        opacity: 1.0 - trans,
        mv_rgb: m.bg,
        samples: pts.len() as u32,
    }
}

/// Accumulates the gradient of a ray's loss into `sink` (SDF and colour features) and
/// returns `∂L/∂ln_s`, given the points of its [`forward`] and the loss's sensitivities.
pub fn backward(
    field: &SdfField,
    o: [f32; 3],
    d: [f32; 3],
    m: &NeusMarch,
    pts: &[NeusPoint],
    gr: &RayGrads,
    sink: &mut GradSink,
) -> f32 {
    let n = pts.len();
    if n < 2 {
        return 0.0;
    }
    let g = &field.grid;
    let inv = inv_cell(g);
    let s = field.s_per_m();
    let nsh = g.sh.coeffs();
    let bs = basis(g.sh, d);
    let stride = g.stride;
    // ∂L/∂f per point.
    let mut df = vec![0f32; n];
    let mut d_ln_s = 0f32;
    let mut u = gr.d_rgb[0] * m.bg[0] + gr.d_rgb[1] * m.bg[1] + gr.d_rgb[2] * m.bg[2];
    let mut gv = vec![0f32; stride];
    for k in (0..n - 1).rev() {
        let p = &pts[k];
        let gk = gr.d_rgb[0] * p.rgb[0]
            + gr.d_rgb[1] * p.rgb[1]
            + gr.d_rgb[2] * p.rgb[2]
            + gr.d_depth_t * p.t_mid
            + gr.d_opacity;
        if p.alpha > 0.0 {
            let d_alpha = p.trans * (gk - u);
            let r = 1.0 - p.alpha;
            let (f0, f1) = (p.f, pts[k + 1].f);
            let (q0, q1) = (sigmoid(-s * f0), sigmoid(-s * f1));
            df[k] += d_alpha * r * s * q0;
            df[k + 1] -= d_alpha * r * s * q1;
            d_ln_s += d_alpha * r * s * (f0 * q0 - f1 * q1);
            // Colour of the section.
            let w_k = p.trans * p.alpha;
            gv.iter_mut().for_each(|v| *v = 0.0);
            for ch in 0..3 {
                let c = p.rgb[ch];
                let dz = w_k * gr.d_rgb[ch] * c * (1.0 - c);
                for (j, bj) in bs.iter().enumerate().take(nsh) {
                    gv[COLOUR_OFFSET + ch * nsh + j] = dz * bj;
                }
            }
            let pos = [o[0] + p.t * d[0], o[1] + p.t * d[1], o[2] + p.t * d[2]];
            let (b, w) = corners(g, inv, pos);
            for c in 0..8 {
                let dst = &mut sink.grad[b[c]..b[c] + stride];
                for j in COLOUR_OFFSET..stride {
                    dst[j] += w[c] * gv[j];
                }
                sink.touched[b[c] / stride] = true;
            }
        }
        u = p.alpha * gk + (1.0 - p.alpha) * u;
    }
    for (k, p) in pts.iter().enumerate() {
        if df[k] == 0.0 {
            continue;
        }
        let pos = [o[0] + p.t * d[0], o[1] + p.t * d[1], o[2] + p.t * d[2]];
        let (b, w) = corners(g, inv, pos);
        for c in 0..8 {
            sink.grad[b[c]] += w[c] * df[k];
            sink.touched[b[c] / stride] = true;
        }
    }
    d_ln_s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Aabb;
    use parallax_core::Rng;

    fn random_field(sh: ShDegree, seed: u64) -> SdfField {
        let aabb = Aabb {
            min: [-1.0; 3],
            max: [1.0; 3],
        };
        let mut f = SdfField::sphere(&aabb, [5, 6, 5], 0.4, sh, [0.1, 0.0, -0.1], 0.6, 2.0);
        let mut rng = Rng::new(seed);
        for (i, v) in f.grid.data.iter_mut().enumerate() {
            if i % f.grid.stride == 0 {
                *v += rng.range(-0.15, 0.15) as f32;
            } else {
                *v = rng.range(-1.5, 1.5) as f32;
            }
        }
        f
    }

    fn march() -> NeusMarch {
        NeusMarch {
            step_m: 0.13,
            refine: 3,
            min_transmittance: 0.0,
            jitter: 0.37,
            bg: [0.2, 0.7, 0.4],
        }
    }

    fn ray() -> ([f32; 3], [f32; 3]) {
        let v = [1.0f32, 0.12, -0.07];
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        ([-2.5, -0.1, 0.15], [v[0] / n, v[1] / n, v[2] / n])
    }

    fn loss(f: &SdfField, g: &RayGrads, pts_fixed: &[NeusPoint]) -> f64 {
        // Re-evaluate at the same point positions (the refinement choice is piecewise constant,
        // so its derivative is zero; holding it fixed keeps the differences smooth).
        let (o, d) = ray();
        let out = forward_at(f, o, d, &march(), pts_fixed);
        let mut l = 0.0f64;
        for c in 0..3 {
            l += (g.d_rgb[c] * out.rgb[c]) as f64;
        }
        l + (g.d_depth_t * out.depth_t + g.d_opacity * out.opacity) as f64
    }

    /// Forward over given point positions (tests).
    fn forward_at(
        f: &SdfField,
        o: [f32; 3],
        d: [f32; 3],
        m: &NeusMarch,
        at: &[NeusPoint],
    ) -> RayOutput {
        let inv = inv_cell(&f.grid);
        let mut pts: Vec<NeusPoint> = at
            .iter()
            .map(|p| NeusPoint {
                t: p.t,
                f: sdf(
                    &f.grid,
                    inv,
                    [o[0] + p.t * d[0], o[1] + p.t * d[1], o[2] + p.t * d[2]],
                ),
                ..Default::default()
            })
            .collect();
        forward_points(f, o, d, m, &mut pts)
    }

    /// Analytic vs Richardson-extrapolated central differences, as the radiance field's tests.
    const GRAD_REL_TOL: f64 = 1e-3;
    /// Gradients below this share of the largest are dominated by f32 rounding.
    const SMALL_GRAD_SHARE: f64 = 0.05;
    /// A ray through a 5x6x5 grid touches a few dozen vertices; at least this many carry a
    /// gradient above the floor.
    const MIN_CHECKED: usize = 4;

    fn check(sh: ShDegree, g: RayGrads, seed: u64) {
        let mut f = random_field(sh, seed);
        let (o, d) = ray();
        let m = march();
        let mut pts = Vec::new();
        forward(&f, o, d, &m, &mut pts);
        let opaque = pts.iter().filter(|p| p.alpha > 0.0).count();
        assert!(opaque > 3, "only {opaque} sections with opacity");
        let fixed = pts.clone();
        let mut sink = GradSink::new(&f.grid);
        let dls = backward(&f, o, d, &m, &pts, &g, &mut sink);
        let max_g = sink.grad.iter().fold(0f32, |a, b| a.max(b.abs())) as f64;
        assert!(max_g > 0.0, "no gradient");
        let mut checked = 0;
        for i in 0..f.grid.data.len() {
            let a = sink.grad[i] as f64;
            if a.abs() < SMALL_GRAD_SHARE * max_g {
                continue;
            }
            let x0 = f.grid.data[i];
            let h0 = if i % f.grid.stride == 0 { 0.02 } else { 0.1 };
            let mut fd = |h: f32| {
                f.grid.data[i] = x0 + h;
                let lp = loss(&f, &g, &fixed);
                f.grid.data[i] = x0 - h;
                let lm = loss(&f, &g, &fixed);
                f.grid.data[i] = x0;
                (lp - lm) / (2.0 * h as f64)
            };
            let (d1, d2) = (fd(h0), fd(0.5 * h0));
            let num = (4.0 * d2 - d1) / 3.0;
            let rel = (a - num).abs() / a.abs().max(num.abs());
            assert!(
                rel < GRAD_REL_TOL,
                "{sh:?} param {i} (ch {}): analytic {a:e} numeric {num:e} rel {rel:e}",
                i % f.grid.stride
            );
            checked += 1;
        }
        assert!(checked >= MIN_CHECKED, "only {checked} parameters checked");
        // Sharpness.
        let l0 = f.ln_s;
        let mut fd = |h: f32| {
            f.ln_s = l0 + h;
            let lp = loss(&f, &g, &fixed);
            f.ln_s = l0 - h;
            let lm = loss(&f, &g, &fixed);
            f.ln_s = l0;
            (lp - lm) / (2.0 * h as f64)
        };
        let num = (4.0 * fd(0.02) - fd(0.04)) / 3.0;
        let rel = (dls as f64 - num).abs() / (dls as f64).abs().max(num.abs());
        assert!(rel < GRAD_REL_TOL, "ln_s: analytic {dls:e} numeric {num:e}");
    }

    #[test]
    fn gradients_match_finite_differences() {
        let g = RayGrads {
            d_rgb: [0.7, -1.1, 0.4],
            d_depth_t: 0.3,
            d_opacity: -0.5,
            ..Default::default()
        };
        check(ShDegree::Zero, g, 1);
        check(ShDegree::One, g, 2);
        let g = RayGrads {
            d_depth_t: 1.0,
            ..Default::default()
        };
        check(ShDegree::Zero, g, 3);
    }

    /// Section length of the plane test, metres: weights are compared per section.
    const PLANE_STEP_M: f32 = 0.01;

    #[test]
    fn weights_peak_at_the_zero_crossing_of_a_plane() {
        // SDF of the plane x = x0, seen along rays at several angles: the largest weight sits
        // in the section that contains the crossing, and the expected depth is within a
        // section of it (NeuS's unbiasedness to first order).
        let aabb = Aabb {
            min: [-1.0; 3],
            max: [1.0; 3],
        };
        for &(x0, s_vox, angle_deg) in
            &[(0.13f32, 1.0, 0.0f32), (-0.2, 3.0, 40.0), (0.31, 2.0, 60.0)]
        {
            let mut f = SdfField::sphere(&aabb, [21; 3], 0.1, ShDegree::Zero, [0.0; 3], 1.0, s_vox);
            let cell = f.grid.cell_m();
            for z in 0..21 {
                for y in 0..21 {
                    for x in 0..21 {
                        let px = f.grid.aabb_min[0] + x as f32 * cell[0];
                        f.grid.data[((z * 21 + y) * 21 + x) * f.grid.stride] = x0 - px;
                    }
                }
            }
            // Inside is x > x0 (negative SDF): rays travel along +x.
            let a = angle_deg.to_radians();
            let d = [a.cos(), a.sin(), 0.0];
            let o = [x0 - 1.5 * d[0], -1.5 * d[1], 0.05];
            let m = NeusMarch {
                step_m: PLANE_STEP_M,
                refine: 1,
                min_transmittance: 0.0,
                jitter: 0.5,
                bg: [1.0; 3],
            };
            let mut pts = Vec::new();
            let out = forward(&f, o, d, &m, &mut pts);
            let t_cross = (x0 - o[0]) / d[0];
            let (kmax, _) = pts
                .iter()
                .enumerate()
                .map(|(k, p)| (k, p.trans * p.alpha))
                .fold((0, -1.0), |b, (k, w)| if w > b.1 { (k, w) } else { b });
            let (ta, tb) = (pts[kmax].t, pts[kmax + 1].t);
            assert!(
                ta <= t_cross + 1e-4 && t_cross <= tb + 1e-4,
                "x0 {x0} s {s_vox} angle {angle_deg}: peak section [{ta}, {tb}] misses {t_cross}"
            );
            let depth = out.depth_t / out.opacity;
            assert!(
                (depth - t_cross).abs() < PLANE_STEP_M,
                "x0 {x0} s {s_vox} angle {angle_deg}: depth {depth} vs {t_cross}"
            );
        }
    }
}
