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
use parallax_calib::session::{self, SessionOptions};
use parallax_calib::{LensModelKind, Target};
use parallax_core::rig::Rig;

/// Arguments of `parallax calibrate`.
#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// Observations (`calib-bench-dataset` JSON, shared/bench/calib/FORMAT.md).
    #[arg(long, required_unless_present = "session", conflicts_with = "session")]
    pub observations: Option<PathBuf>,
    /// Session folder with `cams/<camera>/<frame>.png` (camera = integer id or rig camera id).
    #[arg(long, requires = "target")]
    pub session: Option<PathBuf>,
    /// Target file (calib/targets/*.toml) for `--session`.
    #[arg(long)]
    pub target: Option<PathBuf>,
    /// Chessboard corner refinement for `--session`: `gradient` (default; reproduces the
    /// published real-image calibrations) or `symmetry` (most accurate on renders with exact
    /// truth; see calib::detect::CornerRefinement).
    #[arg(long, default_value = "gradient")]
    pub corner_refinement: String,
    /// Focal estimate (px) for `--session` cameras without a nominal lens in the rig.
    #[arg(long)]
    pub focal_px: Option<f64>,
    /// Output folder: camera-<id>.cameramodel per camera and calibration.json (with
    /// `--session` also observations.json, opencv/, colmap/, transforms.json, camchain.yaml,
    /// report/).
    #[arg(long)]
    pub out: PathBuf,
    /// `auto` (cross-validated ladder) or a model name (`LENSMODEL_OPENCV8`, `opencv8`, …).
    #[arg(long, default_value = "auto")]
    pub lens_model: String,
    /// Rig file: nominal poses with per-camera tolerances as the prior (replacing the
    /// dataset's), nominal lenses as focal estimates for `--session`.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Board warp: auto (kept when statistically supported), on, off.
    #[arg(long, default_value = "auto")]
    pub warp: String,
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
        format!("--lens-model {s}: expected `auto` or one of LENSMODEL_PINHOLE, OPENCV4/5/8/12, STEREOGRAPHIC, KB4")
    })?))
}

fn parse_warp(s: &str) -> anyhow::Result<WarpMode> {
    match s.to_ascii_lowercase().as_str() {
        "auto" => Ok(WarpMode::Auto),
        "on" => Ok(WarpMode::On),
        "off" => Ok(WarpMode::Off),
        _ => anyhow::bail!("--warp {s}: expected auto, on or off"),
    }
}

pub fn run(a: CalibrateArgs) -> anyhow::Result<()> {
    // Everything that can be refused is refused before any detection starts.
    if a.session.is_some() && a.rig.is_none() && a.focal_px.is_none() {
        anyhow::bail!(
            "--session needs a focal estimate: give --focal-px F (pixels) or --rig RIG.toml with nominal lenses"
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
    parse_refinement(&a.corner_refinement)?;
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
        warp: parse_warp(&a.warp)?,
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
    print!("{}", cal.summary());
    eprint!("{}", cal.warnings_text());
    print_tolerance(&cal.report);
    print_exports(&exports);
    println!("  wrote {}", a.out.display());
    Ok(())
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
    let cams = session::scan(dir, rig)?;
    let n: usize = cams.iter().map(|c| c.images.len()).sum();
    let bar = ProgressBar::new(n as u64);
    bar.set_style(
        ProgressStyle::with_template("detect {bar:40} {pos}/{len} images {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let refinement = parse_refinement(&a.corner_refinement)?;
    let dets = session::detect_all_with(&cams, &opts.target, refinement, &|| bar.inc(1))?;
    bar.finish();
    for c in &cams {
        let found = dets
            .iter()
            .filter(|d| cams[d.camera].id == c.id && d.observation.is_some())
            .count();
        println!(
            "  camera {} ({}): target in {found}/{} images",
            c.id,
            c.name,
            c.images.len()
        );
    }
    let name = session::session_name(dir, rig);
    let ds = session::write_dataset(&a.out, &name, &cams, &dets, &opts)?;
    let spinner = ProgressBar::new_spinner();
    spinner.set_message(format!(
        "calibrating {} cameras, {} observations",
        ds.cameras.len(),
        ds.observations.len()
    ));
    spinner.enable_steady_tick(std::time::Duration::from_millis(200));
    let out = session::calibrate_and_write(&a.out, &cams, &dets, ds, &opts)?;
    spinner.finish_and_clear();
    print!("{}", out.calibration.summary());
    eprint!("{}", out.calibration.warnings_text());
    print_tolerance(&out.calibration.report);
    print_exports(&out.report.exports);
    println!("  wrote {}", a.out.display());
    Ok(())
}

/// `--corner-refinement`.
pub(crate) fn parse_refinement(
    s: &str,
) -> anyhow::Result<parallax_calib::detect::CornerRefinement> {
    use parallax_calib::detect::CornerRefinement;
    match s {
        "gradient" => Ok(CornerRefinement::Gradient),
        "symmetry" => Ok(CornerRefinement::Symmetry),
        other => anyhow::bail!("--corner-refinement `{other}`: expected gradient or symmetry"),
    }
}
