//! Detectors on synthetic renders with exact truth (calib's own supersampled renderer).

use parallax_calib::detect::synth::SynthView;
use parallax_calib::detect::{
    AprilgridDetector, ChessboardDetector, ChessboardOrientation, CornerRefinement, Detector,
    GrayImage,
};
use parallax_calib::Target;

/// The goal: corner RMS ≤ 0.03 px at 1 px blur on a moderately tilted board.
const RMS_GOAL_PX: f64 = 0.03;
/// Strong tilt and distortion: the saddle is less symmetric over the window; 2x the goal.
const RMS_HARD_PX: f64 = 0.06;
/// Gradient orthogonality under 55° tilt: its window is not symmetric about the corner
/// (measured 0.084 px); bounded at 1.5x that.
const RMS_HARD_GRADIENT_PX: f64 = 0.13;

fn symmetry() -> ChessboardDetector {
    ChessboardDetector {
        refinement: CornerRefinement::Symmetry,
        ..Default::default()
    }
}

fn gradient() -> ChessboardDetector {
    ChessboardDetector {
        refinement: CornerRefinement::Gradient,
        ..Default::default()
    }
}
/// A wrong id puts a corner a whole square away; a right one is within this of its truth.
const ID_MATCH_PX: f64 = 0.5;

fn board_9x6() -> Target {
    Target::Chessboard {
        rows: 6,
        cols: 9,
        square_m: 0.03,
    }
}

/// (matched, rms, worst, wrong ids) of a detection against truth.
fn score(
    det: &parallax_calib::detect::Observation,
    truth: &[Option<[f64; 2]>],
) -> (usize, f64, f64, usize) {
    let (mut n, mut ss, mut worst, mut wrong) = (0, 0.0, 0.0f64, 0);
    for p in &det.points {
        match truth.get(p.id).copied().flatten() {
            Some(t) => {
                let d2 = (p.q[0] - t[0]).powi(2) + (p.q[1] - t[1]).powi(2);
                if d2.sqrt() > ID_MATCH_PX {
                    wrong += 1;
                    continue;
                }
                n += 1;
                ss += 0.5 * d2; // per coordinate
                worst = worst.max(d2.sqrt());
            }
            None => wrong += 1,
        }
    }
    (n, (ss / n.max(1) as f64).sqrt(), worst, wrong)
}

fn render(target: &Target, view: &SynthView) -> (GrayImage, Vec<Option<[f64; 2]>>) {
    (view.render(target), view.truth(target))
}

#[test]
fn chessboard_tilted_blur1_meets_rms_goal() {
    let t = board_9x6();
    let mut v = SynthView::looking_at(&t, 640, 480, 600.0, 0.55, 25.0, 30.0, 5.0, false);
    v.blur_px = 1.0;
    v.noise = 0.01;
    let (img, truth) = render(&t, &v);
    for (name, detector) in [("gradient", gradient()), ("symmetry", symmetry())] {
        let det = detector.detect(&img, &t).unwrap().expect("board found");
        let (n, rms, worst, wrong) = score(&det, &truth);
        eprintln!("{name}: n={n} rms={rms:.4} worst={worst:.4} wrong={wrong}");
        assert_eq!(wrong, 0, "{name}: wrong ids: {wrong}");
        assert_eq!(n, 54, "{name}: detected {n}/54");
        assert!(det.anchored);
        assert!(
            rms <= RMS_GOAL_PX,
            "{name}: corner rms={rms:.4} px worst={worst:.4} goal={RMS_GOAL_PX}"
        );
    }
}

#[test]
fn chessboard_strong_tilt_and_barrel_distortion() {
    let t = board_9x6();
    let mut v = SynthView::looking_at(&t, 640, 480, 380.0, 0.38, 55.0, 80.0, -10.0, false);
    v.k1 = -0.25;
    v.k2 = 0.05;
    v.blur_px = 1.5;
    v.noise = 0.015;
    v.seed = 3;
    let (img, truth) = render(&t, &v);
    for (name, detector, tol) in [
        ("gradient", gradient(), RMS_HARD_GRADIENT_PX),
        ("symmetry", symmetry(), RMS_HARD_PX),
    ] {
        let det = detector.detect(&img, &t).unwrap().expect("board found");
        let (n, rms, worst, wrong) = score(&det, &truth);
        eprintln!("{name}: n={n} rms={rms:.4} worst={worst:.4} wrong={wrong}");
        assert_eq!(wrong, 0, "{name}: wrong ids: {wrong}");
        assert_eq!(n, 54, "{name}: detected {n}/54");
        assert!(
            rms <= tol,
            "{name}: rms={rms:.4} worst={worst:.4} tol={tol}"
        );
    }
}

