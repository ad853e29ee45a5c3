//! The real path end to end on a small simulated rig: a calibration session and a scene session
//! recorded through the daemon's HTTP API (sim backend, studio shows chosen by the session
//! kind), `calibrate --session` on the first recording, `recon --dataset REC --calibration CAL
//! --remove-box B` on the second. No truth file is read before scoring; then the removal is
//! scored against the studio's object-free room, and compared with the same reconstruction
//! through the simulator's exact cameras (the truth cameramodels as the calibration): the
//! capture → calibrate path must cost at most [`MAX_LOSS_VS_TRUE_CAMERAS_DB`].
//!
//! The same recording and calibration then go through `recon --surface`, with and without the
//! removal box: each writes a closed-where-it-can mesh (OUT/mesh.ply) inside the recording's
//! box in the calibrated rig frame (metres), and the removal run its masks and inpaintings.
//!
//! Small sizes (4 cameras of 320×240, 16 poses, 4 scene framesets, 64 px views, a short
//! training) so it runs in a debug build.

use std::path::{Path, PathBuf};
use std::process::Command;

mod daemon_support;

use parallax::cli::daemon::{daemon_state, studio_options, SimFrames};
use parallax::cli::demo::{record_session, score_removal, LocalDaemon};
use parallax_calib::calibration::CalibrateOptions;
use parallax_calib::session::{self, SessionOptions};
use parallax_calib::{LensModelKind, Target};
use parallax_core::Rig;

use daemon_support::CAMERAS;
/// Enough board poses for 4 cameras' OPENCV8 models with a few framesets to spare.
const POSES: usize = 16;
const SCENE_FRAMESETS: usize = 4;
/// Reconstruction views: 320 / 5.
const VIEW_WIDTH: u32 = 64;
const STEPS: &str = "300";
const GRID: &str = "32";
/// Calibrated cameras instead of the exact ones move a 64 px view's rays by a few hundredths
/// of a pixel (calibration error at 320 px, scaled by 1/5): far below what changes a removal.
/// The rest of the difference is the training run's sensitivity to its inputs.
const MAX_LOSS_VS_TRUE_CAMERAS_DB: f64 = 0.5;
/// A removal that fills the crate's region with something like the room behind it: far above
/// a blank or mean-colour fill of a textured background (measured below 15 dB).
const MIN_MASKED_PSNR_DB: f64 = 18.0;
/// The surface runs: a short training on a coarse grid (34 cm voxels over the 10.7 m box the
/// depth range gives; the 0.7 m crate is two voxels, too few to resolve: the crate's removal
/// is not scored here).
const SURFACE_STEPS: &str = "150";
const SURFACE_GRID: &str = "32";
/// The mesh's vertices lie in the recording's scene box (the SDF's grid) up to rounding.
const BOX_TOL_M: f64 = 1e-3;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn target_path() -> PathBuf {
    repo("calib/targets/checkerboard-11x8-40mm.toml")
}

/// The crate's box in the rig frame (the user's input, as the demo draws it).
fn remove_box(rig: &Rig) -> String {
    let (lo, hi) = parallax_sim::session::studio::removable_box_in_rig(rig)
        .unwrap()
        .expect("the room has a removable object");
    let a = lo.map(|v| v - 0.05);
    let b = hi.map(|v| v + 0.05);
    format!("{},{},{},{},{},{}", a[0], a[1], a[2], b[0], b[1], b[2])
}

