//! The explicit radiance field: a dense grid of vertices over an axis-aligned box, each vertex
//! holding a raw density and colour features (spherical harmonics of degree 0 or 1 per colour
//! channel, optionally followed by the view-independent "MV" colour of the view-selection
//! branch). Values are interpolated trilinearly; density is activated *after* interpolation
//! (`σ = softplus(raw + shift)`, in units of 1 / final voxel), colour by a sigmoid.

use crate::dataset::Aabb;

/// Which colour model the grid stores.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShDegree {
    /// View-independent colour: 3 features per vertex.
    Zero,
    /// Colour linear in the view direction (`1, dx, dy, dz` per channel): 12 features.
    One,
    /// Colour quadratic in the view direction (degree 1 plus `dx dy, dy dz, dz dx,
    /// dx² - dy², 3 dz² - 1` per channel): 27 features.
    Two,
}

/// Basis functions per channel of the highest degree (the length of [`ShDegree::basis`]).
pub const SH_MAX_COEFFS: usize = 9;

impl ShDegree {
    /// Basis functions per colour channel.
    pub fn coeffs(self) -> usize {
        match self {
            ShDegree::Zero => 1,
            ShDegree::One => 4,
            ShDegree::Two => 9,
        }
    }

    /// The degree as a number.
    pub fn degree(self) -> u8 {
        match self {
            ShDegree::Zero => 0,
            ShDegree::One => 1,
            ShDegree::Two => 2,
        }
    }

    /// The degree of a number (0, 1 or 2).
    pub fn from_degree(d: u8) -> Option<ShDegree> {
        match d {
            0 => Some(ShDegree::Zero),
            1 => Some(ShDegree::One),
            2 => Some(ShDegree::Two),
            _ => None,
        }
    }

    /// Values of the basis functions for the unit view direction `d`: unnormalised real
    /// spherical harmonics (each band's functions up to a constant factor, which the learned
    /// coefficients absorb); entries past [`ShDegree::coeffs`] are zero.
    #[inline]
    pub fn basis(self, d: [f32; 3]) -> [f32; SH_MAX_COEFFS] {
        let [x, y, z] = d;
        match self {
            ShDegree::Zero => [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ShDegree::One => [1.0, x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0],
            ShDegree::Two => [
                1.0,
                x,
                y,
                z,
                x * y,
                y * z,
                z * x,
                x * x - y * y,
                3.0 * z * z - 1.0,
            ],
        }
    }
}

/// The voxel grid.
#[derive(Clone, Debug)]
pub struct Field {
    /// Vertices per axis (≥ 2).
    pub res: [usize; 3],
    pub aabb_min: [f32; 3],
    pub aabb_max: [f32; 3],
    pub sh: ShDegree,
    /// Whether a view-independent MV colour (3 channels) follows the SH features.
    pub mv_branch: bool,
    /// Floats per vertex: 1 density + 3·coeffs colour (+ 3 MV).
    pub stride: usize,
    /// Added to the interpolated raw density before softplus.
    pub density_shift: f32,
    /// `σ · step_m · density_scale` is the optical thickness of a step: density is per final
    /// voxel (1 / final voxel size, metres⁻¹), so it stays put when the grid is upsampled.
    pub density_scale: f32,
    /// `res[0] * res[1] * res[2] * stride` values, x fastest.
    pub data: Vec<f32>,
}

/// Offset of the first colour feature in a vertex.
pub const COLOUR_OFFSET: usize = 1;

/// Grid resolution (vertices per axis) of a box at a given number of vertices along its
/// longest side, keeping voxels cubic.
pub fn res_for_box(aabb: &Aabb, longest: usize) -> [usize; 3] {
    let ext = [0, 1, 2].map(|k| aabb.max[k] - aabb.min[k]);
    let m = ext.iter().cloned().fold(0.0, f64::max);
    ext.map(|e| (((longest - 1) as f64 * e / m).ceil() as usize + 1).max(2))
}

impl Field {
    /// A grid with all raw values zero; `alpha_init` is the opacity of one step of
    /// `init_step_m` in empty space at start (small: the field starts transparent).
    pub fn new(
        aabb: &Aabb,
        res: [usize; 3],
        final_voxel_m: f64,
        sh: ShDegree,
        mv_branch: bool,
        alpha_init: f64,
        init_step_m: f64,
    ) -> Field {
        let stride = 1 + 3 * sh.coeffs() + if mv_branch { 3 } else { 0 };
        let density_scale = (1.0 / final_voxel_m) as f32;
        // σ·δ = -ln(1-α) with δ in final voxels; σ = softplus(shift) => shift = ln(e^σ - 1).
        let delta = init_step_m / final_voxel_m;
        let sigma = -(1.0 - alpha_init).ln() / delta;
        let density_shift = sigma.exp_m1().ln() as f32;
        Field {
            res,
            aabb_min: aabb.min.map(|v| v as f32),
            aabb_max: aabb.max.map(|v| v as f32),
            sh,
            mv_branch,
            stride,
            density_shift,
            density_scale,
            data: vec![0.0; res[0] * res[1] * res[2] * stride],
        }
    }

