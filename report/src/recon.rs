//! The reconstruction section: the PSNR-vs-time curve (`metrics.json` → `psnr_curve`), held-out
//! views beside their renders and depth, object removal before/after with the mask outline,
//! the surface mesh preview, and the metrics.

use std::path::Path;

use serde_json::Value;

use crate::html::{Content, Figure, Page};
use crate::img::{self, Rgb};
use crate::plot;
use crate::{fmt, num, read_json, rel, text, ReportError, Stage};

/// Held-out views shown at most (the first by name).
pub const MAX_VIEWS: usize = 6;
/// Views are shown at least this wide (small training views are enlarged, nearest pixel).
const VIEW_MIN_W: u32 = 224;
/// And at most this wide.
const VIEW_MAX_W: u32 = 320;
/// Mask outline colour: magenta reads on the room's greys and browns.
const OUTLINE_RGB: [u8; 3] = [255, 0, 200];
/// Depth PNGs are millimetres.
const DEPTH_PNG_M_PER_UNIT: f32 = 1e-3;

fn show(im: &Rgb) -> Rgb {
    if im.width < VIEW_MIN_W && im.width > 0 {
        let k = VIEW_MIN_W.div_ceil(im.width);
        im.resize(im.width * k, im.height * k)
    } else {
        im.fit_width(VIEW_MAX_W)
    }
}

fn png(im: &Rgb, alt: &str) -> Result<Content, ReportError> {
    Ok(Content::Png {
        png: show(im).to_png()?,
        alt: alt.into(),
    })
}

/// Names of the rendered views: `renders/<name>.png` without the `_depth`/`_opacity` ones.
/// Render names under `dir`: `NAME.png`, and `SUB/NAME.png` one folder down (views of a
/// recording are named `<camera>/<frameset>`); depth and opacity companions left out.
fn render_names(dir: &Path) -> Vec<String> {
    let list = |d: &Path| -> Vec<(String, bool)> {
        let Ok(rd) = std::fs::read_dir(d) else {
            return Vec::new();
        };
        rd.filter_map(|e| e.ok())
            .filter_map(|e| {
                let is_dir = e.file_type().is_ok_and(|t| t.is_dir());
                e.file_name().to_str().map(|n| (n.to_string(), is_dir))
            })
            .collect()
    };
    let png_name = |n: &str| {
        n.strip_suffix(".png")
            .filter(|n| !n.ends_with("_depth") && !n.ends_with("_opacity"))
            .map(str::to_string)
    };
    let mut names = Vec::new();
    for (n, is_dir) in list(dir) {
        if is_dir {
            for (m, sub_dir) in list(&dir.join(&n)) {
                if let (false, Some(m)) = (sub_dir, png_name(&m)) {
                    names.push(format!("{n}/{m}"));
                }
            }
        } else if let Some(n) = png_name(&n) {
            names.push(n);
        }
    }
    names.sort();
    names
}

fn with_outline(mut im: Rgb, mask: Option<&img::Plane>) -> Rgb {
    if let Some(m) = mask {
        im.outline(m, OUTLINE_RGB);
    }
    im
}

fn mask_of(dir: &Path, name: &str) -> Result<Option<img::Plane>, ReportError> {
    let p = dir.join("masks").join(format!("{name}.png"));
    if !p.is_file() {
        return Ok(None);
    }
    let m = img::load_plane(&p, 1.0 / 255.0)?;
    // load_plane marks 0 as no value; a mask's 0 is "outside".
    Ok(Some(img::Plane {
        data: m
            .data
            .into_iter()
            .map(|v| if v.is_finite() { v } else { 0.0 })
            .collect(),
        ..m
    }))
}

/// Removal scores written beside a reconstruction after it ran (`parallax demo` scores a
/// recording's reconstruction against the simulator's truth into it).
pub const TRUTH_SCORE_FILE: &str = "truth_score.json";

