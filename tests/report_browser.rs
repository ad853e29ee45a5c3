//! `parallax report` in a real browser: a small demo run (`demo --poses 8 --recon-steps 200`,
//! which writes the report itself) and a small `bench --results DEMO/bench detect` beside it
//! (the report is written again over both), then headless Chromium loads the page, every image
//! must have decoded (no broken image), no script error or console error may occur, the key
//! figures (the removal run's PSNR curve and the bench curves among them) must be in the DOM,
//! and a full-page screenshot must show more than a blank page.
//!
//! Needs Chromium (Debian: `apt-get install chromium`; or `PARALLAX_CHROMIUM=/path`): skips
//! without it, fails under `PARALLAX_REQUIRE_TOOLS=1`. `PARALLAX_REPORT_RUN=DIR` reuses a run
//! folder instead of running the demo (e.g. one a release build wrote).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::Parser;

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
/// Chromium waits this much virtual time for the page (images decode, load fires) before it
/// dumps the DOM; virtual time runs as fast as the page lets it.
const VIRTUAL_TIME_BUDGET_MS: u32 = 10_000;
/// A rendered report has text, plots and images: far more colours than a blank or error page.
const MIN_SCREENSHOT_COLOURS: usize = 200;

fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("PARALLAX_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in ["chromium", "chromium-browser", "google-chrome"] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// The checker injected into a copy of the page: records script errors, console errors and
/// image load failures, and after `load` writes a verdict into `<pre id="parallax-test">`.
const CHECKER: &str = r#"<script>
(function(){
  var errs = [];
  window.addEventListener('error', function(e){
    var t = e.target;
    if (t && t.tagName === 'IMG') { errs.push('image failed: ' + (t.alt || t.src.slice(0, 40))); }
    else { errs.push('script error: ' + e.message); }
  }, true);
  var ce = console.error;
  console.error = function(){ errs.push('console.error: ' + Array.prototype.join.call(arguments, ' ')); ce.apply(console, arguments); };
  window.addEventListener('load', function(){
    var imgs = document.images, broken = 0;
    for (var i = 0; i < imgs.length; i++) {
      if (!imgs[i].complete || imgs[i].naturalWidth === 0) { broken++; errs.push('broken image: ' + imgs[i].alt); }
    }
    var pre = document.createElement('pre');
    pre.id = 'parallax-test';
    pre.textContent = 'IMAGES=' + imgs.length + ' BROKEN=' + broken + ' SVG=' + document.querySelectorAll('svg').length + ' ERRORS=' + errs.length + '\n' + errs.join('\n');
    document.body.appendChild(pre);
  });
})();
</script>"#;

fn chrome_cmd(chrome: &Path, profile: &Path) -> Command {
    let mut c = Command::new(chrome);
    c.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--disable-extensions",
        "--hide-scrollbars",
        "--enable-logging=stderr",
        "--v=0",
    ])
    .arg(format!("--user-data-dir={}", profile.display()));
    c
}

fn field(dump: &str, key: &str) -> Option<usize> {
    let i = dump.find(&format!("{key}="))? + key.len() + 1;
    dump[i..]
        .chars()
        .take_while(|c| c.is_ascii_digit())
        .collect::<String>()
        .parse()
        .ok()
}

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
    let checked = tmp.join("checked.html");
    std::fs::write(
        &checked,
        html.replacen("<head>", &format!("<head>{CHECKER}"), 1),
    )?;
    let profile = tmp.join("profile");
    let dump = chrome_cmd(&chrome, &profile)
        .arg(format!("--virtual-time-budget={VIRTUAL_TIME_BUDGET_MS}"))
        .arg("--dump-dom")
        .arg(format!("file://{}", checked.display()))
        .output()
        .context("running chromium --dump-dom")?;
    let dom = String::from_utf8_lossy(&dump.stdout);
    let stderr = String::from_utf8_lossy(&dump.stderr);
    let verdict = dom
        .split("<pre id=\"parallax-test\">")
        .nth(1)
        .with_context(|| {
            format!(
                "the checker wrote no verdict (run {}); stderr:\n{stderr}",
                run.display()
            )
        })?;
    let (images, broken, svgs, errors) = (
        field(verdict, "IMAGES"),
        field(verdict, "BROKEN"),
        field(verdict, "SVG"),
        field(verdict, "ERRORS"),
    );
    let verdict_text = verdict.split("</pre>").next().unwrap_or_default();
    assert_eq!(broken, Some(0), "broken images: {verdict_text}");
    assert_eq!(errors, Some(0), "errors in the page: {verdict_text}");
    assert!(images.is_some_and(|n| n >= 3), "images: {verdict_text}");
    assert!(svgs.is_some_and(|n| n >= 10), "plots: {verdict_text}");
    let console_errors: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("CONSOLE") && (l.contains("ERROR") || l.contains("Uncaught")))
        .collect();
    assert!(console_errors.is_empty(), "console: {console_errors:?}");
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
    let st = chrome_cmd(&chrome, &profile)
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
