//! The light field on a CALIBRATED array, the real path: rigs/sim-planar-4x2.toml's dance →
//! `parallax_calib::session::run` (default lens model) → the simulator's room through the same
//! (jittered) cameras as one frameset → `parallax rectify --downsample 2` → `parallax
//! lightfield render --rectified --view ID`: one camera rendered from the seven others, their
//! disparity estimated without it, scored against its own rectified image.
//!
//! What it shows: the disparity the matcher finds on rectified real-path images is worth
//! something — the render beats the same blend through one fronto-parallel plane (each
//! source's median disparity) — and the held-out view reaches a stated PSNR. The simulated
//! centres sit off their rows by up to the rig's 2 mm tolerance, so the cost samples follow
//! each pair's epipolar curve (seed 003 §9.4, recon/src/lightfield/disparity.rs).

mod calib_session_common;
use calib_session_common::*;
use clap::Parser;
use parallax_core::rig::Rig;
use parallax_sim::render::{RayMap, Scene};
use parallax_sim::session::scene::{rig_pose, SceneCamera};
use parallax_sim::session::{SimSession, SimSessionOptions};
use serde_json::Value;
use std::path::Path;

/// Calibration images: the width rectify_calibrated.rs calibrates at (corners stay ≥ 7 px
/// squares on the tilted boards).
const WIDTH: u32 = 512;
const POSES: usize = 16;
/// Rectified images at 256x192: the light field's cost volume is 4x smaller.
const DOWNSAMPLE: &str = "2";
/// The held-out camera: row 0, column 1 of the 4x2 array (an edge view: the other three of
/// its row and the row below surround it on three sides).
const HELD_OUT_CAMERA: u32 = 1;
/// What the estimated disparity must add over a one-plane blend of the same sources. The
/// room spans 1.5–5 m in view: one plane misplaces every source by pixels away from its depth
/// (measured: 44.4 dB with the estimated disparity, 34.0 dB through one plane, 256x192).
const MIN_GAIN_OVER_ONE_PLANE_DB: f64 = 4.0;
/// Held-out PSNR bar: the measured 44.4 dB less 6 dB for other seeds, lenses and a model the
/// calibration picks differently; the one-plane control (34 dB) stays below it.
const MIN_HELD_OUT_PSNR_DB: f64 = 38.0;

