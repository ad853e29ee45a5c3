//! Training against a time budget: the configuration comes from the dataset (views, pixels,
//! scene box) and the measured cost of this machine's steps, not from fixed flags.
//!
//! * **Grid resolution.** The finest useful voxel is the pixel footprint at the scene: the
//!   median over training views of (distance from the camera to the box centre × the angle a
//!   pixel spans). The grid is capped by a memory budget (field, Adam moments and one gradient
//!   buffer per lane), and by time: the first [`COARSE_SHARE`] of the budget trains a grid of
//!   half that resolution and measures seconds per step; the final resolution is the largest
//!   whose predicted step cost (samples per ray grow with resolution: the step is half a voxel)
//!   leaves at least [`MIN_FINAL_STEPS`] steps in the rest of the budget.
//! * **Colour degree.** The highest spherical-harmonics degree up to [`BUDGET_MAX_SH`] whose
//!   coefficients per channel are each seen from [`VIEWS_PER_SH_COEFF`] training views.
//! * **Schedule.** Learning rates decay with the share of the budget spent; training stops at
//!   the budget. The colour learning rate ([`BUDGET_LR_COLOUR`]) and the distortion loss
//!   ([`BUDGET_LAMBDA_DIST`]) are the budget's own unless the caller sets them. Explicit
//!   `grid`, `sh`, `steps`, `batch` override the choices (`steps` without a budget trains
//!   exactly that many steps on the step schedule, with the base configuration's losses).
//!
//! The run records what it chose and why, and held-out PSNR at [`CURVE_POINTS`] evenly spaced
//! times (evaluation time is excluded from the budget).

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::bench::process_cpu_secs;
use crate::dataset::{Aabb, Dataset};
use crate::field::{res_for_box, ShDegree};
use crate::train::{TrainConfig, TrainView, Trainer, DEFAULT_LANES};

/// Share of the budget trained at the coarse resolution (also the pilot that measures the
/// step cost): the coarse grid fixes the geometry's layout and the occupancy grid before the
/// fine grid adds detail.
pub const COARSE_SHARE: f64 = 0.15;
/// The coarse stage lasts until the occupancy grid has skipped empty space for this many
/// steps (the pilot measurement of the step cost)...
pub const PILOT_STEPS: usize = 16;
/// ...but no longer than this share of the budget.
pub const COARSE_MAX_SHARE: f64 = 0.35;
/// Fewest steps the final grid must get: at the default learning rates Adam needs about this
/// many steps after an upsampling for the new vertices' colours to settle (the held-out curve
/// flattens after ~600 steps at any resolution of the procedural bench).
pub const MIN_FINAL_STEPS: usize = 600;
/// Memory the field, its Adam moments and the lanes' gradient buffers may take.
pub const MEMORY_BUDGET_BYTES: f64 = 2.0 * 1024.0 * 1024.0 * 1024.0;
/// Observations per colour coefficient: a coefficient is fitted from this many views or the
/// view-dependent terms fit noise (SH 1 = 4 coefficients needs 16 views).
pub const VIEWS_PER_SH_COEFF: usize = 4;
/// Highest colour degree the planner picks. SH 2 (`sh` given) has 28 floats per vertex
/// against 13: on lego_100 (60 s CPU budget, 2 cores) it made 165 steps in the first 20 s
/// against 455 with SH 1 and was 4.3 dB behind there, so the budget is better spent on steps.
pub const BUDGET_MAX_SH: ShDegree = ShDegree::One;
/// Coarsest grid the planner picks (below this the scene's layout does not form).
pub const MIN_GRID_RES: usize = 16;
/// Cells whose largest possible step opacity exceeds this stay inside the shrunk box: ten
/// times below the skipping threshold, so faint structure the coarse grid has only begun to
/// form is kept.
pub const SHRINK_ALPHA: f32 = 1e-3;
/// Cells of margin around the occupied ones when shrinking.
pub const SHRINK_PAD_CELLS: usize = 2;
/// Shrink only when the box loses at least a fifth of its volume (else resampling costs
/// more than the empty space).
pub const SHRINK_MAX_SHARE: f64 = 0.8;
/// Held-out evaluations along a budgeted run (the last is the final evaluation).
pub const CURVE_POINTS: usize = 6;
/// Vertices per pixel footprint along a side: one vertex per footprint is the sampling
/// density of the images themselves.
pub const VERTICES_PER_FOOTPRINT: f64 = 1.0;