fn recon(scene: &Path, calibration: &Path, bx: &str, out: &Path) {
    let o = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["recon", "--dataset"])
        .arg(scene)
        .arg("--calibration")
        .arg(calibration)
        .arg(format!("--remove-box={bx}"))
        .args(["--width", &VIEW_WIDTH.to_string()])
        .args([
            "--depth-range",
            "0.5,7",
            "--steps",
            STEPS,
            "--grid",
            GRID,
            "--out",
        ])
        .arg(out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "recon failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn recon_surface(
    scene: &Path,
    calibration: &Path,
    bx: Option<&str>,
    out: &Path,
) -> serde_json::Value {
    let mut c = Command::new(env!("CARGO_BIN_EXE_parallax"));
    c.args(["recon", "--surface", "--dataset"])
        .arg(scene)
        .arg("--calibration")
        .arg(calibration)
        .args(["--width", &VIEW_WIDTH.to_string()])
        .args([
            "--depth-range",
            "0.5,7",
            "--steps",
            SURFACE_STEPS,
            "--grid",
            SURFACE_GRID,
            "--out",
        ])
        .arg(out);
    if let Some(b) = bx {
        c.arg(format!("--remove-box={b}"));
    }
    let o = c.output().unwrap();
    assert!(
        o.status.success(),
        "recon --surface failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap()
}

/// Checks a surface run's metrics.json and mesh.
fn check_surface(m: &serde_json::Value, out: &Path) {
    assert_eq!(m["method"], "neus_sdf_grid", "{m}");
    let used = &m["cameras"]["recording"];
    assert_eq!(used["framesets_used"], SCENE_FRAMESETS, "{m}");
    let mesh = parallax_recon::surface::mesh::read_ply_positions(&out.join("mesh.ply")).unwrap();
    assert!(!mesh.triangles.is_empty(), "empty mesh: {m}");
    assert_eq!(m["mesh"]["vertices"], mesh.positions.len());
    assert_eq!(m["mesh"]["nonmanifold_edges"], 0, "{m}");
    assert!(out.join("mesh.obj").is_file() && out.join("mesh.png").is_file());
    assert!(
        m["heldout_psnr_db"].as_f64().is_some_and(f64::is_finite),
        "{m}"
    );
    // World frame and units: the recording's box (the calibrated rig frame, metres).
    let sb = &used["scene_box"];
    for p in &mesh.positions {
        for k in 0..3 {
            let (lo, hi) = (
                sb["min"][k].as_f64().unwrap(),
                sb["max"][k].as_f64().unwrap(),
            );
            let v = p[k] as f64;
            assert!(
                v >= lo - BOX_TOL_M && v <= hi + BOX_TOL_M,
                "vertex {p:?} outside the scene box {sb}"
            );
        }
    }
}

#[test]
fn daemon_recordings_calibrate_and_reconstruct_with_removal() {
    let tmp = tmp_dir("daemon-rec-recon");
    let rig = daemon_support::small_array(
        "daemonrec",
        "DR",
        "lens_jitter = { focal_rel = 0.01, center_px = 2.0, distortion_abs = 0.002 }\n\
         pose_jitter = { rot_deg = 0.3, trans_mm = 0.6 }\n",
    );
    let studio = studio_options(SimFrames::Studio, POSES, Some(&target_path())).unwrap();
    let state = daemon_state(
        rig.clone(),
        tmp.join("sessions"),
        1.0,
        false,
        &studio,
        |_| Ok(None),
    )
    .unwrap();
    assert!(state.studio.is_some(), "a sim rig gets the studio");
    let daemon = LocalDaemon::start(state).unwrap();
    let cal_rec = record_session(&daemon.client, "cal", "calibration", POSES).unwrap();
    let scene = record_session(&daemon.client, "scene", "scene", SCENE_FRAMESETS).unwrap();
    daemon.shutdown().unwrap();

    // Calibrate from the recording with its own rig copy.
    let cal = tmp.join("cal");
    let out = session::run(
        &cal_rec,
        &cal,
        &SessionOptions {
            target: Target::load(&target_path()).unwrap(),
            rig: None,
            focal_px: None,
            calibrate: CalibrateOptions {
                lens_model: Some(LensModelKind::OpenCv8),
                ..Default::default()
            },
        },
    )
    .unwrap_or_else(|e| panic!("calibrating {}: {e}", cal_rec.display()));
    let r = out.report.recording.as_ref().expect("recording counts");
    assert_eq!(r.framesets_used, POSES, "every dance frameset calibrates");
    assert_eq!(out.calibration.models.len(), CAMERAS);

    let bx = remove_box(&rig);
    let with_cal = tmp.join("recon-cal");
    recon(&scene, &cal, &bx, &with_cal);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(with_cal.join("metrics.json")).unwrap())
            .unwrap();
    let used = &m["cameras"]["recording"];
    assert_eq!(used["framesets_used"], SCENE_FRAMESETS, "{m}");
    assert_eq!(used["views"], SCENE_FRAMESETS * CAMERAS, "{m}");
    assert!(
        m["removal"].is_null(),
        "no truth reaches the reconstruction of a recording: {m}"
    );

    // Scoring: the truth from here on only.
    let truth_cams = cal_rec
        .join(parallax_sim::session::studio::TRUTH_DIR)
        .join("truth");
    let with_truth = tmp.join("recon-truth");
    recon(&scene, &truth_cams, &bx, &with_truth);
    let a = score_removal(&scene, &with_cal).unwrap();
    let b = score_removal(&scene, &with_truth).unwrap();
    eprintln!(
        "masked PSNR: calibrated cameras {:.2} dB, true cameras {:.2} dB, inpainting alone \
         {:.2} dB ({} test views)",
        a.psnr_masked_db, b.psnr_masked_db, a.inpaint_only_psnr_masked_db, a.views
    );
    assert!(
        a.psnr_masked_db >= MIN_MASKED_PSNR_DB,
        "calibrated: {:.2} dB < {MIN_MASKED_PSNR_DB} dB",
        a.psnr_masked_db
    );
    assert!(
        a.psnr_masked_db >= b.psnr_masked_db - MAX_LOSS_VS_TRUE_CAMERAS_DB,
        "calibrated {:.2} dB vs true cameras {:.2} dB: loss > {MAX_LOSS_VS_TRUE_CAMERAS_DB} dB",
        a.psnr_masked_db,
        b.psnr_masked_db
    );

    // Surfaces of the same recording and calibration, with and without the crate.
    let whole = tmp.join("surface");
    let m = recon_surface(&scene, &cal, None, &whole);
    check_surface(&m, &whole);
    assert!(m.get("removal_box").is_none(), "{m}");
    let removed = tmp.join("surface-removed");
    let m = recon_surface(&scene, &cal, Some(&bx), &removed);
    check_surface(&m, &removed);
    assert!(m["removal_box"].is_object(), "{m}");
    assert_eq!(m["inpainter"], "patchmatch", "{m}");
    for d in ["masks", "inpainted"] {
        assert!(removed.join(d).is_dir(), "no {d}/ in {}", removed.display());
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
