//! End to end on rigs/sim-dome-12.toml at 480x402 (a fifth of 2448x2048): a dance that walks
//! the board around the dome so neighbouring cameras share views → rendered images →
//! detection → calibration with the rig prior → errors against truth.

mod calib_session_common;
use calib_session_common::*;
use parallax_calib::{LensModelKind, Target};
use parallax_core::rig::Rig;

/// A fifth of the dome's 2448 px: rendering and detection of 12 cameras stay fast in debug.
const WIDTH: u32 = 480;
/// Three poses per camera, each shared with one of its nearest neighbours in turn. With two
/// (24 poses) each camera keeps only ~9 views once the detector declines ambiguous partial
/// boards, and one detector change moved the worst principal point from 0.9 to 2.3 px: too
/// few views to test anything but luck.
const POSES: usize = 36;
/// A dome calibrates with a large board: 11x8 inner corners at 10 cm (1.2 m × 0.9 m) spans
/// 13–20 px squares at 2–3 m in these images; the asymmetric corner count orients it.
fn dome_board() -> Target {
    Target::Chessboard {
        rows: 8,
        cols: 11,
        square_m: 0.10,
    }
}
/// Every camera must share boards with at least this many others, or its pose hangs on the
/// prior alone (the ring neighbours on both sides).
const MIN_PARTNERS: usize = 2;
/// Boards a pair must share to count as partners: one view fixes a relative pose, two check it.
const MIN_SHARED_VIEWS: usize = 2;
/// Measured 0.058 % worst camera (3 own poses per camera at a fifth of the resolution); ~4x.
const FOCAL_TOL_PCT: f64 = 0.25;
/// Principal point trades with rotation on few views: measured 0.57 px worst; ~3.5x.
const PP_TOL_PX: f64 = 2.0;
/// Relative rotations chained through the shared boards: measured 0.092° worst; ~3x, far
/// inside the rig's 2° tolerance.
const ROT_TOL_DEG: f64 = 0.3;
/// Centres 3 m from the volume centre: measured 2.2 mm worst; ~2.3x, inside the 10 mm tolerance.
const TRANS_TOL_MM: f64 = 5.0;
/// mrcal-style projection difference over observed areas: measured 0.14 px worst; ~3.5x.
const DIFF_TOL_PX: f64 = 0.5;

#[test]
fn dome_12_session_end_to_end() {
    let rig = Rig::load(repo("rigs/sim-dome-12.toml")).unwrap();
    let dir = tmp_dir("sess-dome");
    let sim_dir = dir.join("sim");
    let out_dir = dir.join("out");
    let sim = simulate_with(&rig, WIDTH, POSES, &sim_dir, dome_board());
    let n = sim.options.cameras.len();
    // The dance's co-visibility: frames each pair of cameras both observe.
    let mut shared = vec![vec![0usize; n]; n];
    let mut per_frame: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for o in &sim.observations {
        let ci = sim
            .options
            .cameras
            .iter()
            .position(|c| c.id == o.camera)
            .unwrap();
        per_frame.entry(o.frame).or_default().push(ci);
    }
    for cams in per_frame.values() {
        for &a in cams {
            for &b in cams {
                if a != b {
                    shared[a][b] += 1;
                }
            }
        }
    }
    for (a, row) in shared.iter().enumerate() {
        let partners = row.iter().filter(|&&s| s >= MIN_SHARED_VIEWS).count();
        eprintln!("camera {a}: shared views {row:?}");
        assert!(
            partners >= MIN_PARTNERS,
            "camera {a}: {partners} cameras share >= {MIN_SHARED_VIEWS} views, want >= {MIN_PARTNERS}: {row:?}"
        );
    }
    let out = calibrate_session_with(
        &sim_dir,
        &out_dir,
        Some(&rig),
        Some(LensModelKind::OpenCv5),
        dome_board(),
    );
    let ids: Vec<i64> = (0..n as i64).collect();
    assert_outputs(
        &out_dir,
        &ids,
        &["opencv/camera-0.yaml", "colmap/cameras.txt"],
    );
    // Partial boards the detector numbers from the wrong edge (~10 % of views here) are found
    // by the other cameras of their frame and excluded before the final solve.
    eprintln!("warnings: {:?}", out.report.warnings);
    let s = score_against_truth(&sim_dir, &out);
    assert_score(
        "dome-12",
        &s,
        FOCAL_TOL_PCT,
        PP_TOL_PX,
        ROT_TOL_DEG,
        TRANS_TOL_MM,
        DIFF_TOL_PX,
    );
    // The simulator's pose jitter (0.5° / 3 mm) is inside the rig's 2° / 10 mm tolerance.
    assert!(
        out.report.outside_tolerance.is_empty(),
        "outside tolerance: {:?}",
        out.report.outside_tolerance
    );
    let _ = std::fs::remove_dir_all(&dir);
}
