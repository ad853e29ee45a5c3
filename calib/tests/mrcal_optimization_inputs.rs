//! Our `.cameramodel` files carry mrcal's `optimization_inputs`, and mrcal reads them as the
//! problem we solved: `mrcal.optimizer_callback` at the stored state gives our residuals, and
//! `mrcal.projection_uncertainty` agrees with our uncertainty module.
//!
//! σ convention, like with like: both sides report the *worst-direction* standard deviation
//! (sqrt of the largest eigenvalue of the 2×2 projection covariance; mrcal's
//! `what='worstdirection-stdev'`; mrcal's default `what` is the covariance and its tools plot
//! `'rms-stdev'`), at infinity (`atinfinity=True`), and the same input noise σ (ours,
//! `cost/(m − n)`, passed as `observed_pixel_uncertainty`; mrcal would otherwise take the
//! standard deviation of all board residuals, missing corners' zeros included).
//!
//! Needs a Python with mrcal (`PARALLAX_PYTHON`, else `/usr/bin/python3`, else `python3`);
//! skips without one, fails under `PARALLAX_REQUIRE_TOOLS=1`.

use std::path::PathBuf;
use std::process::Command;

use parallax_calib::calibration::fit::WarpMode;
use parallax_calib::calibration::{calibrate, CalibrateOptions};
use parallax_calib::dataset::synth::{generate, SynthOptions};
use parallax_calib::dataset::Board;
use parallax_calib::{uncertainty, Lens, LensModelKind};

/// Both sides propagate the same Gaussian noise through the same linearised problem; what
/// differs is mrcal's parameter scaling and its sparse factorisation, so σ should agree far
/// better than this. The issue's acceptance bound.
const SIGMA_REL_TOL: f64 = 0.10;

/// The stored state is our optimum: the residual RMS mrcal computes from the inputs must be
/// ours up to the 17-digit round trip of the numbers.
const RMS_REL_TOL: f64 = 1e-9;

/// Query points sit this fraction inside the bounding box of a camera's observed corners.
const INSET_FRAC: f64 = 0.1;

fn python_with_mrcal() -> Option<PathBuf> {
    let mut cands: Vec<PathBuf> = Vec::new();
    if let Some(p) = std::env::var_os("PARALLAX_PYTHON") {
        cands.push(p.into());
    }
    cands.push("/usr/bin/python3".into());
    cands.push("python3".into());
    let found = cands.into_iter().find(|p| {
        Command::new(p)
            .args(["-c", "import mrcal"])
            .output()
            .is_ok_and(|o| o.status.success())
    });
    if found.is_none() {
        assert!(
            !std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1"),
            "PARALLAX_REQUIRE_TOOLS=1 but no Python imports mrcal (apt-get install python3-mrcal)"
        );
        eprintln!("skipping: no Python with mrcal (PARALLAX_PYTHON, /usr/bin/python3, python3)");
    }
    found
}

/// argv: model files…, then `--`, then per query `icam x y z` (camera-frame direction), then
/// `--sigma` σ. Prints `rms <value> <n_inliers>` once, then one line per query:
/// `<worst σ with our noise> <worst σ with mrcal's own noise>`.
const CHECK: &str = r#"
import sys, numpy as np, mrcal
argv = sys.argv[1:]
sep = argv.index('--'); isig = argv.index('--sigma')
files = argv[:sep]; q = argv[sep+1:isig]; sigma = float(argv[isig+1])
models = [mrcal.cameramodel(f) for f in files]
oi = models[0].optimization_inputs()
assert oi is not None, "no optimization_inputs"
for m in models[1:]:
    assert m.optimization_inputs() is not None
# Residuals at the stored state, no iterations.
x = mrcal.optimizer_callback(**oi, no_jacobian=True, no_factorization=True)[1]
nb = mrcal.num_measurements_boards(**oi)
w = oi['observations_board'][..., 2]
ninl = int((w > 0).sum())
print('rms', np.sqrt(np.sum(x[:nb]**2) / (2*ninl)), ninl, len(x) - nb)
for k in range(0, len(q), 4):
    icam = int(q[k]); v = np.array([float(t) for t in q[k+1:k+4]])
    a = mrcal.projection_uncertainty(v, models[icam], atinfinity=True,
            what='worstdirection-stdev', observed_pixel_uncertainty=sigma)
    b = mrcal.projection_uncertainty(v, models[icam], atinfinity=True,
            what='worstdirection-stdev')
    print(float(a), float(b))
