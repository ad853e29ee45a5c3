//! Accuracy against the stored truth of the reference benchmark (`shared/bench/calib`),
//! compared with mrcal's numbers from `results.json`:
//! `diff_fit_worst_observed_px ≤ 1.05 × mrcal + 0.05 px`, rig rotation / translation errors
//! `≤ 1.1 × mrcal`, `mono_noisefree ≤ 0.01 px`.
//!
//! The data folder is found through `PARALLAX_CALIB_BENCH` or by walking up from the crate
//! to `shared/bench/calib`; without it the tests skip with a message (and fail under
//! `PARALLAX_REQUIRE_TOOLS=1`). The two 8-camera / model-ladder solves are `#[ignore]`d in
//! debug: `cargo test -p parallax-calib --release -- --ignored`.

use std::path::PathBuf;

use parallax_calib::calibration::truth::{score, Score, Truth};
use parallax_calib::calibration::{calibrate, CalibrateOptions, Calibration, WarpMode};
use parallax_calib::dataset::Dataset;
use parallax_calib::LensModelKind;

/// The brief's bar: 5 % of mrcal's figure plus 0.05 px (grid interpolation noise).
const DIFF_REL: f64 = 1.05;
const DIFF_ABS_PX: f64 = 0.05;
/// Rig extrinsics: within 10 % of mrcal's error.
const RIG_REL: f64 = 1.1;
/// Noise-free data: only the 0.001 px storage rounding remains (mrcal unregularised: 0.0017).
const NOISEFREE_DIFF_PX: f64 = 0.01;

fn bench_dir() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("PARALLAX_CALIB_BENCH") {
        return Some(PathBuf::from(p));
    }
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    here.ancestors()
        .map(|a| a.join("shared/bench/calib"))
        .find(|p| p.join("data").is_dir())
}

fn require() -> bool {
    std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

fn load(name: &str) -> Option<(Dataset, Truth, PathBuf)> {
    let Some(dir) = bench_dir() else {
        assert!(
            !require(),
            "PARALLAX_REQUIRE_TOOLS=1 but shared/bench/calib/data was not found"
        );
        eprintln!("skipping {name}: shared/bench/calib/data not found (set PARALLAX_CALIB_BENCH)");
        return None;
    };
    let ds = Dataset::load(&dir.join("data").join(format!("{name}.json"))).unwrap();
    let truth = Truth::load(&dir.join("data").join(format!("{name}.truth.json"))).unwrap();
    Some((ds, truth, dir))
}

/// mrcal's row (dataset, fit label) from results.json.
fn mrcal_row(dir: &std::path::Path, name: &str, fit: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("results.json"))
        .unwrap()
        .replace("-Infinity", "null")
        .replace("Infinity", "null")
        .replace("NaN", "null");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["name"].as_str() == Some(name))
        .and_then(|d| {
            d["rows"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| r["solver"] == "mrcal" && r["fit"].as_str() == Some(fit))
                .cloned()
        })
        .unwrap_or_else(|| panic!("results.json has no mrcal row {name}/{fit}"))
}

fn solve(ds: &Dataset, kind: LensModelKind, warp: WarpMode, uncertainty: bool) -> Calibration {
    let opts = CalibrateOptions {
        lens_model: Some(kind),
        warp,
        uncertainty,
        ..Default::default()
    };
    calibrate(ds, &opts).unwrap()
}

fn check_diff(name: &str, s: &Score, mrcal: &serde_json::Value) {
    let m = mrcal["diff_fit_worst_observed_px"].as_f64().unwrap();
    let tol = DIFF_REL * m + DIFF_ABS_PX;
    let ours = s.diff_fit_worst_observed_px;
    assert!(
        ours <= tol,
        "{name}: diff_fit_worst_observed ours={ours:.4} mrcal={m:.4} tol={tol:.4}"
    );
}

fn check_rig(name: &str, s: &Score, mrcal: &serde_json::Value) {
    for (key, ours) in [
        ("rot_err_deg", s.rot_err_deg.unwrap()),
        ("trans_err_mm", s.trans_err_mm.unwrap()),
    ] {
        let m = mrcal[key].as_f64().unwrap();
        let tol = RIG_REL * m;
        assert!(
            ours <= tol,
            "{name}: {key} ours={ours:.5} mrcal={m:.5} tol={tol:.5}"
        );
    }
}

fn fixed(
    name: &str,
    kind: LensModelKind,
    fit: &str,
    warp: WarpMode,
) -> Option<(Calibration, Score)> {
    let (ds, truth, dir) = load(name)?;
    let cal = solve(&ds, kind, warp, false);
    let s = score(&ds, &truth, &cal.models);
    eprintln!("{name}: {}", cal.summary());
    check_diff(name, &s, &mrcal_row(&dir, name, fit));
    Some((cal, s))
}

#[test]
fn mono_pinhole_pinhole() {
    fixed(
        "mono_pinhole",
        LensModelKind::Pinhole,
        "PINHOLE",
        WarpMode::Off,
    );
}

