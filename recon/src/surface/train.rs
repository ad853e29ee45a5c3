//! Training the SDF field: the radiance field's recipe (random rays over all training pixels,
//! a fixed number of lanes with their own random streams and gradient buffers merged in lane
//! order, lazy Adam over touched vertices, coarse-to-fine upsampling, random backgrounds where
//! images have alpha) with NeuS's renderer and two regularisers on the cells the rays touched:
//!
//! * eikonal `λ_eik mean_cells (|∇f| - 1)²` (∇f of the trilinear cell at its centre), which
//!   keeps `f` a distance so the zero level set is well defined;
//! * curvature `λ_curv mean_vertices Σ_axes (Δ²f / h)²` (second differences in voxels), which
//!   smooths the surface without fighting the eikonal term (a plane has none). Off from the
//!   density start (the default): a true SDF has kinks on its medial surfaces, and where two
//!   solids meet (a crease) the kink reaches the surface; smoothing that concave `min` of
//!   distances lowers it, which moves the zero level out of the crease and fills it. On the
//!   procedural scene at grid 32 even `λ_curv = 0.002` doubled the crease error. From NeuS's
//!   sphere it stays on: there the surface has far to travel and needs it (see
//!   [`SPHERE_START_LAMBDA_CURVATURE`]).
//!
//! The photometric loss is `mean_c (C - I)²` averaged over the batch; the sharpness `s` is
//! learned by Adam on `ln s` (NeuS: it grows as the surface sharpens).

use parallax_core::Rng;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::dataset::Aabb;
use crate::field::{res_for_box, ShDegree};
use crate::render::{GradSink, RayGrads, RayOutput};
use crate::train::{
    lazy_adam_step, rendered_from_outputs, LazyAdam, Rendered, StepStats, TrainView, ADAM_B1,
    ADAM_B2, ADAM_EPS,
};

use super::neus::{backward, forward, NeusMarch, NeusPoint};
use super::sdf_field::SdfField;

/// Where the SDF starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdfInit {
    /// NeuS's geometric initialisation: a sphere at the box centre.
    Sphere,
    /// The signed distance to the density level set of a radiance field trained for `steps`
    /// on the same views (the grid machinery's fast geometry; no masks either way). A local
    /// grid moves a surface only about a voxel per few steps, so growing a floor-sized surface
    /// out of a small sphere costs most of the budget; starting near the level set does not.
    DensityField { steps: usize },
}

/// Surface training options.
#[derive(Clone, Debug)]
pub struct SurfaceConfig {
    /// Final vertices along the longest side of the scene box.
    pub grid_res: usize,
    /// Starting vertices along the longest side.
    pub coarse_res: usize,
    /// Steps at which the grid is upsampled (resolutions grow geometrically).
    pub upsample_steps: Vec<usize>,
    pub sh: ShDegree,
    pub steps: usize,
    pub batch_rays: usize,
    /// SDF learning rate in voxels (of the current grid) per step.
    pub lr_sdf_vox: f32,
    pub lr_colour: f32,
    pub lr_ln_s: f32,
    /// Learning rates decay exponentially to this share by the last step.
    pub lr_final_ratio: f32,
    /// Coarse sample spacing in voxels of the current grid.
    pub step_ratio: f32,
    /// Sub-steps of a coarse section near the zero crossing.
    pub refine: usize,
    pub min_transmittance: f32,
    pub lambda_eikonal: f32,
    /// Curvature weight; `None` picks it by the start ([`SurfaceConfig::curvature_weight`]).
    pub lambda_curvature: Option<f32>,
    /// The curvature weight falls linearly to 0 by this share of the steps (Neuralangelo's
    /// schedule: smooth early, let creases and edges form late); 0 keeps it constant.
    pub curvature_anneal_share: f32,
    /// Initial sharpness, per final voxel (1 / width of the logistic density).
    pub s_init_vox: f32,
    /// The sharpness floor reached after `s_anneal_share` of the steps (see `s_floor`).
    pub s_floor_final_vox: f32,
    pub s_anneal_share: f32,
    pub init: SdfInit,
    /// Radius of the initial sphere as a share of the box's smallest half-extent.
    pub init_radius_share: f64,
    pub random_background: bool,
    pub seed: u64,
    pub lanes: usize,
}

