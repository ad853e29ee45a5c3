//! `parallax bench recon`: held-out PSNR/SSIM against training wall time and steps on the
//! procedural scene (several grid resolutions and sample spacings, 64² and 128² views), the
//! object-removal comparison (inpaint-only vs all views vs view selection), the dynamic-object
//! comparison (naive vs masked, exclusion vs inpainting, mask IoU), and
//! bench/nerf/lego_100 when present. Training time excludes evaluation renders.

use std::path::PathBuf;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use parallax_core::ImageF32;

use crate::budget::{train_budgeted, BudgetClock, BudgetPlan, BudgetRequest};
use crate::dataset::{load_dataset, Aabb, Dataset};
use crate::dynamic::{
    detect_dynamic, mean_iou, run_dynamic, DynamicFill, DynamicOptions, DynamicReport, MaskMethod,
};
use crate::error::Result;
use crate::inpaint::PatchMatchInpainter;
use crate::metrics::{mean, psnr, ssim};
use crate::removal::{
    inpaint_only, prepare, render_test, score, seen_from_other_views, shadowed_in_other_views,
    train_removal, RemovalConfig, RemovalMetrics, RemovalMode, SelectionLog,
};
use crate::scene::{ProceduralScene, SceneOptions};
use crate::train::{TrainConfig, TrainView, Trainer};

/// One point of a PSNR-vs-time curve.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CurvePoint {
    pub step: usize,
    pub train_secs: f64,
    /// CPU-seconds (all threads) spent in training steps.
    pub train_cpu_secs: Option<f64>,
    pub heldout_psnr_db: f64,
    pub heldout_ssim: f64,
}

/// One training run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunReport {
    pub name: String,
    pub dataset: String,
    pub width: u32,
    pub height: u32,
    pub train_views: usize,
    pub test_views: usize,
    pub grid_res: usize,
    pub sh_degree: u8,
    pub step_ratio: f32,
    pub batch_rays: usize,
    pub steps: usize,
    pub train_secs: f64,
    pub train_cpu_secs: Option<f64>,
    /// Wall time when held-out PSNR first reached 27 dB (curve resolution), if it did.
    pub secs_to_27db: Option<f64>,
    pub heldout_psnr_db: f64,
    pub heldout_ssim: f64,
    /// Mean samples per ray in the last step (after empty-space skipping).
    pub samples_per_ray: f64,
    /// Process peak resident memory after this run (cumulative over the bench), MB.
    pub peak_rss_mb: Option<f64>,
    pub curve: Vec<CurvePoint>,
    /// What the time-budget planner chose (budgeted runs).
    #[serde(default)]
    pub plan: Option<BudgetPlan>,
}

/// The removal comparison (masked PSNR on held-out views vs the object-free ground truth).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RemovalReport {
    /// Which scene (and capture) this was measured on.
    pub scene: String,
    pub width: u32,
    pub height: u32,
    pub train_views: usize,
    pub test_views: usize,
    pub grid_res: usize,
    /// Share of the held-out views' masked pixels whose object-free surface point some training
    /// view sees unoccluded (the background "seen from other views"; the rest, e.g. the floor
    /// under the object, only an inpainter can fill).
    pub seen_share: Option<f64>,
    pub inpaint_only_db: Option<f64>,
    pub all_views_db: Option<f64>,
    pub view_selection_db: Option<f64>,
    /// (c) with the per-pixel multi-view check toggled (on when (c) runs without it).
    pub check_ablation: CheckAblation,
    /// Loss weights and multi-view options of (b) and (c).
    pub lambda_depth: f32,
    pub lambda_dist: f32,
    pub multiview_check: bool,
    pub multiview_unseen_always: bool,
    pub inpaint_only: RemovalMetrics,
    pub all_views: RemovalMetrics,
    pub view_selection: RemovalMetrics,
    /// Masked PSNR of (a), (b), (c) over the pixels seen from other views / seen by none.
    pub seen_db: [Option<f64>; 3],
    pub unseen_db: [Option<f64>; 3],
    /// Share of the masked pixels whose surface the training views see only inside the
    /// removed object's cast shadow ([`shadowed_in_other_views`]): what the captures show there
    /// is not the object-free truth, for any method.
    pub shadowed_share: Option<f64>,
    /// Masked PSNR of (a), (b), (c) over the seen pixels outside / inside that shadow.
    pub seen_unshadowed_db: [Option<f64>; 3],
    pub shadowed_db: [Option<f64>; 3],
    pub selection: SelectionLog,
    pub steps: usize,
    pub train_secs_all_views: f64,
    pub train_secs_view_selection: f64,
    pub train_cpu_secs_all_views: Option<f64>,
    pub train_cpu_secs_view_selection: Option<f64>,
    pub inpainter: String,
}

