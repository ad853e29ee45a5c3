//! The light-field section: each view's disparity map (`disparity-<id>.pfm`), and a rendered
//! view when `lightfield render` wrote one into the same folder.

use crate::html::{Content, Figure, Page};
use crate::img;
use crate::{fmt, num, read_json, rel, text, ReportError, Stage};

/// Disparity maps shown at most.
const MAX_MAPS: usize = 8;
/// Width of each map, px.
const MAP_W: u32 = 300;

/// Adds the light-field section of `st`.
pub fn section(page: &mut Page, st: &Stage, _all: &[Stage]) -> Result<(), ReportError> {
    let lf = read_json(&st.dir.join("lightfield.json"))?;
    let cmd = crate::command_or(&lf, || {
        format!(
            "parallax lightfield disparity --rectified RECTIFIED_DIR --out {} --method {}{}",
            st.dir.display(),
            text(&lf, "/method"),
            if lf["refined"].as_bool() == Some(false) {
                " --no-refine"
            } else {
                ""
            }
        )
    });
    let views = lf["views"].as_array().cloned().unwrap_or_default();
    page.section(
        "Light field",
        &st.rel,
        &format!(
            "{} views, frame {}, f = {} px, pitch {} m, disparity range {}",
            views.len(),
            text(&lf, "/frame"),
            fmt(num(&lf, "/f_px"), 1),
            fmt(num(&lf, "/pitch_m"), 4),
            text(&lf, "/disparity_range")
        ),
    );
    let mut items = Vec::new();
    let mut numbers = Vec::new();
    let mut sources = vec![rel(st, "lightfield.json")];
    for v in views.iter().take(MAX_MAPS) {
        // `views` holds (id, centre) pairs.
        let id = v.get(0).map(|x| x.to_string()).unwrap_or_default();
        let p = st.dir.join(format!("disparity-{id}.pfm"));
        if !p.is_file() {
            continue;
        }
        let d = img::load_pfm(&p)?;
        let valid = d.data.iter().filter(|x| x.is_finite()).count();
        let (lo, hi) = d.robust_range().unwrap_or((0.0, 1.0));
        let label = format!("camera {id}: disparity {lo:.2}–{hi:.2} px");
        items.push((
            label.clone(),
            Content::Png {
                png: d.colorize(lo, hi).fit_width(MAP_W).to_png()?,
                alt: label,
            },
        ));
        numbers.push((
            format!("camera {id}"),
            format!(
                "{}×{}, {:.1} % with a value, p2–p98 {lo:.3}–{hi:.3} px",
                d.width,
                d.height,
                100.0 * valid as f64 / d.data.len().max(1) as f64
            ),
        ));
        sources.push(rel(st, &format!("disparity-{id}.pfm")));
    }
    if !items.is_empty() {
        page.figure(Figure {
            id: "lightfield-disparity".into(),
            title: "Disparity per view".into(),
            content: Content::Row(items),
            caption:
                "Disparity between adjacent views (px per unit baseline), blue small (far) to \
                      red large (near); dark grey: no match."
                    .into(),
            sources,
            command: cmd.clone(),
            numbers,
        });
    }
    let view = st.dir.join("view.png");
    if view.is_file() {
        let im = img::load_rgb(&view)?;
        let render = st.dir.join("render.json");
        let r = if render.is_file() {
            read_json(&render)?
        } else {
            serde_json::Value::Null
        };
        let numbers = r
            .as_object()
            .into_iter()
            .flatten()
            .filter(|(k, v)| !v.is_array() && !v.is_object() && *k != "command")
            .map(|(k, v)| (k.clone(), v.to_string()))
            .collect();
        let render_cmd = crate::command_or(&r, || {
            format!(
                "parallax lightfield render --rectified RECTIFIED_DIR --view ID --out {}",
                st.dir.display()
            )
        });
        page.figure(Figure {
            id: "lightfield-render".into(),
            title: "Rendered view".into(),
            content: Content::Png {
                png: im.fit_width(640).to_png()?,
                alt: "rendered view".into(),
            },
            caption: "A view synthesised from the disparity maps (DIBR).".into(),
            sources: vec![rel(st, "view.png"), rel(st, "render.json")],
            command: render_cmd,
            numbers,
        });
    }
    // The stage's held-out camera (`parallax demo`, `run_rectified_stage`): rendered from the
    // others, scored against its own image.
    let held = st.dir.join("held-out.png");
    if held.is_file() && lf["held_out"].is_object() {
        let h = &lf["held_out"];
        let im = img::load_rgb(&held)?;
        page.figure(Figure {
            id: "lightfield-held-out".into(),
            title: format!(
                "Camera {} rendered from the others",
                text(&lf, "/held_out/view")
            ),
            content: Content::Png {
                png: im.fit_width(640).to_png()?,
                alt: "held-out camera rendered from the other views".into(),
            },
            caption: "The held-out camera's view synthesised by DIBR from the other cameras, \
                      their disparity estimated without it; scored against its own rectified \
                      image, beside one fronto-parallel plane (every source warped at its \
                      median disparity)."
                .into(),
            sources: vec![rel(st, "held-out.png"), rel(st, "lightfield.json")],
            command: cmd.clone(),
            numbers: vec![
                ("PSNR dB".into(), fmt(num(h, "/psnr_db"), 2)),
                ("one plane, PSNR dB".into(), fmt(num(h, "/flat_psnr_db"), 2)),
                ("holes %".into(), fmt(num(h, "/holes_percent"), 2)),
                ("render ms".into(), fmt(num(h, "/render_ms"), 1)),
                ("pixels scored".into(), text(h, "/eval_pixels")),
            ],
        });
    }
    Ok(())
}
