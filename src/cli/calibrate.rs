//! `parallax calibrate`: solve a calibration from a FORMAT.md observations file.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use parallax_calib::calibration::{calibrate, CalibrateOptions, WarpMode};
use parallax_calib::dataset::Dataset;
use parallax_calib::LensModelKind;

/// Arguments of `parallax calibrate`.
#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// Observations (`calib-bench-dataset` JSON, shared/bench/calib/FORMAT.md).
    #[arg(long)]
    pub observations: PathBuf,
    /// Output folder: camera-<id>.cameramodel per camera and calibration.json.
    #[arg(long)]
    pub out: PathBuf,
    /// `auto` (cross-validated ladder) or a model name (`LENSMODEL_OPENCV8`, `opencv8`, …).
    #[arg(long, default_value = "auto")]
    pub lens_model: String,
    /// Rig file with nominal poses and tolerances. Not read yet (the parser is on branch
    /// `rig`): the dataset's nominal_rt_cam_from_rig / rig_tolerance are used; the hook is
    /// `CalibrateOptions::rig_prior`.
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
    let ds = Dataset::load(&a.observations)?;
    if let Some(rig) = &a.rig {
        tracing::warn!(
            "--rig {}: rig files are not parsed yet; using the dataset's nominal poses and tolerance",
            rig.display()
        );
    }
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
    let cal = calibrate(&ds, &opts)?;
    cal.write(&a.out)?;
    print!("{}", cal.summary());
    println!("  wrote {}", a.out.display());
    Ok(())
}
