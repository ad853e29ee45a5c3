//! Calibration targets: their geometry (3-D point positions with ids, in the board frame), their
//! printed appearance (so the simulator renders exactly what the detector looks for) and their
//! definition files `calib/targets/*.toml`.
//!
//! Board frame: origin at point 0, x along columns, y along rows, z = x × y, metres.

mod aprilgrid;
mod tag36h11_codes;

pub use aprilgrid::{tag_bit, TAG36H11_DATA_BITS};
pub use tag36h11_codes::TAG36H11_CODES;

use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// A calibration target.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum Target {
    /// A chessboard with `rows × cols` *inner* corners and square size `square_m`.
    /// Corner id = row·cols + col at (col·square, row·square, 0) — FORMAT.md's point order.
    Chessboard { rows: u32, cols: u32, square_m: f64 },
    /// A Kalibr-style AprilGrid of tag36h11 tags with a 2-cell black border.
    /// Tag id = row·tag_cols + col; pitch = tag_size·(1 + spacing_ratio); the grid's small black
    /// squares sit at the gap crossings. Corner id = tag_id·4 + k with k = 0 (x0+s, y0),
    /// 1 (x0, y0), 2 (x0, y0+s), 3 (x0+s, y0+s) — the order the bench's real AprilGrid data uses.
    Aprilgrid {
        tag_rows: u32,
        tag_cols: u32,
        tag_size_m: f64,
        spacing_ratio: f64,
        /// First tag id of the grid (Kalibr grids start at 0).
        #[serde(default)]
        first_id: u32,
    },
}

