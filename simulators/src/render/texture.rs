//! Procedural textures for the scene: value-noise fBm and patterns (bricks, planks, tiles,
//! stripes, marble) with colour variation at several scales, so photometric reconstruction has
//! texture to lock onto and inpainting has structure to continue. Deterministic, no state.

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// Integer lattice hash → [0, 1).
#[inline]
fn hash3(x: i64, y: i64, z: i64, seed: u64) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ seed.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

#[inline]
fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// Trilinear value noise in [0, 1) with a smoothstep fade.
pub fn value_noise(p: DVec3, seed: u64) -> f64 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let (tx, ty, tz) = (smooth(p.x - fx), smooth(p.y - fy), smooth(p.z - fz));
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { tx } else { 1.0 - tx })
                    * (if dy == 1 { ty } else { 1.0 - ty })
                    * (if dz == 1 { tz } else { 1.0 - tz });
                acc += w * hash3(ix + dx, iy + dy, iz + dz, seed);
            }
        }
    }
    acc
}

/// Fractal sum of `octaves` value-noise layers, normalised to [0, 1).
pub fn fbm(p: DVec3, octaves: u32, seed: u64) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value_noise(p * f, seed.wrapping_add(o as u64));
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

/// Pattern of a texture (2-D patterns use the two world axes across the surface normal).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Pattern {
    /// Running-bond bricks with mortar joints.
    Bricks,
    /// Wooden planks with grain.
    Planks,
    /// Square tiles with grout and per-tile tint.
    Tiles,
    /// Bands along the first surface axis.
    Stripes,
    /// Veined stone.
    Marble,
    /// Plain fBm blotches (plaster, fabric).
    Blotches,
}

/// A procedural texture: pattern, feature size and two colours it blends between.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Texture {
    pub pattern: Pattern,
    /// Feature size, metres (brick height, plank width, tile side, band width…).
    pub scale_m: f64,
    pub a: [f32; 3],
    pub b: [f32; 3],
    pub seed: u64,
}

fn mix(a: [f32; 3], b: [f32; 3], t: f64) -> [f32; 3] {
    let t = t.clamp(0.0, 1.0) as f32;
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Two world coordinates across a surface with normal `n`.
fn surface_uv(p: DVec3, n: DVec3) -> (f64, f64) {
    let a = n.abs();
    if a.z >= a.x && a.z >= a.y {
        (p.x, p.y)
    } else if a.x >= a.y {
        (p.y, p.z)
    } else {
        (p.x, p.z)
    }
}

impl Texture {
    /// Albedo (linear RGB in [0, 1]) at world point `p` on a surface with normal `n`.
    pub fn albedo(&self, p: DVec3, n: DVec3) -> [f32; 3] {
        let s = self.scale_m;
        let (u, v) = surface_uv(p, n);
        let grain = fbm(p / (0.25 * s), 4, self.seed);
        let c = match self.pattern {
            Pattern::Bricks => {
                let (bw, bh) = (2.0 * s, s);
                let row = (v / bh).floor();
                let uu = u / bw + 0.5 * (row.rem_euclid(2.0));
                let col = uu.floor();
                let (fu, fv) = (uu - col, v / bh - row);
                let joint = 0.06;
                if fu < joint || fv < 2.0 * joint {
                    mix([0.75, 0.73, 0.70], [0.55, 0.54, 0.52], grain)
                } else {
                    let tint = hash3(col as i64, row as i64, 0, self.seed);
                    mix(mix(self.a, self.b, tint), [0.2, 0.1, 0.08], 0.4 * grain)
                }
            }
            Pattern::Planks => {
                let plank = (u / s).floor();
                let tint = hash3(plank as i64, 0, 0, self.seed);
                let along = v + 3.7 * tint;
                let rings = (along * 9.0 / s
                    + 6.0 * fbm(DVec3::new(u * 4.0 / s, along / s, 0.0), 3, self.seed))
                .sin();
                let seam = (u / s - plank) < 0.03;
                if seam {
                    [0.12, 0.08, 0.05]
                } else {
                    mix(
                        mix(self.a, self.b, tint),
                        [0.25, 0.15, 0.08],
                        0.25 * (rings + 1.0) * 0.5 + 0.2 * grain,
                    )
                }
            }
            Pattern::Tiles => {
                let (iu, iv) = ((u / s).floor(), (v / s).floor());
                let (fu, fv) = (u / s - iu, v / s - iv);
                if fu < 0.04 || fv < 0.04 {
                    [0.35, 0.35, 0.33]
                } else {
                    let tint = hash3(iu as i64, iv as i64, 1, self.seed);
                    mix(mix(self.a, self.b, tint), [0.0, 0.0, 0.0], 0.2 * grain)
                }
            }
            Pattern::Stripes => {
                let band = ((u + 0.3 * v) / s).floor();
                let t = if band.rem_euclid(2.0) == 0.0 {
                    0.1
                } else {
                    0.9
                };
                mix(mix(self.a, self.b, t), [1.0, 1.0, 1.0], 0.3 * grain)
            }
            Pattern::Marble => {
                let vein = ((u + v) / s + 5.0 * fbm(p / s, 5, self.seed)).sin().abs();
                mix(self.b, self.a, vein.powf(0.3))
            }
            Pattern::Blotches => mix(self.a, self.b, fbm(p / s, 5, self.seed)),
        };
        // Fine speckle everywhere: reconstruction needs texture at the pixel scale too.
        let speckle = 0.9 + 0.2 * value_noise(p / (0.02 * s.max(0.05)), self.seed ^ 0xABCD) as f32;
        [
            (c[0] * speckle).clamp(0.0, 1.0),
            (c[1] * speckle).clamp(0.0, 1.0),
            (c[2] * speckle).clamp(0.0, 1.0),
        ]
    }
}
