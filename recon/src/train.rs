//! Training the voxel radiance field: random rays over all training pixels, fused per-ray
//! forward/backward on every core (the batch split into a fixed number of lanes, each with its
//! own random stream and gradient buffer, merged sparsely in lane order, so the result does not
//! depend on the thread count),
//! lazy Adam over the touched vertices, occupancy-grid empty-space skipping, coarse-to-fine
//! upsampling, random background colours.
//!
//! Losses per ray (averaged over the batch): photometric `mean_c (C - I)²`; depth
//! `λ_depth ((z - z_gt) / norm)²` (metric) or with a per-view scale `s_n` refitted every step
//! (scale-invariant); Mip-NeRF 360 distortion `λ_dist L_d`; optional density TV on touched
//! vertices. For object removal (Weder et al.), pixels flagged as inpainted supervise only
//! while their view is in the set P, weighted by the view's confidence `e^{-u_n}`, and train the
//! view-independent MV colour with `e^{-u_n} mean_c (C_mv - Î)² + λ_reg u_n` (observed pixels
//! train it at weight 1; its gradient never reaches density). With `robust_c > 0` the
//! photometric loss is Cauchy, `c² ln(1 + e / c²)` of the per-ray mean squared error `e`, so
//! rays that disagree with the consensus (moving objects) lose weight `1 / (1 + e / c²)`; the
//! ray's depth gradient gets the same weight.

use parallax_core::{ImageF32, Rng};
use rayon::prelude::*;

use crate::camera::{Camera, Rays};
use crate::dataset::{Aabb, View};
use crate::field::{res_for_box, Field, Occupancy, ShDegree};
use crate::render::{backward, forward, GradSink, March, RayGrads, RayOutput, Sample};

/// How depth supervises the field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthLoss {
    /// Squared error of z-depth, metres normalised by the scene diagonal.
    Metric,
    /// As metric after a per-view scale fitted to the rendered depth (monocular depth).
    ScaleInvariant,
}

/// Training options.
#[derive(Clone, Debug)]
pub struct TrainConfig {
    /// Final vertices along the longest side of the scene box.
    pub grid_res: usize,
    /// Starting vertices along the longest side (coarse-to-fine).
    pub coarse_res: usize,
    /// Steps at which the grid is upsampled; resolutions grow geometrically from
    /// `coarse_res` to `grid_res` over these steps.
    pub upsample_steps: Vec<usize>,
    pub sh: ShDegree,
    pub steps: usize,
    pub batch_rays: usize,
    pub lr_density: f32,
    pub lr_colour: f32,
    /// Learning rates decay exponentially to this share by the last step.
    pub lr_final_ratio: f32,
    /// Sample spacing in voxels of the current grid.
    pub step_ratio: f32,
    /// Opacity of one final-resolution step in empty space at start.
    pub alpha_init: f32,
    pub min_transmittance: f32,
    /// Steps between occupancy-grid updates (0 = never skip).
    pub occupancy_every: usize,
    /// Cells whose largest possible step opacity is below this are skipped.
    pub occupancy_alpha: f32,
    /// No skipping before this step (the field starts almost transparent everywhere).
    pub occupancy_warmup: usize,
    /// Random background colour per ray where the images have alpha.
    pub random_background: bool,
    pub lambda_depth: f32,
    pub depth_loss: DepthLoss,
    pub lambda_dist: f32,
    pub lambda_tv: f32,
    /// Weight of the same TV on the colour features (SH and MV), touched vertices only.
    pub lambda_tv_colour: f32,
    /// Train the view-independent MV colour (view selection).
    pub mv_branch: bool,
    /// Weight of the uncertainty regulariser `λ_reg u_n`.
    pub lambda_reg: f32,
    pub lr_uncertainty: f32,
    /// Scale of the Cauchy photometric loss (RMS colour error per ray); 0 = squared error.
    pub robust_c: f32,
    pub seed: u64,
    /// Independent lanes the batch is split into, each with its own random stream and
    /// gradient buffer, merged in lane order: training is bit-identical for any thread count
    /// (parallelism is capped at this many threads).
    pub lanes: usize,
    /// Training rays start at a uniformly random point of their pixel (through the pixel's
    /// ray differentials) instead of its centre (off by default: 1.4 dB worse on lego_100,
    /// see [`DEFAULT_RENDER_SUBPIXELS`]).
    pub pixel_jitter: bool,
    /// Rays per pixel side at evaluation (stratified over the pixel, averaged); 1 = the centre
    /// ray only.
    pub render_subpixels: u32,
    /// Train on this GPU ([`crate::gpu_train`]) instead of the CPU lanes (the same batches).
    #[cfg(feature = "gpu")]
    pub gpu: Option<crate::gpu_train::GpuTraining>,
    /// Training rays come in runs of this many neighbouring pixels of a row (a random pixel
    /// and the ones after it): neighbouring rays cross the same voxels, so the second and
    /// later rays of a run find their vertices in cache. 1 = every ray at a random pixel.
    pub ray_run: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            grid_res: 48,
            coarse_res: 24,
            upsample_steps: vec![100],
            sh: ShDegree::Zero,
            steps: 600,
            batch_rays: 4096,
            lr_density: 0.2,
            lr_colour: 0.2,
            lr_final_ratio: 0.2,
            step_ratio: 0.5,
            alpha_init: 1e-3,
            min_transmittance: 1e-3,
            occupancy_every: 16,
            occupancy_alpha: 1e-2,
            occupancy_warmup: 64,
            random_background: true,
            lambda_depth: 0.0,
            depth_loss: DepthLoss::Metric,
            lambda_dist: 0.0,
            lambda_tv: 0.0,
            lambda_tv_colour: 0.0,
            mv_branch: false,
            lambda_reg: 1e-3,
            lr_uncertainty: 0.05,
            robust_c: 0.0,
            seed: 0,
            lanes: DEFAULT_LANES,
            pixel_jitter: false,
            render_subpixels: DEFAULT_RENDER_SUBPIXELS,
            #[cfg(feature = "gpu")]
            gpu: None,
            ray_run: 1,
        }
    }
}

/// One training view in kernel-ready form.
#[derive(Clone, Debug)]
pub struct TrainView {
    pub rays: Rays,
    /// Premultiplied colour, 3 per pixel (inpainted colour where `inpainted`).
    pub rgb_premul: Vec<f32>,
    pub alpha: Option<Vec<f32>>,
    /// z-depth target, metres, 0 = none.
    pub depth_z: Option<Vec<f32>>,
    /// 0 = ignore pixel.
    pub valid: Option<Vec<f32>>,
    /// Pixels whose targets come from an inpainter.
    pub inpainted: Option<Vec<bool>>,
    /// Inpainted pixels that supervise whether or not their view is in P (no other view sees
    /// their surface, so dropping them only leaves fewer inpaintings to average).
    pub fill_always: Option<Vec<bool>>,
    /// Ray differentials per pixel (pixel jitter, subpixel renders); `None` = centre rays.
    pub footprint: Option<Footprint>,
}

