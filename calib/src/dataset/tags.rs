//! The bench's tag-observation format (`calib-bench-tag-observations`,
//! `shared/bench/real/REFERENCE.md`): per image, AprilGrid tag ids with their four corners,
//! instead of FORMAT.md's dense corner list. It is read into the same [`Dataset`] a chessboard
//! file gives: the grid's corners sit on a lattice (the session reader's [`Lattice`]), so each
//! observation becomes FORMAT.md corners with `None` wherever the lattice has no tag corner.
//!
//! Frames: an observation's `frame` when it has one, else its `image` name — images of the
//! same name are one frame, numbered in order of first appearance (a mono set, or a rig whose
//! cameras save each trigger under one name).

use std::collections::{BTreeSet, HashMap};

use serde::Deserialize;

use super::{DatasetError, RawBoard, RawCamera, RawDataset, RawObservation, RigTolerance};
use crate::session::Lattice;
use crate::target::Target;

/// The format tag of the tag-observation files.
pub const TAG_DATASET_FORMAT: &str = "calib-bench-tag-observations";

/// The one tag family the AprilGrid target (and its detector) implements.
const FAMILY: &str = "tag36h11";

/// Kalibr's AprilGrid border: two black cells around each tag's code.
const BORDER_BITS: i64 = 2;

#[derive(Deserialize)]
struct RawTagDataset {
    format: String,
    #[serde(default)]
    format_version: Option<i64>,
    #[serde(default)]
    name: String,
    cameras: Vec<RawCamera>,
    #[serde(default)]
    rig_tolerance: Option<RigTolerance>,
    target: RawTagTarget,
    #[serde(default)]
    noise_px_stdev: Option<f64>,
    observations: Vec<RawTagObservation>,
}

#[derive(Deserialize)]
struct RawTagTarget {
    #[serde(rename = "type")]
    kind: String,
    #[serde(default)]
    family: Option<String>,
    #[serde(default)]
    border_bits: Option<i64>,
    tag_cols: i64,
    tag_rows: i64,
    tag_size_m: f64,
    tag_spacing: f64,
    #[serde(default)]
    first_id: Option<i64>,
}

#[derive(Deserialize)]
struct RawTagObservation {
    camera: i64,
    #[serde(default)]
    frame: Option<i64>,
    #[serde(default)]
    image: Option<String>,
    tags: Vec<RawTag>,
}

#[derive(Deserialize)]
struct RawTag {
    id: i64,
    corners: Vec<[f64; 2]>,
}

/// Parses a tag-observation file into a [`super::Dataset`]'s raw form; `path` names it.
pub(super) fn to_raw(text: &str, path: &str) -> Result<RawDataset, DatasetError> {
    let raw: RawTagDataset = serde_json::from_str(text).map_err(|e| DatasetError::Json {
        path: path.to_string(),
        source: e,
        hint: String::new(),
    })?;
    let invalid = |what: String| DatasetError::Invalid {
        path: path.to_string(),
        what,
    };
    // The caller dispatched on `format`.
    debug_assert_eq!(raw.format, TAG_DATASET_FORMAT);
    super::check_version(raw.format_version, path)?;
    let t = &raw.target;
    if t.kind != "aprilgrid" {
        return Err(invalid(format!(
            "target.type `{}` is not supported (only `aprilgrid`)",
            t.kind
        )));
    }
    if let Some(f) = t.family.as_deref() {
        if f != FAMILY {
            return Err(invalid(format!(
                "target.family `{f}` is not supported (only `{FAMILY}`)"
            )));
        }
    }
    if let Some(b) = t.border_bits {
        if b != BORDER_BITS {
            return Err(invalid(format!(
                "target.border_bits = {b} is not supported (only {BORDER_BITS}, Kalibr's)"
            )));
        }
    }
    let small = |v: i64, field: &str| {
        u32::try_from(v)
            .ok()
            .filter(|&v| v <= 1 << 16)
            .ok_or_else(|| invalid(format!("target.{field} = {v} is not a tag count")))
    };
    let target = Target::Aprilgrid {
        tag_rows: small(t.tag_rows, "tag_rows")?,
        tag_cols: small(t.tag_cols, "tag_cols")?,
        tag_size_m: t.tag_size_m,
        spacing_ratio: t.tag_spacing,
        first_id: small(t.first_id.unwrap_or(0), "first_id")?,
    };
    target
        .validate(&format!("{path}: target"))
        .map_err(|e| invalid(e.to_string()))?;
    let lattice = Lattice::of(&target).map_err(|e| invalid(format!("target: {e}")))?;
    if (lattice.rows * lattice.cols) as i64 > super::MAX_BOARD_POINTS {
        return Err(invalid(format!(
            "target: its corners need a {}x{} lattice, over the {} points a board may have",
            lattice.rows,
            lattice.cols,
            super::MAX_BOARD_POINTS
        )));
    }
    let first_id = t.first_id.unwrap_or(0);
    let num_tags = t.tag_rows * t.tag_cols;

    let mut frame_of_image: HashMap<String, i64> = HashMap::new();
    let mut observations = Vec::with_capacity(raw.observations.len());
    for (k, o) in raw.observations.iter().enumerate() {
        let frame = match (o.frame, o.image.as_deref()) {
            (Some(f), _) => f,
            (None, Some(name)) => {
                let next = frame_of_image.len() as i64;
                *frame_of_image.entry(name.to_string()).or_insert(next)
            }
            (None, None) => {
                return Err(invalid(format!(
                    "observation {k}: neither `frame` nor `image` says which frame it is"
                )))
            }
        };
        let what = || match o.image.as_deref() {
            Some(name) => format!("observation {k} ({name})"),
            None => format!("observation {k} (frame {frame})"),
        };
        let mut corners = vec![None; lattice.rows * lattice.cols];
        let mut seen = BTreeSet::new();
        for tag in &o.tags {
            let local = tag.id - first_id;
            if !(0..num_tags).contains(&local) {
                return Err(invalid(format!(
                    "{}: tag id {} is not on the {}x{} grid (ids {first_id}..{})",
                    what(),
                    tag.id,
                    t.tag_rows,
                    t.tag_cols,
                    first_id + num_tags - 1
                )));
            }
            if !seen.insert(tag.id) {
                return Err(invalid(format!(
                    "{}: tag id {} appears twice",
                    what(),
                    tag.id
                )));
            }
            if tag.corners.len() != 4 {
                return Err(invalid(format!(
                    "{}: tag {} has {} corners, a tag has 4",
                    what(),
                    tag.id,
                    tag.corners.len()
                )));
            }
            for (j, c) in tag.corners.iter().enumerate() {
                // Non-finite values are refused with their corner named by the dense reader.
                let id = local as usize * 4 + j;
                corners[lattice.index_of_id[id]] = Some(*c);
            }
        }
        observations.push(RawObservation {
            camera: o.camera,
            frame,
            corners,
        });
    }
    Ok(RawDataset {
        format: super::DATASET_FORMAT.to_string(),
        format_version: Some(1),
        name: raw.name,
        cameras: raw.cameras,
        rig_tolerance: raw.rig_tolerance,
        board: RawBoard {
            kind: "chessboard".to_string(),
            rows: lattice.rows as i64,
            cols: lattice.cols as i64,
            spacing_m: lattice.spacing_m,
        },
        noise_px_stdev: raw.noise_px_stdev,
        observations,
    })
}

