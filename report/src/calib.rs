//! The calibration section: per camera the residual vector field and the residual, coverage
//! and projection-uncertainty maps; the model-selection table with its evidence; camera poses
//! in 3-D against the nominal ones and their tolerances; outliers and excluded views.
//!
//! Reads `calibration.json` (always there), and when `parallax calibrate --session` wrote them,
//! `report/report.json` (detection, excluded views) and `report/residuals.json` (every corner's
//! residual).

use std::collections::BTreeMap;

use glam::DVec3;
use parallax_core::Rt;
use serde_json::Value;

use crate::html::{Content, Figure, Page};
use crate::plot::{self, Arrow, HeatMap};
use crate::{fmt, num, read_json, rel, text, ReportError, Stage, StageKind};

/// Arrows drawn per camera at most (every k-th corner beyond it): a vector field of more
/// arrows is a solid patch in a 400-px figure, and each arrow costs ~100 bytes of SVG.
pub const MAX_ARROWS: usize = 1500;
/// The arrow of the 95th-percentile residual is drawn this fraction of the image width long.
const ARROW_P95_FRAC_OF_WIDTH: f64 = 0.04;
/// Worst views listed by their RMS in the outlier table.
const WORST_VIEWS_LISTED: usize = 8;
/// Width of each per-camera map, px.
const MAP_W: u32 = 380;

struct CamData {
    id: i64,
    w: f64,
    h: f64,
    inliers: Vec<[f64; 4]>,
    outliers: Vec<[f64; 4]>,
    views: Vec<[f64; 3]>,
}

fn residuals(st: &Stage) -> Result<Option<Vec<CamData>>, ReportError> {
    let p = st.dir.join("report").join("residuals.json");
    if !p.is_file() {
        return Ok(None);
    }
    let v = read_json(&p)?;
    let bad = |what: String| ReportError::Format {
        path: p.clone(),
        what,
    };
    let rows = |c: &Value, key: &str, n: usize| -> Result<Vec<Vec<f64>>, ReportError> {
        c[key]
            .as_array()
            .ok_or_else(|| bad(format!("camera {}: no `{key}` array", c["id"])))?
            .iter()
            .map(|r| {
                let a: Vec<f64> = r
                    .as_array()
                    .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
                    .unwrap_or_default();
                if a.len() == n {
                    Ok(a)
                } else {
                    Err(bad(format!(
                        "camera {}: `{key}` row {r} is not {n} numbers",
                        c["id"]
                    )))
                }
            })
            .collect()
    };
    let mut out = Vec::new();
    for c in v["cameras"].as_array().into_iter().flatten() {
        let four = |r: Vec<f64>| [r[0], r[1], r[2], r[3]];
        out.push(CamData {
            id: c["id"]
                .as_i64()
                .ok_or_else(|| bad("a camera without an integer `id`".into()))?,
            w: num(c, "/image_width"),
            h: num(c, "/image_height"),
            inliers: rows(c, "inliers", 4)?.into_iter().map(four).collect(),
            outliers: rows(c, "outliers", 4)?.into_iter().map(four).collect(),
            views: rows(c, "views", 3)?
                .into_iter()
                .map(|r| [r[0], r[1], r[2]])
                .collect(),
        });
    }
    Ok(Some(out))
}

/// RMS residual per coordinate on the uncertainty grid (the binning of
/// `parallax_calib::report::residual_grid`).
fn residual_grid(d: &CamData, gw: usize, gh: usize) -> Vec<Vec<Option<f64>>> {
    let du = (d.w - 1.0) / (gw - 1) as f64;
    let dv = (d.h - 1.0) / (gh - 1) as f64;
    let mut s2 = vec![vec![0.0; gw]; gh];
    let mut n = vec![vec![0usize; gw]; gh];
    for r in &d.inliers {
        let i = ((r[0] / du).round().max(0.0) as usize).min(gw - 1);
        let j = ((r[1] / dv).round().max(0.0) as usize).min(gh - 1);
        s2[j][i] += r[2] * r[2] + r[3] * r[3];
        n[j][i] += 1;
    }
    s2.iter()
        .zip(&n)
        .map(|(sr, nr)| {
            sr.iter()
                .zip(nr)
                .map(|(&s, &k)| (k > 0).then(|| (s / (2 * k) as f64).sqrt()))
                .collect()
        })
        .collect()
}

