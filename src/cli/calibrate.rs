//! `parallax calibrate`: solve a calibration from a FORMAT.md observations file, or from a
//! folder of images (`--session DIR --target T.toml`: detection, observations.json, exports
//! and report; see `parallax_calib::session`).
//!
//! `--rig`: dataset camera ids are rig camera indices (`[[camera]]` order); each camera's
//! nominal `cam_from_rig` and its own tolerance become the prior, and every camera outside its
//! tolerance is reported.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use parallax_calib::calibration::{calibrate, CalibrateOptions, WarpMode};
use parallax_calib::dataset::Dataset;
use parallax_calib::session::{self, Progress, SessionOptions};
use parallax_calib::{LensModelKind, Target};
use parallax_core::rig::Rig;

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
    /// Output folder: camera-<id>.cameramodel per camera and calibration.json (with
    /// `--session` also observations.json, opencv/, colmap/, transforms.json, camchain.yaml,
    /// report/).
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

pub fn run(a: CalibrateArgs) -> anyhow::Result<()> {
    // Everything that can be refused is refused before any detection starts.
    // A recording carries its own rig.toml (nominal lenses); a loose image folder does not.
    let session_has_rig = a
        .session
        .as_ref()
        .is_some_and(|d| d.join("rig.toml").is_file());
    if a.session.is_some() && a.rig.is_none() && a.focal_px.is_none() && !session_has_rig {
        anyhow::bail!(
            "--session needs a focal estimate: give --focal-px F (pixels) or --rig RIG.toml with nominal lenses (a recording's own rig.toml is used when present)"
        );
    }
    if let Some(f) = a.focal_px {
        // The dataset check (MAX_FOCAL_PER_IMAGER_SIDE × the imager) needs the image sizes;
        // against the largest imager a dataset may declare it can be applied now.
        let max_f = parallax_calib::dataset::MAX_FOCAL_PER_IMAGER_SIDE * (1u64 << 20) as f64;
        anyhow::ensure!(
            f.is_finite() && f > 0.0 && f <= max_f,
            "--focal-px {f:?}: expected a positive number of pixels (at most {max_f:e})"
        );
    }
    anyhow::ensure!(a.folds >= 2, "--folds {}: need at least 2", a.folds);
    let rig = a
        .rig
        .as_ref()
        .map(|p| Rig::load(p).with_context(|| format!("loading rig {}", p.display())))
        .transpose()?;
    let opts = CalibrateOptions {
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
    };
    if let Some(dir) = &a.session {
        return run_session(&a, dir, rig.as_ref(), opts);
    }
    let obs = a
        .observations
        .as_ref()
        .context("--observations or --session is required")?;
    let ds = Dataset::load(obs)?;
    let mut opts = opts;
    if let (Some(rig), true) = (&rig, opts.use_rig_prior) {
        let ids: Vec<i64> = ds.cameras.iter().map(|c| c.id).collect();
        opts.rig_prior = session::rig_prior(rig, &ids)?;
        if opts.rig_prior.is_none() {
            tracing::warn!("--rig: camera 0 has no nominal pose and tolerance; no rig prior");
        }
    }
    let cal = calibrate(&ds, &opts)?;
    cal.write(&a.out)?;
    let exports = session::write_exports(&a.out, &cal)?;
    print_summary(&cal);
    print_tolerance(&cal.report);
    print_exports(&exports);
    println!("  wrote {}", a.out.display());
    Ok(())
}

/// Results on stdout, warnings on stderr.
fn print_summary(cal: &parallax_calib::calibration::Calibration) {
    print!("{}", cal.results_summary());
    eprint!("{}", cal.warnings_text());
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
}

fn print_tolerance(r: &parallax_calib::calibration::CalibrationReport) {
    let outside: Vec<String> = r
        .cameras
        .iter()
        .filter(|c| {
            c.tolerance_check
                .as_ref()
                .is_some_and(|t| !t.within_tolerance)
        })
        .map(|c| c.id.to_string())
        .collect();
    if r.cameras.iter().any(|c| c.tolerance_check.is_some()) {
        if outside.is_empty() {
            println!("  every camera is within its mechanical tolerance");
        } else {
            println!(
                "  OUTSIDE mechanical tolerance: camera(s) {}",
                outside.join(", ")
            );
        }
    }
}

fn run_session(
    a: &CalibrateArgs,
    dir: &std::path::Path,
    rig: Option<&Rig>,
    calibrate: CalibrateOptions,
) -> anyhow::Result<()> {
    let tpath = a.target.as_ref().context("--session needs --target")?;
    let target = Target::load(tpath).with_context(|| format!("loading {}", tpath.display()))?;
    let opts = SessionOptions {
        target,
        rig,
        focal_px: a.focal_px,
        calibrate,
    };
    let refinement = a.corner_refinement.into();
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("detect {bar:40} {pos}/{len} images {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let spinner = ProgressBar::new_spinner();
    let out = session::run_with(dir, &a.out, &opts, refinement, &|p| match p {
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
    for d in &out.report.detection {
        println!(
            "  camera {} ({}): target in {}/{} images",
            d.id, d.folder, d.detected, d.images
        );
    }
    if let Some(r) = &out.report.recording {
        println!(
            "  recording {}: {} of {} framesets used; skipped {} incomplete framesets, {} corrupt frames, {} unreadable frames",
            r.session_id,
            r.framesets_used,
            r.framesets,
            r.incomplete_framesets_skipped,
            r.corrupt_frames_skipped,
            r.unreadable_frames_skipped
        );
        for w in &r.warnings {
            tracing::warn!("{w}");
        }
    }
    print_summary(&out.calibration);
    print_tolerance(&out.calibration.report);
    print_exports(&out.report.exports);
    println!("  wrote {}", a.out.display());
    Ok(())
}
