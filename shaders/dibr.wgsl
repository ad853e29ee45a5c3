// Depth-image-based rendering of a planar light-field array (seed 003 §9.6.1), the same
// arithmetic as `lightfield::dibr::render` on the CPU, in three passes:
//
// * `forward` — one invocation per source pixel of every used source: the pixel is mapped to
//   the target pose and its disparity enters the source's z-buffer with `atomicMax` (larger
//   disparity wins) on an order-preserving u32 key of the f32 value (0 = empty).
// * `cracks` — one invocation per target pixel of every used source: the z-buffer decoded,
//   single empty pixels closed from the pair of opposite neighbours that agree best.
// * `blend` — one invocation per target pixel: the nearest warped surface, the sources within
//   the conflict tolerance of it back-warped (bilinear colour), photo-consistency against
//   their weighted medoid, Gaussian-weighted blend. Hole filling stays on the host.
//
// WGSL implementations may assume that no NaN or infinity occurs, so "no disparity" travels as
// the finite sentinel EMPTY (the host turns the CPU's NaNs into it and back).

struct Params {
    w: u32,
    h: u32,
    // Used sources.
    n: u32,
    // w * h.
    npix: u32,
    conflict_tol: f32,
    colour_tol: f32,
    // (colour_tol / 2)², computed on the host as on the CPU.
    half2: f32,
    _pad: f32,
}

// Per used source: where its data lies in the uploaded arrays and its two mappings
// (source → target for the forward warp, target → source for the colour), each reduced to
// (dx, dy, dz/f) with the common principal point; its in-plane shift per unit of disparity
// and its blend weight.
struct Source {
    slot: u32,
    fdx: f32,
    fdy: f32,
    fdz: f32,
    bdx: f32,
    bdy: f32,
    bdz: f32,
    cx: f32,
    cy: f32,
    inplane: f32,
    weight: f32,
    _pad: f32,
}

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var<storage, read> sources: array<Source>;
// Disparity of every uploaded source, npix per slot; EMPTY where unknown.
@group(0) @binding(2) var<storage, read> disp: array<f32>;
// Colour of every uploaded source, 3 * npix per slot, interleaved RGB.
@group(0) @binding(3) var<storage, read> rgb: array<f32>;
// Z-buffer per used source (order-preserving keys, 0 = empty), n * npix.
@group(0) @binding(4) var<storage, read_write> zbuf: array<atomic<u32>>;
// Crack-filled warped disparity per used source, n * npix; EMPTY where nothing landed.
@group(0) @binding(5) var<storage, read_write> warped: array<f32>;
// Per target pixel: r, g, b, disparity (EMPTY = hole).
@group(0) @binding(6) var<storage, read_write> outp: array<f32>;

const WORKGROUP: u32 = 64u;
const EMPTY: f32 = -1.0e30;
// Anything above this is a disparity (the sentinel is far below any real one).
const VALID: f32 = -1.0e29;
// Most used sources one pixel gathers (the host refuses more).
const MAX_SOURCES: u32 = 32u;

fn invocation(gid: vec3<u32>, groups: vec3<u32>) -> u32 {
    return gid.x + gid.y * groups.x * WORKGROUP;
}

// Monotone map of f32 onto u32: a > b ⟺ key(a) > key(b); every key of a value is > 0.
fn key(v: f32) -> u32 {
    let b = bitcast<u32>(v);
    if ((b & 0x80000000u) != 0u) {
        return ~b;
    }
    return b | 0x80000000u;
}

// The value of a key; EMPTY for 0 (nothing landed).
fn unkey(k: u32) -> f32 {
    if (k == 0u) {
        return EMPTY;
    }
    if ((k & 0x80000000u) != 0u) {
        return bitcast<f32>(k & 0x7fffffffu);
    }
    return bitcast<f32>(~k);
}

