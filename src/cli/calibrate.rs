//! `parallax calibrate`: solve a calibration from a FORMAT.md observations file, or from a
//! recording or folder of images (`--session DIR --target T.toml`: detection,
//! observations.json, exports and report). The stage is `parallax_calib::stage`.
//!
//! `--rig`: dataset camera ids are rig camera indices (`[[camera]]` order); each camera's
//! nominal `cam_from_rig` and its own tolerance become the prior, and every camera outside its
//! tolerance is reported.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use parallax_calib::calibration::{CalibrateOptions, WarpMode};
use parallax_calib::session::{self, Progress};
use parallax_calib::stage::{
    calibrate_stage, CalibrateStageOptions, CalibrateStageRun, CalibrationInput,
};
use parallax_calib::LensModelKind;

/// Arguments of `parallax calibrate`.
#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// Observations (`calib-bench-dataset` JSON, shared/bench/calib/FORMAT.md).
    #[arg(long, required_unless_present = "session", conflicts_with = "session")]
    pub observations: Option<PathBuf>,
    /// A recording (`manifest.json`, `frames.csv`: frames associated by frameset, flagged and
    /// incomplete framesets skipped; png/jpg/raw frames) or a folder with
    /// `cams/<camera>/<frame>.png|jpg|tif` (camera = integer id or rig camera id).
    #[arg(long, requires = "target")]
    pub session: Option<PathBuf>,
    /// Target file (calib/targets/*.toml) for `--session`.
    #[arg(long)]
    pub target: Option<PathBuf>,
    /// Chessboard corner refinement for `--session`: `gradient` (default; reproduces the
    /// published real-image calibrations) or `symmetry` (most accurate on renders with exact
    /// truth; see calib::detect::CornerRefinement).
    #[arg(long, value_enum, default_value_t = Refinement::Gradient)]
    pub corner_refinement: Refinement,
    /// Focal estimate (px) for `--session` cameras without a nominal lens in the rig.
    #[arg(long)]
    pub focal_px: Option<f64>,
    /// Output folder: camera-<id>.cameramodel per camera, calibration.json, the camera exports
    /// (opencv/, colmap/ with the cameras and no images, camchain.yaml, exports.json; datasets
    /// with images: `parallax export --recording REC --calibration OUT`), with `--session`
    /// also observations.json and report/.
    #[arg(long)]
    pub out: PathBuf,
    /// `auto` (cross-validated ladder) or a model name (`LENSMODEL_OPENCV8`, `opencv8`,
    /// `LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120`, …).
    #[arg(long, default_value = "auto")]
    pub lens_model: String,
    /// Rig file: nominal poses with per-camera tolerances as the prior (replacing the
    /// dataset's), nominal lenses as focal estimates for `--session`.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Board warp: auto (kept when statistically supported), on, off.
    #[arg(long, value_enum, default_value_t = Warp::Auto)]
    pub warp: Warp,
    /// Share intrinsics between cameras with the same imager and focal estimate.
    #[arg(long)]
    pub share_intrinsics: bool,
    /// Lock fx fy cx cy at the seed.
    #[arg(long)]
    pub lock_core: bool,
    /// Lock the distortion terms (at zero).
    #[arg(long)]
    pub lock_distortion: bool,
    /// Lock the camera extrinsics at the seed.
    #[arg(long)]
    pub lock_extrinsics: bool,
    /// Do not use the rig's nominal poses as priors.
    #[arg(long)]
    pub no_rig_prior: bool,
    /// Disable outlier rejection.
    #[arg(long)]
    pub no_outlier_rejection: bool,
    /// Cross-validation folds for `--lens-model auto`.
    #[arg(long, default_value_t = parallax_calib::calibration::DEFAULT_CV_FOLDS)]
    pub folds: usize,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
    /// Print the stage's report as JSON on stdout (warnings stay on stderr).
    #[arg(long)]
    pub json: bool,
}

/// Parses `auto` / a model name.
pub fn parse_model(s: &str) -> anyhow::Result<Option<LensModelKind>> {
    if s.eq_ignore_ascii_case("auto") {
        return Ok(None);
    }
    Ok(Some(LensModelKind::from_name(s).with_context(|| {
        format!("--lens-model {s}: expected `auto` or one of LENSMODEL_PINHOLE, OPENCV4/5/8/12, STEREOGRAPHIC, KB4, SPLINED_STEREOGRAPHIC_order=3_Nx=…_Ny=…_fov_x_deg=…")
    })?))
}

