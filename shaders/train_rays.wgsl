// Training step of parallax-recon's voxel radiance field, per ray: forward march, the loss's
// sensitivities, backward pass and the scatter of every parameter's gradient to the 8 corners
// of each sample (64-bit fixed point, train_fixed.wgsl). One invocation per ray; the same
// arithmetic as `render::forward` / `render::backward` and the loss of `train::Trainer`
// (photometric, Cauchy-robust, metric depth, Mip-NeRF 360 distortion) on the CPU.
//
// The CPU kernel stores every sample for its backward pass; here the ray is marched twice
// instead (no per-ray storage): the first march gives the outputs, the loss and the totals
// the backward pass needs (Σ w g and, for the distortion loss, Σ w, Σ w s, Σ w below, Σ w²),
// the second revisits the same samples (the same lattice, the same count) and scatters.

struct TrainParams {
    res_x: u32,
    res_y: u32,
    res_z: u32,
    stride: u32,
    n_rays: u32,
    nsh: u32,
    // bit 0: occupancy grid bound; bit 1: Cauchy photometric loss; bit 2: distortion loss.
    flags: u32,
    _pad0: u32,
    aabb_min_x: f32,
    aabb_min_y: f32,
    aabb_min_z: f32,
    density_shift: f32,
    aabb_max_x: f32,
    aabb_max_y: f32,
    aabb_max_z: f32,
    density_scale: f32,
    inv_cell_x: f32,
    inv_cell_y: f32,
    inv_cell_z: f32,
    step_m: f32,
    near_m: f32,
    min_transmittance: f32,
    // 1 / batch size (losses are batch means).
    inv_b: f32,
    // λ_dist / batch size.
    lambda_dist: f32,
    // 1 / the distance normalising depth and the distortion loss.
    inv_norm: f32,
    lambda_depth: f32,
    // c² of the Cauchy loss.
    robust_c2: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> P: TrainParams;
// res_x * res_y * res_z vertices of `stride` floats, x fastest (no MV colour).
@group(0) @binding(1) var<storage, read> field: array<f32>;
// One flag per cell ((res - 1) per axis), nonzero = occupied.
@group(0) @binding(2) var<storage, read> occupancy: array<u32>;
// RAY_FLOATS per ray: origin, unit direction, target colour (composited on bg), background,
// jitter, photometric weight, z-depth target (0 = none), z per unit t.
@group(0) @binding(3) var<storage, read> rays: array<f32>;
// Two words per parameter (train_fixed.wgsl).
@group(0) @binding(4) var<storage, read_write> grad: array<atomic<u32>>;
// One flag per vertex: received gradient this step.
@group(0) @binding(5) var<storage, read_write> touched: array<atomic<u32>>;
// 4 floats per ray: squared colour error summed over channels, samples, distortion loss, opacity.
@group(0) @binding(6) var<storage, read_write> ray_out: array<f32>;
// Self-test input: (parameter index as bits, value) pairs.
@group(0) @binding(7) var<storage, read> selftest_in: array<f32>;

const RAY_FLOATS: u32 = 16u;
const BIG: f32 = 3.4e38;
const SOFTPLUS_LINEAR: f32 = 15.0;

fn log1p(y: f32) -> f32 {
    let u = 1.0 + y;
    if (u == 1.0) {
        return y;
    }
    return log(u) * y / (u - 1.0);
}

fn softplus(x: f32) -> f32 {
    if (x > SOFTPLUS_LINEAR) {
        return x;
    }
    return log1p(exp(x));
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

// A sample's cell and trilinear weights.
struct Loc {
    i0: vec3<u32>,
    f: vec3<f32>,
    cell: u32,
}

fn locate(p: vec3<f32>) -> Loc {
    let res = vec3<u32>(P.res_x, P.res_y, P.res_z);
    let bmin = vec3<f32>(P.aabb_min_x, P.aabb_min_y, P.aabb_min_z);
    let inv_cell = vec3<f32>(P.inv_cell_x, P.inv_cell_y, P.inv_cell_z);
    var l: Loc;
    for (var k = 0u; k < 3u; k++) {
        let hi = f32(res[k] - 1u);
        let g = clamp((p[k] - bmin[k]) * inv_cell[k], 0.0, hi);
        let fl = min(u32(g), res[k] - 2u);
        l.i0[k] = fl;
        l.f[k] = g - f32(fl);
    }
    l.cell = l.i0.x + (P.res_x - 1u) * (l.i0.y + (P.res_y - 1u) * l.i0.z);
    return l;
}

fn skipped(l: Loc) -> bool {
    return (P.flags & 1u) != 0u && occupancy[l.cell] == 0u;
}

fn corner_base(l: Loc) -> array<u32, 8> {
    let s = P.stride;
    let sy = P.res_x * s;
    let sz = P.res_y * sy;
    let b = l.i0.x * s + l.i0.y * sy + l.i0.z * sz;
    return array<u32, 8>(b, b + s, b + sy, b + sy + s, b + sz, b + sz + s, b + sz + sy, b + sz + sy + s);
}

fn corner_weights(l: Loc) -> array<f32, 8> {
    let f = l.f;
    let gx = 1.0 - f.x;
    let gy = 1.0 - f.y;
    let gz = 1.0 - f.z;
    return array<f32, 8>(
        gx * gy * gz, f.x * gy * gz, gx * f.y * gz, f.x * f.y * gz,
        gx * gy * f.z, f.x * gy * f.z, gx * f.y * f.z, f.x * f.y * f.z,
    );
}

// Trilinear raw values of one sample.
fn interpolate(base: array<u32, 8>, w8: array<f32, 8>) -> array<f32, 16> {
    var acc: array<f32, 16>;
    for (var k = 0u; k < 16u; k++) {
        acc[k] = 0.0;
    }
    for (var c = 0u; c < 8u; c++) {
        let wc = w8[c];
        let bc = base[c];
        for (var k = 0u; k < P.stride; k++) {
            acc[k] += wc * field[bc + k];
        }
    }
    return acc;
}

fn colour(acc: array<f32, 16>, basis: array<f32, 4>, ch: u32) -> f32 {
    var z = 0.0;
    for (var k = 0u; k < P.nsh; k++) {
        z += basis[k] * acc[1u + ch * P.nsh + k];
    }
    return sigmoid(z);
}

fn write_out(i: u32, se: f32, n: u32, dist: f32, opacity: f32) {
    ray_out[i * 4u] = se;
    ray_out[i * 4u + 1u] = f32(n);
    ray_out[i * 4u + 2u] = dist;
    ray_out[i * 4u + 3u] = opacity;
}

@compute @workgroup_size(64)
fn rays_main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= P.n_rays) {
        return;
    }
    let r = i * RAY_FLOATS;
    let o = vec3<f32>(rays[r], rays[r + 1u], rays[r + 2u]);
    let d = vec3<f32>(rays[r + 3u], rays[r + 4u], rays[r + 5u]);
    let target_rgb = vec3<f32>(rays[r + 6u], rays[r + 7u], rays[r + 8u]);
    let bg = vec3<f32>(rays[r + 9u], rays[r + 10u], rays[r + 11u]);
    let jitter = rays[r + 12u];
    let conf = rays[r + 13u];
    let z_gt = rays[r + 14u];
    let z_per_t = rays[r + 15u];
    let bg_err = bg - target_rgb;
    let bg_se = dot(bg_err, bg_err);