impl Default for SurfaceConfig {
    fn default() -> Self {
        SurfaceConfig {
            grid_res: 64,
            coarse_res: 32,
            upsample_steps: vec![150],
            sh: ShDegree::Zero,
            steps: 900,
            batch_rays: 4096,
            lr_sdf_vox: 0.5,
            lr_colour: 0.2,
            lr_ln_s: 0.05,
            lr_final_ratio: 0.2,
            step_ratio: 1.0,
            refine: 4,
            min_transmittance: 1e-3,
            lambda_eikonal: 0.1,
            lambda_curvature: None,
            curvature_anneal_share: 0.0,
            // NeuS starts at a width of about 1/40 of the scene, a voxel or two here.
            s_init_vox: 0.3,
            // An eighth of a voxel, half a refined section (a quarter voxel). The photometric
            // gradient pulls s down (partly-covered silhouette pixels favour a soft density),
            // so the floor sets the final sharpness; measured at grid 32 without curvature:
            // Chamfer 0.48 voxel at 2, 0.40 at 4, 0.34 at 8 (and fewer samples per ray: rays
            // turn opaque sooner).
            s_floor_final_vox: 8.0,
            s_anneal_share: 0.5,
            init: SdfInit::DensityField { steps: 300 },
            init_radius_share: 0.5,
            random_background: true,
            seed: 0,
            lanes: crate::train::DEFAULT_LANES,
        }
    }
}

/// Curvature weight from NeuS's sphere: the surface travels many voxels, and a grid vertex
/// moves only where rays see it, so without smoothing it grows unevenly (the trained-sphere
/// test: radius error up to 3.6 voxels at 0, 0.26 at 0.02).
pub const SPHERE_START_LAMBDA_CURVATURE: f32 = 0.02;
/// Curvature weight from the density start: the surface is already within a voxel or two,
/// and smoothing only fills creases (procedural scene, 64² views, grid 32, 200 steps: mean
/// Chamfer 0.93 voxel at 0.02, 0.65 at 0.002, 0.55 annealed from 0.02 to 0 over half the
/// steps, 0.40 at 0; crease error 2.03 → 0.40 voxel).
pub const DENSITY_START_LAMBDA_CURVATURE: f32 = 0.0;

impl SurfaceConfig {
    /// The curvature weight before annealing: `lambda_curvature`, or by the start.
    pub fn curvature_weight(&self) -> f32 {
        self.lambda_curvature.unwrap_or(match self.init {
            SdfInit::Sphere => SPHERE_START_LAMBDA_CURVATURE,
            SdfInit::DensityField { .. } => DENSITY_START_LAMBDA_CURVATURE,
        })
    }
}

/// Attempts per batch slot to find a pixel that supervises.
const SAMPLE_TRIES: usize = 8;

struct Worker {
    sink: GradSink,
    pts: Vec<NeusPoint>,
    d_ln_s: f32,
    stats: StepStats,
}

/// The surface trainer.
pub struct SurfaceTrainer {
    pub cfg: SurfaceConfig,
    pub field: SdfField,
    pub views: Vec<TrainView>,
    pub background: [f32; 3],
    pub step: usize,
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    s_adam: (f32, f32, i32),
    workers: Vec<Worker>,
    cum: Vec<usize>,
    aabb: Aabb,
    /// Scratch: regulariser gradient of the SDF per vertex.
    reg: Vec<f32>,
}

fn res_schedule(cfg: &SurfaceConfig) -> Vec<(usize, usize)> {
    let n = cfg.upsample_steps.len();
    cfg.upsample_steps
        .iter()
        .enumerate()
        .map(|(i, &s)| {
            let f = (i + 1) as f64 / n as f64;
            let r = cfg.coarse_res as f64 * (cfg.grid_res as f64 / cfg.coarse_res as f64).powf(f);
            (s, r.round() as usize)
        })
        .collect()
}

