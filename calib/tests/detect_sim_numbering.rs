//! Chessboard numbering on the simulator's session renders (parallax-sim: its board look,
//! vignetting, blur, noise and lens models), against the renderer's truth corners: an
//! observation marked `anchored` must carry the board's ids (up to the board's own symmetry
//! where the printed colours cannot decide it), never a shifted or rotated guess.
//!
//! Default: a 2x1 array at 1024x768, 12 poses, on the square 10x10 board and the asymmetric
//! 11x8 one. The full-resolution 4x2 session (where mis-numbered anchored views were seen):
//! `cargo test --release -p parallax-calib --test detect_sim_numbering -- --ignored --nocapture`.

use parallax_calib::detect::{detector_for, GrayImage, Observation};
use parallax_calib::Target;
use parallax_sim::session::{SimSession, SimSessionOptions};
use rayon::prelude::*;

/// A right id lies within this of its true corner (refinement errs by < 0.1 px); a wrong one
/// is at least a square (≥ 10 px here) away.
const ID_MATCH_PX: f64 = 1.0;

/// Counts of one session's views.
#[derive(Debug, Default)]
struct Tally {
    /// Views where the truth has ≥ 12 visible corners.
    views: usize,
    anchored: usize,
    unanchored: usize,
    not_found: usize,
    /// Anchored views whose ids are not the truth's under any allowed board symmetry.
    misnumbered: Vec<(usize, usize, usize)>,
    /// Anchored corners matched to their true position.
    anchored_corners: usize,
}

/// Board symmetries that keep handedness, as id maps: identity, 180° and (square boards)
/// ±90°. Boards with rows + cols odd are numbered by their colours: identity only.
fn symmetries(target: &Target) -> Vec<Box<dyn Fn(usize) -> usize>> {
    let Target::Chessboard { rows, cols, .. } = *target else {
        unreachable!("chessboard only")
    };
    let (r, c) = (rows as usize, cols as usize);
    let mut out: Vec<Box<dyn Fn(usize) -> usize>> = vec![Box::new(|id| id)];
    if (r + c) % 2 == 0 {
        out.push(Box::new(move |id| r * c - 1 - id));
        if r == c {
            out.push(Box::new(move |id| {
                let (x, y) = (id % c, id / c);
                x * c + (c - 1 - y)
            }));
            out.push(Box::new(move |id| {
                let (x, y) = (id % c, id / c);
                (c - 1 - x) * c + y
            }));
        }
    }
    out
}

fn numbered_right(o: &Observation, truth: &[Option<[f64; 2]>], target: &Target) -> bool {
    symmetries(target).iter().any(|s| {
        o.points.iter().all(|p| {
            truth
                .get(s(p.id))
                .copied()
                .flatten()
                .is_some_and(|t| (t[0] - p.q[0]).hypot(t[1] - p.q[1]) <= ID_MATCH_PX)
        })
    })
}

fn run(target: Target, ncols: u32, nrows: u32, width: u32, height: u32, poses: usize) -> Tally {
    let mut opts = SimSessionOptions::planar_grid(ncols, nrows, 0.12, width, height, 0);
    opts.target = target.clone();
    opts.dance.n_poses = poses;
    let session = SimSession::new(opts).expect("session");
    let ncams = session.options.cameras.len();
    let detector = detector_for(&target);
    let jobs: Vec<(usize, usize)> = (0..ncams)
        .flat_map(|ci| (0..session.poses.len()).map(move |k| (ci, k)))
        .collect();
    let rays: Vec<_> = (0..ncams).map(|ci| session.ray_map(ci)).collect();
    let results: Vec<_> = jobs
        .par_iter()
        .filter_map(|&(ci, k)| {
            let truth = &session.true_corners[k][ci];
            if truth.iter().flatten().count() < 12 {
                return None;
            }
            let img = GrayImage::from_u8(&session.render(ci, k, &rays[ci]));
            let det = detector.detect(&img, &target).expect("detect");
            Some((ci, k, det, truth))
        })
        .collect();
    let mut t = Tally::default();
    for (ci, k, det, truth) in results {
        t.views += 1;
        match det {
            None => t.not_found += 1,
            Some(o) if !o.anchored => t.unanchored += 1,
            Some(o) => {
                t.anchored += 1;
                if numbered_right(&o, truth, &target) {
                    t.anchored_corners += o.points.len();
                } else {
                    t.misnumbered.push((ci, k, o.points.len()));
                }
            }
        }
    }
    t
}

fn check(name: &str, t: &Tally) {
    eprintln!("{name}: {t:?}");
    assert!(
        t.misnumbered.is_empty(),
        "{name}: {} anchored views mis-numbered (camera, pose, corners): {:?}; tally {t:?}",
        t.misnumbered.len(),
        t.misnumbered
    );
    // Most views must stay usable: a detector that never anchors would pass the above.
    assert!(
        t.anchored * 10 >= t.views * 7,
        "{name}: only {} of {} views anchored ({} unanchored, {} not found)",
        t.anchored,
        t.views,
        t.unanchored,
        t.not_found
    );
}

fn board(rows: u32, cols: u32) -> Target {
    Target::Chessboard {
        rows,
        cols,
        square_m: 0.04,
    }
}

#[test]
fn sim_session_anchored_views_are_numbered_right() {
    for (rows, cols) in [(10, 10), (8, 11)] {
        let t = run(board(rows, cols), 2, 1, 1024, 768, 12);
        check(&format!("{cols}x{rows} 2x1 1024x768"), &t);
    }
}

#[test]
#[ignore = "full-resolution 4x2 session (~320 renders at 2048x1536): run in --release"]
fn sim_session_full_resolution_anchored_views_are_numbered_right() {
    for (rows, cols) in [(10, 10), (8, 11)] {
        let t = run(board(rows, cols), 4, 2, 2048, 1536, 40);
        check(&format!("{cols}x{rows} 4x2 2048x1536"), &t);
    }
}
