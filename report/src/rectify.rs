//! The rectification section: one rectified frameset as a mosaic in the array's layout with
//! horizontal and vertical guide lines (a corresponding point sits on the same row across a
//! row of cameras and on the same column down a column), and the residual vertical disparity
//! by depth bin.

use serde_json::Value;

use crate::html::{Content, Figure, Page};
use crate::img::Rgb;
use crate::plot;
use crate::{fmt, num, read_json, rel, text, ReportError, Stage};

/// Width of the whole mosaic, px.
const MOSAIC_W: u32 = 1100;
/// Guide lines per image axis.
const GUIDES: u32 = 8;
/// Gap between tiles, px.
const GAP: u32 = 4;

/// Adds the rectification section of `st`.
pub fn section(page: &mut Page, st: &Stage, _all: &[Stage]) -> Result<(), ReportError> {
    let r = read_json(&st.dir.join("rectification.json"))?;
    let cmd = crate::command_or(&r, || {
        format!(
            "parallax rectify --calibration CALIBRATION_DIR --images FRAMESET_DIR --out {} [--target T.toml] [--truth truth.json]",
            st.dir.display()
        )
    });
    page.section(
        "Rectification",
        &st.rel,
        &format!(
            "{} cameras to a common plane, f = {} px, {}×{} px, {} framesets",
            r["cameras"].as_array().map_or(0, |a| a.len()),
            fmt(num(&r, "/f_px"), 1),
            text(&r, "/width"),
            text(&r, "/height"),
            text(&r, "/framesets")
        ),
    );
    mosaic(page, st, &r, &cmd)?;
    for (key, label, what) in [
        (
            "heldout_by_depth",
            "held-out points",
            "3-D points not used by the calibration, projected through the true cameras",
        ),
        (
            "observed_by_depth",
            "detected corners",
            "the target corners detected in the rectified framesets",
        ),
    ] {
        depth_bins(page, st, &r, key, label, what, &cmd)?;
    }
    pairs_table(page, &r);
    let hd = st.dir.join("heldout_disparity.json");
    if hd.is_file() {
        heldout_table(page, st, &read_json(&hd)?);
    }
    Ok(())
}

