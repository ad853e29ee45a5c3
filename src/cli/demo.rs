//! `parallax demo`: the main job end to end on a simulated rig, as the chain of the same
//! commands a user runs by hand (each printed before it runs), then the figures that say how
//! well each stage did:
//!
//! 1. `sim session --via-capture` — the calibration dance rendered through the rig's true
//!    lenses and recorded through the capture path (sim backend, framesets, recorder);
//! 2. `calibrate --session` — target detection in every image, bundle adjustment with the rig
//!    file's priors, lens-model selection, uncertainty, exports;
//! 3. `rectify` — held-out views (a second dance, another seed) through the common
//!    rectification, with the residual vertical disparity of corresponding corners;
//! 4. `sim scene --via-capture` + `recon --remove --calibration` — the textured room seen by the
//!    moving array, recorded through the capture path like the dance, a radiance field trained
//!    on it through the CALIBRATED cameras of step 2 (lenses and cam_from_rig; only the rig's
//!    pose per frameset comes from the scene, as odometry would) with the flagged object
//!    removed, scored against the object-free truth.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{run, Cli};

/// `parallax demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Rig file of a simulated array.
    #[arg(long, default_value = "rigs/sim-planar-4x2.toml")]
    pub rig: PathBuf,
    /// Output folder (one sub-folder per stage).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Calibration target file.
    #[arg(long, default_value = "calib/targets/checkerboard-11x8-40mm.toml")]
    pub target: PathBuf,
    /// Board poses in the calibration dance (fewer is faster and less accurate).
    #[arg(long, default_value_t = 40)]
    pub poses: usize,
    /// Image width of the reconstruction views, px.
    #[arg(long, default_value_t = 64)]
    pub recon_width: u32,
    /// Write the calibration session and the scene directly from the simulator instead of
    /// recording them through the capture path (sim backend → framesets → recorder).
    #[arg(long)]
    pub direct: bool,
    /// Training steps of the radiance field.
    #[arg(long, default_value_t = 900)]
    pub recon_steps: usize,
}

/// Board poses of the held-out session the rectification is measured on.
const HELDOUT_POSES: usize = 2;
/// Held-out 3-D points for the disparity figure: in front of the array, 0.8–6 m.
const HELDOUT_POINTS: usize = 4000;
/// Its seed: any other than the rig's, so no view repeats the calibration's.
const HELDOUT_SEED: u64 = 4242;

fn step(argv: &[String]) -> Result<f64> {
    println!("\n$ parallax {}", argv.join(" "));
    let cli =
        Cli::try_parse_from(std::iter::once("parallax".to_string()).chain(argv.iter().cloned()))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    let t0 = Instant::now();
    run(cli).with_context(|| format!("stage `parallax {}` failed", argv.join(" ")))?;
    Ok(t0.elapsed().as_secs_f64())
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))
}

/// Runs the whole chain.
/// Rig positions around the room for the reconstruction scene (45° apart).
const DEMO_SCENE_FRAMESETS: usize = 8;
/// Field vertices along the room's 6.7 m: ~10 cm voxels, about a pixel at 2 m at 64 px.
const DEMO_RECON_GRID: usize = 64;