fn grid_of(v: &Value, key: &str) -> Option<Vec<Vec<Option<f64>>>> {
    let rows = v.get(key)?.as_array()?;
    let g: Vec<Vec<Option<f64>>> = rows
        .iter()
        .map(|r| {
            r.as_array()
                .map(|a| a.iter().map(Value::as_f64).collect())
                .unwrap_or_default()
        })
        .collect();
    let w = g.first()?.len();
    (w >= 2 && g.len() >= 2 && g.iter().all(|r| r.len() == w)).then_some(g)
}

fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn command(st: &Stage, rep: Option<&Value>, all: &[Stage]) -> String {
    let session = rep
        .and_then(|r| r.pointer("/recording/session_id"))
        .and_then(Value::as_str)
        .and_then(|id| {
            all.iter().find(|s| {
                s.kind == StageKind::Recording
                    && read_json(&s.dir.join("manifest.json"))
                        .is_ok_and(|m| m["session_id"].as_str() == Some(id))
            })
        })
        .map_or("SESSION_DIR".to_string(), |s| s.dir.display().to_string());
    if rep.is_some() {
        format!(
            "parallax calibrate --session {session} --target TARGET.toml [--rig RIG.toml] --out {}",
            st.dir.display()
        )
    } else {
        format!(
            "parallax calibrate --observations DATASET.json --out {}",
            st.dir.display()
        )
    }
}

/// Adds the calibration section of `st`.
pub fn section(page: &mut Page, st: &Stage, all: &[Stage]) -> Result<(), ReportError> {
    let cal = read_json(&st.dir.join("calibration.json"))?;
    let rep_path = st.dir.join("report").join("report.json");
    let rep = if rep_path.is_file() {
        Some(read_json(&rep_path)?)
    } else {
        None
    };
    let res = residuals(st)?;
    let cmd = crate::command_or(&cal, || command(st, rep.as_ref(), all));
    let cams = cal["cameras"].as_array().cloned().unwrap_or_default();
    page.section(
        "Calibration",
        &st.rel,
        &format!(
            "{} cameras, {} chosen, residual RMS {} px, noise σ {} px, {} outliers rejected, {} s",
            cams.len(),
            text(&cal, "/lensmodel"),
            fmt(num(&cal, "/rms_px"), 4),
            fmt(num(&cal, "/noise_sigma_px"), 4),
            text(&cal, "/n_outliers"),
            fmt(num(&cal, "/seconds"), 1)
        ),
    );
    for w in cal["warnings"].as_array().into_iter().flatten() {
        page.note(
            &format!("warning: {}", w.as_str().unwrap_or_default()),
            true,
        );
    }
    camera_table(page, &cal, rep.as_ref());
    page.heading("Residuals, coverage and projection uncertainty per camera");
    if res.is_none() {
        page.note(
            &format!(
                "{} is absent (written by `parallax calibrate --session`): no vector fields; \
                 residual maps from the PNGs in report/ where present",
                rel(st, "report/residuals.json")
            ),
            false,
        );
    }
    for c in &cams {
        camera_maps(page, st, c, res.as_ref(), rep.as_ref(), &cmd)?;
    }
    page.heading("Lens-model selection");
    selection(page, st, &cal, &cmd)?;
    page.heading("Camera poses");
    poses(page, st, &cams, &cmd)?;
    page.heading("Outliers and excluded views");
    outliers(page, &cal, rep.as_ref(), res.as_ref());
    Ok(())
}

