//! `parallax rectify --calibration OUT --images DIR --out RDIR [--target T.toml] [--truth
//! truth.json]`: the stage `parallax_calib::rectify::recording::rectify_recording` (which
//! documents the files and figures), its figures printed (with `--json`, its report).

use anyhow::Result;
use clap::Args;
use parallax_calib::rectify::depth::{PairDepthReport, GOAL_MEDIAN_PX, GOAL_P99_PX};
use parallax_calib::rectify::recording::{rectify_recording, RectifyOptions, RectifyRun};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct RectifyArgs {
    /// Calibration folder with `camera-<id>.cameramodel` files.
    #[arg(long)]
    pub calibration: PathBuf,
    /// `camera-<id>.png` images (one frameset) or a session folder (`cams/<id>/<frame>.png`).
    #[arg(long)]
    pub images: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Target seen in the images: measure the residual disparity on its detected corners.
    #[arg(long)]
    pub target: Option<PathBuf>,
    /// Chessboard corner refinement for `--target`: gradient (default) or symmetry.
    #[arg(long, value_enum, default_value_t = super::calibrate::Refinement::Gradient)]
    pub corner_refinement: super::calibrate::Refinement,
    /// A simulated session's truth.json: measure on held-out points seen through the true
    /// cameras.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Write the rectified images at 1/N resolution (N×N block averages; the file's
    /// `rectification` describes them). The disparity figures stay in full-resolution pixels.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub downsample: u32,
    /// Write into a non-empty `--out`.
    #[arg(long)]
    pub force: bool,
    /// Print the report (`rectification.json` and the warnings) as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Prints one line per pair and bin, and which rectification meets the goal.
fn print_depth_report(title: &str, report: &[PairDepthReport]) {
    println!("  {title} (|disparity across the baseline| median / p99 px; goal {GOAL_MEDIAN_PX} / {GOAL_P99_PX}):");
    for r in report {
        println!(
            "    {} pair {}-{} (centre offset {:.2}, {:.2}, {:.2} mm):",
            r.kind, r.a, r.b, r.centre_offset_mm[0], r.centre_offset_mm[1], r.centre_offset_mm[2]
        );
        for b in r.bins.iter().filter(|b| b.points > 0) {
            println!(
                "      {:>6.1}-{:<6.1} m  common {:.4} / {:.4}  pairwise {:.4} / {:.4}  floor {:.4} / {:.4}  beyond floor {:.4} / {:.4}  ({} pts) meets: {}",
                b.depth_m[0],
                b.depth_m[1],
                b.common.median,
                b.common.p99,
                b.pairwise.median,
                b.pairwise.p99,
                b.common_floor.median,
                b.common_floor.p99,
                b.common_beyond_floor.median,
                b.common_beyond_floor.p99,
                b.points,
                if b.meets_goal.is_empty() {
                    "none".to_string()
                } else {
                    b.meets_goal.join(", ")
                }
            );
        }
    }
}

/// The stage's options from the flags.
pub fn options(args: &RectifyArgs) -> RectifyOptions {
    RectifyOptions {
        calibration: args.calibration.clone(),
        images: args.images.clone(),
        out: args.out.clone(),
        target: args.target.clone(),
        corner_refinement: args.corner_refinement.into(),
        truth: args.truth.clone(),
        downsample: args.downsample,
    }
}

/// The `parallax rectify …` command that runs [`rectify_recording`] with `o`, as argv
/// (program name first; every option has a flag).
pub fn command_line(o: &RectifyOptions) -> Result<Vec<String>> {
    let RectifyOptions {
        calibration,
        images,
        out,
        target,
        corner_refinement,
        truth,
        downsample,
    } = o;
    let mut w = super::Argv::new(&["rectify"]);
    w.path("--calibration", calibration)?;
    w.path("--images", images)?;
    w.path("--out", out)?;
    if let Some(t) = target {
        w.path("--target", t)?;
    }
    if *corner_refinement != parallax_calib::detect::CornerRefinement::Gradient {
        w.opt("--corner-refinement", "symmetry");
    }
    if let Some(t) = truth {
        w.path("--truth", t)?;
    }
    if *downsample != 1 {
        w.opt("--downsample", downsample);
    }
    Ok(w.into_argv())
}

pub fn run(args: RectifyArgs) -> Result<()> {
    super::refuse_non_empty(&args.out, args.force)?;
    let run = rectify_recording(&options(&args))?;
    for w in &run.warnings {
        tracing::warn!("{w}");
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&run)?);
        return Ok(());
    }
    print_run(&run, &args.out);
    Ok(())
}

/// The stage's figures on stdout.
pub fn print_run(run: &RectifyRun, out: &std::path::Path) {
    let r = &run.report;
    let (pairs, heldout_by_depth, observed_by_depth, corner_numbering_mismatches) = (
        &r.pairs,
        &r.heldout_by_depth,
        &r.observed_by_depth,
        &r.corner_numbering_mismatches,
    );
    let written = &r.rectification;
    println!(
        "rectified {} cameras x {} framesets to {}x{} f={:.2} px → {}",
        run.cameras,
        r.framesets,
        written.width,
        written.height,
        written.f_px,
        out.display()
    );
    for p in pairs {
        let floor = p.noise_floor_px.map_or(String::new(), |f| {
            format!(
                "; corner-noise floor median {:.4} px p99 {:.4} px",
                f.median, f.p99
            )
        });
        println!(
            "  {} pair {}-{} ({}): disparity across the baseline median {:.4} px p99 {:.4} px ({} points){floor}",
            p.kind, p.a, p.b, p.source, p.vertical_disparity_px.median, p.vertical_disparity_px.p99, p.points
        );
    }
    if !heldout_by_depth.is_empty() {
        print_depth_report("held-out points through the true cameras", heldout_by_depth);
    }
    if !observed_by_depth.is_empty() {
        print_depth_report("detected corners, triangulated", observed_by_depth);
    }
    for (a, b, f) in corner_numbering_mismatches {
        println!("  pair {a}-{b}: framesets {f:?} left out (the two detections number the board differently)");
    }
}
