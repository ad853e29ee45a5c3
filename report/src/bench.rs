//! The benchmarks section: every `bench-<name>.json` that `parallax bench --results DIR` wrote
//! (format `parallax-bench/1`), each curve drawn as accuracy against time with its reference
//! run as its own dashed series, the command that reproduces it and every point's numbers.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::html::{Content, Figure, Page};
use crate::plot::{self, CurveChart, CurveSeries};
use crate::{num, read_json, rel, text, ReportError, Stage};

/// Schema tag the bench writer puts in each file (`src/cli/bench_out.rs`).
pub const FORMAT: &str = "parallax-bench/1";

/// Prefix and suffix of a results file name.
const PREFIX: &str = "bench-";
const SUFFIX: &str = ".json";

/// Most points listed under one figure (a long sweep keeps its first ones; the JSON has all).
const MAX_NUMBERS: usize = 48;

/// The results files in `dir`, by name.
pub fn results_files(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(PREFIX) && n.ends_with(SUFFIX))
        })
        .collect();
    v.sort();
    v
}

fn fmt_sig(v: f64) -> String {
    if v.is_finite() {
        plot::format_sig(v)
    } else {
        "–".into()
    }
}

/// Adds the benchmarks section of `st`.
pub fn section(page: &mut Page, st: &Stage, _all: &[Stage]) -> Result<(), ReportError> {
    let files = results_files(&st.dir);
    let mut parsed = Vec::new();
    for f in &files {
        let v = read_json(f)?;
        let tag = text(&v, "/format");
        if tag != FORMAT {
            return Err(ReportError::Format {
                path: f.clone(),
                what: format!("format `{tag}`, expected `{FORMAT}`"),
            });
        }
        parsed.push((f, v));
    }
    let names: Vec<String> = parsed.iter().map(|(_, v)| text(v, "/bench")).collect();
    page.section(
        "Benchmarks",
        &st.rel,
        &format!(
            "{} bench result file(s): {}; each curve is accuracy against time, the reference run dashed with square markers",
            parsed.len(),
            names.join(", ")
        ),
    );
    for (f, v) in &parsed {
        let file = f
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        let bench = text(v, "/bench");
        let command = text(v, "/command");
        page.heading(&format!(
            "parallax bench {bench} ({} threads)",
            text(v, "/threads")
        ));
        let curves = v["curves"].as_array().cloned().unwrap_or_default();
        if curves.is_empty() {
            page.note(
                &format!(
                    "{}: no curves (the bench ran none of its curve parts)",
                    rel(st, &file)
                ),
                false,
            );
        }
        for c in &curves {
            curve_figure(page, st, &file, &bench, &command, c)?;
        }
    }
    Ok(())
}

