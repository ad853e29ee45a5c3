//! `parallax report` in a real browser: a small demo run (`demo --poses 8 --recon-steps 200`,
//! which writes the report itself) and a small `bench --results DEMO/bench detect` beside it
//! (the report is written again over both), then headless Chromium loads the page, every image
//! must have decoded (no broken image), no script error or console error may occur, every plot
//! file the page links (each plot as PNG and SVG in `report-plots/`) must load as an image, the
//! key figures (the removal run's PSNR curve and the bench curves among them) must be in the
//! DOM with what the issue asks of them (a camera's four maps with their colour scales, the
//! poses against their nominal ones and tolerances, the mask outline of the removal, the
//! mosaic's guide lines), and a full-page screenshot must show more than a blank page.
//!
//! Needs Chromium (Debian: `apt-get install chromium`; or `PARALLAX_CHROMIUM=/path`): skips
//! without it, fails under `PARALLAX_REQUIRE_TOOLS=1`. `PARALLAX_REPORT_RUN=DIR` reuses a run
//! folder instead of running the demo (e.g. one a release build wrote).

mod report_support;

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::Parser;
use report_support::{chrome_cmd, chromium, figure_html, inline_pngs};

/// Figures and tables every demo report has, by element id.
const KEY_IDS: [&str; 18] = [
    "calib-cameras",
    "calib-camera-0",
    "calib-selection",
    "calib-selection-evidence",
    "calib-poses",
    "calib-outliers",
    "capture-timeline",
    "capture-skew",
    "capture-clock",
    "capture-events",
    "rectify-mosaic",
    "rectify-depth-heldout-by-depth",
    "recon-removal",
    "recon-removal-metrics",
    "recon-psnr-curve",
    "recon-mesh",
    "lightfield-disparity",
    "lightfield-held-out",
];
/// The curves of `bench detect` (detect-rms, detect-recall), by element id.
const BENCH_IDS: [&str; 2] = ["bench-detect-detect-rms", "bench-detect-detect-recall"];
/// The reference series of `bench detect` when python3-opencv is importable (CI installs it).
const BENCH_REFERENCE: &str = "OpenCV SB (reference)";
/// The XML namespace URI every inline SVG declares (`xmlns`).
const SVG_NAMESPACE: &str = "http://www.w3.org/2000/svg";
/// A rendered report has text, plots and images: far more colours than a blank or error page.
const MIN_SCREENSHOT_COLOURS: usize = 200;

