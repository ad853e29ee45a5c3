//! The stages as library calls (`parallax_calib::stage`, `parallax_calib::rectify::recording`,
//! `parallax_recon::job`): each returns a typed report that is exactly what its file holds,
//! and the command line writes the same files as the library call it makes.

mod daemon_support;

use std::path::{Path, PathBuf};
use std::process::Command;

use parallax_calib::calibration::CalibrateOptions;
use parallax_calib::rectify::recording::{rectify_recording, RectifyOptions, RECTIFICATION_FILE};
use parallax_calib::stage::{calibrate_stage, CalibrateStageOptions, CalibrationInput};
use parallax_calib::LensModelKind;
use parallax_recon::job::{run_job, CamerasUsed, ReconJobOptions, ReconMode, METRICS_FILE};
use parallax_sim::session::{SimSession, SimSessionOptions};
use serde_json::Value;

/// Board poses of the small session: enough views for a fixed-model solve of 4 cameras.
const POSES: usize = 8;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-stages-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `v` without the keys that hold wall times (they differ from run to run).
fn without_times(mut v: Value) -> Value {
    fn strip(v: &mut Value) {
        match v {
            Value::Object(m) => {
                // Run metadata: wall times, and the command line (recorded only when the
                // `parallax` binary runs the stage, not a library call).
                m.retain(|k, _| !k.ends_with("seconds") && !k.ends_with("_secs") && k != "command");
                m.values_mut().for_each(strip);
            }
            Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    strip(&mut v);
    v
}

/// Two solves of the same observations agree to rounding (rayon may sum in another order).
const SAME_SOLVE_REL: f64 = 1e-9;
/// A report against the file written from it: serde_json's default float parser may land one
/// ulp off the shortest representation it printed (no `float_roundtrip` feature).
const JSON_PARSE_REL: f64 = 4.0 * f64::EPSILON;

/// `a` and `b` hold the same keys and values, numbers within `rel` (relative) of each other.
fn assert_same(a: &Value, b: &Value, rel: f64, at: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let kx: Vec<&String> = x.keys().collect();
            let ky: Vec<&String> = y.keys().collect();
            assert_eq!(kx, ky, "{at}: keys differ");
            for (k, v) in x {
                assert_same(v, &y[k], rel, &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: lengths differ");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_same(p, q, rel, &format!("{at}[{i}]"));
            }
        }
        (Value::Number(p), Value::Number(q)) => {
            let (p, q) = (p.as_f64().unwrap(), q.as_f64().unwrap());
            let d = (p - q).abs();
            let tol = rel * p.abs().max(q.abs()).max(1e-300);
            assert!(d <= tol, "{at}: {p} vs {q} |d|={d:e} tol={tol:e}");
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

/// Same keys at every level (values may differ).
fn assert_same_shape(a: &Value, b: &Value, at: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let kx: Vec<&String> = x.keys().collect();
            let ky: Vec<&String> = y.keys().collect();
            assert_eq!(kx, ky, "{at}: keys differ");
            for (k, v) in x {
                assert_same_shape(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_same_shape(p, q, &format!("{at}[{i}]"));
            }
        }
        _ => {}
    }
}

fn parallax(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(args)
        .output()
        .expect("run parallax");
    assert!(
        out.status.success(),
        "parallax {}: {}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Calibration and rectification of a small simulated session through the library calls:
/// the reports are the files, and `parallax calibrate` / `parallax rectify` on the same inputs
/// write the same files (wall times aside).
#[test]
fn calib_stages_report_what_they_write_and_the_cli_writes_the_same() {
    let dir = tmp("calib");
    let rig = daemon_support::small_array("stages", "ST", "");
    let mut o = SimSessionOptions::from_rig(&rig).unwrap();
    o.dance.n_poses = POSES;
    let session = dir.join("session");
    SimSession::new(o).unwrap().write(&session).unwrap();

    let observations = session.join("observations.json");
    let lib_cal = dir.join("cal-lib");
    let opts = CalibrateStageOptions {
        input: CalibrationInput::Observations(observations.clone()),
        out: lib_cal.clone(),
        rig: None,
        solve: CalibrateOptions {
            lens_model: Some(LensModelKind::OpenCv8),
            ..Default::default()
        },
    };
    let run = calibrate_stage(&opts, &|_| {}).unwrap();
    let report = serde_json::to_value(&run.report).unwrap();
    // The report is calibration.json and exports.json.
    assert_same(
        &report["calibration"],
        &read(&lib_cal.join("calibration.json")),
        JSON_PARSE_REL,
        "calibration",
    );
    assert_same(
        &report["exports"],
        &read(&lib_cal.join("exports.json")),
        JSON_PARSE_REL,
        "exports",
    );
    assert_eq!(run.report.calibration.lensmodel, "LENSMODEL_OPENCV8");

    let cli_cal = dir.join("cal-cli");
    parallax(&[
        "calibrate",
        "--observations",
        observations.to_str().unwrap(),
        "--lens-model",
        "LENSMODEL_OPENCV8",
        "--out",
        cli_cal.to_str().unwrap(),
    ]);
    let cli_command = read(&cli_cal.join("calibration.json"))["command"].clone();
    assert!(
        cli_command
            .as_str()
            .is_some_and(|c| c.starts_with("parallax calibrate --observations")),
        "the CLI's calibration.json records its command: {cli_command}"
    );
    for f in ["calibration.json", "exports.json"] {
        assert_same(
            &without_times(read(&cli_cal.join(f))),
            &without_times(read(&lib_cal.join(f))),
            SAME_SOLVE_REL,
            f,
        );
    }
    for c in 0..daemon_support::CAMERAS {
        let name = format!("camera-{c}.cameramodel");
        assert!(
            lib_cal.join(&name).is_file() && cli_cal.join(&name).is_file(),
            "{name} missing"
        );
    }

    let lib_rect = dir.join("rect-lib");
    let r = rectify_recording(&RectifyOptions {
        truth: Some(session.join("truth.json")),
        ..RectifyOptions::new(&lib_cal, &session, &lib_rect)
    })
    .unwrap();
    assert_eq!(r.cameras, daemon_support::CAMERAS);
    assert_eq!(r.report.framesets, POSES);
    assert_same(
        &serde_json::to_value(&r.report).unwrap(),
        &read(&lib_rect.join(RECTIFICATION_FILE)),
        JSON_PARSE_REL,
        "rectification",
    );
    assert!(
        !r.report.heldout_by_depth.is_empty(),
        "a truth file gives held-out figures"
    );
    let cli_rect = dir.join("rect-cli");
    parallax(&[
        "rectify",
        "--calibration",
        lib_cal.to_str().unwrap(),
        "--images",
        session.to_str().unwrap(),
        "--out",
        cli_rect.to_str().unwrap(),
        "--truth",
        session.join("truth.json").to_str().unwrap(),
    ]);
    let mut cli_file = read(&cli_rect.join(RECTIFICATION_FILE));
    let cli_cmd = cli_file
        .as_object_mut()
        .and_then(|m| m.remove("command"))
        .unwrap_or_default();
    assert!(
        cli_cmd
            .as_str()
            .is_some_and(|c| c.starts_with("parallax rectify --calibration")),
        "the CLI's rectification.json records its command: {cli_cmd}"
    );
    assert_eq!(
        cli_file,
        read(&lib_rect.join(RECTIFICATION_FILE)),
        "rectification.json: the command and the library call differ (same calibration)"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A reconstruction job on the built-in scene: its report is metrics.json, and `parallax
/// recon` with the same options writes the same metrics (wall times aside) and prints them.
#[test]
fn recon_job_reports_what_it_writes_and_the_cli_writes_the_same() {
    let dir = tmp("recon");
    let size = 16u32;
    let ds = parallax_recon::scene::ProceduralScene::new(0)
        .dataset(&parallax_recon::scene::SceneOptions {
            width: size,
            height: size,
            ..Default::default()
        })
        .unwrap();
    let lib = dir.join("lib");
    let mut job = ReconJobOptions::new(&lib, ReconMode::Field);
    job.train.steps = Some(20);
    job.train.grid = Some(12);
    let report = run_job(&ds, CamerasUsed::Dataset, &job, &|_| {}).unwrap();
    let metrics = read(&lib.join(METRICS_FILE));
    assert_same(
        &serde_json::to_value(&report).unwrap(),
        &metrics,
        JSON_PARSE_REL,
        "metrics",
    );
    assert_eq!(metrics["cameras"], "dataset");
    assert_eq!(metrics["steps"], 20);

    let cli = dir.join("cli");
    let out = parallax(&[
        "recon",
        "--dataset",
        "procedural",
        "--size",
        &size.to_string(),
        "--steps",
        "20",
        "--grid",
        "12",
        "--out",
        cli.to_str().unwrap(),
        "--json",
    ]);
    let printed: Value = serde_json::from_slice(&out.stdout).expect("stdout is the JSON report");
    let written = read(&cli.join(METRICS_FILE));
    assert_same(&printed, &written, JSON_PARSE_REL, "stdout vs metrics.json");
    // The same file: same keys everywhere, same settings (training's parallel sums may
    // round differently, so the scores are not compared).
    assert_same_shape(&written, &metrics, "metrics.json");
    assert!(
        written["command"]
            .as_str()
            .is_some_and(|c| c.starts_with("parallax recon --dataset procedural")),
        "metrics.json records its command: {}",
        written["command"]
    );
    for k in ["steps", "stopped_by", "test_views", "renderer", "cameras"] {
        assert_eq!(written[k], metrics[k], "metrics.json `{k}`");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
