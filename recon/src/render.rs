//! Fused per-ray volume-rendering kernels (hand-written forward and backward; no autodiff).
//!
//! Along a ray `o + t d` (unit `d`) the kernel takes samples every `step_m` inside the field's
//! box, skipping cells the occupancy grid marks empty. Sample i has optical thickness
//! `τ_i = σ_i δ` (δ = step in final voxels), opacity `α_i = 1 - e^{-τ_i}`, transmittance
//! `T_i = Π_{j<i} (1 - α_j)` and weight `w_i = T_i α_i`. Outputs:
//! colour `C = Σ w_i c_i + T_N bg`, depth along the ray `D = Σ w_i t_i`, opacity `A = 1 - T_N`,
//! MV colour `C_mv = Σ w_i m_i + T_N bg` (its gradient does not reach density), and the
//! Mip-NeRF 360 distortion loss `L_d = Σ_ij w_i w_j |s_i - s_j| + ⅓ Σ w_i² δs` (s = t / norm).
//!
//! Backward: any loss `L(w)` whose per-sample sensitivity is `g_i = ∂L/∂w_i` has
//! `∂L/∂σ_i = δ (T_{i+1} g_i - Σ_{k>i} w_k g_k - T_N ∂L/∂(T_N))`, which the kernel evaluates
//! with one prefix sum; colour and density gradients are then scattered to the 8 corners.
//!
//! No `mul_add`: without `target-cpu` FMA support it lowers to a libm call. Build with
//! `RUSTFLAGS="-C target-cpu=native"` to let LLVM vectorise the gathers (faster, same results
//! up to rounding).

use crate::field::{Field, Occupancy, ShDegree, COLOUR_OFFSET};

/// Sampling parameters of one ray.
#[derive(Clone, Copy, Debug)]
pub struct March {
    /// Distance between samples, metres.
    pub step_m: f32,
    /// Samples start at least this far from the origin.
    pub near_m: f32,
    /// Stop marching once transmittance falls below this (0 = never).
    pub min_transmittance: f32,
    /// Offset of the first sample in steps, [0, 1) (random in training, 0.5 at evaluation).
    pub jitter: f32,
    /// Background colour behind the field.
    pub bg: [f32; 3],
    /// Distance that normalises `t` in the distortion loss (scene diagonal).
    pub dist_norm_m: f32,
}

/// One stored sample (forward results reused by the backward pass).
#[derive(Clone, Copy, Debug, Default)]
pub struct Sample {
    pub t: f32,
    pub alpha: f32,
    /// Transmittance before this sample.
    pub trans: f32,
    /// `dσ/draw` = sigmoid(raw + shift).
    pub dsigma: f32,
    pub rgb: [f32; 3],
    pub mv: [f32; 3],
    /// Scratch: `∂L/∂w` of this sample.
    g: f32,
}

/// What a ray renders.
#[derive(Clone, Copy, Debug, Default)]
pub struct RayOutput {
    pub rgb: [f32; 3],
    /// Expected distance along the ray, metres (background contributes 0).
    pub depth_t: f32,
    pub opacity: f32,
    pub mv_rgb: [f32; 3],
    pub samples: u32,
}

/// Sensitivities of the loss to a ray's outputs.
#[derive(Clone, Copy, Debug, Default)]
pub struct RayGrads {
    pub d_rgb: [f32; 3],
    pub d_depth_t: f32,
    pub d_opacity: f32,
    pub d_mv: [f32; 3],
    /// Weight of the distortion loss for this ray (0 = off).
    pub lambda_dist: f32,
}

/// Per-thread gradient accumulator over the whole grid.
#[derive(Clone, Debug)]
pub struct GradSink {
    pub grad: Vec<f32>,
    /// One flag per vertex that received gradient since the last reset.
    pub touched: Vec<bool>,
}

impl GradSink {
    pub fn new(field: &Field) -> Self {
        GradSink {
            grad: vec![0.0; field.data.len()],
            touched: vec![false; field.vertices()],
        }
    }
}

