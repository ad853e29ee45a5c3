use super::*;
use crate::dataset::synth::{generate, SynthOptions, SynthTruth};
use crate::lens::Lens;
use parallax_core::Rng;

/// Corner noise of the synthetic views (px), the synthesiser's default.
const NOISE_PX: f64 = 0.3;

fn small_rig() -> SynthOptions {
    SynthOptions {
        cameras: 2,
        grid_cols: 2,
        frames: 40,
        image_width: 640,
        image_height: 480,
        lens: Lens {
            kind: LensModelKind::Pinhole,
            params: vec![500.0, 500.0, 319.5, 239.5],
        },
        board: Board {
            rows: 6,
            cols: 8,
            spacing_m: 0.04,
        },
        distance_m: (0.6, 1.0),
        noise_px: NOISE_PX,
        seed: 3,
        ..Default::default()
    }
}

fn guide_for(ds: &Dataset) -> Guide {
    Guide::new(
        ds.cameras.clone(),
        ds.board,
        GuideOptions {
            lens_model: LensModelKind::Pinhole,
            ..Default::default()
        },
    )
    .unwrap()
}

fn frameset(ds: &Dataset, frame: usize) -> Vec<Option<Vec<Option<[f64; 2]>>>> {
    let mut out = vec![None; ds.cameras.len()];
    for o in ds.observations.iter().filter(|o| o.frame == frame) {
        out[o.camera] = Some(o.corners.clone());
    }
    out
}

/// Board centre pixel of frame `f` in camera `c` (truth).
fn centre_px(truth: &SynthTruth, board: &Board, c: usize, f: usize) -> Option<[f64; 2]> {
    let p = truth.rt_cam_from_rig[c]
        .compose(&truth.rt_rig_from_board[f])
        .transform(board_centre(board));
    truth.lenses[c].project(p.to_array())
}

/// What the cameras of `truth` see of a board at `rig_from_board`, with noise.
fn observe(
    truth: &SynthTruth,
    ds: &Dataset,
    rig_from_board: &Rt,
    rng: &mut Rng,
) -> Vec<Option<Vec<Option<[f64; 2]>>>> {
    (0..ds.cameras.len())
        .map(|c| {
            let spec = &ds.cameras[c];
            let cam_from_board = truth.rt_cam_from_rig[c].compose(rig_from_board);
            let v: Vec<Option<[f64; 2]>> = (0..ds.board.num_points())
                .map(|j| {
                    let p = cam_from_board.transform(DVec3::from(ds.board.point_flat(j)));
                    let q = truth.lenses[c].project(p.to_array())?;
                    let inside = q[0] >= 0.0
                        && q[1] >= 0.0
                        && q[0] <= spec.image_width as f64 - 1.0
                        && q[1] <= spec.image_height as f64 - 1.0;
                    inside.then(|| [q[0] + rng.gauss(NOISE_PX), q[1] + rng.gauss(NOISE_PX)])
                })
                .collect();
            (v.iter().flatten().count() >= MIN_VIEW_CORNERS).then_some(v)
        })
        .collect()
}

#[test]
fn bad_input_is_refused_with_what_is_wrong() {
    let (ds, _) = generate(&small_rig());
    assert_eq!(
        Guide::new(Vec::new(), ds.board, GuideOptions::default()).err(),
        Some(GuideError::NoCameras)
    );
    let bad = GuideOptions {
        target_uncertainty_px: f64::NAN,
        ..Default::default()
    };
    assert!(matches!(
        Guide::new(ds.cameras.clone(), ds.board, bad).err(),
        Some(GuideError::Target(_))
    ));
    let mut g = guide_for(&ds);
    assert_eq!(
        g.add_frameset(vec![None]),
        Err(GuideError::CameraCount { got: 1, want: 2 })
    );
    assert_eq!(
        g.add_frameset(vec![Some(vec![None; 3]), None]),
        Err(GuideError::CornerCount {
            camera: 0,
            got: 3,
            want: 48
        })
    );
}

#[test]
fn a_board_held_still_is_one_pose() {
    let (ds, _) = generate(&small_rig());
    let mut g = guide_for(&ds);
    let fs = frameset(&ds, 0);
    assert!(g.add_frameset(fs.clone()).unwrap());
    // The same pose again with sub-pixel jitter: not a new view.
    let jittered: Vec<_> = fs
        .iter()
        .map(|v| {
            v.as_ref().map(|v| {
                v.iter()
                    .map(|q| q.map(|q| [q[0] + 0.4, q[1] - 0.3]))
                    .collect()
            })
        })
        .collect();
    assert!(!g.add_frameset(jittered).unwrap());
    assert!(g.add_frameset(frameset(&ds, 1)).unwrap());
    assert_eq!(g.poses(), 2);
    let report = g.update();
    assert!(!report.done, "two poses cannot be done: {}", report.status);
    assert!(report.next_pose.is_some(), "{}", report.status);
}

/// Only boards in the left half of camera 0's image: not done, the σ on the right is larger,
/// the suggestion lands on the right, and showing it lowers the worst σ.
#[test]
fn partial_dance_gets_a_suggestion_in_the_uncovered_half() {
    let opts = small_rig();
    let (ds, truth) = generate(&opts);
    let mut g = guide_for(&ds);
    let half = opts.image_width as f64 / 2.0;
    let mut used = 0;
    for f in 0..ds.frame_ids.len() {
        let left = centre_px(&truth, &ds.board, 0, f).is_some_and(|q| q[0] < half * 0.8);
        let fs = frameset(&ds, f);
        if left && fs.iter().all(|v| v.is_some()) && g.add_frameset(fs).unwrap() {
            used += 1;
        }
        if used == 10 {
            break;
        }
    }
    assert!(
        used >= 6,
        "only {used} left-half frames in the synthetic dance"
    );
    let r = g.update();
    assert!(r.solved, "{}", r.status);
    assert!(!r.done, "left-half dance must not be done: {}", r.status);
    let cam0 = &r.cameras[0];
    let grid = cam0.coverage.grid;
    let mean_sigma = |right: bool| {
        let v: Vec<f64> = (0..grid.0 * grid.1)
            .filter(|i| ((i % grid.0) >= grid.0 / 2) == right)
            .filter_map(|i| cam0.sigma_px[i])
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let (l, rr) = (mean_sigma(false), mean_sigma(true));
    assert!(rr > l, "σ right {rr} should exceed σ left {l}");
    let s = r.next_pose.clone().expect("a suggestion");
    // Whichever camera it targets, the board must land in camera 0's uncovered right part.
    let v0 = s.views[0].centre_px.expect("camera 0 sees the suggestion");
    assert!(
        v0[0] > half * 0.8,
        "suggested board centre in camera 0 at u = {:.0} px, expected right of {:.0}",
        v0[0],
        half * 0.8
    );
    let before = r.worst_sigma_px.unwrap();
    let predicted = s.predicted_worst_sigma_px.unwrap();
    assert!(
        predicted < before,
        "predicted {predicted} px vs current {before} px"
    );
    let rt = Rt::from(&s.rt_rig_from_board.unwrap());
    let mut rng = Rng::new(11);
    assert!(g.add_frameset(observe(&truth, &ds, &rt, &mut rng)).unwrap());
    let after = g.update().worst_sigma_px.unwrap();
    assert!(
        after < before,
        "worst σ after showing the suggested pose {after} px vs before {before} px"
    );
}