/// Method (c) with [`RemovalConfig::multiview_check`] toggled.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckAblation {
    pub multiview_check: bool,
    pub view_selection_db: Option<f64>,
    /// Masked PSNR over the pixels seen from other views, seen by none, seen outside and
    /// inside the object's shadow.
    pub seen_db: Option<f64>,
    pub unseen_db: Option<f64>,
    pub seen_unshadowed_db: Option<f64>,
    pub shadowed_db: Option<f64>,
    pub metrics: RemovalMetrics,
}

/// Everything the bench measured. The top-level figures are those of the headline run
/// (64², 40 views, grid 48).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BenchReport {
    pub command: String,
    pub threads: usize,
    /// Whether the binary was built with FMA (e.g. `-C target-cpu=native`).
    pub fma: bool,
    pub heldout_psnr_db: Option<f64>,
    pub heldout_ssim: Option<f64>,
    pub train_secs: Option<f64>,
    pub steps: Option<usize>,
    pub runs: Vec<RunReport>,
    /// Removal on [`BenchOptions::removal_scene`] (the simulator's room seen by a rig that
    /// orbits the object) when given, else on the procedural scene.
    pub removal: Option<RemovalReport>,
    /// Removal on the procedural scene when `removal` is another scene.
    pub removal_procedural: Option<RemovalReport>,
    pub dynamic: Option<DynamicBench>,
    /// lego_100 trained with the default time budget ([`LEGO_BUDGET_SECS`]).
    pub lego: Option<RunReport>,
    /// lego_100 and lego_200 (when beside it) with their budgets.
    #[serde(default)]
    pub lego_runs: Vec<RunReport>,
    /// The NeuS surface rows (Chamfer against analytic geometry, lego PSNR).
    #[serde(default)]
    pub surface: Option<crate::surface::bench::SurfaceBench>,
}

/// The dynamic-object comparison on the procedural scene with a moving cube (static array of
/// cameras, several framesets, some shaken frames).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DynamicBench {
    /// Masked PSNR (dB, held-out views, swept region) training on every frame as captured.
    pub naive_db: Option<f64>,
    /// Same with temporal-median masks, quality selection and masked pixels excluded.
    pub masked_db: Option<f64>,
    /// Same with the masked pixels inpainted and confidence-based view selection.
    pub inpaint_db: Option<f64>,
    /// Mean IoU of the temporal masks (before growth) against the true moving-object masks.
    pub iou: Option<f64>,
    /// Mean IoU of field-residual masks (robust field, no temporal stacks used).
    pub iou_field_residual: Option<f64>,
    pub width: u32,
    pub cameras: usize,
    pub framesets: usize,
    pub exclude: DynamicReport,
    pub inpaint: DynamicReport,
    pub field_residual_secs: f64,
}

/// What to run.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Small, fast configuration (smoke test).
    pub quick: bool,
    pub lego_dir: Option<PathBuf>,
    /// Held-out evaluation every this many steps.
    pub eval_every: usize,
    /// Run only these parts (`grid`, `removal`, `dynamic`, `lego`, `surface`); empty = all.
    pub only: Vec<String>,
    /// The scene of the headline removal figures (the caller builds it: this crate does not
    /// depend on the simulator); `None` = the procedural scene.
    pub removal_scene: Option<RemovalScene>,
    /// The clock of the lego runs' time budgets.
    pub budget_clock: BudgetClock,
}

/// A removal benchmark scene: views with object-free ground truth and the object's box.
#[derive(Clone, Debug)]
pub struct RemovalScene {
    pub name: String,
    pub dataset: Dataset,
    /// World box of the object to remove (padded as the user would draw it).
    pub removal_box: Aabb,
    /// Training options (grid over the scene box, steps).
    pub config: RemovalConfig,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            quick: false,
            lego_dir: Some(parallax_core::shared_dir().join("bench/nerf/lego_100")),
            eval_every: 100,
            only: Vec::new(),
            removal_scene: None,
            budget_clock: BudgetClock::Wall,
        }
    }
}

