//! The splined stereographic model in the solver: `calibrate` with
//! `lens_model = LENSMODEL_SPLINED_STEREOGRAPHIC_…` (KB4 fit → core locked → control values
//! and poses with mrcal's regularisation) converges and projects like the truth where the
//! data is.
//!
//! * a seeded synthetic KB4 fisheye (generated here, always runs);
//! * `shared/bench/calib` `mono_fisheye` with the bench's own splined configuration, against
//!   mrcal's splined fit of the same corners (`results.json`); skips without the bench data
//!   (fails then under `PARALLAX_REQUIRE_TOOLS=1`);
//! * the auto ladder's splined rung: left out of sparse data with its reason, fitted on dense
//!   data where a KB4 lens still ends on KB4.
//!
//! The 50-view bench solve and the 140-view ladder are `#[ignore]`d: run them with
//! `cargo test -p parallax-calib --release --test splined_solve -- --ignored`.

use std::path::PathBuf;

use glam::DVec3;
use parallax_calib::calibration::truth::{score, Truth, TruthCamera};
use parallax_calib::calibration::{calibrate, CalibrateOptions, WarpMode};
use parallax_calib::dataset::synth::{generate, SynthOptions};
use parallax_calib::dataset::Dataset;
use parallax_calib::problem::geometry::rot;
use parallax_calib::{Lens, LensModelKind};

/// Synthetic KB4 fisheye, 0.3 px noise, 40 views of 10×10 corners. An unbiased
/// least-squares fit with `p` free parameters predicts its own `N` measurements with an RMS
/// error of `σ·√(p/N)` per coordinate; the pixel-distance RMS over the observed corners (2
/// coordinates) must stay within this factor of `σ·√(2p/N)` (edge corners have more than the
/// average leverage: measured 1.5×). Catches a biased or unconverged spline, which sits
/// several times higher.
const SYNTH_RMS_FACTOR: f64 = 2.0;

/// The project's bar against mrcal on the bench (solve_accuracy.rs): 5 % of mrcal's figure
/// plus 0.05 px of grid interpolation noise.
const DIFF_REL: f64 = 1.05;
const DIFF_ABS_PX: f64 = 0.05;

fn require() -> bool {
    std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

fn splined(name: &str) -> LensModelKind {
    LensModelKind::from_name(name).unwrap()
}

#[test]
fn synthetic_kb4_fisheye_splined_matches_truth_where_observed() {
    let truth_lens = kb4_truth();
    let (ds, truth) = generate(&SynthOptions {
        cameras: 1,
        grid_cols: 1,
        frames: 40,
        lens: truth_lens.clone(),
        distance_m: (0.35, 0.8),
        tilt_deg: 35.0,
        seed: 11,
        ..Default::default()
    });
    let kind = splined("LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=150");
    let cal = calibrate(
        &ds,
        &CalibrateOptions {
            lens_model: Some(kind),
            warp: WarpMode::Off,
            ..Default::default()
        },
    )
    .unwrap();
    eprintln!("{}", cal.summary());
    // The default uncertainty runs through the splined Jacobian too (regularised: JᵀJ is
    // not singular even with unobserved knots).
    let text = cal.summary();
    assert!(
        !text.contains("singular") && !text.contains("σ centre NaN"),
        "uncertainty of the splined fit: {text}"
    );
    assert_eq!(cal.models[0].lens.kind, kind);
    let t = Truth {
        cameras: vec![TruthCamera {
            id: ds.cameras[0].id,
            lens: truth.lenses[0].clone(),
            rt_cam_from_rig: truth.rt_cam_from_rig[0],
        }],
        warp: [0.0, 0.0],
    };
    let s = score(&ds, &t, &cal.models);
    // The error at the data: each observed pixel's true ray (the implied rotation of the
    // bench metric fitted out) through the solved lens.
    let lens = &cal.models[0].lens;
    let m = rot(s.cams[0].diff.implied_r);
    let errs: Vec<f64> = ds
        .observations
        .iter()
        .flat_map(|o| o.corners.iter().flatten().copied())
        .map(|q| {
            let a = DVec3::from(
                truth_lens
                    .unproject(q)
                    .expect("truth unprojects its pixels"),
            );
            let p = lens
                .project((m * a).to_array())
                .expect("solved lens projects the data");
            (p[0] - q[0]).hypot(p[1] - q[1])
        })
        .collect();
    let n_meas = 2 * errs.len();
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    let worst = errs.iter().copied().fold(0.0, f64::max);
    // Free: the control values (core locked) and 6 per board pose.
    let p_free = kind.num_params() - 4 + 6 * ds.frame_ids.len();
    let sigma = ds.noise_px_stdev.unwrap_or(0.3);
    let expected = sigma * (2.0 * p_free as f64 / n_meas as f64).sqrt();
    let tol = SYNTH_RMS_FACTOR * expected;
    eprintln!(
        "synthetic KB4 → splined 16x12: at the {} observed corners RMS {rms:.4} px (expected \
         {expected:.4}, tol {tol:.4}), worst {worst:.4} px; bench metric worst observed cell \
         {:.4} px",
        errs.len(),
        s.diff_fit_worst_observed_px
    );
    assert!(
        rms <= tol,
        "splined vs truth at the observed corners: RMS {rms:.4} px > {SYNTH_RMS_FACTOR}× \
         σ√(2p/N) = {tol:.4} px"
    );
}

fn bench_dir() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("PARALLAX_CALIB_BENCH") {
        return Some(PathBuf::from(p));
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join("shared/bench/calib"))
        .find(|p| p.join("data").is_dir())
}

