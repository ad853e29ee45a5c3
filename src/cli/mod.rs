//! Command-line interface. One module per command family; each owns its `Args` struct.

pub mod ingest;

use clap::{Parser, Subcommand};

mod bench;
mod bench_calib;
mod bench_capture;
mod bench_codec;
mod bench_detect;
mod bench_detect_tags;
mod bench_inpaint;
mod bench_lightfield;
mod bench_out;
#[cfg(feature = "cluster")]
mod bench_studio;
pub mod calibrate;
mod ctl;
pub mod daemon;
pub mod demo;
mod export;
pub mod lightfield;
pub mod recon;
mod recon_surface;
pub mod rectify;
pub mod report;
mod session;
mod sim;
mod sim_capture;
mod studio;
#[cfg(feature = "cluster")]
mod worker;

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
    /// The main job end to end on a simulated rig: capture → calibrate → rectify → reconstruct.
    Demo(demo::DemoArgs),
    /// Print the lens models Parallax knows, with their parameters.
    LensModels,
    /// Calibrate cameras from board observations (FORMAT.md JSON).
    Calibrate(calibrate::CalibrateArgs),
    /// Train a radiance field on a dataset; optionally remove an object (`--remove-box`).
    // Boxed: the largest argument set by far (clippy::large_enum_variant).
    Recon(Box<recon::ReconArgs>),
    /// Run the capture daemon (HTTP API on 127.0.0.1 by default).
    Daemon(daemon::DaemonArgs),
    /// Talk to a running daemon.
    Ctl(ctl::CtlArgs),
    /// Record a session in the foreground, or check/repair one.
    Session(session::SessionArgs),
    /// Benchmarks: each prints what it measured beside a reference run.
    Bench(bench::BenchArgs),
    /// One self-contained HTML report over a run's output folders (any subset of the stages).
    Report(report::ReportArgs),
    /// Rectify one frameset of a planar array with a common rectification.
    Rectify(rectify::RectifyArgs),
    /// Light fields of a rectified planar array: disparity, rendering, admissible volume.
    #[command(subcommand)]
    Lightfield(lightfield::LightfieldCommand),
    /// Simulators: calibration sessions, scene datasets, RGB-D phone streams, render benchmark.
    Sim(sim::SimArgs),
    /// Export a recording with its calibration for nerfstudio, COLMAP, mrcal, OpenCV or Kalibr.
    Export(export::ExportArgs),
    /// Import an RGB-D phone capture (Record3D export or .r3d, Stray Scanner) as a session.
    Ingest(ingest::IngestArgs),
    /// Several capture hosts as one studio: host rigs, gather; with the `cluster` feature the
    /// coordinator and its session control.
    Studio(studio::StudioArgs),
    /// Run backend jobs (exports per frameset range) from the studio's work queue.
    #[cfg(feature = "cluster")]
    Worker(worker::WorkerArgs),
}

/// Refuses to write into `out` when it is a folder that is not empty, unless `force` (every
/// command that writes a folder: a second run never mixes its files with a first's).
pub(crate) fn refuse_non_empty(out: &std::path::Path, force: bool) -> anyhow::Result<()> {
    use anyhow::Context;
    if !force
        && out.is_dir()
        && std::fs::read_dir(out)
            .with_context(|| out.display().to_string())?
            .next()
            .is_some()
    {
        anyhow::bail!(
            "{} is not empty (give --force to write into it)",
            out.display()
        );
    }
    Ok(())
}

/// Refuses to overwrite the file `out` unless `force` (commands whose `--out` is one file).
pub(crate) fn refuse_existing_file(out: &std::path::Path, force: bool) -> anyhow::Result<()> {
    if !force && out.exists() {
        anyhow::bail!("{} exists (give --force to overwrite it)", out.display());
    }
    Ok(())
}

/// A command line being built from a stage's options (program name first): what the demo
/// records as each stage's command, so that running it reproduces the stage. Paths that are
/// not UTF-8 cannot be written as an argument and fail the build of the command.
pub struct Argv(Vec<String>);

impl Argv {
    /// `parallax` and the subcommand words.
    pub fn new(words: &[&str]) -> Argv {
        Argv(
            std::iter::once("parallax")
                .chain(words.iter().copied())
                .map(str::to_string)
                .collect(),
        )
    }

    pub fn flag(&mut self, name: &str) {
        self.0.push(name.to_string());
    }

    pub fn opt(&mut self, name: &str, value: impl std::fmt::Display) {
        self.0.push(name.to_string());
        self.0.push(value.to_string());
    }

    /// `name=value`: for values that may start with `-` (a box's negative corner).
    pub fn opt_eq(&mut self, name: &str, value: impl std::fmt::Display) {
        self.0.push(format!("{name}={value}"));
    }

    pub fn path(&mut self, name: &str, p: &std::path::Path) -> anyhow::Result<()> {
        let s = p
            .to_str()
            .ok_or_else(|| anyhow::anyhow!("{name} {}: not UTF-8", p.display()))?;
        self.opt(name, s);
        Ok(())
    }

    pub fn into_argv(self) -> Vec<String> {
        self.0
    }
}

/// The argv as one shell line (`parallax_core::command`'s quoting).
pub fn shell_line(argv: &[String]) -> String {
    argv.iter()
        .map(|w| parallax_core::command::shell_quote(w))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Calibrate(a) => calibrate::run(a),
        Command::Demo(a) => demo::run_demo(a),
        Command::LensModels => {
            for kind in parallax_calib::LensModelKind::ALL {
                println!("{:<26} {}", kind.mrcal_name(), kind.param_names().join(" "));
            }
            println!(
                "{:<26} fx fy cx cy, then dux duy per knot (Nx·Ny knots, x fastest); \
                 order 2 or 3, e.g. LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120",
                "LENSMODEL_SPLINED_STEREOGRAPHIC_order=…_Nx=…_Ny=…_fov_x_deg=…"
            );
            Ok(())
        }
        Command::Recon(args) => recon::run_recon(&args),
        Command::Daemon(a) => daemon::run(a),
        Command::Ctl(a) => ctl::run(a),
        Command::Session(a) => session::run(a),
        Command::Bench(b) => bench::run(b),
        Command::Rectify(args) => rectify::run(args),
        Command::Report(a) => report::run(a).map(|_| ()),
        Command::Lightfield(c) => lightfield::run(c),
        Command::Sim(args) => sim::run(args),
        Command::Ingest(args) => ingest::run(args),
        Command::Export(args) => export::run(args),
        Command::Studio(a) => studio::run(a),
        #[cfg(feature = "cluster")]
        Command::Worker(a) => worker::run(a),
    }
}