#[test]
fn chessboard_partial_view_is_anchored_by_the_visible_board_edge() {
    let t = Target::Chessboard {
        rows: 10,
        cols: 10,
        square_m: 0.04,
    };
    // Shift the board right so its right part leaves the image; the left edge stays visible.
    let mut v = SynthView::looking_at(&t, 640, 480, 500.0, 0.5, 10.0, 0.0, 0.0, false);
    v.c_px[0] += 300.0;
    let (img, truth) = render(&t, &v);
    let visible = truth.iter().filter(|q| q.is_some()).count();
    assert!(
        visible < 100 && visible > 30,
        "test setup: {visible} visible"
    );
    let det = ChessboardDetector::default()
        .detect(&img, &t)
        .unwrap()
        .expect("board found");
    let (n, rms, worst, wrong) = score(&det, &truth);
    eprintln!("n={n} rms={rms:.4} worst={worst:.4} wrong={wrong}");
    assert_eq!(wrong, 0, "wrong ids: {wrong} (anchored={})", det.anchored);
    assert!(det.anchored, "the left and top/bottom edges are visible");
    // Corners within ~half a square of the image border are not detectable.
    assert!(n + 12 >= visible, "detected {n} of {visible} visible");
    assert!(rms <= RMS_GOAL_PX, "rms={rms:.4}");
}

#[test]
fn chessboard_orientation_rules() {
    let t = board_9x6();
    // Board upside down in the image: TopLeft renumbers from the image's top-left, Colour
    // keeps the printed numbering.
    let v = SynthView::looking_at(&t, 640, 480, 600.0, 0.55, 15.0, 0.0, 180.0, false);
    let (img, truth) = render(&t, &v);
    let colour = ChessboardDetector {
        orientation: ChessboardOrientation::Colour,
        ..Default::default()
    };
    let det = colour.detect(&img, &t).unwrap().expect("found");
    let (n, _, _, wrong) = score(&det, &truth);
    assert_eq!((n, wrong), (54, 0), "colour rule must give the printed ids");
    let det = ChessboardDetector::default()
        .detect(&img, &t)
        .unwrap()
        .expect("found");
    let c0 = det.points[0].q;
    let c53 = det.points[53].q;
    assert!(
        c0[0] + c0[1] < c53[0] + c53[1],
        "TopLeft: corner 0 {c0:?} must be nearer the top-left than corner 53 {c53:?}"
    );
}

#[test]
fn nothing_found_in_noise() {
    let t = board_9x6();
    let mut v = SynthView::looking_at(&t, 320, 240, 600.0, 0.5, 0.0, 0.0, 0.0, false);
    // Point the camera away from the board.
    v.cam_from_board_t.z = -1.0;
    v.noise = 0.05;
    let img = v.render(&t);
    assert!(ChessboardDetector::default()
        .detect(&img, &t)
        .unwrap()
        .is_none());
    let ag = Target::Aprilgrid {
        tag_rows: 6,
        tag_cols: 6,
        tag_size_m: 0.088,
        spacing_ratio: 0.3,
        first_id: 0,
    };
    assert!(AprilgridDetector::default()
        .detect(&img, &ag)
        .unwrap()
        .is_none());
}

#[test]
fn aprilgrid_tilted_blur1() {
    let t = Target::Aprilgrid {
        tag_rows: 6,
        tag_cols: 6,
        tag_size_m: 0.088,
        spacing_ratio: 0.3,
        first_id: 0,
    };
    let mut v = SynthView::looking_at(&t, 800, 600, 600.0, 1.2, 25.0, 120.0, 8.0, true);
    v.blur_px = 1.0;
    v.noise = 0.01;
    let (img, truth) = render(&t, &v);
    let det = AprilgridDetector::default()
        .detect(&img, &t)
        .unwrap()
        .expect("grid found");
    let (n, rms, worst, wrong) = score(&det, &truth);
    eprintln!("n={n} rms={rms:.4} worst={worst:.4} wrong={wrong}");
    assert_eq!(wrong, 0, "wrong ids: {wrong}");
    assert_eq!(n, 144, "detected {n}/144 corners");
    assert!(
        rms <= RMS_GOAL_PX,
        "rms={rms:.4} worst={worst:.4} goal={RMS_GOAL_PX}"
    );
}

#[test]
fn aprilgrid_partial_view_keeps_visible_tags() {
    let t = Target::Aprilgrid {
        tag_rows: 6,
        tag_cols: 6,
        tag_size_m: 0.088,
        spacing_ratio: 0.3,
        first_id: 0,
    };
    let mut v = SynthView::looking_at(&t, 640, 480, 500.0, 1.0, 15.0, 0.0, 0.0, true);
    v.c_px[1] += 170.0;
    v.k1 = -0.15;
    let (img, truth) = render(&t, &v);
    let det = AprilgridDetector::default()
        .detect(&img, &t)
        .unwrap()
        .expect("grid found");
    let (n, rms, worst, wrong) = score(&det, &truth);
    eprintln!("n={n} rms={rms:.4} worst={worst:.4} wrong={wrong}");
    assert_eq!(wrong, 0, "wrong ids: {wrong}");
    assert!(
        (48..144).contains(&n),
        "detected {n} corners of a partly visible grid"
    );
    assert!(rms <= RMS_HARD_PX, "rms={rms:.4}");
}