fn camera_table(page: &mut Page, cal: &Value, rep: Option<&Value>) {
    let det: BTreeMap<i64, (String, String)> = rep
        .and_then(|r| r["detection"].as_array())
        .into_iter()
        .flatten()
        .filter_map(|d| {
            Some((
                d["id"].as_i64()?,
                (text(d, "/images"), text(d, "/detected")),
            ))
        })
        .collect();
    let rows: Vec<Vec<String>> = cal["cameras"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|c| {
            let id = c["id"].as_i64().unwrap_or(-1);
            let (imgs, dets) = det.get(&id).cloned().unwrap_or_default();
            let tol = match c.pointer("/tolerance_check/within_tolerance") {
                Some(Value::Bool(true)) => "✓ within".to_string(),
                Some(Value::Bool(false)) => "✗ outside".to_string(),
                _ => "–".to_string(),
            };
            vec![
                id.to_string(),
                text(c, "/lensmodel")
                    .trim_start_matches("LENSMODEL_")
                    .to_string(),
                format!(
                    "{} / {}",
                    fmt(num(c, "/intrinsics/0"), 2),
                    fmt(num(c, "/intrinsics/1"), 2)
                ),
                format!(
                    "{} / {}",
                    fmt(num(c, "/intrinsics/2"), 2),
                    fmt(num(c, "/intrinsics/3"), 2)
                ),
                fmt(num(c, "/rms_px"), 4),
                text(c, "/n_corners"),
                text(c, "/n_outliers"),
                format!("{imgs} / {dets}"),
                fmt(num(c, "/uncertainty/sigma_center_px"), 4),
                fmt(num(c, "/uncertainty/sigma_worst_observed_px"), 4),
                fmt(num(c, "/uncertainty/sigma_worst_px"), 4),
                tol,
            ]
        })
        .collect();
    page.table(
        "calib-cameras",
        "per camera: the solved lens and how well the data pin it down",
        &[
            "camera",
            "model",
            "fx / fy px",
            "cx / cy px",
            "RMS px",
            "corners",
            "outliers",
            "images / detected",
            "σ centre px",
            "σ worst seen px",
            "σ worst px",
            "pose vs nominal",
        ],
        &rows,
    );
}