pub fn run_demo(a: DemoArgs) -> Result<()> {
    if !a.rig.exists() {
        bail!("{}: rig file not found", a.rig.display());
    }
    let rig = s(&a.rig);
    let session = a.out.join("session");
    let session_dir = s(&session);
    let target = s(&a.target);
    let calib = a.out.join("calibration");
    let heldout = a.out.join("heldout");
    let rectified = a.out.join("rectified");
    let scene = a.out.join("scene");
    let recon = a.out.join("recon");
    let mut times = Vec::new();

    let argv = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let poses = a.poses.to_string();
    let mut session_argv = vec![
        "sim",
        "session",
        "--rig",
        &rig,
        "--out",
        &session_dir,
        "--target",
        &target,
        "--poses",
        &poses,
    ];
    if !a.direct {
        session_argv.push("--via-capture");
    }
    times.push((
        "simulate + record calibration session",
        step(&argv(&session_argv))?,
    ));
    times.push((
        "detect + calibrate",
        step(&argv(&[
            "calibrate",
            "--session",
            &s(&session),
            "--target",
            &s(&a.target),
            "--rig",
            &rig,
            "--out",
            &s(&calib),
        ]))?,
    ));
    // Held-out views for the rectification figures: a second dance with another seed.
    times.push((
        "simulate held-out views",
        step(&argv(&[
            "sim",
            "session",
            "--rig",
            &rig,
            "--out",
            &s(&heldout),
            "--target",
            &s(&a.target),
            "--poses",
            &HELDOUT_POSES.to_string(),
            "--seed",
            &HELDOUT_SEED.to_string(),
        ]))?,
    ));
    times.push((
        "rectify",
        step(&argv(&[
            "rectify",
            "--calibration",
            &s(&calib),
            "--images",
            &s(&heldout),
            "--out",
            &s(&rectified),
            "--target",
            &target,
            "--truth",
            &s(&session.join("truth.json")),
        ]))?,
    ));
    let recon_width = a.recon_width.to_string();
    let scene_framesets = DEMO_SCENE_FRAMESETS.to_string();
    let scene_dir = s(&scene);
    let mut scene_argv = vec![
        "sim",
        "scene",
        "--rig",
        &rig,
        "--out",
        &scene_dir,
        "--width",
        &recon_width,
        // The array orbits the crate so the background behind it is seen from the far side
        // (the removal goal's condition); 4×4 area sampling keeps pixel-wide textures from
        // aliasing differently in each view.
        "--framesets",
        &scene_framesets,
        "--orbit",
        "--supersample",
        "4",
    ];
    if !a.direct {
        scene_argv.push("--via-capture");
    }
    times.push(("simulate + record scene", step(&argv(&scene_argv))?));
    times.push((
        "reconstruct + remove object",
        step(&argv(&[
            "recon",
            "--dataset",
            &s(&scene),
            "--remove",
            "--calibration",
            &s(&calib),
            "--rig",
            &rig,
            "--out",
            &s(&recon),
            "--steps",
            &a.recon_steps.to_string(),
            "--grid",
            &DEMO_RECON_GRID.to_string(),
        ]))?,
    ));

    println!("\n== Parallax demo: {} → {}", rig, a.out.display());
    for (name, secs) in &times {
        println!("  {name:<30} {secs:>7.1} s");
    }
    summarize(&calib, &rectified, &recon);
    score_against_truth(&session, &calib)?;
    heldout_disparity(&session, &calib, &rectified)?;
    super::report::run(super::report::ReportArgs {
        run_dir: a.out.clone(),
        out: None,
    })?;
    Ok(())
}

