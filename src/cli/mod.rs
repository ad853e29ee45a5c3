//! Command-line interface. One module per command family; each owns its `Args` struct.

use clap::{Parser, Subcommand};

mod recon;
mod sim;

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
    /// Train a radiance field on a dataset; optionally remove an object (`--remove-box`).
    Recon(recon::ReconArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(recon::BenchCommand),
    /// Simulators: calibration sessions, scene datasets, RGB-D phone streams, render benchmark.
    Sim(sim::SimArgs),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::LensModels => {
            for kind in parallax_calib::LensModelKind::ALL {
                println!("{:<26} {}", kind.mrcal_name(), kind.param_names().join(" "));
            }
            Ok(())
        }
        Command::Recon(args) => recon::run_recon(&args),
        Command::Bench(recon::BenchCommand::Recon(args)) => recon::run_bench_recon(&args),
        Command::Sim(args) => sim::run(args),
    }
}