fn cli(args: &[String]) {
    let mut argv = vec!["parallax".to_string()];
    argv.extend_from_slice(args);
    parallax::cli::run(parallax::cli::Cli::try_parse_from(argv).unwrap()).unwrap();
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn rectified_array_renders_a_held_out_camera_from_estimated_disparity() {
    let rig = Rig::load(repo("rigs/sim-planar-4x2.toml")).unwrap();
    let dir = tmp_dir("lf-rect");
    let (sim_dir, cal_dir, scene_dir, rdir, odir) = (
        dir.join("sim"),
        dir.join("cal"),
        dir.join("scene"),
        dir.join("rect"),
        dir.join("render"),
    );
    // The dance and its calibration (default lens model, the rig file's priors).
    let mut o = SimSessionOptions::from_rig(&rig).unwrap();
    o.target = session_target();
    scale_cameras(&mut o, WIDTH);
    o.dance.n_poses = POSES;
    let cameras = o.cameras.clone();
    SimSession::new(o).unwrap().write(&sim_dir).unwrap();
    calibrate_session(&sim_dir, &cal_dir, &rig, None);

    // One frameset of the room through the same true cameras, the array placed as the scene
    // writer places a rig (centroid 2.6 m from the room's crate, looking at it).
    let placement: Vec<SceneCamera> = cameras
        .iter()
        .map(|c| {
            SceneCamera::from_lens(
                &c.id.to_string(),
                &c.lens,
                c.cam_from_rig,
                c.width,
                c.height,
                None,
            )
            .unwrap()
        })
        .collect();
    let world_from_rig = rig_pose(&placement, 0, 1, 0.0);
    let room = Scene::room(rig.sim.as_ref().map_or(0, |s| s.seed), false);
    std::fs::create_dir_all(&scene_dir).unwrap();
    for c in &cameras {
        let rays = RayMap::new(&c.lens, c.width, c.height, true);
        let frame = room.render(&rays, &world_from_rig.compose(&c.cam_from_rig.inverse()), 2);
        let img = frame.rgb.to_u8();
        parallax_calib::detect::imageio::save_png_u8(
            &scene_dir.join(format!("camera-{}.png", c.id)),
            img.width,
            img.height,
            img.channels,
            &img.data,
        )
        .unwrap();
    }

    cli(&[
        "rectify".into(),
        "--calibration".into(),
        s(&cal_dir),
        "--images".into(),
        s(&scene_dir),
        "--out".into(),
        s(&rdir),
        "--downsample".into(),
        DOWNSAMPLE.into(),
    ]);
    let rect: Value =
        serde_json::from_str(&std::fs::read_to_string(rdir.join("rectification.json")).unwrap())
            .unwrap();
    assert_eq!(rect["downsample"], 2);
    assert_eq!(
        rect["width"],
        WIDTH / 2,
        "rectification.json describes the written images"
    );
    // The nearest partners (the bars were measured with them; the CLI's default `line` matches
    // every view on the row and column: more pairs, more time in a debug build).
    cli(&[
        "lightfield".into(),
        "render".into(),
        "--rectified".into(),
        s(&rdir),
        "--view".into(),
        HELD_OUT_CAMERA.to_string(),
        "--partners".into(),
        "nearest".into(),
        "--out".into(),
        s(&odir),
    ]);
    let r: Value =
        serde_json::from_str(&std::fs::read_to_string(odir.join("render.json")).unwrap()).unwrap();
    eprintln!("{}", serde_json::to_string_pretty(&r).unwrap());
    let psnr = r["psnr_db"].as_f64().unwrap();
    let flat = r["flat_psnr_db"].as_f64().unwrap();
    let sources = r["sources"].as_array().unwrap();
    assert!(
        !sources.iter().any(|v| v == HELD_OUT_CAMERA),
        "the held-out camera was one of its own sources"
    );
    assert!(sources.len() >= 3, "only {} sources", sources.len());
    assert!(
        psnr >= flat + MIN_GAIN_OVER_ONE_PLANE_DB,
        "estimated disparity {psnr:.2} dB vs one plane {flat:.2} dB: gain below {MIN_GAIN_OVER_ONE_PLANE_DB} dB"
    );
    assert!(
        psnr >= MIN_HELD_OUT_PSNR_DB,
        "held-out camera {HELD_OUT_CAMERA}: {psnr:.2} dB < {MIN_HELD_OUT_PSNR_DB} dB"
    );
    // The source maps written beside the render are read back by `--disparity`: the same
    // render, bit for bit, with no disparity estimated (how the render alone is timed).
    let odir2 = dir.join("render-again");
    cli(&[
        "lightfield".into(),
        "render".into(),
        "--rectified".into(),
        s(&rdir),
        "--view".into(),
        HELD_OUT_CAMERA.to_string(),
        "--disparity".into(),
        s(&odir),
        "--repeat".into(),
        "3".into(),
        "--out".into(),
        s(&odir2),
    ]);
    let r2: Value =
        serde_json::from_str(&std::fs::read_to_string(odir2.join("render.json")).unwrap()).unwrap();
    assert_eq!(
        r2["psnr_db"], r["psnr_db"],
        "render from the maps read back: {} dB vs {} dB",
        r2["psnr_db"], r["psnr_db"]
    );
    assert_eq!(r2["sources"], r["sources"]);
    let cpu_ms = r2["render_cpu_ms"].as_f64().unwrap();
    assert!(
        cpu_ms.is_finite() && cpu_ms >= 0.0,
        "render CPU time {cpu_ms}"
    );
    // Maps of a render of another camera may not render this one (they saw it).
    let other = (HELD_OUT_CAMERA + 1).to_string();
    let argv = [
        "parallax",
        "lightfield",
        "render",
        "--rectified",
        &s(&rdir),
        "--view",
        &other,
        "--disparity",
        &s(&odir),
        "--out",
        &s(&odir2),
    ];
    assert!(
        parallax::cli::run(parallax::cli::Cli::try_parse_from(argv).unwrap()).is_err(),
        "camera {other} rendered from maps estimated without camera {HELD_OUT_CAMERA} only"
    );
    // PARALLAX_KEEP_TEST_DIR=1 keeps the calibration, room images and rectified frameset, e.g.
    // to measure the full-resolution figure with a release binary.
    if std::env::var_os("PARALLAX_KEEP_TEST_DIR").is_some() {
        eprintln!("kept {}", dir.display());
    } else {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
