//! One calibration of a benchmark dataset, the way `parallax bench calib` times it (no
//! uncertainty maps), for profiling and for comparing two builds' results digit for digit.
//!
//! ```text
//! cargo build --release -p parallax-calib --example calib_profile
//! valgrind --tool=callgrind target/release/examples/calib_profile \
//!     ../shared/bench/calib/data/array8_4x2.json LENSMODEL_OPENCV8
//! ```
//!
//! The second argument is a lens model name (then the board warp is off unless the dataset is
//! `mono_warp`, as in the bench) or `auto` (the default ladder). Prints the thread CPU time,
//! the chosen model, the RMS and every camera's intrinsics and pose to 15 significant digits.

use std::time::Instant;

use parallax_calib::calibration::{calibrate, CalibrateOptions, WarpMode};
use parallax_calib::dataset::Dataset;
use parallax_calib::lens::LensModelKind;

/// CPU time of the calling thread (the solver is single-threaded).
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: calib_profile DATASET.json [LENSMODEL_…|auto]")?;
    let model = args.next().unwrap_or_else(|| "auto".into());
    let ds = Dataset::load(std::path::Path::new(&path))?;
    let opts = if model == "auto" {
        CalibrateOptions {
            uncertainty: false,
            ..Default::default()
        }
    } else {
        CalibrateOptions {
            lens_model: Some(LensModelKind::from_name(&model)?),
            warp: if ds.name == "mono_warp" {
                WarpMode::On
            } else {
                WarpMode::Off
            },
            uncertainty: false,
            ..Default::default()
        }
    };
    let (c0, t0) = (thread_cpu_s(), Instant::now());
    let cal = calibrate(&ds, &opts)?;
    let (cpu, wall) = (thread_cpu_s() - c0, t0.elapsed().as_secs_f64());
    let r = &cal.report;
    println!(
        "{}: {} cpu {cpu:.3} s wall {wall:.3} s rms {:.15e} outliers {} warp {}",
        ds.name, r.lensmodel, r.rms_px, r.n_outliers, r.board_warp.used
    );
    for c in &cal.report.selection.candidates {
        println!(
            "  {:<24} held {:.12e} train {:.12e} chosen {}",
            c.lensmodel, c.heldout_rms_px, c.train_rms_px, c.chosen
        );
    }
    for c in &r.cameras {
        let p: Vec<String> = c.intrinsics.iter().map(|v| format!("{v:.15e}")).collect();
        println!("  camera {} intrinsics [{}]", c.id, p.join(", "));
        let rt = &c.rt_cam_from_rig;
        let v: Vec<String> = rt
            .rodrigues
            .iter()
            .chain(&rt.translation)
            .map(|v| format!("{v:.15e}"))
            .collect();
        println!("  camera {} rt_cam_from_rig [{}]", c.id, v.join(", "));
    }
    Ok(())
}
