//! The AprilGrid part of `parallax bench detect`: our AprilGrid detector beside OpenCV's aruco
//! AprilTag detector (DICT_APRILTAG_36h11 with Kalibr's 2-cell border; AprilTag-2 quad
//! refinement, and sub-pixel refinement as ../shared/bench/real uses) on renders with exact
//! truth, swept over the chessboard part's conditions, through `tools/apriltag_detect.py`, one
//! thread each. The C AprilTag 3 library (python3-apriltag) is probed too: its compiled
//! tag36h11 family has a 1-cell black border, so it decodes no Kalibr tag (the bench prints
//! how many it found) — Kalibr's own detector is a fork with a 2-cell border for that reason. Tag corners are scored by id: a corner counts when the
//! detected tag id is the true one and the corner lies within MATCH_PX of one of that tag's true
//! corners (AprilTag orders a tag's corners its own way).

use anyhow::{bail, Context, Result};
use parallax_calib::detect::imageio::{load_gray, save_png_u8};
use parallax_calib::detect::synth::SynthView;
use parallax_calib::detect::{AprilgridDetector, Detector};
use parallax_calib::Target;
use parallax_core::Rng;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::bench_detect::{conditions, DetectArgs, RENDER_SETTLE_MS};

/// A tag corner counts as found when within this of its truth (px); a tag mistaken for
/// another is a whole tag off.
const MATCH_PX: f64 = 1.0;

/// Kalibr's usual grid: 6x6 tag36h11, 88 mm tags, spacing 0.3.
fn grid() -> Target {
    Target::Aprilgrid {
        tag_rows: 6,
        tag_cols: 6,
        tag_size_m: 0.088,
        spacing_ratio: 0.3,
        first_id: 0,
    }
}

#[derive(Default, Clone)]
struct Tally {
    images: usize,
    corners: usize,
    found: usize,
    wrong: usize,
    sq_err: f64,
    ms: f64,
}

impl Tally {
    /// `det`: (tag id, corners) pairs; `truth` indexed by point id = tag·4 + k.
    fn add(&mut self, truth: &[Option<[f64; 2]>], det: &[(usize, Vec<[f64; 2]>)], ms: f64) {
        self.images += 1;
        self.corners += truth.iter().flatten().count();
        self.ms += ms;
        for (tag, corners) in det {
            let own: Vec<[f64; 2]> = (0..4)
                .filter_map(|k| truth.get(4 * tag + k).copied().flatten())
                .collect();
            for q in corners {
                let d2 = own
                    .iter()
                    .map(|t| (q[0] - t[0]).powi(2) + (q[1] - t[1]).powi(2))
                    .fold(f64::INFINITY, f64::min);
                if d2.sqrt() <= MATCH_PX {
                    self.found += 1;
                    self.sq_err += 0.5 * d2;
                } else {
                    self.wrong += 1;
                }
            }
        }
    }
    fn merge(&mut self, o: &Tally) {
        self.images += o.images;
        self.corners += o.corners;
        self.found += o.found;
        self.wrong += o.wrong;
        self.sq_err += o.sq_err;
        self.ms += o.ms;
    }
    fn recall(&self) -> f64 {
        self.found as f64 / self.corners.max(1) as f64
    }
    fn rms(&self) -> f64 {
        (self.sq_err / self.found.max(1) as f64).sqrt()
    }
    fn ms_per_image(&self) -> f64 {
        self.ms / self.images.max(1) as f64
    }
    fn cell(&self) -> String {
        if self.images == 0 {
            "-".into()
        } else {
            format!(
                "{:.3}/{:.4}/{:.1}",
                self.recall(),
                self.rms(),
                self.ms_per_image()
            )
        }
    }
    fn json(&self) -> Value {
        if self.images == 0 {
            return Value::Null;
        }
        json!({"images": self.images, "corner_recall": self.recall(), "corner_rms_px": self.rms(),
               "wrong_corners": self.wrong, "ms_per_image": self.ms_per_image()})
    }
}