    /// Number of vertices.
    pub fn vertices(&self) -> usize {
        self.res[0] * self.res[1] * self.res[2]
    }

    /// Offset of the MV colour in a vertex (valid when `mv_branch`).
    pub fn mv_offset(&self) -> usize {
        COLOUR_OFFSET + 3 * self.sh.coeffs()
    }

    /// Voxel edge per axis, metres.
    pub fn cell_m(&self) -> [f32; 3] {
        [0, 1, 2].map(|k| (self.aabb_max[k] - self.aabb_min[k]) / (self.res[k] - 1) as f32)
    }

    /// Smallest voxel edge, metres.
    pub fn min_cell_m(&self) -> f32 {
        let c = self.cell_m();
        c[0].min(c[1]).min(c[2])
    }

    /// Trilinear resampling onto a new resolution (coarse-to-fine). Raw values are
    /// interpolated, so the field's shape is preserved up to interpolation.
    pub fn resampled(&self, res: [usize; 3]) -> Field {
        let mut out = Field {
            res,
            data: vec![0.0; res[0] * res[1] * res[2] * self.stride],
            ..self.clone()
        };
        let s = self.stride;
        for z in 0..res[2] {
            for y in 0..res[1] {
                for x in 0..res[0] {
                    let g = [x, y, z]
                        .iter()
                        .enumerate()
                        .map(|(k, &i)| i as f32 * (self.res[k] - 1) as f32 / (res[k] - 1) as f32)
                        .collect::<Vec<_>>();
                    let (base, w) = self.corners([g[0], g[1], g[2]]);
                    let o = ((z * res[1] + y) * res[0] + x) * s;
                    for (b, wc) in base.iter().zip(w.iter()) {
                        for c in 0..s {
                            out.data[o + c] += wc * self.data[b + c];
                        }
                    }
                }
            }
        }
        out
    }

    /// Trilinear resampling onto a grid of `res` vertices over another box `aabb` (inside
    /// this one: vertices outside are clamped to the nearest boundary value).
    pub fn resampled_into(&self, aabb: &Aabb, res: [usize; 3]) -> Field {
        let mut out = Field {
            res,
            aabb_min: aabb.min.map(|v| v as f32),
            aabb_max: aabb.max.map(|v| v as f32),
            data: vec![0.0; res[0] * res[1] * res[2] * self.stride],
            ..self.clone()
        };
        let s = self.stride;
        let (cell_old, cell_new) = (self.cell_m(), out.cell_m());
        for z in 0..res[2] {
            for y in 0..res[1] {
                for x in 0..res[0] {
                    let g = [x, y, z];
                    let gc: [f32; 3] = [0, 1, 2].map(|k| {
                        let p = out.aabb_min[k] + g[k] as f32 * cell_new[k];
                        (p - self.aabb_min[k]) / cell_old[k]
                    });
                    let (base, w) = self.corners(gc);
                    let o = ((z * res[1] + y) * res[0] + x) * s;
                    for (b, wc) in base.iter().zip(w.iter()) {
                        for c in 0..s {
                            out.data[o + c] += wc * self.data[b + c];
                        }
                    }
                }
            }
        }
        out
    }