/// Adds the reconstruction section of `st`.
pub fn section(page: &mut Page, st: &Stage, _all: &[Stage]) -> Result<(), ReportError> {
    let mut m = read_json(&st.dir.join("metrics.json"))?;
    // A dataset without truth (a recording) leaves `removal` null; whoever holds the truth may
    // score the run afterwards into TRUTH_SCORE_FILE, in the same shape.
    if m.get("removal").is_some_and(Value::is_null) {
        let scored = st.dir.join(TRUTH_SCORE_FILE);
        if scored.is_file() {
            let t = read_json(&scored)?;
            for k in ["removal", "inpaint_only"] {
                if let (Some(v), Some(o)) = (t.get(k), m.as_object_mut()) {
                    o.insert(k.to_string(), v.clone());
                }
            }
        }
    }
    let removal = m.get("removal").is_some() || m.get("removal_box").is_some();
    let calib = text(&m, "/cameras/calibration_dir");
    let cmd = crate::command_or(&m, || {
        format!(
            "parallax recon --dataset DATASET{}{} --steps {} --out {}",
            if calib.is_empty() {
                String::new()
            } else {
                format!(" --calibration {calib}")
            },
            if removal { " --remove" } else { "" },
            text(&m, "/steps"),
            st.dir.display()
        )
    });
    let mut summary = format!(
        "{} steps in {} s on the {} renderer",
        text(&m, "/steps"),
        fmt(num(&m, "/train_secs"), 1),
        text(&m, "/renderer")
    );
    if num(&m, "/heldout_psnr_db").is_finite() {
        summary += &format!(
            "; held-out PSNR {} dB, SSIM {}",
            fmt(num(&m, "/heldout_psnr_db"), 2),
            fmt(num(&m, "/heldout_ssim"), 3)
        );
    }
    if removal {
        summary += &format!(
            "; object removal ({}, {}): PSNR in the mask {} dB vs {} dB inpainting alone",
            text(&m, "/mode"),
            text(&m, "/inpainter"),
            fmt(num(&m, "/removal/psnr_masked_db"), 2),
            fmt(num(&m, "/inpaint_only/psnr_masked_db"), 2)
        );
    }
    page.section("Reconstruction", &st.rel, &summary);
    psnr_curve(page, st, &m, removal, &cmd)?;
    views(page, st, &m, removal, &cmd)?;
    if removal {
        removal_table(page, &m);
        inpainted(page, st, &cmd)?;
    }
    let mesh = st.dir.join("mesh.png");
    if mesh.is_file() {
        let im = img::load_rgb(&mesh)?;
        page.figure(Figure {
            id: "recon-mesh".into(),
            title: "Surface mesh".into(),
            content: png(&im, "mesh preview")?,
            caption: "The extracted surface (mesh.ply / mesh.obj beside it).".into(),
            sources: vec![rel(st, "mesh.png")],
            command: cmd.clone(),
            numbers: vec![],
        });
    }
    Ok(())
}

fn psnr_curve(
    page: &mut Page,
    st: &Stage,
    m: &Value,
    removal: bool,
    cmd: &str,
) -> Result<(), ReportError> {
    let Some(log) = m["psnr_curve"].as_array().filter(|l| !l.is_empty()) else {
        page.note(
            &format!(
                "{}: no `psnr_curve` (a run from before removal runs logged one, or no held-out views): no PSNR-vs-time curve",
                rel(st, "metrics.json")
            ),
            false,
        );
        return Ok(());
    };
    let pts: Vec<(f64, f64)> = log
        .iter()
        .map(|e| (num(e, "/t_s"), num(e, "/psnr")))
        .collect();
    let masked: Vec<(f64, f64)> = log
        .iter()
        .map(|e| (num(e, "/t_s"), num(e, "/psnr_masked")))
        .filter(|p| p.1.is_finite())
        .collect();
    let mut series = vec![plot::Series {
        label: if removal {
            "outside the masks, against the captured views".into()
        } else {
            "mean over the held-out views".into()
        },
        points: pts.clone(),
        color: plot::BLUE_C,
        markers: true,
    }];
    if !masked.is_empty() {
        series.push(plot::Series {
            label: "inside the masks, against the object-free truth".into(),
            points: masked,
            color: plot::ORANGE_C,
            markers: true,
        });
    }
    let svg = plot::line_chart(&plot::LineChart {
        title: if removal {
            "removal run: held-out PSNR while training".into()
        } else {
            "held-out PSNR while training".into()
        },
        x_label: "training time, s".into(),
        y_label: "PSNR dB".into(),
        series,
        log_y: false,
        hlines: vec![],
        size: (620, 340),
    })?;
    let numbers = log
        .iter()
        .map(|e| {
            (
                format!("step {}", text(e, "/step")),
                format!(
                    "{} s: {} dB{}",
                    fmt(num(e, "/t_s"), 2),
                    fmt(num(e, "/psnr"), 2),
                    if num(e, "/psnr_masked").is_finite() {
                        format!(", in the masks {} dB", fmt(num(e, "/psnr_masked"), 2))
                    } else {
                        String::new()
                    }
                ),
            )
        })
        .collect();
    page.figure(Figure {
        id: "recon-psnr-curve".into(),
        title: "PSNR against training time".into(),
        content: Content::Plot(svg),
        caption: if removal {
            "Object removal: mean PSNR of the held-out renders outside the object masks (what \
             the field reconstructs) and, where the dataset has the object-free truth, inside \
             them, evaluated during training, selection rounds included (evaluation time not \
             counted)."
                .into()
        } else {
            "Mean PSNR of the renders of the held-out views, evaluated during training (the \
             evaluation time is not counted)."
                .into()
        },
        sources: vec![rel(st, "metrics.json")],
        command: cmd.to_string(),
        numbers,
    });
    Ok(())
}

