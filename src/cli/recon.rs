//! `parallax recon` (train a radiance field on a dataset, optionally removing an object) and
//! `parallax bench recon` (PSNR-vs-time and removal benchmark).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use parallax_recon::bench::{run_bench, BenchOptions};
use parallax_recon::dataset::{load_dataset, write_nerfstudio, Aabb, Dataset};
use parallax_recon::dynamic::{run_dynamic, DynamicFill, DynamicOptions, MaskMethod};
use parallax_recon::field::ShDegree;
use parallax_recon::inpaint::PatchMatchInpainter;
use parallax_recon::io::{write_depth_png, write_png_unit};
use parallax_recon::metrics::{mean, psnr, ssim};
use parallax_recon::removal::{
    inpaint_only, prepare, render_test, score, train_removal, RemovalConfig, RemovalMode,
};
use parallax_recon::scene::{ProceduralScene, SceneOptions};
use parallax_recon::train::{TrainConfig, TrainView, Trainer};

/// `parallax recon`.
#[derive(Args, Debug)]
pub struct ReconArgs {
    /// Dataset folder (nerfstudio transforms.json or Blender transforms_{train,test}.json), or
    /// `procedural` / `procedural-removal` / `procedural-dynamic` (moving cube, static array of
    /// 12 cameras × `--times` framesets) for the built-in analytic scene.
    #[arg(long)]
    pub dataset: String,
    /// World box of the object to remove: "x0,y0,z0,x1,y1,z1" (metres). Without it, the
    /// dataset's parallax_removable_box is used only with --remove.
    #[arg(long)]
    pub remove_box: Option<String>,
    /// Remove the object given by the dataset's parallax_removable_box or user masks.
    #[arg(long)]
    pub remove: bool,
    /// Train on all inpainted views (ablation) instead of confidence-based view selection.
    #[arg(long)]
    pub no_view_selection: bool,
    /// Remove moving objects: masks from temporal/multi-view inconsistency, quality-scored
    /// frame selection, then training with the masks excluded or inpainted.
    #[arg(long)]
    pub remove_dynamic: bool,
    /// What fills dynamic masks: `exclude` (masked pixels do not supervise) or `inpaint`
    /// (inpainted, trained with confidence-based view selection).
    #[arg(long, default_value = "exclude")]
    pub dynamic_fill: String,
    /// How dynamic masks are found: `auto` (temporal median for static cameras, field residual
    /// otherwise), `temporal`, `field`.
    #[arg(long, default_value = "auto")]
    pub dynamic_method: String,
    /// Also train on every frame as captured and report its scores (`naive_db`).
    #[arg(long)]
    pub dynamic_naive: bool,
    /// Framesets of `procedural-dynamic`.
    #[arg(long, default_value_t = 6)]
    pub times: usize,
    #[arg(long, default_value = "out/recon")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 900)]
    pub steps: usize,
    /// Vertices along the longest side of the scene box.
    #[arg(long, default_value_t = 48)]
    pub grid: usize,
    /// Spherical-harmonics degree of colour (0 or 1).
    #[arg(long, default_value_t = 0)]
    pub sh: u8,
    #[arg(long, default_value_t = 4096)]
    pub batch: usize,
    /// Image size of the procedural datasets.
    #[arg(long, default_value_t = 64)]
    pub size: u32,
    /// Also write the procedural dataset as nerfstudio transforms.json under OUT/dataset.
    #[arg(long)]
    pub write_dataset: bool,
}

/// `parallax bench recon`.
#[derive(Args, Debug)]
pub struct BenchReconArgs {
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Small configuration (smoke test, seconds).
    #[arg(long)]
    pub quick: bool,
    /// lego_100 folder (skipped when absent).
    #[arg(long, default_value = "/work/shared/bench/nerf/lego_100")]
    pub lego: PathBuf,
    #[arg(long, default_value_t = 100)]
    pub eval_every: usize,
    /// Run only these parts: grid, removal, dynamic, lego (repeatable; default all).
    #[arg(long)]
    pub only: Vec<String>,
}

fn parse_box(s: &str) -> Result<Aabb> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--remove-box `{s}`: expected 6 numbers"))?;
    if v.len() != 6 {
        bail!("--remove-box `{s}`: expected 6 numbers, got {}", v.len());
    }
    let (lo, hi) = ([v[0], v[1], v[2]], [v[3], v[4], v[5]]);
    Ok(Aabb {
        min: [0, 1, 2].map(|k| lo[k].min(hi[k])),
        max: [0, 1, 2].map(|k| lo[k].max(hi[k])),
    })
}

