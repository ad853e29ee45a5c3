//! Live calibration guidance on the simulated 4x2 planar array (the bench's `array8_4x2`
//! truth: OPENCV8 lenses, jittered poses): the corners the dance's board poses give each
//! camera (noise as the simulator's observations), fed to the guide pose by pose.

use glam::DVec3;
use parallax_calib::dataset::Dataset;
use parallax_calib::guide::{Guide, GuideOptions, GuideReport, MIN_VIEW_CORNERS};
use parallax_core::{Rng, Rt};
use parallax_sim::session::{SimSession, SimSessionOptions};

type Frameset = Vec<Option<Vec<Option<[f64; 2]>>>>;

/// Poses of the partial dance: the dance gives camera `k mod 8` pose `k` at its first anchor
/// (the image's top-left corner), so 8 poses cover only top-left parts of the images.
const PARTIAL_POSES: usize = 8;

/// Poses the demo's calibration session records (DanceOptions::default().n_poses).
const DEMO_POSES: usize = 40;

/// Closed-loop budget: the guided session gives up after this many poses.
const MAX_GUIDED_POSES: usize = 80;

fn session() -> (SimSession, Dataset) {
    let s = SimSession::new(SimSessionOptions::planar_4x2()).unwrap();
    let text = serde_json::to_string(&s.dataset_file()).unwrap();
    let ds = Dataset::from_json_str(&text, "sim planar_4x2").unwrap();
    (s, ds)
}

fn frameset(s: &SimSession, ds: &Dataset, pose: usize) -> Frameset {
    let frame = s.poses[pose].frame as i64;
    let mut out = vec![None; ds.cameras.len()];
    for o in &s.observations {
        if o.frame as i64 == frame {
            let c = ds
                .cameras
                .iter()
                .position(|c| c.id == o.camera as i64)
                .unwrap();
            out[c] = Some(o.corners.clone());
        }
    }
    out
}

/// What the true cameras see of a board at `rig_from_board`, with the session's corner noise.
fn observe(s: &SimSession, ds: &Dataset, rig_from_board: &Rt, rng: &mut Rng) -> Frameset {
    s.options
        .cameras
        .iter()
        .map(|cam| {
            let cam_from_board = cam.cam_from_rig.compose(rig_from_board);
            let v: Vec<Option<[f64; 2]>> = (0..ds.board.num_points())
                .map(|j| {
                    let p = cam_from_board.transform(DVec3::from(ds.board.point_flat(j)));
                    if !(p.z > 0.0) {
                        return None;
                    }
                    let q = cam.lens.project(p.to_array())?;
                    let inside = q[0] >= 0.0
                        && q[1] >= 0.0
                        && q[0] <= cam.width as f64 - 1.0
                        && q[1] <= cam.height as f64 - 1.0;
                    let n = s.options.noise_px;
                    inside.then(|| [q[0] + rng.gauss(n), q[1] + rng.gauss(n)])
                })
                .collect();
            (v.iter().flatten().count() >= MIN_VIEW_CORNERS).then_some(v)
        })
        .collect()
}

fn guide(ds: &Dataset) -> Guide {
    Guide::new(ds.cameras.clone(), ds.board, GuideOptions::default()).unwrap()
}

fn partial(s: &SimSession, ds: &Dataset) -> (Guide, GuideReport) {
    let mut g = guide(ds);
    for k in 0..PARTIAL_POSES {
        g.add_frameset(frameset(s, ds, k)).unwrap();
    }
    let r = g.update();
    (g, r)
}

#[test]
fn partial_dance_is_not_done_and_points_at_an_uncovered_cell() {
    let (s, ds) = session();
    let (mut g, r) = partial(&s, &ds);
    assert!(r.solved, "{}", r.status);
    assert!(
        !r.done,
        "a top-left-only dance cannot be done: {}",
        r.status
    );
    let next = r.next_pose.clone().expect("a suggestion");
    let c = ds.cameras.iter().position(|c| c.id == next.camera).unwrap();
    let cov = &r.cameras[c].coverage;
    let (col, row) = next.cell;
    assert_eq!(
        cov.corners[row * cov.grid.0 + col],
        0,
        "suggested cell {:?} of camera {} already holds corners: {:?}",
        next.cell,
        next.camera,
        cov.corners
    );
    eprintln!(
        "partial dance ({PARTIAL_POSES} poses): worst σ {:.3} px; next: camera {} cell {:?} at {:.2?} \
         tilt {:.0}° about {}, predicted worst σ {:.3} px",
        r.worst_sigma_px.unwrap(),
        next.camera,
        next.cell,
        next.centre_frac,
        next.tilt_deg,
        next.tilt_axis,
        next.predicted_worst_sigma_px.unwrap()
    );
    let before = r.worst_sigma_px.unwrap();
    let mut rng = Rng::new(7);
    let rt = Rt::from(&next.rt_rig_from_board.unwrap());
    assert!(g.add_frameset(observe(&s, &ds, &rt, &mut rng)).unwrap());
    let after = g.update();
    let a = after.worst_sigma_px.unwrap();
    assert!(
        a < before,
        "worst σ {a} px after the suggested pose vs {before} px before"
    );
}

/// How many guided poses reach the 0.1 px target, against the demo's fixed 40-pose dance.
/// Release-only (about a minute of solves): `cargo test --release -p parallax-calib --test
/// guide_sim -- --ignored --nocapture`.
#[test]
#[ignore = "release-only: closed-loop guidance, ~40 solves of an 8-camera OPENCV8 rig"]
fn guided_poses_reach_the_target_vs_the_fixed_dance() {
    let (s, ds) = session();
    // The fixed dance, all 40 poses.
    let mut fixed = guide(&ds);
    for k in 0..DEMO_POSES.min(s.poses.len()) {
        fixed.add_frameset(frameset(&s, &ds, k)).unwrap();
    }
    let fr = fixed.update();
    // Guided: the partial dance, then the suggested poses.
    let (mut g, mut r) = partial(&s, &ds);
    let mut rng = Rng::new(7);
    let mut trace = vec![(g.poses(), r.worst_sigma_px)];
    while !r.done && g.poses() < MAX_GUIDED_POSES {
        let Some(rt) = r
            .next_pose
            .as_ref()
            .and_then(|p| p.rt_rig_from_board.as_ref())
        else {
            panic!("no suggestion at {} poses: {}", g.poses(), r.status);
        };
        let rt = Rt::from(rt);
        g.add_frameset(observe(&s, &ds, &rt, &mut rng)).unwrap();
        r = g.update();
        trace.push((g.poses(), r.worst_sigma_px));
    }
    eprintln!("guided trace (poses, worst σ px): {trace:?}");
    eprintln!(
        "fixed {}-pose dance: worst σ {:?} px, done {}; guided: {} poses, worst σ {:?} px, done {}",
        fixed.poses(),
        fr.worst_sigma_px,
        fr.done,
        g.poses(),
        r.worst_sigma_px,
        r.done
    );
    assert!(
        r.done,
        "guidance did not reach the target in {MAX_GUIDED_POSES} poses: {}",
        r.status
    );
    let first = trace[0].1.unwrap();
    let last = r.worst_sigma_px.unwrap();
    assert!(
        last < first,
        "worst σ {last} px at the end vs {first} px after the partial dance"
    );
}
