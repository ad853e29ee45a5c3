//! `parallax sim phone` writes what a phone app exports (Record3D `.r3d` by default), so its
//! output goes through `parallax ingest` like a phone's; the session the reconstruction reads
//! is scored against the simulator's truth (written beside it under `sim-truth/`, read only
//! here): poses, depth intrinsics, confidence-filtered depth and RGB.

use std::path::{Path, PathBuf};
use std::process::Command;

use glam::DVec3;
use parallax::ingest::dataset::load_phone_session;
use parallax_core::pose::RtJson;
use serde_json::Value;

/// Frames of the stream: with every 8th a test view, 9 frames give one held-out view.
const FRAMES: usize = 9;
/// RGB width: the depth stream's 256 px, so each depth pixel has one RGB pixel.
const WIDTH: u32 = 256;
/// Poses pass through ARKit's quaternion + translation (f64 text in the .r3d metadata and in
/// poses.csv): ~1e-15, margin for the quaternion round trip.
const POSE_TOL: f64 = 1e-9;
/// Intrinsics pass through f64 text twice (sim-truth and the .r3d's K).
const K_TOL_PX: f64 = 1e-9;
/// Ingested depth is the app's f32 metres (noisy); the truth's depth_truth PNG is the
/// noise-free depth in millimetres. Their difference over the sensor's σ(z) (2 mm + 4 mm·z²)
/// is half-normal, median 0.674; the margin covers the PNG's 0.5 mm rounding (≤ 0.2 σ at the
/// nearest depths). A layout, scale or pose slip moves depths by decimetres to metres: a
/// median of several σ.
const DEPTH_NORMALISED_MEDIAN_MAX: f64 = 0.8;
/// `recon --surface` on the session: a short training on a coarse grid.
const SURFACE_STEPS: &str = "90";
const SURFACE_GRID: &str = "24";
/// The phone's own depth, unprojected with its own poses (the ARKit world frame, metres), lies
/// on the mesh to within a few voxels of this coarse, briefly trained SDF (measured 2.5 voxels
/// of 24 cm; margin for changes to the training it starts from).
const SURFACE_DEPTH_MEAN_MAX_VOX: f64 = 4.0;
/// The same points left in the first view's camera frame (what a frame slip would give) lie at
/// least this many times farther from the mesh.
const FRAME_SLIP_MIN_RATIO: f64 = 2.0;
/// Depth pixels used for that, one in this many.
const SURFACE_DEPTH_STRIDE: usize = 7;
/// The view's RGB is the JPEG (quality 95) of the rendered frame area-averaged to the depth
/// size: against the truth's PNG of the same frame, a JPEG of a noisy render keeps ≥ 30 dB.
const RGB_MIN_PSNR_DB: f64 = 30.0;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-sim-phone-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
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

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn sim_phone_default_output_ingests_and_reconstructs_like_a_phone() {
    let sim = tmp("sim");
    let out = parallax(&[
        "sim",
        "phone",
        "--out",
        sim.to_str().unwrap(),
        "--frames",
        &FRAMES.to_string(),
        "--width",
        &WIDTH.to_string(),
        "--json",
    ]);
    let written: Value = serde_json::from_slice(&out.stdout).expect("--json prints JSON");
    assert_eq!(written["format"], "r3d", "the default is Record3D's .r3d");
    let r3d = sim.join(parallax_sim::phone::R3D_FILE);
    assert_eq!(written["input"], r3d.display().to_string());
    // Nothing of the old layout beside the app's file: only the export and the truth folder.
    let mut names: Vec<String> = std::fs::read_dir(&sim)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            parallax_sim::phone::R3D_FILE,
            parallax_sim::phone::TRUTH_DIR
        ]
    );

    let session = tmp("session");
    let out = parallax(&[
        "ingest",
        "--format",
        "r3d",
        "--input",
        r3d.to_str().unwrap(),
        "--out",
        session.to_str().unwrap(),
        "--json",
    ]);
    let report: Value = serde_json::from_slice(&out.stdout).expect("ingest --json prints JSON");
    assert_eq!(report["frames_ingested"], FRAMES as u64);
    assert_eq!(report["rgb"], "ingested");
    assert_eq!(report["confidence"], true);

    // Scored against the truth from here on.
    let truth_dir = sim.join(parallax_sim::phone::TRUTH_DIR);
    let truth = read_json(&truth_dir.join("phone.json"));
    let ds = load_phone_session(&session).unwrap();
    assert_eq!(ds.train.len() + ds.test.len(), FRAMES);
    assert!(!ds.test.is_empty(), "a held-out view");
    let dk = &truth["depth_intrinsics"];
    // phone.json's intrinsics are nerfstudio's (corner origin): Parallax's centre is −0.5.
    let k_truth = [
        dk["fl_x"].as_f64().unwrap(),
        dk["fl_y"].as_f64().unwrap(),
        dk["cx"].as_f64().unwrap() - 0.5,
        dk["cy"].as_f64().unwrap() - 0.5,
    ];
    for v in ds.train.iter().chain(&ds.test) {
        let fs = v.frameset.unwrap() as usize;
        let tf = &truth["frames"][fs];
        let c = &v.camera;
        assert_eq!(
            (c.width, c.height),
            (
                dk["w"].as_u64().unwrap() as u32,
                dk["h"].as_u64().unwrap() as u32
            )
        );
        for (i, (&got, want)) in c.lens.params.iter().zip(k_truth).enumerate() {
            let d = (got - want).abs();
            assert!(
                d <= K_TOL_PX,
                "frame {fs}: k[{i}] {got} vs truth {want} |d|={d:e} tol={K_TOL_PX:e}"
            );
        }
        let rt: RtJson = serde_json::from_value(tf["world_from_cam"].clone()).unwrap();
        let want = parallax_core::Rt::from(&rt);
        let dr = (c.world_from_cam.matrix3 - want.rotation())
            .abs()
            .to_cols_array();
        let dr = dr.iter().cloned().fold(0.0, f64::max);
        let dt = (c.world_from_cam.translation - DVec3::from(want.t)).length();
        assert!(
            dr <= POSE_TOL && dt <= POSE_TOL,
            "frame {fs}: pose off by {dr:e} (rotation) / {dt:e} m (tol {POSE_TOL:e})"
        );

        let depth = v.depth_m.as_ref().expect("depth");
        let dt_path = truth_dir.join(tf["depth_truth"].as_str().unwrap());
        let parallax_recon::io::PngImage::U16(dtruth) =
            parallax_recon::io::read_png(&dt_path).unwrap()
        else {
            panic!("{}: not a 16-bit PNG", dt_path.display());
        };
        let mut err: Vec<f64> = Vec::new();
        for y in 0..c.height {
            for x in 0..c.width {
                let z = depth.get(x, y, 0) as f64;
                if z > 0.0 {
                    let zt = dtruth.get(x, y, 0) as f64 * 1e-3;
                    let sigma = parallax_sim::phone::DEPTH_NOISE_BASE_M
                        + parallax_sim::phone::DEPTH_NOISE_QUAD_PER_M * zt * zt;
                    err.push((z - zt).abs() / sigma);
                }
            }
        }
        assert!(
            err.len() * 2 > (c.width * c.height) as usize,
            "frame {fs}: only {} of {} depth pixels valid",
            err.len(),
            c.width * c.height
        );
        err.sort_by(f64::total_cmp);
        let med = err[err.len() / 2];
        assert!(
            med <= DEPTH_NORMALISED_MEDIAN_MAX,
            "frame {fs}: median |depth − truth| / σ(z) = {med} (max {DEPTH_NORMALISED_MEDIAN_MAX})"
        );

        let rgb_path = truth_dir.join(tf["rgb"].as_str().unwrap());
        let rgb_truth = parallax_recon::io::read_png(&rgb_path)
            .unwrap()
            .to_unit_f32();
        let p = parallax_recon::metrics::psnr(&v.rgb_premul, &rgb_truth, None).unwrap();
        assert!(
            p >= RGB_MIN_PSNR_DB,
            "frame {fs}: RGB PSNR {p:.2} dB against the rendered frame (min {RGB_MIN_PSNR_DB})"
        );
    }

    // And `parallax recon` trains on the session.
    let recon = tmp("recon");
    parallax(&[
        "recon",
        "--dataset",
        session.to_str().unwrap(),
        "--steps",
        "30",
        "--grid",
        "16",
        "--out",
        recon.to_str().unwrap(),
    ]);
    let m = read_json(&recon.join("metrics.json"));
    let psnr = m["heldout_psnr_db"].as_f64().expect("held-out PSNR");
    assert!(psnr.is_finite(), "held-out PSNR {psnr}");
    assert_eq!(m["test_views"], ds.test.len());

    // And `parallax recon --surface`: the mesh is in the session's world frame and units.
    let surface = tmp("surface");
    parallax(&[
        "recon",
        "--surface",
        "--dataset",
        session.to_str().unwrap(),
        "--steps",
        SURFACE_STEPS,
        "--grid",
        SURFACE_GRID,
        "--out",
        surface.to_str().unwrap(),
    ]);
    let m = read_json(&surface.join("metrics.json"));
    assert_eq!(m["method"], "neus_sdf_grid", "{m}");
    assert_eq!(m["test_views"], ds.test.len());
    let mesh =
        parallax_recon::surface::mesh::read_ply_positions(&surface.join("mesh.ply")).unwrap();
    assert!(!mesh.triangles.is_empty(), "empty mesh: {m}");
    let voxel = m["final_voxel_m"].as_f64().unwrap();
    let mut depth_points = Vec::new();
    for v in &ds.train {
        let rays = v.camera.rays();
        let depth = v.depth_m.as_ref().expect("depth");
        for i in (0..rays.len()).step_by(SURFACE_DEPTH_STRIDE) {
            let z = depth.data[i];
            if z > 0.0 && rays.z_per_t[i] > 0.0 {
                let t = z / rays.z_per_t[i];
                let (o, d) = (rays.origins[i], rays.dirs[i]);
                depth_points.push(parallax_recon::surface::eval::TruthPoint {
                    p: [0, 1, 2].map(|k| (o[k] + t * d[k]) as f64),
                    n: [0.0, 0.0, 1.0],
                    concave: false,
                    dent: false,
                });
            }
        }
    }
    let g = parallax_recon::surface::eval::geometry_report(&mesh, &depth_points, voxel, 0);
    let d_vox = g.comp_mean_m / voxel;
    let cam_from_world = ds.train[0].camera.world_from_cam.inverse();
    let slipped: Vec<_> = depth_points
        .iter()
        .map(|t| parallax_recon::surface::eval::TruthPoint {
            p: cam_from_world
                .transform_point3(DVec3::from_array(t.p))
                .to_array(),
            ..*t
        })
        .collect();
    let slip = parallax_recon::surface::eval::geometry_report(&mesh, &slipped, voxel, 0);
    let slip_vox = slip.comp_mean_m / voxel;
    assert!(
        slip_vox >= FRAME_SLIP_MIN_RATIO * d_vox,
        "the mesh is as close to the camera-frame points ({slip_vox:.2} voxel) as to the world \
         ones ({d_vox:.2})"
    );
    eprintln!(
        "phone surface: {} depth points → mesh mean {:.1} mm ({d_vox:.2} voxel; in the first \
         camera's frame {slip_vox:.2} voxel), {} vertices",
        depth_points.len(),
        1e3 * g.comp_mean_m,
        mesh.positions.len()
    );
    assert!(
        d_vox <= SURFACE_DEPTH_MEAN_MAX_VOX,
        "depth points lie {d_vox:.2} voxel from the mesh on average (max {SURFACE_DEPTH_MEAN_MAX_VOX})"
    );
    for d in [sim, session, recon, surface] {
        let _ = std::fs::remove_dir_all(d);
    }
}
