//! Evaluates the default `--lens-model auto` against the same solver given the true model, on
//! FORMAT.md datasets with a `.truth.json` beside them (any folder: the shared bench or
//! held-out seeds from `gen_and_solve.py --seed-offset N`), and prints the selection table.
//! Datasets without truth are solved with auto only and their intrinsics printed.
//!
//! `AUTO_EVAL_ALL_RUNGS=1` also scores every rung of the ladder fitted alone.
//!
//! `cargo run --release -p parallax-calib --example auto_eval -- DATASET.json...`

use std::path::Path;

use parallax_calib::calibration::truth::{score, Truth};
use parallax_calib::calibration::{calibrate, CalibrateOptions};
use parallax_calib::dataset::Dataset;

/// The acceptance bar of issue 11: 5 % of the true model's figure plus 0.05 px.
const REL: f64 = 1.05;
const ABS_PX: f64 = 0.05;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut n_fail = 0;
    let all_rungs = std::env::var("AUTO_EVAL_ALL_RUNGS").is_ok_and(|v| v == "1");
    for arg in std::env::args().skip(1) {
        let path = Path::new(&arg);
        let ds = Dataset::load(path)?;
        let auto = calibrate(&ds, &CalibrateOptions::default())?;
        println!("== {}", path.display());
        print!("{}", auto.summary());
        let truth_path = path.with_extension("truth.json");
        if truth_path.exists() {
            let truth = Truth::load(&truth_path)?;
            let kind = truth.cameras[0].lens.kind;
            let fixed = calibrate(
                &ds,
                &CalibrateOptions {
                    lens_model: Some(kind),
                    ..Default::default()
                },
            )?;
            if all_rungs {
                for k in parallax_calib::calibration::default_ladder(&ds) {
                    let Ok(f) = calibrate(
                        &ds,
                        &CalibrateOptions {
                            lens_model: Some(k),
                            uncertainty: false,
                            ..Default::default()
                        },
                    ) else {
                        continue;
                    };
                    let sk = score(&ds, &truth, &f.models);
                    println!(
                        "RUNG {:<22} {:<24} worst-observed {:.4} px",
                        ds.name,
                        k.mrcal_name(),
                        sk.diff_fit_worst_observed_px
                    );
                }
            }
            let sa = score(&ds, &truth, &auto.models);
            let sf = score(&ds, &truth, &fixed.models);
            let ok = sa.diff_fit_worst_observed_px <= REL * sf.diff_fit_worst_observed_px + ABS_PX;
            if !ok {
                n_fail += 1;
            }
            println!(
                "RESULT {:<22} truth {:<24} auto {:<24} worst-observed auto {:.4} px true-model {:.4} px  {}",
                ds.name,
                kind.mrcal_name(),
                auto.report.lensmodel,
                sa.diff_fit_worst_observed_px,
                sf.diff_fit_worst_observed_px,
                if ok { "ok" } else { "FAIL" }
            );
        } else {
            let c = &auto.report.cameras;
            let baseline = (c.len() > 1).then(|| {
                let t = auto.models[1].rt_cam_from_rig.translation();
                t.length() * 1e3
            });
            println!(
                "RESULT {:<22} auto {:<24} f {:.3} {:.3} c {:.3} {:.3} baseline_mm {:?}",
                ds.name,
                auto.report.lensmodel,
                c[0].intrinsics[0],
                c[0].intrinsics[1],
                c[0].intrinsics[2],
                c[0].intrinsics[3],
                baseline
            );
        }
    }
    println!("failures: {n_fail}");
    Ok(())
}
