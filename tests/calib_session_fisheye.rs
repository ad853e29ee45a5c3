//! End to end on rigs/sim-fisheye.toml at 640x400 (a third of 1920x1200): a dance reaching
//! the 150° field → rendered images → detection → KB4 calibration (what a user fits to a
//! fisheye of unknown design; the simulated lens is stereographic) → errors against truth.

mod calib_session_common;
use calib_session_common::*;
use parallax_calib::calibration::truth::Truth;
use parallax_calib::LensModelKind;
use parallax_core::rig::Rig;

/// A third of the rig's 1920 px: f ≈ 208 px, the 4 cm squares span ~15–25 px.
const WIDTH: u32 = 640;
/// Two rounds of the nine anchors: every image corner twice.
const POSES: usize = 18;
/// The 150° lens sees 75° off axis at the side edges and ~84° in the corners; boards whose
/// corners reach past 65° off axis exercise the wide field where KB4's higher terms matter.
const WIDE_FIELD_DEG: f64 = 65.0;
/// Observed corners must reach within this fraction of the image size of each image corner.
const CORNER_REACH_FRAC: f64 = 0.12;
/// Measured focal error 0.021 %; ~5x margin (the stereographic r = 2f·tan(θ/2) and KB4's
/// f·θ_d agree in f at the centre, so fx compares across the two models).
const FOCAL_TOL_PCT: f64 = 0.1;
/// Measured 0.013 px at 1/3 resolution (a single camera has no extrinsics to trade with); the
/// tolerance is set by what a 0.05 px corner noise allows over 18 views, not the measured value.
const PP_TOL_PX: f64 = 0.1;
/// KB4's polynomial in θ vs the exact tan(θ/2): measured 0.049 px worst observed cell; 3x.
const DIFF_TOL_PX: f64 = 0.15;

#[test]
fn fisheye_session_end_to_end() {
    let rig = Rig::load(repo("rigs/sim-fisheye.toml")).unwrap();
    let dir = tmp_dir("sess-fisheye");
    let sim_dir = dir.join("sim");
    let out_dir = dir.join("out");
    let sim = simulate(&rig, WIDTH, POSES, &sim_dir);
    let cam = &sim.options.cameras[0];
    let (w, h) = (cam.width as f64, cam.height as f64);
    // Coverage: the observed corners reach the wide field and all four image corners.
    let mut widest_deg = 0.0f64;
    let mut corner_gap = [f64::INFINITY; 4];
    let image_corners = [
        [0.0, 0.0],
        [w - 1.0, 0.0],
        [0.0, h - 1.0],
        [w - 1.0, h - 1.0],
    ];
    for o in &sim.observations {
        for q in o.corners.iter().flatten() {
            let ray = glam::DVec3::from(cam.lens.unproject(*q).unwrap());
            widest_deg = widest_deg.max(ray.angle_between(glam::DVec3::Z).to_degrees());
            for (g, c) in corner_gap.iter_mut().zip(&image_corners) {
                *g = g.min((q[0] - c[0]).hypot(q[1] - c[1]));
            }
        }
    }
    eprintln!("fisheye dance: widest corner {widest_deg:.1} deg off axis, gap to image corners {corner_gap:?} px");
    assert!(
        widest_deg >= WIDE_FIELD_DEG,
        "widest observed corner {widest_deg:.1} deg < {WIDE_FIELD_DEG} deg"
    );
    for (g, c) in corner_gap.iter().zip(&image_corners) {
        let tol = CORNER_REACH_FRAC * w.max(h);
        assert!(
            *g <= tol,
            "image corner {c:?}: nearest corner {g:.1} px > tol {tol:.1} px"
        );
    }
    let out = calibrate_session(&sim_dir, &out_dir, &rig, Some(LensModelKind::Kb4));
    assert_outputs(
        &out_dir,
        &[0],
        &["opencv/camera-0.yaml", "colmap/cameras.txt"],
    );
    let truth = Truth::load(&sim_dir.join("truth.json")).unwrap();
    assert_eq!(truth.cameras.len(), 1);
    let s = score_against_truth(&sim_dir, &out);
    assert_score(
        "fisheye",
        &s,
        FOCAL_TOL_PCT,
        PP_TOL_PX,
        f64::INFINITY,
        f64::INFINITY,
        DIFF_TOL_PX,
    );
    let _ = std::fs::remove_dir_all(&dir);
}