fn python_has(modules: &str) -> bool {
    std::process::Command::new("/usr/bin/python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

fn run_reference(images: &[PathBuf], reps: usize, method: &str) -> Result<Value> {
    use std::io::Write;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/apriltag_detect.py");
    let job = json!({"images": images, "reps": reps, "method": method});
    let mut child = std::process::Command::new("/usr/bin/python3")
        .arg(&script)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .context("starting tools/apriltag_detect.py")?;
    child
        .stdin
        .take()
        .context("python stdin")?
        .write_all(job.to_string().as_bytes())?;
    let out = child.wait_with_output()?;
    if !out.status.success() {
        bail!("tools/apriltag_detect.py failed ({})", out.status);
    }
    Ok(serde_json::from_slice(&out.stdout)?)
}

fn tags_of(r: &Value) -> Vec<(usize, Vec<[f64; 2]>)> {
    r["tags"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|t| {
            let id = t["id"].as_u64()? as usize;
            let c = t["corners"]
                .as_array()?
                .iter()
                .map(|c| {
                    [
                        c[0].as_f64().unwrap_or(f64::NAN),
                        c[1].as_f64().unwrap_or(f64::NAN),
                    ]
                })
                .collect();
            Some((id, c))
        })
        .collect()
}

/// Runs the AprilGrid sweep; returns its JSON block.
pub fn run(args: &DetectArgs, tmp: &Path) -> Result<Value> {
    let target = grid();
    let use_cv = !args.no_opencv && python_has("cv2");
    let use_c = !args.no_opencv && python_has("cv2, apriltag");
    println!();
    println!(
        "AprilGrid 6x6 tag36h11 (Kalibr), {}x{}, {} views/condition; OpenCV aruco: {}",
        args.width,
        args.height,
        args.views,
        if use_cv {
            "yes"
        } else {
            "no (python3 cv2 not available)"
        }
    );
    println!(
        "{:<16} {:>22} {:>22} {:>22} {:>12} {:>12}",
        "condition",
        "ours recall/rms/ms",
        "aruco apriltag-refine",
        "aruco subpix",
        "ref1/ours",
        "ref2/ours"
    );
    let det = AprilgridDetector::default();
    let mut totals = vec![Tally::default(); 3];
    let mut rows = Vec::new();
    let mut c_apriltag_tags: Option<(usize, usize)> = None;
    for (ci, cond) in conditions().iter().enumerate() {
        let mut rng = Rng::derive(args.seed ^ 0xA471_6121, ci as u64);
        let mut paths = Vec::new();
        let mut truths = Vec::new();
        for v in 0..args.views {
            // The grid (0.75 m wide) fills ~half the image width.
            let f = 0.9 * args.width as f64;
            let dist = 0.75 * f / (0.5 * args.width as f64) * rng.range(0.9, 1.2);
            let mut view = SynthView::looking_at(
                &target,
                args.width,
                args.height,
                f,
                dist,
                cond.tilt_deg,
                rng.range(0.0, 180.0),
                rng.range(-20.0, 20.0),
                true,
            );
            view.blur_px = cond.blur_px;
            view.noise = cond.noise;
            view.k1 = cond.k1;
            view.seed = rng.next_u64();
            let img = view.render(&target);
            let path = tmp.join(format!("ag_c{ci:02}_v{v:02}.png"));
            let bytes = img.to_image().to_u8();
            save_png_u8(&path, bytes.width, bytes.height, 1, &bytes.data)?;
            paths.push(path);
            truths.push(view.truth(&target));
        }
        std::thread::sleep(std::time::Duration::from_millis(RENDER_SETTLE_MS));
        let mut t = vec![Tally::default(); 3];
        for (path, truth) in paths.iter().zip(&truths) {
            let img = load_gray(path)?;
            let mut ms = f64::INFINITY;
            let mut found = None;
            for _ in 0..args.reps.max(1) {
                let t0 = Instant::now();
                found = det.detect(&img, &target)?;
                ms = ms.min(1000.0 * t0.elapsed().as_secs_f64());
            }
            // Our observation lists corners by point id = tag·4 + k.
            let mut by_tag: std::collections::BTreeMap<usize, Vec<[f64; 2]>> = Default::default();
            for p in found.iter().flat_map(|o| &o.points) {
                by_tag.entry(p.id / 4).or_default().push(p.q);
            }
            let dets: Vec<(usize, Vec<[f64; 2]>)> = by_tag.into_iter().collect();
            t[0].add(truth, &dets, ms);
        }
        if ci == 0 && use_c {
            let r = run_reference(&paths, 1, "apriltag3")?;
            let tags: usize = r["results"]
                .as_array()
                .into_iter()
                .flatten()
                .map(|x| tags_of(x).len())
                .sum();
            c_apriltag_tags = Some((tags, paths.len()));
        }
        if use_cv {
            for (k, method) in [(1, "aruco-apriltag"), (2, "aruco-subpix")] {
                let r = run_reference(&paths, args.reps.max(1), method)?;
                for (res, truth) in r["results"].as_array().into_iter().flatten().zip(&truths) {
                    t[k].add(truth, &tags_of(res), res["ms"].as_f64().unwrap_or(0.0));
                }
            }
        }
        let ratio = |k: usize| {
            if t[k].images == 0 {
                "-".to_string()
            } else {
                format!("{:.2}x", t[k].ms_per_image() / t[0].ms_per_image())
            }
        };
        println!(
            "{:<16} {:>22} {:>22} {:>22} {:>12} {:>12}",
            cond.name,
            t[0].cell(),
            t[1].cell(),
            t[2].cell(),
            ratio(1),
            ratio(2)
        );
        rows.push(json!({"condition": cond.name, "ours": t[0].json(),
            "opencv_aruco_apriltag_refine": t[1].json(), "opencv_aruco_subpix": t[2].json()}));
        for (tot, x) in totals.iter_mut().zip(&t) {
            tot.merge(x);
        }
    }
    let ratio = |k: usize| {
        if totals[k].images == 0 {
            "-".to_string()
        } else {
            format!(
                "{:.2}x",
                totals[k].ms_per_image() / totals[0].ms_per_image()
            )
        }
    };
    println!(
        "{:<16} {:>22} {:>22} {:>22} {:>12} {:>12}",
        "all",
        totals[0].cell(),
        totals[1].cell(),
        totals[2].cell(),
        ratio(1),
        ratio(2)
    );
    println!(
        "AprilGrid recall = tag corners within {MATCH_PX} px of their tag's truth / visible corners (wrong ids count as misses); \
         wrong corners: ours {}, aruco apriltag-refine {}, aruco subpix {}",
        totals[0].wrong, totals[1].wrong, totals[2].wrong
    );
    match c_apriltag_tags {
        Some((tags, images)) => println!(
            "C AprilTag 3 (python3-apriltag, tag36h11): {tags} tags decoded in {images} renders of the first condition \
             (its family has a 1-cell border; Kalibr tags have 2)"
        ),
        None => println!("C AprilTag 3: not probed (/usr/bin/python3 cannot import apriltag: apt-get install python3-apriltag)"),
    }
    Ok(json!({"conditions": rows, "all": {"ours": totals[0].json(),
        "opencv_aruco_apriltag_refine": totals[1].json(), "opencv_aruco_subpix": totals[2].json()},
        "c_apriltag3_tags_decoded_first_condition": c_apriltag_tags.map(|t| t.0)}))
}
