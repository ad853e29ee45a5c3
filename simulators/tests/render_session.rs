//! Simulated sessions: the dance covers every camera (corners included) and chains an array;
//! the files parse with calib's reader; mrcal agrees with our files on what they mean
//! (score.py reports zero error for the truth models, and mrcal's own projection of the truth
//! board reproduces observations.json).

use parallax_calib::dataset::Dataset;
use parallax_calib::Target;
use parallax_sim::render::BoardWarp;
use parallax_sim::session::{SimSession, SimSessionOptions};
use std::path::PathBuf;
use std::process::Command;

const PYTHON: &str = "/usr/bin/python3";
/// mrcal's scorer in the shared data beside the checkout (see `parallax_core::shared_dir`).
fn score_py() -> std::path::PathBuf {
    parallax_core::shared_dir().join("bench/calib/score.py")
}
/// score.py compares a model with itself: anything above float noise (its projection_diff
/// works in f64 through unproject/project) means our files and mrcal disagree.
const SCORE_ZERO_TOL: f64 = 1e-6;
/// mrcal's implied-rotation fit (`diff_fit_*`) of a model against itself stops at its
/// optimiser's tolerance: 0.0003–0.0016 px seen on identical models; 3x margin.
const SCORE_FIT_TOL_PX: f64 = 0.005;
/// Noise-free observations are rounded to 0.001 px: |error| ≤ 0.0005 per coordinate plus
/// mrcal-vs-ours projection differences at the 1e-9 level.
const REPROJECTION_TOL_PX: f64 = 6e-4;
/// Image-corner boxes a camera must see corners in, fraction of the image size.
const CORNER_BOX_FRAC: f64 = 0.2;

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small version of the bench's array8_4x2 (scaled to 512x384 so debug tests stay fast).
fn small_array(noise_px: f64, warp: BoardWarp) -> SimSession {
    let mut o = SimSessionOptions::planar_grid(4, 2, 0.12, 512, 384, 3);
    o.noise_px = noise_px;
    o.warp = warp;
    o.dance.n_poses = 40;
    SimSession::new(o).unwrap()
}