/// Gradient lanes per worker thread in a budgeted run: with one, a thread that the OS
/// preempts leaves the other idle until the step's end; with two, work stealing evens it out.
pub const LANES_PER_THREAD: usize = 2;

/// Learning rates decay to this share by the end of a budget (DVGO decays to 0.1 over its
/// run). On lego_100 (60 s CPU budget, both runs side by side, 4 lanes) 0.05 reached
/// 30.59 dB against 30.19 dB with the step schedule's 0.2: the last steps refine instead of
/// jittering.
pub const BUDGET_LR_FINAL_RATIO: f32 = 0.05;

/// Weight of the Mip-NeRF 360 distortion loss of a budgeted plain field when the caller sets
/// none (the step schedule's [`TrainConfig::lambda_dist`] is 0). On lego_100 (60 s CPU
/// budget, beside a default run) it reached 30.85 dB against 30.64 dB without, ahead at every
/// curve point; 3e-2 was no better at 30 s. (The loss pulls each ray's weights onto one
/// surface, against semi-transparent haze that only the training views' sides constrain.)
pub const BUDGET_LAMBDA_DIST: f32 = 1e-2;

/// Colour learning rate of a budgeted plain field when the caller sets none (the step
/// schedule's [`TrainConfig::lr_colour`] is 0.2). With the budget's short, decaying schedule
/// a lower colour rate stops the colours from chasing each batch's few rays per vertex: on
/// lego_100 (60 s CPU budget, same batch) 31.65 dB against 30.85 dB at 0.2 (both with
/// [`BUDGET_LAMBDA_DIST`]), ahead from the first curve point (27.82 against 26.50 dB at 10 s);
/// 0.05 was level with 0.1 at 15 s (28.56 against 28.44 dB); halving the density rate as well
/// was 4 dB behind at 5 s.
pub const BUDGET_LR_COLOUR: f32 = 0.1;

/// With several upsampling stages, the final grid starts at this share of the budget.
pub const PROGRESSIVE_END_SHARE: f64 = 0.4;

/// The clock a budget is measured on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BudgetClock {
    /// Wall seconds inside training steps.
    #[default]
    Wall,
    /// Process CPU seconds inside training steps divided by the worker threads: on a machine
    /// shared with other jobs, what the wall clock of the same run would read alone (up to
    /// the serial share of a step). Linux only; elsewhere the wall clock.
    Cpu,
}

/// What the caller fixes; `None` = the planner decides.
#[derive(Clone, Debug, Default)]
pub struct BudgetRequest {
    /// Seconds of training; `None` with `steps` = exactly `steps` steps.
    pub budget_secs: Option<f64>,
    pub clock: BudgetClock,
    pub grid: Option<usize>,
    pub sh: Option<ShDegree>,
    pub steps: Option<usize>,
    pub batch: Option<usize>,
    /// Shrink the scene box to the coarse grid's occupied cells.
    pub shrink: bool,
    /// Gradient lanes; `None` = [`LANES_PER_THREAD`] per worker thread (see [`train_budgeted`]).
    pub lanes: Option<usize>,
    /// Share of the learning rates left at the end of the budget; `None` =
    /// [`BUDGET_LR_FINAL_RATIO`] (with a budget) or `base.lr_final_ratio` (steps only).
    pub lr_final_ratio: Option<f32>,
    /// When the whole box's memory cap set the grid below the pixel footprint's and the box
    /// shrinks, refine the shrunk box's grid up to the footprint or its own memory cap
    /// (off by default: not yet measured against the budget).
    pub memory_after_shrink: bool,
    /// Upsamplings from the coarse grid to the final one (geometric in resolution, evenly
    /// spaced in time up to [`PROGRESSIVE_END_SHARE`] of the budget); 0 or 1 = one jump. 3 on
    /// lego_100: 31.85 dB against 31.61 dB at 60 s, 30.65 against 30.07 at 30 s (one run each);
    /// off until checked on other scenes.
    pub upsample_stages: usize,
    /// Colour learning rate; `None` = [`BUDGET_LR_COLOUR`] (with a budget) or
    /// `base.lr_colour` (steps only).
    pub lr_colour: Option<f32>,
    /// Weight of the distortion loss; `None` = [`BUDGET_LAMBDA_DIST`] (with a budget) or
    /// `base.lambda_dist` (steps only).
    pub lambda_dist: Option<f32>,
}