#[cfg(test)]
mod tests {
    use super::super::Dataset;

    /// A 2x2-tag grid seen once; `tags` and `target_extra` vary per case.
    fn file(tags: &str, target_extra: &str) -> String {
        format!(
            r#"{{"format": "calib-bench-tag-observations", "format_version": 1, "name": "t",
            "cameras": [{{"id": 0, "image_width": 640, "image_height": 480, "focal_estimate_px": 500}}],
            "target": {{"type": "aprilgrid", "tag_cols": 2, "tag_rows": 2, "tag_size_m": 0.1,
                        "tag_spacing": 0.3{target_extra}}},
            "observations": [{{"camera": 0, "image": "a.png", "tags": [{tags}]}}]}}"#
        )
    }

    fn tag(id: u32, x0: f64) -> String {
        format!(
            r#"{{"id": {id}, "corners": [[{}, 10], [{x0}, 10], [{x0}, 50], [{}, 50]]}}"#,
            x0 + 40.0,
            x0 + 40.0
        )
    }

    fn err(text: &str) -> String {
        Dataset::from_json_str(text, "t.json")
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn tag_corners_land_on_the_lattice() {
        let t = [tag(0, 10.0), tag(1, 70.0), tag(2, 130.0), tag(3, 190.0)].join(",");
        let ds = Dataset::from_json_str(&file(&t, ""), "t.json").unwrap();
        // Pitch 0.13 m = 13 lattice cells of 0.01 m: corners at 0, 10, 13, 23 cells.
        assert_eq!((ds.board.rows, ds.board.cols), (24, 24));
        assert!((ds.board.spacing_m - 0.01).abs() < 1e-12);
        assert_eq!(ds.observations[0].num_visible(), 16);
        // Tag 0 corner 1 is the target origin; its corner 0 is one tag width along x.
        let o = &ds.observations[0];
        assert_eq!(o.corners[0], Some([10.0, 10.0]));
        assert_eq!(o.corners[10], Some([50.0, 10.0]));
        assert_eq!(o.corners[10 * 24 + 10], Some([50.0, 50.0]));
        assert_eq!(ds.frame_ids, vec![0]);
    }

    #[test]
    fn bad_tag_files_are_refused_with_reasons() {
        let one = tag(0, 10.0);
        assert!(err(&file(&one, r#", "family": "tag25h9""#)).contains("target.family"));
        assert!(err(&file(&one, r#", "border_bits": 1"#)).contains("border_bits"));
        assert!(err(&file(&tag(4, 10.0), "")).contains("tag id 4 is not on the 2x2 grid"));
        let twice = [tag(1, 10.0), tag(1, 70.0)].join(",");
        assert!(err(&file(&twice, "")).contains("tag id 1 appears twice"));
        let three = r#"{"id": 0, "corners": [[1, 1], [2, 2], [3, 3]]}"#;
        assert!(err(&file(three, "")).contains("has 3 corners"));
        let nan = r#"{"id": 0, "corners": [[1, 1], [2, 2], [3, 3], [4, NaN]]}"#;
        assert!(err(&file(nan, "")).contains("t.json"));
        let spacing = |v: &str| file(&one, "").replace(r#""tag_spacing": 0.3"#, v);
        assert!(err(&spacing(r#""tag_spacing": 0.0"#)).contains("spacing_ratio"));
        assert!(err(&spacing(r#""tag_spacing": 0.0123457"#)).contains("lattice"));
        let no_frame = file(&one, "").replace(r#""image": "a.png", "#, "");
        assert!(err(&no_frame).contains("neither `frame` nor `image`"));
    }
}