/// mrcal's splined fit of mono_fisheye (`SPLINED16x10`: the bench's
/// `LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=10_fov_x_deg=170`, core locked at the
/// stereographic pre-solve, regularised, outlier rejection on).
#[test]
#[ignore = "a 50-view splined solve: run in release (`--release -- --ignored`)"]
fn mono_fisheye_splined_within_mrcal() {
    let Some(dir) = bench_dir() else {
        assert!(
            !require(),
            "PARALLAX_REQUIRE_TOOLS=1 but shared/bench/calib was not found"
        );
        eprintln!("skipping: shared/bench/calib not found (set PARALLAX_CALIB_BENCH)");
        return;
    };
    let data = dir.join("data");
    let ds = Dataset::load(&data.join("mono_fisheye.json")).unwrap();
    let truth = Truth::load(&data.join("mono_fisheye.truth.json")).unwrap();
    let kind = splined("LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=10_fov_x_deg=170");
    let cal = calibrate(
        &ds,
        &CalibrateOptions {
            lens_model: Some(kind),
            warp: WarpMode::Off,
            uncertainty: false,
            ..Default::default()
        },
    )
    .unwrap();
    eprintln!("{}", cal.summary());
    let s = score(&ds, &truth, &cal.models);
    let text = std::fs::read_to_string(dir.join("results.json"))
        .unwrap()
        .replace("-Infinity", "null")
        .replace("Infinity", "null")
        .replace("NaN", "null");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let m = v["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["name"] == "mono_fisheye")
        .and_then(|d| {
            d["rows"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| r["solver"] == "mrcal" && r["fit"].as_str() == Some("SPLINED16x10"))
        })
        .and_then(|r| r["diff_fit_worst_observed_px"].as_f64())
        .expect("results.json: mrcal SPLINED16x10 row on mono_fisheye");
    let tol = DIFF_REL * m + DIFF_ABS_PX;
    eprintln!(
        "mono_fisheye splined 16x10: ours worst observed {:.4} px (median {:.4}), mrcal {m:.4} px",
        s.diff_fit_worst_observed_px, s.diff_fit_median_px
    );
    assert!(
        s.diff_fit_worst_observed_px <= tol,
        "mono_fisheye splined: ours={:.4} mrcal={m:.4} tol={tol:.4}",
        s.diff_fit_worst_observed_px
    );
}

fn kb4_truth() -> Lens {
    Lens::new(
        LensModelKind::Kb4,
        vec![500.0, 500.0, 641.0, 478.0, 0.02, -0.01, 0.003, -0.0005],
    )
    .unwrap()
}

fn kb4_views(frames: usize) -> Dataset {
    generate(&SynthOptions {
        cameras: 1,
        grid_cols: 1,
        frames,
        lens: kb4_truth(),
        distance_m: (0.35, 0.8),
        tilt_deg: 35.0,
        seed: 12,
        ..Default::default()
    })
    .0
}

fn auto() -> CalibrateOptions {
    CalibrateOptions {
        warp: WarpMode::Off,
        ..Default::default()
    }
}

/// The auto ladder leaves its splined rung out of a 40-view fisheye set (4000 corners, too
/// few per control value) and says why.
#[test]
fn auto_ladder_leaves_the_splined_rung_out_of_sparse_data() {
    let cal = calibrate(&kb4_views(40), &auto()).unwrap();
    let why = cal
        .report
        .selection
        .splined_not_supported
        .clone()
        .expect("a 40-view set does not support the splined rung");
    eprintln!("40 views: splined rung left out: {why}");
    assert!(why.contains("corners") && why.contains("needed"), "{why}");
    assert!(cal
        .report
        .selection
        .candidates
        .iter()
        .all(|c| !c.lensmodel.starts_with("LENSMODEL_SPLINED")));
    assert_eq!(cal.models[0].lens.kind, LensModelKind::Kb4);
}

/// On a dense set (140 views, 14 000 corners) the splined rung is fitted as the richest
/// fisheye candidate, and a KB4 lens still ends on KB4 (the spline is not significantly
/// better and projects within its σ).
#[test]
#[ignore = "140-view auto ladder with a splined rung: run with --release -- --ignored"]
fn auto_ladder_fits_the_splined_rung_on_dense_data() {
    let dense = kb4_views(140);
    let cal = calibrate(&dense, &auto()).unwrap();
    eprintln!(
        "{} views, {} corners: {}",
        dense.frame_ids.len(),
        dense.num_corners(),
        cal.summary()
    );
    let sel = &cal.report.selection;
    assert!(
        sel.splined_not_supported.is_none(),
        "dense set: splined rung left out: {:?}",
        sel.splined_not_supported
    );
    assert!(
        sel.candidates
            .iter()
            .any(|c| c.lensmodel.starts_with("LENSMODEL_SPLINED")),
        "the splined rung is a candidate"
    );
    assert_eq!(
        cal.models[0].lens.kind,
        LensModelKind::Kb4,
        "a KB4 lens ends on KB4 with the splined rung in the ladder"
    );
}
