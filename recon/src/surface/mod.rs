//! Surfaces: a NeuS-style signed distance field on the radiance field's voxel grid, rendered
//! with NeuS's unbiased, occlusion-aware weights, trained without masks, and meshed.
//!
//! * [`sdf_field`] — the SDF + colour grid (a [`crate::field::Field`] whose channel 0 is a
//!   signed distance) with NeuS's sphere initialisation and learned sharpness.
//! * [`neus`] — fused per-ray forward/backward kernels: logistic density, discrete opacity
//!   `α = max((Φ_s(f_i) - Φ_s(f_{i+1})) / Φ_s(f_i), 0)`, refinement near the zero crossing.
//! * [`train`] — the trainer: eikonal and curvature regularisers, lazy Adam, coarse-to-fine.
//! * [`mesh`] — ambiguity-free marching (tetrahedral marching cubes), PLY and OBJ writers.
//! * [`eval`] — Chamfer distance and normal consistency against analytic surfaces.
//! * [`bench`] — the surface rows of `parallax bench recon`.
//! * [`stage`] — the surface stage of [`crate::job`]: train, mesh, render, score.

pub mod bench;
pub mod eval;
pub mod mesh;
pub mod neus;
pub mod raster;
pub mod sdf_field;
pub mod stage;
pub mod train;

use crate::error::Result;
use crate::field::Field;
use mesh::{iso_surface, Lattice, Mesh};
use sdf_field::SdfField;

fn lattice_of(field: &Field, upsample: usize) -> Lattice {
    let u = upsample.max(1);
    let c = field.cell_m();
    Lattice {
        res: field.res.map(|r| (r - 1) * u + 1),
        origin: field.aabb_min.map(|v| v as f64),
        cell: c.map(|v| v as f64 / u as f64),
    }
}

/// Values of a scalar function on a lattice (x fastest), in parallel.
fn sample_lattice(lat: &Lattice, f: &(dyn Fn([f32; 3]) -> f32 + Sync)) -> Vec<f32> {
    use rayon::prelude::*;
    let [rx, ry, rz] = lat.res;
    (0..rx * ry * rz)
        .into_par_iter()
        .map(|i| {
            let g = [i % rx, (i / rx) % ry, i / (rx * ry)];
            f([0, 1, 2].map(|k| (lat.origin[k] + g[k] as f64 * lat.cell[k]) as f32))
        })
        .collect()
}

/// The zero level set of the SDF on a lattice `upsample` times finer than the grid (1 = the
/// grid's own vertices), with normals from the SDF gradient and colours from the colour
/// field's view-independent part. World frame and units of the dataset.
pub fn extract_mesh(field: &SdfField, upsample: usize) -> Result<Mesh> {
    let lat = lattice_of(&field.grid, upsample);
    let values = if upsample <= 1 {
        field.sdf_values()
    } else {
        sample_lattice(&lat, &|p| field.sdf_at(p))
    };
    let mut mesh = iso_surface(&values, &lat, 0.0)?;
    mesh.normals = mesh
        .positions
        .iter()
        .map(|&p| {
            let g = field.gradient_at(p);
            let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt().max(1e-12);
            g.map(|v| v / n)
        })
        .collect();
    mesh.colours = mesh
        .positions
        .iter()
        .map(|&p| {
            field
                .colour_at(p)
                .map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
        })
        .collect();
    Ok(mesh)
}

/// Optical thickness of one final voxel on the radiance field's level set: opacity ½.
pub const DENSITY_LEVEL_TAU: f32 = std::f32::consts::LN_2;

