//! `parallax export --recording REC --calibration CAL --format F --out DIR [--framesets A..B]`:
//! a recording with its calibration in another tool's format, beside the images it names
//! (`parallax_recon::export`). The report goes to `DIR/export.json` and, with `--json`, stdout.

use anyhow::Result;
use clap::{Args, ValueEnum};
use parallax_calib::calibration::folder::CalibrationFolder;
use parallax_recon::export::{export, ExportFormat, ExportOptions};
use std::path::PathBuf;

/// Formats of `--format`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// nerfstudio `transforms.json`.
    Nerfstudio,
    /// COLMAP text model in `sparse/` (known poses for `colmap point_triangulator`).
    Colmap,
    /// mrcal `camera-<id>.cameramodel`.
    Mrcal,
    /// OpenCV FileStorage YAML `camera-<id>.yaml`.
    Opencv,
    /// Kalibr `camchain.yaml`.
    Kalibr,
}

impl From<Format> for ExportFormat {
    fn from(f: Format) -> Self {
        match f {
            Format::Nerfstudio => ExportFormat::Nerfstudio,
            Format::Colmap => ExportFormat::Colmap,
            Format::Mrcal => ExportFormat::Mrcal,
            Format::Opencv => ExportFormat::Opencv,
            Format::Kalibr => ExportFormat::Kalibr,
        }
    }
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Recording folder (manifest.json, frames.csv, cams/).
    #[arg(long)]
    pub recording: PathBuf,
    /// Calibration folder (`camera-<id>.cameramodel`, as `parallax calibrate` writes).
    #[arg(long)]
    pub calibration: PathBuf,
    #[arg(long, value_enum)]
    pub format: Format,
    /// Output folder; must be empty or absent unless `--force`.
    #[arg(long)]
    pub out: PathBuf,
    /// Frameset range `A..B` (inclusive) or one frameset `A`; all by default.
    #[arg(long)]
    pub framesets: Option<String>,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: ExportArgs) -> Result<()> {
    super::refuse_non_empty(&a.out, a.force)?;
    let framesets = a
        .framesets
        .as_deref()
        .map(super::recon::parse_frameset_range)
        .transpose()?;
    let cal = CalibrationFolder::read(&a.calibration)?;
    let report = export(
        &a.recording,
        &cal.cameras,
        &a.out,
        &ExportOptions {
            format: a.format.into(),
            framesets,
            calibration_dir: Some(a.calibration.clone()),
        },
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "exported {} images of {} framesets ({} skipped: {} incomplete, {} with flagged frames, {} out of sync) to {}",
            report.images,
            report.framesets_exported,
            report.incomplete_framesets_skipped
                + report.corrupt_framesets_skipped
                + report.out_of_sync_framesets_skipped,
            report.incomplete_framesets_skipped,
            report.corrupt_framesets_skipped,
            report.out_of_sync_framesets_skipped,
            a.out.display()
        );
        for c in &report.cameras {
            println!(
                "  camera {} (calibrated {}): {} as {} at {}x{}",
                c.camera, c.calibrated_id, c.calibrated_model, c.format_model, c.width, c.height
            );
            if c.mrcal_optimization_inputs == Some(false) {
                eprintln!(
                    "warning: camera {}: the .cameramodel has no optimization_inputs (frames not at the calibrated size, or the calibration has none): mrcal's uncertainty tools cannot use it",
                    c.camera
                );
            }
        }
    }
    Ok(())
}