/// Change of a pixel's (unit) ray direction per pixel step along x and along y, from the
/// neighbouring pixels' rays (central differences, one-sided at borders and next to pixels
/// without a ray; zero where neither neighbour has one).
#[derive(Clone, Debug, Default)]
pub struct Footprint {
    pub dx: Vec<[f32; 3]>,
    pub dy: Vec<[f32; 3]>,
}

impl Footprint {
    /// Differentials of row-major `rays` of an image `width` pixels wide.
    pub fn from_rays(rays: &Rays, width: usize) -> Footprint {
        let n = rays.len();
        let width = width.max(1);
        let height = n / width;
        let valid = |i: usize| rays.z_per_t[i] != 0.0;
        let diff = |a: usize, b: usize, span: f32| {
            let (da, db) = (rays.dirs[a], rays.dirs[b]);
            [0, 1, 2].map(|k| (db[k] - da[k]) / span)
        };
        let along = |i: usize, prev: Option<usize>, next: Option<usize>| {
            let (p, q) = (prev.filter(|&j| valid(j)), next.filter(|&j| valid(j)));
            match (p, q) {
                (Some(p), Some(q)) => diff(p, q, 2.0),
                (Some(p), None) => diff(p, i, 1.0),
                (None, Some(q)) => diff(i, q, 1.0),
                (None, None) => [0.0; 3],
            }
        };
        let mut dx = vec![[0.0; 3]; n];
        let mut dy = vec![[0.0; 3]; n];
        for i in 0..n {
            if !valid(i) {
                continue;
            }
            let (x, y) = (i % width, i / width);
            dx[i] = along(i, (x > 0).then(|| i - 1), (x + 1 < width).then_some(i + 1));
            dy[i] = along(
                i,
                (y > 0).then(|| i - width),
                (y + 1 < height).then_some(i + width),
            );
        }
        Footprint { dx, dy }
    }

    /// Unit direction of the ray through offset `(ox, oy)` (pixels) from pixel `i`'s centre.
    #[inline]
    pub fn offset_dir(&self, d: [f32; 3], i: usize, ox: f32, oy: f32) -> [f32; 3] {
        let (a, b) = (self.dx[i], self.dy[i]);
        let v = [0, 1, 2].map(|k| d[k] + ox * a[k] + oy * b[k]);
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if n > 0.0 {
            v.map(|c| c / n)
        } else {
            d
        }
    }

    /// Angle a pixel spans at pixel `i`, radians (the mean of its two differentials).
    pub fn pixel_angle(&self, i: usize) -> f32 {
        let len = |v: [f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        0.5 * (len(self.dx[i]) + len(self.dy[i]))
    }
}

impl TrainView {
    pub fn from_view(v: &View) -> Self {
        let rays = v.camera.rays();
        let footprint = Some(Footprint::from_rays(&rays, v.camera.width as usize));
        TrainView {
            footprint,
            rays,
            rgb_premul: v.rgb_premul.data.clone(),
            alpha: v.alpha.as_ref().map(|a| a.data.clone()),
            depth_z: v.depth_m.as_ref().map(|d| d.data.clone()),
            valid: v.valid.as_ref().map(|m| m.data.clone()),
            inpainted: None,
            fill_always: None,
        }
    }
}

/// Running statistics of a step.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepStats {
    pub rgb_mse: f64,
    pub rays: usize,
    pub samples: u64,
    pub dist_loss: f64,
}

struct Worker {
    sink: GradSink,
    samples: Vec<Sample>,
    /// ∂L/∂u_n and ray counts per view.
    du: Vec<f32>,
    /// Σ z², Σ z z_gt per view (scale-invariant depth).
    zz: Vec<f64>,
    zg: Vec<f64>,
    stats: StepStats,
}

/// Adam moments.
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

/// Rays per pixel side of evaluation renders (1 = the centre ray). The images are area
/// averages over each pixel, but the planner's grid has at most one vertex per pixel footprint
/// ([`crate::budget::VERTICES_PER_FOOTPRINT`]), so the trilinear field is already band-limited
/// at the pixel and averaging over the pixel blurs it a second time. Measured on lego_100
/// (30 s CPU budget, the two parts separately, each row beside a centre-ray default):
/// 2 × 2 renders of the default field 28.77 dB against 28.98 dB (3 × 3: 28.69 dB), at 3.5×
/// the render CPU; pixel jitter in training 27.62 dB (centre renders) and 27.32 dB (2 × 2).
/// Both stay options (`TrainConfig::pixel_jitter`) for grids finer than the footprint.
pub const DEFAULT_RENDER_SUBPIXELS: u32 = 1;

/// Lanes of a training step: more than the cores this targets (2 to 8), few enough that
/// their gradient buffers (one grid each) stay small next to the field and Adam's moments.
pub const DEFAULT_LANES: usize = 8;

pub(crate) const ADAM_B1: f32 = 0.9;
/// DVGO's β2 for grids (faster adaptation than 0.999 on sparse, lazily updated vertices).
pub(crate) const ADAM_B2: f32 = 0.99;
pub(crate) const ADAM_EPS: f32 = 1e-8;
/// Exponential smoothing of the per-view depth-scale statistics.
const SCALE_EMA: f64 = 0.9;
/// Attempts per batch slot to find a pixel that supervises (rejection sampling).
pub(crate) const SAMPLE_TRIES: usize = 8;
/// Depth targets only on pixels at least this opaque (edge pixels mix depths).
pub(crate) const DEPTH_MIN_ALPHA: f32 = 0.99;

/// The trainer: field, optimiser, occupancy, removal state.
pub struct Trainer {
    pub cfg: TrainConfig,
    pub field: Field,
    pub occupancy: Occupancy,
    pub views: Vec<TrainView>,
    /// Whether each view's inpainted pixels supervise (the set P).
    pub in_p: Vec<bool>,
    /// Weight inpainted pixels by `e^{-u_n}` (view selection on).
    pub confidence_weighting: bool,
    /// Per-view uncertainty `u_n ≥ 0`.
    pub uncertainty: Vec<f32>,
    u_adam: (Vec<f32>, Vec<f32>),
    /// Per-view depth scale (scale-invariant loss).
    pub depth_scale: Vec<f32>,
    depth_stats: Vec<(f64, f64)>,
    pub background: [f32; 3],
    pub step: usize,
    pub dist_norm_m: f32,
    /// Share of a time budget spent, [0, 1], set by a caller that trains against the clock:
    /// the learning-rate decay follows whichever of it and `step / steps` is further along.
    pub time_progress: Option<f32>,
    adam: Adam,
    workers: Vec<Worker>,
    pub(crate) cum_pixels: Vec<usize>,
    aabb: Aabb,
    /// The field's GPU buffers while `cfg.gpu` trains it (dropped when the optimiser restarts).
    /// The GPU copy is authoritative between steps (read back into `field` after each): an
    /// outside edit of `field.data` without a reshape is not uploaded.
    #[cfg(feature = "gpu")]
    pub(crate) gpu_state: Option<crate::gpu_train::GpuFieldState>,
    /// Why GPU training stopped and the CPU took over, if it did.
    #[cfg(feature = "gpu")]
    pub gpu_fallback: Option<String>,
}