    /// Base offsets (into `data`) and weights of the 8 corners around grid coordinate `g`
    /// (vertex units, clamped into the grid).
    pub fn corners(&self, g: [f32; 3]) -> ([usize; 8], [f32; 8]) {
        let mut i0 = [0usize; 3];
        let mut f = [0f32; 3];
        for k in 0..3 {
            let gk = g[k].clamp(0.0, (self.res[k] - 1) as f32);
            let fl = (gk.floor() as usize).min(self.res[k] - 2);
            i0[k] = fl;
            f[k] = gk - fl as f32;
        }
        let s = self.stride;
        let sy = self.res[0] * s;
        let sz = self.res[1] * sy;
        let b = i0[0] * s + i0[1] * sy + i0[2] * sz;
        let base = [
            b,
            b + s,
            b + sy,
            b + sy + s,
            b + sz,
            b + sz + s,
            b + sz + sy,
            b + sz + sy + s,
        ];
        let (fx, fy, fz) = (f[0], f[1], f[2]);
        let (gx, gy, gz) = (1.0 - fx, 1.0 - fy, 1.0 - fz);
        let w = [
            gx * gy * gz,
            fx * gy * gz,
            gx * fy * gz,
            fx * fy * gz,
            gx * gy * fz,
            fx * gy * fz,
            gx * fy * fz,
            fx * fy * fz,
        ];
        (base, w)
    }
}

/// Empty-space skipping: one flag per grid cell, set when any sample inside the cell could
/// have opacity above a threshold. Because density is softplus of a trilinear raw value, the
/// largest raw value in a cell is at one of its 8 corners, so the test is conservative.
///
/// A second level of flags covers blocks of [`OCC_BLOCK_CELLS`]³ cells (set when any cell in
/// the block is): a ray in an empty block jumps to the block's exit instead of testing every
/// sample in it (see [`Occupancy::empty_until`]). The blocks are derived from the cells by
/// [`Occupancy::full`] and [`Occupancy::update`]; code that edits `occupied` directly calls
/// [`Occupancy::refresh_blocks`].
#[derive(Clone, Debug)]
pub struct Occupancy {
    /// Cells per axis (`field.res - 1`).
    pub cells: [usize; 3],
    pub occupied: Vec<bool>,
    /// Blocks per axis (`ceil(cells / OCC_BLOCK_CELLS)`).
    pub blocks: [usize; 3],
    pub block_occupied: Vec<bool>,
}

/// Cells per side of an occupancy block: at half-voxel sample steps a ray crosses an empty
/// block in ~8 samples, and lego-like scenes leave most 4³ blocks of a footprint-sized grid
/// empty (~10 % of cells occupied).
pub const OCC_BLOCK_CELLS: usize = 4;

/// How far before an empty region's exact exit a skip stops, in cells: f32 rounding of a
/// sample position (~1e-6 m at a few metres) is far below this, so every skipped sample lies
/// inside the empty region by the same test [`Occupancy::empty_until`]'s caller uses.
const SKIP_MARGIN_CELLS: f32 = 1e-2;

impl Occupancy {
    /// Every cell occupied.
    pub fn full(field: &Field) -> Occupancy {
        let cells = field.res.map(|r| r - 1);
        let blocks = cells.map(|c| c.div_ceil(OCC_BLOCK_CELLS));
        Occupancy {
            cells,
            occupied: vec![true; cells[0] * cells[1] * cells[2]],
            blocks,
            block_occupied: vec![true; blocks[0] * blocks[1] * blocks[2]],
        }
    }

    /// Recomputes the block flags from the cell flags.
    pub fn refresh_blocks(&mut self) {
        let cells = self.cells;
        let blocks = cells.map(|c| c.div_ceil(OCC_BLOCK_CELLS));
        self.blocks = blocks;
        self.block_occupied.clear();
        self.block_occupied
            .resize(blocks[0] * blocks[1] * blocks[2], false);
        for z in 0..cells[2] {
            for y in 0..cells[1] {
                let row = &self.occupied[(z * cells[1] + y) * cells[0]..][..cells[0]];
                let brow = ((z / OCC_BLOCK_CELLS) * blocks[1] + y / OCC_BLOCK_CELLS) * blocks[0];
                for (x, &o) in row.iter().enumerate() {
                    if o {
                        self.block_occupied[brow + x / OCC_BLOCK_CELLS] = true;
                    }
                }
            }
        }
    }

    /// For a ray `o + t d` whose sample at parameter `t` lies in the empty cell `i0` (cell
    /// indices as [`Field`]'s trilinear lookup clamps them): a parameter up to which every
    /// sample stays in empty space (the exit of the empty block around the cell, else of the
    /// cell), minus a margin for rounding. `inv_d` is `1 / d` per axis. A return value `≤ t`
    /// means no skip.
    #[inline]
    pub fn empty_until(&self, field: &Field, o: [f32; 3], inv_d: [f32; 3], i0: [usize; 3]) -> f32 {
        let b = i0.map(|i| i / OCC_BLOCK_CELLS);
        let bi = (b[2] * self.blocks[1] + b[1]) * self.blocks[0] + b[0];
        let (lo, hi) = if self.block_occupied[bi] {
            (i0, i0.map(|i| i + 1))
        } else {
            (
                b.map(|i| i * OCC_BLOCK_CELLS),
                [0, 1, 2].map(|k| ((b[k] + 1) * OCC_BLOCK_CELLS).min(self.cells[k])),
            )
        };
        let cell = field.cell_m();
        let mut t_exit = f32::INFINITY;
        for k in 0..3 {
            let g = if inv_d[k] > 0.0 {
                hi[k]
            } else if inv_d[k] < 0.0 {
                lo[k]
            } else {
                continue;
            };
            let plane = field.aabb_min[k] + g as f32 * cell[k];
            t_exit = t_exit.min((plane - o[k]) * inv_d[k]);
        }
        t_exit - SKIP_MARGIN_CELLS * field.min_cell_m()
    }