/// `--warp`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Warp {
    Auto,
    On,
    Off,
}

impl From<Warp> for WarpMode {
    fn from(w: Warp) -> WarpMode {
        match w {
            Warp::Auto => WarpMode::Auto,
            Warp::On => WarpMode::On,
            Warp::Off => WarpMode::Off,
        }
    }
}

/// `--corner-refinement` (see `parallax_calib::detect::CornerRefinement`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Refinement {
    Gradient,
    Symmetry,
}

impl From<Refinement> for parallax_calib::detect::CornerRefinement {
    fn from(r: Refinement) -> Self {
        use parallax_calib::detect::CornerRefinement;
        match r {
            Refinement::Gradient => CornerRefinement::Gradient,
            Refinement::Symmetry => CornerRefinement::Symmetry,
        }
    }
}

/// The stage's options from the flags.
pub fn stage_options(a: &CalibrateArgs) -> anyhow::Result<CalibrateStageOptions> {
    let input = match (&a.session, &a.observations) {
        (Some(dir), _) => CalibrationInput::Images {
            dir: dir.clone(),
            target: a.target.clone().context("--session needs --target")?,
            corner_refinement: a.corner_refinement.into(),
            focal_px: a.focal_px,
        },
        (None, Some(obs)) => CalibrationInput::Observations(obs.clone()),
        (None, None) => anyhow::bail!("--observations or --session is required"),
    };
    Ok(CalibrateStageOptions {
        input,
        out: a.out.clone(),
        rig: a.rig.clone(),
        solve: CalibrateOptions {
            lens_model: parse_model(&a.lens_model)?,
            share_intrinsics: a.share_intrinsics,
            lock_intrinsics_core: a.lock_core,
            lock_distortion: a.lock_distortion,
            lock_extrinsics: a.lock_extrinsics,
            warp: a.warp.into(),
            use_rig_prior: !a.no_rig_prior,
            outlier_rejection: !a.no_outlier_rejection,
            cv_folds: a.folds,
            ..Default::default()
        },
    })
}

/// The `parallax calibrate …` command that runs [`calibrate_stage`] with `o`, as argv
/// (program name first): only flags that differ from the defaults. Fails for options no flag
/// sets (a custom ladder, LM options, outlier passes, no uncertainty, a rig prior given
/// directly rather than by `rig`): a wrong command is worse than none.
pub fn command_line(o: &CalibrateStageOptions) -> anyhow::Result<Vec<String>> {
    let CalibrateStageOptions {
        input,
        out,
        rig,
        solve,
    } = o;
    let CalibrateOptions {
        lens_model,
        ladder,
        share_intrinsics,
        lock_intrinsics_core,
        lock_distortion,
        lock_extrinsics,
        warp,
        use_rig_prior,
        outlier_rejection,
        max_outlier_passes,
        lm,
        cv_folds,
        uncertainty,
        rig_prior,
    } = solve;
    let d = CalibrateOptions::default();
    let no_flag = |what: &str| anyhow::anyhow!("calibrate: {what} has no command-line flag");
    if ladder.is_some() {
        return Err(no_flag("a custom model ladder"));
    }
    if *max_outlier_passes != d.max_outlier_passes {
        return Err(no_flag("max_outlier_passes"));
    }
    if format!("{lm:?}") != format!("{:?}", d.lm) {
        return Err(no_flag("LM options"));
    }
    if *uncertainty != d.uncertainty {
        return Err(no_flag("uncertainty off"));
    }
    if rig_prior.is_some() {
        return Err(no_flag("a rig prior not given by --rig"));
    }
    let mut w = super::Argv::new(&["calibrate"]);
    match input {
        CalibrationInput::Images {
            dir,
            target,
            corner_refinement,
            focal_px,
        } => {
            w.path("--session", dir)?;
            w.path("--target", target)?;
            if *corner_refinement != parallax_calib::detect::CornerRefinement::Gradient {
                w.opt("--corner-refinement", "symmetry");
            }
            if let Some(f) = focal_px {
                w.opt("--focal-px", f);
            }
        }
        CalibrationInput::Observations(p) => w.path("--observations", p)?,
    }
    if let Some(r) = rig {
        w.path("--rig", r)?;
    }
    if let Some(k) = lens_model {
        w.opt("--lens-model", k.mrcal_name());
    }
    match warp {
        WarpMode::Auto => {}
        WarpMode::On => w.opt("--warp", "on"),
        WarpMode::Off => w.opt("--warp", "off"),
    }
    for (on, name) in [
        (*share_intrinsics, "--share-intrinsics"),
        (*lock_intrinsics_core, "--lock-core"),
        (*lock_distortion, "--lock-distortion"),
        (*lock_extrinsics, "--lock-extrinsics"),
        (!use_rig_prior, "--no-rig-prior"),
        (!outlier_rejection, "--no-outlier-rejection"),
    ] {
        if on {
            w.flag(name);
        }
    }
    if *cv_folds != d.cv_folds {
        w.opt("--folds", cv_folds);
    }
    w.path("--out", out)?;
    Ok(w.into_argv())
}

