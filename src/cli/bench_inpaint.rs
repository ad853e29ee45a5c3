//! `parallax bench inpaint`: the 2D inpainters of object removal on the simulator's room —
//! masked PSNR / SSIM and depth error against the object-free truth inside the refined box
//! masks, against time per view: the speed/accuracy curve of the built-in PatchMatch over its
//! knobs, beside OpenCV's Telea / Navier–Stokes (feature `opencv`) and ONNX models (feature
//! `onnx`: `--onnx-model`, and the reference diffusion model recon::onnx_proto builds).
//!
//! OpenCV's time includes starting its Python process per view (~0.5 s here).
//!
//! This scores per-frame inpainting alone, the removal benchmark's (a); `bench recon --only
//! removal` trains the fields (b) and (c) on top of one inpainter.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use parallax_recon::inpaint::{Inpainter, PatchMatchInpainter};
use parallax_recon::removal::{inpaint_only, object_masks, score, RemovalMetrics};

use super::recon::{sim_room_orbit_scene, SIM_ROOM_FRAMESETS, SIM_ROOM_WIDTH};

#[derive(Args, Debug)]
pub struct BenchInpaintArgs {
    /// Image width of the rendered room (height 3/4 of it).
    #[arg(long, default_value_t = SIM_ROOM_WIDTH)]
    pub width: u32,
    /// Array positions around the crate.
    #[arg(long, default_value_t = SIM_ROOM_FRAMESETS)]
    pub framesets: usize,
    /// An ONNX inpainting model to score beside the others (binary built with `--features onnx`).
    #[arg(long)]
    pub onnx_model: Option<std::path::PathBuf>,
    /// Print the rows as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(serde::Serialize)]
struct Row {
    inpainter: String,
    settings: String,
    ms_per_view: f64,
    #[serde(flatten)]
    metrics: RemovalMetrics,
}

/// Every inpainter is deterministic, so repeated passes differ only in time.
const TIMING_PASSES: usize = 2;

/// PatchMatch settings of the curve, cheapest first: (patch radius, EM iterations, PatchMatch
/// sweeps). The default (3, 4, 4) is among them.
const PATCHMATCH_CURVE: [(usize, usize, usize); 5] =
    [(2, 1, 1), (2, 2, 2), (3, 2, 2), (3, 4, 4), (4, 6, 6)];

fn candidates(args: &BenchInpaintArgs) -> Result<Vec<(String, Box<dyn Inpainter>)>> {
    let mut v: Vec<(String, Box<dyn Inpainter>)> = Vec::new();
    for (r, em, pm) in PATCHMATCH_CURVE {
        let inp = PatchMatchInpainter {
            patch_radius: r,
            em_iters: em,
            pm_iters: pm,
            ..PatchMatchInpainter::default()
        };
        v.push((
            format!("patch {} px, EM {em}, sweeps {pm}", 2 * r + 1),
            Box::new(inp),
        ));
    }
    #[cfg(feature = "opencv")]
    {
        use parallax_recon::inpaint_opencv::{OpenCvInpainter, OpenCvMethod};
        for m in [OpenCvMethod::Telea, OpenCvMethod::NavierStokes] {
            let inp = OpenCvInpainter::new(m);
            if inp.available() {
                v.push((format!("radius {} px", inp.radius_px), Box::new(inp)));
            } else {
                eprintln!(
                    "opencv: {} cannot import cv2: skipped",
                    inp.python.display()
                );
            }
        }
    }
    #[cfg(feature = "onnx")]
    {
        use parallax_recon::inpaint_onnx::{runtime, OnnxInpainter, OnnxOptions};
        use parallax_recon::onnx_proto::{diffusion_inpainter, DIFFUSION_DEFAULT_ITERATIONS};
        match runtime(None) {
            Ok(_) => {
                for iters in [
                    DIFFUSION_DEFAULT_ITERATIONS,
                    4 * DIFFUSION_DEFAULT_ITERATIONS,
                ] {
                    let bytes = diffusion_inpainter(iters, None, 1.0);
                    let inp = OnnxInpainter::from_bytes(
                        &bytes,
                        std::path::Path::new("diffusion.onnx"),
                        None,
                        OnnxOptions::default(),
                    )?;
                    v.push((
                        format!("reference diffusion, {iters} iterations"),
                        Box::new(inp),
                    ));
                }
                if let Some(m) = &args.onnx_model {
                    let inp = OnnxInpainter::load(m, None, OnnxOptions::default())?;
                    v.push((m.display().to_string(), Box::new(inp)));
                }
            }
            Err(e) => eprintln!("onnx: {e}: skipped"),
        }
    }
    #[cfg(not(feature = "onnx"))]
    if args.onnx_model.is_some() {
        anyhow::bail!("--onnx-model: this binary was built without the `onnx` feature (cargo build --release --features onnx)");
    }
    Ok(v)
}

pub fn run(args: BenchInpaintArgs, out: &mut super::bench_out::BenchResults) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("parallax_bench_inpaint_{}", std::process::id()));
    eprintln!(
        "rendering the simulator room ({} px wide, {} positions)",
        args.width, args.framesets
    );
    let sc = sim_room_orbit_scene(&dir, args.width, args.framesets)?;
    let _ = std::fs::remove_dir_all(&dir);
    let ds = &sc.dataset;
    let masks = object_masks(&ds.test, Some(&sc.removal_box), &sc.config.mask)?;
    let mut rows = Vec::new();
    for (settings, inp) in candidates(&args)? {
        // Best of TIMING_PASSES (the first pass also pays thread-pool and page-fault warm-up).
        let mut best = f64::INFINITY;
        let mut preds = Vec::new();
        for _ in 0..TIMING_PASSES {
            let t0 = Instant::now();
            preds = inpaint_only(ds, &masks, inp.as_ref())?;
            best = best.min(t0.elapsed().as_secs_f64());
        }
        let ms = best * 1e3 / ds.test.len().max(1) as f64;
        let metrics = score(&ds.test, &preds, &masks)?;
        if !args.json {
            println!(
                "{:<14} {:<40} {:>8.1} ms/view  masked PSNR {:>6.2} dB  SSIM {:.4}  depth L1 {:.3} m",
                inp.name(),
                settings,
                ms,
                metrics.psnr_masked_db.unwrap_or(f64::NAN),
                metrics.ssim_masked.unwrap_or(f64::NAN),
                metrics.depth_l1_masked_m.unwrap_or(f64::NAN)
            );
        }
        rows.push(Row {
            inpainter: inp.name().to_string(),
            settings,
            ms_per_view: ms,
            metrics,
        });
    }
    let mut c = super::bench_out::Curve::new(
        "inpaint",
        &format!("inpainters on {}: masked PSNR against time", sc.name),
        "ms per view (best of the timing passes)",
        "PSNR in the mask dB",
        false,
    );
    c.scatter = true;
    c.log_x = true;
    c.note = "One point per inpainter and setting; the reference diffusion (OpenCV's Telea \
              or Navier–Stokes when present) as its own series."
        .into();
    let mut names: Vec<String> = rows.iter().map(|r| r.inpainter.clone()).collect();
    names.dedup();
    for n in names {
        let pts = rows
            .iter()
            .filter(|r| r.inpainter == n)
            .map(|r| {
                super::bench_out::pt(
                    r.ms_per_view,
                    r.metrics.psnr_masked_db.unwrap_or(f64::NAN),
                    r.settings.clone(),
                )
            })
            .collect();
        let reference = n.contains("opencv") || n.contains("reference");
        c.series(&n, reference, pts);
    }
    out.curve(c);
    out.data = serde_json::to_value(&rows)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "{} held-out views of {} ({}x{} px); {} cores; command: parallax bench inpaint --width {} --framesets {}",
            ds.test.len(),
            sc.name,
            ds.test.first().map_or(0, |v| v.camera.width),
            ds.test.first().map_or(0, |v| v.camera.height),
            std::thread::available_parallelism().map_or(1, |n| n.get()),
            args.width,
            args.framesets
        );
    }
    Ok(())
}
