//! `parallax bench …`: one subcommand per stage. Each prints what it measured beside a
//! reference run in the same process (ratios), with the command line that reproduces it.

use clap::Subcommand;

use super::{bench_calib, bench_capture, bench_detect, bench_inpaint, bench_lightfield, recon};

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

/// Runs one benchmark.
pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Calib(a) => bench_calib::run(a),
        BenchCommand::Capture(a) => bench_capture::run(a),
        BenchCommand::Detect(a) => bench_detect::run(a),
        BenchCommand::Recon(a) => recon::run_bench_recon(&a),
        BenchCommand::Inpaint(a) => bench_inpaint::run(a),
        BenchCommand::Lightfield(a) => bench_lightfield::run(a),
        #[cfg(feature = "cluster")]
        BenchCommand::Studio(a) => super::bench_studio::run(a),
    }
}