fn load(args: &ReconArgs) -> Result<Dataset> {
    let removal = args.dataset == "procedural-removal";
    let dynamic = args.dataset == "procedural-dynamic";
    if args.dataset == "procedural" || removal || dynamic {
        let scene = ProceduralScene::new(0);
        let opts = if dynamic {
            SceneOptions {
                width: args.size,
                height: args.size,
                train_views: 12,
                test_views: 6,
                times: args.times,
                with_moving: true,
                blur_every: 7,
                ..Default::default()
            }
        } else {
            SceneOptions {
                width: args.size,
                height: args.size,
                with_removable: removal,
                ..Default::default()
            }
        };
        let ds = scene.dataset(&opts)?;
        if args.write_dataset {
            write_nerfstudio(&args.out.join("dataset"), &ds)?;
        }
        return Ok(ds);
    }
    load_dataset(Path::new(&args.dataset)).with_context(|| format!("loading {}", args.dataset))
}

fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(v)?)
        .with_context(|| format!("writing {}", path.display()))
}

/// Runs `parallax recon`.
pub fn run_recon(args: &ReconArgs) -> Result<()> {
    let ds = load(args)?;
    std::fs::create_dir_all(&args.out)?;
    let train = TrainConfig {
        grid_res: args.grid,
        coarse_res: args.grid / 2,
        upsample_steps: vec![args.steps / 9],
        steps: args.steps,
        batch_rays: args.batch,
        sh: if args.sh >= 1 {
            ShDegree::One
        } else {
            ShDegree::Zero
        },
        ..Default::default()
    };
    let bx = match &args.remove_box {
        Some(s) => Some(parse_box(s)?),
        None if args.remove || args.dataset == "procedural-removal" => {
            ds.removable_box.map(|b| b.padded(0.01))
        }
        None => None,
    };
    let removing = bx.is_some() || args.remove;
    if args.remove_dynamic {
        if removing {
            bail!("--remove-dynamic cannot be combined with --remove / --remove-box");
        }
        return run_recon_dynamic(args, &ds, train);
    }
    tracing::info!(
        "dataset: {} train / {} test views, scene box {:?}",
        ds.train.len(),
        ds.test.len(),
        ds.scene_box
    );
    let t0 = Instant::now();
    let renders_dir = args.out.join("renders");
    if !removing {
        let views = ds.train.iter().map(TrainView::from_view).collect();
        let mut tr = Trainer::new(train, ds.scene_box, views, ds.background);
        for _ in 0..args.steps {
            tr.train_step();
        }
        let secs = t0.elapsed().as_secs_f64();
        let (mut ps, mut ss) = (Vec::new(), Vec::new());
        for v in &ds.test {
            let r = tr.render(&v.camera, ds.background);
            let gt = v.composited(ds.background);
            ps.push(psnr(&r.rgb, &gt, None));
            ss.push(ssim(&r.rgb, &gt, None));
            write_png_unit(&renders_dir.join(format!("{}.png", v.name)), &r.rgb)?;
            write_depth_png(
                &renders_dir.join(format!("{}_depth.png", v.name)),
                &r.depth_m,
                1e-3,
            )?;
        }
        let metrics = serde_json::json!({
            "heldout_psnr_db": mean(ps),
            "heldout_ssim": mean(ss),
            "train_secs": secs,
            "steps": args.steps,
            "test_views": ds.test.len(),
        });
        write_json(&args.out.join("metrics.json"), &metrics)?;
        println!("{}", serde_json::to_string_pretty(&metrics)?);
        return Ok(());
    }
    let cfg = RemovalConfig {
        train: TrainConfig {
            lambda_depth: RemovalConfig::default().train.lambda_depth,
            lambda_dist: RemovalConfig::default().train.lambda_dist,
            ..train
        },
        ..Default::default()
    };
    let inp = PatchMatchInpainter::default();
    let prep = prepare(&ds, bx.as_ref(), &inp, &cfg.mask)?;
    let masks_dir = args.out.join("masks");
    for (v, m) in ds
        .train
        .iter()
        .chain(&ds.test)
        .zip(prep.train_masks.iter().chain(&prep.test_masks))
    {
        write_png_unit(&masks_dir.join(format!("{}.png", v.name)), m)?;
    }
    for (v, (rgb, _)) in ds.train.iter().zip(&prep.inpainted) {
        write_png_unit(
            &args.out.join("inpainted").join(format!("{}.png", v.name)),
            rgb,
        )?;
    }
    let mode = if args.no_view_selection {
        RemovalMode::AllViews
    } else {
        RemovalMode::ViewSelection
    };
    let (tr, sel) = train_removal(&ds, &prep, &cfg, mode);
    let secs = t0.elapsed().as_secs_f64();
    let renders = render_test(&tr, &ds);
    for (v, r) in ds.test.iter().zip(&renders) {
        write_png_unit(&renders_dir.join(format!("{}.png", v.name)), &r.rgb)?;
        write_depth_png(
            &renders_dir.join(format!("{}_depth.png", v.name)),
            &r.depth_m,
            1e-3,
        )?;
    }
    let has_gt = ds.test.iter().all(|v| v.clean_rgb.is_some()) && !ds.test.is_empty();
    let (field_metrics, baseline) = if has_gt {
        let preds: Vec<_> = renders
            .iter()
            .map(|r| (r.rgb.clone(), Some(r.depth_m.clone())))
            .collect();
        let a = inpaint_only(&ds, &prep.test_masks, &inp)?;
        (
            Some(score(&ds.test, &preds, &prep.test_masks)?),
            Some(score(&ds.test, &a, &prep.test_masks)?),
        )
    } else {
        (None, None)
    };
    let metrics = serde_json::json!({
        "mode": mode,
        "removal_box": bx,
        "train_secs": secs,
        "steps": args.steps,
        "removal": field_metrics,
        "inpaint_only": baseline,
        "selection": sel,
    });
    write_json(&args.out.join("metrics.json"), &metrics)?;
    println!("{}", serde_json::to_string_pretty(&metrics)?);
    Ok(())
}

