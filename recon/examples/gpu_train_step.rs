//! Time per training step on the GPU (the WGSL training step of `gpu_train`) beside the CPU
//! trainer's, on one dataset with one configuration: both trainers start from the same field
//! and draw the same batches, so their loss curves and held-out PSNRs also show the parity.
//!
//! `cargo run --release -p parallax-recon --features gpu --example gpu_train_step -- DATASET
//! [steps=N] [grid=N] [sh=0|1] [batch=N]`; prints JSON with process CPU seconds (user + sys,
//! every thread, lavapipe's included) and wall seconds per step for each.

use std::path::PathBuf;
use std::time::Instant;

use parallax_recon::bench::process_cpu_secs;
use parallax_recon::dataset::load_dataset;
use parallax_recon::field::ShDegree;
use parallax_recon::gpu_train::GpuTraining;
use parallax_recon::metrics::{mean, psnr};
use parallax_recon::train::{TrainConfig, TrainView, Trainer};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(
        args.get(1)
            .ok_or("usage: gpu_train_step DATASET [steps=N] [grid=N] [sh=0|1] [batch=N]")?,
    );
    let mut steps = 30usize;
    let mut cfg = TrainConfig {
        grid_res: 64,
        coarse_res: 64,
        upsample_steps: vec![],
        sh: ShDegree::One,
        ..Default::default()
    };
    for kv in args.iter().skip(2) {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| format!("`{kv}`: expected key=value"))?;
        match k {
            "steps" => steps = v.parse()?,
            "grid" => {
                cfg.grid_res = v.parse()?;
                cfg.coarse_res = cfg.grid_res;
            }
            "sh" => {
                cfg.sh = if v == "1" {
                    ShDegree::One
                } else {
                    ShDegree::Zero
                }
            }
            "batch" => cfg.batch_rays = v.parse()?,
            other => return Err(format!("unknown key `{other}`").into()),
        }
    }
    cfg.steps = steps;
    let ds = load_dataset(&dir)?;
    let gpu = GpuTraining::new()?;
    let run = |cfg: TrainConfig| {
        let views = ds.train.iter().map(TrainView::from_view).collect();
        let mut tr = Trainer::new(cfg, ds.scene_box, views, ds.background);
        let (c0, w0) = (process_cpu_secs().unwrap_or(f64::NAN), Instant::now());
        let losses: Vec<f64> = (0..steps).map(|_| tr.train_step().rgb_mse).collect();
        let cpu_s = process_cpu_secs().unwrap_or(f64::NAN) - c0;
        let wall_s = w0.elapsed().as_secs_f64();
        let p = mean(
            ds.test
                .iter()
                .map(|v| {
                    psnr(
                        &tr.render(&v.camera, ds.background).rgb,
                        &v.composited(ds.background),
                        None,
                    )
                })
                .collect::<Vec<_>>(),
        );
        (
            losses,
            cpu_s / steps as f64,
            wall_s / steps as f64,
            p,
            tr.field.data,
        )
    };
    let (lc, cpu_c, cpu_w, cpu_db, fc) = run(cfg.clone());
    let (lg, gpu_c, gpu_w, gpu_db, fg) = run(TrainConfig {
        gpu: Some(gpu.clone()),
        ..cfg.clone()
    });
    let max_rel = lc
        .iter()
        .zip(&lg)
        .map(|(a, b)| (a - b).abs() / a)
        .fold(0f64, f64::max);
    let field_max_abs_diff = fc
        .iter()
        .zip(&fg)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let mut diffs: Vec<f32> = fc.iter().zip(&fg).map(|(a, b)| (a - b).abs()).collect();
    diffs.sort_by(f32::total_cmp);
    let pct = |q: f64| {
        diffs
            .get(((diffs.len() as f64 - 1.0) * q) as usize)
            .copied()
    };
    let field_share_differing =
        fc.iter().zip(&fg).filter(|(a, b)| a != b).count() as f64 / fc.len().max(1) as f64;
    let moved = fc.iter().filter(|&&a| a != 0.0).count() as f64 / fc.len().max(1) as f64;
    let out = serde_json::json!({
        "dataset": dir.display().to_string(),
        "adapter": gpu.adapter_name(),
        "steps": steps,
        "grid": cfg.grid_res,
        "sh": cfg.sh.coeffs(),
        "batch": cfg.batch_rays,
        "threads": rayon::current_num_threads(),
        "cpu_trainer": {"cpu_s_per_step": cpu_c, "wall_s_per_step": cpu_w, "heldout_psnr_db": cpu_db, "last_loss": lc.last()},
        "gpu_trainer": {"cpu_s_per_step": gpu_c, "wall_s_per_step": gpu_w, "heldout_psnr_db": gpu_db, "last_loss": lg.last()},
        "loss_curve_max_rel_diff": max_rel,
        "loss_curve_cpu": lc,
        "loss_curve_gpu": lg,
        "field_share_trained": moved,
        "field_max_abs_diff": field_max_abs_diff,
        "field_abs_diff_p50_p99": [pct(0.5), pct(0.99)],
        "field_share_differing": field_share_differing,
    });
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
