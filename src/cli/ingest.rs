//! `parallax ingest`: an RGB-D phone capture (Record3D, Stray Scanner) into a session folder.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::ingest::{self, Format, RgbStatus};

/// Arguments of `parallax ingest`.
#[derive(Args, Debug)]
pub struct IngestArgs {
    /// Layout of the input: `record3d` (folder export), `r3d` (Record3D file), `stray`.
    #[arg(long, value_enum)]
    pub format: Format,
    /// The export folder, or the `.r3d` file.
    #[arg(long)]
    pub input: PathBuf,
    /// Session folder to create (must not exist or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Print the report as JSON on stdout (warnings stay on stderr).
    #[arg(long)]
    pub json: bool,
}

/// Runs the ingest and prints what it did.
pub fn run(args: IngestArgs) -> anyhow::Result<()> {
    let report = ingest::ingest(args.format, &args.input, &args.out).with_context(|| {
        format!(
            "ingest of {} ({}) into {}",
            args.input.display(),
            args.format.name(),
            args.out.display()
        )
    })?;
    for w in &report.warnings {
        tracing::warn!("{w}");
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "{}: {} of {} frames ingested into {}",
        args.input.display(),
        report.frames_ingested,
        report.frames_in_source,
        args.out.display()
    );
    if let Some((w, h)) = report.depth_size {
        println!(
            "depth {w}x{h}{}",
            if report.confidence {
                " with confidence"
            } else {
                ""
            }
        );
    }
    match &report.rgb {
        RgbStatus::Ingested => println!("rgb ingested"),
        RgbStatus::Unavailable { reason } => println!("rgb unavailable: {reason}"),
    }
    Ok(())
}