pub fn run(a: CalibrateArgs) -> anyhow::Result<()> {
    let opts = stage_options(&a)?;
    super::refuse_non_empty(&a.out, a.force)?;
    let run = run_stage(&opts)?;
    if a.json {
        eprint!("{}", run.calibration.warnings_text());
        println!("{}", serde_json::to_string_pretty(&run.report)?);
        return Ok(());
    }
    print_run(&run, &a.out);
    Ok(())
}

/// [`calibrate_stage`] with detection and the solve shown on progress bars (stderr).
pub fn run_stage(opts: &CalibrateStageOptions) -> anyhow::Result<CalibrateStageRun> {
    if !matches!(opts.input, CalibrationInput::Images { .. }) {
        return Ok(calibrate_stage(opts, &|_| {})?);
    }
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("detect {bar:40} {pos}/{len} images {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let spinner = ProgressBar::new_spinner();
    let run = calibrate_stage(opts, &|p| match p {
        Progress::Detecting { images } => bar.set_length(images as u64),
        Progress::Detected => bar.inc(1),
        Progress::Calibrating {
            cameras,
            observations,
        } => {
            bar.finish();
            spinner.set_message(format!(
                "calibrating {cameras} cameras, {observations} observations"
            ));
            spinner.enable_steady_tick(std::time::Duration::from_millis(200));
        }
    })?;
    spinner.finish_and_clear();
    Ok(run)
}

/// The stage's results on stdout, its warnings on stderr.
pub fn print_run(run: &CalibrateStageRun, out: &std::path::Path) {
    let r = &run.report;
    if let Some(s) = &r.session {
        for d in &s.detection {
            println!(
                "  camera {} ({}): target in {}/{} images",
                d.id, d.folder, d.detected, d.images
            );
        }
        if let Some(rec) = &s.recording {
            println!(
                "  recording {}: {} of {} framesets used; skipped {} incomplete framesets, {} corrupt frames, {} unreadable frames",
                rec.session_id,
                rec.framesets_used,
                rec.framesets,
                rec.incomplete_framesets_skipped,
                rec.corrupt_frames_skipped,
                rec.unreadable_frames_skipped
            );
            for w in &rec.warnings {
                tracing::warn!("{w}");
            }
        }
    }
    print!("{}", run.calibration.results_summary());
    eprint!("{}", run.calibration.warnings_text());
    if r.tolerance_checked {
        if r.outside_tolerance.is_empty() {
            println!("  every camera is within its mechanical tolerance");
        } else {
            let ids: Vec<String> = r.outside_tolerance.iter().map(i64::to_string).collect();
            println!(
                "  OUTSIDE mechanical tolerance: camera(s) {}",
                ids.join(", ")
            );
        }
    }
    print_exports(&r.exports);
    println!("  wrote {}", out.display());
}

/// Exports written through a nearest model (with their cost) and skipped ones.
fn print_exports(e: &session::ExportsReport) {
    for x in e
        .entries
        .iter()
        .filter(|x| x.written && x.worst_diff_px > 0.0)
    {
        println!(
            "  export {}: written as {} (worst projection difference {:.4} px)",
            x.format, x.lensmodel, x.worst_diff_px
        );
    }
    for s in &e.skipped {
        eprintln!("skipped export: {s}");
    }
    println!(
        "  cameras exported; for a dataset with images: {}",
        e.datasets.command
    );
}