/// What the planner chose, and the figures it chose from.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BudgetPlan {
    pub budget_secs: Option<f64>,
    pub clock: BudgetClock,
    pub train_views: usize,
    pub pixels: usize,
    /// Median pixel footprint at the scene-box centre, metres.
    pub pixel_footprint_m: f64,
    /// Vertices along the box's longest side at one vertex per footprint.
    pub detail_res: usize,
    /// Largest resolution within [`MEMORY_BUDGET_BYTES`].
    pub memory_res: usize,
    pub coarse_res: usize,
    /// The final resolution (vertices along the longest side).
    pub grid_res: usize,
    pub sh_degree: u8,
    pub batch_rays: usize,
    pub step_ratio: f32,
    /// Measured during the coarse stage.
    pub coarse_secs_per_step: Option<f64>,
    pub coarse_samples_per_ray: Option<f64>,
    /// Steps the final grid was predicted to get.
    pub predicted_final_steps: Option<usize>,
    /// The box after shrinking to the coarse grid's occupied cells (`grid_res` counts
    /// vertices along its longest side), if it shrank.
    pub shrunk_box: Option<crate::dataset::Aabb>,
    /// One line per decision.
    pub reasons: Vec<String>,
}

/// One point of the held-out PSNR-vs-time curve.
#[derive(Clone, Debug, Serialize)]
pub struct CurvePoint {
    /// Training seconds so far (evaluation excluded).
    pub t_s: f64,
    pub step: usize,
    /// Mean held-out PSNR, dB.
    pub psnr: f64,
}

/// A finished budgeted run.
pub struct BudgetRun {
    pub trainer: Trainer,
    pub plan: BudgetPlan,
    pub curve: Vec<CurvePoint>,
    pub steps: usize,
    pub train_secs: f64,
    pub train_cpu_secs: Option<f64>,
    /// `"budget"` or `"steps"`.
    pub stopped_by: &'static str,
}

fn sh_coeffs(sh: ShDegree) -> usize {
    sh.coeffs()
}

fn sh_number(sh: ShDegree) -> u8 {
    sh.degree()
}

/// Median pixel footprint (metres) at the scene-box centre over the training views.
pub fn pixel_footprint_m(ds: &Dataset, views: &[TrainView]) -> f64 {
    let c = (ds.scene_box.min_v() + ds.scene_box.max_v()) * 0.5;
    let mut f: Vec<f64> = views
        .iter()
        .zip(&ds.train)
        .filter_map(|(tv, v)| {
            let fp = tv.footprint.as_ref()?;
            let (w, h) = (v.camera.width as usize, v.camera.height as usize);
            let i = (h / 2) * w + w / 2;
            if i >= tv.rays.len() || tv.rays.z_per_t[i] == 0.0 {
                return None;
            }
            let dist = (v.camera.centre() - c).length();
            Some(dist * fp.pixel_angle(i) as f64)
        })
        .filter(|x| x.is_finite() && *x > 0.0)
        .collect();
    if f.is_empty() {
        return f64::NAN;
    }
    f.sort_by(|a, b| a.total_cmp(b));
    f[f.len() / 2]
}

fn vertices(bx: &Aabb, longest: usize) -> usize {
    res_for_box(bx, longest).iter().product()
}

/// Largest resolution (vertices along the longest side of `bx`) whose field, Adam moments and
/// lane gradients fit the memory budget.
fn memory_res(bx: &Aabb, sh: ShDegree, lanes: usize) -> usize {
    let stride = 1 + 3 * sh_coeffs(sh);
    // field + 2 moments + one gradient buffer per lane, f32; a touched flag per lane.
    let per_vertex = (stride * 4 * (3 + lanes) + lanes) as f64;
    let max_vertices = MEMORY_BUDGET_BYTES / per_vertex;
    let mut r = MIN_GRID_RES;
    while vertices(bx, r + 1) as f64 <= max_vertices && r < 4096 {
        r += 1;
    }
    r
}

