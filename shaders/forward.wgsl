// Volume-rendering forward pass of parallax-recon's voxel radiance field: one invocation per
// ray, the same arithmetic as `render::forward` on the CPU (sampling from the box entry at
// `t0 + jitter * step`, occupancy skipping, trilinear interpolation of raw vertex values,
// softplus density after interpolation, sigmoid colour of SH-0/1 features, optional MV colour,
// alpha compositing with early termination, background behind the field).

struct Params {
    res_x: u32,
    res_y: u32,
    res_z: u32,
    stride: u32,
    n_rays: u32,
    nsh: u32,
    mv_off: u32,
    // bit 0: MV colour present; bit 1: occupancy grid bound.
    flags: u32,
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
    jitter: f32,
    _pad0: f32,
    bg_r: f32,
    bg_g: f32,
    bg_b: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> P: Params;
// res_x * res_y * res_z vertices of `stride` floats, x fastest.
@group(0) @binding(1) var<storage, read> field: array<f32>;
// One flag per cell ((res - 1) per axis), nonzero = occupied.
@group(0) @binding(2) var<storage, read> occupancy: array<u32>;
// 6 floats per ray: origin xyz, unit direction xyz.
@group(0) @binding(3) var<storage, read> rays: array<f32>;
// 9 floats per ray: rgb, depth along the ray, opacity, MV rgb, sample count.
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

// Largest finite f32 (stands in for infinity in the slab test).
const BIG: f32 = 3.4e38;
// Above this, ln(1 + e^x) = x to f32 precision (as on the CPU).
const SOFTPLUS_LINEAR: f32 = 15.0;

// ln(1 + y), accurate for small y (WGSL has no log1p).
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

fn write_background(i: u32, n_samples: f32) {
    let o = i * 9u;
    out[o + 0u] = P.bg_r;
    out[o + 1u] = P.bg_g;
    out[o + 2u] = P.bg_b;
    out[o + 3u] = 0.0;
    out[o + 4u] = 0.0;
    out[o + 5u] = P.bg_r;
    out[o + 6u] = P.bg_g;
    out[o + 7u] = P.bg_b;
    out[o + 8u] = n_samples;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= P.n_rays) {
        return;
    }
    let o = vec3<f32>(rays[i * 6u], rays[i * 6u + 1u], rays[i * 6u + 2u]);
    let d = vec3<f32>(rays[i * 6u + 3u], rays[i * 6u + 4u], rays[i * 6u + 5u]);
    if (d.x == 0.0 && d.y == 0.0 && d.z == 0.0) {
        // A pixel the lens cannot unproject.
        write_background(i, 0.0);
        return;
    }
    let bmin = vec3<f32>(P.aabb_min_x, P.aabb_min_y, P.aabb_min_z);
    let bmax = vec3<f32>(P.aabb_max_x, P.aabb_max_y, P.aabb_max_z);
    // Slab test; an axis-parallel ray is unconstrained by its slab when inside it.
    var t0 = -BIG;
    var t1 = BIG;
    for (var k = 0u; k < 3u; k++) {
        if (d[k] == 0.0) {
            if (o[k] < bmin[k] || o[k] > bmax[k]) {
                write_background(i, 0.0);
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
        write_background(i, 0.0);
        return;
    }
    t0 = max(max(t0, 0.0), P.near_m);
    let res = vec3<u32>(P.res_x, P.res_y, P.res_z);
    let inv_cell = vec3<f32>(P.inv_cell_x, P.inv_cell_y, P.inv_cell_z);
    let s = P.stride;
    let sy = P.res_x * s;
    let sz = P.res_y * sy;
    var basis = array<f32, 4>(1.0, 0.0, 0.0, 0.0);
    if (P.nsh == 4u) {
        basis = array<f32, 4>(1.0, d.x, d.y, d.z);
    }
    let mv_branch = (P.flags & 1u) != 0u;
    let use_occ = (P.flags & 2u) != 0u;
    let delta = P.step_m * P.density_scale;
    var trans = 1.0;
    var rgb = vec3<f32>(0.0);
    var mv = vec3<f32>(0.0);
    var depth = 0.0;
    var n_samples = 0u;
    var t = t0 + P.jitter * P.step_m;
    loop {
        if (!(t < t1)) {
            break;
        }
        let p = o + t * d;
        var i0 = vec3<u32>(0u);
        var f = vec3<f32>(0.0);
        for (var k = 0u; k < 3u; k++) {
            let hi = f32(res[k] - 1u);
            let g = clamp((p[k] - bmin[k]) * inv_cell[k], 0.0, hi);
            let fl = min(u32(g), res[k] - 2u);
            i0[k] = fl;
            f[k] = g - f32(fl);
        }
        if (use_occ) {
            let cell = i0.x + (P.res_x - 1u) * (i0.y + (P.res_y - 1u) * i0.z);
            if (occupancy[cell] == 0u) {
                t += P.step_m;
                continue;
            }
        }
        let b = i0.x * s + i0.y * sy + i0.z * sz;
        let base = array<u32, 8>(b, b + s, b + sy, b + sy + s, b + sz, b + sz + s, b + sz + sy, b + sz + sy + s);
        let gx = 1.0 - f.x;
        let gy = 1.0 - f.y;
        let gz = 1.0 - f.z;
        let w8 = array<f32, 8>(
            gx * gy * gz, f.x * gy * gz, gx * f.y * gz, f.x * f.y * gz,
            gx * gy * f.z, f.x * gy * f.z, gx * f.y * f.z, f.x * f.y * f.z,
        );
        var acc: array<f32, 16>;
        for (var k = 0u; k < 16u; k++) {
            acc[k] = 0.0;
        }
        for (var c = 0u; c < 8u; c++) {
            let wc = w8[c];
            let bc = base[c];
            for (var k = 0u; k < s; k++) {
                acc[k] += wc * field[bc + k];
            }
        }
        let x = acc[0] + P.density_shift;
        let tau = softplus(x) * delta;
        let alpha = 1.0 - exp(-tau);
        let w = trans * alpha;
        for (var ch = 0u; ch < 3u; ch++) {
            var z = 0.0;
            for (var k = 0u; k < P.nsh; k++) {
                z += basis[k] * acc[1u + ch * P.nsh + k];
            }
            rgb[ch] += w * sigmoid(z);
            if (mv_branch) {
                mv[ch] += w * sigmoid(acc[P.mv_off + ch]);
            }
        }
        depth += w * t;
        n_samples += 1u;
        trans *= 1.0 - alpha;
        if (trans < P.min_transmittance) {
            break;
        }
        t += P.step_m;
    }
    let bg = vec3<f32>(P.bg_r, P.bg_g, P.bg_b);
    let oi = i * 9u;
    out[oi + 0u] = rgb.x + trans * bg.x;
    out[oi + 1u] = rgb.y + trans * bg.y;
    out[oi + 2u] = rgb.z + trans * bg.z;
    out[oi + 3u] = depth;
    out[oi + 4u] = 1.0 - trans;
    out[oi + 5u] = mv.x + trans * bg.x;
    out[oi + 6u] = mv.y + trans * bg.y;
    out[oi + 7u] = mv.z + trans * bg.z;
    out[oi + 8u] = f32(n_samples);
}