/// lego_100's budget: `parallax recon`'s default.
pub const LEGO_BUDGET_SECS: f64 = 60.0;
/// lego_200's budget (4x the pixels; the acceptance run).
pub const LEGO_200_BUDGET_SECS: f64 = 120.0;

/// Trains `ds` with a time budget as `parallax recon` does by default (the planner picks the
/// configuration), held-out PSNR/SSIM at the curve points.
pub fn run_budget(
    name: &str,
    dataset: &str,
    ds: &Dataset,
    budget_secs: f64,
    clock: BudgetClock,
    log: &dyn Fn(&str),
) -> RunReport {
    let req = BudgetRequest {
        budget_secs: Some(budget_secs),
        clock,
        shrink: true,
        ..Default::default()
    };
    let ssims = std::cell::RefCell::new(Vec::new());
    let eval = |tr: &Trainer| {
        let (p, q) = heldout(tr, ds);
        ssims.borrow_mut().push(q);
        p
    };
    let run = train_budgeted(ds, &TrainConfig::default(), &req, Some(&eval), log);
    let ssims = ssims.into_inner();
    let curve: Vec<CurvePoint> = run
        .curve
        .iter()
        .zip(&ssims)
        .map(|(c, &q)| CurvePoint {
            step: c.step,
            train_secs: c.t_s,
            train_cpu_secs: None,
            heldout_psnr_db: c.psnr,
            heldout_ssim: q,
        })
        .collect();
    let last = curve.last().cloned();
    let v0 = &ds.train[0].camera;
    RunReport {
        name: name.to_string(),
        dataset: dataset.to_string(),
        width: v0.width,
        height: v0.height,
        train_views: ds.train.len(),
        test_views: ds.test.len(),
        grid_res: run.plan.grid_res,
        sh_degree: run.plan.sh_degree,
        step_ratio: run.plan.step_ratio,
        batch_rays: run.plan.batch_rays,
        steps: run.steps,
        train_secs: run.train_secs,
        train_cpu_secs: run.train_cpu_secs,
        secs_to_27db: curve
            .iter()
            .find(|c| c.heldout_psnr_db >= 27.0)
            .map(|c| c.train_secs),
        heldout_psnr_db: last.as_ref().map_or(f64::NAN, |c| c.heldout_psnr_db),
        heldout_ssim: last.as_ref().map_or(f64::NAN, |c| c.heldout_ssim),
        samples_per_ray: run.plan.coarse_samples_per_ray.unwrap_or(f64::NAN),
        peak_rss_mb: peak_rss_mb(),
        curve,
        plan: Some(run.plan),
    }
}

/// Linux's USER_HZ for `/proc/self/stat` times (fixed at 100 on every mainstream arch).
const CLOCK_TICKS_PER_SEC: f64 = 100.0;

/// CPU time (user + system, all threads) of this process so far, seconds; `None` off Linux.
/// On a shared machine this, not wall time, is the comparable cost.
pub fn process_cpu_secs() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = s.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ut: f64 = f.get(11)?.parse().ok()?;
    let st: f64 = f.get(12)?.parse().ok()?;
    Some((ut + st) / CLOCK_TICKS_PER_SEC)
}

/// Process peak resident set (Linux `VmHWM`), MB.
pub fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn heldout(tr: &Trainer, ds: &Dataset) -> (f64, f64) {
    let (mut p, mut s) = (Vec::new(), Vec::new());
    for v in &ds.test {
        let r = tr.render(&v.camera, ds.background);
        let gt = v.composited(ds.background);
        p.push(psnr(&r.rgb, &gt, None));
        s.push(ssim(&r.rgb, &gt, None));
    }
    (mean(p).unwrap_or(f64::NAN), mean(s).unwrap_or(f64::NAN))
}

