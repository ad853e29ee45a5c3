//! Finding the stage folders of a run: each stage is recognised by the file it always writes.

use std::path::{Path, PathBuf};

use crate::ReportError;

/// How deep below the run folder stage folders are looked for (the demo puts each stage one
/// level down; a study of several demos two).
pub const MAX_DEPTH: usize = 3;

/// Folders listed per level at most: a run folder is a handful of stage folders, and a
/// recording's `cams/` holds thousands of frames that are never stage folders.
const MAX_ENTRIES_PER_DIR: usize = 256;

/// Folders never descended into: frame and image stores of the stages.
const SKIP_DIRS: [&str; 12] = [
    "cams",
    "frames",
    "renders",
    "inpainted",
    "masks",
    "truth",
    "depth",
    "clean",
    "clean_depth",
    "report",
    // The sim studio's truth beside a recording (scoring only, never a stage of the run).
    "sim-truth",
    "inpaint_only",
];

/// What wrote a folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum StageKind {
    /// A recording: `manifest.json` + `frames.csv` (capture, `session record`, `sim --via-capture`).
    Recording,
    /// `parallax calibrate`: `calibration.json`.
    Calibration,
    /// `parallax rectify`: `rectification.json`.
    Rectification,
    /// `parallax recon`: `metrics.json`.
    Reconstruction,
    /// `parallax lightfield disparity`: `lightfield.json`.
    Lightfield,
    /// `parallax bench --results DIR …`: `bench-<name>.json`.
    Bench,
}

impl StageKind {
    pub fn title(self) -> &'static str {
        match self {
            StageKind::Recording => "Capture",
            StageKind::Calibration => "Calibration",
            StageKind::Rectification => "Rectification",
            StageKind::Reconstruction => "Reconstruction",
            StageKind::Lightfield => "Light field",
            StageKind::Bench => "Benchmarks",
        }
    }
}

/// One stage folder of the run.
#[derive(Clone, Debug)]
pub struct Stage {
    pub kind: StageKind,
    pub dir: PathBuf,
    /// `dir` relative to the run folder (`.` for the run folder itself).
    pub rel: String,
}

fn kinds_of(dir: &Path) -> Vec<StageKind> {
    let mut k = Vec::new();
    if dir.join("manifest.json").is_file() && dir.join("frames.csv").is_file() {
        k.push(StageKind::Recording);
    }
    if dir.join("calibration.json").is_file() {
        k.push(StageKind::Calibration);
    }
    if dir.join("rectification.json").is_file() {
        k.push(StageKind::Rectification);
    }
    if dir.join("metrics.json").is_file() {
        k.push(StageKind::Reconstruction);
    }
    if dir.join("lightfield.json").is_file() {
        k.push(StageKind::Lightfield);
    }
    if !crate::bench::results_files(dir).is_empty() {
        k.push(StageKind::Bench);
    }
    k
}

/// Every stage folder at or below `run_dir` (to [`MAX_DEPTH`]), in pipeline order (capture,
/// calibration, rectification, reconstruction, light field, benchmarks), by path within a kind.
pub fn discover(run_dir: &Path) -> Result<Vec<Stage>, ReportError> {
    if !run_dir.is_dir() {
        return Err(ReportError::Io {
            path: run_dir.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "not a folder"),
        });
    }
    let mut out = Vec::new();
    let mut todo = vec![(run_dir.to_path_buf(), 0usize)];
    while let Some((dir, depth)) = todo.pop() {
        let rel = dir
            .strip_prefix(run_dir)
            .ok()
            .map(|p| p.display().to_string())
            .filter(|s| !s.is_empty())
            .unwrap_or_else(|| ".".into());
        for kind in kinds_of(&dir) {
            out.push(Stage {
                kind,
                dir: dir.clone(),
                rel: rel.clone(),
            });
        }
        if depth >= MAX_DEPTH {
            continue;
        }
        let entries = std::fs::read_dir(&dir).map_err(|source| ReportError::Io {
            path: dir.clone(),
            source,
        })?;
        let mut subs: Vec<PathBuf> = entries
            .filter_map(|e| e.ok())
            .take(MAX_ENTRIES_PER_DIR)
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| !n.starts_with('.') && !SKIP_DIRS.contains(&n))
            })
            .collect();
        subs.sort();
        todo.extend(subs.into_iter().map(|p| (p, depth + 1)));
    }
    out.sort_by(|a, b| a.kind.cmp(&b.kind).then_with(|| a.rel.cmp(&b.rel)));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_stages_by_their_files_and_orders_them() {
        let root =
            std::env::temp_dir().join(format!("parallax-report-disc-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        for (d, f) in [
            ("b_cal", "calibration.json"),
            ("a_rec", "metrics.json"),
            ("rec/cams/x", "calibration.json"),
            ("session", "manifest.json"),
            ("session", "frames.csv"),
            ("only_manifest", "manifest.json"),
        ] {
            std::fs::create_dir_all(root.join(d)).unwrap();
            std::fs::write(root.join(d).join(f), "{}").unwrap();
        }
        let st = discover(&root).unwrap();
        let got: Vec<(StageKind, &str)> = st.iter().map(|s| (s.kind, s.rel.as_str())).collect();
        assert_eq!(
            got,
            vec![
                (StageKind::Recording, "session"),
                (StageKind::Calibration, "b_cal"),
                (StageKind::Reconstruction, "a_rec"),
            ],
            "cams/ is never searched, a manifest without frames.csv is no recording"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
