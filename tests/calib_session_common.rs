//! Shared by the `calib_session_*` end-to-end tests: a simulated session from a rig file at
//! reduced resolution → images on disk → `parallax_calib::session::run` → errors vs truth.

#![allow(dead_code)]

use parallax_calib::calibration::truth::{score, Score, Truth};
use parallax_calib::calibration::CalibrateOptions;
use parallax_calib::session::{self, SessionOptions, SessionOutput};
use parallax_calib::LensModelKind;
use parallax_core::rig::Rig;
use parallax_sim::session::{SimSession, SimSessionOptions};
use std::path::{Path, PathBuf};

pub fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Path of a file in the repository.
pub fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Scales every camera to `width` (a binned sensor: focal and principal point scale, pixel
/// centres at integers: c' = (c + 0.5)·s − 0.5).
pub fn scale_cameras(o: &mut SimSessionOptions, width: u32) {
    for c in &mut o.cameras {
        let s = width as f64 / c.width as f64;
        for (i, p) in c.lens.params.iter_mut().enumerate().take(4) {
            *p = if i < 2 { *p * s } else { (*p + 0.5) * s - 0.5 };
        }
        c.focal_estimate_px *= s;
        c.height = (c.height as f64 * s).round() as u32;
        c.width = width;
    }
}

/// Simulates `rig` at `width` px with `poses` board poses into `dir` (images + truth).
pub fn simulate(rig: &Rig, width: u32, poses: usize, dir: &Path) -> SimSession {
    simulate_with(rig, width, poses, dir, session_target())
}

/// [`simulate`] with another board.
pub fn simulate_with(
    rig: &Rig,
    width: u32,
    poses: usize,
    dir: &Path,
    target: parallax_calib::Target,
) -> SimSession {
    let mut o = SimSessionOptions::from_rig(rig).unwrap();
    o.target = target;
    scale_cameras(&mut o, width);
    o.dance.n_poses = poses;
    let s = SimSession::new(o).unwrap();
    s.write(dir).unwrap();
    s
}

/// The asymmetric 11x8 board: its colours orient it, so all cameras number corners alike.
pub fn session_target() -> parallax_calib::Target {
    parallax_calib::Target::load(&repo("calib/targets/checkerboard-11x8-40mm.toml")).unwrap()
}

/// Runs the session pipeline on `dir` with the rig file and the bench chessboard.
pub fn calibrate_session(
    dir: &Path,
    out: &Path,
    rig: &Rig,
    lens_model: Option<LensModelKind>,
) -> SessionOutput {
    calibrate_session_with(dir, out, Some(rig), lens_model, session_target())
}

/// [`calibrate_session`] with another board, and optionally without the rig file's priors.
pub fn calibrate_session_with(
    dir: &Path,
    out: &Path,
    rig: Option<&Rig>,
    lens_model: Option<LensModelKind>,
    target: parallax_calib::Target,
) -> SessionOutput {
    session::run(
        dir,
        out,
        &SessionOptions {
            target,
            rig,
            focal_px: None,
            calibrate: CalibrateOptions {
                lens_model,
                ..Default::default()
            },
        },
    )
    .unwrap()
}

/// Scores the session's calibration against the simulator's truth.json.
pub fn score_against_truth(sim_dir: &Path, out: &SessionOutput) -> Score {
    let truth = Truth::load(&sim_dir.join("truth.json")).unwrap();
    score(&out.dataset, &truth, &out.calibration.models)
}

/// Every output the brief lists exists.
pub fn assert_outputs(out: &Path, ids: &[i64], exports: &[&str]) {
    let mut want: Vec<PathBuf> = vec![
        out.join("observations.json"),
        out.join("calibration.json"),
        out.join("report/report.json"),
    ];
    for id in ids {
        want.push(out.join(format!("camera-{id}.cameramodel")));
        for m in ["residual", "coverage", "uncertainty"] {
            want.push(out.join(format!("report/camera-{id}-{m}.png")));
        }
    }
    for e in exports {
        want.push(out.join(e));
    }
    for p in want {
        assert!(p.exists(), "missing output {}", p.display());
    }
}

/// Prints the score and asserts each worst-camera metric within its tolerance.
pub fn assert_score(
    name: &str,
    s: &Score,
    focal_pct: f64,
    pp_px: f64,
    rot_deg: f64,
    trans_mm: f64,
    diff_px: f64,
) {
    eprintln!(
        "{name}: focal {:.4} % pp {:.3} px rot {:?} deg trans {:?} mm diff worst-observed {:.4} px median {:.4} px",
        s.focal_err_pct, s.pp_err_px, s.rot_err_deg, s.trans_err_mm, s.diff_fit_worst_observed_px, s.diff_fit_median_px
    );
    for c in &s.cams {
        eprintln!(
            "  camera {}: focal {:.4} % pp {:.3} px rot {:.4} deg trans {:.3} mm",
            c.id, c.focal_err_pct, c.pp_err_px, c.rot_err_deg, c.trans_err_mm
        );
    }
    let check = |what: &str, v: f64, tol: f64| {
        assert!(v <= tol, "{name}: {what} = {v} > tol {tol}");
    };
    check("focal error %", s.focal_err_pct, focal_pct);
    check("principal point error px", s.pp_err_px, pp_px);
    if let Some(r) = s.rot_err_deg {
        check("extrinsic rotation error deg", r, rot_deg);
    }
    if let Some(t) = s.trans_err_mm {
        check("extrinsic translation error mm", t, trans_mm);
    }
    check(
        "projection diff (worst observed cell) px",
        s.diff_fit_worst_observed_px,
        diff_px,
    );
}