    /// Marks cells whose largest possible opacity over one step of `step_m` exceeds
    /// `alpha_threshold`.
    pub fn update(&mut self, field: &Field, step_m: f32, alpha_threshold: f32) {
        use rayon::prelude::*;
        let cells = field.res.map(|r| r - 1);
        self.cells = cells;
        self.occupied.resize(cells[0] * cells[1] * cells[2], true);
        let delta = step_m * field.density_scale;
        // α > thr  <=>  softplus(x)·δ > -ln(1-thr)  <=>  x > ln(exp(-ln(1-thr)/δ) - 1).
        let sigma_thr = -(1.0 - alpha_threshold).ln() / delta;
        let raw_thr = sigma_thr.exp_m1().ln() - field.density_shift;
        let s = field.stride;
        let (rx, ry) = (field.res[0], field.res[1]);
        self.occupied
            .par_chunks_mut(cells[0])
            .enumerate()
            .for_each(|(row, out)| {
                let (y, z) = (row % cells[1], row / cells[1]);
                for (x, o) in out.iter_mut().enumerate() {
                    let mut m = f32::NEG_INFINITY;
                    for c in 0..8 {
                        let (dx, dy, dz) = (c & 1, (c >> 1) & 1, (c >> 2) & 1);
                        let v = ((z + dz) * ry + (y + dy)) * rx + x + dx;
                        m = m.max(field.data[v * s]);
                    }
                    *o = m > raw_thr;
                }
            });
        self.refresh_blocks();
    }

    /// Fraction of occupied cells.
    pub fn fill_ratio(&self) -> f64 {
        self.occupied.iter().filter(|&&o| o).count() as f64 / self.occupied.len().max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> Aabb {
        Aabb {
            min: [0.0; 3],
            max: [1.0; 3],
        }
    }

    /// f32 interpolation of a linear function: a few ulps.
    const LIN_TOL: f32 = 1e-5;

    #[test]
    fn upsampling_preserves_linear_fields() {
        let mut f = Field::new(
            &unit_box(),
            [3, 4, 5],
            0.1,
            ShDegree::Zero,
            false,
            0.01,
            0.05,
        );
        for z in 0..5 {
            for y in 0..4 {
                for x in 0..3 {
                    let v = ((z * 4 + y) * 3 + x) * f.stride;
                    f.data[v] = 0.5 * x as f32 / 2.0 + 2.0 * y as f32 / 3.0 - z as f32 / 4.0;
                }
            }
        }
        let g = f.resampled([7, 5, 9]);
        for z in 0..9 {
            for y in 0..5 {
                for x in 0..7 {
                    let want = 0.5 * x as f32 / 6.0 + 2.0 * y as f32 / 4.0 - z as f32 / 8.0;
                    let got = g.data[((z * 5 + y) * 7 + x) * g.stride];
                    assert!(
                        (got - want).abs() < LIN_TOL,
                        "({x},{y},{z}) {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn resampling_into_a_sub_box_preserves_linear_fields() {
        let mut f = Field::new(&unit_box(), [5; 3], 0.25, ShDegree::Zero, false, 0.01, 0.1);
        let lin = |p: [f32; 3]| 0.3 * p[0] - 1.2 * p[1] + 2.0 * p[2];
        for z in 0..5 {
            for y in 0..5 {
                for x in 0..5 {
                    let p = [x, y, z].map(|i| i as f32 * 0.25);
                    f.data[((z * 5 + y) * 5 + x) * f.stride] = lin(p);
                }
            }
        }
        let sub = Aabb {
            min: [0.1, 0.3, 0.0],
            max: [0.7, 0.9, 0.45],
        };
        let g = f.resampled_into(&sub, [7, 4, 3]);
        let cell = g.cell_m();
        for z in 0..3 {
            for y in 0..4 {
                for x in 0..7 {
                    let p = [0, 1, 2].map(|k| g.aabb_min[k] + [x, y, z][k] as f32 * cell[k]);
                    let got = g.data[((z * 4 + y) * 7 + x) * g.stride];
                    assert!(
                        (got - lin(p)).abs() < LIN_TOL,
                        "({x},{y},{z}) {got} vs {} tol {LIN_TOL}",
                        lin(p)
                    );
                }
            }
        }
    }

    #[test]
    fn init_alpha_matches_request() {
        let f = Field::new(&unit_box(), [5; 3], 0.25, ShDegree::One, true, 0.01, 0.1);
        assert_eq!(f.stride, 1 + 12 + 3);
        let sigma = (f.density_shift.exp()).ln_1p();
        let alpha = 1.0 - (-sigma * 0.1 * f.density_scale).exp();
        assert!((alpha - 0.01).abs() < 1e-5, "alpha {alpha} vs 0.01");
        assert_eq!(
            res_for_box(
                &Aabb {
                    min: [0.0; 3],
                    max: [2.0, 1.0, 0.5]
                },
                33
            ),
            [33, 17, 9]
        );
    }
}