fn camera_maps(
    page: &mut Page,
    st: &Stage,
    c: &Value,
    res: Option<&Vec<CamData>>,
    rep: Option<&Value>,
    cmd: &str,
) -> Result<(), ReportError> {
    let id = c["id"].as_i64().unwrap_or(-1);
    let (w, h) = (num(c, "/image_width"), num(c, "/image_height"));
    if !(w >= 2.0 && h >= 2.0) {
        return Err(ReportError::Format {
            path: st.dir.join("calibration.json"),
            what: format!("camera {id}: image_width/image_height missing"),
        });
    }
    let unc = c.get("uncertainty").filter(|u| !u.is_null());
    let mut items = Vec::new();
    let mut numbers = vec![
        (
            "RMS".to_string(),
            format!("{} px", fmt(num(c, "/rms_px"), 4)),
        ),
        (
            "corners / outliers".to_string(),
            format!("{} / {}", text(c, "/n_corners"), text(c, "/n_outliers")),
        ),
    ];
    let mut sources = vec![rel(st, "calibration.json")];
    let data = res.and_then(|r| r.iter().find(|d| d.id == id));
    if let Some(d) = data {
        sources.push(rel(st, "report/residuals.json"));
        let mags: Vec<f64> = d.inliers.iter().map(|r| r[2].hypot(r[3])).collect();
        let p95 = percentile(mags.clone(), 0.95);
        let scale = if p95 > 0.0 {
            ARROW_P95_FRAC_OF_WIDTH * w / p95
        } else {
            1.0
        };
        let stride = d.inliers.len().div_ceil(MAX_ARROWS).max(1);
        let arrows: Vec<Arrow> = d
            .inliers
            .iter()
            .step_by(stride)
            .map(|r| Arrow {
                u: r[0],
                v: r[1],
                du: r[2],
                dv: r[3],
            })
            .collect();
        let outl: Vec<(f64, f64)> = d.outliers.iter().map(|r| (r[0], r[1])).collect();
        let svg = plot::vector_field(
            &format!(
                "camera {id}: residual vectors (×{})",
                plot::format_sig(scale)
            ),
            w,
            h,
            &arrows,
            &outl,
            scale,
            percentile(mags, 0.99),
            MAP_W,
        )?;
        items.push((
            "residual vectors; red ×: rejected outliers".to_string(),
            Content::Plot(svg),
        ));
        numbers.push((
            "vectors".into(),
            format!(
                "{} of {} inlier corners drawn (every {stride}), scaled ×{} (p95 |r| = {} px → {:.0} % of the width); {} outliers",
                arrows.len(),
                d.inliers.len(),
                plot::format_sig(scale),
                fmt(p95, 4),
                100.0 * ARROW_P95_FRAC_OF_WIDTH,
                d.outliers.len()
            ),
        ));
    }
    let (gw, gh) = unc
        .map(|u| {
            (
                num(u, "/grid_width") as usize,
                num(u, "/grid_height") as usize,
            )
        })
        .filter(|g| g.0 >= 2 && g.1 >= 2)
        .unwrap_or((16, ((h / w * 16.0).round() as usize).max(2)));
    if let Some(d) = data {
        let g = residual_grid(d, gw, gh);
        let max = g.iter().flatten().flatten().copied().fold(0.0, f64::max);
        items.push((
            "residual RMS per cell".into(),
            Content::Plot(plot::heat_map(&HeatMap {
                title: &format!("camera {id}: residual RMS"),
                grid: &g,
                image_w: w,
                image_h: h,
                min: 0.0,
                max,
                unit: "px RMS per coordinate",
                width_px: MAP_W,
            })?),
        ));
        numbers.push(("residual map max".into(), format!("{} px", fmt(max, 4))));
    } else if let Some(png) = map_png(st, rep, id, "residual")? {
        items.push(png);
    }
    match unc {
        Some(u) => {
            if let Some(cov) = grid_of(u, "coverage") {
                let max = cov.iter().flatten().flatten().copied().fold(0.0, f64::max);
                let g: Vec<Vec<Option<f64>>> = cov
                    .iter()
                    .map(|r| r.iter().map(|v| v.filter(|&n| n > 0.0)).collect())
                    .collect();
                let covered = g.iter().flatten().filter(|v| v.is_some()).count();
                items.push((
                    "coverage: grey = no corner".into(),
                    Content::Plot(plot::heat_map(&HeatMap {
                        title: &format!("camera {id}: coverage"),
                        grid: &g,
                        image_w: w,
                        image_h: h,
                        min: 0.0,
                        max,
                        unit: "inlier corners per cell",
                        width_px: MAP_W,
                    })?),
                ));
                numbers.push((
                    "coverage".into(),
                    format!(
                        "{covered} of {} cells ({:.0} %) hold a corner",
                        gw * gh,
                        100.0 * covered as f64 / (gw * gh) as f64
                    ),
                ));
            }
            if let Some(sig) = grid_of(u, "sigma_px") {
                let hi = num(u, "/sigma_worst_observed_px");
                let max = if hi.is_finite() && hi > 0.0 {
                    hi
                } else {
                    sig.iter().flatten().flatten().copied().fold(0.0, f64::max)
                };
                items.push((
                    "projection σ at infinity; red beyond the worst observed".into(),
                    Content::Plot(plot::heat_map(&HeatMap {
                        title: &format!("camera {id}: projection uncertainty"),
                        grid: &sig,
                        image_w: w,
                        image_h: h,
                        min: 0.0,
                        max,
                        unit: "σ px (worst direction)",
                        width_px: MAP_W,
                    })?),
                ));
                numbers.push((
                    "σ centre / worst seen / median unseen / worst".into(),
                    format!(
                        "{} / {} / {} / {} px",
                        fmt(num(u, "/sigma_center_px"), 4),
                        fmt(num(u, "/sigma_worst_observed_px"), 4),
                        fmt(num(u, "/sigma_median_unobserved_px"), 4),
                        fmt(num(u, "/sigma_worst_px"), 4)
                    ),
                ));
            }
        }
        None => {
            for kind in ["coverage", "uncertainty"] {
                if let Some(png) = map_png(st, rep, id, kind)? {
                    items.push(png);
                }
            }
        }
    }
    page.figure(Figure {
        id: format!("calib-camera-{id}"),
        title: format!("Camera {id}"),
        content: Content::Row(items),
        caption: "Where the residuals sit in the image and which way they point, how much of \
                  the imager the board covered, and how uncertain the projection is there."
            .into(),
        sources,
        command: cmd.to_string(),
        numbers,
    });
    Ok(())
}

