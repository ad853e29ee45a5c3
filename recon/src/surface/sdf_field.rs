//! The SDF grid: the radiance field's dense vertex grid ([`Field`]) with channel 0 holding a
//! signed distance in metres (negative inside) instead of a raw density, followed by the same
//! colour features (SH degree 0 or 1, sigmoid-activated). Values are interpolated trilinearly,
//! so the SDF is continuous and its gradient is the analytic gradient of the trilinear cell.
//! NeuS's sharpness `s` (the inverse width of the logistic density) is stored as `ln_s` in
//! units of 1 / final voxel, so it keeps its meaning when the grid is upsampled.

use crate::dataset::Aabb;
use crate::field::{Field, ShDegree, COLOUR_OFFSET};

/// The SDF + colour grid and the learned sharpness.
#[derive(Clone, Debug)]
pub struct SdfField {
    /// Channel 0: SDF in metres; channels 1..: colour features as in the radiance field.
    pub grid: Field,
    /// `ln(s · final_voxel_m)`.
    pub ln_s: f32,
    /// Voxel edge of the final grid (the unit of `s`, of regularisers and of reports).
    pub final_voxel_m: f32,
}

impl SdfField {
    /// NeuS's geometric initialisation: the SDF of a sphere (`|p - c| - r`), colour features 0
    /// (grey), sharpness `s_init_vox` per final voxel.
    pub fn sphere(
        aabb: &Aabb,
        res: [usize; 3],
        final_voxel_m: f64,
        sh: ShDegree,
        centre: [f64; 3],
        radius_m: f64,
        s_init_vox: f64,
    ) -> SdfField {
        // The density constants of `Field` are unused here; any valid values will do.
        let mut grid = Field::new(aabb, res, final_voxel_m, sh, false, 0.5, final_voxel_m);
        let cell = grid.cell_m();
        let s = grid.stride;
        for z in 0..res[2] {
            for y in 0..res[1] {
                for x in 0..res[0] {
                    let p = [x, y, z].map(|i| i as f64);
                    let q = [0, 1, 2].map(|k| grid.aabb_min[k] as f64 + p[k] * cell[k] as f64);
                    let r = ((q[0] - centre[0]).powi(2)
                        + (q[1] - centre[1]).powi(2)
                        + (q[2] - centre[2]).powi(2))
                    .sqrt();
                    grid.data[((z * res[1] + y) * res[0] + x) * s] = (r - radius_m) as f32;
                }
            }
        }
        SdfField {
            grid,
            ln_s: s_init_vox.ln() as f32,
            final_voxel_m: final_voxel_m as f32,
        }
    }

    /// Sharpness `s`, 1 / metre.
    pub fn s_per_m(&self) -> f32 {
        self.ln_s.exp() / self.final_voxel_m
    }

    /// Grid coordinate (vertex units) of a world point.
    pub fn grid_coord(&self, p: [f32; 3]) -> [f32; 3] {
        let c = self.grid.cell_m();
        [0, 1, 2].map(|k| (p[k] - self.grid.aabb_min[k]) / c[k])
    }

    /// Trilinear SDF at `p`, metres (clamped to the box).
    pub fn sdf_at(&self, p: [f32; 3]) -> f32 {
        let (base, w) = self.grid.corners(self.grid_coord(p));
        base.iter()
            .zip(w.iter())
            .map(|(&b, &wc)| wc * self.grid.data[b])
            .sum()
    }

    /// Gradient of the trilinear SDF at `p` (dimensionless; unit length for a true SDF).
    pub fn gradient_at(&self, p: [f32; 3]) -> [f32; 3] {
        let g = self.grid_coord(p);
        let mut i0 = [0usize; 3];
        let mut f = [0f32; 3];
        for k in 0..3 {
            let gk = g[k].clamp(0.0, (self.grid.res[k] - 1) as f32);
            let fl = (gk.floor() as usize).min(self.grid.res[k] - 2);
            i0[k] = fl;
            f[k] = gk - fl as f32;
        }
        let v = |dx: usize, dy: usize, dz: usize| {
            let r = self.grid.res;
            self.grid.data
                [(((i0[2] + dz) * r[1] + i0[1] + dy) * r[0] + i0[0] + dx) * self.grid.stride]
        };
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let c = self.grid.cell_m();
        let (fx, fy, fz) = (f[0], f[1], f[2]);
        let gx = lerp(
            lerp(v(1, 0, 0) - v(0, 0, 0), v(1, 1, 0) - v(0, 1, 0), fy),
            lerp(v(1, 0, 1) - v(0, 0, 1), v(1, 1, 1) - v(0, 1, 1), fy),
            fz,
        );
        let gy = lerp(
            lerp(v(0, 1, 0) - v(0, 0, 0), v(1, 1, 0) - v(1, 0, 0), fx),
            lerp(v(0, 1, 1) - v(0, 0, 1), v(1, 1, 1) - v(1, 0, 1), fx),
            fz,
        );
        let gz = lerp(
            lerp(v(0, 0, 1) - v(0, 0, 0), v(1, 0, 1) - v(1, 0, 0), fx),
            lerp(v(0, 1, 1) - v(0, 1, 0), v(1, 1, 1) - v(1, 1, 0), fx),
            fy,
        );
        [gx / c[0], gy / c[1], gz / c[2]]
    }

    /// View-independent (DC) colour at `p`, [0, 1].
    pub fn colour_at(&self, p: [f32; 3]) -> [f32; 3] {
        let (base, w) = self.grid.corners(self.grid_coord(p));
        let nsh = self.grid.sh.coeffs();
        [0, 1, 2].map(|ch| {
            let z: f32 = base
                .iter()
                .zip(w.iter())
                .map(|(&b, &wc)| wc * self.grid.data[b + COLOUR_OFFSET + ch * nsh])
                .sum();
            1.0 / (1.0 + (-z).exp())
        })
    }

    /// The SDF values of every vertex (x fastest), metres.
    pub fn sdf_values(&self) -> Vec<f32> {
        self.grid
            .data
            .iter()
            .step_by(self.grid.stride)
            .copied()
            .collect()
    }

    /// Trilinear resampling onto a new resolution (coarse-to-fine).
    pub fn resampled(&self, res: [usize; 3]) -> SdfField {
        SdfField {
            grid: self.grid.resampled(res),
            ..self.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Trilinear interpolation of |p| - r between vertices 1/16 m apart near r = 0.5 m is off
    /// by at most h²/(8 r) · 3 ≈ 3 mm; gradients by about h / r.
    const SPHERE_SDF_TOL_M: f32 = 4e-3;
    const SPHERE_GRAD_TOL: f32 = 0.15;

    #[test]
    fn sphere_init_is_a_distance_field() {
        let aabb = Aabb {
            min: [-1.0; 3],
            max: [1.0; 3],
        };
        let f = SdfField::sphere(
            &aabb,
            [33; 3],
            1.0 / 16.0,
            ShDegree::Zero,
            [0.0; 3],
            0.5,
            0.3,
        );
        for p in [[0.3f32, 0.2, 0.1], [-0.6, 0.1, 0.4], [0.05, -0.7, -0.2]] {
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let got = f.sdf_at(p);
            assert!((got - (r - 0.5)).abs() < SPHERE_SDF_TOL_M, "{p:?}: {got}");
            let g = f.gradient_at(p);
            for k in 0..3 {
                assert!(
                    (g[k] - p[k] / r).abs() < SPHERE_GRAD_TOL,
                    "{p:?}: grad {g:?}"
                );
            }
        }
        assert!((f.s_per_m() - 0.3 * 16.0).abs() < 1e-4);
    }
}