/// Residual disparity across the baseline of every adjacent pair after the common
/// rectification built from the *calibrated* models, on held-out 3-D points projected through
/// the simulator's *true* cameras; written to RDIR/heldout_disparity.json.
fn heldout_disparity(session: &Path, calib: &Path, rectified: &Path) -> Result<()> {
    use parallax_calib::calibration::truth::Truth;
    use parallax_calib::cameramodel::CameraModel;
    use parallax_calib::rectify::{disparity_residuals, rectify_array};
    use parallax_calib::CalibratedCamera;
    let truth =
        Truth::load(&session.join("truth.json")).with_context(|| s(&session.join("truth.json")))?;
    let mut true_cams = Vec::new();
    let mut cal_cams = Vec::new();
    for t in &truth.cameras {
        let path = calib.join(format!("camera-{}.cameramodel", t.id));
        let m = CameraModel::read(&path).with_context(|| s(&path))?;
        let id = u32::try_from(t.id).context("camera id")?;
        true_cams.push(CalibratedCamera {
            id,
            lens: t.lens.clone(),
            cam_from_rig: t.rt_cam_from_rig,
            width: m.image_width,
            height: m.image_height,
        });
        cal_cams.push(CalibratedCamera {
            id,
            lens: m.lens,
            cam_from_rig: m.rt_cam_from_rig,
            width: m.image_width,
            height: m.image_height,
        });
    }
    let Some(rect) = rectify_array(&cal_cams) else {
        bail!(
            "{}: the calibrated cameras do not form a planar array",
            calib.display()
        );
    };
    let centre = cal_cams
        .iter()
        .map(|c| c.cam_from_rig.inverse().transform(glam::DVec3::ZERO))
        .sum::<glam::DVec3>()
        / cal_cams.len() as f64;
    // Near points (0.8–6 m) and points at 1 km: at finite depth the rig's true off-plane
    // centre offsets (mm) leave a vertical disparity no rectification removes, so the same
    // figure with the TRUE models is printed beside it; at 1 km only rotation and intrinsics
    // errors remain.
    let cloud = |z_lo: f64, z_hi: f64| {
        let mut rng = parallax_core::Rng::new(HELDOUT_SEED);
        (0..HELDOUT_POINTS)
            .map(|_| {
                let z = rng.range(z_lo, z_hi);
                [
                    centre.x + rng.range(-0.6, 0.6) * z,
                    centre.y + rng.range(-0.4, 0.4) * z,
                    z,
                ]
            })
            .collect::<Vec<[f64; 3]>>()
    };
    let Some(true_rect) = rectify_array(&true_cams) else {
        bail!("the true cameras do not form a planar array");
    };
    println!("rectification on held-out points (worst adjacent pair, median / p99 px):");
    let mut report = serde_json::Map::new();
    for (label, z_lo, z_hi) in [("near_0.8_6m", 0.8, 6.0), ("far_1km", 1000.0, 1001.0)] {
        let points = cloud(z_lo, z_hi);
        let cal = disparity_residuals(&rect, &true_cams, &cal_cams, &points);
        let ideal = disparity_residuals(&true_rect, &true_cams, &true_cams, &points);
        let worst = |r: &[parallax_calib::rectify::PairDisparity]| {
            r.iter().fold((0.0f64, 0.0f64), |w, p| {
                (w.0.max(p.median_px), w.1.max(p.p99_px))
            })
        };
        let (wc, wi) = (worst(&cal), worst(&ideal));
        println!(
            "  {label:<12} calibrated {:.4} / {:.4}   true models {:.4} / {:.4}",
            wc.0, wc.1, wi.0, wi.1
        );
        let pairs: Vec<Value> = cal
            .iter()
            .zip(&ideal)
            .map(|(p, q)| {
                serde_json::json!({
                    "a": p.a, "b": p.b, "kind": p.kind, "points": p.points,
                    "vertical_disparity_px": {"median": p.median_px, "p99": p.p99_px},
                    "true_models_px": {"median": q.median_px, "p99": q.p99_px},
                })
            })
            .collect();
        report.insert(label.to_string(), Value::Array(pairs));
    }
    let out = rectified.join("heldout_disparity.json");
    std::fs::write(&out, serde_json::to_string_pretty(&Value::Object(report))?)
        .with_context(|| s(&out))?;
    Ok(())
}

/// Scores the calibrated models against the simulator's exact truth (score.py's metrics).
fn score_against_truth(session: &Path, calib: &Path) -> Result<()> {
    use parallax_calib::calibration::truth::{score, Truth};
    use parallax_calib::cameramodel::CameraModel;
    use parallax_calib::dataset::Dataset;
    let observations = calib.join("observations.json");
    let ds = Dataset::load(&observations).with_context(|| s(&observations))?;
    let truth =
        Truth::load(&session.join("truth.json")).with_context(|| s(&session.join("truth.json")))?;
    let mut solved = Vec::new();
    for cam in &ds.cameras {
        let path = calib.join(format!("camera-{}.cameramodel", cam.id));
        solved.push(CameraModel::read(&path).with_context(|| s(&path))?);
    }
    let sc = score(&ds, &truth, &solved);
    println!("calibration vs simulator truth (worst camera):");
    println!("  focal error                 {:.4} %", sc.focal_err_pct);
    println!("  principal point error       {:.3} px", sc.pp_err_px);
    if let (Some(r), Some(t)) = (sc.rot_err_deg, sc.trans_err_mm) {
        println!("  extrinsics error            {r:.4} deg, {t:.3} mm");
    }
    println!(
        "  projection diff (observed)  {:.3} px worst, {:.3} px median over the imager",
        sc.diff_fit_worst_observed_px, sc.diff_fit_median_px
    );
    Ok(())
}

