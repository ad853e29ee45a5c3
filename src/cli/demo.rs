//! `parallax demo`: the main job end to end on a simulated rig, as the chain of the same
//! commands a user runs by hand (each printed before it runs), then the figures that say how
//! well each stage did:
//!
//! 1. `sim session` — the calibration dance rendered through the rig's true lenses;
//! 2. `calibrate --session` — target detection in every image, bundle adjustment with the rig
//!    file's priors, lens-model selection, uncertainty, exports;
//! 3. `rectify` — one frameset of the array through the common rectification, with the residual
//!    vertical disparity;
//! 4. `sim scene` + `recon --remove` — the textured room seen by the moving array, a radiance
//!    field trained on it with the flagged object removed, scored against the object-free truth.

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
    /// Training steps of the radiance field.
    #[arg(long, default_value_t = 900)]
    pub recon_steps: usize,
}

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

/// Copies frame `frame` of every camera of a session (cams/<id>/<frame>.png) into one folder as
/// camera-<id>.png, the layout `parallax rectify` reads.
fn frameset_folder(session: &Path, frame: &str, out: &Path) -> Result<usize> {
    std::fs::create_dir_all(out).with_context(|| s(out))?;
    let mut n = 0;
    let cams = session.join("cams");
    let mut ids: Vec<_> = std::fs::read_dir(&cams)
        .with_context(|| s(&cams))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    ids.sort();
    for id in ids {
        let src = cams.join(&id).join(frame);
        if src.exists() {
            std::fs::copy(&src, out.join(format!("camera-{id}.png"))).with_context(|| s(&src))?;
            n += 1;
        }
    }
    Ok(n)
}

/// Runs the whole chain.
pub fn run_demo(a: DemoArgs) -> Result<()> {
    if !a.rig.exists() {
        bail!("{}: rig file not found", a.rig.display());
    }
    let rig = s(&a.rig);
    let session = a.out.join("session");
    let calib = a.out.join("calibration");
    let frameset = a.out.join("frameset-000000");
    let rectified = a.out.join("rectified");
    let scene = a.out.join("scene");
    let recon = a.out.join("recon");
    let mut times = Vec::new();

    let argv = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    times.push((
        "simulate calibration session",
        step(&argv(&[
            "sim",
            "session",
            "--rig",
            &rig,
            "--out",
            &s(&session),
            "--target",
            &s(&a.target),
            "--poses",
            &a.poses.to_string(),
        ]))?,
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
    frameset_folder(&session, "000000.png", &frameset)?;
    times.push((
        "rectify",
        step(&argv(&[
            "rectify",
            "--calibration",
            &s(&calib),
            "--images",
            &s(&frameset),
            "--out",
            &s(&rectified),
        ]))?,
    ));
    times.push((
        "simulate scene",
        step(&argv(&[
            "sim",
            "scene",
            "--rig",
            &rig,
            "--out",
            &s(&scene),
            "--width",
            &a.recon_width.to_string(),
        ]))?,
    ));
    times.push((
        "reconstruct + remove object",
        step(&argv(&[
            "recon",
            "--dataset",
            &s(&scene),
            "--remove",
            "--out",
            &s(&recon),
            "--steps",
            &a.recon_steps.to_string(),
        ]))?,
    ));

    println!("\n== Parallax demo: {} → {}", rig, a.out.display());
    for (name, secs) in &times {
        println!("  {name:<30} {secs:>7.1} s");
    }
    summarize(&calib, &rectified, &recon);
    score_against_truth(&session, &calib)?;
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
        show(
            "lens model",
            c.pointer("/lens_model").or(c.pointer("/chosen_model")),
        );
        show(
            "residual RMS px",
            c.pointer("/rms_px").or(c.pointer("/residual_rms_px")),
        );
        show(
            "error vs truth",
            c.pointer("/truth_errors").or(c.pointer("/vs_truth")),
        );
        show("cameras outside tolerance", c.pointer("/outside_tolerance"));
    }
    if let Ok(r) = read_json(&rectified.join("rectification.json")) {
        println!(
            "rectification ({}):",
            rectified.join("rectification.json").display()
        );
        show("vertical disparity px", r.pointer("/vertical_disparity_px"));
        show("pairs", r.pointer("/pairs"));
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

fn compact(v: &Value) -> String {
    let text = v.to_string();
    if text.len() > 160 {
        format!("{}…", &text[..160])
    } else {
        text
    }
}