impl SurfaceTrainer {
    pub fn new(
        cfg: SurfaceConfig,
        aabb: Aabb,
        views: Vec<TrainView>,
        background: [f32; 3],
    ) -> Self {
        let start = if cfg.upsample_steps.is_empty() {
            cfg.grid_res
        } else {
            cfg.coarse_res
        };
        let final_res = res_for_box(&aabb, cfg.grid_res);
        let ext = [0, 1, 2].map(|k| aabb.max[k] - aabb.min[k]);
        let final_voxel = ext[0] / (final_res[0] - 1) as f64;
        let centre = [0, 1, 2].map(|k| 0.5 * (aabb.min[k] + aabb.max[k]));
        let half_min = 0.5 * ext.iter().cloned().fold(f64::INFINITY, f64::min);
        let field = SdfField::sphere(
            &aabb,
            res_for_box(&aabb, start),
            final_voxel,
            cfg.sh,
            centre,
            cfg.init_radius_share * half_min,
            cfg.s_init_vox as f64,
        );
        let mut field = field;
        if let SdfInit::DensityField { steps } = cfg.init {
            let rf = crate::train::TrainConfig {
                grid_res: cfg.coarse_res,
                coarse_res: (cfg.coarse_res / 2).max(4),
                upsample_steps: vec![steps / 6],
                steps,
                seed: cfg.seed,
                ..Default::default()
            };
            let mut tr = crate::train::Trainer::new(rf, aabb, views.clone(), background);
            for _ in 0..steps {
                tr.train_step();
            }
            init_from_density(&mut field, &tr.field);
        }
        let workers = (0..cfg.lanes.max(1))
            .map(|_| Worker {
                sink: GradSink::new(&field.grid),
                pts: Vec::new(),
                d_ln_s: 0.0,
                stats: StepStats::default(),
            })
            .collect();
        let mut cum = vec![0usize];
        for v in &views {
            cum.push(cum.last().copied().unwrap_or(0) + v.rays.len());
        }
        let n = field.grid.data.len();
        let nv = field.grid.vertices();
        SurfaceTrainer {
            cfg,
            views,
            background,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            s_adam: (0.0, 0.0, 0),
            workers,
            cum,
            aabb,
            reg: vec![0.0; nv],
            field,
        }
    }

    /// The current floor of `ln(s · final voxel)`.
    pub fn s_floor(&self) -> f32 {
        let f = (self.step as f32 / (self.cfg.s_anneal_share * self.cfg.steps as f32).max(1.0))
            .min(1.0);
        let (a, b) = (self.cfg.s_init_vox.ln(), self.cfg.s_floor_final_vox.ln());
        a + (b - a).max(0.0) * f
    }

    /// Coarse sample spacing at the current resolution, metres.
    pub fn step_m(&self) -> f32 {
        self.cfg.step_ratio * self.field.grid.min_cell_m()
    }

    /// March parameters for evaluation renders.
    pub fn eval_march(&self, bg: [f32; 3]) -> NeusMarch {
        NeusMarch {
            step_m: self.step_m(),
            refine: self.cfg.refine,
            min_transmittance: self.cfg.min_transmittance,
            jitter: 0.5,
            bg,
        }
    }

    fn maybe_upsample(&mut self) {
        for (s, r) in res_schedule(&self.cfg) {
            if s != self.step {
                continue;
            }
            let res = res_for_box(&self.aabb, r);
            if res == self.field.grid.res {
                continue;
            }
            self.field = self.field.resampled(res);
            let n = self.field.grid.data.len();
            self.m = vec![0.0; n];
            self.v = vec![0.0; n];
            self.t = 0;
            self.reg = vec![0.0; self.field.grid.vertices()];
            for w in &mut self.workers {
                w.sink = GradSink::new(&self.field.grid);
            }
        }
    }

    /// The curvature weight at the current step (see `curvature_anneal_share`).
    pub fn lambda_curvature_now(&self) -> f32 {
        let share = self.cfg.curvature_anneal_share;
        let w = self.cfg.curvature_weight();
        if share <= 0.0 {
            return w;
        }
        let f = self.step as f32 / (share * self.cfg.steps as f32).max(1.0);
        w * (1.0 - f).max(0.0)
    }

    fn lr_scale(&self) -> f32 {
        let f = self.step as f32 / self.cfg.steps.max(1) as f32;
        self.cfg.lr_final_ratio.powf(f.min(1.0))
    }