#[test]
fn mono_opencv8_opencv8() {
    fixed(
        "mono_opencv8",
        LensModelKind::OpenCv8,
        "OPENCV8",
        WarpMode::Off,
    );
}

#[test]
fn mono_fisheye_stereographic() {
    fixed(
        "mono_fisheye",
        LensModelKind::Stereographic,
        "STEREOGRAPHIC",
        WarpMode::Off,
    );
}

#[test]
fn mono_warp_opencv4_with_warp() {
    let Some((cal, _)) = fixed(
        "mono_warp",
        LensModelKind::OpenCv4,
        "OPENCV4+warp",
        WarpMode::Auto,
    ) else {
        return;
    };
    // Truth: kx = 1.5 mm, ky = −1.0 mm; 0.1 mm is several σ of a 40-view estimate.
    const WARP_TOL_M: f64 = 1e-4;
    let w = &cal.report.board_warp;
    assert!(w.used, "warp must be kept on mono_warp (χ² = {:?})", w.chi2);
    assert!(
        (w.kx_m - 0.0015).abs() < WARP_TOL_M && (w.ky_m + 0.001).abs() < WARP_TOL_M,
        "warp {w:?} tol {WARP_TOL_M}"
    );
}

#[test]
fn mono_outliers_rejects_the_injected_ones() {
    let Some((cal, _)) = fixed(
        "mono_outliers",
        LensModelKind::OpenCv8,
        "OPENCV8",
        WarpMode::Off,
    ) else {
        return;
    };
    // 39 injected (±20 px uniform per coordinate; ~0.6 % of them land within 5σ and are
    // indistinguishable): allow a few either way, far below mrcal's 313.
    const MIN_REJECTED: usize = 36;
    const MAX_REJECTED: usize = 45;
    let n = cal.report.n_outliers;
    assert!(
        (MIN_REJECTED..=MAX_REJECTED).contains(&n),
        "rejected {n}, want {MIN_REJECTED}..={MAX_REJECTED}"
    );
    assert!(
        cal.report.protected_views.is_empty(),
        "no clean view may be emptied: {:?}",
        cal.report.protected_views
    );
}

#[test]
fn mono_noisefree_reaches_storage_precision() {
    let Some((ds, truth, _)) = load("mono_noisefree") else {
        return;
    };
    let cal = solve(&ds, LensModelKind::OpenCv8, WarpMode::Off, false);
    let s = score(&ds, &truth, &cal.models);
    let d = s.diff_fit_worst_observed_px;
    assert!(
        d <= NOISEFREE_DIFF_PX,
        "mono_noisefree: diff obs {d:e} tol {NOISEFREE_DIFF_PX:e}"
    );
}

#[test]
fn array4_opencv8_and_extrinsics() {
    let Some((ds, truth, dir)) = load("array4_2x2") else {
        return;
    };
    let cal = solve(&ds, LensModelKind::OpenCv8, WarpMode::Off, false);
    let s = score(&ds, &truth, &cal.models);
    let m = mrcal_row(&dir, "array4_2x2", "OPENCV8");
    check_diff("array4_2x2", &s, &m);
    check_rig("array4_2x2", &s, &m);
}

#[test]
#[ignore = "8-camera solve: ~10 s in debug; run with --release -- --ignored"]
fn array8_opencv8_and_extrinsics() {
    let Some((ds, truth, dir)) = load("array8_4x2") else {
        return;
    };
    let cal = solve(&ds, LensModelKind::OpenCv8, WarpMode::Off, false);
    let s = score(&ds, &truth, &cal.models);
    let m = mrcal_row(&dir, "array8_4x2", "OPENCV8");
    check_diff("array8_4x2", &s, &m);
    check_rig("array8_4x2", &s, &m);
}

// ---- extreme cases (step 10), each with its named tolerance ----

#[test]
fn ext_longfocal_f20000() {
    fixed(
        "ext_longfocal",
        LensModelKind::Pinhole,
        "PINHOLE",
        WarpMode::Off,
    );
}

#[test]
fn ext_hugedistortion_59pct() {
    fixed(
        "ext_hugedistortion",
        LensModelKind::OpenCv8,
        "OPENCV8",
        WarpMode::Off,
    );
}

#[test]
fn ext_frontoparallel_warns_focal_unobservable() {
    let Some((ds, truth, dir)) = load("ext_frontoparallel") else {
        return;
    };
    let cal = solve(&ds, LensModelKind::OpenCv4, WarpMode::Off, true);
    let s = score(&ds, &truth, &cal.models);
    check_diff(
        "ext_frontoparallel",
        &s,
        &mrcal_row(&dir, "ext_frontoparallel", "OPENCV4"),
    );
    assert!(
        cal.report
            .warnings
            .iter()
            .any(|w| w.contains("focal length")),
        "no focal warning: {:?}",
        cal.report.warnings
    );
    // mrcal predicts σ 2.2 px at the centre here (0.14 px for a good dance); ours must flag it.
    const DEGENERATE_CENTER_SIGMA_PX: f64 = 1.0;
    let u = cal.report.cameras[0].uncertainty.as_ref().unwrap();
    assert!(
        u.sigma_center_px > DEGENERATE_CENTER_SIGMA_PX,
        "σ centre {} tol {DEGENERATE_CENTER_SIGMA_PX}",
        u.sigma_center_px
    );
}