// The mapping of `Warp::map`: position (xy) and disparity (z) of pixel (x, y) with disparity
// d in the other view; w = 0 behind it.
fn map_px(dx: f32, dy: f32, dz: f32, cx: f32, cy: f32, x: f32, y: f32, d: f32) -> vec4<f32> {
    let s = 1.0 - d * dz;
    if (!(s > 1e-6)) {
        return vec4<f32>(0.0, 0.0, 0.0, 0.0);
    }
    let inv = 1.0 / s;
    return vec4<f32>(cx + ((x - cx) - d * dx) * inv, cy + ((y - cy) - d * dy) * inv, d * inv, 1.0);
}

@compute @workgroup_size(64)
fn forward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(gid, groups);
    if (i >= P.n * P.npix) {
        return;
    }
    let k = i / P.npix;
    let p = i - k * P.npix;
    let s = sources[k];
    let d = disp[s.slot * P.npix + p];
    if (!(d > VALID)) {
        return;
    }
    let y = p / P.w;
    let x = p - y * P.w;
    let m = map_px(s.fdx, s.fdy, s.fdz, s.cx, s.cy, f32(x), f32(y), d);
    if (m.w == 0.0) {
        return;
    }
    // Nearest pixel, as the CPU: v ∈ (−0.5, n − 0.5), then floor(v + 0.5) by truncation.
    let wmax = f32(P.w - 1u);
    let hmax = f32(P.h - 1u);
    if (!(m.x > -0.5 && m.y > -0.5 && m.x < wmax + 0.5 && m.y < hmax + 0.5)) {
        return;
    }
    let xi = u32(m.x + 0.5);
    let yi = u32(m.y + 0.5);
    atomicMax(&zbuf[k * P.npix + yi * P.w + xi], key(m.z));
}

fn z_at(base: u32, j: u32) -> u32 {
    return atomicLoad(&zbuf[base + j]);
}

@compute @workgroup_size(64)
fn cracks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = invocation(gid, groups);
    if (i >= P.n * P.npix) {
        return;
    }
    let k = i / P.npix;
    let p = i - k * P.npix;
    let base = k * P.npix;
    let z = z_at(base, p);
    if (z != 0u) {
        warped[i] = unkey(z);
        return;
    }
    let y = p / P.w;
    let x = p - y * P.w;
    var v = EMPTY;
    if (x > 0u && y > 0u && x + 1u < P.w && y + 1u < P.h) {
        let kl = z_at(base, p - 1u);
        let kr = z_at(base, p + 1u);
        let ku = z_at(base, p - P.w);
        let kb = z_at(base, p + P.w);
        let hx = kl != 0u && kr != 0u;
        let hy = ku != 0u && kb != 0u;
        let l = unkey(kl);
        let r = unkey(kr);
        let u = unkey(ku);
        let b = unkey(kb);
        if (hx && hy) {
            if (abs(l - r) <= abs(u - b)) {
                v = 0.5 * (l + r);
            } else {
                v = 0.5 * (u + b);
            }
        } else if (hy) {
            v = 0.5 * (u + b);
        } else if (hx) {
            v = 0.5 * (l + r);
        }
    }
    warped[i] = v;
}

// Bilinear colour of source slot `slot` at (x, y), as `bilinear_rgb_f32`; w = 0 outside
// [0, w−1]×[0, h−1].
fn bilinear(slot: u32, x: f32, y: f32) -> vec4<f32> {
    if (!(x >= 0.0 && y >= 0.0 && x <= f32(P.w - 1u) && y <= f32(P.h - 1u))) {
        return vec4<f32>(0.0, 0.0, 0.0, 0.0);
    }
    let x0 = u32(x);
    let y0 = u32(y);
    let fx = x - f32(x0);
    let fy = y - f32(y0);
    var dx = 0u;
    if (x0 + 1u < P.w) {
        dx = 3u;
    }
    var dy = 0u;
    if (y0 + 1u < P.h) {
        dy = 3u * P.w;
    }
    let i = 3u * (slot * P.npix + y0 * P.w + x0);
    var o = vec3<f32>(0.0, 0.0, 0.0);
    for (var c = 0u; c < 3u; c = c + 1u) {
        let a = rgb[i + c];
        let b = rgb[i + dx + c];
        let cc = rgb[i + dy + c];
        let d = rgb[i + dy + dx + c];
        let top = a + (b - a) * fx;
        let bot = cc + (d - cc) * fx;
        o[c] = top + (bot - top) * fy;
    }
    return vec4<f32>(o, 1.0);
}

