//! `parallax bench detect`: chessboard detection recall, corner error and time per image on
//! synthetic renders with exact truth, swept over blur, noise, tilt and distortion, side by
//! side with OpenCV's findChessboardCorners+cornerSubPix and findChessboardCornersSB when
//! `/usr/bin/python3 -c 'import cv2'` works (through `tools/opencv_detect.py`); then the same
//! sweep for AprilGrids beside C AprilTag 3 (bench_detect_tags.rs).

use anyhow::{bail, Context, Result};
use clap::Args;
use parallax_calib::detect::imageio::{load_gray, save_png_u8};
use parallax_calib::detect::synth::SynthView;
use parallax_calib::detect::{ChessboardDetector, CornerRefinement, Detector};
use parallax_calib::Target;
use parallax_core::Rng;
use serde_json::{json, Value};

use super::bench_out::{pt, BenchResults, Curve};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct DetectArgs {
    /// Views per condition.
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    /// Image size.
    #[arg(long, default_value_t = 800)]
    pub width: u32,
    #[arg(long, default_value_t = 600)]
    pub height: u32,
    /// Seed of the view poses and noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Timed calls per image and detector; the fastest counts (the machine may be shared,
    /// and a neighbour's load only ever adds time). OpenCV is timed the same way.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Skip OpenCV and C AprilTag even when available.
    #[arg(long)]
    pub no_opencv: bool,
    /// Skip the AprilGrid part (ours beside C AprilTag 3).
    #[arg(long)]
    pub no_aprilgrid: bool,
    /// Write the per-condition results as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Keep the rendered images in this folder (default: a temporary folder, removed).
    #[arg(long)]
    pub images: Option<PathBuf>,
}

/// Pause between rendering (multi-threaded) and timing (rayon's idle workers spin briefly).
pub(super) const RENDER_SETTLE_MS: u64 = 50;

/// A corner counts as found when within this of its truth (px); a wrong id is a square off.
const MATCH_PX: f64 = 1.0;

pub(super) struct Condition {
    pub name: String,
    pub blur_px: f64,
    pub noise: f64,
    pub tilt_deg: f64,
    pub k1: f64,
}

pub(super) fn conditions() -> Vec<Condition> {
    let base = |name: String| Condition {
        name,
        blur_px: 1.0,
        noise: 0.01,
        tilt_deg: 20.0,
        k1: 0.0,
    };
    let mut out = Vec::new();
    for b in [0.5, 1.0, 1.5, 2.0] {
        out.push(Condition {
            blur_px: b,
            ..base(format!("blur {b} px"))
        });
    }
    for n in [0.005, 0.02, 0.04] {
        out.push(Condition {
            noise: n,
            ..base(format!("noise {:.1} DN", n * 255.0))
        });
    }
    for t in [5.0, 30.0, 45.0, 60.0] {
        out.push(Condition {
            tilt_deg: t,
            ..base(format!("tilt {t}°"))
        });
    }
    for k in [-0.15, -0.3] {
        out.push(Condition {
            k1: k,
            ..base(format!("barrel k1 {k}"))
        });
    }
    out
}

#[derive(Default, Clone)]
struct Tally {
    boards: usize,
    found_boards: usize,
    corners: usize,
    found_corners: usize,
    sq_err: f64,
    ms: f64,
}