    /// One optimisation step.
    pub fn train_step(&mut self) -> StepStats {
        self.maybe_upsample();
        let march = NeusMarch {
            step_m: self.step_m(),
            refine: self.cfg.refine,
            min_transmittance: self.cfg.min_transmittance,
            jitter: 0.0,
            bg: self.background,
        };
        let lanes = self.workers.len();
        let per_lane = self.cfg.batch_rays.div_ceil(lanes);
        let inv_b = 1.0 / self.cfg.batch_rays as f32;
        let total_px = self.cum.last().copied().unwrap_or(0) as u64;
        let (cfg, field, views, cum, step) =
            (&self.cfg, &self.field, &self.views, &self.cum, self.step);
        self.workers.par_iter_mut().enumerate().for_each(|(ti, w)| {
            let mut rng = Rng::derive(cfg.seed, (step as u64) << 8 | ti as u64);
            for _ in 0..per_lane {
                let Some((vi, pi)) = pick(views, cum, total_px, &mut rng) else {
                    continue;
                };
                let v = &views[vi];
                let mut m = march;
                m.jitter = rng.uniform() as f32;
                let a = v.alpha.as_ref().map_or(1.0, |a| a[pi]);
                if cfg.random_background && v.alpha.is_some() {
                    m.bg = [0; 3].map(|_| rng.uniform() as f32);
                }
                let target = [0, 1, 2].map(|c| v.rgb_premul[3 * pi + c] + (1.0 - a) * m.bg[c]);
                let (o, d) = (v.rays.origins[pi], v.rays.dirs[pi]);
                let out = forward(field, o, d, &m, &mut w.pts);
                let mut g = RayGrads::default();
                let mut se = 0.0;
                for c in 0..3 {
                    let r = out.rgb[c] - target[c];
                    se += r * r;
                    g.d_rgb[c] = 2.0 * r / 3.0 * inv_b;
                }
                w.d_ln_s += backward(field, o, d, &m, &w.pts, &g, &mut w.sink);
                w.stats.rgb_mse += (se / 3.0) as f64;
                w.stats.rays += 1;
                w.stats.samples += out.samples as u64;
            }
        });
        let mut stats = StepStats::default();
        let mut d_ln_s = 0.0;
        for w in &mut self.workers {
            stats.rgb_mse += w.stats.rgb_mse;
            stats.rays += w.stats.rays;
            stats.samples += w.stats.samples;
            w.stats = StepStats::default();
            d_ln_s += w.d_ln_s;
            w.d_ln_s = 0.0;
        }
        if stats.rays > 0 {
            stats.rgb_mse /= stats.rays as f64;
        }
        self.merge_and_update(d_ln_s);
        self.step += 1;
        stats
    }

