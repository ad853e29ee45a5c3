// Gradient accumulation in 64-bit fixed point, shared by train_rays.wgsl and train_adam.wgsl
// (prepended to each; the including file declares `grad`).
//
// WGSL has atomics on 32-bit integers only. Each parameter's gradient is a signed 64-bit
// two's-complement integer in units of 2^-FIXED_FRAC_BITS, stored as two words: grad[2i] the
// low word, grad[2i+1] the high word. An addition adds the low word atomically, detects the
// carry from the value the atomic returns, and adds the high word plus the carry atomically
// (skipped when that is zero: a small positive value, or a small negative value whose carry
// cancels its all-ones high word). Integer addition is associative, so the sum is exact and
// the same for any order the invocations run in: GPU gradients are deterministic.

// 2^46: one quantum (1.4e-14) is a millionth of Adam's epsilon (1e-8), so a gradient rounded
// away moves a vertex by at most lr * 1e-6; the range, +-2^17 = 131072 per parameter, is far
// above any batch-mean gradient of the losses here (bounded by a few times the step's optical
// thickness).
const FIXED_SCALE: f32 = 70368744177664.0;
const FIXED_INV_SCALE: f32 = 1.4210854715202004e-14;
// 2^32 and 2^-32, and 2^(32 - 46) = 2^-14 for the high word.
const WORD: f32 = 4294967296.0;
const INV_WORD: f32 = 2.3283064365386963e-10;
const HI_UNIT: f32 = 6.103515625e-05;
// Largest f32 below 2^63: contributions beyond the range saturate instead of wrapping.
const FIXED_MAX: f32 = 9.2233714e18;

// grad[2i..2i+2] += v.
fn add_fixed(i: u32, v: f32) {
    if (v == 0.0) {
        return;
    }
    let a = round(min(abs(v) * FIXED_SCALE, FIXED_MAX));
    let hi_f = floor(a * INV_WORD);
    // Exact: a and hi_f * 2^32 are multiples of a's ulp and their difference is below 2^32.
    let lo_f = a - hi_f * WORD;
    var lo = u32(lo_f);
    var hi = u32(hi_f);
    if (v < 0.0) {
        lo = ~lo + 1u;
        hi = ~hi + select(0u, 1u, lo == 0u);
    }
    let old = atomicAdd(&grad[2u * i], lo);
    // u32 addition wraps: the low word overflowed when the sum is below the old value.
    let carry = select(0u, 1u, old + lo < old);
    let h = hi + carry;
    if (h != 0u) {
        atomicAdd(&grad[2u * i + 1u], h);
    }
}

// The value of grad[2i..2i+2] as f32.
fn load_fixed(i: u32) -> f32 {
    var lo = atomicLoad(&grad[2u * i]);
    var hi = atomicLoad(&grad[2u * i + 1u]);
    let neg = (hi & 0x80000000u) != 0u;
    if (neg) {
        lo = ~lo + 1u;
        hi = ~hi + select(0u, 1u, lo == 0u);
    }
    let mag = f32(hi) * HI_UNIT + f32(lo) * FIXED_INV_SCALE;
    return select(mag, -mag, neg);
}

fn clear_fixed(i: u32) {
    atomicStore(&grad[2u * i], 0u);
    atomicStore(&grad[2u * i + 1u], 0u);
}