fn views(
    page: &mut Page,
    st: &Stage,
    m: &Value,
    removal: bool,
    cmd: &str,
) -> Result<(), ReportError> {
    let names = render_names(&st.dir.join("renders"));
    if names.is_empty() {
        page.note(&format!("{}: no renders", rel(st, "renders/")), false);
        return Ok(());
    }
    let mut items = Vec::new();
    for name in names.iter().take(MAX_VIEWS) {
        let mask = if removal {
            mask_of(&st.dir, name)?
        } else {
            None
        };
        let gt = st.dir.join("heldout").join(format!("{name}.png"));
        if gt.is_file() {
            let im = with_outline(img::load_rgb(&gt)?, mask.as_ref());
            let label = if removal {
                format!("{name}: captured (before), mask outlined")
            } else {
                format!("{name}: captured")
            };
            items.push((label.clone(), png(&im, &label)?));
        }
        let r = img::load_rgb(&st.dir.join("renders").join(format!("{name}.png")))?;
        let label = if removal {
            format!("{name}: render after removal")
        } else {
            format!("{name}: render")
        };
        items.push((label.clone(), png(&with_outline(r, mask.as_ref()), &label)?));
        let dp = st.dir.join("renders").join(format!("{name}_depth.png"));
        if dp.is_file() {
            let d = img::load_plane(&dp, DEPTH_PNG_M_PER_UNIT)?;
            let (lo, hi) = d.robust_range().unwrap_or((0.0, 1.0));
            let label = format!("{name}: depth {lo:.2}–{hi:.2} m (blue near, red far)");
            items.push((label.clone(), png(&d.colorize(lo, hi), &label)?));
        }
    }
    let mut numbers = vec![(
        "views".into(),
        format!(
            "{} of {} held-out views shown",
            names.len().min(MAX_VIEWS),
            names.len()
        ),
    )];
    for (k, label) in [
        ("/heldout_psnr_db", "held-out PSNR dB"),
        ("/heldout_ssim", "held-out SSIM"),
        ("/removal/psnr_full_db", "removal: PSNR full image dB"),
        ("/removal/psnr_masked_db", "removal: PSNR in the mask dB"),
        ("/removal/ssim_masked", "removal: SSIM in the mask"),
    ] {
        let v = num(m, k);
        if v.is_finite() {
            numbers.push((label.into(), fmt(v, 3)));
        }
    }
    let mut sources = vec![rel(st, "renders/"), rel(st, "metrics.json")];
    if st.dir.join("heldout").is_dir() {
        sources.push(rel(st, "heldout/"));
    }
    if removal {
        sources.push(rel(st, "masks/"));
    }
    page.figure(Figure {
        id: if removal {
            "recon-removal".into()
        } else {
            "recon-views".into()
        },
        title: if removal {
            "Object removal: held-out views before and after".into()
        } else {
            "Held-out views beside their renders".into()
        },
        content: Content::Row(items),
        caption: if removal {
            "Each held-out view as captured (with the object), the field's render after removal \
             and its depth; magenta: the object mask."
                .into()
        } else {
            "Each held-out view as captured, the field's render from its camera, and the \
             rendered depth."
                .into()
        },
        sources,
        command: cmd.to_string(),
        numbers,
    });
    Ok(())
}

fn removal_table(page: &mut Page, m: &Value) {
    let keys = [
        ("psnr_masked_db", "PSNR in mask dB"),
        ("psnr_full_db", "PSNR full dB"),
        ("ssim_masked", "SSIM in mask"),
        ("ssim_full", "SSIM full"),
        ("depth_l1_masked_m", "depth L1 in mask m"),
        ("depth_l1_full_m", "depth L1 full m"),
        ("views", "views"),
    ];
    let row = |k: &str, label: &str| -> Vec<String> {
        std::iter::once(label.to_string())
            .chain(
                keys.iter()
                    .map(|(q, _)| fmt(num(m, &format!("/{k}/{q}")), 3)),
            )
            .collect()
    };
    let head: Vec<&str> = std::iter::once("method")
        .chain(keys.iter().map(|k| k.1))
        .collect();
    page.table(
        "recon-removal-metrics",
        "object removal scored against the object-free truth",
        &head,
        &[
            row("removal", "radiance field with view selection"),
            row("inpaint_only", "inpainting each view alone"),
        ],
    );
}

fn inpainted(page: &mut Page, st: &Stage, cmd: &str) -> Result<(), ReportError> {
    let names = render_names(&st.dir.join("inpainted"));
    if names.is_empty() {
        return Ok(());
    }
    let mut items = Vec::new();
    for name in names.iter().take(MAX_VIEWS) {
        let im = img::load_rgb(&st.dir.join("inpainted").join(format!("{name}.png")))?;
        let mask = mask_of(&st.dir, name)?;
        let label = format!("{name}: inpainted, mask outlined");
        items.push((
            label.clone(),
            png(&with_outline(im, mask.as_ref()), &label)?,
        ));
    }
    page.figure(Figure {
        id: "recon-inpainted".into(),
        title: "Inpainted training views".into(),
        content: Content::Row(items),
        caption: "What the 2-D inpainter put inside each training view's mask before the field \
                  was trained on it."
            .into(),
        sources: vec![rel(st, "inpainted/"), rel(st, "masks/")],
        command: cmd.to_string(),
        numbers: vec![(
            "views".into(),
            format!("{} of {} shown", names.len().min(MAX_VIEWS), names.len()),
        )],
    });
    Ok(())
}
