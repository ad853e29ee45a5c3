// Bilinear remap of an interleaved 8-bit image through a per-pixel source-coordinate table
// (rectification / undistortion). CPU reference: parallax_calib::rectify::apply_remap_u8.
//
// Same arithmetic as the reference, in f32: the top-left source sample is clamped to
// (w - 2, h - 2) so the right and bottom edges interpolate with weight 1; rounding is half
// away from zero (values are >= 0, so floor(v + 0.5)). Unmapped entries carry a negative
// coordinate (the host turns the table's NaNs into -1: WGSL implementations may assume no NaNs).

struct Params {
    src_w: u32,
    src_h: u32,
    channels: u32,
    n: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// Source bytes, four per word, little-endian.
@group(0) @binding(1) var<storage, read> src: array<u32>;
// Source pixel (u, v) per output pixel.
@group(0) @binding(2) var<storage, read> coords: array<vec2<f32>>;
// One output sample per word.
@group(0) @binding(3) var<storage, read_write> dst: array<u32>;

const WORKGROUP: u32 = 64u;

fn sample(x: u32, y: u32, c: u32) -> f32 {
    let i = (y * params.src_w + x) * params.channels + c;
    return f32((src[i >> 2u] >> ((i & 3u) * 8u)) & 0xffu);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = gid.x + gid.y * groups.x * WORKGROUP;
    if (i >= params.n) {
        return;
    }
    let ch = params.channels;
    let m = coords[i];
    if (!(m.x >= 0.0 && m.y >= 0.0)) {
        for (var c = 0u; c < ch; c = c + 1u) {
            dst[i * ch + c] = 0u;
        }
        return;
    }
    let x0 = min(u32(floor(m.x)), params.src_w - 2u);
    let y0 = min(u32(floor(m.y)), params.src_h - 2u);
    let fx = m.x - f32(x0);
    let fy = m.y - f32(y0);
    for (var c = 0u; c < ch; c = c + 1u) {
        let a = sample(x0, y0, c) * (1.0 - fx) + sample(x0 + 1u, y0, c) * fx;
        let b = sample(x0, y0 + 1u, c) * (1.0 - fx) + sample(x0 + 1u, y0 + 1u, c) * fx;
        let v = a * (1.0 - fy) + b * fy;
        dst[i * ch + c] = u32(clamp(floor(v + 0.5), 0.0, 255.0));
    }
}
