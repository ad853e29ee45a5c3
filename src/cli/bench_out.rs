//! Machine-readable bench results: `parallax bench --results DIR <bench> …` writes
//! `DIR/bench-<bench>.json` ([`FORMAT`]) beside what the bench prints. `parallax report DIR`
//! finds these files and draws each curve (accuracy against time per rung or configuration,
//! the reference run as its own series) with the command and the numbers behind it.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

/// Schema tag of a results file; the report refuses files of another version.
pub const FORMAT: &str = "parallax-bench/1";

/// One point: a configuration's cost (`x`, usually seconds) and accuracy (`y`).
#[derive(Clone, Debug, Serialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    /// The rung or configuration (`SGM+refine`, `iters 10`, `step 400`).
    pub label: String,
}

/// One series of a curve.
#[derive(Clone, Debug, Serialize)]
pub struct Series {
    pub label: String,
    /// The reference this bench compares against (mrcal, OpenCV, the all-zero map, …).
    pub reference: bool,
    pub points: Vec<Point>,
}

/// A speed/accuracy curve.
#[derive(Clone, Debug, Serialize)]
pub struct Curve {
    /// Stable id within the bench (`trade-array8_4x2`).
    pub id: String,
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_x: bool,
    pub log_y: bool,
    /// Points only, not joined (series whose points are not a sweep of one knob).
    pub scatter: bool,
    /// Whether a smaller `y` is better (errors) or a larger one (PSNR, recall).
    pub lower_is_better: bool,
    /// One or two sentences: how to read it, what the reference is.
    pub note: String,
    pub series: Vec<Series>,
    /// Horizontal lines (goals, thresholds): `(y, label)`.
    pub lines: Vec<(f64, String)>,
}

impl Curve {
    pub fn new(
        id: &str,
        title: &str,
        x_label: &str,
        y_label: &str,
        lower_is_better: bool,
    ) -> Curve {
        Curve {
            id: id.into(),
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            log_x: false,
            log_y: false,
            scatter: false,
            lower_is_better,
            note: String::new(),
            series: Vec::new(),
            lines: Vec::new(),
        }
    }

    /// Adds a series of `(x, y, label)`; points with a non-finite coordinate are left out.
    pub fn series(&mut self, label: &str, reference: bool, pts: Vec<Pt>) {
        let points: Vec<Point> = pts
            .into_iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(|(x, y, label)| Point { x, y, label })
            .collect();
        if !points.is_empty() {
            self.series.push(Series {
                label: label.into(),
                reference,
                points,
            });
        }
    }
}

/// What one bench run measured.
#[derive(Debug, Serialize)]
pub struct BenchResults {
    pub format: &'static str,
    /// `calib`, `recon`, …
    pub bench: String,
    /// The command line that reproduces it.
    pub command: String,
    pub threads: usize,
    pub curves: Vec<Curve>,
    /// The bench's full results (its own shape), for whoever wants more than the curves.
    pub data: serde_json::Value,
}

impl BenchResults {
    pub fn new(bench: &str) -> BenchResults {
        BenchResults {
            format: FORMAT,
            bench: bench.into(),
            command: parallax_core::command::current()
                .unwrap_or_else(|| format!("parallax bench {bench}")),
            threads: std::thread::available_parallelism().map_or(1, usize::from),
            curves: Vec::new(),
            data: serde_json::Value::Null,
        }
    }

    /// Adds `c` when it has a series.
    pub fn curve(&mut self, c: Curve) {
        if !c.series.is_empty() {
            self.curves.push(c);
        }
    }

    /// Writes `dir/bench-<bench>.json`; returns its path.
    pub fn write(&self, dir: &Path) -> anyhow::Result<PathBuf> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!("bench-{}.json", self.bench));
        std::fs::write(&path, serde_json::to_string_pretty(self)?)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(path)
    }
}

/// A point before it is a [`Point`]: `(x, y, label)`.
pub type Pt = (f64, f64, String);

/// `(x, y, label)` shorthand.
pub fn pt(x: f64, y: f64, label: impl Into<String>) -> Pt {
    (x, y, label.into())
}
