//! `parallax bench …`: one subcommand per stage. Each prints what it measured beside a
//! reference run in the same process (ratios), with the command line that reproduces it;
//! with `--results DIR` it also writes its curves as JSON there (see [`super::bench_out`]).

use std::path::PathBuf;

use clap::{Args, Subcommand};

use super::bench_out::BenchResults;
use super::{bench_calib, bench_capture, bench_detect, bench_inpaint, bench_lightfield, recon};

/// `parallax bench [--results DIR] <bench>`.
#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Also write the results as JSON into this folder (`bench-<bench>.json`), where
    /// `parallax report DIR` finds them and draws the speed/accuracy curves.
    #[arg(long, global = true)]
    pub results: Option<PathBuf>,
    #[command(subcommand)]
    pub cmd: BenchCommand,
}

/// Benchmarks.
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Calibration solver vs mrcal on the bench datasets (CPU-time ratio), scaling, trade curves.
    Calib(bench_calib::BenchCalibArgs),
    /// Capture pipeline on simulated cameras (framesets/s, drops, latency, vs `dd`).
    Capture(bench_capture::BenchCaptureArgs),
    /// Chessboard detection on synthetic renders, beside OpenCV when python3-opencv is present.
    Detect(bench_detect::DetectArgs),
    /// Radiance-field PSNR vs time, object removal, lego_100.
    Recon(recon::BenchReconArgs),
    /// Object-removal inpainters on the simulator's room: masked PSNR vs time per view.
    Inpaint(bench_inpaint::BenchInpaintArgs),
    /// Light fields: HCI disparity (BadPix/MSE per rung, time), view synthesis, simulated array.
    Lightfield(bench_lightfield::BenchLightfieldArgs),
    /// Studio over NATS on loopback: control latency and trigger skew at 1/4/16 simulated
    /// hosts, job-queue throughput with N workers (needs `nats-server`).
    #[cfg(feature = "cluster")]
    Studio(super::bench_studio::BenchStudioArgs),
}

/// Runs one benchmark; writes its results file when `--results` is given.
pub fn run(b: BenchArgs) -> anyhow::Result<()> {
    let name = match &b.cmd {
        BenchCommand::Calib(_) => "calib",
        BenchCommand::Capture(_) => "capture",
        BenchCommand::Detect(_) => "detect",
        BenchCommand::Recon(_) => "recon",
        BenchCommand::Inpaint(_) => "inpaint",
        BenchCommand::Lightfield(_) => "lightfield",
        #[cfg(feature = "cluster")]
        BenchCommand::Studio(_) => "studio",
    };
    let mut out = BenchResults::new(name);
    match b.cmd {
        BenchCommand::Calib(a) => bench_calib::run(a, &mut out)?,
        BenchCommand::Capture(a) => bench_capture::run(a, &mut out)?,
        BenchCommand::Detect(a) => bench_detect::run(a, &mut out)?,
        BenchCommand::Recon(a) => recon::run_bench_recon(&a, &mut out)?,
        BenchCommand::Inpaint(a) => bench_inpaint::run(a, &mut out)?,
        BenchCommand::Lightfield(a) => bench_lightfield::run(a, &mut out)?,
        #[cfg(feature = "cluster")]
        BenchCommand::Studio(a) => super::bench_studio::run(a)?,
    }
    if let Some(dir) = &b.results {
        let path = out.write(dir)?;
        println!("results: {}", path.display());
    }
    Ok(())
}
