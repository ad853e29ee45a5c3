//! `parallax report RUN_DIR [--out report.html]`: one self-contained HTML page over the output
//! folders of a run (calibrate, session record, rectify, recon, lightfield, demo; any subset),
//! and its plots as PNG and SVG files in the folder beside it.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

/// `parallax report`.
#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Run folder: a stage's output folder or a folder holding several (e.g. the demo's --out).
    pub run_dir: PathBuf,
    /// Where to write the page (default RUN_DIR/report.html); every plot also goes as a PNG
    /// and an SVG file into the folder `<name>-plots/` beside it.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Writes the report and prints its path last.
pub fn run(a: ReportArgs) -> Result<PathBuf> {
    let s = parallax_report::write_report(&a.run_dir, a.out.as_deref())
        .with_context(|| format!("report on {}", a.run_dir.display()))?;
    for (kind, dir) in &s.stages {
        println!("  {:<15} {dir}", kind.title());
    }
    println!(
        "report: {} figures, {:.1} MB; {} plot files (PNG and SVG, {:.1} MB) in {}",
        s.figures,
        s.bytes as f64 / 1e6,
        s.plot_files,
        s.plot_bytes as f64 / 1e6,
        s.plots_dir.display()
    );
    println!("{}", s.path.display());
    Ok(s.path)
}
