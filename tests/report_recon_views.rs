//! `parallax report` on a plain radiance-field run (no removal): a small
//! `parallax recon --dataset procedural`, then `parallax report` on its folder. The
//! Reconstruction section must show the held-out views beside their renders and depth
//! (`recon-views`: per view the captured image, the render and the colour-mapped depth, each
//! an inline PNG), the PSNR-vs-time curve of a plain run, and no removal figure; every plot is
//! also a PNG and an SVG file in `report-plots/` beside the page, linked from its figure. With
//! Chromium the page loads with no broken image and no error, and every linked plot file loads
//! as an image (skips without Chromium, required under PARALLAX_REQUIRE_TOOLS=1).

mod report_support;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Parser;
use report_support::{colours, decode_png, figure_html, inline_pngs};

/// The procedural views are this wide; the report enlarges views narrower than its minimum
/// display width by an integer factor (`recon::VIEW_MIN_W` = 224 px).
const VIEW_PX: u32 = 24;
const SHOWN_MIN_W: u32 = 224;
/// A colour-mapped depth of a trained field spans near and far: far more than a few colours.
/// (A field that learned nothing renders one flat depth, one colour.)
const MIN_DEPTH_COLOURS: usize = 8;

fn parallax(args: &[String]) -> Result<()> {
    let argv: Vec<String> = std::iter::once("parallax".to_string())
        .chain(args.iter().cloned())
        .collect();
    parallax::cli::run(parallax::cli::Cli::try_parse_from(argv)?)?;
    Ok(())
}

fn render_names(dir: &Path) -> Result<Vec<String>> {
    let mut v: Vec<String> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|n| n.strip_suffix(".png").map(str::to_string))
        .filter(|n| !n.ends_with("_depth") && !n.ends_with("_opacity"))
        .collect();
    v.sort();
    Ok(v)
}

#[test]
fn plain_field_run_report_shows_views_beside_renders_and_depth() -> Result<()> {
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("report_recon_views");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    let run = tmp.join("recon");
    let s = |x: &str| x.to_string();
    parallax(&[
        s("recon"),
        s("--dataset"),
        s("procedural"),
        s("--size"),
        VIEW_PX.to_string(),
        s("--grid"),
        s("16"),
        s("--steps"),
        s("60"),
        s("--batch"),
        s("1024"),
        s("--out"),
        run.display().to_string(),
    ])?;
    let names = render_names(&run.join("renders"))?;
    anyhow::ensure!(!names.is_empty(), "the run wrote no renders");
    parallax(&[s("report"), run.display().to_string()])?;
    let page = run.join("report.html");
    let html = std::fs::read_to_string(&page)?;

    // The held-out views figure: captured, render and depth per shown view.
    let fig = figure_html(&html, "recon-views").context("no `recon-views` figure")?;
    assert!(
        figure_html(&html, "recon-removal").is_none(),
        "a plain run has no removal figure"
    );
    let shown = names.len().min(parallax_report::recon::MAX_VIEWS);
    let images = inline_pngs(fig)?;
    assert_eq!(
        images.len(),
        3 * shown,
        "captured + render + depth for each of {shown} views"
    );
    for (k, name) in names.iter().take(shown).enumerate() {
        for what in ["captured", "render", "depth"] {
            assert!(
                fig.contains(&format!("{name}: {what}")),
                "view {name}: no `{what}` image"
            );
        }
        let [(cw, ch, cap, cn), (rw, rh, ren, _), (dw, dh, depth, dn)] =
            [&images[3 * k], &images[3 * k + 1], &images[3 * k + 2]].map(|i| i.clone());
        assert!(
            cw >= SHOWN_MIN_W && cw % VIEW_PX == 0,
            "{name}: captured {cw}x{ch} is not the {VIEW_PX}-px view enlarged to ≥ {SHOWN_MIN_W} px"
        );
        assert_eq!(
            [(rw, rh), (dw, dh)],
            [(cw, ch); 2],
            "{name}: render and depth at the captured image's size"
        );
        assert_ne!(cap, ren, "{name}: the render is the captured image itself");
        let dc = colours(&depth, dn);
        assert!(
            dc >= MIN_DEPTH_COLOURS,
            "{name}: depth map has {dc} colours (< {MIN_DEPTH_COLOURS}); captured has {}",
            colours(&cap, cn)
        );
    }

    // A plain run's PSNR-vs-time curve, and its plot files beside the page.
    let curve = figure_html(&html, "recon-psnr-curve").context("no PSNR curve figure")?;
    assert!(
        curve.contains("held-out PSNR while training") && !curve.contains("removal run"),
        "the curve is titled as a plain run's"
    );
    let plots = run.join("report-plots");
    for ext in ["png", "svg"] {
        assert!(
            curve.contains(&format!("href=\"report-plots/recon-psnr-curve.{ext}\"")),
            "the curve figure links its {ext}"
        );
    }
    let (w, h, px, n) = decode_png(&std::fs::read(plots.join("recon-psnr-curve.png"))?)?;
    let svg = std::fs::read_to_string(plots.join("recon-psnr-curve.svg"))?;
    assert!(
        svg.starts_with("<svg") && svg.contains(&format!("width=\"{w}\"")),
        "the SVG file is the same {w}x{h} plot"
    );
    assert!(
        colours(&px, n) > 2,
        "the PNG of the curve is blank ({w}x{h})"
    );
    let linked = html.matches("class=\"plotfile\"").count();
    let on_disk = std::fs::read_dir(&plots)?.count();
    assert_eq!(
        linked, on_disk,
        "every plot file is linked, every link a file"
    );

    let Some(chrome) = report_support::chromium() else {
        if parallax_core::require_tools() {
            bail!("PARALLAX_REQUIRE_TOOLS=1 but no chromium on PATH (apt-get install chromium)");
        }
        eprintln!("chromium not found: the page was not loaded in a browser");
        return Ok(());
    };
    let v = report_support::check_page(&chrome, &page, &tmp)?;
    assert_eq!(v.broken, Some(0), "broken images: {}", v.text);
    assert_eq!(v.errors, Some(0), "errors in the page: {}", v.text);
    assert!(
        v.console_errors.is_empty(),
        "console: {:?}",
        v.console_errors
    );
    assert!(
        v.images.is_some_and(|n| n >= 3 * shown),
        "images: {}",
        v.text
    );
    assert_eq!(v.plot_files, Some(linked), "{}", v.text);
    assert_eq!(
        v.plot_files_loaded,
        Some(linked),
        "plot files that load: {}",
        v.text
    );
    assert!(
        v.dom.contains("id=\"recon-views\""),
        "recon-views not in the DOM"
    );
    eprintln!("{}: {}", page.display(), v.text);
    Ok(())
}

#[test]
fn data_uri_decoder_reads_padded_base64() -> Result<()> {
    // The report's inline images are read back through it: no padding, one and two `=`.
    assert_eq!(report_support::base64_decode("TWFu")?, b"Man");
    assert_eq!(report_support::base64_decode("TWE=")?, b"Ma");
    assert_eq!(report_support::base64_decode("TQ==")?, b"M");
    assert_eq!(report_support::base64_decode("")?, b"");
    assert!(report_support::base64_decode("TW#u").is_err());
    Ok(())
}