/// The radiance field's density level set (where one final voxel of material is half opaque),
/// meshed the same way, for comparison with the SDF. Positions only.
pub fn density_level_set(field: &Field, upsample: usize) -> Result<Mesh> {
    let lat = lattice_of(field, upsample);
    let inv = field.cell_m().map(|c| 1.0 / c);
    let tau = |p: [f32; 3]| {
        let g = [0, 1, 2].map(|k| (p[k] - field.aabb_min[k]) * inv[k]);
        let (b, w) = field.corners(g);
        let raw: f32 = b
            .iter()
            .zip(w.iter())
            .map(|(&b, &w)| w * field.data[b])
            .sum();
        let x = raw + field.density_shift;
        let sp = if x > 15.0 { x } else { x.exp().ln_1p() };
        // σ is per final voxel: the thickness of one final voxel.
        DENSITY_LEVEL_TAU - sp
    };
    let values = sample_lattice(&lat, &tau);
    iso_surface(&values, &lat, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{look_at, Camera};
    use crate::dataset::Aabb;
    use crate::field::ShDegree;
    use crate::train::TrainView;
    use glam::DVec3;
    use train::{SurfaceConfig, SurfaceTrainer};

    /// The bound on the trained sphere's radius.
    const SPHERE_RADIUS_TOL_VOX: f64 = 0.5;

    /// Renders of a textured sphere (alpha = coverage of the pixel-centre ray).
    fn sphere_views(c: DVec3, r: f64, n: usize, px: u32) -> Vec<TrainView> {
        let fx = 0.5 * px as f64 / (0.5 * 50f64.to_radians()).tan();
        let intr = [fx, fx, (px as f64 - 1.0) * 0.5, (px as f64 - 1.0) * 0.5];
        (0..n)
            .map(|i| {
                let az = std::f64::consts::TAU * i as f64 / n as f64;
                let el = (-40.0 + 80.0 * (i as f64 * 0.618_034).fract()).to_radians();
                let eye = 2.6 * DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                let cam =
                    Camera::pinhole(intr, px, px, look_at(eye, DVec3::ZERO, DVec3::Z)).unwrap();
                let rays = cam.rays();
                let npx = rays.len();
                let (mut rgb, mut alpha) = (vec![0f32; 3 * npx], vec![0f32; npx]);
                for k in 0..npx {
                    let o = DVec3::from_array(rays.origins[k].map(|v| v as f64));
                    let d = DVec3::from_array(rays.dirs[k].map(|v| v as f64));
                    let oc = o - c;
                    let b = oc.dot(d);
                    let disc = b * b - (oc.length_squared() - r * r);
                    if disc > 0.0 && -b - disc.sqrt() > 0.0 {
                        let p = o + d * (-b - disc.sqrt());
                        let nrm = (p - c) / r;
                        let chk = 0.5 + 0.5 * (6.0 * nrm.x).sin() * (6.0 * nrm.y).cos();
                        let shade = 0.5 + 0.5 * nrm.dot(DVec3::new(0.3, -0.4, 0.87)).max(0.0);
                        rgb[3 * k] = (shade * (0.2 + 0.7 * chk)) as f32;
                        rgb[3 * k + 1] = (shade * 0.5) as f32;
                        rgb[3 * k + 2] = (shade * (0.9 - 0.6 * chk)) as f32;
                        alpha[k] = 1.0;
                    }
                }
                TrainView {
                    rays,
                    rgb_premul: rgb,
                    alpha: Some(alpha),
                    depth_z: None,
                    valid: None,
                    inpainted: None,
                    fill_always: None,
                    footprint: None,
                }
            })
            .collect()
    }

    /// First zero of the SDF along a ray from the sphere's centre (bisection).
    fn radius_along(f: &SdfField, c: DVec3, d: DVec3, rmax: f64) -> f64 {
        let at = |t: f64| f.sdf_at((c + d * t).to_array().map(|v| v as f32)) as f64;
        let (mut lo, mut hi) = (0.0, rmax);
        if at(lo) >= 0.0 || at(hi) < 0.0 {
            return f64::NAN;
        }
        for _ in 0..40 {
            let m = 0.5 * (lo + hi);
            if at(m) < 0.0 {
                lo = m
            } else {
                hi = m
            }
        }
        0.5 * (lo + hi)
    }

    #[test]
    fn trained_sphere_has_the_true_radius() {
        let (c, r) = (DVec3::new(0.12, -0.06, 0.05), 0.62);
        let views = sphere_views(c, r, 16, 32);
        let aabb = Aabb {
            min: [-1.0; 3],
            max: [1.0; 3],
        };
        let cfg = SurfaceConfig {
            grid_res: 24,
            coarse_res: 16,
            upsample_steps: vec![60],
            steps: 240,
            batch_rays: 1024,
            sh: ShDegree::Zero,
            // The paper's initialisation: the test is of NeuS's optimisation alone.
            init: train::SdfInit::Sphere,
            ..Default::default()
        };
        let mut tr = SurfaceTrainer::new(cfg, aabb, views, [1.0; 3]);
        for _ in 0..240 {
            tr.train_step();
        }
        let voxel = tr.field.final_voxel_m as f64;
        let mut worst: f64 = 0.0;
        let mut sum = 0.0;
        let n = 200;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        for i in 0..n {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let a = golden * i as f64;
            let d = DVec3::new(
                (1.0 - z * z).sqrt() * a.cos(),
                (1.0 - z * z).sqrt() * a.sin(),
                z,
            );
            let e = (radius_along(&tr.field, c, d, 0.85) - r) / voxel;
            assert!(e.is_finite(), "no surface along {d}");
            worst = worst.max(e.abs());
            sum += e;
        }
        eprintln!(
            "sphere: radius error up to {worst:.3} voxel, mean {:.3}, s {:.2} / voxel",
            sum / n as f64,
            tr.field.ln_s.exp()
        );
        assert!(
            worst <= SPHERE_RADIUS_TOL_VOX,
            "radius error up to {worst:.3} voxel (mean {:.3}), s = {} /m",
            sum / n as f64,
            tr.field.s_per_m()
        );
        // The mesh of the trained field is closed.
        let mesh = extract_mesh(&tr.field, 1).unwrap();
        assert_eq!(mesh::open_edges(&mesh), (0, 0));
    }
}
