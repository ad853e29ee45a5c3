//! Command-line interface. One module per command family; each owns its `Args` struct.

pub mod ingest;

use clap::{Parser, Subcommand};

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
    /// Import an RGB-D phone capture (Record3D export or .r3d, Stray Scanner) as a session.
    Ingest(ingest::IngestArgs),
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
        Command::Ingest(args) => ingest::run(args),
    }
}
