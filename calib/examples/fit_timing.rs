//! Times `calibrate` on one FORMAT.md dataset (thread CPU seconds, min of N runs) and prints
//! the stage reports: the profiling loop for the solver, lighter than `parallax bench calib`.
//!
//! `cargo run --release -p parallax-calib --example fit_timing -- DATASET.json [LENSMODEL|auto] [N]`

use parallax_calib::calibration::{calibrate, CalibrateOptions, WarpMode};
use parallax_calib::dataset::Dataset;
use parallax_calib::lens::LensModelKind;

fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| {
            s.split_whitespace()
                .next()
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .ok_or("usage: fit_timing DATASET.json [LENSMODEL|auto] [N]")?;
    let model = args.get(2).map_or("LENSMODEL_OPENCV8", |s| s.as_str());
    let n: usize = args.get(3).map_or(Ok(3), |s| s.parse())?;
    let ds = Dataset::load(std::path::Path::new(path))?;
    let lens_model = if model == "auto" {
        None
    } else {
        Some(LensModelKind::from_name(model)?)
    };
    let opts = CalibrateOptions {
        lens_model,
        // `FIT_TIMING_WARP=auto` for the default board-warp test (off: the solver alone).
        warp: if std::env::var("FIT_TIMING_WARP").is_ok_and(|v| v == "auto") {
            WarpMode::Auto
        } else {
            WarpMode::Off
        },
        uncertainty: false,
        ..Default::default()
    };
    let mut best = f64::INFINITY;
    let mut last = None;
    for _ in 0..n.max(1) {
        let c0 = thread_cpu_s();
        let cal = calibrate(&ds, &opts)?;
        best = best.min(thread_cpu_s() - c0);
        last = Some(cal);
    }
    let cal = last.ok_or("no run")?;
    println!(
        "cpu_s(min of {n}) = {best:.4}  model {}  rms {:.5}  outliers {}",
        cal.report.lensmodel, cal.report.rms_px, cal.report.n_outliers
    );
    for c in &cal.report.cameras {
        println!("  camera {} intrinsics {:.3?}", c.id, c.intrinsics);
    }
    for s in &cal.report.stages {
        println!(
            "  {:<36} it {:>3} evals {:>3} {:?} cost {:.6e} -> {:.6e} rms {:.5}",
            s.stage,
            s.solve.iterations,
            s.solve.cost_evaluations,
            s.solve.termination,
            s.solve.initial_cost,
            s.solve.final_cost,
            s.rms_px
        );
    }
    for c in &cal.report.selection.candidates {
        println!(
            "  cand {:<20} heldout {:.5} extrap {:?} d {:?} se {:?} fit {:.3}s cv {:.3}s within {} chosen {}",
            c.lensmodel, c.heldout_rms_px, c.extrapolation_rms_px, c.extrapolation_delta_mse_vs_best, c.extrapolation_delta_mse_se, c.fit_seconds, c.cv_seconds, c.within_noise, c.chosen
        );
        for p in &c.projection {
            println!(
                "      vs {} z_worst {:.2} (|dq| {:.3} px, sigma {:.3} px at {:?} cam {}) worst obs {:.3} px all {:.3} px consistent {}",
                p.reference, p.z_worst, p.diff_at_worst_px, p.sigma_at_worst_px, p.worst_at_px, p.worst_camera, p.diff_worst_observed_px, p.diff_worst_px, p.consistent
            );
        }
    }
    Ok(())
}