#[test]
fn demo_report_loads_in_chromium() -> Result<()> {
    let Some(chrome) = chromium() else {
        if parallax_core::require_tools() {
            bail!("PARALLAX_REQUIRE_TOOLS=1 but no chromium on PATH (apt-get install chromium)");
        }
        eprintln!("skipped: chromium not found (apt-get install chromium, or PARALLAX_CHROMIUM)");
        return Ok(());
    };
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("report_browser");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let run = match std::env::var_os("PARALLAX_REPORT_RUN") {
        Some(d) => {
            let d = PathBuf::from(d);
            parallax_report::write_report(&d, Some(&tmp.join("report.html")))?;
            d
        }
        None => {
            let out = tmp.join("demo");
            let s = |p: &Path| p.display().to_string();
            let cli = parallax::cli::Cli::try_parse_from([
                "parallax".to_string(),
                "demo".into(),
                "--rig".into(),
                s(&root.join("rigs/sim-planar-4x2.toml")),
                "--target".into(),
                s(&root.join("calib/targets/checkerboard-11x8-40mm.toml")),
                "--poses".into(),
                "8".into(),
                "--recon-steps".into(),
                "200".into(),
                // The light-field stage at 64×48: its figures, at a debug build's cost.
                "--lightfield-downsample".into(),
                "32".into(),
                // The surface stage: a few steps give its mesh picture.
                "--surface-steps".into(),
                "30".into(),
                "--out".into(),
                s(&out),
            ])?;
            parallax::cli::run(cli)?;
            anyhow::ensure!(
                out.join("report.html").is_file(),
                "the demo wrote no report.html"
            );
            // A small bench beside the demo's stages, recording its command the way the
            // `parallax` binary would.
            let argv = [
                "parallax".to_string(),
                "bench".into(),
                "--results".into(),
                s(&out.join("bench")),
                "detect".into(),
                "--views".into(),
                "1".into(),
                "--width".into(),
                "400".into(),
                "--height".into(),
                "300".into(),
                "--reps".into(),
                "1".into(),
                "--no-aprilgrid".into(),
            ];
            let _cmd = parallax_core::command::enter(argv.clone());
            parallax::cli::run(parallax::cli::Cli::try_parse_from(argv)?)?;
            parallax_report::write_report(&out, Some(&tmp.join("report.html")))?;
            out
        }
    };
    let with_bench = !parallax_report::bench::results_files(&run.join("bench")).is_empty();
    let html = std::fs::read_to_string(tmp.join("report.html"))?;
    if std::env::var_os("PARALLAX_REPORT_RUN").is_none() {
        // The demo's stages record the commands that reproduce them (built from their
        // options), its recordings the `parallax ctl` requests: none is a template.
        assert!(
            !html.contains("# reconstructed"),
            "a figure of the demo shows a reconstructed command"
        );
        for c in [
            "$ parallax ctl --addr",
            "$ parallax calibrate --session",
            "$ parallax rectify --calibration",
            "$ parallax recon --dataset",
            "$ parallax lightfield disparity --rectified",
        ] {
            assert!(html.contains(c), "the demo's report shows no `{c} …`");
        }
    }
    // Inline SVG names its XML namespace by URI; that is an identifier, never fetched.
    let fetchable = html.replace(SVG_NAMESPACE, "");
    assert!(
        !html.contains("<script")
            && !fetchable.contains("http://")
            && !fetchable.contains("https://"),
        "the report must need no script and no network"
    );
    let v = report_support::check_page(&chrome, &tmp.join("report.html"), &tmp)
        .with_context(|| format!("run {}", run.display()))?;
    let verdict_text = v.text.clone();
    assert_eq!(v.broken, Some(0), "broken images: {verdict_text}");
    assert_eq!(v.errors, Some(0), "errors in the page: {verdict_text}");
    assert!(v.images.is_some_and(|n| n >= 3), "images: {verdict_text}");
    assert!(v.svgs.is_some_and(|n| n >= 10), "plots: {verdict_text}");
    assert!(
        v.console_errors.is_empty(),
        "console: {:?}",
        v.console_errors
    );
    // Every plot as a PNG and an SVG file beside the page, each loading as an image.
    let plots = html.matches("<div class=\"plot\">").count();
    assert_eq!(v.plot_files, Some(2 * plots), "{verdict_text}");
    assert_eq!(
        v.plot_files_loaded,
        Some(2 * plots),
        "plot files that load: {verdict_text}"
    );
    let dom = v.dom;
    figure_contents(&html)?;
    for id in KEY_IDS {
        assert!(
            dom.contains(&format!("id=\"{id}\"")),
            "figure `{id}` missing from the DOM"
        );
    }
    if with_bench {
        for id in BENCH_IDS {
            assert!(
                dom.contains(&format!("id=\"{id}\"")),
                "bench figure `{id}` missing from the DOM"
            );
        }
        assert!(
            html.contains("$ parallax bench --results "),
            "the bench figures show the command the bench recorded"
        );
        let cv = Command::new("/usr/bin/python3")
            .args(["-c", "import cv2"])
            .output()
            .is_ok_and(|o| o.status.success());
        if cv || parallax_core::require_tools() {
            assert!(
                html.contains(BENCH_REFERENCE),
                "python3-opencv present (or required): the reference series `{BENCH_REFERENCE}` must be drawn"
            );
        }
    }
    let shot = tmp.join("report-screenshot.png");
    let st = chrome_cmd(&chrome, &tmp.join("profile"))
        .arg(format!("--screenshot={}", shot.display()))
        .arg("--window-size=1400,2400")
        .arg(format!("file://{}", tmp.join("report.html").display()))
        .output()
        .context("running chromium --screenshot")?;
    assert!(
        shot.is_file(),
        "no screenshot; stderr:\n{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&shot)?));
    let mut r = dec.read_info()?;
    let mut buf = vec![0u8; r.output_buffer_size()];
    let info = r.next_frame(&mut buf)?;
    let ch = info.color_type.samples();
    let mut colours = std::collections::HashSet::new();
    for px in buf[..info.buffer_size()].chunks_exact(ch) {
        colours.insert((px[0], px[1 % ch], px[2 % ch]));
    }
    assert!(
        colours.len() >= MIN_SCREENSHOT_COLOURS,
        "screenshot {} has {} colours (< {MIN_SCREENSHOT_COLOURS}): blank page?",
        shot.display(),
        colours.len()
    );
    eprintln!(
        "report {} ({} bytes): {verdict_text}; screenshot {}",
        tmp.join("report.html").display(),
        html.len(),
        shot.display()
    );
    Ok(())
}

/// Colour of the removal's mask outline (`recon::OUTLINE_RGB`).
const OUTLINE_RGB: [u8; 3] = [255, 0, 200];
/// Colours of the rectified mosaic's row and column guides (`rectify::mosaic`).
const GUIDE_ROW_RGB: [u8; 3] = [0, 200, 255];
const GUIDE_COL_RGB: [u8; 3] = [255, 80, 200];

fn has_colour(samples: &[u8], ch: usize, rgb: [u8; 3]) -> bool {
    samples.chunks_exact(ch).any(|p| p[..3] == rgb)
}

/// What the issue asks each of the demo's key figures to show, read from the page.
fn figure_contents(html: &str) -> Result<()> {
    let fig = |id: &str| figure_html(html, id).with_context(|| format!("no figure `{id}`"));
    // A camera: residual vectors, residual heat map, coverage and projection uncertainty, each
    // map with its colour scale (the unit written beside the bar).
    let cam = fig("calib-camera-0")?;
    assert_eq!(
        cam.matches("<div class=\"plot\">").count(),
        4,
        "calib-camera-0: vector field, residual map, coverage, uncertainty"
    );
    for label in [
        "residual vectors",
        "residual RMS per cell",
        "coverage",
        "projection σ",
        "|residual| px",
        "px RMS per coordinate",
        "inlier corners per cell",
        "σ px (worst direction)",
    ] {
        assert!(cam.contains(label), "calib-camera-0 shows no `{label}`");
    }
    // Poses: frusta with the nominal centres, and each camera's error against its tolerance
    // (the demo's rig file gives every camera one).
    let poses = fig("calib-poses")?;
    for label in [
        "nominal centre",
        "pose error / tolerance",
        "<dt>camera 0</dt><dd>rotation ",
        "°), centre ",
        " mm (tol ",
    ] {
        assert!(poses.contains(label), "calib-poses shows no `{label}`");
    }
    // Removal: before/after with the mask outlined in every image of the figure.
    let removal = inline_pngs(fig("recon-removal")?)?;
    assert!(!removal.is_empty(), "recon-removal has no image");
    let outlined = removal
        .iter()
        .filter(|(_, _, px, ch)| has_colour(px, *ch, OUTLINE_RGB))
        .count();
    assert!(
        outlined >= 2,
        "recon-removal: {outlined} of {} images show the mask outline",
        removal.len()
    );
    // The rectified mosaic with its row and column guides.
    let mosaic = inline_pngs(fig("rectify-mosaic")?)?;
    let (_, _, px, ch) = mosaic.first().context("rectify-mosaic has no image")?;
    assert!(
        has_colour(px, *ch, GUIDE_ROW_RGB) && has_colour(px, *ch, GUIDE_COL_RGB),
        "rectify-mosaic: no row or column guide lines"
    );
    Ok(())
}