impl Tally {
    fn add(&mut self, truth: &[[f64; 2]], det: Option<&[[f64; 2]]>, ms: f64) {
        self.boards += 1;
        self.corners += truth.len();
        self.ms += ms;
        let Some(det) = det else { return };
        // Numbering conventions differ (OpenCV may start at either end): score each corner
        // against its nearest truth corner.
        let mut hits = 0;
        for q in det {
            let (d2, _) = truth
                .iter()
                .map(|t| ((q[0] - t[0]).powi(2) + (q[1] - t[1]).powi(2), ()))
                .fold((f64::INFINITY, ()), |a, b| if b.0 < a.0 { b } else { a });
            if d2.sqrt() <= MATCH_PX {
                hits += 1;
                self.sq_err += 0.5 * d2;
            }
        }
        self.found_corners += hits;
        if hits == truth.len() {
            self.found_boards += 1;
        }
    }
    fn recall(&self) -> f64 {
        self.found_corners as f64 / self.corners.max(1) as f64
    }
    fn rms(&self) -> f64 {
        (self.sq_err / self.found_corners.max(1) as f64).sqrt()
    }
    fn ms_per_image(&self) -> f64 {
        self.ms / self.boards.max(1) as f64
    }
    fn json(&self) -> Value {
        json!({"boards": self.boards, "full_boards": self.found_boards,
               "corner_recall": self.recall(), "corner_rms_px": self.rms(),
               "ms_per_image": self.ms_per_image()})
    }
}