#[inline]
fn softplus(x: f32) -> f32 {
    // Above 15, ln(1 + e^x) = x to f32 precision.
    if x > 15.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Entry/exit of the ray in the field's box.
#[inline]
fn box_span(field: &Field, o: [f32; 3], d: [f32; 3]) -> Option<(f32, f32)> {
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

/// Basis values of the view direction.
#[inline]
fn sh_basis(sh: ShDegree, d: [f32; 3]) -> [f32; crate::field::SH_MAX_COEFFS] {
    sh.basis(d)
}

/// Grid coordinate, cell index and corner offsets/weights of a sample.
struct Locate {
    base: [usize; 8],
    w: [f32; 8],
    cell: usize,
    /// The cell's index per axis.
    i0: [usize; 3],
}

#[inline]
fn locate(field: &Field, inv_cell: [f32; 3], p: [f32; 3]) -> Locate {
    let mut i0 = [0usize; 3];
    let mut f = [0f32; 3];
    for k in 0..3 {
        let hi = (field.res[k] - 1) as f32;
        let g = ((p[k] - field.aabb_min[k]) * inv_cell[k]).clamp(0.0, hi);
        let fl = (g as usize).min(field.res[k] - 2);
        i0[k] = fl;
        f[k] = g - fl as f32;
    }
    let s = field.stride;
    let sy = field.res[0] * s;
    let sz = field.res[1] * sy;
    let b = i0[0] * s + i0[1] * sy + i0[2] * sz;
    let (fx, fy, fz) = (f[0], f[1], f[2]);
    let (gx, gy, gz) = (1.0 - fx, 1.0 - fy, 1.0 - fz);
    Locate {
        base: [
            b,
            b + s,
            b + sy,
            b + sy + s,
            b + sz,
            b + sz + s,
            b + sz + sy,
            b + sz + sy + s,
        ],
        w: [
            gx * gy * gz,
            fx * gy * gz,
            gx * fy * gz,
            fx * fy * gz,
            gx * gy * fz,
            fx * gy * fz,
            gx * fy * fz,
            fx * fy * fz,
        ],
        cell: i0[0] + (field.res[0] - 1) * (i0[1] + (field.res[1] - 1) * i0[2]),
        i0,
    }
}

#[inline]
fn inv_cell(field: &Field) -> [f32; 3] {
    let c = field.cell_m();
    [1.0 / c[0], 1.0 / c[1], 1.0 / c[2]]
}

/// `SKIP`: jump over empty cells and blocks (see [`Occupancy::empty_until`]); without it every
/// sample position is tested (the reference the skipping is checked against).
fn forward_impl<const S: usize, const SKIP: bool>(
    field: &Field,
    occ: Option<&Occupancy>,
    o: [f32; 3],
    d: [f32; 3],
    m: &March,
    samples: &mut Vec<Sample>,
) -> RayOutput {
    samples.clear();
    let mut out = RayOutput {
        rgb: m.bg,
        mv_rgb: m.bg,
        ..Default::default()
    };
    let Some((t0, t1)) = box_span(field, o, d) else {
        return out;
    };
    let t0 = t0.max(m.near_m);
    let nsh = field.sh.coeffs();
    let basis = sh_basis(field.sh, d);
    let mv_off = field.mv_offset();
    let inv = inv_cell(field);
    let delta = m.step_m * field.density_scale;
    let inv_d = d.map(|c| 1.0 / c);
    let mut trans = 1.0f32;
    let (mut rgb, mut mv, mut depth) = ([0f32; 3], [0f32; 3], 0f32);
    let mut t = t0 + m.jitter * m.step_m;
    let data = &field.data[..];
    while t < t1 {
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        let loc = locate(field, inv, p);
        if let Some(occ) = occ {
            if !occ.occupied[loc.cell] {
                // Step over the empty cell or block on the same sample lattice (the same
                // additions as one sample at a time, so the samples taken are identical).
                let t_skip = if SKIP {
                    occ.empty_until(field, o, inv_d, loc.i0)
                } else {
                    t
                };
                t += m.step_m;
                while t < t_skip {
                    t += m.step_m;
                }
                continue;
            }
        }
        let mut acc = [0f32; S];
        for c in 0..8 {
            let v = &data[loc.base[c]..loc.base[c] + S];
            let wc = loc.w[c];
            for k in 0..S {
                acc[k] += wc * v[k];
            }
        }
        let x = acc[0] + field.density_shift;
        let tau = softplus(x) * delta;
        let alpha = 1.0 - (-tau).exp();
        let w = trans * alpha;
        let mut s = Sample {
            t,
            alpha,
            trans,
            dsigma: sigmoid(x),
            ..Default::default()
        };
        for ch in 0..3 {
            let mut z = 0.0;
            for (k, b) in basis.iter().enumerate().take(nsh) {
                z += b * acc[COLOUR_OFFSET + ch * nsh + k];
            }
            let c = sigmoid(z);
            s.rgb[ch] = c;
            rgb[ch] += w * c;
            if field.mv_branch {
                let mvc = sigmoid(acc[mv_off + ch]);
                s.mv[ch] = mvc;
                mv[ch] += w * mvc;
            }
        }
        depth += w * t;
        samples.push(s);
        trans *= 1.0 - alpha;
        if trans < m.min_transmittance {
            break;
        }
        t += m.step_m;
    }
    for ch in 0..3 {
        out.rgb[ch] = rgb[ch] + trans * m.bg[ch];
        out.mv_rgb[ch] = mv[ch] + trans * m.bg[ch];
    }
    out.depth_t = depth;
    out.opacity = 1.0 - trans;
    out.samples = samples.len() as u32;
    out
}

/// Renders one ray, storing its samples for [`backward`].
pub fn forward(
    field: &Field,
    occ: Option<&Occupancy>,
    o: [f32; 3],
    d: [f32; 3],
    m: &March,
    samples: &mut Vec<Sample>,
) -> RayOutput {
    match field.stride {
        4 => forward_impl::<4, true>(field, occ, o, d, m, samples),
        7 => forward_impl::<7, true>(field, occ, o, d, m, samples),
        13 => forward_impl::<13, true>(field, occ, o, d, m, samples),
        16 => forward_impl::<16, true>(field, occ, o, d, m, samples),
        28 => forward_impl::<28, true>(field, occ, o, d, m, samples),
        31 => forward_impl::<31, true>(field, occ, o, d, m, samples),
        s => panic!("forward: no kernel for a vertex stride of {s}"),
    }
}

/// Distortion loss of the stored samples and its per-sample sensitivities `∂L_d/∂w_i`
/// (written into the samples' scratch, scaled by `lambda`). Returns the unscaled loss.
fn distortion(samples: &mut [Sample], m: &March, lambda: f32) -> f32 {
    let inv = 1.0 / m.dist_norm_m;
    let ds = m.step_m * inv;
    let (mut w_tot, mut sw_tot) = (0f32, 0f32);
    for s in samples.iter() {
        let w = s.trans * s.alpha;
        w_tot += w;
        sw_tot += w * s.t * inv;
    }
    let (mut w_lt, mut sw_lt) = (0f32, 0f32);
    let mut loss = 0f32;
    for s in samples.iter_mut() {
        let w = s.trans * s.alpha;
        let sk = s.t * inv;
        let below = sk * w_lt - sw_lt;
        let above = (sw_tot - sw_lt - w * sk) - sk * (w_tot - w_lt - w);
        loss += 2.0 * w * below + w * w * ds / 3.0;
        s.g = lambda * (2.0 * (below + above) + 2.0 / 3.0 * w * ds);
        w_lt += w;
        sw_lt += w * sk;
    }
    loss
}

fn backward_impl<const S: usize>(
    field: &Field,
    o: [f32; 3],
    d: [f32; 3],
    m: &March,
    samples: &mut [Sample],
    g: &RayGrads,
    sink: &mut GradSink,
) -> f32 {
    if samples.is_empty() {
        return 0.0;
    }
    let dist_loss = if g.lambda_dist > 0.0 {
        distortion(samples, m, g.lambda_dist)
    } else {
        samples.iter_mut().for_each(|s| s.g = 0.0);
        0.0
    };
    let last = samples[samples.len() - 1];
    let t_final = last.trans * (1.0 - last.alpha);
    // ∂L/∂w_i of the outputs, and the total Σ w g + T_N ∂L/∂T_N (background colour; opacity
    // A = 1 - T_N is already Σ w_i · 1).
    let mut total = t_final * (g.d_rgb[0] * m.bg[0] + g.d_rgb[1] * m.bg[1] + g.d_rgb[2] * m.bg[2]);
    for s in samples.iter_mut() {
        s.g += g.d_rgb[0] * s.rgb[0]
            + g.d_rgb[1] * s.rgb[1]
            + g.d_rgb[2] * s.rgb[2]
            + g.d_depth_t * s.t
            + g.d_opacity;
        total += s.trans * s.alpha * s.g;
    }
    let nsh = field.sh.coeffs();
    let basis = sh_basis(field.sh, d);
    let mv_off = field.mv_offset();
    let inv = inv_cell(field);
    let delta = m.step_m * field.density_scale;
    let mut prefix = 0f32;
    for s in samples.iter() {
        let w = s.trans * s.alpha;
        prefix += w * s.g;
        let t_next = s.trans * (1.0 - s.alpha);
        let dsig = delta * (t_next * s.g - (total - prefix));
        let mut gv = [0f32; S];
        gv[0] = dsig * s.dsigma;
        for ch in 0..3 {
            let c = s.rgb[ch];
            let dz = w * g.d_rgb[ch] * c * (1.0 - c);
            for (k, b) in basis.iter().enumerate().take(nsh) {
                gv[COLOUR_OFFSET + ch * nsh + k] = dz * b;
            }
            if field.mv_branch {
                let mc = s.mv[ch];
                gv[mv_off + ch] = w * g.d_mv[ch] * mc * (1.0 - mc);
            }
        }
        let p = [o[0] + s.t * d[0], o[1] + s.t * d[1], o[2] + s.t * d[2]];
        let loc = locate(field, inv, p);
        for c in 0..8 {
            let wc = loc.w[c];
            let dst = &mut sink.grad[loc.base[c]..loc.base[c] + S];
            for k in 0..S {
                dst[k] += wc * gv[k];
            }
            sink.touched[loc.base[c] / S] = true;
        }
    }
    dist_loss
}

/// Accumulates the gradient of a ray's loss into `sink`, given the samples of its
/// [`forward`] and the loss's sensitivities to the outputs. Returns the (unweighted)
/// distortion loss when `g.lambda_dist > 0`.
pub fn backward(
    field: &Field,
    o: [f32; 3],
    d: [f32; 3],
    m: &March,
    samples: &mut [Sample],
    g: &RayGrads,
    sink: &mut GradSink,
) -> f32 {
    match field.stride {
        4 => backward_impl::<4>(field, o, d, m, samples, g, sink),
        7 => backward_impl::<7>(field, o, d, m, samples, g, sink),
        13 => backward_impl::<13>(field, o, d, m, samples, g, sink),
        16 => backward_impl::<16>(field, o, d, m, samples, g, sink),
        28 => backward_impl::<28>(field, o, d, m, samples, g, sink),
        31 => backward_impl::<31>(field, o, d, m, samples, g, sink),
        s => panic!("backward: no kernel for a vertex stride of {s}"),
    }
}

/// Distortion loss of a ray (for tests and diagnostics).
pub fn distortion_loss(samples: &[Sample], m: &March) -> f32 {
    let mut s = samples.to_vec();
    distortion(&mut s, m, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Aabb;
    use parallax_core::Rng;

    fn random_field(sh: ShDegree, mv: bool, seed: u64) -> Field {
        let aabb = Aabb {
            min: [-1.0; 3],
            max: [1.0; 3],
        };
        let mut f = Field::new(&aabb, [5, 6, 5], 0.4, sh, mv, 0.05, 0.1);
        let mut rng = Rng::new(seed);
        for (i, v) in f.data.iter_mut().enumerate() {
            *v = if i % f.stride == 0 {
                rng.range(-2.0, 2.0) as f32
            } else {
                rng.range(-1.5, 1.5) as f32
            };
        }
        f
    }

    fn march() -> March {
        March {
            step_m: 0.11,
            near_m: 0.0,
            min_transmittance: 0.0,
            jitter: 0.37,
            bg: [0.2, 0.7, 0.4],
            dist_norm_m: 3.0,
        }
    }

    /// A scalar loss of all outputs with fixed random coefficients.
    fn loss(f: &Field, o: [f32; 3], d: [f32; 3], g: &RayGrads) -> f64 {
        let mut s = Vec::new();
        let out = forward(f, None, o, d, &march(), &mut s);
        let mut l = 0.0f64;
        for c in 0..3 {
            l += (g.d_rgb[c] * out.rgb[c]) as f64 + (g.d_mv[c] * out.mv_rgb[c]) as f64;
        }
        l += (g.d_depth_t * out.depth_t + g.d_opacity * out.opacity) as f64;
        l + (g.lambda_dist * distortion_loss(&s, &march())) as f64
    }

    /// Analytic vs central differences (Richardson-extrapolated, f32 kernel): the acceptance
    /// criterion of the issue.
    const GRAD_REL_TOL: f64 = 1e-3;
    /// Gradients smaller than this share of the largest are dominated by f32 rounding in the
    /// differences; they are checked against an absolute floor instead.
    const SMALL_GRAD_SHARE: f64 = 0.05;

    fn check(sh: ShDegree, mv: bool, g: RayGrads, density: bool, colour: bool, seed: u64) {
        let mut f = random_field(sh, mv, seed);
        let o = [-2.5, -0.3, 0.2];
        let d = {
            let v = [1.0f32, 0.12, -0.07];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            [v[0] / n, v[1] / n, v[2] / n]
        };
        let mut samples = Vec::new();
        let m = march();
        forward(&f, None, o, d, &m, &mut samples);
        assert!(samples.len() > 10, "ray has only {} samples", samples.len());
        let mut sink = GradSink::new(&f);
        backward(&f, o, d, &m, &mut samples, &g, &mut sink);
        let max_g = sink.grad.iter().fold(0f32, |a, b| a.max(b.abs())) as f64;
        assert!(max_g > 0.0, "no gradient at all");
        let mut checked = 0;
        for i in 0..f.data.len() {
            let ch = i % f.stride;
            let is_density = ch == 0;
            if (is_density && !density) || (!is_density && !colour) {
                continue;
            }
            let a = sink.grad[i] as f64;
            if a.abs() < SMALL_GRAD_SHARE * max_g {
                continue;
            }
            let x0 = f.data[i];
            let mut fd = |h: f32| {
                f.data[i] = x0 + h;
                let lp = loss(&f, o, d, &g);
                f.data[i] = x0 - h;
                let lm = loss(&f, o, d, &g);
                f.data[i] = x0;
                (lp - lm) / (2.0 * h as f64)
            };
            let (d1, d2) = (fd(0.1), fd(0.05));
            let num = (4.0 * d2 - d1) / 3.0;
            let rel = (a - num).abs() / a.abs().max(num.abs());
            assert!(
                rel < GRAD_REL_TOL,
                "{sh:?} mv={mv} param {i} (ch {ch}): analytic {a:e} numeric {num:e} rel {rel:e} tol {GRAD_REL_TOL:e}"
            );
            checked += 1;
        }
        assert!(checked >= 8, "only {checked} parameters checked");
    }

    #[test]
    fn gradients_match_finite_differences_colour_depth_opacity() {
        let g = RayGrads {
            d_rgb: [0.7, -1.1, 0.4],
            d_depth_t: 0.3,
            d_opacity: -0.5,
            ..Default::default()
        };
        check(ShDegree::Zero, false, g, true, true, 1);
        check(ShDegree::One, false, g, true, true, 2);
        check(ShDegree::Two, false, g, true, true, 6);
        check(ShDegree::Two, true, g, true, true, 7);
    }

    #[test]
    fn gradients_match_finite_differences_distortion() {
        let g = RayGrads {
            lambda_dist: 1.3,
            ..Default::default()
        };
        check(ShDegree::Zero, false, g, true, false, 3);
    }

    #[test]
    fn mv_branch_gradients_reach_mv_features_only() {
        // MV colour: features checked by differences; density sees no MV gradient (stop-grad).
        let g = RayGrads {
            d_mv: [0.9, -0.6, 1.2],
            ..Default::default()
        };
        check(ShDegree::Zero, true, g, false, true, 4);
        let f = random_field(ShDegree::Zero, true, 5);
        let (o, d) = ([-2.5, 0.1, 0.0], [1.0, 0.0, 0.0]);
        let mut s = Vec::new();
        forward(&f, None, o, d, &march(), &mut s);
        let mut sink = GradSink::new(&f);
        backward(&f, o, d, &march(), &mut s, &g, &mut sink);
        let dens = sink
            .grad
            .iter()
            .step_by(f.stride)
            .fold(0f32, |a, b| a.max(b.abs()));
        assert_eq!(dens, 0.0, "MV loss leaked into density");
    }

    #[test]
    fn block_skipping_takes_exactly_the_samples_of_per_sample_testing() {
        // Two dense blobs in an otherwise empty 23³ grid (blocks of 4 cells, the last block
        // on each axis partial); rays from outside, from inside, and along the axes.
        let aabb = Aabb {
            min: [-1.0, -0.8, -1.1],
            max: [1.0, 1.2, 0.9],
        };
        let n = 23;
        let mut f = Field::new(&aabb, [n; 3], 2.0 / 22.0, ShDegree::One, false, 1e-3, 0.04);
        let mut rng = Rng::new(7);
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let v = ((z * n + y) * n + x) * f.stride;
                    let d1 = (x as i32 - 6).pow(2) + (y as i32 - 15).pow(2) + (z as i32 - 9).pow(2);
                    let d2 =
                        (x as i32 - 17).pow(2) + (y as i32 - 5).pow(2) + (z as i32 - 14).pow(2);
                    f.data[v] = if d1 <= 9 || d2 <= 4 {
                        rng.range(10.0, 14.0) as f32
                    } else {
                        -30.0
                    };
                    for c in 1..f.stride {
                        f.data[v + c] = rng.range(-1.0, 1.0) as f32;
                    }
                }
            }
        }
        let m = March {
            step_m: 0.037,
            near_m: 0.0,
            min_transmittance: 1e-3,
            jitter: 0.0,
            bg: [0.3, 0.5, 0.9],
            dist_norm_m: 3.0,
        };
        let mut occ = Occupancy::full(&f);
        occ.update(&f, m.step_m, 1e-2);
        let empty_blocks = occ.block_occupied.iter().filter(|&&b| !b).count();
        assert!(
            occ.fill_ratio() < 0.2 && empty_blocks > 0,
            "occupancy {} with {empty_blocks} empty blocks: nothing to skip",
            occ.fill_ratio()
        );
        let unit = |v: [f32; 3]| {
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            v.map(|c| c / l)
        };
        let mut rays = vec![
            ([-2.0, 0.66, -0.35], [1.0, 0.0, 0.0]),
            ([0.1, 0.2, 3.0], [0.0, 0.0, -1.0]),
            ([0.55, -3.0, 0.41], [0.0, 1.0, 0.0]),
            ([-0.45, 0.56, -0.2], unit([0.3, -0.5, 0.8])),
        ];
        // Blob centres (vertices (6, 15, 9) and (17, 5, 14)); a third of the rays aim anywhere.
        let cell = f.cell_m();
        let centre = |v: [usize; 3]| [0, 1, 2].map(|k| f.aabb_min[k] + v[k] as f32 * cell[k]);
        let aims = [centre([6, 15, 9]), centre([17, 5, 14]), [0.0; 3]];
        for i in 0..300 {
            let o = [0, 1, 2].map(|_| rng.range(-3.0, 3.0) as f32);
            let spread = if i % 3 == 2 { 0.9 } else { 0.15 };
            let target = aims[i % 3].map(|c| c + rng.range(-spread, spread) as f32);
            rays.push((o, unit([0, 1, 2].map(|k| target[k] - o[k]))));
        }
        let (mut with, mut without) = (Vec::new(), Vec::new());
        let mut hit = 0;
        for (i, &(o, d)) in rays.iter().enumerate() {
            let mut mj = m;
            mj.jitter = rng.uniform() as f32;
            let a = forward_impl::<13, true>(&f, Some(&occ), o, d, &mj, &mut with);
            let b = forward_impl::<13, false>(&f, Some(&occ), o, d, &mj, &mut without);
            let ts = |s: &[Sample]| {
                s.iter()
                    .map(|s| (s.t, s.alpha, s.trans))
                    .collect::<Vec<_>>()
            };
            assert_eq!(
                ts(&with),
                ts(&without),
                "ray {i} o={o:?} d={d:?}: samples differ"
            );
            assert_eq!(
                (a.rgb, a.depth_t, a.opacity, a.samples),
                (b.rgb, b.depth_t, b.opacity, b.samples),
                "ray {i}: outputs differ"
            );
            hit += usize::from(a.opacity > 0.5);
        }
        assert!(
            hit >= 10,
            "only {hit} rays hit a blob: the test checks little"
        );
    }

    #[test]
    fn opaque_wall_renders_its_colour_and_depth() {
        let aabb = Aabb {
            min: [0.0; 3],
            max: [1.0; 3],
        };
        let mut f = Field::new(&aabb, [11; 3], 0.1, ShDegree::Zero, false, 1e-4, 0.05);
        for z in 0..11 {
            for y in 0..11 {
                for x in 0..11 {
                    let v = ((z * 11 + y) * 11 + x) * f.stride;
                    f.data[v] = if x >= 5 { 60.0 } else { -20.0 };
                    f.data[v + 1..v + 4].copy_from_slice(&[2.0, -2.0, 0.0]);
                }
            }
        }
        let m = March {
            step_m: 0.01,
            near_m: 0.0,
            min_transmittance: 1e-4,
            jitter: 0.5,
            bg: [1.0; 3],
            dist_norm_m: 2.0,
        };
        let out = forward(
            &f,
            None,
            [-1.0, 0.5, 0.5],
            [1.0, 0.0, 0.0],
            &m,
            &mut Vec::new(),
        );
        let want = [sigmoid(2.0), sigmoid(-2.0), 0.5];
        for c in 0..3 {
            assert!(
                (out.rgb[c] - want[c]).abs() < 2e-3,
                "rgb {:?} vs {want:?}",
                out.rgb
            );
        }
        // Density ramps from -20 to 60 between vertices 4 and 5 (x = 0.4..0.5): the surface
        // sits inside that cell, 1.4..1.5 m from the origin.
        let depth = out.depth_t / out.opacity;
        assert!((1.4..1.5).contains(&depth), "depth {depth}");
        assert!(out.opacity > 0.999, "opacity {}", out.opacity);
    }
}