fn run_recon_dynamic(args: &ReconArgs, ds: &Dataset, train: TrainConfig) -> Result<()> {
    let fill = match args.dynamic_fill.as_str() {
        "exclude" => DynamicFill::Exclude,
        "inpaint" => DynamicFill::Inpaint,
        other => bail!("--dynamic-fill `{other}`: expected exclude or inpaint"),
    };
    let method = match args.dynamic_method.as_str() {
        "auto" => MaskMethod::Auto,
        "temporal" => MaskMethod::Temporal,
        "field" => MaskMethod::FieldResidual,
        other => bail!("--dynamic-method `{other}`: expected auto, temporal or field"),
    };
    let opts = DynamicOptions {
        fill,
        method,
        ..Default::default()
    };
    let t0 = Instant::now();
    let inp = PatchMatchInpainter::default();
    let run = run_dynamic(ds, &train, &opts, &inp, args.dynamic_naive, &|s| {
        tracing::info!("{s}")
    })?;
    let secs = t0.elapsed().as_secs_f64();
    let masks_dir = args.out.join("dynamic_masks");
    for (v, m) in ds.train.iter().zip(&run.masks.masks) {
        write_png_unit(&masks_dir.join(format!("{}.png", v.name)), m)?;
    }
    let renders_dir = args.out.join("renders");
    for (v, r) in ds.test.iter().zip(&run.renders) {
        write_png_unit(&renders_dir.join(format!("{}.png", v.name)), &r.rgb)?;
        write_depth_png(
            &renders_dir.join(format!("{}_depth.png", v.name)),
            &r.depth_m,
            1e-3,
        )?;
    }
    for (v, m) in ds.test.iter().zip(&run.eval_masks) {
        write_png_unit(
            &args.out.join("eval_masks").join(format!("{}.png", v.name)),
            m,
        )?;
    }
    let metrics = serde_json::json!({
        "mode": "remove_dynamic",
        "train_secs": secs,
        "steps": args.steps,
        "dynamic": run.report,
    });
    write_json(&args.out.join("metrics.json"), &metrics)?;
    let r = &run.report;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "naive_db": r.naive_db,
            "masked_db": r.masked_db,
            "iou": r.iou,
            "iou_grown": r.iou_grown,
            "frames_kept": r.frames_kept,
            "frames_total": r.frames_total,
            "dropped": r.dropped,
            "temporal_frames": r.temporal_frames,
            "field_residual_frames": r.field_residual_frames,
            "psnr_full_db": r.masked.psnr_full_db,
            "metrics": args.out.join("metrics.json"),
        }))?
    );
    Ok(())
}

/// Runs `parallax bench recon`.
pub fn run_bench_recon(args: &BenchReconArgs) -> Result<()> {
    let opts = BenchOptions {
        quick: args.quick,
        lego_dir: Some(args.lego.clone()),
        eval_every: args.eval_every,
        only: args.only.clone(),
    };
    let report = run_bench(&opts, &|s| eprintln!("{s}"))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for r in report.runs.iter().chain(report.lego.iter()) {
            println!(
                "{:<16} {}x{} grid {:>3} step {:.1}: {:6.2} dB  SSIM {:.4}  {:6.1} s  {} steps",
                r.name,
                r.width,
                r.height,
                r.grid_res,
                r.step_ratio,
                r.heldout_psnr_db,
                r.heldout_ssim,
                r.train_secs,
                r.steps
            );
        }
        if let Some(d) = &report.dynamic {
            println!(
                "dynamic (masked PSNR): naive {:?} dB, masked {:?} dB, inpaint {:?} dB, IoU {:?}, field-residual IoU {:?}",
                d.naive_db, d.masked_db, d.inpaint_db, d.iou, d.iou_field_residual
            );
        }
        if let Some(rm) = &report.removal {
            println!(
                "removal (masked PSNR): inpaint-only {:?} dB, all views {:?} dB, view selection {:?} dB",
                rm.inpaint_only_db, rm.all_views_db, rm.view_selection_db
            );
        }
    }
    Ok(())
}