fn opencv_available() -> bool {
    std::process::Command::new("/usr/bin/python3")
        .args(["-c", "import cv2"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

fn helper_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/opencv_detect.py")
}

fn run_opencv(images: &[PathBuf], rows: u32, cols: u32, reps: usize) -> Result<Value> {
    use std::io::Write;
    let job = json!({"rows": rows, "cols": cols, "images": images, "reps": reps});
    let mut child = std::process::Command::new("/usr/bin/python3")
        .arg(helper_script())
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .context("starting tools/opencv_detect.py")?;
    child
        .stdin
        .take()
        .context("python stdin")?
        .write_all(job.to_string().as_bytes())?;
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!("tools/opencv_detect.py failed ({})", out.status);
    }
    Ok(serde_json::from_slice(&out.stdout)?)
}

fn corners_of(v: &Value) -> Option<Vec<[f64; 2]>> {
    if !v["found"].as_bool().unwrap_or(false) {
        return None;
    }
    v["corners"].as_array().map(|a| {
        a.iter()
            .map(|c| {
                [
                    c[0].as_f64().unwrap_or(f64::NAN),
                    c[1].as_f64().unwrap_or(f64::NAN),
                ]
            })
            .collect()
    })
}

/// Time ratios: SB over ours (Gradient, Symmetry) and classic over ours (Gradient).
fn ratios(t: &[Tally]) -> (String, String) {
    if t[3].boards == 0 {
        return ("-".into(), "-".into());
    }
    (
        format!(
            "{:.1}x,{:.1}x",
            t[3].ms_per_image() / t[0].ms_per_image(),
            t[3].ms_per_image() / t[1].ms_per_image()
        ),
        format!("{:.2}x", t[2].ms_per_image() / t[0].ms_per_image()),
    )
}

pub fn run(args: DetectArgs, out: &mut BenchResults) -> Result<()> {
    let target = Target::Chessboard {
        rows: 6,
        cols: 9,
        square_m: 0.03,
    };
    let use_cv = !args.no_opencv && opencv_available();
    let tmp = match &args.images {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("parallax-bench-detect-{}", std::process::id())),
    };
    std::fs::create_dir_all(&tmp)?;
    let detectors = [
        (
            "ours-gradient (default)",
            ChessboardDetector {
                refinement: CornerRefinement::Gradient,
                ..Default::default()
            },
        ),
        (
            "ours-symmetry",
            ChessboardDetector {
                refinement: CornerRefinement::Symmetry,
                ..Default::default()
            },
        ),
    ];
    println!(
        "parallax bench detect: 9x6 chessboard, {}x{}, {} views/condition, seed {}; OpenCV: {}",
        args.width,
        args.height,
        args.views,
        args.seed,
        if use_cv {
            "yes"
        } else {
            "no (python3 cv2 not available)"
        }
    );
    println!(
        "timing: wall time of one call per image (fastest of {} calls), one thread for every detector (ours runs no \
         threads inside a detection; a session detects its images in parallel instead); \
         build: {}",
        args.reps.max(1),
        if cfg!(debug_assertions) {
            "debug (use --release)"
        } else {
            "release"
        }
    );
    println!(
        "{:<16} {:>22} {:>22} {:>22} {:>22} {:>14} {:>14}",
        "condition",
        "ours-grad recall/rms/ms",
        "ours-sym recall/rms/ms",
        "cv classic",
        "cv SB",
        "SB/grad,sym",
        "classic/grad"
    );
    let mut results = Vec::new();
    let mut totals: Vec<Tally> = vec![Tally::default(); 4];
    // Per detector: (ms/image, corner RMS px, recall, condition).
    let mut per_cond: Vec<Vec<(f64, f64, f64, String)>> = vec![Vec::new(); 4];
    for (ci, cond) in conditions().iter().enumerate() {
        let mut rng = Rng::derive(args.seed, ci as u64);
        let mut paths = Vec::new();
        let mut truths = Vec::new();
        let mut tallies = vec![Tally::default(); 4];
        for v in 0..args.views {
            // Board fills ~half the image width at a random distance, axis and roll.
            let f = 0.9 * args.width as f64;
            let dist = 0.30 * f / (0.5 * args.width as f64) * rng.range(0.9, 1.2);
            let mut view = SynthView::looking_at(
                &target,
                args.width,
                args.height,
                f,
                dist,
                cond.tilt_deg,
                rng.range(0.0, 180.0),
                rng.range(-20.0, 20.0),
                false,
            );
            view.blur_px = cond.blur_px;
            view.noise = cond.noise;
            view.k1 = cond.k1;
            view.seed = rng.next_u64();
            let img = view.render(&target);
            let truth: Vec<[f64; 2]> = view.truth(&target).into_iter().flatten().collect();
            let path = tmp.join(format!("c{ci:02}_v{v:02}.png"));
            let bytes = img.to_image().to_u8();
            save_png_u8(&path, bytes.width, bytes.height, 1, &bytes.data)?;
            paths.push(path);
            truths.push(truth);
        }
        // Detect only after all renders: the renderer's worker threads must have gone idle,
        // or they compete with the timed detection.
        std::thread::sleep(std::time::Duration::from_millis(RENDER_SETTLE_MS));
        for (path, truth) in paths.iter().zip(&truths) {
            let loaded = load_gray(path)?;
            for (k, (_, det)) in detectors.iter().enumerate() {
                let mut ms = f64::INFINITY;
                let mut found = None;
                for _ in 0..args.reps.max(1) {
                    let t0 = Instant::now();
                    found = det.detect(&loaded, &target)?;
                    ms = ms.min(1000.0 * t0.elapsed().as_secs_f64());
                }
                let pts: Option<Vec<[f64; 2]>> =
                    found.map(|o| o.points.iter().map(|p| p.q).collect());
                tallies[k].add(truth, pts.as_deref(), ms);
            }
        }
        if use_cv {
            let cv = run_opencv(&paths, 6, 9, args.reps.max(1))?;
            for (r, truth) in cv["results"].as_array().into_iter().flatten().zip(&truths) {
                for (k, key) in [(2, "classic"), (3, "sb")] {
                    let c = corners_of(&r[key]);
                    tallies[k].add(truth, c.as_deref(), r[key]["ms"].as_f64().unwrap_or(0.0));
                }
            }
        }
        let cell = |t: &Tally| {
            if t.boards == 0 {
                "-".to_string()
            } else {
                format!("{:.3}/{:.4}/{:.1}", t.recall(), t.rms(), t.ms_per_image())
            }
        };
        for (k, t) in tallies.iter().enumerate().filter(|(_, t)| t.boards > 0) {
            per_cond[k].push((t.ms_per_image(), t.rms(), t.recall(), cond.name.clone()));
        }
        let (ratio_sb, ratio_classic) = ratios(&tallies);
        println!(
            "{:<16} {:>22} {:>22} {:>22} {:>22} {:>14} {:>14}",
            cond.name,
            cell(&tallies[0]),
            cell(&tallies[1]),
            cell(&tallies[2]),
            cell(&tallies[3]),
            ratio_sb,
            ratio_classic
        );
        results.push(
            json!({"condition": cond.name, "blur_px": cond.blur_px, "noise": cond.noise,
            "tilt_deg": cond.tilt_deg, "k1": cond.k1, "ours_gradient": tallies[0].json(),
            "ours_symmetry": tallies[1].json(),
            "opencv_classic": if use_cv { tallies[2].json() } else { Value::Null },
            "opencv_sb": if use_cv { tallies[3].json() } else { Value::Null }}),
        );
        for (tot, t) in totals.iter_mut().zip(&tallies) {
            tot.boards += t.boards;
            tot.found_boards += t.found_boards;
            tot.corners += t.corners;
            tot.found_corners += t.found_corners;
            tot.sq_err += t.sq_err;
            tot.ms += t.ms;
        }
    }
    let (ratio_sb, ratio_classic) = ratios(&totals);
    println!(
        "{:<16} {:>22} {:>22} {:>22} {:>22} {:>14} {:>14}",
        "all",
        format!(
            "{:.3}/{:.4}/{:.1}",
            totals[0].recall(),
            totals[0].rms(),
            totals[0].ms_per_image()
        ),
        format!(
            "{:.3}/{:.4}/{:.1}",
            totals[1].recall(),
            totals[1].rms(),
            totals[1].ms_per_image()
        ),
        format!(
            "{:.3}/{:.4}/{:.1}",
            totals[2].recall(),
            totals[2].rms(),
            totals[2].ms_per_image()
        ),
        format!(
            "{:.3}/{:.4}/{:.1}",
            totals[3].recall(),
            totals[3].rms(),
            totals[3].ms_per_image()
        ),
        ratio_sb,
        ratio_classic
    );
    println!("recall = corners within {MATCH_PX} px of truth / visible corners; rms per coordinate over those; ms per image (OpenCV timed inside python)");
    let aprilgrid = if args.no_aprilgrid {
        Value::Null
    } else {
        super::bench_detect_tags::run(&args, &tmp)?
    };
    let names = [
        ("ours, gradient", false),
        ("ours, symmetry", false),
        ("OpenCV classic (reference)", true),
        ("OpenCV SB (reference)", true),
    ];
    for (metric, ylabel, lower) in [
        ("rms", "corner RMS px (found corners)", true),
        ("recall", "corner recall", false),
    ] {
        let mut c = Curve::new(
            &format!("detect-{metric}"),
            &format!("chessboard detection: {metric} against time, per condition"),
            "ms per image (fastest call, one thread)",
            ylabel,
            lower,
        );
        c.scatter = true;
        c.log_x = true;
        c.note = "One point per render condition (blur, noise, tilt, barrel) and detector; \
                  OpenCV timed the same way inside python."
            .into();
        for (k, (name, reference)) in names.iter().enumerate() {
            let pts = per_cond[k]
                .iter()
                .map(|p| pt(p.0, if metric == "rms" { p.1 } else { p.2 }, p.3.clone()))
                .collect();
            c.series(name, *reference, pts);
        }
        out.curve(c);
    }
    out.data = json!({"conditions": results,
        "all": {"ours_gradient": totals[0].json(), "ours_symmetry": totals[1].json(),
                "opencv_classic": totals[2].json(), "opencv_sb": totals[3].json()},
        "aprilgrid": aprilgrid});
    if let Some(out) = &args.out {
        std::fs::write(
            out,
            serde_json::to_string_pretty(&json!({"conditions": results,
                "all": {"ours_gradient": totals[0].json(), "ours_symmetry": totals[1].json(),
                        "opencv_classic": totals[2].json(), "opencv_sb": totals[3].json()},
                "aprilgrid": aprilgrid}))?,
        )?;
    }
    if args.images.is_none() {
        std::fs::remove_dir_all(&tmp).ok();
    }
    Ok(())
}