fn res_schedule(cfg: &TrainConfig) -> Vec<(usize, usize)> {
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

impl Trainer {
    pub fn new(cfg: TrainConfig, aabb: Aabb, views: Vec<TrainView>, background: [f32; 3]) -> Self {
        let start_res = if cfg.upsample_steps.is_empty() {
            cfg.grid_res
        } else {
            cfg.coarse_res
        };
        let final_res = res_for_box(&aabb, cfg.grid_res);
        let ext = [0, 1, 2].map(|k| aabb.max[k] - aabb.min[k]);
        let final_voxel = ext[0] / (final_res[0] - 1) as f64;
        let field = Field::new(
            &aabb,
            res_for_box(&aabb, start_res),
            final_voxel,
            cfg.sh,
            cfg.mv_branch,
            cfg.alpha_init as f64,
            cfg.step_ratio as f64 * final_voxel,
        );
        let occupancy = Occupancy::full(&field);
        let nv = views.len();
        let workers = (0..cfg.lanes.max(1))
            .map(|_| Worker {
                sink: GradSink::new(&field),
                samples: Vec::new(),
                du: vec![0.0; nv],
                zz: vec![0.0; nv],
                zg: vec![0.0; nv],
                stats: StepStats::default(),
            })
            .collect();
        let mut cum = vec![0usize];
        for v in &views {
            cum.push(cum.last().copied().unwrap_or(0) + v.rays.len());
        }
        let diag = (DVec3Len::len(ext)) as f32;
        Trainer {
            adam: Adam {
                m: vec![0.0; field.data.len()],
                v: vec![0.0; field.data.len()],
                t: 0,
            },
            cfg,
            field,
            occupancy,
            in_p: vec![true; nv],
            confidence_weighting: false,
            uncertainty: vec![0.0; nv],
            u_adam: (vec![0.0; nv], vec![0.0; nv]),
            depth_scale: vec![1.0; nv],
            depth_stats: vec![(0.0, 0.0); nv],
            views,
            background,
            step: 0,
            dist_norm_m: diag,
            time_progress: None,
            workers,
            cum_pixels: cum,
            aabb,
            #[cfg(feature = "gpu")]
            gpu_state: None,
            #[cfg(feature = "gpu")]
            gpu_fallback: None,
        }
    }

    /// The sample spacing at the current resolution.
    pub fn step_m(&self) -> f32 {
        self.cfg.step_ratio * self.field.min_cell_m()
    }

    pub(crate) fn lr_scale(&self) -> f32 {
        let f = self.step as f32 / self.cfg.steps.max(1) as f32;
        let f = f.max(self.time_progress.unwrap_or(0.0));
        self.cfg.lr_final_ratio.powf(f.min(1.0))
    }

    /// The scene box the field covers.
    pub fn aabb(&self) -> Aabb {
        self.aabb
    }

    /// Resamples the field to `longest` vertices along the box's longest side now (what the
    /// upsampling schedule does at its steps); Adam's moments restart.
    pub fn upsample_to(&mut self, longest: usize) {
        let res = res_for_box(&self.aabb, longest);
        if res == self.field.res {
            return;
        }
        self.field = self.field.resampled(res);
        self.reset_optimiser();
    }

    /// March parameters for evaluation renders.
    pub fn eval_march(&self, bg: [f32; 3]) -> March {
        March {
            step_m: self.step_m(),
            near_m: 0.0,
            min_transmittance: self.cfg.min_transmittance,
            jitter: 0.5,
            bg,
            dist_norm_m: self.dist_norm_m,
        }
    }

    pub(crate) fn maybe_upsample(&mut self) {
        for (s, r) in res_schedule(&self.cfg) {
            if s == self.step {
                self.upsample_to(r);
            }
        }
    }

    /// Shrinks the scene box to the cells whose largest possible step opacity exceeds
    /// `alpha_threshold`, padded by `pad_cells` cells and kept inside the current box, at the
    /// current voxel size (the field is resampled; Adam restarts). Nothing changes and `None`
    /// comes back when no cell is occupied or the box would keep more than `max_volume_share`
    /// of its volume. Space cut away renders empty.
    pub fn shrink_to_occupied(
        &mut self,
        alpha_threshold: f32,
        pad_cells: usize,
        max_volume_share: f64,
    ) -> Option<Aabb> {
        let mut occ = Occupancy::full(&self.field);
        occ.update(&self.field, self.step_m(), alpha_threshold);
        let cells = occ.cells;
        let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
        for z in 0..cells[2] {
            for y in 0..cells[1] {
                for x in 0..cells[0] {
                    if occ.occupied[(z * cells[1] + y) * cells[0] + x] {
                        for (k, i) in [x, y, z].into_iter().enumerate() {
                            lo[k] = lo[k].min(i);
                            hi[k] = hi[k].max(i);
                        }
                    }
                }
            }
        }
        if lo[0] == usize::MAX {
            return None;
        }
        let cell = self.field.cell_m();
        let mut bx = self.aabb;
        for k in 0..3 {
            let i0 = lo[k].saturating_sub(pad_cells);
            let i1 = (hi[k] + 1 + pad_cells).min(cells[k]);
            bx.min[k] = self.aabb.min[k] + i0 as f64 * cell[k] as f64;
            bx.max[k] = self.aabb.min[k] + i1 as f64 * cell[k] as f64;
        }
        let vol = |b: &Aabb| (0..3).map(|k| b.max[k] - b.min[k]).product::<f64>();
        if vol(&bx) > max_volume_share * vol(&self.aabb) {
            return None;
        }
        let ext = [0, 1, 2].map(|k| bx.max[k] - bx.min[k]);
        let longest = ext.iter().cloned().fold(0.0, f64::max);
        let n = (longest / self.field.min_cell_m() as f64).round() as usize + 1;
        self.field = self.field.resampled_into(&bx, res_for_box(&bx, n.max(2)));
        self.aabb = bx;
        self.reset_optimiser();
        Some(bx)
    }

    fn reset_optimiser(&mut self) {
        #[cfg(feature = "gpu")]
        {
            self.gpu_state = None;
        }
        self.adam = Adam {
            m: vec![0.0; self.field.data.len()],
            v: vec![0.0; self.field.data.len()],
            t: 0,
        };
        for w in &mut self.workers {
            w.sink = GradSink::new(&self.field);
        }
        self.occupancy = Occupancy::full(&self.field);
        if self.step >= self.cfg.occupancy_warmup {
            self.update_occupancy();
        }
    }

    /// Recomputes the occupancy grid from the current densities.
    pub fn update_occupancy(&mut self) {
        let step = self.step_m();
        self.occupancy
            .update(&self.field, step, self.cfg.occupancy_alpha);
    }

    /// One optimisation step; returns the batch statistics.
    pub fn train_step(&mut self) -> StepStats {
        #[cfg(feature = "gpu")]
        if let Some(gpu) = self.cfg.gpu.clone() {
            match crate::gpu_train::train_step(self, &gpu) {
                Ok(stats) => return stats,
                // The field is the last completed step's: training goes on on the CPU (Adam's
                // moments restart there, as after an upsampling).
                Err(e) => {
                    self.gpu_fallback = Some(format!("step {}: {e}", self.step));
                    self.cfg.gpu = None;
                }
            }
        }
        self.maybe_upsample();
        let march = March {
            step_m: self.step_m(),
            near_m: 0.0,
            min_transmittance: self.cfg.min_transmittance,
            jitter: 0.0,
            bg: self.background,
            dist_norm_m: self.dist_norm_m,
        };
        let lanes = self.workers.len();
        let per_lane = self.cfg.batch_rays.div_ceil(lanes);
        let inv_b = 1.0 / self.cfg.batch_rays as f32;
        let total_px = self.cum_pixels.last().copied().unwrap_or(0) as u64;
        let ctx = StepCtx {
            cfg: &self.cfg,
            field: &self.field,
            occ: (self.cfg.occupancy_every > 0).then_some(&self.occupancy),
            views: &self.views,
            cum: &self.cum_pixels,
            in_p: &self.in_p,
            conf_weight: self.confidence_weighting,
            u: &self.uncertainty,
            depth_scale: &self.depth_scale,
            march,
            inv_b,
            total_px,
            step: self.step,
        };
        self.workers
            .par_iter_mut()
            .enumerate()
            .for_each(|(ti, w)| ctx.run(ti, per_lane, w));
        let mut stats = StepStats::default();
        for w in &mut self.workers {
            stats.rgb_mse += w.stats.rgb_mse;
            stats.rays += w.stats.rays;
            stats.samples += w.stats.samples;
            stats.dist_loss += w.stats.dist_loss;
            w.stats = StepStats::default();
        }
        if stats.rays > 0 {
            stats.rgb_mse /= stats.rays as f64;
            stats.dist_loss /= stats.rays as f64;
        }
        self.merge_and_update();
        self.update_view_params();
        self.step += 1;
        if self.cfg.occupancy_every > 0
            && self.step >= self.cfg.occupancy_warmup
            && self.step.is_multiple_of(self.cfg.occupancy_every)
        {
            self.update_occupancy();
        }
        stats
    }

    fn update_view_params(&mut self) {
        let nv = self.views.len();
        let mut du = vec![0f32; nv];
        for w in &mut self.workers {
            for n in 0..nv {
                du[n] += w.du[n];
                w.du[n] = 0.0;
                let (a, b) = (w.zz[n], w.zg[n]);
                if a > 0.0 {
                    let s = &mut self.depth_stats[n];
                    s.0 = SCALE_EMA * s.0 + (1.0 - SCALE_EMA) * a;
                    s.1 = SCALE_EMA * s.1 + (1.0 - SCALE_EMA) * b;
                }
                w.zz[n] = 0.0;
                w.zg[n] = 0.0;
            }
        }
        if self.cfg.depth_loss == DepthLoss::ScaleInvariant {
            for n in 0..nv {
                let (a, b) = self.depth_stats[n];
                if a > 0.0 {
                    self.depth_scale[n] = (b / a) as f32;
                }
            }
        }
        if self.cfg.mv_branch {
            let t = (self.step + 1) as i32;
            let (m, v) = &mut self.u_adam;
            for n in 0..nv {
                if du[n] == 0.0 {
                    continue;
                }
                m[n] = ADAM_B1 * m[n] + (1.0 - ADAM_B1) * du[n];
                v[n] = ADAM_B2 * v[n] + (1.0 - ADAM_B2) * du[n] * du[n];
                let mh = m[n] / (1.0 - ADAM_B1.powi(t));
                let vh = v[n] / (1.0 - ADAM_B2.powi(t));
                let u = self.uncertainty[n] - self.cfg.lr_uncertainty * mh / (vh.sqrt() + ADAM_EPS);
                // u_n ≥ 0 (ReLU in Weder et al.).
                self.uncertainty[n] = u.max(0.0);
            }
        }
    }

    fn merge_and_update(&mut self) {
        let lr_scale = self.lr_scale();
        let slab = self.field.res[0] * self.field.res[1];
        let stride = self.field.stride;
        let (first, rest) = self.workers.split_at_mut(1);
        let s0 = &mut first[0].sink;
        for w in rest.iter_mut() {
            let s1 = &mut w.sink;
            s0.grad
                .par_chunks_mut(slab * stride)
                .zip(s0.touched.par_chunks_mut(slab))
                .zip(s1.grad.par_chunks_mut(slab * stride))
                .zip(s1.touched.par_chunks_mut(slab))
                .for_each(|(((g0, t0), g1), t1)| {
                    for v in 0..t1.len() {
                        if t1[v] {
                            for c in 0..stride {
                                g0[v * stride + c] += g1[v * stride + c];
                                g1[v * stride + c] = 0.0;
                            }
                            t0[v] = true;
                            t1[v] = false;
                        }
                    }
                });
        }
        if self.cfg.lambda_tv > 0.0 || self.cfg.lambda_tv_colour > 0.0 {
            let field = &self.field;
            let (lam, lam_c) = (self.cfg.lambda_tv, self.cfg.lambda_tv_colour);
            let [rx, ry, rz] = field.res;
            s0.grad
                .par_chunks_mut(slab * stride)
                .zip(s0.touched.par_chunks(slab))
                .enumerate()
                .for_each(|(z, (g, t))| {
                    for (v, &touched) in t.iter().enumerate() {
                        if !touched {
                            continue;
                        }
                        let (x, y) = (v % rx, v / rx);
                        let idx = |x: usize, y: usize, z: usize| ((z * ry + y) * rx + x) * stride;
                        let here = idx(x, y, z);
                        // ∂/∂x_v of ½ Σ_edges (x_a - x_b)²: Σ over the neighbours of x_v - x_n.
                        let mut nb = [usize::MAX; 6];
                        if x > 0 {
                            nb[0] = idx(x - 1, y, z);
                        }
                        if x + 1 < rx {
                            nb[1] = idx(x + 1, y, z);
                        }
                        if y > 0 {
                            nb[2] = idx(x, y - 1, z);
                        }
                        if y + 1 < ry {
                            nb[3] = idx(x, y + 1, z);
                        }
                        if z > 0 {
                            nb[4] = idx(x, y, z - 1);
                        }
                        if z + 1 < rz {
                            nb[5] = idx(x, y, z + 1);
                        }
                        let (c0, c1) = (
                            if lam > 0.0 { 0 } else { 1 },
                            if lam_c > 0.0 { stride } else { 1 },
                        );
                        for ch in c0..c1 {
                            let c = field.data[here + ch];
                            let mut acc = 0.0;
                            for &n in nb.iter().filter(|&&n| n != usize::MAX) {
                                acc += c - field.data[n + ch];
                            }
                            g[v * stride + ch] += if ch == 0 { lam } else { lam_c } * acc;
                        }
                    }
                });
        }
        self.adam.t += 1;
        let t = self.adam.t;
        let lr_d = self.cfg.lr_density * lr_scale;
        let lr_c = self.cfg.lr_colour * lr_scale;
        let Adam { m, v, .. } = &mut self.adam;
        lazy_adam_step(
            &mut self.field.data,
            m,
            v,
            &mut s0.grad,
            &mut s0.touched,
            LazyAdam {
                stride,
                chunk_voxels: slab,
                t,
                lr_first: lr_d,
                lr_rest: lr_c,
            },
        );
    }

    /// Renders colour (on `bg`), z-depth (metres; 0 where opacity < ½) and opacity.
    /// With `cfg.render_subpixels` n > 1 each pixel averages n × n stratified rays over its
    /// area (depth from the averaged weights).
    pub fn render(&self, cam: &Camera, bg: [f32; 3]) -> Rendered {
        let rays = cam.rays();
        let n = self.cfg.render_subpixels.max(1);
        if n == 1 {
            return render_field(
                &self.field,
                Some(&self.occupancy),
                &rays,
                cam,
                &self.eval_march(bg),
            );
        }
        let fp = Footprint::from_rays(&rays, cam.width as usize);
        render_field_subpixel(
            &self.field,
            Some(&self.occupancy),
            &rays,
            &fp,
            n,
            cam,
            &self.eval_march(bg),
        )
    }
}

/// [`render_field`] with `n × n` stratified rays per pixel through the ray differentials
/// `fp`, their outputs averaged.
pub fn render_field_subpixel(
    field: &Field,
    occ: Option<&Occupancy>,
    rays: &Rays,
    fp: &Footprint,
    n: u32,
    cam: &Camera,
    march: &March,
) -> Rendered {
    let inv = 1.0 / (n * n) as f32;
    let outs: Vec<RayOutput> = (0..rays.len())
        .into_par_iter()
        .map_init(Vec::new, |samples, i| {
            if rays.z_per_t[i] == 0.0 {
                return RayOutput {
                    rgb: march.bg,
                    mv_rgb: march.bg,
                    ..Default::default()
                };
            }
            let mut acc = RayOutput::default();
            for s in 0..n * n {
                let (ox, oy) = subpixel_offset(n, s);
                let d = fp.offset_dir(rays.dirs[i], i, ox, oy);
                let o = forward(field, occ, rays.origins[i], d, march, samples);
                accumulate_subpixel(&mut acc, &o, inv);
            }
            acc
        })
        .collect();
    rendered_from_outputs(field, rays, cam, march, &outs)
}

/// Offset (pixels from the centre) of subpixel ray `s` (row-major) of `n × n` strata.
#[inline]
fn subpixel_offset(n: u32, s: u32) -> (f32, f32) {
    let (sx, sy) = (s % n, s / n);
    (
        (sx as f32 + 0.5) / n as f32 - 0.5,
        (sy as f32 + 0.5) / n as f32 - 0.5,
    )
}

/// Adds `weight` × one subpixel ray's output to a pixel's.
#[inline]
fn accumulate_subpixel(acc: &mut RayOutput, o: &RayOutput, weight: f32) {
    for c in 0..3 {
        acc.rgb[c] += weight * o.rgb[c];
        acc.mv_rgb[c] += weight * o.mv_rgb[c];
    }
    acc.depth_t += weight * o.depth_t;
    acc.opacity += weight * o.opacity;
    acc.samples += o.samples;
}

#[cfg(feature = "gpu")]
impl Trainer {
    /// [`Trainer::render`] on the GPU (the WGSL forward kernel, same sampling and outputs,
    /// `cfg.render_subpixels` included).
    pub fn render_gpu(
        &self,
        gpu: &crate::gpu::GpuRenderer,
        cam: &Camera,
        bg: [f32; 3],
    ) -> crate::Result<Rendered> {
        let rays = cam.rays();
        let march = self.eval_march(bg);
        let n = self.cfg.render_subpixels.max(1);
        if n == 1 {
            return gpu.render(&self.field, Some(&self.occupancy), &rays, cam, &march);
        }
        // The n × n rays of every pixel in one dispatch, averaged here in the CPU's order.
        let fp = Footprint::from_rays(&rays, cam.width as usize);
        let per = (n * n) as usize;
        let mut origins = Vec::with_capacity(rays.len() * per);
        let mut dirs = Vec::with_capacity(rays.len() * per);
        for i in 0..rays.len() {
            for s in 0..n * n {
                origins.push(rays.origins[i]);
                dirs.push(if rays.z_per_t[i] == 0.0 {
                    [0.0; 3]
                } else {
                    let (ox, oy) = subpixel_offset(n, s);
                    fp.offset_dir(rays.dirs[i], i, ox, oy)
                });
            }
        }
        let sub = gpu.forward(&self.field, Some(&self.occupancy), &origins, &dirs, &march)?;
        let inv = 1.0 / per as f32;
        let outs: Vec<RayOutput> = sub
            .chunks(per)
            .map(|px| {
                let mut acc = RayOutput::default();
                for o in px {
                    accumulate_subpixel(&mut acc, o, inv);
                }
                acc
            })
            .collect();
        Ok(rendered_from_outputs(
            &self.field,
            &rays,
            cam,
            &march,
            &outs,
        ))
    }
}

/// Helper: Euclidean length of a 3-array.
struct DVec3Len;
impl DVec3Len {
    fn len(v: [f64; 3]) -> f64 {
        (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
    }
}

/// A rendered view.
#[derive(Clone, Debug)]
pub struct Rendered {
    pub rgb: ImageF32,
    pub depth_m: ImageF32,
    pub opacity: ImageF32,
    pub mv_rgb: Option<ImageF32>,
}

/// Opacity below which a rendered pixel has no depth (it is mostly background).
const DEPTH_MIN_OPACITY: f32 = 0.5;

/// Renders every pixel of `cam` (its precomputed `rays`).
pub fn render_field(
    field: &Field,
    occ: Option<&Occupancy>,
    rays: &Rays,
    cam: &Camera,
    march: &March,
) -> Rendered {
    let outs: Vec<RayOutput> = (0..rays.len())
        .into_par_iter()
        .map_init(Vec::new, |samples, i| {
            if rays.z_per_t[i] == 0.0 {
                return RayOutput {
                    rgb: march.bg,
                    mv_rgb: march.bg,
                    ..Default::default()
                };
            }
            forward(field, occ, rays.origins[i], rays.dirs[i], march, samples)
        })
        .collect();
    rendered_from_outputs(field, rays, cam, march, &outs)
}

/// Images from per-pixel ray outputs (row-major): colour, z-depth (0 where opacity < ½ or the
/// pixel has no ray), opacity, MV colour.
pub fn rendered_from_outputs(
    field: &Field,
    rays: &Rays,
    cam: &Camera,
    march: &March,
    outs: &[RayOutput],
) -> Rendered {
    let (w, h) = (cam.width, cam.height);
    let mut rgb = ImageF32::new(w, h, 3);
    let mut depth = ImageF32::new(w, h, 1);
    let mut opacity = ImageF32::new(w, h, 1);
    let mut mv = ImageF32::new(w, h, 3);
    for (i, out) in outs.iter().enumerate() {
        if rays.z_per_t[i] == 0.0 {
            rgb.data[3 * i..3 * i + 3].copy_from_slice(&march.bg);
            mv.data[3 * i..3 * i + 3].copy_from_slice(&march.bg);
            continue;
        }
        rgb.data[3 * i..3 * i + 3].copy_from_slice(&out.rgb);
        depth.data[i] = if out.opacity > DEPTH_MIN_OPACITY {
            out.depth_t / out.opacity * rays.z_per_t[i]
        } else {
            0.0
        };
        opacity.data[i] = out.opacity;
        mv.data[3 * i..3 * i + 3].copy_from_slice(&out.mv_rgb);
    }
    Rendered {
        rgb,
        depth_m: depth,
        opacity,
        mv_rgb: field.mv_branch.then_some(mv),
    }
}

struct StepCtx<'a> {
    cfg: &'a TrainConfig,
    field: &'a Field,
    occ: Option<&'a Occupancy>,
    views: &'a [TrainView],
    cum: &'a [usize],
    in_p: &'a [bool],
    conf_weight: bool,
    u: &'a [f32],
    depth_scale: &'a [f32],
    march: March,
    inv_b: f32,
    total_px: u64,
    step: usize,
}

impl StepCtx<'_> {
    /// Whether pixel `pi` of view `vi` supervises this step.
    fn usable(&self, vi: usize, pi: usize) -> bool {
        let v = &self.views[vi];
        if pi >= v.rays.len() || v.rays.z_per_t[pi] == 0.0 {
            return false;
        }
        if v.valid.as_ref().is_some_and(|m| m[pi] <= 0.0) {
            return false;
        }
        !(v.inpainted.as_ref().is_some_and(|m| m[pi])
            && !self.in_p[vi]
            && !v.fill_always.as_ref().is_some_and(|m| m[pi]))
    }

    fn pick(&self, rng: &mut Rng) -> Option<(usize, usize)> {
        for _ in 0..SAMPLE_TRIES {
            let flat = rng.below(self.total_px) as usize;
            let vi = self.cum.partition_point(|&c| c <= flat) - 1;
            let pi = flat - self.cum[vi];
            if self.usable(vi, pi) {
                return Some((vi, pi));
            }
        }
        None
    }

    /// `n` rays: random pixels, each followed by the next `ray_run - 1` pixels of its row
    /// (row-major order) that supervise.
    fn run(&self, ti: usize, n: usize, w: &mut Worker) {
        let mut rng = Rng::derive(self.cfg.seed, (self.step as u64) << 8 | ti as u64);
        let run = self.cfg.ray_run.max(1);
        let mut done = 0;
        while done < n {
            let Some((vi, p0)) = self.pick(&mut rng) else {
                done += 1;
                continue;
            };
            for j in 0..run.min(n - done) {
                done += 1;
                if j == 0 || self.usable(vi, p0 + j) {
                    self.ray(vi, p0 + j, &mut rng, w);
                }
            }
        }
    }

    /// Forward, loss and backward of the ray through pixel `pi` of view `vi`.
    fn ray(&self, vi: usize, pi: usize, rng: &mut Rng, w: &mut Worker) {
        let cfg = self.cfg;
        {
            let v = &self.views[vi];
            let inpainted = v.inpainted.as_ref().is_some_and(|m| m[pi]);
            let mut march = self.march;
            march.jitter = rng.uniform() as f32;
            let a = if inpainted {
                1.0
            } else {
                v.alpha.as_ref().map_or(1.0, |a| a[pi])
            };
            let mut target = [
                v.rgb_premul[3 * pi],
                v.rgb_premul[3 * pi + 1],
                v.rgb_premul[3 * pi + 2],
            ];
            if cfg.random_background && v.alpha.is_some() {
                march.bg = [
                    rng.uniform() as f32,
                    rng.uniform() as f32,
                    rng.uniform() as f32,
                ];
            }
            for c in 0..3 {
                target[c] += (1.0 - a) * march.bg[c];
            }
            let (o, mut d) = (v.rays.origins[pi], v.rays.dirs[pi]);
            if cfg.pixel_jitter {
                if let Some(fp) = &v.footprint {
                    let (ox, oy) = (rng.uniform() as f32 - 0.5, rng.uniform() as f32 - 0.5);
                    d = fp.offset_dir(d, pi, ox, oy);
                }
            }
            let out = forward(self.field, self.occ, o, d, &march, &mut w.samples);
            let conf = if inpainted && self.conf_weight {
                (-self.u[vi]).exp()
            } else {
                1.0
            };
            let mut g = RayGrads {
                lambda_dist: cfg.lambda_dist * self.inv_b,
                ..Default::default()
            };
            let mut se = 0.0;
            for c in 0..3 {
                let r = out.rgb[c] - target[c];
                se += r * r;
                g.d_rgb[c] = conf * 2.0 * r / 3.0 * self.inv_b;
            }
            // Cauchy weight of this ray (1 for the squared loss).
            let rw = if cfg.robust_c > 0.0 {
                1.0 / (1.0 + se / 3.0 / (cfg.robust_c * cfg.robust_c))
            } else {
                1.0
            };
            g.d_rgb.iter_mut().for_each(|v| *v *= rw);
            if cfg.lambda_depth > 0.0 && a >= DEPTH_MIN_ALPHA {
                if let Some(dz) = &v.depth_z {
                    let zgt = dz[pi];
                    if zgt > 0.0 {
                        let zpt = v.rays.z_per_t[pi];
                        let z = out.depth_t * zpt;
                        let s = match cfg.depth_loss {
                            DepthLoss::Metric => 1.0,
                            DepthLoss::ScaleInvariant => {
                                w.zz[vi] += (z * z) as f64;
                                w.zg[vi] += (z * zgt) as f64;
                                self.depth_scale[vi]
                            }
                        };
                        let nrm = 1.0 / self.march.dist_norm_m;
                        let r = (s * z - zgt) * nrm;
                        g.d_depth_t =
                            rw * conf * cfg.lambda_depth * 2.0 * r * s * nrm * zpt * self.inv_b;
                    }
                }
            }
            if self.field.mv_branch {
                // The MV colour learns observed pixels at full weight and inpainted ones at the
                // view's confidence, so an inpainting that contradicts what other views saw
                // keeps a large residual and a large u_n.
                let eu = if inpainted { (-self.u[vi]).exp() } else { 1.0 };
                let mut se_mv = 0.0;
                for c in 0..3 {
                    let r = out.mv_rgb[c] - target[c];
                    se_mv += r * r;
                    g.d_mv[c] = eu * 2.0 * r / 3.0 * self.inv_b;
                }
                if inpainted {
                    w.du[vi] += (-eu * se_mv / 3.0 + cfg.lambda_reg) * self.inv_b;
                }
            }
            let dl = backward(self.field, o, d, &march, &mut w.samples, &g, &mut w.sink);
            w.stats.rgb_mse += (se / 3.0) as f64;
            w.stats.rays += 1;
            w.stats.samples += out.samples as u64;
            w.stats.dist_loss += dl as f64;
        }
    }
}

