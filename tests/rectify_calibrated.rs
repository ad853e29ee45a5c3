//! Rectification of the CALIBRATED rigs/sim-planar-4x2.toml array (512x384, images →
//! detection → calibration), scored by `parallax rectify` on a held-out session: per adjacent
//! pair and depth bin, (a) the common array rectification, (b) the pairwise rectification and
//! (c) the floor the calibrated centres predict for (a), on held-out points seen through the
//! true cameras (`--truth`) and on the detected corners of the held-out images (`--target`).
//!
//! What it shows: the simulated rig's centres sit off their rows and off the array plane by up
//! to its 2 mm mechanical tolerance, so at 0.8–6 m no common rectification can meet the 0.05 /
//! 0.2 px goal (the floor is ~f·d/z), while the pairwise rectification meets it at every depth
//! and the common one meets it at 1 km. The common figure minus the floor is what calibration
//! error adds, and it is within the goal everywhere: the calibration is not what is missing.

mod calib_session_common;
use calib_session_common::*;
use clap::Parser;
use parallax_calib::LensModelKind;
use parallax_core::rig::Rig;
use parallax_sim::session::{SimSession, SimSessionOptions};
use serde_json::Value;

const WIDTH: u32 = 512;
/// Calibration dance: 16 poses (2 per camera) keep the test fast; the planar e2e uses 24.
const POSES: usize = 16;
/// Held-out session: other board poses (another seed), same cameras.
const HELDOUT_POSES: usize = 6;
const HELDOUT_SEED: u64 = 777;
/// Bins where the floor vanishes (points 1 km away): the common rectification must meet the goal.
const FAR_BIN_M: f64 = 1000.0;
/// Detected corners at 1/4 resolution carry ~0.03–0.05 px noise per coordinate, so the
/// disparity of two corners has a median |d| ≈ 0.04 px (measured 0.029–0.043 px per pair):
/// 2x. Its tail comes from the detector's worst corners on boards tilted up to 60° (measured
/// p99 0.12–0.38 px): 0.5 px. A board numbered differently by the two cameras would show up
/// here at a square's size (~15 px); those framesets are left out by `rectify` and listed.
const CORNER_MEDIAN_TOL_PX: f64 = 0.08;
const CORNER_P99_TOL_PX: f64 = 0.5;

fn stats(v: &Value, key: &str) -> (f64, f64) {
    (
        v[key]["median"].as_f64().unwrap_or(f64::NAN),
        v[key]["p99"].as_f64().unwrap_or(f64::NAN),
    )
}