"#;

#[test]
fn mrcal_reads_our_solve_and_agrees_on_uncertainty() {
    let Some(py) = python_with_mrcal() else {
        return;
    };
    check_against_mrcal(&py, 2, 1101, true);
}

/// One camera has no extrinsics; mrcal's uncertainty refuses a problem whose flag says they are
/// fixed, so the file must say what mrcal's own mono calibrations say.
#[test]
fn mrcal_agrees_on_a_mono_calibration() {
    let Some(py) = python_with_mrcal() else {
        return;
    };
    check_against_mrcal(&py, 1, 1102, false);
}

/// Solves a seeded synthetic rig of `cameras`, writes it, and checks mrcal's view of it (with
/// `tools`: also mrcal's command-line tools on the files).
fn check_against_mrcal(py: &std::path::Path, cameras: usize, seed: u64, tools: bool) {
    // A small rig with real distortion, noise, and a warped board estimated.
    let (ds, _) = generate(&SynthOptions {
        cameras,
        grid_cols: cameras.min(2),
        frames: 14,
        lens: Lens::new(
            LensModelKind::OpenCv4,
            vec![1000.0, 1000.0, 639.5, 479.5, -0.12, 0.04, 5e-4, -3e-4],
        )
        .unwrap(),
        board: Board {
            rows: 8,
            cols: 10,
            spacing_m: 0.04,
        },
        seed,
        ..SynthOptions::default()
    });
    // The rig-design extrinsic prior is not something mrcal can represent: leave it off so
    // both sides describe the same problem.
    let opts = CalibrateOptions {
        lens_model: Some(LensModelKind::OpenCv4),
        use_rig_prior: false,
        warp: WarpMode::On,
        ..CalibrateOptions::default()
    };
    let cal = calibrate(&ds, &opts).unwrap();
    let dir = std::env::temp_dir().join(format!(
        "parallax-mrcal-oi-{cameras}-{}",
        std::process::id()
    ));
    cal.write(&dir).unwrap();
    let files: Vec<String> = cal
        .report
        .cameras
        .iter()
        .map(|c| {
            dir.join(format!("camera-{}.cameramodel", c.id))
                .display()
                .to_string()
        })
        .collect();
    // Our own reader accepts what we wrote (the bytes literal included).
    for f in &files {
        parallax_calib::cameramodel::CameraModel::read(std::path::Path::new(f)).unwrap();
    }

    let fit = &cal.fit;
    let cov = uncertainty::covariance(fit).expect("JᵀJ is regular");
    let sigma = fit.sigma2().sqrt();
    let mut queries: Vec<(usize, [f64; 2], f64, [f64; 3])> = Vec::new();
    for (c, spec) in ds.cameras.iter().enumerate() {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for o in fit.meas.obs.iter().filter(|o| o.camera == c) {
            for (k, &(_, q)) in o.points.iter().enumerate() {
                if o.inlier[k] {
                    for a in 0..2 {
                        lo[a] = lo[a].min(q[a]);
                        hi[a] = hi[a].max(q[a]);
                    }
                }
            }
        }
        let at = |fx: f64, fy: f64| [lo[0] + (hi[0] - lo[0]) * fx, lo[1] + (hi[1] - lo[1]) * fy];
        let (a, b) = (INSET_FRAC, 1.0 - INSET_FRAC);
        let centre = [
            (spec.image_width as f64 - 1.0) / 2.0,
            (spec.image_height as f64 - 1.0) / 2.0,
        ];
        for q in [
            centre,
            at(0.5, 0.5),
            at(0.25, 0.5),
            at(a, a),
            at(b, a),
            at(a, b),
            at(b, b),
        ] {
            let lens = &fit.state.lenses[fit.cfg.intrinsics_group[c]];
            let v = parallax_calib::seed::unproject_for_seed(lens, q)
                .unwrap()
                .normalize();
            let s = uncertainty::projection_sigma(fit, &cov, c, v);
            queries.push((c, q, s, v.to_array()));
        }
    }

    let mut cmd = Command::new(py);
    cmd.args(["-c", CHECK]).args(&files).arg("--");
    for (c, _, _, v) in &queries {
        cmd.arg(c.to_string());
        for x in v {
            cmd.arg(format!("{x:?}"));
        }
    }
    cmd.args(["--sigma", &format!("{sigma:?}")]);
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "mrcal check failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut lines = stdout.lines();
    let rms_line: Vec<&str> = lines.next().unwrap().split_whitespace().collect();
    let mrcal_rms: f64 = rms_line[1].parse().unwrap();
    let mrcal_ninl: usize = rms_line[2].parse().unwrap();
    let n_extra: usize = rms_line[3].parse().unwrap();
    let ours_rms = cal.report.rms_px;
    eprintln!(
        "residual RMS: ours {ours_rms:.9} px, mrcal {mrcal_rms:.9} px over {mrcal_ninl} corners \
         ({n_extra} non-board measurements)"
    );
    assert_eq!(mrcal_ninl, fit.meas.num_inliers(), "inlier corners");
    assert_eq!(
        n_extra, 0,
        "mrcal sees regularisation terms we did not solve with"
    );
    assert!(
        ((mrcal_rms - ours_rms) / ours_rms).abs() < RMS_REL_TOL,
        "mrcal's residual RMS {mrcal_rms} vs ours {ours_rms}: the inputs do not describe our problem"
    );
    eprintln!("noise σ (ours, passed to mrcal) {sigma:.4} px");
    eprintln!("cam  u       v       ours σ   mrcal σ  mrcal σ (its own noise)  ratio");
    for ((c, q, ours, _), line) in queries.iter().zip(lines) {
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        let ratio = ours / v[0];
        eprintln!(
            "{c}  {:7.1} {:7.1} {ours:.5}  {:.5}  {:.5}  {ratio:.4}",
            q[0], q[1], v[0], v[1]
        );
        assert!(
            (ratio - 1.0).abs() <= SIGMA_REL_TOL,
            "camera {c} at ({:.1}, {:.1}): ours σ {ours:.5} px vs mrcal {:.5} px",
            q[0],
            q[1],
            v[0]
        );
    }

    if !tools {
        let _ = std::fs::remove_dir_all(&dir);
        return;
    }
    // The tools users run on a calibration: the uncertainty map of camera 0, and the diff
    // (with uncertainties) between this solve and an OPENCV5 solve of the same data.
    let cal5 = calibrate(
        &ds,
        &CalibrateOptions {
            lens_model: Some(LensModelKind::OpenCv5),
            ..opts.clone()
        },
    )
    .unwrap();
    let dir5 = dir.join("opencv5");
    cal5.write(&dir5).unwrap();
    let other = dir5
        .join(format!("camera-{}.cameramodel", cal5.report.cameras[0].id))
        .display()
        .to_string();
    let png_u = dir.join("uncertainty.png").display().to_string();
    let png_d = dir.join("diff.png").display().to_string();
    for (tool, args) in [
        (
            "mrcal-show-projection-uncertainty",
            vec!["--hardcopy", &png_u, &files[0]],
        ),
        (
            "mrcal-show-projection-diff",
            vec!["--hardcopy", &png_d, &files[0], &other],
        ),
    ] {
        let Some(path) = find_tool(tool) else {
            assert!(
                !std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1"),
                "PARALLAX_REQUIRE_TOOLS=1 but {tool} is not on PATH (apt-get install mrcal)"
            );
            eprintln!("skipping {tool}: not on PATH");
            continue;
        };
        let out = Command::new(py).arg(&path).args(&args).output().unwrap();
        assert!(
            out.status.success(),
            "{tool} {args:?} failed:\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let png = args[1];
        let size = std::fs::metadata(png).map(|m| m.len()).unwrap_or(0);
        assert!(size > 0, "{tool} wrote no plot to {png}");
        eprintln!("{tool}: ok ({size} bytes of plot)");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `name` in a `PATH` directory.
fn find_tool(name: &str) -> Option<PathBuf> {
    std::env::split_paths(&std::env::var_os("PATH")?)
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}