/// Trains on `ds` as `req` asks; `base` gives the options the planner does not set (losses,
/// seed, ...). `eval` scores the trainer on held-out views (dB) for the curve; `log` gets
/// progress lines.
pub fn train_budgeted(
    ds: &Dataset,
    base: &TrainConfig,
    req: &BudgetRequest,
    eval: Option<&dyn Fn(&Trainer) -> f64>,
    log: &dyn Fn(&str),
) -> BudgetRun {
    let views: Vec<TrainView> = ds.train.iter().map(TrainView::from_view).collect();
    let pixels: usize = views.iter().map(|v| v.rays.len()).sum();
    let footprint = pixel_footprint_m(ds, &views);
    let ext = [0, 1, 2].map(|k| ds.scene_box.max[k] - ds.scene_box.min[k]);
    let longest = ext.iter().cloned().fold(0.0, f64::max);
    let mut reasons = Vec::new();
    let sh = req.sh.unwrap_or_else(|| {
        let deg = [ShDegree::Two, ShDegree::One, ShDegree::Zero]
            .into_iter()
            .filter(|d| d.degree() <= BUDGET_MAX_SH.degree())
            .find(|d| views.len() >= VIEWS_PER_SH_COEFF * d.coeffs())
            .unwrap_or(ShDegree::Zero);
        reasons.push(format!(
            "SH degree {}: {} training views, {} per colour coefficient",
            sh_number(deg),
            views.len(),
            VIEWS_PER_SH_COEFF
        ));
        deg
    });
    let detail_res = if footprint.is_finite() {
        ((longest / (footprint / VERTICES_PER_FOOTPRINT)).ceil() as usize + 1).max(MIN_GRID_RES)
    } else {
        base.grid_res
    };
    // A budgeted run is not reproducible step for step anyway (where it stops depends on the
    // clock), so its lane count may follow the thread count: each lane costs a gradient grid
    // merged every step (one thread, lego_100 at grid 105: 8 lanes take 16 % more CPU than 2).
    let lanes = req
        .lanes
        .unwrap_or_else(|| {
            let threads = rayon::current_num_threads().max(1);
            let n = (LANES_PER_THREAD * threads).min(DEFAULT_LANES.max(threads));
            reasons.push(format!(
                "{n} gradient lanes: {LANES_PER_THREAD} per worker thread ({threads}), at most {} unless threads need more",
                DEFAULT_LANES
            ));
            n
        })
        .max(1);
    let mem_res = memory_res(&ds.scene_box, sh, lanes);
    let target = match req.grid {
        Some(g) => {
            reasons.push(format!("grid {g}: given"));
            g
        }
        None => {
            let r = detail_res.min(mem_res);
            reasons.push(format!(
                "grid at most {r}: pixel footprint {footprint:.4} m over the {longest:.3} m box side gives {detail_res}, memory allows {mem_res}"
            ));
            r
        }
    };
    let coarse_res = (target / 2).max(MIN_GRID_RES.min(target));
    let batch = req.batch.unwrap_or(base.batch_rays);
    let budget = req.budget_secs;
    let steps_cap = req.steps;
    let mut cfg = TrainConfig {
        grid_res: target,
        coarse_res,
        sh,
        batch_rays: batch,
        lanes,
        lr_final_ratio: match (req.lr_final_ratio, budget) {
            (Some(r), _) => r,
            (None, Some(_)) => BUDGET_LR_FINAL_RATIO,
            (None, None) => base.lr_final_ratio,
        },
        lr_colour: match (req.lr_colour, budget) {
            (Some(l), _) => l,
            (None, Some(_)) => BUDGET_LR_COLOUR,
            (None, None) => base.lr_colour,
        },
        lambda_dist: match (req.lambda_dist, budget) {
            (Some(l), _) => l,
            (None, Some(_)) => BUDGET_LAMBDA_DIST,
            (None, None) => base.lambda_dist,
        },
        ..base.clone()
    };
    match (budget, steps_cap) {
        (None, Some(s)) => {
            cfg.steps = s;
            cfg.upsample_steps = vec![s / 9];
        }
        _ => {
            // Resolution changes come from the clock (below), never from the step count.
            cfg.steps = steps_cap.unwrap_or(usize::MAX);
            cfg.upsample_steps = vec![usize::MAX];
        }
    }
    if budget.is_some() {
        reasons.push(format!(
            "learning rates decay to {} of their start by the end of the budget",
            cfg.lr_final_ratio
        ));
    }
    if budget.is_some() {
        reasons.push(format!(
            "colour learning rate {}, distortion loss weight {}",
            cfg.lr_colour, cfg.lambda_dist
        ));
    }
    let mut plan = BudgetPlan {
        budget_secs: budget,
        clock: req.clock,
        train_views: views.len(),
        pixels,
        pixel_footprint_m: footprint,
        detail_res,
        memory_res: mem_res,
        coarse_res,
        grid_res: target,
        sh_degree: sh_number(sh),
        batch_rays: batch,
        step_ratio: cfg.step_ratio,
        coarse_secs_per_step: None,
        coarse_samples_per_ray: None,
        predicted_final_steps: None,
        shrunk_box: None,
        reasons,
    };
    let mut tr = Trainer::new(cfg.clone(), ds.scene_box, views, ds.background);
    let threads = rayon::current_num_threads().min(lanes).max(1) as f64;
    let curve_every = budget.map(|b| b / CURVE_POINTS as f64);
    let mut curve = Vec::new();
    let mut next_eval = curve_every.unwrap_or(f64::INFINITY);
    let (mut secs, mut cpu) = (0.0f64, Some(0.0f64));
    // Coarse-stage cost, measured once the occupancy grid skips empty space.
    let (mut pilot_secs, mut pilot_steps, mut pilot_samples, mut pilot_rays) =
        (0.0, 0usize, 0u64, 0usize);
    let mut upsampled = budget.is_none();
    let mut stopped_by = "steps";
    // Pending (seconds, resolution) upsamplings after the coarse stage.
    let mut stage_plan: Vec<(f64, usize)> = Vec::new();
    loop {
        if steps_cap.is_some_and(|s| tr.step >= s) {
            break;
        }
        if let Some(b) = budget {
            if secs >= b {
                stopped_by = "budget";
                break;
            }
            tr.time_progress = Some((secs / b) as f32);
            let pilot_done = tr.step >= cfg.occupancy_warmup + PILOT_STEPS;
            if !upsampled
                && ((secs >= COARSE_SHARE * b && pilot_done) || secs >= COARSE_MAX_SHARE * b)
            {
                upsampled = true;
                // Cut the box down to what the coarse grid found, at the same voxel sizes.
                if req.shrink && tr.step > cfg.occupancy_warmup {
                    if let Some(bx) =
                        tr.shrink_to_occupied(SHRINK_ALPHA, SHRINK_PAD_CELLS, SHRINK_MAX_SHARE)
                    {
                        plan.reasons.push(format!(
                            "scene box shrunk to the occupied cells: {:?} .. {:?}",
                            bx.min, bx.max
                        ));
                        plan.shrunk_box = Some(bx);
                    }
                }
                let bx = tr.aabb();
                let now_longest = [0, 1, 2]
                    .map(|k| bx.max[k] - bx.min[k])
                    .into_iter()
                    .fold(0.0, f64::max);
                let target_voxel = longest / (target.max(2) - 1) as f64;
                let mut target_now = ((now_longest / target_voxel).round() as usize + 1).max(2);
                // The memory cap was for the whole box: a shrunk box holds finer voxels, up
                // to the pixel footprint's.
                if req.memory_after_shrink
                    && req.grid.is_none()
                    && plan.shrunk_box.is_some()
                    && target < detail_res
                {
                    let detail_voxel = longest / (detail_res.max(2) - 1) as f64;
                    let detail_now = ((now_longest / detail_voxel).round() as usize + 1).max(2);
                    let mem_now = memory_res(&bx, sh, lanes);
                    let r = detail_now.min(mem_now).max(target_now);
                    if r > target_now {
                        plan.reasons.push(format!(
                            "the shrunk box fits grid {r} in memory (the whole box only {target_now} at its voxel size)"
                        ));
                        target_now = r;
                    }
                }
                let coarse_now = tr.field.res.iter().copied().max().unwrap_or(coarse_res);
                let final_res = if pilot_steps > 0 && req.grid.is_none() {
                    let t_c = pilot_secs / pilot_steps as f64;
                    let remaining = b - secs;
                    let fit = |r: usize| remaining / (t_c * r as f64 / coarse_now as f64);
                    let mut r = target_now;
                    while r > coarse_now && fit(r) < MIN_FINAL_STEPS as f64 {
                        r -= 1;
                    }
                    plan.coarse_secs_per_step = Some(t_c);
                    plan.coarse_samples_per_ray =
                        Some(pilot_samples as f64 / pilot_rays.max(1) as f64);
                    plan.predicted_final_steps = Some(fit(r) as usize);
                    if r < target_now {
                        plan.reasons.push(format!(
                            "grid {r} instead of {target_now}: {t_c:.4} s per coarse step leaves {MIN_FINAL_STEPS} steps in {remaining:.1} s only up to {r}"
                        ));
                    } else {
                        plan.reasons.push(format!(
                            "grid {r}: {t_c:.4} s per coarse step predicts {} final steps in {remaining:.1} s",
                            fit(r) as usize
                        ));
                    }
                    r
                } else {
                    target_now
                };
                plan.grid_res = final_res;
                log(&format!(
                    "budget: coarse {coarse_res} -> grid {final_res} at {secs:.1} s, step {}",
                    tr.step
                ));
                // Stage j of k trains resolution coarse·(final/coarse)^(j/k) from an evenly
                // spaced time between now and PROGRESSIVE_END_SHARE of the budget.
                let stages = req.upsample_stages.max(1);
                let end = (PROGRESSIVE_END_SHARE * b).max(secs);
                for j in 1..=stages {
                    let f = j as f64 / stages as f64;
                    let r = (coarse_now as f64 * (final_res as f64 / coarse_now as f64).powf(f))
                        .round() as usize;
                    let at = if stages == 1 {
                        secs
                    } else {
                        secs + (end - secs) * (j - 1) as f64 / (stages - 1) as f64
                    };
                    stage_plan.push((at, r.max(coarse_now)));
                }
                if stages > 1 {
                    plan.reasons.push(format!(
                        "{stages} upsampling stages: {}",
                        stage_plan
                            .iter()
                            .map(|(at, r)| format!("grid {r} from {at:.1} s"))
                            .collect::<Vec<_>>()
                            .join(", ")
                    ));
                }
            }
            while let Some(&(at, r)) = stage_plan.first() {
                if secs < at {
                    break;
                }
                stage_plan.remove(0);
                tr.upsample_to(r);
            }
        }
        let t0 = Instant::now();
        let c0 = process_cpu_secs();
        let st = tr.train_step();
        let wall = t0.elapsed().as_secs_f64();
        let c1 = process_cpu_secs();
        let step_cpu = c0.zip(c1).map(|(a, b)| b - a);
        cpu = cpu.zip(step_cpu).map(|(acc, d)| acc + d);
        let dt = match (req.clock, step_cpu) {
            (BudgetClock::Cpu, Some(c)) => c / threads,
            _ => wall,
        };
        secs += dt;
        if !upsampled && tr.step > cfg.occupancy_warmup {
            pilot_secs += dt;
            pilot_steps += 1;
            pilot_samples += st.samples;
            pilot_rays += st.rays;
        }
        if let Some(ev) = eval {
            if secs >= next_eval && budget.is_some_and(|b| secs < b) {
                let p = ev(&tr);
                curve.push(CurvePoint {
                    t_s: secs,
                    step: tr.step,
                    psnr: p,
                });
                log(&format!("  {secs:.1} s, step {}: {p:.2} dB", tr.step));
                next_eval += curve_every.unwrap_or(f64::INFINITY);
            }
        }
    }
    if let Some(ev) = eval {
        curve.push(CurvePoint {
            t_s: secs,
            step: tr.step,
            psnr: ev(&tr),
        });
    }
    let steps = tr.step;
    BudgetRun {
        trainer: tr,
        plan,
        curve,
        steps,
        train_secs: secs,
        train_cpu_secs: cpu,
        stopped_by,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{ProceduralScene, SceneOptions};

    fn tiny() -> Dataset {
        ProceduralScene::new(0)
            .dataset(&SceneOptions {
                width: 16,
                height: 16,
                train_views: 8,
                test_views: 1,
                supersample: 1,
                ..Default::default()
            })
            .unwrap()
    }

    #[test]
    fn memory_res_is_the_largest_grid_within_the_budget() {
        let per_vertex =
            |sh: ShDegree, lanes: usize| ((1 + 3 * sh.coeffs()) * 4 * (3 + lanes) + lanes) as f64;
        let whole = Aabb {
            min: [-1.5; 3],
            max: [1.5; 3],
        };
        let shrunk = Aabb {
            min: [-0.6, -1.1, -0.4],
            max: [0.7, 1.1, 1.0],
        };
        for (bx, sh, lanes) in [
            (whole, ShDegree::One, 4),
            (shrunk, ShDegree::One, 4),
            (whole, ShDegree::Two, 2),
        ] {
            let r = memory_res(&bx, sh, lanes);
            let bytes = |r: usize| vertices(&bx, r) as f64 * per_vertex(sh, lanes);
            assert!(bytes(r) <= MEMORY_BUDGET_BYTES, "{r} over the budget");
            assert!(bytes(r + 1) > MEMORY_BUDGET_BYTES, "{} still fits", r + 1);
        }
        // The lego-sized sub-box holds a finer grid along its longest side at the same memory.
        let (rw, rs) = (
            memory_res(&whole, ShDegree::One, 4),
            memory_res(&shrunk, ShDegree::One, 4),
        );
        let voxel = |bx: &Aabb, r: usize| {
            (0..3).map(|k| bx.max[k] - bx.min[k]).fold(0.0, f64::max) / (r - 1) as f64
        };
        assert!(voxel(&shrunk, rs) < 0.7 * voxel(&whole, rw));
    }

    #[test]
    fn steps_without_a_budget_train_exactly_that_many() {
        let ds = tiny();
        let req = BudgetRequest {
            steps: Some(12),
            grid: Some(12),
            batch: Some(256),
            ..Default::default()
        };
        let run = train_budgeted(&ds, &TrainConfig::default(), &req, None, &|_| {});
        assert_eq!((run.steps, run.stopped_by), (12, "steps"));
        assert_eq!(run.plan.grid_res, 12);
        // Without a budget the base configuration's losses stand.
        assert_eq!(
            run.trainer.cfg.lambda_dist,
            TrainConfig::default().lambda_dist
        );
        assert!(run.curve.is_empty());
    }

    #[test]
    fn a_budget_stops_training_and_records_its_choices_and_curve() {
        let ds = tiny();
        let budget = 1.5;
        let req = BudgetRequest {
            budget_secs: Some(budget),
            batch: Some(256),
            ..Default::default()
        };
        let eval = |tr: &Trainer| tr.step as f64;
        let run = train_budgeted(&ds, &TrainConfig::default(), &req, Some(&eval), &|_| {});
        assert_eq!(run.stopped_by, "budget");
        assert!(
            run.train_secs >= budget,
            "stopped at {} s of a {budget} s budget",
            run.train_secs
        );
        // 8 views of 16² at 2.3 m, 50° FOV: footprint ≈ 2.3 · 0.87 / 16 ≈ 0.13 m over the
        // 2.1 m box.
        let fp = run.plan.pixel_footprint_m;
        assert!((0.08..0.2).contains(&fp), "footprint {fp}");
        assert!(run.plan.grid_res >= MIN_GRID_RES.min(run.plan.detail_res));
        assert!(run.plan.grid_res <= run.plan.detail_res.min(run.plan.memory_res));
        assert_eq!(run.plan.sh_degree, 0, "8 views are too few for SH 1");
        assert_eq!(run.trainer.cfg.lambda_dist, BUDGET_LAMBDA_DIST);
        assert_eq!(run.trainer.cfg.lr_colour, BUDGET_LR_COLOUR);
        assert!(!run.plan.reasons.is_empty());
        assert!(
            (2..=CURVE_POINTS + 1).contains(&run.curve.len()),
            "{} curve points",
            run.curve.len()
        );
        let last = run.curve.last().unwrap();
        assert_eq!((last.step, last.psnr), (run.steps, run.steps as f64));
        assert!(run.curve.windows(2).all(|w| w[0].t_s <= w[1].t_s));
    }
    #[test]
    fn upsampling_stages_reach_the_final_grid() {
        let ds = tiny();
        let req = BudgetRequest {
            budget_secs: Some(3.0),
            grid: Some(24),
            batch: Some(256),
            upsample_stages: 3,
            ..Default::default()
        };
        let run = train_budgeted(&ds, &TrainConfig::default(), &req, None, &|_| {});
        assert_eq!(run.trainer.field.res, res_for_box(&ds.scene_box, 24));
        let stages = run
            .plan
            .reasons
            .iter()
            .find(|r| r.starts_with("3 upsampling stages"))
            .expect("no stage plan among the reasons");
        // The coarse grid (MIN_GRID_RES = 16) to 24 in three geometric steps.
        for g in ["grid 18 ", "grid 21 ", "grid 24 "] {
            assert!(stages.contains(g), "`{g}` missing from `{stages}`");
        }
    }
}
