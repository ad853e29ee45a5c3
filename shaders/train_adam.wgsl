// Optimiser half of parallax-recon's GPU training step, one invocation per vertex, after
// train_rays.wgsl has accumulated the batch's gradients (train_fixed.wgsl):
// `tv_main` adds the density total-variation gradient on touched vertices (reading the
// densities before any update, as the CPU does), then `adam_main` is the lazy Adam step of
// `train::lazy_adam_step`: only touched vertices move, and their gradients and flags are
// cleared for the next step.

struct AdamParams {
    n_vertices: u32,
    stride: u32,
    res_x: u32,
    res_y: u32,
    res_z: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    lr_first: f32,
    lr_rest: f32,
    // 1 - β1^t, 1 - β2^t.
    bc1: f32,
    bc2: f32,
    b1: f32,
    b2: f32,
    eps: f32,
    lambda_tv: f32,
}

@group(0) @binding(0) var<uniform> A: AdamParams;
@group(0) @binding(1) var<storage, read_write> field: array<f32>;
@group(0) @binding(2) var<storage, read_write> adam_m: array<f32>;
@group(0) @binding(3) var<storage, read_write> adam_v: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad: array<atomic<u32>>;
@group(0) @binding(5) var<storage, read_write> touched: array<atomic<u32>>;
// Self-test output: one decoded gradient per parameter.
@group(0) @binding(6) var<storage, read_write> decoded: array<f32>;

fn invocation_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

@compute @workgroup_size(64)
fn tv_main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let vi = invocation_index(gid, nwg);
    if (vi >= A.n_vertices || atomicLoad(&touched[vi]) == 0u) {
        return;
    }
    let s = A.stride;
    let x = vi % A.res_x;
    let y = (vi / A.res_x) % A.res_y;
    let z = vi / (A.res_x * A.res_y);
    let sy = A.res_x * s;
    let sz = A.res_y * sy;
    let i = vi * s;
    let c = field[i];
    var acc = 0.0;
    if (x > 0u) {
        acc += c - field[i - s];
    }
    if (x + 1u < A.res_x) {
        acc += c - field[i + s];
    }
    if (y > 0u) {
        acc += c - field[i - sy];
    }
    if (y + 1u < A.res_y) {
        acc += c - field[i + sy];
    }
    if (z > 0u) {
        acc += c - field[i - sz];
    }
    if (z + 1u < A.res_z) {
        acc += c - field[i + sz];
    }
    add_fixed(i, A.lambda_tv * acc);
}

@compute @workgroup_size(64)
fn adam_main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let vi = invocation_index(gid, nwg);
    if (vi >= A.n_vertices || atomicLoad(&touched[vi]) == 0u) {
        return;
    }
    atomicStore(&touched[vi], 0u);
    for (var c = 0u; c < A.stride; c++) {
        let i = vi * A.stride + c;
        let g = load_fixed(i);
        clear_fixed(i);
        let m = A.b1 * adam_m[i] + (1.0 - A.b1) * g;
        let v = A.b2 * adam_v[i] + (1.0 - A.b2) * g * g;
        adam_m[i] = m;
        adam_v[i] = v;
        let lr = select(A.lr_rest, A.lr_first, c == 0u);
        field[i] -= lr * (m / A.bc1) / (sqrt(v / A.bc2) + A.eps);
    }
}

// Test of the decoder: decoded[i] = gradient i, for the first n_vertices parameters.
@compute @workgroup_size(64)
fn fixed_decode(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = invocation_index(gid, nwg);
    if (i >= A.n_vertices) {
        return;
    }
    decoded[i] = load_fixed(i);
}
