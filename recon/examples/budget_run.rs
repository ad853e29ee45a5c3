//! One time-budgeted radiance-field run without building the CLI (what `parallax recon
//! --dataset D --time-budget S` trains), printing the plan, the held-out curve and the final
//! PSNR as JSON: for comparing trainer changes quickly.
//!
//! `cargo run --release -p parallax-recon --example budget_run -- DATASET SECS [wall|cpu]
//! [key=value ...]`; DATASET is a directory or `procedural:SIZE` / `procedural-area:SIZE` (the
//! procedural bench scene at SIZE² px, 40 training and 10 held-out views). With
//! keys `grid`, `sh`, `steps`, `jitter` (0/1), `subpixels`, `shrink`
//! (0/1), `lambda_dist`, `lambda_tv`, `step_ratio`, `lanes`, `batch`, `lr_final`, `lr_density`,
//! `lr_colour`, `lambda_tv_colour`, `ray_run`, `memory_after_shrink` (0/1), `stages`.

use std::path::PathBuf;
use std::time::Instant;

use parallax_recon::bench::process_cpu_secs;
use parallax_recon::budget::{train_budgeted, BudgetClock, BudgetRequest};
use parallax_recon::dataset::load_dataset;
use parallax_recon::field::ShDegree;
use parallax_recon::metrics::{mean, psnr, ssim};
use parallax_recon::scene::{ProceduralScene, SceneOptions};
use parallax_recon::train::{TrainConfig, Trainer};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let t0 = Instant::now();
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(
        args.get(1)
            .ok_or("usage: budget_run DATASET SECS [wall|cpu] [k=v ...]")?,
    );
    let secs: f64 = args.get(2).map_or(Ok(60.0), |s| s.parse())?;
    let clock = match args.get(3).map(String::as_str) {
        Some("cpu") => BudgetClock::Cpu,
        _ => BudgetClock::Wall,
    };
    let mut req = BudgetRequest {
        budget_secs: Some(secs),
        clock,
        shrink: true,
        ..Default::default()
    };
    let mut cfg = TrainConfig::default();
    for kv in args.iter().skip(4) {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| format!("`{kv}`: expected key=value"))?;
        match k {
            "grid" => req.grid = Some(v.parse()?),
            "sh" => req.sh = Some(ShDegree::from_degree(v.parse()?).ok_or("sh: 0, 1 or 2")?),
            "steps" => req.steps = Some(v.parse()?),
            "jitter" => cfg.pixel_jitter = v == "1",
            "subpixels" => cfg.render_subpixels = v.parse()?,
            "shrink" => req.shrink = v == "1",
            "lambda_dist" => req.lambda_dist = Some(v.parse()?),
            "lambda_tv" => cfg.lambda_tv = v.parse()?,
            "lambda_tv_colour" => cfg.lambda_tv_colour = v.parse()?,
            "ray_run" => cfg.ray_run = v.parse()?,
            "stages" => req.upsample_stages = v.parse()?,
            "memory_after_shrink" => req.memory_after_shrink = v == "1",
            "step_ratio" => cfg.step_ratio = v.parse()?,
            "nobudget" => req.budget_secs = None,
            "lanes" => req.lanes = Some(v.parse()?),
            "batch" => req.batch = Some(v.parse()?),
            "lr_final" => req.lr_final_ratio = Some(v.parse()?),
            "lr_density" => cfg.lr_density = v.parse()?,
            "lr_colour" => req.lr_colour = Some(v.parse()?),
            other => return Err(format!("unknown key `{other}`").into()),
        }
    }
    // `procedural[-area]:SIZE`: the procedural bench scene (40 training, 10 held-out views of
    // SIZE² px; `-area`: its area-sampled textures), a scene outside ../shared.
    let ds = match dir.to_str().and_then(|d| d.strip_prefix("procedural")) {
        Some(rest) => {
            let (area, size) = match rest.strip_prefix("-area") {
                Some(r) => (true, r),
                None => (false, rest),
            };
            let size: u32 = match size.trim_start_matches(':') {
                "" => 64,
                s => s.parse()?,
            };
            let mut scene = ProceduralScene::new(0);
            scene.area_sampled = area;
            scene.dataset(&SceneOptions {
                width: size,
                height: size,
                ..Default::default()
            })?
        }
        None => load_dataset(&dir)?,
    };
    let load_secs = t0.elapsed().as_secs_f64();
    let heldout = |tr: &Trainer| -> (f64, f64) {
        let (mut p, mut q) = (Vec::new(), Vec::new());
        for v in &ds.test {
            let r = tr.render(&v.camera, ds.background);
            let gt = v.composited(ds.background);
            p.push(psnr(&r.rgb, &gt, None));
            q.push(ssim(&r.rgb, &gt, None));
        }
        (mean(p).unwrap_or(f64::NAN), mean(q).unwrap_or(f64::NAN))
    };
    let eval = |tr: &Trainer| heldout(tr).0;
    let mut run = train_budgeted(&ds, &cfg, &req, Some(&eval), &|s| eprintln!("{s}"));
    let (p, q) = heldout(&run.trainer);
    // The final field rendered with 1, 2 and 3 rays per pixel side (each pixel of the images
    // is the mean over its footprint), with the render's process CPU seconds.
    let trained_subpixels = run.trainer.cfg.render_subpixels;
    let subpixel_rows: Vec<serde_json::Value> = [1u32, 2, 3]
        .iter()
        .map(|&n| {
            run.trainer.cfg.render_subpixels = n;
            let c0 = process_cpu_secs();
            let (p, q) = heldout(&run.trainer);
            let cpu = c0.zip(process_cpu_secs()).map(|(a, b)| b - a);
            serde_json::json!({"subpixels": n, "psnr_db": p, "ssim": q, "render_cpu_secs": cpu})
        })
        .collect();
    run.trainer.cfg.render_subpixels = trained_subpixels;
    // The same metric on (up to) 10 training views: the gap to held-out says whether the field
    // overfits (a large gap) or underfits (a small one).
    let train_psnr = {
        let n = ds.train.len();
        let picks: Vec<usize> = (0..n.min(10)).map(|i| i * n / n.min(10)).collect();
        let p: Vec<Option<f64>> = picks
            .iter()
            .map(|&i| {
                let v = &ds.train[i];
                let r = run.trainer.render(&v.camera, ds.background);
                psnr(&r.rgb, &v.composited(ds.background), None)
            })
            .collect();
        mean(p).unwrap_or(f64::NAN)
    };
    let out = serde_json::json!({
        "dataset": dir.display().to_string(),
        "args": args[2..].to_vec(),
        "heldout_psnr_db": p,
        "heldout_ssim": q,
        "train_psnr_db": train_psnr,
        "steps": run.steps,
        "stopped_by": run.stopped_by,
        "train_secs": run.train_secs,
        "train_cpu_secs": run.train_cpu_secs,
        "load_secs": load_secs,
        "total_wall_secs": t0.elapsed().as_secs_f64(),
        "plan": run.plan,
        "psnr_curve": run.curve,
        "heldout_by_subpixels": subpixel_rows,
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