/// Trains `cfg` on `ds`, evaluating every `eval_every` steps.
pub fn run_one(
    name: &str,
    dataset: &str,
    ds: &Dataset,
    cfg: TrainConfig,
    eval_every: usize,
) -> RunReport {
    let views = ds.train.iter().map(TrainView::from_view).collect();
    let mut tr = Trainer::new(cfg.clone(), ds.scene_box, views, ds.background);
    let mut curve = Vec::new();
    let mut secs = 0.0;
    let mut cpu = Some(0.0);
    let mut spr = 0.0;
    for s in 0..cfg.steps {
        let t0 = Instant::now();
        let c0 = process_cpu_secs();
        let st = tr.train_step();
        secs += t0.elapsed().as_secs_f64();
        cpu = match (cpu, c0, process_cpu_secs()) {
            (Some(acc), Some(a), Some(b)) => Some(acc + b - a),
            _ => None,
        };
        spr = st.samples as f64 / st.rays.max(1) as f64;
        if (s + 1) % eval_every == 0 || s + 1 == cfg.steps {
            let (p, q) = heldout(&tr, ds);
            curve.push(CurvePoint {
                step: s + 1,
                train_secs: secs,
                train_cpu_secs: cpu,
                heldout_psnr_db: p,
                heldout_ssim: q,
            });
        }
    }
    let last = curve.last().cloned().unwrap_or(CurvePoint {
        step: 0,
        train_secs: 0.0,
        train_cpu_secs: None,
        heldout_psnr_db: f64::NAN,
        heldout_ssim: f64::NAN,
    });
    let v0 = &ds.train[0].camera;
    RunReport {
        name: name.to_string(),
        dataset: dataset.to_string(),
        width: v0.width,
        height: v0.height,
        train_views: ds.train.len(),
        test_views: ds.test.len(),
        grid_res: cfg.grid_res,
        sh_degree: cfg.sh.degree(),
        step_ratio: cfg.step_ratio,
        batch_rays: cfg.batch_rays,
        steps: cfg.steps,
        train_secs: secs,
        train_cpu_secs: cpu,
        secs_to_27db: curve
            .iter()
            .find(|c| c.heldout_psnr_db >= 27.0)
            .map(|c| c.train_secs),
        heldout_psnr_db: last.heldout_psnr_db,
        heldout_ssim: last.heldout_ssim,
        samples_per_ray: spr,
        peak_rss_mb: peak_rss_mb(),
        curve,
        plan: None,
    }
}

fn grid_cfg(grid: usize, steps: usize, step_ratio: f32) -> TrainConfig {
    TrainConfig {
        grid_res: grid,
        coarse_res: grid / 2,
        upsample_steps: vec![steps / 6],
        steps,
        step_ratio,
        ..Default::default()
    }
}

/// The procedural scene with its removable box, as a removal benchmark scene.
pub fn procedural_removal_scene(quick: bool) -> Result<RemovalScene> {
    let scene = ProceduralScene::new(0);
    let size = if quick { 32 } else { 64 };
    let opts = SceneOptions {
        width: size,
        height: size,
        train_views: if quick { 16 } else { 40 },
        test_views: if quick { 4 } else { 10 },
        with_removable: true,
        ..Default::default()
    };
    let mut cfg = RemovalConfig::default();
    cfg.train.grid_res = if quick { 32 } else { 48 };
    cfg.train.coarse_res = cfg.train.grid_res / 2;
    cfg.train.steps = if quick { 200 } else { 900 };
    cfg.train.upsample_steps = vec![cfg.train.steps / 9];
    Ok(RemovalScene {
        name: format!("procedural {size}px"),
        dataset: scene.dataset(&opts)?,
        removal_box: scene.removable_box().padded(0.01),
        config: cfg,
    })
}

/// The removal comparison on the procedural scene with its removable box.
pub fn run_removal(quick: bool, log: &dyn Fn(&str)) -> Result<RemovalReport> {
    run_removal_on(&procedural_removal_scene(quick)?, log)
}