/// mrcal present (Debian's python3-mrcal)? Skips otherwise, fails under PARALLAX_REQUIRE_TOOLS=1.
fn have_mrcal(test: &str) -> bool {
    let ok = Command::new(PYTHON)
        .args(["-c", "import mrcal"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
        && score_py().exists();
    if !ok {
        assert!(
            std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
            "{test}: mrcal / score.py missing and PARALLAX_REQUIRE_TOOLS=1"
        );
        eprintln!(
            "{test}: skipped (no mrcal at {PYTHON} or no {})",
            score_py().display()
        );
    }
    ok
}

#[test]
fn dance_covers_every_camera_and_chains_the_array() {
    let s = small_array(0.0, BoardWarp::default());
    let cams = &s.options.cameras;
    for (ci, cam) in cams.iter().enumerate() {
        let (w, h) = (cam.width as f64, cam.height as f64);
        let mut boxes = [false; 4];
        for per_pose in &s.true_corners {
            for q in per_pose[ci].iter().flatten() {
                let left = q[0] < CORNER_BOX_FRAC * w;
                let right = q[0] > (1.0 - CORNER_BOX_FRAC) * w;
                let top = q[1] < CORNER_BOX_FRAC * h;
                let bottom = q[1] > (1.0 - CORNER_BOX_FRAC) * h;
                for (k, hit) in [left && top, right && top, left && bottom, right && bottom]
                    .into_iter()
                    .enumerate()
                {
                    boxes[k] |= hit;
                }
            }
        }
        assert!(
            boxes.iter().all(|&b| b),
            "camera {}: image corners covered (TL, TR, BL, BR) = {boxes:?}",
            cam.id
        );
    }
    for p in &s.poses {
        assert!(
            (5.0 - 1e-9..=60.0 + 1e-9).contains(&p.tilt_deg),
            "pose {}: tilt {} outside 5–60°",
            p.frame,
            p.tilt_deg
        );
    }
    // Co-visibility graph (cameras linked when they share a frame) must be connected.
    let n = cams.len();
    let mut reach = vec![false; n];
    reach[0] = true;
    for _ in 0..n {
        for f in s.poses.iter().map(|p| p.frame) {
            let seen: Vec<usize> = s
                .observations
                .iter()
                .filter(|o| o.frame == f)
                .map(|o| o.camera as usize)
                .collect();
            if seen.iter().any(|&c| reach[c]) {
                for c in seen {
                    reach[c] = true;
                }
            }
        }
    }
    assert!(
        reach.iter().all(|&r| r),
        "co-visibility not connected: {reach:?}"
    );
    let shared = s
        .poses
        .iter()
        .filter(|p| s.observations.iter().filter(|o| o.frame == p.frame).count() >= 2)
        .count();
    assert!(
        shared * 2 >= s.poses.len(),
        "only {shared} of {} poses are seen by ≥ 2 cameras",
        s.poses.len()
    );
}

#[test]
fn files_parse_and_mrcal_agrees() {
    let warp = BoardWarp {
        kx_m: 0.0015,
        ky_m: -0.001,
    };
    let s = small_array(0.0, warp);
    let dir = tmp_dir("render-session");
    s.write_files(&dir).unwrap();
    let ds = Dataset::load(&dir.join("observations.json")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(ds.cameras.len(), 8);
    assert_eq!(ds.observations.len(), s.observations.len());
    for o in &s.observations {
        assert!(o.corners.iter().flatten().count() >= 12);
    }
    if !have_mrcal("files_parse_and_mrcal_agrees") {
        return;
    }
    // 1. score.py on the truth cameramodels: zero error by construction, if mrcal reads our
    //    files the way we wrote them.
    let out = Command::new(PYTHON)
        .arg(score_py())
        .arg(dir.join("observations.json"))
        .arg(dir.join("truth"))
        .arg("--truth")
        .arg(dir.join("truth.json"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "score.py failed: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    let met: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    eprintln!("score.py: {stdout}");
    for (key, tol) in [
        ("focal_err_pct", SCORE_ZERO_TOL),
        ("pp_err_px", SCORE_ZERO_TOL),
        ("rot_err_deg", SCORE_ZERO_TOL),
        ("trans_err_mm", SCORE_ZERO_TOL),
        ("diff_strict_worst_px", SCORE_ZERO_TOL),
        ("diff_strict_worst_observed_px", SCORE_ZERO_TOL),
        ("diff_fit_worst_px", SCORE_FIT_TOL_PX),
    ] {
        let v = met[key].as_f64().unwrap_or(f64::NAN);
        assert!(v.abs() <= tol, "score.py {key} = {v}, tol {tol:e}");
    }
    // 2. mrcal projects the (warped) truth board through the truth models to our observations.
    let script = r#"
import json, sys, numpy as np, mrcal
d = sys.argv[1]
ds = json.load(open(d + '/observations.json')); tr = json.load(open(d + '/truth.json'))
b = ds['board']; w = tr['board_warp']
obj = mrcal.ref_calibration_object(b['cols'], b['rows'], b['spacing_m'],
                                   calobject_warp=np.array((w['kx_m'], w['ky_m'])))
poses = {p['frame']: np.r_[p['rt_rig_from_board']['rodrigues'], p['rt_rig_from_board']['translation']]
         for p in tr['board_poses']}
models = {c['id']: mrcal.cameramodel(d + '/truth/camera-%d.cameramodel' % c['id']) for c in ds['cameras']}
worst = 0.0; n = 0
for o in ds['observations']:
    m = models[o['camera']]
    p_rig = mrcal.transform_point_rt(poses[o['frame']], obj.reshape(-1, 3))
    p_cam = mrcal.transform_point_rt(m.extrinsics_rt_fromref(), p_rig)
    q = mrcal.project(p_cam, *m.intrinsics())
    for qq, c in zip(q, o['corners']):
        if c is not None:
            worst = max(worst, float(np.max(np.abs(qq - np.array(c))))); n += 1
print(json.dumps(dict(worst=worst, n=n)))
"#;
    let out = Command::new(PYTHON)
        .args(["-c", script])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "mrcal projection check failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let worst = v["worst"].as_f64().unwrap();
    eprintln!("mrcal reprojection of truth: {stdout}");
    assert!(v["n"].as_u64().unwrap() > 1000, "{stdout}");
    assert!(
        worst <= REPROJECTION_TOL_PX,
        "mrcal vs observations.json: worst {worst} px, tol {REPROJECTION_TOL_PX}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn writes_images_and_aprilgrid_sessions() {
    let lens = parallax_calib::Lens::new(
        parallax_calib::LensModelKind::Pinhole,
        vec![200.0, 200.0, 119.5, 89.5],
    )
    .unwrap();
    let mut o = SimSessionOptions::mono(lens, 240, 180);
    o.target = Target::Aprilgrid {
        tag_rows: 3,
        tag_cols: 3,
        tag_size_m: 0.04,
        spacing_ratio: 0.3,
        first_id: 0,
    };
    o.dance.n_poses = 4;
    let s = SimSession::new(o).unwrap();
    let dir = tmp_dir("render-session-img");
    let n = s.write(&dir).unwrap();
    assert_eq!(n, 4);
    let (w, h, ch, px) =
        parallax_sim::session::files::read_png(&dir.join("cams/0/000002.png")).unwrap();
    assert_eq!((w, h, ch), (240, 180, 1));
    let (lo, hi) = (px.iter().min().unwrap(), px.iter().max().unwrap());
    assert!(hi - lo > 100, "image has no contrast: {lo}..{hi}");
    let _ = std::fs::remove_dir_all(&dir);
}
