//! One self-contained HTML report of a Parallax run (`parallax report RUN_DIR`): the output
//! folders of `calibrate`, `session record` / `sim … --via-capture`, `rectify`, `recon`,
//! `lightfield`, `demo` and `bench --results`, any subset, found under RUN_DIR. Every figure is
//! drawn here from the files the stages wrote (plots by plotters as inline SVG, images as PNG
//! data URIs), with the file and the numbers behind it and the command that made it. No
//! network, no JavaScript. Every plot is also written as a PNG and an SVG file into a folder
//! beside the page (`report-plots/` beside `report.html`), which its figure links; the page
//! needs none of them to show.
//!
//! A folder is recognised by what it holds (see [`discover`]); a stage file that exists but does
//! not parse is an error naming the file, a file that is missing only leaves its figure out
//! with a note saying which file would have drawn it.

pub mod bench;
pub mod calib;
pub mod capture;
pub mod discover;
pub mod html;
pub mod img;
pub mod lightfield;
pub mod plot;
pub mod recon;
pub mod rectify;

use std::path::{Path, PathBuf};

use thiserror::Error;

pub use discover::{discover, Stage, StageKind};

/// Errors of the report. Each names the file it is about.
#[derive(Debug, Error)]
pub enum ReportError {
    #[error(transparent)]
    Limit(#[from] parallax_core::limits::LimitError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not valid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {what}")]
    Format { path: PathBuf, what: String },
    #[error("{path}: {what}")]
    Image { path: PathBuf, what: String },
    #[error("plot `{title}`: {what}")]
    Plot { title: String, what: String },
    #[error(
        "{0}: no Parallax output found (looked for calibration.json, manifest.json, \
         rectification.json, metrics.json, lightfield.json, bench-*.json up to {depth} folders \
         down)",
        depth = discover::MAX_DEPTH
    )]
    NothingFound(PathBuf),
}

/// Reads a JSON file (bounded, [`parallax_core::limits::MAX_TEXT_FILE_BYTES`]).
pub fn read_json(path: &Path) -> Result<serde_json::Value, ReportError> {
    let text = parallax_core::limits::read_text(path)?;
    serde_json::from_str(&text).map_err(|source| ReportError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// What [`write_report`] wrote.
#[derive(Clone, Debug)]
pub struct ReportSummary {
    pub path: PathBuf,
    /// Stage folders found, relative to the run folder.
    pub stages: Vec<(StageKind, String)>,
    pub figures: usize,
    /// Size of the page, bytes.
    pub bytes: usize,
    /// The folder of plot files beside the page ([`plots_dir`]).
    pub plots_dir: PathBuf,
    /// Plot files written there (a PNG and an SVG per plot) and their bytes.
    pub plot_files: usize,
    pub plot_bytes: usize,
}

/// A report in memory: the page and the plot files it links.
#[derive(Clone, Debug)]
pub struct Report {
    pub html: String,
    pub plot_files: Vec<html::PlotFile>,
    pub summary: ReportSummary,
}

/// The folder of plot files beside the page `out`: `<stem>-plots` (`report-plots` beside
/// `report.html`).
pub fn plots_dir(out: &Path) -> PathBuf {
    let stem = out
        .file_stem()
        .map_or_else(|| "report".into(), |s| s.to_string_lossy().into_owned());
    out.with_file_name(format!("{stem}-plots"))
}

/// Builds the report on `run_dir`; its figures link their plot files under `plots_href` (a
/// URL relative to the page).
pub fn build_report(run_dir: &Path, plots_href: &str) -> Result<Report, ReportError> {
    let stages = discover(run_dir)?;
    if stages.is_empty() {
        return Err(ReportError::NothingFound(run_dir.to_path_buf()));
    }
    let mut page = html::Page::new(run_dir, plots_href);
    for st in &stages {
        match st.kind {
            StageKind::Calibration => calib::section(&mut page, st, &stages)?,
            StageKind::Recording => capture::section(&mut page, st, &stages)?,
            StageKind::Rectification => rectify::section(&mut page, st, &stages)?,
            StageKind::Reconstruction => recon::section(&mut page, st, &stages)?,
            StageKind::Lightfield => lightfield::section(&mut page, st, &stages)?,
            StageKind::Bench => bench::section(&mut page, st, &stages)?,
        }
    }
    let figures = page.figures();
    let (html, plot_files) = page.finish();
    let summary = ReportSummary {
        path: PathBuf::new(),
        stages: stages.iter().map(|s| (s.kind, s.rel.clone())).collect(),
        figures,
        bytes: html.len(),
        plots_dir: PathBuf::new(),
        plot_files: plot_files.len(),
        plot_bytes: plot_files.iter().map(|f| f.bytes.len()).sum(),
    };
    Ok(Report {
        html,
        plot_files,
        summary,
    })
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes the report on `run_dir` to `out` (default `RUN_DIR/report.html`) and its plot
/// files to [`plots_dir`]`(out)`. PNG and SVG files already in that folder are removed first
/// (a plot of an earlier report that this one lacks would otherwise look current); nothing
/// else there is touched.
pub fn write_report(run_dir: &Path, out: Option<&Path>) -> Result<ReportSummary, ReportError> {
    let path = out.map_or_else(|| run_dir.join("report.html"), Path::to_path_buf);
    let dir = plots_dir(&path);
    let href = dir
        .file_name()
        .map_or_else(String::new, |n| html::url_path(&n.to_string_lossy()));
    let Report {
        html,
        plot_files,
        mut summary,
    } = build_report(run_dir, &href)?;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    for e in std::fs::read_dir(&dir).map_err(io_err(&dir))? {
        let p = e.map_err(io_err(&dir))?.path();
        let ours = p.extension().is_some_and(|x| x == "png" || x == "svg");
        if ours && p.is_file() {
            std::fs::remove_file(&p).map_err(io_err(&p))?;
        }
    }
    for f in &plot_files {
        let p = dir.join(&f.name);
        std::fs::write(&p, &f.bytes).map_err(io_err(&p))?;
    }
    std::fs::write(&path, &html).map_err(io_err(&path))?;
    summary.path = path;
    summary.plots_dir = dir;
    Ok(summary)
}

/// `v[pointer]` as a number (NaN when absent or not a number).
pub fn num(v: &serde_json::Value, pointer: &str) -> f64 {
    v.pointer(pointer)
        .and_then(serde_json::Value::as_f64)
        .unwrap_or(f64::NAN)
}

/// `v[pointer]` as text (numbers and booleans printed, absent = "").
pub fn text(v: &serde_json::Value, pointer: &str) -> String {
    match v.pointer(pointer) {
        Some(serde_json::Value::String(s)) => s.clone(),
        Some(serde_json::Value::Null) | None => String::new(),
        Some(x) => x.to_string(),
    }
}

/// The command a stage recorded in its file (`command`, see `parallax_core::command`), else
/// `template` (a reconstruction with placeholders for what the files do not say), marked so.
pub fn command_or(v: &serde_json::Value, template: impl FnOnce() -> String) -> String {
    match v.get("command").and_then(serde_json::Value::as_str) {
        Some(c) if !c.trim().is_empty() => c.to_string(),
        _ => format!(
            "{}   # reconstructed: the stage recorded no command",
            template()
        ),
    }
}

/// `x` with `digits` decimals, `–` for NaN.
pub fn fmt(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "–".into()
    }
}

/// The path of `file` relative to the run folder, for captions.
pub fn rel(stage: &Stage, file: &str) -> String {
    if stage.rel == "." {
        file.to_string()
    } else {
        format!("{}/{file}", stage.rel)
    }
}