/// The removal comparison on `scene`: (a) inpainting each held-out view alone, (b) the field
/// trained on all inpainted views, (c) the field with confidence-based view selection, scored
/// inside the held-out masks against the object-free ground truth.
pub fn run_removal_on(scene: &RemovalScene, log: &dyn Fn(&str)) -> Result<RemovalReport> {
    let ds = &scene.dataset;
    let cfg = &scene.config;
    let inp = PatchMatchInpainter::default();
    log(&format!("removal ({}): masks + inpainting", scene.name));
    let prep = prepare(ds, Some(&scene.removal_box), &inp, &cfg.mask)?;
    let seen = seen_from_other_views(ds, &prep.test_masks);
    let shadowed = shadowed_in_other_views(ds, &prep.test_masks);
    let split_by = |m: &[ImageF32], by: &[ImageF32], keep_seen: bool| -> Vec<ImageF32> {
        m.iter()
            .zip(by)
            .map(|(m, s)| {
                let mut o = m.clone();
                for (x, &v) in o.data.iter_mut().zip(&s.data) {
                    if (v > 0.5) != keep_seen {
                        *x = 0.0;
                    }
                }
                o
            })
            .collect()
    };
    let (seen_masks, unseen_masks) = (
        split_by(&prep.test_masks, &seen, true),
        split_by(&prep.test_masks, &seen, false),
    );
    let (shadow_masks, lit_masks) = (
        split_by(&seen_masks, &shadowed, true),
        split_by(&seen_masks, &shadowed, false),
    );
    let masked_px: f64 = prep.test_masks.iter().map(count).sum();
    let seen_px: f64 = seen_masks.iter().map(count).sum();
    let shadow_px: f64 = shadow_masks.iter().map(count).sum();
    let sub_scores = |preds: &[(ImageF32, Option<ImageF32>)]| -> Result<[Option<f64>; 4]> {
        Ok([
            score(&ds.test, preds, &seen_masks)?.psnr_masked_db,
            score(&ds.test, preds, &unseen_masks)?.psnr_masked_db,
            score(&ds.test, preds, &lit_masks)?.psnr_masked_db,
            score(&ds.test, preds, &shadow_masks)?.psnr_masked_db,
        ])
    };
    let a = inpaint_only(ds, &prep.test_masks, &inp)?;
    let m_a = score(&ds.test, &a, &prep.test_masks)?;
    let sub_a = sub_scores(&a)?;
    type Run = (
        RemovalMetrics,
        [Option<f64>; 4],
        SelectionLog,
        f64,
        Option<f64>,
    );
    let run = |mode: RemovalMode, cfg: &RemovalConfig| -> Result<Run> {
        log(&format!(
            "removal ({}): training {mode:?}{}",
            scene.name,
            if cfg.multiview_check {
                " (multi-view check)"
            } else {
                ""
            }
        ));
        let t0 = Instant::now();
        let c0 = process_cpu_secs();
        let (tr, sel) = train_removal(ds, &prep, cfg, mode);
        let secs = t0.elapsed().as_secs_f64();
        let cpu = c0.zip(process_cpu_secs()).map(|(a, b)| b - a);
        let preds: Vec<_> = render_test(&tr, ds)
            .into_iter()
            .map(|r| (r.rgb, Some(r.depth_m)))
            .collect();
        let sub = sub_scores(&preds)?;
        Ok((
            score(&ds.test, &preds, &prep.test_masks)?,
            sub,
            sel,
            secs,
            cpu,
        ))
    };
    let (m_b, sub_b, _, secs_b, cpu_b) = run(RemovalMode::AllViews, cfg)?;
    let (m_c, sub_c, sel, secs_c, cpu_c) = run(RemovalMode::ViewSelection, cfg)?;
    let toggled = RemovalConfig {
        multiview_check: !cfg.multiview_check,
        ..cfg.clone()
    };
    let (m_t, sub_t, ..) = run(RemovalMode::ViewSelection, &toggled)?;
    let check_ablation = CheckAblation {
        multiview_check: toggled.multiview_check,
        view_selection_db: m_t.psnr_masked_db,
        seen_db: sub_t[0],
        unseen_db: sub_t[1],
        seen_unshadowed_db: sub_t[2],
        shadowed_db: sub_t[3],
        metrics: m_t,
    };
    log(&format!(
        "  removal ({}): (a) {:?} (b) {:?} (c) {:?} dB masked; seen share {:.2}, in shadow {:.2}",
        scene.name,
        m_a.psnr_masked_db,
        m_b.psnr_masked_db,
        m_c.psnr_masked_db,
        seen_px / masked_px.max(1.0),
        shadow_px / masked_px.max(1.0)
    ));
    let cam = ds.test.first().or(ds.train.first()).map(|v| &v.camera);
    Ok(RemovalReport {
        scene: scene.name.clone(),
        width: cam.map_or(0, |c| c.width),
        height: cam.map_or(0, |c| c.height),
        train_views: ds.train.len(),
        test_views: ds.test.len(),
        grid_res: cfg.train.grid_res,
        seen_share: (masked_px > 0.0).then(|| seen_px / masked_px),
        inpaint_only_db: m_a.psnr_masked_db,
        all_views_db: m_b.psnr_masked_db,
        view_selection_db: m_c.psnr_masked_db,
        check_ablation,
        lambda_depth: cfg.train.lambda_depth,
        lambda_dist: cfg.train.lambda_dist,
        multiview_check: cfg.multiview_check,
        multiview_unseen_always: cfg.multiview_unseen_always,
        inpaint_only: m_a,
        all_views: m_b,
        view_selection: m_c,
        seen_db: [sub_a[0], sub_b[0], sub_c[0]],
        unseen_db: [sub_a[1], sub_b[1], sub_c[1]],
        shadowed_share: (masked_px > 0.0).then(|| shadow_px / masked_px),
        seen_unshadowed_db: [sub_a[2], sub_b[2], sub_c[2]],
        shadowed_db: [sub_a[3], sub_b[3], sub_c[3]],
        selection: sel,
        steps: cfg.train.steps,
        train_secs_all_views: secs_b,
        train_secs_view_selection: secs_c,
        train_cpu_secs_all_views: cpu_b,
        train_cpu_secs_view_selection: cpu_c,
        inpainter: "patchmatch".into(),
    })
}