/// One lazy Adam step over a grid of `stride` channels per voxel: only voxels marked in
/// `touched` move (their marks and gradients are cleared); channel 0 takes `lr_first`, the
/// others `lr_rest`. Shared by the radiance field and the SDF trainer.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LazyAdam {
    pub stride: usize,
    /// Voxels per parallel chunk (results do not depend on it).
    pub chunk_voxels: usize,
    /// Step count, from 1 (bias correction).
    pub t: i32,
    pub lr_first: f32,
    pub lr_rest: f32,
}

pub(crate) fn lazy_adam_step(
    x: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    grad: &mut [f32],
    touched: &mut [bool],
    p: LazyAdam,
) {
    let stride = p.stride;
    let bc1 = 1.0 - ADAM_B1.powi(p.t);
    let bc2 = 1.0 - ADAM_B2.powi(p.t);
    x.par_chunks_mut(p.chunk_voxels * stride)
        .zip(m.par_chunks_mut(p.chunk_voxels * stride))
        .zip(v.par_chunks_mut(p.chunk_voxels * stride))
        .zip(grad.par_chunks_mut(p.chunk_voxels * stride))
        .zip(touched.par_chunks_mut(p.chunk_voxels))
        .for_each(|((((x, m), v), g), touched)| {
            for (vi, t) in touched.iter_mut().enumerate() {
                if !*t {
                    continue;
                }
                *t = false;
                for c in 0..stride {
                    let i = vi * stride + c;
                    let gi = g[i];
                    g[i] = 0.0;
                    m[i] = ADAM_B1 * m[i] + (1.0 - ADAM_B1) * gi;
                    v[i] = ADAM_B2 * v[i] + (1.0 - ADAM_B2) * gi * gi;
                    let lr = if c == 0 { p.lr_first } else { p.lr_rest };
                    x[i] -= lr * (m[i] / bc1) / ((v[i] / bc2).sqrt() + ADAM_EPS);
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Aabb;
    use crate::metrics::psnr;
    use crate::scene::{ProceduralScene, SceneOptions};

    /// A tiny grid and tiny images reach this held-out PSNR within 150 steps; a broken
    /// gradient or optimiser stays near the ~11 dB of a grey prediction.
    const TINY_MIN_PSNR_DB: f64 = 19.0;

    #[test]
    fn training_is_identical_for_any_thread_count() {
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 16,
            height: 16,
            train_views: 6,
            test_views: 1,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        let cfg = TrainConfig {
            grid_res: 16,
            coarse_res: 8,
            upsample_steps: vec![10],
            steps: 30,
            batch_rays: 512,
            lambda_dist: 1e-3,
            occupancy_warmup: 12,
            occupancy_every: 4,
            ..Default::default()
        };
        let train = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let views = ds.train.iter().map(TrainView::from_view).collect();
                let mut tr = Trainer::new(cfg.clone(), ds.scene_box, views, ds.background);
                for _ in 0..cfg.steps {
                    tr.train_step();
                }
                tr.field.data
            })
        };
        let (one, three) = (train(1), train(3));
        assert_eq!(one.len(), three.len());
        let diffs = one.iter().zip(&three).filter(|(a, b)| a != b).count();
        assert_eq!(
            diffs,
            0,
            "{diffs} of {} values differ between 1 and 3 threads",
            one.len()
        );
    }

    /// Linear ray differentials against exact rays, relative to the offset's angle: at the
    /// border of a 20 px, 50° pinhole the angle per pixel changes by ~4 % per pixel and the
    /// differences there are one-sided (f32 rounding is ~1e-5 of a pixel's angle).
    const FOOTPRINT_REL_TOL: f32 = 3e-2;

    #[test]
    fn footprint_matches_the_rays_through_pixel_offsets() {
        let ds = ProceduralScene::new(0)
            .dataset(&SceneOptions {
                width: 20,
                height: 14,
                train_views: 1,
                test_views: 0,
                supersample: 1,
                ..Default::default()
            })
            .unwrap();
        let cam = &ds.train[0].camera;
        let rays = cam.rays();
        let fp = Footprint::from_rays(&rays, cam.width as usize);
        for (x, y) in [(0u32, 0u32), (10, 7), (19, 13), (3, 12)] {
            let i = (y * cam.width + x) as usize;
            for (ox, oy) in [(0.5f32, 0.0f32), (-0.5, 0.5), (0.3, -0.4)] {
                let got = fp.offset_dir(rays.dirs[i], i, ox, oy);
                let want = cam
                    .ray(x as f64 + ox as f64, y as f64 + oy as f64)
                    .unwrap()
                    .dir
                    .as_vec3()
                    .to_array();
                let err = (0..3)
                    .map(|k| (got[k] - want[k]).abs())
                    .fold(0f32, f32::max);
                let step = fp.pixel_angle(i) * (ox.abs() + oy.abs());
                assert!(
                    err <= FOOTPRINT_REL_TOL * step,
                    "pixel ({x},{y}) offset ({ox},{oy}): |d| {err:e} vs step {step:e} tol {FOOTPRINT_REL_TOL}"
                );
            }
        }
        // A pinhole pixel at the centre spans 1 / fx radians.
        let fx = cam.lens.params[0] as f32;
        let c = (7 * cam.width + 10) as usize;
        let a = fp.pixel_angle(c);
        assert!(
            (a * fx - 1.0).abs() < FOOTPRINT_REL_TOL,
            "centre pixel angle {a} vs 1/fx {}",
            1.0 / fx
        );
    }

    /// The 1 × 1 subpixel ray is the centre ray renormalised: an ulp of direction moves
    /// samples by ~1e-7 m and colours by a few ulps.
    const RENORMALISED_RAY_TOL: f32 = 1e-5;

    #[test]
    fn subpixel_render_of_one_ray_per_pixel_is_the_centre_render() {
        let ds = ProceduralScene::new(0)
            .dataset(&SceneOptions {
                width: 12,
                height: 12,
                train_views: 4,
                test_views: 1,
                supersample: 1,
                ..Default::default()
            })
            .unwrap();
        let views = ds.train.iter().map(TrainView::from_view).collect();
        let cfg = TrainConfig {
            grid_res: 12,
            coarse_res: 12,
            upsample_steps: vec![],
            steps: 20,
            batch_rays: 256,
            ..Default::default()
        };
        let mut tr = Trainer::new(cfg, ds.scene_box, views, ds.background);
        for _ in 0..20 {
            tr.train_step();
        }
        let cam = &ds.test[0].camera;
        let rays = cam.rays();
        let fp = Footprint::from_rays(&rays, cam.width as usize);
        let m = tr.eval_march(ds.background);
        let one = render_field_subpixel(&tr.field, Some(&tr.occupancy), &rays, &fp, 1, cam, &m);
        let centre = render_field(&tr.field, Some(&tr.occupancy), &rays, cam, &m);
        let d = one
            .rgb
            .data
            .iter()
            .zip(&centre.rgb.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            d <= RENORMALISED_RAY_TOL,
            "1x1 subpixel vs centre render: max |d| {d:e} tol {RENORMALISED_RAY_TOL:e}"
        );
        // Four rays per pixel stay close to the centre ray on a smooth 12-vertex field.
        let four = render_field_subpixel(&tr.field, Some(&tr.occupancy), &rays, &fp, 2, cam, &m);
        let p = psnr(&four.rgb, &centre.rgb, None).unwrap();
        assert!(p > 20.0, "2x2 vs centre render {p} dB");
    }

    /// The vertices are copied exactly, but samples start at the new box's entry, so their
    /// phase along each ray changes and the blob's one-voxel edge composites a little
    /// differently; a lost blob (background instead) scores below 15 dB.
    const SHRUNK_RENDER_MIN_DB: f64 = 25.0;

    #[test]
    fn shrinking_keeps_the_occupied_cells_and_what_they_render() {
        let ds = ProceduralScene::new(0)
            .dataset(&SceneOptions {
                width: 16,
                height: 16,
                train_views: 2,
                test_views: 1,
                supersample: 1,
                ..Default::default()
            })
            .unwrap();
        let views = ds.train.iter().map(TrainView::from_view).collect();
        let cfg = TrainConfig {
            grid_res: 21,
            upsample_steps: vec![],
            ..Default::default()
        };
        let bx = Aabb {
            min: [-1.0; 3],
            max: [1.0; 3],
        };
        let mut tr = Trainer::new(cfg, bx, views, ds.background);
        // A dense blob around vertex (12, 8, 10) of the 21³ grid (0.1 m voxels).
        let s = tr.field.stride;
        for z in 0..21 {
            for y in 0..21 {
                for x in 0..21 {
                    let d2 =
                        (x as i32 - 12).pow(2) + (y as i32 - 8).pow(2) + (z as i32 - 10).pow(2);
                    let v = ((z * 21 + y) * 21 + x) * s;
                    tr.field.data[v] = if d2 <= 4 { 10.0 } else { -20.0 };
                    tr.field.data[v + 1] = x as f32 * 0.1 - 1.0;
                }
            }
        }
        let cam = &ds.test[0].camera;
        let before = tr.render(cam, ds.background);
        let got = tr
            .shrink_to_occupied(1e-3, 2, 0.8)
            .expect("box should shrink");
        for k in 0..3 {
            let centre = [1.2f64, 0.8, 1.0][k] - 1.0;
            assert!(
                got.min[k] <= centre - 0.2 && got.max[k] >= centre + 0.2,
                "axis {k}: blob at {centre} +- 0.2 outside {got:?}"
            );
            assert!(
                got.max[k] - got.min[k] < 1.2,
                "axis {k} barely shrank: {got:?}"
            );
        }
        assert!(
            (tr.field.min_cell_m() - 0.1).abs() < 1e-4,
            "voxel size changed"
        );
        let after = tr.render(cam, ds.background);
        let p = psnr(&after.rgb, &before.rgb, None).unwrap();
        assert!(
            p > SHRUNK_RENDER_MIN_DB,
            "render changed by shrinking: {p} dB <= {SHRUNK_RENDER_MIN_DB}"
        );
    }

    #[test]
    fn tiny_scene_trains_above_floor() {
        tiny_scene_trains(1);
    }

    #[test]
    fn tiny_scene_trains_above_floor_with_runs_of_rays() {
        tiny_scene_trains(4);
    }

    fn tiny_scene_trains(ray_run: usize) {
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 24,
            height: 24,
            train_views: 16,
            test_views: 2,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        let views = ds.train.iter().map(TrainView::from_view).collect();
        let cfg = TrainConfig {
            grid_res: 24,
            coarse_res: 12,
            upsample_steps: vec![50],
            steps: 150,
            batch_rays: 1024,
            lambda_dist: 1e-3,
            ray_run,
            ..Default::default()
        };
        let mut tr = Trainer::new(cfg, ds.scene_box, views, ds.background);
        let first = tr.train_step().rgb_mse;
        let mut last = first;
        for _ in 1..150 {
            last = tr.train_step().rgb_mse;
        }
        assert!(last < 0.3 * first, "training loss {first} -> {last}");
        for v in &ds.test {
            let r = tr.render(&v.camera, ds.background);
            let p = psnr(&r.rgb, &v.composited(ds.background), None).unwrap();
            assert!(
                p > TINY_MIN_PSNR_DB,
                "ray_run {ray_run}: held-out PSNR {p} <= {TINY_MIN_PSNR_DB}"
            );
        }
    }
}