#[test]
fn calibrated_planar_array_rectification_by_depth() {
    let rig = Rig::load(repo("rigs/sim-planar-4x2.toml")).unwrap();
    let dir = tmp_dir("rect-cal");
    let (sim_dir, out_dir, held_dir, rdir) = (
        dir.join("sim"),
        dir.join("out"),
        dir.join("heldout"),
        dir.join("rect"),
    );
    simulate(&rig, WIDTH, POSES, &sim_dir);
    calibrate_session(&sim_dir, &out_dir, &rig, Some(LensModelKind::OpenCv8));
    // The held-out session: same (jittered) cameras, another dance.
    let mut o = SimSessionOptions::from_rig(&rig).unwrap();
    o.target = session_target();
    scale_cameras(&mut o, WIDTH);
    o.dance.n_poses = HELDOUT_POSES;
    o.seed = HELDOUT_SEED;
    let held = SimSession::new(o).unwrap();
    held.write(&held_dir).unwrap();
    let t1: Value =
        serde_json::from_str(&std::fs::read_to_string(sim_dir.join("truth.json")).unwrap())
            .unwrap();
    let t2: Value =
        serde_json::from_str(&std::fs::read_to_string(held_dir.join("truth.json")).unwrap())
            .unwrap();
    assert_eq!(
        t1["cameras"], t2["cameras"],
        "held-out session has other cameras"
    );

    let s = |p: &std::path::Path| p.display().to_string();
    let rectify = |rdir: &std::path::Path| -> Value {
        let cli = parallax::cli::Cli::try_parse_from([
            "parallax".to_string(),
            "rectify".into(),
            "--calibration".into(),
            s(&out_dir),
            "--images".into(),
            s(&held_dir),
            "--out".into(),
            s(rdir),
            "--target".into(),
            s(&repo("calib/targets/checkerboard-11x8-40mm.toml")),
            "--truth".into(),
            s(&sim_dir.join("truth.json")),
        ])
        .unwrap();
        parallax::cli::run(cli).unwrap();
        serde_json::from_str(&std::fs::read_to_string(rdir.join("rectification.json")).unwrap())
            .unwrap()
    };
    let r = rectify(&rdir);
    // The same inputs must leave out the same framesets: the detector once chose between two
    // placements of a partial board in hash order, so the list changed from run to run.
    let again = rectify(&dir.join("rect-again"));
    assert_eq!(
        r["corner_numbering_mismatches"], again["corner_numbering_mismatches"],
        "two runs of rectify on the same images left out different framesets"
    );
    assert_eq!(
        r["observed_by_depth"], again["observed_by_depth"],
        "two runs of rectify on the same images measured different corners"
    );
    let (gm, gp) = (
        r["goal_px"]["median"].as_f64().unwrap(),
        r["goal_px"]["p99"].as_f64().unwrap(),
    );
    assert!(
        (gm, gp) == (0.05, 0.2),
        "goal in the file {gm}/{gp}, issue says 0.05/0.2"
    );
    let heldout = r["heldout_by_depth"].as_array().unwrap();
    assert_eq!(
        heldout.len(),
        10,
        "adjacent pairs of a 4x2 array (6 row + 4 column)"
    );
    let mut floor_above_goal = 0;
    for p in heldout {
        let name = format!("{} pair {}-{}", p["kind"], p["a"], p["b"]);
        for b in p["bins"].as_array().unwrap() {
            let z = b["depth_m"][0].as_f64().unwrap();
            let n = b["points"].as_u64().unwrap();
            assert!(n >= 500, "{name} bin {z} m: only {n} held-out points");
            let common = stats(b, "common");
            let pairwise = stats(b, "pairwise");
            let floor = stats(b, "common_floor");
            let beyond = stats(b, "common_beyond_floor");
            eprintln!("{name} {z:>6.1} m: common {common:.4?} pairwise {pairwise:.4?} floor {floor:.4?} beyond {beyond:.4?}");
            // (b) pairwise meets the goal at every depth.
            assert!(
                pairwise.0 <= gm && pairwise.1 <= gp,
                "{name} {z} m: pairwise {pairwise:?} vs goal {gm}/{gp}"
            );
            // (a) − (c): calibration error alone meets the goal at every depth.
            assert!(
                beyond.0 <= gm && beyond.1 <= gp,
                "{name} {z} m: common beyond floor {beyond:?} vs goal {gm}/{gp}"
            );
            if z >= FAR_BIN_M {
                assert!(
                    common.0 <= gm && common.1 <= gp,
                    "{name} {z} m: common {common:?} vs goal {gm}/{gp}"
                );
            }
            if floor.1 > gp {
                floor_above_goal += 1;
                // Where the geometry forbids the goal, the file must not claim it.
                let meets: Vec<&str> = b["meets_goal"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .filter_map(|m| m.as_str())
                    .collect();
                assert!(
                    !meets.contains(&"common") || common.1 <= gp,
                    "{name} {z} m: claims common meets the goal, p99 {}",
                    common.1
                );
            }
        }
    }
    // The simulated rig's mm offsets do put a floor above the goal at studio depths.
    assert!(
        floor_above_goal > 0,
        "no bin has its floor above the goal: the finite-depth finding no longer holds"
    );
    // Detected corners of the held-out images: the common figure is the floor plus detection
    // noise; the pairwise one is detection noise.
    let observed = r["observed_by_depth"].as_array().unwrap();
    assert_eq!(observed.len(), 10);
    let mut corner_points = 0;
    let mut failures = Vec::new();
    for p in observed {
        let name = format!("corners {} pair {}-{}", p["kind"], p["a"], p["b"]);
        for b in p["bins"].as_array().unwrap() {
            let n = b["points"].as_u64().unwrap();
            if n < 20 {
                continue;
            }
            corner_points += n;
            let z = b["depth_m"][0].as_f64().unwrap();
            let common = stats(b, "common");
            let pairwise = stats(b, "pairwise");
            let floor = stats(b, "common_floor");
            let beyond = stats(b, "common_beyond_floor");
            eprintln!("{name} {z:>6.1} m ({n}): common {common:.4?} pairwise {pairwise:.4?} floor {floor:.4?} beyond {beyond:.4?}");
            for (what, v) in [("pairwise", pairwise), ("common beyond floor", beyond)] {
                if !(v.0 <= CORNER_MEDIAN_TOL_PX && v.1 <= CORNER_P99_TOL_PX) {
                    failures.push(format!(
                        "{name} {z} m: {what} {v:?} vs tol {CORNER_MEDIAN_TOL_PX}/{CORNER_P99_TOL_PX}"
                    ));
                }
            }
        }
    }
    eprintln!(
        "framesets left out for corner numbering: {}",
        r["corner_numbering_mismatches"]
    );
    assert!(failures.is_empty(), "{failures:#?}");
    assert!(corner_points > 500, "only {corner_points} matched corners");
    let _ = std::fs::remove_dir_all(&dir);
}