/// The PNG map `report/camera-<id>-<kind>.png` with its scale from report.json.
fn map_png(
    st: &Stage,
    rep: Option<&Value>,
    id: i64,
    kind: &str,
) -> Result<Option<(String, Content)>, ReportError> {
    let p = st
        .dir
        .join("report")
        .join(format!("camera-{id}-{kind}.png"));
    if !p.is_file() {
        return Ok(None);
    }
    let scale = rep
        .and_then(|r| r["cameras"].as_array())
        .into_iter()
        .flatten()
        .find(|c| c["id"].as_i64() == Some(id))
        .and_then(|c| c.pointer(&format!("/maps/{kind}")));
    let label = match scale {
        Some(s) => format!(
            "{kind}: blue {} → red {} {}",
            plot::format_sig(num(s, "/min")),
            plot::format_sig(num(s, "/max")),
            text(s, "/unit")
        ),
        None => kind.to_string(),
    };
    let im = crate::img::load_rgb(&p)?.fit_width(MAP_W);
    Ok(Some((
        label.clone(),
        Content::Png {
            png: im.to_png()?,
            alt: label,
        },
    )))
}

fn selection(page: &mut Page, st: &Stage, cal: &Value, cmd: &str) -> Result<(), ReportError> {
    let cands = cal
        .pointer("/selection/candidates")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    if cands.is_empty() {
        page.note(
            &format!(
                "the lens model was fixed ({}): no selection ran",
                text(cal, "/lensmodel")
            ),
            false,
        );
        return Ok(());
    }
    let rows: Vec<Vec<String>> = cands
        .iter()
        .map(|c| {
            let d = c.get("decision");
            let lr = d
                .and_then(|d| d["significance"].as_array())
                .and_then(|s| {
                    s.iter().max_by(|a, b| {
                        (num(a, "/chi2") / num(a, "/critical"))
                            .total_cmp(&(num(b, "/chi2") / num(b, "/critical")))
                    })
                })
                .map_or("–".into(), |t| {
                    format!(
                        "{} / {} vs {}",
                        plot::format_sig(num(t, "/chi2")),
                        plot::format_sig(num(t, "/critical")),
                        text(t, "/reference").trim_start_matches("LENSMODEL_")
                    )
                });
            let zmax = |k: &str| {
                c["projection"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|p| num(p, &format!("/{k}")))
                    .fold(f64::NAN, f64::max)
            };
            let supported = d
                .and_then(|d| d.pointer("/support/supported"))
                .and_then(Value::as_bool);
            let verdict = if c["chosen"].as_bool() == Some(true) {
                "✓ chosen".to_string()
            } else if supported == Some(false) {
                format!(
                    "not supported: {}",
                    text(d.unwrap_or(&Value::Null), "/support/reason")
                )
            } else if d.and_then(|d| d["acceptable"].as_bool()) == Some(false) {
                "worse (significant or projection differs)".to_string()
            } else {
                "richer rung not needed".to_string()
            };
            vec![
                text(c, "/lensmodel")
                    .trim_start_matches("LENSMODEL_")
                    .to_string(),
                text(c, "/n_params"),
                fmt(num(c, "/train_rms_px"), 4),
                fmt(num(c, "/heldout_rms_px"), 4),
                fmt(num(c, "/extrapolation_rms_px"), 4),
                format!(
                    "{} ± {}",
                    plot::format_sig(num(c, "/delta_mse_vs_best")),
                    plot::format_sig(num(c, "/delta_mse_se"))
                ),
                lr,
                format!(
                    "{} / {}",
                    fmt(zmax("z_worst_observed"), 1),
                    fmt(zmax("z_worst_unobserved"), 1)
                ),
                fmt(num(c, "/decision/support/intrinsics_condition"), 1),
                if c["within_noise"].as_bool() == Some(true) {
                    "yes"
                } else {
                    "no"
                }
                .into(),
                verdict,
            ]
        })
        .collect();
    page.table(
        "calib-selection",
        &format!(
            "model selection ({}, {} folds): the chosen rung is the simplest the data support \
             that no richer rung beats significantly and whose projection agrees with the richer ones",
            text(cal, "/selection/method"),
            text(cal, "/selection/folds")
        ),
        &[
            "model",
            "params",
            "train RMS px",
            "held-out RMS px",
            "extrapolation RMS px",
            "ΔMSE vs best ± se px²",
            "LR χ² / critical",
            "projection z seen / unseen",
            "intrinsics cond.",
            "CV within noise",
            "verdict",
        ],
        &rows,
    );
    let xs: Vec<f64> = cands.iter().map(|c| num(c, "/n_params")).collect();
    let series = |label: &str, key: &str, color| plot::Series {
        label: label.into(),
        points: xs
            .iter()
            .zip(&cands)
            .map(|(&x, c)| (x, num(c, key)))
            .collect(),
        color,
        markers: true,
    };
    let svg = plot::line_chart(&plot::LineChart {
        title: "evidence per rung".into(),
        x_label: "parameters per camera".into(),
        y_label: "RMS px".into(),
        series: vec![
            series("train", "/train_rms_px", plot::GREY_C),
            series(
                "cross-validated (held-out frames)",
                "/heldout_rms_px",
                plot::BLUE_C,
            ),
            series(
                "extrapolation (peripheral frames)",
                "/extrapolation_rms_px",
                plot::ORANGE_C,
            ),
        ],
        log_y: true,
        hlines: vec![(
            num(cal, "/noise_sigma_px"),
            "noise σ of the chosen fit".into(),
        )],
        size: (560, 340),
    })?;
    let chosen = cands
        .iter()
        .find(|c| c["chosen"].as_bool() == Some(true))
        .map_or(String::new(), |c| text(c, "/lensmodel"));
    page.figure(Figure {
        id: "calib-selection-evidence".into(),
        title: "Model-selection evidence".into(),
        content: Content::Plot(svg),
        caption: "Residual RMS of each rung of the ladder on the frames it was fitted to, on \
                  held-out frames and on the outermost frames; a rung that does not lower the \
                  held-out curve is not needed."
            .into(),
        sources: vec![rel(st, "calibration.json")],
        command: cmd.to_string(),
        numbers: vec![
            ("chosen".into(), chosen),
            (
                "noise σ".into(),
                format!("{} px", fmt(num(cal, "/noise_sigma_px"), 4)),
            ),
        ],
    });
    Ok(())
}

