//! Chessboard numbering on the simulator's session renders (parallax-sim: its board look,
//! vignetting, blur, noise and lens models), against the renderer's truth corners: an
//! observation marked `anchored` must carry the board's ids (up to the board's own symmetry
//! where the printed colours cannot decide it), never a shifted or rotated guess.
//!
//! Default: a 2x1 array at 1024x768, 12 poses, on the square 10x10 board and the asymmetric
//! 11x8 one; rigs/sim-planar-4x2.toml at 512 px (the held-out session of
//! tests/rectify_calibrated.rs, where partial views fit the board either way round and were
//! anchored transposed, in an order that depended on hashing), each view detected twice and
//! required to come out identical; and the one full-resolution view that a column skipped at
//! the far end of a grazing board mis-numbered (camera 4, pose 7). The whole full-resolution
//! 4x2 session:
//! `cargo test --release -p parallax-calib --test detect_sim_numbering -- --ignored --nocapture`.

use parallax_calib::detect::{detector_for, GrayImage, Observation};
use parallax_calib::Target;
use parallax_core::rig::Rig;
use parallax_sim::session::{SimSession, SimSessionOptions};
use rayon::prelude::*;
use std::collections::{BTreeMap, BTreeSet};

/// A right id's true corner is the one nearest the detected point and lies within this of it:
/// refinement errs by < 0.1 px at full resolution and by up to ~1.5 px on the 512 px array's
/// most grazing boards (squares of 4–6 px there); a wrong id is a whole square away.
const ID_MATCH_PX: f64 = 2.0;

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
    /// Views whose second detection differed from the first (camera, pose).
    unrepeatable: Vec<(usize, usize)>,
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

/// Id of the true corner nearest to `q`, with its distance.
fn nearest_truth(truth: &[Option<[f64; 2]>], q: [f64; 2]) -> Option<(usize, f64)> {
    truth
        .iter()
        .enumerate()
        .filter_map(|(i, t)| t.map(|t| (i, (t[0] - q[0]).hypot(t[1] - q[1]))))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

fn numbered_right(o: &Observation, truth: &[Option<[f64; 2]>], target: &Target) -> bool {
    symmetries(target).iter().any(|s| {
        o.points.iter().all(|p| {
            nearest_truth(truth, p.q).is_some_and(|(id, d)| id == s(p.id) && d <= ID_MATCH_PX)
        })
    })
}

fn run(target: Target, ncols: u32, nrows: u32, width: u32, height: u32, poses: usize) -> Tally {
    let mut opts = SimSessionOptions::planar_grid(ncols, nrows, 0.12, width, height, 0);
    opts.target = target;
    opts.dance.n_poses = poses;
    tally(&SimSession::new(opts).expect("session"), None)
}

/// Detects every view with ≥ 12 visible corners (or only `only`: (camera, pose)) and sorts the
/// outcomes; each view is detected twice and must give the same observation both times.
fn tally(session: &SimSession, only: Option<(usize, usize)>) -> Tally {
    let target = session.options.target.clone();
    let ncams = session.options.cameras.len();
    let detector = detector_for(&target);
    let jobs: Vec<(usize, usize)> = (0..ncams)
        .flat_map(|ci| (0..session.poses.len()).map(move |k| (ci, k)))
        .filter(|&job| only.is_none_or(|o| o == job))
        .collect();
    let cams: BTreeSet<usize> = jobs.iter().map(|j| j.0).collect();
    let rays: BTreeMap<usize, _> = cams.iter().map(|&ci| (ci, session.ray_map(ci))).collect();
    let results: Vec<_> = jobs
        .par_iter()
        .filter_map(|&(ci, k)| {
            let truth = &session.true_corners[k][ci];
            if truth.iter().flatten().count() < 12 {
                return None;
            }
            let img = GrayImage::from_u8(&session.render(ci, k, &rays[&ci]));
            let det = detector.detect(&img, &target).expect("detect");
            let again = detector.detect(&img, &target).expect("detect");
            Some((ci, k, det, again, truth))
        })
        .collect();
    let mut t = Tally::default();
    for (ci, k, det, again, truth) in results {
        t.views += 1;
        if det != again {
            t.unrepeatable.push((ci, k));
        }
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
        t.unrepeatable.is_empty(),
        "{name}: detecting the same image twice gave different observations (camera, pose): {:?}",
        t.unrepeatable
    );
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

/// rigs/sim-planar-4x2.toml at this width: the resolution of tests/rectify_calibrated.rs.
const ARRAY_WIDTH_PX: u32 = 512;

/// The rig file's session at `width` (intrinsics scaled as the root e2e tests do).
fn rig_session(width: u32, poses: usize, seed: u64) -> SimSession {
    let rig = Rig::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../rigs/sim-planar-4x2.toml"
    )))
    .expect("rig file");
    let mut o = SimSessionOptions::from_rig(&rig).expect("rig");
    o.target = board(8, 11);
    for c in &mut o.cameras {
        let s = width as f64 / c.width as f64;
        for (i, p) in c.lens.params.iter_mut().enumerate().take(4) {
            // fx, fy scale; cx, cy scale about the pixel corner (centres at integers).
            *p = if i < 2 { *p * s } else { (*p + 0.5) * s - 0.5 };
        }
        c.focal_estimate_px *= s;
        c.height = (c.height as f64 * s).round() as u32;
        c.width = width;
    }
    o.dance.n_poses = poses;
    o.seed = seed;
    SimSession::new(o).expect("session")
}

#[test]
fn planar_array_512px_partial_views_are_not_anchored_transposed() {
    // The held-out session of tests/rectify_calibrated.rs: camera 3's poses 0 and 1 see all 8
    // board rows and 8 of its 11 columns, a grid that fits the board either way round; the far
    // edges are cut by the image, and both assignments passed the edge and colour tests.
    let t = tally(&rig_session(ARRAY_WIDTH_PX, 6, 777), None);
    check("11x8 sim-planar-4x2 512px seed 777", &t);
}

#[test]
fn full_resolution_grazing_board_skipping_a_column_is_not_anchored_misnumbered() {
    // At the far end of this grazing board, rows 2 and 3 missed their column-9 corner and grew
    // onto column 10's; the two wrong corners predicted each other well enough for the mean
    // prediction to keep them.
    let mut opts = SimSessionOptions::planar_grid(4, 2, 0.12, 2048, 1536, 0);
    opts.target = board(8, 11);
    opts.dance.n_poses = 40;
    let t = tally(&SimSession::new(opts).expect("session"), Some((4, 7)));
    check("11x8 4x2 2048x1536 camera 4 pose 7", &t);
    assert_eq!(t.anchored, 1, "the view must stay anchored: {t:?}");
}

#[test]
#[ignore = "full-resolution 4x2 session (~320 renders at 2048x1536): run in --release"]
fn sim_session_full_resolution_anchored_views_are_numbered_right() {
    for (rows, cols) in [(10, 10), (8, 11)] {
        let t = run(board(rows, cols), 4, 2, 2048, 1536, 40);
        check(&format!("{cols}x{rows} 4x2 2048x1536"), &t);
    }
}