/// Prints the headline figures of each stage from the files the stages wrote.
fn summarize(calib: &Path, rectified: &Path, recon: &Path) {
    let show = |label: &str, v: Option<&Value>| {
        if let Some(v) = v {
            println!("  {label:<44} {}", compact(v));
        }
    };
    if let Ok(c) = read_json(&calib.join("calibration.json")) {
        println!(
            "calibration ({}):",
            calib.join("calibration.json").display()
        );
        show("lens model", c.pointer("/lensmodel"));
        show("residual RMS px", c.pointer("/rms_px"));
        show("outliers rejected", c.pointer("/n_outliers"));
        show("views excluded", c.pointer("/dropped_views"));
        show("warnings", c.pointer("/warnings"));
    }
    if let Ok(r) = read_json(&rectified.join("rectification.json")) {
        println!(
            "rectification ({}):",
            rectified.join("rectification.json").display()
        );
        show("rectified focal px", r.pointer("/f_px"));
        print_depth_bins(&r);
    }
    if let Ok(m) = read_json(&recon.join("metrics.json")) {
        println!("reconstruction ({}):", recon.join("metrics.json").display());
        show("held-out PSNR dB", m.pointer("/heldout_psnr_db"));
        show(
            "inpaint only, PSNR in mask dB",
            m.pointer("/inpaint_only/psnr_masked_db"),
        );
        show(
            "field with view selection, PSNR in mask dB",
            m.pointer("/removal/psnr_masked_db"),
        );
        show("train s", m.pointer("/train_secs"));
    }
}

/// Worst adjacent pair per depth bin of `heldout_by_depth` (medians / p99, px): the common
/// array rectification, the pairwise one, and the floor the calibrated centres predict.
fn print_depth_bins(r: &Value) {
    let Some(pairs) = r.pointer("/heldout_by_depth").and_then(Value::as_array) else {
        return;
    };
    let Some(n_bins) = pairs
        .first()
        .and_then(|p| p.pointer("/bins"))
        .and_then(Value::as_array)
        .map(|b| b.len())
    else {
        return;
    };
    println!(
        "  vertical disparity by depth, worst pair (median / p99 px): common | pairwise | floor"
    );
    let get = |b: &Value, k: &str, q: &str| b.pointer(&format!("/{k}/{q}")).and_then(Value::as_f64);
    for i in 0..n_bins {
        let bins: Vec<&Value> = pairs
            .iter()
            .filter_map(|p| p.pointer(&format!("/bins/{i}")))
            .collect();
        let Some(range) = bins.first().and_then(|b| b.pointer("/depth_m")) else {
            continue;
        };
        let worst = |k: &str, q: &str| {
            bins.iter()
                .filter_map(|b| get(b, k, q))
                .fold(f64::NAN, f64::max)
        };
        println!(
            "    {:<14} {:.4} / {:.4} | {:.4} / {:.4} | {:.4} / {:.4}",
            format!("{} m", compact(range)),
            worst("common", "median"),
            worst("common", "p99"),
            worst("pairwise", "median"),
            worst("pairwise", "p99"),
            worst("common_floor", "median"),
            worst("common_floor", "p99"),
        );
    }
}

fn compact(v: &Value) -> String {
    let text = v.to_string();
    if text.len() > 160 {
        format!("{}…", &text[..160])
    } else {
        text
    }
}