#[test]
fn ext_3frames_uncertainty_grows_away_from_data() {
    let Some((ds, truth, dir)) = load("ext_3frames") else {
        return;
    };
    let cal = solve(&ds, LensModelKind::OpenCv8, WarpMode::Off, true);
    let s = score(&ds, &truth, &cal.models);
    check_diff(
        "ext_3frames",
        &s,
        &mrcal_row(&dir, "ext_3frames", "OPENCV8"),
    );
    let u = cal.report.cameras[0].uncertainty.as_ref().unwrap();
    // mrcal: σ worst 26 px vs 1.8 px at the centre. Require ≥ 5× between the unobserved
    // median and the observed worst, and the coverage map to have empty cells.
    const AWAY_FACTOR: f64 = 5.0;
    assert!(
        u.sigma_worst_px > AWAY_FACTOR * u.sigma_center_px,
        "σ worst {} vs centre {} factor {AWAY_FACTOR}",
        u.sigma_worst_px,
        u.sigma_center_px
    );
    assert!(
        u.coverage.iter().flatten().any(|&n| n == 0),
        "3 frames cannot cover the imager"
    );
}

// ---- model selection (step 6) ----

fn auto(name: &str) -> Option<Calibration> {
    let (ds, _, _) = load(name)?;
    let opts = CalibrateOptions {
        uncertainty: false,
        ..Default::default()
    };
    let cal = calibrate(&ds, &opts).unwrap();
    eprintln!("{name}: {}", cal.summary());
    Some(cal)
}

#[test]
fn auto_picks_pinhole_for_pinhole_data() {
    for name in ["mono_pinhole", "ext_longfocal"] {
        if let Some(cal) = auto(name) {
            assert_eq!(cal.report.lensmodel, "LENSMODEL_PINHOLE", "{name}");
        }
    }
}

/// The chosen model is OPENCV8, or a simpler one that the decision accepted as a stand-in for
/// it: not significantly worse (likelihood ratio) and within `PROJECTION_K` σ of OPENCV8's
/// projection at every observed cell (both checks run against OPENCV8 and recorded).
fn assert_opencv8_or_equivalent(name: &str, cal: &Calibration) {
    let c = &cal.report.selection.candidates;
    if cal.report.lensmodel == "LENSMODEL_OPENCV8" {
        return;
    }
    let chosen = c.iter().find(|c| c.chosen).expect("a chosen candidate");
    let d = chosen.decision.as_ref().expect("decision evidence");
    let lr = d
        .significance
        .iter()
        .find(|t| t.reference == "LENSMODEL_OPENCV8")
        .unwrap_or_else(|| {
            panic!(
                "{name}: chose {} without an LR test against OPENCV8",
                chosen.lensmodel
            )
        });
    assert!(!lr.significant, "{name}: {lr:?}");
    let vs8 = chosen
        .projection
        .iter()
        .find(|p| p.reference == "LENSMODEL_OPENCV8")
        .unwrap_or_else(|| {
            panic!(
                "{name}: chose {} without a projection check against OPENCV8",
                chosen.lensmodel
            )
        });
    assert!(
        vs8.consistent,
        "{name}: chose {} but it departs from OPENCV8 by {:.3} px = {:.2} σ over the observed region",
        chosen.lensmodel,
        vs8.diff_worst_observed_px,
        vs8.z_worst_observed,
    );
}

#[test]
fn auto_picks_opencv8_or_equivalent_for_mono_opencv8() {
    if let Some(cal) = auto("mono_opencv8") {
        assert_opencv8_or_equivalent("mono_opencv8", &cal);
    }
}

#[test]
fn auto_picks_a_fisheye_model_for_mono_fisheye() {
    if let Some(cal) = auto("mono_fisheye") {
        let l = cal.report.lensmodel;
        assert!(
            l == "LENSMODEL_STEREOGRAPHIC" || l == "LENSMODEL_KB4",
            "chose {l}"
        );
    }
}

#[test]
#[ignore = "model ladder on 8 cameras: slow in debug; run with --release -- --ignored"]
fn auto_picks_opencv8_or_equivalent_for_arrays() {
    for name in ["array4_2x2", "array8_4x2"] {
        if let Some(cal) = auto(name) {
            // OPENCV4 is what cross-validation alone picked here; it departs from the richer
            // fits by > 3σ at the image corners (the projection check must see that).
            assert_ne!(cal.report.lensmodel, "LENSMODEL_OPENCV4", "{name}");
            assert_opencv8_or_equivalent(name, &cal);
        }
    }
}