fn count(m: &ImageF32) -> f64 {
    m.data.iter().filter(|&&x| x > 0.5).count() as f64
}

/// The dynamic-object comparison (see [`DynamicBench`]).
pub fn run_dynamic_bench(quick: bool, log: &dyn Fn(&str)) -> Result<DynamicBench> {
    let scene = ProceduralScene::new(0);
    let size = if quick { 32 } else { 64 };
    let (cams, times) = if quick { (6, 5) } else { (12, 6) };
    let opts = SceneOptions {
        width: size,
        height: size,
        train_views: cams,
        test_views: if quick { 3 } else { 6 },
        times,
        with_moving: true,
        blur_every: 7,
        ..Default::default()
    };
    let ds = scene.dataset(&opts)?;
    let train = TrainConfig {
        grid_res: if quick { 32 } else { 48 },
        coarse_res: if quick { 16 } else { 24 },
        steps: if quick { 200 } else { 900 },
        upsample_steps: vec![if quick { 30 } else { 100 }],
        ..Default::default()
    };
    let inp = PatchMatchInpainter::default();
    let excl_opts = DynamicOptions::default();
    let exclude = run_dynamic(&ds, &train, &excl_opts, &inp, true, log)?.report;
    let inp_opts = DynamicOptions {
        fill: DynamicFill::Inpaint,
        ..Default::default()
    };
    let mut inpaint = run_dynamic(&ds, &train, &inp_opts, &inp, false, log)?.report;
    inpaint.naive = exclude.naive.clone();
    inpaint.naive_db = exclude.naive_db;
    log("dynamic: field-residual masks");
    let t0 = Instant::now();
    let fr_opts = DynamicOptions {
        method: MaskMethod::FieldResidual,
        ..Default::default()
    };
    let fr = detect_dynamic(&ds, &fr_opts);
    let field_residual_secs = t0.elapsed().as_secs_f64();
    Ok(DynamicBench {
        naive_db: exclude.naive_db,
        masked_db: exclude.masked_db,
        inpaint_db: inpaint.masked_db,
        iou: exclude.iou,
        iou_field_residual: mean_iou(&ds.train, &fr.detected),
        width: size,
        cameras: cams,
        framesets: times,
        exclude,
        inpaint,
        field_residual_secs,
    })
}