fn rt_of(c: &Value) -> Option<Rt> {
    let r = c.pointer("/rt_cam_from_rig/rodrigues")?.as_array()?;
    let t = c.pointer("/rt_cam_from_rig/translation")?.as_array()?;
    let g = |a: &Vec<Value>, k: usize| a.get(k).and_then(Value::as_f64);
    Some(Rt {
        r: [g(r, 0)?, g(r, 1)?, g(r, 2)?],
        t: [g(t, 0)?, g(t, 1)?, g(t, 2)?],
    })
}

fn poses(page: &mut Page, st: &Stage, cams: &[Value], cmd: &str) -> Result<(), ReportError> {
    let centres: Vec<Option<DVec3>> = cams
        .iter()
        .map(|c| rt_of(c).map(|rt| rt.inverse().transform(DVec3::ZERO)))
        .collect();
    let spread = plot::extent(centres.iter().flatten().map(|p| p.x))
        .zip(plot::extent(centres.iter().flatten().map(|p| p.y)))
        .map_or(0.0, |(x, y)| (x.1 - x.0).max(y.1 - y.0));
    // Frusta a third of the array's extent deep (at least 5 cm): visible, not overlapping.
    let depth = (spread / 3.0).max(0.05);
    let mut glyphs = Vec::new();
    for c in cams {
        let Some(rt) = rt_of(c) else { continue };
        let (fx, fy, cx, cy) = (
            num(c, "/intrinsics/0"),
            num(c, "/intrinsics/1"),
            num(c, "/intrinsics/2"),
            num(c, "/intrinsics/3"),
        );
        let (w, h) = (num(c, "/image_width"), num(c, "/image_height"));
        let rig_from_cam = rt.inverse();
        let corner = |u: f64, v: f64| {
            let p = rig_from_cam.transform(DVec3::new((u - cx) / fx, (v - cy) / fy, 1.0) * depth);
            [p.x, p.y, p.z]
        };
        let centre = rig_from_cam.transform(DVec3::ZERO);
        let tc = c.get("tolerance_check").filter(|t| !t.is_null());
        let nominal = tc.and_then(|t| {
            let e = t["centre_err_mm"].as_array()?;
            let g = |k: usize| e.get(k).and_then(Value::as_f64);
            Some([
                centre.x - g(0)? * 1e-3,
                centre.y - g(1)? * 1e-3,
                centre.z - g(2)? * 1e-3,
            ])
        });
        glyphs.push(plot::CameraGlyph {
            label: format!("{}", c["id"]),
            centre: [centre.x, centre.y, centre.z],
            corners: [
                corner(0.0, 0.0),
                corner(w, 0.0),
                corner(w, h),
                corner(0.0, h),
            ],
            nominal,
            within_tolerance: tc.and_then(|t| t["within_tolerance"].as_bool()),
        });
    }
    if glyphs.is_empty() {
        return Ok(());
    }
    let svg = plot::poses_3d("cameras in the rig frame (m)", &glyphs, (620, 480))?;
    let checks: Vec<&Value> = cams
        .iter()
        .filter_map(|c| c.get("tolerance_check").filter(|t| !t.is_null()))
        .collect();
    let mut items = vec![(
        "solved frusta (thick edge = image top); grey ×: nominal centre".to_string(),
        Content::Plot(svg),
    )];
    let mut numbers = Vec::new();
    if !checks.is_empty() {
        let labels: Vec<String> = cams
            .iter()
            .filter(|c| c.get("tolerance_check").is_some_and(|t| !t.is_null()))
            .map(|c| format!("{}", c["id"]))
            .collect();
        let ratio = |k: &str, tol: &str| -> Vec<f64> {
            checks
                .iter()
                .map(|t| num(t, &format!("/{k}")) / num(t, &format!("/{tol}")))
                .collect()
        };
        let svg = plot::bars(
            "pose error / tolerance",
            "fraction of the tolerance",
            &labels,
            &[
                (
                    "rotation".into(),
                    ratio("rot_angle_deg", "tolerance_rot_deg"),
                    plot::BLUE_C,
                ),
                (
                    "centre".into(),
                    ratio("centre_dist_mm", "tolerance_trans_mm"),
                    plot::ORANGE_C,
                ),
            ],
            Some((1.0, "tolerance")),
            (520, 320),
        )?;
        items.push((
            "solved vs nominal, in units of each camera's tolerance".into(),
            Content::Plot(svg),
        ));
        for (l, t) in labels.iter().zip(&checks) {
            numbers.push((
                format!("camera {l}"),
                format!(
                    "rotation {}° (tol {}°), centre {} mm (tol {} mm, {}) {}",
                    fmt(num(t, "/rot_angle_deg"), 3),
                    text(t, "/tolerance_rot_deg"),
                    fmt(num(t, "/centre_dist_mm"), 2),
                    text(t, "/tolerance_trans_mm"),
                    text(t, "/bound"),
                    if t["within_tolerance"].as_bool() == Some(true) {
                        "within"
                    } else {
                        "OUTSIDE"
                    }
                ),
            ));
        }
    } else {
        numbers.push(("nominal poses".into(), "none (no rig prior)".into()));
    }
    page.figure(Figure {
        id: "calib-poses".into(),
        title: "Camera poses against the rig's nominal poses".into(),
        content: Content::Row(items),
        caption: "Solved camera frusta in the rig frame, each camera's nominal centre, and the \
                  pose errors as fractions of the mechanical tolerance (a bar above 1 is a \
                  camera off its mount)."
            .into(),
        sources: vec![rel(st, "calibration.json")],
        command: cmd.to_string(),
        numbers,
    });
    Ok(())
}