    fn merge_and_update(&mut self, d_ln_s: f32) {
        let ls = self.lr_scale();
        let lambda_curv = self.lambda_curvature_now();
        let lr_f = self.cfg.lr_sdf_vox * self.field.grid.min_cell_m() * ls;
        let lr_c = self.cfg.lr_colour * ls;
        let stride = self.field.grid.stride;
        let nv = self.field.grid.vertices();
        // Merge lanes into lane 0 in lane order (deterministic for any thread count).
        let (first, rest) = self.workers.split_at_mut(1);
        let s0 = &mut first[0].sink;
        const CHUNK: usize = 4096;
        s0.grad
            .par_chunks_mut(CHUNK * stride)
            .zip(s0.touched.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(ci, (g0, t0))| {
                for w in rest.iter() {
                    let g1 = &w.sink.grad[ci * CHUNK * stride..];
                    let t1 = &w.sink.touched[ci * CHUNK..];
                    for v in 0..t0.len() {
                        if t1[v] {
                            for c in 0..stride {
                                g0[v * stride + c] += g1[v * stride + c];
                            }
                            t0[v] = true;
                        }
                    }
                }
            });
        for w in rest.iter_mut() {
            w.sink
                .grad
                .par_chunks_mut(CHUNK * stride)
                .zip(w.sink.touched.par_chunks_mut(CHUNK))
                .for_each(|(g, t)| {
                    for v in 0..t.len() {
                        if t[v] {
                            t[v] = false;
                            g[v * stride..(v + 1) * stride]
                                .iter_mut()
                                .for_each(|x| *x = 0.0);
                        }
                    }
                });
        }
        // Regularisers on the cells with a touched corner.
        let sdf: Vec<f32> = self
            .field
            .grid
            .data
            .iter()
            .step_by(stride)
            .copied()
            .collect();
        let h = self.field.grid.cell_m();
        regularise(
            &sdf,
            self.field.grid.res,
            h,
            &s0.touched,
            self.cfg.lambda_eikonal,
            lambda_curv,
            &mut self.reg,
        );
        for v in 0..nv {
            if self.reg[v] != 0.0 {
                s0.grad[v * stride] += self.reg[v];
                s0.touched[v] = true;
                self.reg[v] = 0.0;
            }
        }
        // Lazy Adam.
        self.t += 1;
        let t = self.t;
        lazy_adam_step(
            &mut self.field.grid.data,
            &mut self.m,
            &mut self.v,
            &mut s0.grad,
            &mut s0.touched,
            LazyAdam {
                stride,
                chunk_voxels: CHUNK,
                t,
                lr_first: lr_f,
                lr_rest: lr_c,
            },
        );
        let (sm, sv, st) = &mut self.s_adam;
        *st += 1;
        *sm = ADAM_B1 * *sm + (1.0 - ADAM_B1) * d_ln_s;
        *sv = ADAM_B2 * *sv + (1.0 - ADAM_B2) * d_ln_s * d_ln_s;
        let (b1, b2) = (1.0 - ADAM_B1.powi(*st), 1.0 - ADAM_B2.powi(*st));
        self.field.ln_s -= self.cfg.lr_ln_s * ls * (*sm / b1) / ((*sv / b2).sqrt() + ADAM_EPS);
        // A rising floor on the sharpness: blurring the density is a shortcut the loss takes
        // while the surface is still in the wrong place (more opacity everywhere at once),
        // which stalls the geometry on a grid (NeuS's s rises monotonically when training
        // works). The floor climbs geometrically from `s_init_vox` to `s_floor_final_vox`
        // over the first `s_anneal_share` of training; above it `s` is learned.
        self.field.ln_s = self.field.ln_s.max(self.s_floor());
    }

    /// Renders colour (on `bg`), z-depth and opacity of a camera.
    pub fn render(&self, cam: &Camera, bg: [f32; 3]) -> Rendered {
        render_surface(&self.field, cam, &self.eval_march(bg))
    }
}

/// Renders every pixel of `cam` with NeuS's weights.
pub fn render_surface(field: &SdfField, cam: &Camera, march: &NeusMarch) -> Rendered {
    let rays = cam.rays();
    let outs: Vec<RayOutput> = (0..rays.len())
        .into_par_iter()
        .map_init(Vec::new, |pts, i| {
            if rays.z_per_t[i] == 0.0 {
                return RayOutput {
                    rgb: march.bg,
                    mv_rgb: march.bg,
                    ..Default::default()
                };
            }
            forward(field, rays.origins[i], rays.dirs[i], march, pts)
        })
        .collect();
    let m = crate::render::March {
        step_m: march.step_m,
        near_m: 0.0,
        min_transmittance: march.min_transmittance,
        jitter: march.jitter,
        bg: march.bg,
        dist_norm_m: 1.0,
    };
    rendered_from_outputs(&field.grid, &rays, cam, &m, &outs)
}