/// Errors loading a target file.
#[derive(Debug, Error)]
pub enum TargetError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: field `{field}`: {reason}")]
    Invalid {
        path: String,
        field: &'static str,
        reason: String,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetFile {
    target: Target,
}

/// The printed margin around the pattern, in units of the pattern's cell (square or tag pitch).
const MARGIN_CELLS: f64 = 1.0;

impl Target {
    /// Loads `calib/targets/*.toml` (a `[target]` table with `type = "chessboard" | "aprilgrid"`).
    pub fn load(path: &Path) -> Result<Self, TargetError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| TargetError::Io {
            path: p.clone(),
            source,
        })?;
        Self::parse(&text, &p)
    }

    /// Parses target TOML; `origin` names the file in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, TargetError> {
        let file: TargetFile = toml::from_str(text).map_err(|e| TargetError::Parse {
            path: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        file.target.validate(origin)?;
        Ok(file.target)
    }

    /// Checks the numbers a target file (or a dataset's target table) gives; `origin` names it.
    pub(crate) fn validate(&self, origin: &str) -> Result<(), TargetError> {
        let bad = |field, reason: &str| {
            Err(TargetError::Invalid {
                path: origin.to_string(),
                field,
                reason: reason.to_string(),
            })
        };
        match *self {
            Target::Chessboard {
                rows,
                cols,
                square_m,
            } => {
                if rows < 2 || cols < 2 {
                    return bad("rows/cols", "a chessboard needs at least 2x2 inner corners");
                }
                if !(square_m.is_finite() && square_m > 0.0) {
                    return bad("square_m", "must be a positive length in metres");
                }
            }
            Target::Aprilgrid {
                tag_rows,
                tag_cols,
                tag_size_m,
                spacing_ratio,
                first_id,
            } => {
                if tag_rows == 0 || tag_cols == 0 {
                    return bad("tag_rows/tag_cols", "must be at least 1");
                }
                if (first_id + tag_rows * tag_cols) as usize > TAG36H11_CODES.len() {
                    return bad("tag_rows/tag_cols", "more tags than tag36h11 has (587)");
                }
                if !(tag_size_m.is_finite() && tag_size_m > 0.0) {
                    return bad("tag_size_m", "must be a positive length in metres");
                }
                if !(spacing_ratio.is_finite() && spacing_ratio > 0.0 && spacing_ratio < 1.0) {
                    return bad("spacing_ratio", "must be in (0, 1)");
                }
            }
        }
        Ok(())
    }

    /// Number of point ids (some may be unobserved in a view).
    pub fn num_points(&self) -> usize {
        match *self {
            Target::Chessboard { rows, cols, .. } => (rows * cols) as usize,
            Target::Aprilgrid {
                tag_rows, tag_cols, ..
            } => (tag_rows * tag_cols * 4) as usize,
        }
    }

    /// Position of point `id` in the board frame (z = 0 for a flat board), metres.
    pub fn point(&self, id: usize) -> Option<[f64; 3]> {
        if id >= self.num_points() {
            return None;
        }
        match *self {
            Target::Chessboard { cols, square_m, .. } => {
                let (r, c) = (id / cols as usize, id % cols as usize);
                Some([c as f64 * square_m, r as f64 * square_m, 0.0])
            }
            Target::Aprilgrid {
                tag_cols,
                tag_size_m,
                spacing_ratio,
                ..
            } => {
                let tag = id / 4;
                let k = id % 4;
                let pitch = tag_size_m * (1.0 + spacing_ratio);
                let (r, c) = (tag / tag_cols as usize, tag % tag_cols as usize);
                let (x0, y0) = (c as f64 * pitch, r as f64 * pitch);
                let s = tag_size_m;
                let (x, y) = match k {
                    0 => (x0 + s, y0),
                    1 => (x0, y0),
                    2 => (x0, y0 + s),
                    _ => (x0 + s, y0 + s),
                };
                Some([x, y, 0.0])
            }
        }
    }

    /// All point positions, indexed by id.
    pub fn points(&self) -> Vec<[f64; 3]> {
        (0..self.num_points())
            .filter_map(|i| self.point(i))
            .collect()
    }

    /// Extent of the printed board (pattern plus margin) in the board frame: (min, max) corners.
    pub fn printed_extent(&self) -> ([f64; 2], [f64; 2]) {
        match *self {
            Target::Chessboard {
                rows,
                cols,
                square_m,
            } => {
                let m = (1.0 + MARGIN_CELLS) * square_m;
                (
                    [-m, -m],
                    [
                        (cols - 1) as f64 * square_m + m,
                        (rows - 1) as f64 * square_m + m,
                    ],
                )
            }
            Target::Aprilgrid {
                tag_rows,
                tag_cols,
                tag_size_m,
                spacing_ratio,
                ..
            } => {
                let pitch = tag_size_m * (1.0 + spacing_ratio);
                let m = MARGIN_CELLS * tag_size_m * spacing_ratio + 0.5 * tag_size_m;
                (
                    [-m, -m],
                    [
                        tag_cols as f64 * pitch - tag_size_m * spacing_ratio + m,
                        tag_rows as f64 * pitch - tag_size_m * spacing_ratio + m,
                    ],
                )
            }
        }
    }

    /// Printed reflectance at board-frame point (x, y): 0 = black ink, 1 = white paper.
    /// Outside the printed extent returns `None` (no board there).
    pub fn reflectance(&self, x: f64, y: f64) -> Option<f32> {
        let (lo, hi) = self.printed_extent();
        if !(x >= lo[0] && y >= lo[1] && x <= hi[0] && y <= hi[1]) {
            return None;
        }
        Some(match *self {
            Target::Chessboard {
                rows,
                cols,
                square_m,
            } => {
                // Squares span one cell beyond the outer inner corners; beyond that is margin.
                let i = (x / square_m).floor() + 1.0;
                let j = (y / square_m).floor() + 1.0;
                if i < 0.0 || j < 0.0 || i > cols as f64 || j > rows as f64 {
                    1.0
                } else if (i as i64 + j as i64) % 2 == 0 {
                    0.0
                } else {
                    1.0
                }
            }
            Target::Aprilgrid {
                tag_rows,
                tag_cols,
                tag_size_m,
                spacing_ratio,
                first_id,
            } => aprilgrid::reflectance(
                x,
                y,
                tag_rows,
                tag_cols,
                tag_size_m,
                spacing_ratio,
                first_id,
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chessboard_corner_is_a_colour_change() {
        let t = Target::Chessboard {
            rows: 3,
            cols: 4,
            square_m: 0.04,
        };
        // Around inner corner (0,0): diagonal squares share a colour, adjacent ones differ.
        let e = 0.01;
        let a = t.reflectance(-e, -e).unwrap();
        let b = t.reflectance(e, -e).unwrap();
        let c = t.reflectance(e, e).unwrap();
        assert_eq!(a, c);
        assert_ne!(a, b);
        assert_eq!(t.point(5), Some([0.04, 0.04, 0.0]));
        assert_eq!(t.reflectance(1.0, 1.0), None);
    }

    #[test]
    fn parses_and_rejects() {
        let t = Target::parse(
            "[target]\ntype = \"aprilgrid\"\ntag_rows = 6\ntag_cols = 6\ntag_size_m = 0.088\nspacing_ratio = 0.3\n",
            "x.toml",
        )
        .unwrap();
        assert_eq!(t.num_points(), 144);
        let err = Target::parse(
            "[target]\ntype = \"chessboard\"\nrows = 6\ncols = 9\nsquare_m = -1.0\n",
            "y.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("y.toml") && err.contains("square_m"), "{err}");
        let err = Target::parse(
            "[target]\ntype = \"chessboard\"\nrows = 6\ncols = 9\nsquare = 0.03\n",
            "z.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("z.toml") && err.contains("square"), "{err}");
    }

    #[test]
    fn shipped_targets_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("targets");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                Target::load(&path).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 2, "expected the shipped targets in {}", dir.display());
    }
}