    // Box entry and exit (an axis-parallel ray is unconstrained by its slab when inside it).
    let bmin = vec3<f32>(P.aabb_min_x, P.aabb_min_y, P.aabb_min_z);
    let bmax = vec3<f32>(P.aabb_max_x, P.aabb_max_y, P.aabb_max_z);
    var t0 = -BIG;
    var t1 = BIG;
    for (var k = 0u; k < 3u; k++) {
        if (d[k] == 0.0) {
            if (o[k] < bmin[k] || o[k] > bmax[k]) {
                write_out(i, bg_se, 0u, 0.0, 0.0);
                return;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let a = (bmin[k] - o[k]) * inv;
        let b = (bmax[k] - o[k]) * inv;
        t0 = max(t0, min(a, b));
        t1 = min(t1, max(a, b));
    }
    if (!(t1 > max(t0, 0.0))) {
        write_out(i, bg_se, 0u, 0.0, 0.0);
        return;
    }
    t0 = max(max(t0, 0.0), P.near_m);
    var basis = array<f32, 4>(1.0, 0.0, 0.0, 0.0);
    if (P.nsh == 4u) {
        basis = array<f32, 4>(1.0, d.x, d.y, d.z);
    }
    let delta = P.step_m * P.density_scale;
    let use_dist = (P.flags & 4u) != 0u;
    let ds = P.step_m * P.inv_norm;
    let t_start = t0 + jitter * P.step_m;

    // March 1: outputs and the backward pass's totals.
    var trans = 1.0;
    var rgb = vec3<f32>(0.0);
    var depth = 0.0;
    var n = 0u;
    var w_lt = 0.0;
    var sw_lt = 0.0;
    var w_below = 0.0;
    var w_sq = 0.0;
    var t = t_start;
    loop {
        if (!(t < t1)) {
            break;
        }
        let l = locate(o + t * d);
        if (skipped(l)) {
            t += P.step_m;
            continue;
        }
        let acc = interpolate(corner_base(l), corner_weights(l));
        let x = acc[0] + P.density_shift;
        let alpha = 1.0 - exp(-softplus(x) * delta);
        let w = trans * alpha;
        for (var ch = 0u; ch < 3u; ch++) {
            rgb[ch] += w * colour(acc, basis, ch);
        }
        depth += w * t;
        if (use_dist) {
            let sk = t * P.inv_norm;
            w_below += w * (sk * w_lt - sw_lt);
            w_sq += w * w;
            w_lt += w;
            sw_lt += w * sk;
        }
        n += 1u;
        trans *= 1.0 - alpha;
        if (trans < P.min_transmittance) {
            break;
        }
        t += P.step_m;
    }
    let t_final = trans;
    let out_rgb = rgb + t_final * bg;
    let res = out_rgb - target_rgb;
    let se = dot(res, res);
    if (n == 0u) {
        write_out(i, se, 0u, 0.0, 0.0);
        return;
    }

    // Sensitivities of the loss to the outputs (the CPU trainer's expressions).
    var rw = 1.0;
    if ((P.flags & 2u) != 0u) {
        rw = 1.0 / (1.0 + se / 3.0 / P.robust_c2);
    }
    let d_rgb = conf * 2.0 * res / 3.0 * P.inv_b * rw;
    var d_depth = 0.0;
    if (z_gt > 0.0) {
        let rr = (depth * z_per_t - z_gt) * P.inv_norm;
        d_depth = rw * conf * P.lambda_depth * 2.0 * rr * P.inv_norm * z_per_t * P.inv_b;
    }
    // Σ_i w_i g_i + T_N ∂L/∂T_N. For the distortion loss Σ_i w_i (below_i + above_i) is
    // Σ_ij w_i w_j |s_i - s_j| = 2 Σ_i w_i below_i.
    var total = t_final * dot(d_rgb, bg) + dot(d_rgb, rgb) + d_depth * depth;
    var dist_loss = 0.0;
    if (use_dist) {
        total += P.lambda_dist * (4.0 * w_below + 2.0 / 3.0 * ds * w_sq);
        dist_loss = 2.0 * w_below + ds / 3.0 * w_sq;
    }
    write_out(i, se, n, dist_loss, 1.0 - t_final);

    // March 2: the same samples; ∂L/∂σ_i = δ (T_{i+1} g_i - Σ_{k>i} w_k g_k - T_N ∂L/∂T_N).
    let w_tot = w_lt;
    let sw_tot = sw_lt;
    w_lt = 0.0;
    sw_lt = 0.0;
    trans = 1.0;
    var prefix = 0.0;
    var k_done = 0u;
    t = t_start;
    loop {
        if (k_done >= n || !(t < t1)) {
            break;
        }
        let l = locate(o + t * d);
        if (skipped(l)) {
            t += P.step_m;
            continue;
        }
        let base = corner_base(l);
        let w8 = corner_weights(l);
        let acc = interpolate(base, w8);
        let x = acc[0] + P.density_shift;
        let alpha = 1.0 - exp(-softplus(x) * delta);
        let w = trans * alpha;
        var c = vec3<f32>(0.0);
        for (var ch = 0u; ch < 3u; ch++) {
            c[ch] = colour(acc, basis, ch);
        }
        var g = 0.0;
        if (use_dist) {
            let sk = t * P.inv_norm;
            let below = sk * w_lt - sw_lt;
            let above = (sw_tot - sw_lt - w * sk) - sk * (w_tot - w_lt - w);
            g = P.lambda_dist * (2.0 * (below + above) + 2.0 / 3.0 * w * ds);
            w_lt += w;
            sw_lt += w * sk;
        }
        g += d_rgb.x * c.x + d_rgb.y * c.y + d_rgb.z * c.z + d_depth * t;
        prefix += w * g;
        let t_next = trans * (1.0 - alpha);
        let dsig = delta * (t_next * g - (total - prefix));
        var gv: array<f32, 16>;
        for (var k = 0u; k < 16u; k++) {
            gv[k] = 0.0;
        }
        gv[0] = dsig * sigmoid(x);
        for (var ch = 0u; ch < 3u; ch++) {
            let dz = w * d_rgb[ch] * c[ch] * (1.0 - c[ch]);
            for (var k = 0u; k < P.nsh; k++) {
                gv[1u + ch * P.nsh + k] = dz * basis[k];
            }
        }
        for (var cn = 0u; cn < 8u; cn++) {
            let bc = base[cn];
            let wc = w8[cn];
            atomicStore(&touched[bc / P.stride], 1u);
            for (var k = 0u; k < P.stride; k++) {
                add_fixed(bc + k, wc * gv[k]);
            }
        }
        trans = t_next;
        k_done += 1u;
        t += P.step_m;
    }
}

// Test of the accumulator: invocation i adds selftest_in[2i + 1] to the parameter whose
// index is the bits of selftest_in[2i].
@compute @workgroup_size(64)
fn fixed_selftest(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= P.n_rays) {
        return;
    }
    add_fixed(bitcast<u32>(selftest_in[2u * i]), selftest_in[2u * i + 1u]);
}