/// Runs the whole benchmark; `log` receives progress lines.
pub fn run_bench(opts: &BenchOptions, log: &dyn Fn(&str)) -> Result<BenchReport> {
    let scene = ProceduralScene::new(0);
    // The same scene with hard-edged, area-sampled checkers (see `ProceduralScene::area_sampled`).
    let mut area_scene = ProceduralScene::new(0);
    area_scene.area_sampled = true;
    let ev = opts.eval_every.max(1);
    let mut runs = Vec::new();
    let want = |part: &str| opts.only.is_empty() || opts.only.iter().any(|p| p == part);
    let configs: Vec<(&str, u32, bool, TrainConfig)> = if !want("grid") {
        Vec::new()
    } else if opts.quick {
        vec![("32px_g32", 32, false, grid_cfg(32, 200, 0.5))]
    } else {
        vec![
            ("64px_g48", 64, false, grid_cfg(48, 600, 0.5)),
            ("64px_g32", 64, false, grid_cfg(32, 600, 0.5)),
            ("64px_g48_step1", 64, false, grid_cfg(48, 600, 1.0)),
            ("64px_g64", 64, false, grid_cfg(64, 600, 0.5)),
            ("128px_g64", 128, false, grid_cfg(64, 800, 0.5)),
            ("128px_g96", 128, false, grid_cfg(96, 800, 0.5)),
            ("64px_g48_area_sampled", 64, true, grid_cfg(48, 600, 0.5)),
            ("128px_g64_area_sampled", 128, true, grid_cfg(64, 800, 0.5)),
        ]
    };
    let mut cache: Option<(u32, bool, Dataset)> = None;
    for (name, size, area, cfg) in configs {
        if cache.as_ref().map(|c| (c.0, c.1)) != Some((size, area)) {
            let so = SceneOptions {
                width: size,
                height: size,
                train_views: 40,
                test_views: 10,
                ..Default::default()
            };
            let sc = if area { &area_scene } else { &scene };
            cache = Some((size, area, sc.dataset(&so)?));
        }
        let Some((_, _, ds)) = &cache else { continue };
        log(&format!("run {name}"));
        let dataset = if area {
            "procedural, area-sampled textures"
        } else {
            "procedural"
        };
        let r = run_one(name, dataset, ds, cfg, ev);
        log(&format!(
            "  {name}: {:.2} dB, SSIM {:.4}, {:.1} s, {} steps",
            r.heldout_psnr_db, r.heldout_ssim, r.train_secs, r.steps
        ));
        runs.push(r);
    }
    drop(cache);
    let (removal, removal_procedural) = match (&opts.removal_scene, want("removal")) {
        (_, false) => (None, None),
        (None, true) => (Some(run_removal(opts.quick, log)?), None),
        (Some(sc), true) => (
            Some(run_removal_on(sc, log)?),
            Some(run_removal(opts.quick, log)?),
        ),
    };
    let dynamic = if want("dynamic") {
        let d = run_dynamic_bench(opts.quick, log)?;
        log(&format!(
            "  dynamic: naive {:?} dB, masked {:?} dB, inpaint {:?} dB, IoU {:?} (field residual {:?})",
            d.naive_db, d.masked_db, d.inpaint_db, d.iou, d.iou_field_residual
        ));
        Some(d)
    } else {
        None
    };
    let mut lego_runs = Vec::new();
    if want("lego") {
        if let Some(dir) = &opts.lego_dir {
            // lego_100 beside lego_200 in bench/nerf: the budget scales with the pixels.
            let mut sets = vec![(dir.clone(), if opts.quick { 5.0 } else { LEGO_BUDGET_SECS })];
            if let Some(parent) = dir.parent().filter(|_| !opts.quick) {
                sets.push((parent.join("lego_200"), LEGO_200_BUDGET_SECS));
            }
            for (d, budget) in sets {
                if !d.join("transforms_train.json").is_file() {
                    continue;
                }
                let name = d
                    .file_name()
                    .map_or("lego".into(), |n| n.to_string_lossy().into_owned());
                log(&format!(
                    "run {name} (time budget {budget} s, {:?} clock)",
                    opts.budget_clock
                ));
                let ds = load_dataset(&d)?;
                let r = run_budget(
                    &name,
                    &d.display().to_string(),
                    &ds,
                    budget,
                    opts.budget_clock,
                    log,
                );
                log(&format!(
                    "  {name}: {:.2} dB, {:.1} s, {} steps, grid {}, SH {}",
                    r.heldout_psnr_db, r.train_secs, r.steps, r.grid_res, r.sh_degree
                ));
                lego_runs.push(r);
            }
        }
    }
    let lego = lego_runs.first().cloned();
    let surface = if want("surface") {
        log("run surface");
        let lego = opts.lego_dir.as_deref();
        Some(crate::surface::bench::run_surface_bench(
            opts.quick, lego, ev, log,
        )?)
    } else {
        None
    };
    let head = runs.first().cloned();
    let pick = |f: fn(&RunReport) -> f64| head.as_ref().map(f);
    Ok(BenchReport {
        command: "cargo run --release -- bench recon --json".into(),
        threads: rayon::current_num_threads(),
        fma: cfg!(target_feature = "fma"),
        heldout_psnr_db: pick(|r| r.heldout_psnr_db),
        heldout_ssim: pick(|r| r.heldout_ssim),
        train_secs: pick(|r| r.train_secs),
        steps: head.as_ref().map(|r| r.steps),
        runs,
        removal,
        removal_procedural,
        dynamic,
        lego,
        lego_runs,
        surface,
    })
}