fn outliers(page: &mut Page, cal: &Value, rep: Option<&Value>, res: Option<&Vec<CamData>>) {
    let mut rows: Vec<Vec<String>> = Vec::new();
    let excluded = rep
        .and_then(|r| r["excluded_views"].as_array())
        .cloned()
        .unwrap_or_default();
    for v in &excluded {
        rows.push(vec![
            text(v, "/camera"),
            text(v, "/frame"),
            "✗ excluded".into(),
            text(v, "/reason"),
        ]);
    }
    if rep.is_none() {
        for v in cal["dropped_views"].as_array().into_iter().flatten() {
            rows.push(vec![
                text(v, "/camera"),
                text(v, "/frame"),
                "✗ excluded".into(),
                "dropped by the solver: contradicts the other cameras of its frame".into(),
            ]);
        }
    }
    for (key, what) in [
        (
            "reseeded_views",
            "its board pose was re-seeded (the first seed disagreed)",
        ),
        (
            "protected_views",
            "kept whole although it disagrees (the only view of its frame, or its camera needs it)",
        ),
    ] {
        for v in cal[key].as_array().into_iter().flatten() {
            rows.push(vec![
                text(v, "/camera"),
                text(v, "/frame"),
                key.replace('_', " "),
                what.into(),
            ]);
        }
    }
    for c in cal["cameras"].as_array().into_iter().flatten() {
        let n = num(c, "/n_outliers");
        if n > 0.0 {
            rows.push(vec![
                text(c, "/id"),
                "all".into(),
                format!("{n} corners rejected"),
                "outlier rejection: residual beyond the noise-scaled threshold; drawn as red × in the vector field".into(),
            ]);
        }
    }
    if let Some(res) = res {
        let mut views: Vec<(i64, [f64; 3])> = res
            .iter()
            .flat_map(|d| d.views.iter().map(move |v| (d.id, *v)))
            .filter(|(_, v)| v[1].is_finite())
            .collect();
        let median = percentile(views.iter().map(|v| v.1[1]).collect(), 0.5);
        views.sort_by(|a, b| b.1[1].total_cmp(&a.1[1]));
        for (id, v) in views.iter().take(WORST_VIEWS_LISTED) {
            rows.push(vec![
                id.to_string(),
                format!("{}", v[0]),
                format!("RMS {} px", fmt(v[1], 4)),
                format!(
                    "among the {WORST_VIEWS_LISTED} worst kept views ({} inliers; median view {} px)",
                    v[2],
                    fmt(median, 4)
                ),
            ]);
        }
    }
    if let Some(r) = rep
        .and_then(|r| r.get("recording"))
        .filter(|r| !r.is_null())
    {
        rows.push(vec![
            "all".into(),
            "–".into(),
            "recording".into(),
            format!(
                "{} framesets, {} used; {} incomplete and {} with flagged frames skipped, {} frames unreadable",
                text(r, "/framesets"),
                text(r, "/framesets_used"),
                text(r, "/incomplete_framesets_skipped"),
                text(r, "/corrupt_frames_skipped"),
                text(r, "/unreadable_frames_skipped")
            ),
        ]);
    }
    if rows.is_empty() {
        page.note("no outliers, no excluded views", false);
        return;
    }
    page.table(
        "calib-outliers",
        "views and corners the calibration left out or treated specially, with the reason",
        &["camera", "frame", "what", "why"],
        &rows,
    );
}