fn mosaic(page: &mut Page, st: &Stage, r: &Value, cmd: &str) -> Result<(), ReportError> {
    let mut frames: Vec<_> = std::fs::read_dir(&st.dir)
        .map_err(|source| ReportError::Io {
            path: st.dir.clone(),
            source,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    frames.sort();
    let cams = r["cameras"].as_array().cloned().unwrap_or_default();
    let Some(frame) = frames.iter().find(|f| {
        cams.first()
            .is_some_and(|c| f.join(format!("camera-{}.png", c["id"])).is_file())
    }) else {
        page.note(
            &format!(
                "{}: no rectified frameset folder with camera-<id>.png",
                st.rel
            ),
            false,
        );
        return Ok(());
    };
    let rows = cams
        .iter()
        .map(|c| num(c, "/row") as u32 + 1)
        .max()
        .unwrap_or(1);
    let cols = cams
        .iter()
        .map(|c| num(c, "/col") as u32 + 1)
        .max()
        .unwrap_or(1);
    let (w, h) = (num(r, "/width"), num(r, "/height"));
    if !(w >= 1.0 && h >= 1.0) {
        return Err(ReportError::Format {
            path: st.dir.join("rectification.json"),
            what: "no width/height".into(),
        });
    }
    let tw = (MOSAIC_W - GAP * (cols - 1)) / cols;
    let th = ((tw as f64) * h / w).round().max(1.0) as u32;
    let mut m = Rgb::new(
        cols * tw + GAP * (cols - 1),
        rows * th + GAP * (rows - 1),
        [255, 255, 255],
    );
    let mut files = Vec::new();
    for c in &cams {
        let p = frame.join(format!("camera-{}.png", c["id"]));
        if !p.is_file() {
            continue;
        }
        let im = crate::img::load_rgb(&p)?.resize(tw, th);
        let (row, col) = (num(c, "/row") as u32, num(c, "/col") as u32);
        m.blit(&im, col * (tw + GAP), row * (th + GAP));
        files.push(p);
    }
    // Guides at the same image rows/columns in every tile.
    for k in 1..GUIDES {
        for row in 0..rows {
            m.hline(row * (th + GAP) + k * th / GUIDES, [0, 200, 255]);
        }
        for col in 0..cols {
            m.vline(col * (tw + GAP) + k * tw / GUIDES, [255, 80, 200]);
        }
    }
    let frame_name = frame
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    page.figure(Figure {
        id: "rectify-mosaic".into(),
        title: format!("Rectified frameset {frame_name}"),
        content: Content::Png {
            png: m.to_png()?,
            alt: format!("rectified frameset {frame_name} as a {rows}×{cols} mosaic"),
        },
        caption: "Every camera's rectified image in the array's layout; cyan rows and magenta \
                  columns fall on the same image row / column in every tile, so a feature \
                  crosses them at the same place along a row / down a column of cameras."
            .into(),
        sources: vec![
            rel(st, &format!("{frame_name}/camera-<id>.png")),
            rel(st, "rectification.json"),
        ],
        command: cmd.to_string(),
        numbers: vec![
            (
                "layout".into(),
                format!("{rows} rows × {cols} columns, {} images", files.len()),
            ),
            ("guides".into(), format!("every 1/{GUIDES} of the image")),
        ],
    });
    Ok(())
}

fn depth_bins(
    page: &mut Page,
    st: &Stage,
    r: &Value,
    key: &str,
    label: &str,
    what: &str,
    cmd: &str,
) -> Result<(), ReportError> {
    let Some(pairs) = r[key].as_array().filter(|a| !a.is_empty()) else {
        return Ok(());
    };
    let n_bins = pairs[0]["bins"].as_array().map_or(0, |b| b.len());
    let mut mids = Vec::new();
    let mut worst: Vec<[f64; 4]> = Vec::new();
    let methods = ["common", "pairwise", "common_floor", "common_beyond_floor"];
    for i in 0..n_bins {
        let bins: Vec<&Value> = pairs
            .iter()
            .filter_map(|p| p.pointer(&format!("/bins/{i}")))
            .filter(|b| num(b, "/points") > 0.0)
            .collect();
        let Some(b0) = bins.first() else { continue };
        mids.push(0.5 * (num(b0, "/depth_m/0") + num(b0, "/depth_m/1")));
        let mut w = [f64::NAN; 4];
        for (k, m) in methods.iter().enumerate() {
            w[k] = bins
                .iter()
                .map(|b| num(b, &format!("/{m}/p99")))
                .fold(f64::NAN, f64::max);
        }
        worst.push(w);
    }
    if mids.is_empty() {
        return Ok(());
    }
    let names = [
        "common rectification",
        "pairwise rectification",
        "floor the calibrated centres predict",
        "common beyond the floor",
    ];
    let series: Vec<plot::Series> = (0..4)
        .map(|k| plot::Series {
            label: names[k].into(),
            points: mids.iter().zip(&worst).map(|(&x, w)| (x, w[k])).collect(),
            color: [plot::BLUE_C, plot::GREEN_C, plot::GREY_C, plot::ORANGE_C][k],
            markers: true,
        })
        .collect();
    let goal = num(r, "/goal_px/p99");
    let svg = plot::line_chart(&plot::LineChart {
        title: format!("vertical disparity by depth, {label} (worst pair, p99)"),
        x_label: "depth, m (bin centre)".into(),
        y_label: "px".into(),
        series,
        log_y: true,
        hlines: if goal.is_finite() {
            vec![(goal, format!("goal p99 {goal} px"))]
        } else {
            vec![]
        },
        size: (640, 360),
    })?;
    let mut numbers = Vec::new();
    for (x, w) in mids.iter().zip(&worst) {
        numbers.push((
            format!("{} m", fmt(*x, 2)),
            format!(
                "common {} | pairwise {} | floor {} | beyond floor {} px",
                fmt(w[0], 4),
                fmt(w[1], 4),
                fmt(w[2], 4),
                fmt(w[3], 4)
            ),
        ));
    }
    page.figure(Figure {
        id: format!("rectify-depth-{key}"),
        title: format!("Residual vertical disparity by depth ({label})"),
        content: Content::Plot(svg),
        caption: format!(
            "For {what}: the worst adjacent pair's 99th percentile of |Δv| after the common \
             rectification, after a rectification of that pair alone, and the part of the \
             common figure that the cameras' off-plane centres make unavoidable."
        ),
        sources: vec![rel(st, "rectification.json")],
        command: cmd.to_string(),
        numbers,
    });
    Ok(())
}

fn pairs_table(page: &mut Page, r: &Value) {
    let rows: Vec<Vec<String>> = r["pairs"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|p| {
            let q = |k: &str| {
                format!(
                    "{} / {}",
                    fmt(num(p, &format!("/{k}/median")), 4),
                    fmt(num(p, &format!("/{k}/p99")), 4)
                )
            };
            vec![
                format!("{}–{}", text(p, "/a"), text(p, "/b")),
                text(p, "/kind"),
                q("vertical_disparity_px"),
                q("pairwise_vertical_disparity_px"),
                q("common_floor_px"),
                text(p, "/points"),
                text(p, "/source"),
            ]
        })
        .collect();
    if rows.is_empty() {
        return;
    }
    page.table(
        "rectify-pairs",
        "adjacent pairs: vertical disparity across the baseline (median / p99 px)",
        &[
            "pair", "kind", "common", "pairwise", "floor", "points", "from",
        ],
        &rows,
    );
}

fn heldout_table(page: &mut Page, st: &Stage, h: &Value) {
    let mut rows = Vec::new();
    for (label, v) in h.as_object().into_iter().flatten() {
        for p in v.as_array().into_iter().flatten() {
            rows.push(vec![
                label.clone(),
                format!("{}–{}", text(p, "/a"), text(p, "/b")),
                format!(
                    "{} / {}",
                    fmt(num(p, "/vertical_disparity_px/median"), 4),
                    fmt(num(p, "/vertical_disparity_px/p99"), 4)
                ),
                format!(
                    "{} / {}",
                    fmt(num(p, "/true_models_px/median"), 4),
                    fmt(num(p, "/true_models_px/p99"), 4)
                ),
            ]);
        }
    }
    page.table(
        "rectify-heldout",
        &format!(
            "{}: calibrated against true models on simulated held-out points (median / p99 px; written by `parallax demo`)",
            rel(st, "heldout_disparity.json")
        ),
        &["points", "pair", "calibrated", "true models"],
        &rows,
    );
}