fn dist2(p: vec3<f32>, q: vec3<f32>) -> f32 {
    let e = p - q;
    return e.x * e.x + e.y * e.y + e.z * e.z;
}

@compute @workgroup_size(64)
fn blend(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let p = invocation(gid, groups);
    if (p >= P.npix) {
        return;
    }
    let n = P.n;
    var dmax = EMPTY;
    for (var k = 0u; k < n; k = k + 1u) {
        dmax = max(dmax, warped[k * P.npix + p]);
    }
    let o = 4u * p;
    if (!(dmax > VALID)) {
        outp[o + 3u] = EMPTY;
        return;
    }
    let y = p / P.w;
    let x = p - y * P.w;
    var col: array<vec3<f32>, MAX_SOURCES>;
    var wt: array<f32, MAX_SOURCES>;
    var dt: array<f32, MAX_SOURCES>;
    var m = 0u;
    for (var k = 0u; k < n; k = k + 1u) {
        let d = warped[k * P.npix + p];
        let s = sources[k];
        if (!(d > VALID) || (dmax - d) * s.inplane > P.conflict_tol) {
            continue;
        }
        let b = map_px(s.bdx, s.bdy, s.bdz, s.cx, s.cy, f32(x), f32(y), d);
        if (b.w == 0.0) {
            continue;
        }
        let c = bilinear(s.slot, b.x, b.y);
        if (c.w == 0.0) {
            continue;
        }
        col[m] = c.xyz;
        wt[m] = s.weight;
        dt[m] = d;
        m = m + 1u;
    }
    // Photo-consistency (`consistent` on the CPU): with three or more samples, keep those
    // within colour_tol of the weighted medoid; all when every sample is within tol/2 of the
    // plain mean (then all agree with whichever sample the medoid is).
    var medoid = 0u;
    var all_keep = true;
    if (m >= 3u) {
        var sum = vec3<f32>(0.0, 0.0, 0.0);
        for (var a = 0u; a < m; a = a + 1u) {
            sum = sum + col[a];
        }
        let mean = sum * (1.0 / f32(m));
        for (var a = 0u; a < m; a = a + 1u) {
            if (!(dist2(col[a], mean) <= P.half2)) {
                all_keep = false;
            }
        }
        if (!all_keep) {
            var best = 3.4e38;
            for (var a = 0u; a < m; a = a + 1u) {
                var cost = 0.0;
                for (var b = 0u; b < m; b = b + 1u) {
                    var e = 0.0;
                    if (a != b) {
                        e = sqrt(dist2(col[a], col[b]));
                    }
                    cost = cost + wt[b] * e;
                }
                if (cost < best) {
                    best = cost;
                    medoid = a;
                }
            }
        }
    }
    var acc = vec3<f32>(0.0, 0.0, 0.0);
    var sw = 0.0;
    var sd = 0.0;
    for (var a = 0u; a < m; a = a + 1u) {
        if (!all_keep && a != medoid && !(sqrt(dist2(col[a], col[medoid])) <= P.colour_tol)) {
            continue;
        }
        acc = acc + wt[a] * col[a];
        sw = sw + wt[a];
        sd = sd + wt[a] * dt[a];
    }
    if (sw > 0.0) {
        let inv = 1.0 / sw;
        outp[o] = acc.x * inv;
        outp[o + 1u] = acc.y * inv;
        outp[o + 2u] = acc.z * inv;
        outp[o + 3u] = sd * inv;
    } else {
        outp[o + 3u] = EMPTY;
    }
}