/// Sets the SDF channel of `field` to the signed distance (metres, chamfer distance
/// transform over the 26-neighbourhood, within a few per cent of Euclidean) to the boundary
/// of the radiance field's occupied region (one final voxel at least half opaque).
pub fn init_from_density(field: &mut SdfField, density: &crate::field::Field) {
    let res = field.grid.res;
    let [rx, ry, rz] = res;
    let n = rx * ry * rz;
    let cell = field.grid.cell_m();
    let origin = field.grid.aabb_min;
    let inv = density.cell_m().map(|c| 1.0 / c);
    let inside: Vec<bool> = (0..n)
        .map(|i| {
            let g = [i % rx, (i / rx) % ry, i / (rx * ry)];
            let p = [0, 1, 2].map(|k| origin[k] + g[k] as f32 * cell[k]);
            let gd = [0, 1, 2].map(|k| (p[k] - density.aabb_min[k]) * inv[k]);
            let (b, w) = density.corners(gd);
            let raw: f32 = b
                .iter()
                .zip(w.iter())
                .map(|(&b, &w)| w * density.data[b])
                .sum();
            let x = raw + density.density_shift;
            let sp = if x > 15.0 { x } else { x.exp().ln_1p() };
            sp > super::DENSITY_LEVEL_TAU
        })
        .collect();
    let dist_to = |target: bool| -> Vec<f32> {
        // Distance from each vertex to the nearest vertex with `inside == target`.
        let mut d: Vec<f32> = inside
            .iter()
            .map(|&v| if v == target { 0.0 } else { f32::INFINITY })
            .collect();
        let offs: Vec<([i64; 3], f32)> = (-1i64..=1)
            .flat_map(|z| (-1i64..=1).flat_map(move |y| (-1i64..=1).map(move |x| [x, y, z])))
            .filter(|o| *o != [0, 0, 0])
            .map(|o| {
                let l = [0, 1, 2].map(|k| o[k] as f32 * cell[k]);
                (o, (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt())
            })
            .collect();
        let before = |o: &[i64; 3]| (o[2], o[1], o[0]) < (0, 0, 0);
        for pass in 0..2 {
            let order: Box<dyn Iterator<Item = usize>> = if pass == 0 {
                Box::new(0..n)
            } else {
                Box::new((0..n).rev())
            };
            for i in order {
                let g = [
                    (i % rx) as i64,
                    ((i / rx) % ry) as i64,
                    (i / (rx * ry)) as i64,
                ];
                let mut best = d[i];
                for (o, l) in &offs {
                    if before(o) != (pass == 0) {
                        continue;
                    }
                    let q = [g[0] + o[0], g[1] + o[1], g[2] + o[2]];
                    if q.iter()
                        .zip(res.iter())
                        .any(|(&c, &r)| c < 0 || c >= r as i64)
                    {
                        continue;
                    }
                    let j = ((q[2] as usize * ry) + q[1] as usize) * rx + q[0] as usize;
                    best = best.min(d[j] + l);
                }
                d[i] = best;
            }
        }
        d
    };
    let (to_in, to_out) = (dist_to(true), dist_to(false));
    if to_in.iter().all(|v| !v.is_finite()) || to_out.iter().all(|v| !v.is_finite()) {
        return; // Nothing (or everything) occupied: keep the sphere.
    }
    let half = 0.5 * cell[0].min(cell[1]).min(cell[2]);
    let s = field.grid.stride;
    for i in 0..n {
        field.grid.data[i * s] = if inside[i] {
            half - to_out[i]
        } else {
            to_in[i] - half
        };
    }
}

fn pick(views: &[TrainView], cum: &[usize], total: u64, rng: &mut Rng) -> Option<(usize, usize)> {
    if total == 0 {
        return None;
    }
    for _ in 0..SAMPLE_TRIES {
        let flat = rng.below(total) as usize;
        let vi = cum.partition_point(|&c| c <= flat) - 1;
        let pi = flat - cum[vi];
        let v = &views[vi];
        if v.rays.z_per_t[pi] == 0.0 || v.valid.as_ref().is_some_and(|m| m[pi] <= 0.0) {
            continue;
        }
        return Some((vi, pi));
    }
    None
}

/// Eikonal and curvature gradients of the SDF (`sdf`, metres, one per vertex) over the cells
/// with a touched corner, added into `out` (per vertex). Returns the two losses.
pub fn regularise(
    sdf: &[f32],
    res: [usize; 3],
    h: [f32; 3],
    touched: &[bool],
    lambda_eik: f32,
    lambda_curv: f32,
    out: &mut [f32],
) -> (f32, f32) {
    let [rx, ry, rz] = res;
    let idx = |x: usize, y: usize, z: usize| (z * ry + y) * rx + x;
    let mut cells = Vec::new();
    for z in 0..rz - 1 {
        for y in 0..ry - 1 {
            for x in 0..rx - 1 {
                let any =
                    (0..8).any(|c| touched[idx(x + (c & 1), y + ((c >> 1) & 1), z + (c >> 2))]);
                if any {
                    cells.push((x, y, z));
                }
            }
        }
    }
    let (mut le, mut lc) = (0f32, 0f32);
    if cells.is_empty() {
        return (le, lc);
    }
    let inv_n = 1.0 / cells.len() as f32;
    if lambda_eik > 0.0 {
        for &(x, y, z) in &cells {
            let v = |c: usize| idx(x + (c & 1), y + ((c >> 1) & 1), z + (c >> 2));
            // Gradient at the cell centre: mean of the 4 edge differences per axis.
            let mut g = [0f32; 3];
            for k in 0..3 {
                let bit = 1 << k;
                let mut acc = 0.0;
                for c in 0..8 {
                    if c & bit == 0 {
                        acc += sdf[v(c | bit)] - sdf[v(c)];
                    }
                }
                g[k] = acc / (4.0 * h[k]);
            }
            let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            le += (n - 1.0) * (n - 1.0) * inv_n;
            if n < 1e-12 {
                continue;
            }
            let dn = lambda_eik * inv_n * 2.0 * (n - 1.0) / n;
            for k in 0..3 {
                let bit = 1 << k;
                let coef = dn * g[k] / (4.0 * h[k]);
                for c in 0..8 {
                    if c & bit == 0 {
                        out[v(c | bit)] += coef;
                        out[v(c)] -= coef;
                    }
                }
            }
        }
    }
    if lambda_curv > 0.0 {
        // Second differences centred on each interior corner-0 vertex of the active cells.
        let hmin = h[0].min(h[1]).min(h[2]);
        for &(x, y, z) in &cells {
            let c = [x, y, z];
            for k in 0..3 {
                if c[k] == 0 {
                    continue;
                }
                let mut lo = c;
                lo[k] -= 1;
                let mut hi = c;
                hi[k] += 1;
                let (a, b, e) = (
                    idx(lo[0], lo[1], lo[2]),
                    idx(x, y, z),
                    idx(hi[0], hi[1], hi[2]),
                );
                let r = (sdf[a] - 2.0 * sdf[b] + sdf[e]) / hmin;
                lc += r * r * inv_n;
                let gr = lambda_curv * inv_n * 2.0 * r / hmin;
                out[a] += gr;
                out[b] -= 2.0 * gr;
                out[e] += gr;
            }
        }
    }
    (le, lc)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Analytic vs central differences in f64-accumulated f32 sums.
    const GRAD_REL_TOL: f64 = 2e-3;

    #[test]
    fn regulariser_gradients_match_finite_differences() {
        let res = [5, 4, 6];
        let h = [0.1f32, 0.12, 0.09];
        let n = res[0] * res[1] * res[2];
        let mut rng = Rng::new(9);
        let mut sdf: Vec<f32> = (0..n).map(|_| rng.range(-0.3, 0.3) as f32).collect();
        let mut touched = vec![false; n];
        for i in (0..n).step_by(3) {
            touched[i] = true;
        }
        for &(le, lc) in &[(1.0f32, 0.0f32), (0.0, 1.0), (0.7, 0.4)] {
            let mut g = vec![0f32; n];
            regularise(&sdf, res, h, &touched, le, lc, &mut g);
            let loss = |s: &[f32]| {
                let mut scratch = vec![0f32; n];
                let (a, b) = regularise(s, res, h, &touched, 1.0, 1.0, &mut scratch);
                (le * a + lc * b) as f64
            };
            let max_g = g.iter().fold(0f32, |a, b| a.max(b.abs())) as f64;
            let mut checked = 0;
            for i in 0..n {
                if (g[i] as f64).abs() < 0.05 * max_g {
                    continue;
                }
                let x0 = sdf[i];
                let mut fd = |eps: f32| {
                    sdf[i] = x0 + eps;
                    let lp = loss(&sdf);
                    sdf[i] = x0 - eps;
                    let lm = loss(&sdf);
                    sdf[i] = x0;
                    (lp - lm) / (2.0 * eps as f64)
                };
                let num = (4.0 * fd(5e-3) - fd(1e-2)) / 3.0;
                let rel = (g[i] as f64 - num).abs() / num.abs().max(g[i].abs() as f64);
                assert!(
                    rel < GRAD_REL_TOL,
                    "λ ({le},{lc}) vertex {i}: {} vs {num}",
                    g[i]
                );
                checked += 1;
            }
            assert!(checked > 10, "only {checked} checked");
        }
    }
}
