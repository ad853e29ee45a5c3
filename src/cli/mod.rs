//! Command-line interface. One module per command family; each owns its `Args` struct.

use clap::{Parser, Subcommand};

mod bench_calib;
mod calibrate;

/// Parallax: multi-camera capture, calibration and 3D reconstruction.
#[derive(Parser, Debug)]
#[command(name = "parallax", version, about, long_about = None)]
pub struct Cli {
    /// Log filter (tracing `EnvFilter` syntax), e.g. `info` or `parallax_calib=debug`.
    #[arg(long, global = true, default_value = "info", env = "PARALLAX_LOG")]
    pub log: String,
    #[command(subcommand)]
    pub command: Command,
}

/// Top-level commands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the lens models Parallax knows, with their parameters.
    LensModels,
    /// Calibrate cameras from board observations (FORMAT.md JSON).
    Calibrate(calibrate::CalibrateArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
}

/// `parallax bench …`
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Calibration: our solver vs mrcal's recipe, scaling, trade curves.
    Calib(bench_calib::BenchCalibArgs),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Calibrate(a) => calibrate::run(a),
        Command::Bench(BenchCommand::Calib(a)) => bench_calib::run(a),
        Command::LensModels => {
            for kind in parallax_calib::LensModelKind::ALL {
                println!("{:<26} {}", kind.mrcal_name(), kind.param_names().join(" "));
            }
            Ok(())
        }
    }
}