fn curve_figure(
    page: &mut Page,
    st: &Stage,
    file: &str,
    bench: &str,
    command: &str,
    c: &Value,
) -> Result<(), ReportError> {
    let series = c["series"].as_array().cloned().unwrap_or_default();
    let mut plain = 0;
    let chart_series: Vec<CurveSeries> = series
        .iter()
        .map(|s| {
            let reference = s["reference"].as_bool().unwrap_or(false);
            let color = if reference {
                plot::GREY_C
            } else {
                plain += 1;
                plot::PALETTE[(plain - 1) % (plot::PALETTE.len() - 1)]
            };
            CurveSeries {
                label: text(s, "/label"),
                points: s["points"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|p| (num(p, "/x"), num(p, "/y")))
                    .collect(),
                color,
                reference,
            }
        })
        .collect();
    let hlines: Vec<(f64, String)> = c["lines"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|l| Some((l.get(0)?.as_f64()?, l.get(1)?.as_str()?.to_string())))
        .collect();
    let title = text(c, "/title");
    let chart = CurveChart {
        title: title.clone(),
        x_label: text(c, "/x_label"),
        y_label: text(c, "/y_label"),
        series: chart_series,
        log_x: c["log_x"].as_bool().unwrap_or(false),
        log_y: c["log_y"].as_bool().unwrap_or(false),
        scatter: c["scatter"].as_bool().unwrap_or(false),
        hlines,
        size: (640, 380),
    };
    let svg = match plot::curve_chart(&chart) {
        Ok(svg) => svg,
        Err(e) => {
            page.note(&format!("{}: {e}", rel(st, file)), true);
            return Ok(());
        }
    };
    let better = if c["lower_is_better"].as_bool().unwrap_or(true) {
        "lower is better"
    } else {
        "higher is better"
    };
    let mut numbers = Vec::new();
    'all: for s in &series {
        for p in s["points"].as_array().into_iter().flatten() {
            if numbers.len() >= MAX_NUMBERS {
                numbers.push(("…".into(), format!("more points in {}", rel(st, file))));
                break 'all;
            }
            numbers.push((
                format!("{} · {}", text(s, "/label"), text(p, "/label")),
                format!(
                    "{} = {}, {} = {}",
                    text(c, "/x_label"),
                    fmt_sig(num(p, "/x")),
                    text(c, "/y_label"),
                    fmt_sig(num(p, "/y"))
                ),
            ));
        }
    }
    page.figure(Figure {
        id: format!("bench-{bench}-{}", text(c, "/id")),
        title,
        content: Content::Plot(svg),
        caption: format!("{} (y: {better}.)", text(c, "/note")),
        sources: vec![rel(st, file)],
        command: command.to_string(),
        numbers,
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, v: &Value) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(name), serde_json::to_string(v).unwrap()).unwrap();
    }

    #[test]
    fn bench_files_are_found_drawn_with_their_reference_and_command() {
        let root =
            std::env::temp_dir().join(format!("parallax-report-bench-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let file = serde_json::json!({
            "format": FORMAT, "bench": "calib", "threads": 2,
            "command": "parallax bench --results b calib --trade",
            "curves": [{
                "id": "budget-array8", "title": "array8: solver budgets",
                "x_label": "CPU s", "y_label": "px", "log_x": false, "log_y": true,
                "scatter": false, "lower_is_better": true, "note": "budgets",
                "lines": [[0.05, "goal"]],
                "series": [
                    {"label": "ours", "reference": false, "points": [
                        {"x": 0.1, "y": 0.4, "label": "iters 5"},
                        {"x": 0.3, "y": 0.02, "label": "iters 100"}]},
                    {"label": "mrcal (reference)", "reference": true, "points": [
                        {"x": 0.2, "y": 0.03, "label": "mrcal"}]}
                ]
            }, {
                "id": "empty", "title": "nothing finite", "x_label": "", "y_label": "",
                "log_x": true, "log_y": true, "scatter": true, "lower_is_better": false,
                "note": "", "lines": [], "series": [
                    {"label": "ours", "reference": false, "points": [{"x": 0.0, "y": -1.0, "label": "x"}]}]
            }],
            "data": null
        });
        write(&root.join("b"), "bench-calib.json", &file);
        write(&root.join("b"), "bench-notes.txt", &serde_json::json!({}));
        let stages = crate::discover(&root).unwrap();
        assert_eq!(
            stages
                .iter()
                .map(|s| (s.kind, s.rel.as_str()))
                .collect::<Vec<_>>(),
            vec![(crate::StageKind::Bench, "b")]
        );
        let crate::Report {
            html,
            summary,
            plot_files,
        } = crate::build_report(&root, "plots/").unwrap();
        assert_eq!(
            plot_files
                .iter()
                .map(|f| f.name.as_str())
                .collect::<Vec<_>>(),
            [
                "bench-calib-budget-array8.png",
                "bench-calib-budget-array8.svg"
            ]
        );
        assert_eq!(
            summary.figures, 1,
            "the curve with no drawable point is a note"
        );
        assert!(html.contains("id=\"bench-calib-budget-array8\""));
        // The reference is drawn in the reference grey (hollow squares).
        assert!(html.contains("mrcal (reference)") && html.contains("#828A94"));
        assert!(html.contains("$ parallax bench --results b calib --trade"));
        assert!(html.contains("ours · iters 5"), "every point is listed");
        assert!(
            html.contains("plot `nothing finite`: no finite points"),
            "a curve with nothing to draw is a note"
        );
        // A results file of another format is refused, naming the file.
        let mut other = file.clone();
        other["format"] = "parallax-bench/0".into();
        write(&root.join("b"), "bench-calib.json", &other);
        let e = crate::build_report(&root, "plots/")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bench-calib.json") && e.contains("parallax-bench/0"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
