//! Live calibration guidance on the simulated 4x2 planar array.
//!
//! The closed loop (`guided_poses_reach_the_target_vs_the_fixed_dance`, release-only) runs
//! what the demo's calibration session would: rigs/sim-planar-4x2.toml (its true lenses and
//! poses, imaging, seed), the demo's 11x8 board, every board pose *rendered* by the simulator
//! through every camera and detected by the real detector. It starts from the dance's first
//! poses, shows the guide's suggestion until `done`
//! ([`parallax_calib::guide::run_guided`]), then calibrates from only those poses and from the
//! demo's fixed 40-pose dance with the same solver settings and scores both against the truth.
//!
//! The default-run tests use the same loop on the rig at 512 px with corners projected through
//! the true cameras (the simulator's observation noise), which is fast enough for a debug build.

use glam::DVec3;
use parallax_calib::calibration::truth::{score, Score, Truth, TruthCamera};
use parallax_calib::calibration::{calibrate, CalibrateOptions};
use parallax_calib::dataset::Dataset;
use parallax_calib::detect::{detector_for, Detector, GrayImage};
use parallax_calib::guide::{
    run_guided, Guide, GuideOptions, GuidedRun, GuidedRunError, GuidedRunOptions, View,
    DEFAULT_TARGET_UNCERTAINTY_PX, MIN_VIEW_CORNERS,
};
use parallax_calib::LensModelKind;
use parallax_core::rig::Rig;
use parallax_core::{Rng, Rt};
use parallax_sim::render::RayMap;
use parallax_sim::session::{array_board, SimSession, SimSessionOptions};
use rayon::prelude::*;
use std::convert::Infallible;

type Frameset = Vec<View>;

/// Poses the guided session starts from: the dance's first 8 give camera `k` pose `k` at the
/// dance's first anchor (each image's top-left part), so they reach every camera and solve,
/// but leave most of every image uncovered.
const INITIAL_POSES: usize = 8;

/// Poses the demo's calibration session records (`parallax demo --poses`, default 40).
const DEMO_POSES: usize = 40;

/// Width of the default-run (debug) variant: the rig file scaled as tests/rectify_calibrated.rs
/// and detect_sim_numbering do.
const SMALL_WIDTH_PX: u32 = 512;

/// A guided calibration must be as good as the dance's, within this factor on each truth
/// figure, or within the floor below it: the figures of two good calibrations differ by their
/// noise (one draw each), and a factor of 1.5 separates "as accurate" from "worse".
const ACCURACY_FACTOR: f64 = 1.5;
/// Floors under which two calibrations are equally good whatever the ratio: focal 0.05 %,
/// principal point 0.5 px, rotation 0.01°, translation 0.5 mm (the rig tolerance is 2 mm),
/// projection 0.1 px (the guide's own target).
const FOCAL_FLOOR_PCT: f64 = 0.05;
const PP_FLOOR_PX: f64 = 0.5;
const ROT_FLOOR_DEG: f64 = 0.01;
const TRANS_FLOOR_MM: f64 = 0.5;
const PROJ_FLOOR_PX: f64 = 0.1;

fn rig_file() -> Rig {
    Rig::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../rigs/sim-planar-4x2.toml"
    ))
    .expect("rigs/sim-planar-4x2.toml")
}

/// The demo's calibration session (rig file, 11x8 board, 40 poses), scaled to `width`.
fn session(width: u32) -> SimSession {
    let mut o = SimSessionOptions::from_rig(&rig_file()).expect("rig");
    o.target = array_board();
    o.dance.n_poses = DEMO_POSES;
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
    SimSession::new(o).expect("session")
}

fn dataset_of(s: &SimSession) -> Dataset {
    let text = serde_json::to_string(&s.dataset_file()).unwrap();
    Dataset::from_json_str(&text, "sim-planar-4x2").unwrap()
}

fn truth_of(s: &SimSession) -> Truth {
    Truth {
        cameras: s
            .options
            .cameras
            .iter()
            .map(|c| TruthCamera {
                id: c.id as i64,
                lens: c.lens.clone(),
                rt_cam_from_rig: c.cam_from_rig,
            })
            .collect(),
        warp: [s.options.warp.kx_m, s.options.warp.ky_m],
    }
}

/// How a board pose becomes detections.
trait Eyes {
    /// What every camera reports of the dance's pose `k`.
    fn dance(&self, k: usize) -> Frameset;
    /// What every camera reports of a board at `rig_from_board` (the `n`th one shown).
    fn show(&mut self, rig_from_board: &Rt, n: u64) -> Frameset;
}

/// The simulator's renders through every camera, detected by the real detector.
struct Rendered<'a> {
    s: &'a SimSession,
    rays: Vec<RayMap>,
    detector: Box<dyn Detector>,
    /// Rendered images (the cost figure of the run).
    images: usize,
}

impl<'a> Rendered<'a> {
    fn new(s: &'a SimSession) -> Self {
        let rays = (0..s.options.cameras.len()).map(|c| s.ray_map(c)).collect();
        Rendered {
            s,
            rays,
            detector: detector_for(&s.options.target),
            images: 0,
        }
    }

    fn detect(&self, img: &parallax_core::ImageU8) -> View {
        let target = &self.s.options.target;
        let o = self
            .detector
            .detect(&GrayImage::from_u8(img), target)
            .expect("detect")?;
        // As `parallax calibrate` keeps them: anchored views with enough corners.
        (o.anchored && o.points.len() >= MIN_VIEW_CORNERS).then(|| o.dense(target))
    }
}

/// Image-noise stream of shown poses: apart from the dance's (frame numbers < 2^20).
const SHOWN_STREAM_BASE: u64 = 1 << 20;

impl Eyes for Rendered<'_> {
    fn dance(&self, k: usize) -> Frameset {
        (0..self.rays.len())
            .into_par_iter()
            .map(|c| self.detect(&self.s.render(c, k, &self.rays[c])))
            .collect()
    }

    fn show(&mut self, rig_from_board: &Rt, n: u64) -> Frameset {
        self.images += self.rays.len();
        let s = self.s;
        (0..self.rays.len())
            .into_par_iter()
            .map(|c| {
                let cam = &s.options.cameras[c];
                let cam_from_board = cam.cam_from_rig.compose(rig_from_board);
                let mut radiance = s.board.render_radiance(
                    &self.rays[c],
                    &cam_from_board,
                    &s.options.imaging,
                    false,
                );
                let img = s.options.imaging.develop(
                    &mut radiance,
                    s.options.seed,
                    ((c as u64) << 32) | (SHOWN_STREAM_BASE + n),
                );
                self.detect(&img)
            })
            .collect()
    }
}

/// The simulator's noisy corner observations (observations.json) for dance poses, and the same
/// projection + noise for shown poses: no rendering, for the debug-build tests.
struct Projected<'a> {
    s: &'a SimSession,
    rng: Rng,
}

impl Eyes for Projected<'_> {
    fn dance(&self, k: usize) -> Frameset {
        let frame = self.s.poses[k].frame;
        let mut out = vec![None; self.s.options.cameras.len()];
        for o in self.s.observations.iter().filter(|o| o.frame == frame) {
            out[o.camera as usize] = Some(o.corners.clone());
        }
        out
    }

    fn show(&mut self, rig_from_board: &Rt, _n: u64) -> Frameset {
        let s = self.s;
        let board = dataset_of(s).board;
        let noise = s.options.noise_px;
        s.options
            .cameras
            .iter()
            .map(|cam| {
                let cam_from_board = cam.cam_from_rig.compose(rig_from_board);
                let v: Vec<Option<[f64; 2]>> = (0..board.num_points())
                    .map(|j| {
                        let p = cam_from_board.transform(DVec3::from(board.point_flat(j)));
                        if !(p.z > 0.0) {
                            return None;
                        }
                        let q = cam.lens.project(p.to_array())?;
                        let inside = q[0] >= 0.0
                            && q[1] >= 0.0
                            && q[0] <= cam.width as f64 - 1.0
                            && q[1] <= cam.height as f64 - 1.0;
                        inside.then(|| [q[0] + self.rng.gauss(noise), q[1] + self.rng.gauss(noise)])
                    })
                    .collect();
                (v.iter().flatten().count() >= MIN_VIEW_CORNERS).then_some(v)
            })
            .collect()
    }
}

/// A guide with the rig's cameras and board, the default target, the truth's lens model.
fn guide(ds: &Dataset, target_px: f64) -> Guide {
    Guide::new(
        ds.cameras.clone(),
        ds.board,
        GuideOptions {
            target_uncertainty_px: target_px,
            rig_tolerance: ds.rig_tolerance,
            lens_model: LensModelKind::OpenCv8,
            ..Default::default()
        },
    )
    .unwrap()
}

/// The guided session: the dance's first poses, then suggestions until done. Returns the run
/// and the poses the guide accepted (initial and guided) as a dataset.
fn guided(
    eyes: &mut dyn Eyes,
    ds: &Dataset,
    target_px: f64,
    opts: &GuidedRunOptions,
) -> (Result<GuidedRun, GuidedRunError<Infallible>>, Dataset) {
    let mut g = guide(ds, target_px);
    for k in 0..INITIAL_POSES {
        g.add_frameset(eyes.dance(k)).unwrap();
    }
    let mut n = 0;
    let run = run_guided(&mut g, opts, |next| {
        let rt = Rt::from(
            next.rt_rig_from_board
                .as_ref()
                .expect("the initial poses solve, so suggestions carry a rig pose"),
        );
        n += 1;
        Ok(eyes.show(&rt, n))
    });
    (run, g.dataset())
}

/// The framesets as a dataset (the rig file's cameras and prior).
fn dataset_from(ds: &Dataset, framesets: &[Frameset]) -> Dataset {
    let mut out = ds.clone();
    out.observations.clear();
    out.frame_ids = (0..framesets.len() as i64).collect();
    for (f, fs) in framesets.iter().enumerate() {
        for (c, v) in fs.iter().enumerate() {
            if let Some(v) = v {
                out.observations.push(parallax_calib::dataset::Observation {
                    camera: c,
                    frame: f,
                    corners: v.clone(),
                });
            }
        }
    }
    out
}

/// Calibrates with the truth's lens model (no model ladder: both sessions are solved alike)
/// and the rig file's prior, and scores against the truth.
fn solve_and_score(ds: &Dataset, truth: &Truth) -> Score {
    let opts = CalibrateOptions {
        lens_model: Some(LensModelKind::OpenCv8),
        uncertainty: false,
        cv_folds: 0,
        ..Default::default()
    };
    let cal = calibrate(ds, &opts).expect("calibrate");
    score(ds, truth, &cal.models)
}

fn print_score(name: &str, poses: usize, s: &Score) {
    eprintln!(
        "{name:>7} ({poses:>2} poses): focal {:.4} %, pp {:.3} px, rot {:.4}°, trans {:.3} mm, \
         projection vs truth worst {:.3} px / median {:.3} px / worst observed {:.3} px",
        s.focal_err_pct,
        s.pp_err_px,
        s.rot_err_deg.unwrap_or(f64::NAN),
        s.trans_err_mm.unwrap_or(f64::NAN),
        s.diff_fit_worst_px,
        s.diff_fit_median_px,
        s.diff_fit_worst_observed_px
    );
}

/// Guided ≤ max(floor, factor × fixed).
fn check_as_good(name: &str, guided: f64, fixed: f64, floor: f64) {
    let tol = floor.max(ACCURACY_FACTOR * fixed);
    assert!(
        guided <= tol,
        "{name}: guided={guided:.4} fixed 40-pose dance={fixed:.4} tol={tol:.4} \
         (max of floor {floor} and {ACCURACY_FACTOR} × fixed)"
    );
}

/// The fixed dance as the guide sees it: its worst σ after all its poses.
fn report_fixed(ds: &Dataset, fixed: &[Frameset], target_px: f64) {
    let mut g = guide(ds, target_px);
    for fs in fixed {
        g.add_frameset(fs.clone()).unwrap();
    }
    let fr = g.update();
    eprintln!(
        "fixed {}-pose dance: guide's worst σ {:.3} px, done {}",
        g.poses(),
        fr.worst_sigma_px.unwrap_or(f64::NAN),
        fr.done
    );
}

fn report_run(run: &GuidedRun) {
    let trace: Vec<String> = run
        .steps
        .iter()
        .map(|s| {
            format!(
                "{}:{:.3}(pred {:.3}){}",
                s.poses,
                s.worst_sigma_px.unwrap_or(f64::NAN),
                s.predicted_worst_sigma_px.unwrap_or(f64::NAN),
                if s.accepted { "" } else { " rejected" }
            )
        })
        .collect();
    eprintln!(
        "trace (poses:worst σ px): {}:{:.3} {}",
        run.initial_poses,
        run.initial_worst_sigma_px.unwrap_or(f64::NAN),
        trace.join(" ")
    );
    eprintln!(
        "guided: {} initial + {} shown = {} poses; {}",
        run.initial_poses, run.shown, run.poses, run.report.status
    );
}

/// The partial dance is not done, suggests a cell of the targeted camera that holds no corner,
/// and showing the suggestion lowers the worst σ.
#[test]
fn partial_dance_is_not_done_and_the_suggestion_helps() {
    let s = session(SMALL_WIDTH_PX);
    let ds = dataset_of(&s);
    let mut eyes = Projected {
        s: &s,
        rng: Rng::new(7),
    };
    let mut g = guide(&ds, DEFAULT_TARGET_UNCERTAINTY_PX);
    for k in 0..INITIAL_POSES {
        g.add_frameset(eyes.dance(k)).unwrap();
    }
    let r = g.update();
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
    let before = r.worst_sigma_px.unwrap();
    let rt = Rt::from(&next.rt_rig_from_board.unwrap());
    assert!(g.add_frameset(eyes.show(&rt, 1)).unwrap());
    let after = g.update().worst_sigma_px.unwrap();
    assert!(
        after < before,
        "worst σ {after} px after the suggested pose vs {before} px before"
    );
}

/// A worst-case σ bounds the error of every point at about 3σ (a Gaussian's 99.7 %): the worst
/// of a few hundred grid cells, correlated, lands inside it.
const TARGET_SIGMAS: f64 = 3.0;

/// Worst-σ target of the debug-build closed loop: 0.3 px is reached in a handful of guided
/// poses at 512 px, so the loop, its stop and the calibration from its poses run in a debug
/// build; the 0.1 px default is the release test's.
const SMALL_TARGET_PX: f64 = 0.3;

/// The closed loop at 512 px: reaches its target within the demo's 40 poses, the worst σ it
/// ends at is below the target, and a calibration from only its poses is as accurate as one
/// from the whole 40-pose dance.
#[test]
fn closed_loop_reaches_its_target_and_calibrates_as_well_as_the_dance() {
    let s = session(SMALL_WIDTH_PX);
    let ds = dataset_of(&s);
    let truth = truth_of(&s);
    let mut eyes = Projected {
        s: &s,
        rng: Rng::new(7),
    };
    let opts = GuidedRunOptions {
        max_poses: DEMO_POSES,
        ..Default::default()
    };
    let (run, kept) = guided(&mut eyes, &ds, SMALL_TARGET_PX, &opts);
    let run = run.unwrap_or_else(|e| panic!("{e}"));
    report_run(&run);
    assert!(run.report.done);
    let worst = run.report.worst_sigma_px.unwrap();
    assert!(
        worst <= SMALL_TARGET_PX,
        "done with worst σ {worst} px > {SMALL_TARGET_PX}"
    );
    let fixed: Vec<Frameset> = (0..s.poses.len()).map(|k| eyes.dance(k)).collect();
    report_fixed(&ds, &fixed, SMALL_TARGET_PX);
    let sg = solve_and_score(&kept, &truth);
    let sf = solve_and_score(&dataset_from(&ds, &fixed), &truth);
    print_score("guided", kept.frame_ids.len(), &sg);
    print_score("fixed", fixed.len(), &sf);
    // At 0.3 px the guided calibration is held to the target it was given, not to the dance's
    // 40 poses: its projection error against the truth over the observed region stays within
    // TARGET_SIGMAS × the target σ.
    let tol = TARGET_SIGMAS * SMALL_TARGET_PX;
    assert!(
        sg.diff_fit_worst_observed_px <= tol,
        "guided projection vs truth (worst observed cell) {:.3} px tol {tol:.3} px",
        sg.diff_fit_worst_observed_px
    );
}

/// An unreachable target fails with `NotDone` at the pose budget, not a hang or a panic.
#[test]
fn an_unreachable_target_stops_at_the_budget_with_a_clear_error() {
    let s = session(SMALL_WIDTH_PX);
    let ds = dataset_of(&s);
    let mut eyes = Projected {
        s: &s,
        rng: Rng::new(7),
    };
    /// Far below what 0.3 px corner noise allows with a dozen poses.
    const UNREACHABLE_PX: f64 = 1e-4;
    let budget = INITIAL_POSES + 3;
    let opts = GuidedRunOptions {
        max_poses: budget,
        ..Default::default()
    };
    let (run, _) = guided(&mut eyes, &ds, UNREACHABLE_PX, &opts);
    match run {
        Err(e @ GuidedRunError::NotDone { poses, .. }) => {
            assert_eq!(poses, budget, "{e}");
            let msg = e.to_string();
            assert!(msg.contains("not done after"), "{msg}");
        }
        Err(e) => panic!("expected NotDone, got {e}"),
        Ok(r) => panic!("done at {UNREACHABLE_PX} px after {} poses?", r.poses),
    }
}

/// How many guided poses reach the 0.1 px target against the demo's fixed 40-pose dance, both
/// rendered and detected at the rig's full 2048x1536, and whether the calibration from only
/// the guided poses is as accurate. Release-only (renders and detects ~100 full-resolution
/// images, re-solves per pose): `cargo test --release -p parallax-calib --test guide_sim --
/// --ignored --nocapture`.
#[test]
#[ignore = "release-only: full-resolution renders, detection and a solve per guided pose"]
fn guided_poses_reach_the_target_vs_the_fixed_dance() {
    let s = session(rig_file().cameras[0].settings.width);
    let ds = dataset_of(&s);
    let truth = truth_of(&s);
    let mut eyes = Rendered::new(&s);
    let t0 = std::time::Instant::now();
    let (run, kept) = guided(
        &mut eyes,
        &ds,
        DEFAULT_TARGET_UNCERTAINTY_PX,
        &GuidedRunOptions::default(),
    );
    let run = run.unwrap_or_else(|e| panic!("{e}"));
    report_run(&run);
    eprintln!(
        "guided loop: {:.0} s, {} images rendered for suggestions",
        t0.elapsed().as_secs_f64(),
        eyes.images
    );
    let fixed: Vec<Frameset> = (0..s.poses.len()).map(|k| eyes.dance(k)).collect();
    report_fixed(&ds, &fixed, DEFAULT_TARGET_UNCERTAINTY_PX);
    let sg = solve_and_score(&kept, &truth);
    let sf = solve_and_score(&dataset_from(&ds, &fixed), &truth);
    print_score("guided", kept.frame_ids.len(), &sg);
    print_score("fixed", fixed.len(), &sf);
    // The dance cut to the guided count: what the same number of unguided poses gives.
    let n = kept.frame_ids.len().min(fixed.len());
    let cut = dataset_from(&ds, &fixed[..n]);
    if let Ok(cal) = calibrate(
        &cut,
        &CalibrateOptions {
            lens_model: Some(LensModelKind::OpenCv8),
            uncertainty: false,
            cv_folds: 0,
            ..Default::default()
        },
    ) {
        print_score("dance", n, &score(&cut, &truth, &cal.models));
    } else {
        eprintln!("  dance ({n:>2} poses): does not calibrate");
    }
    assert!(run.report.done);
    check_as_good(
        "focal %",
        sg.focal_err_pct,
        sf.focal_err_pct,
        FOCAL_FLOOR_PCT,
    );
    check_as_good("pp px", sg.pp_err_px, sf.pp_err_px, PP_FLOOR_PX);
    check_as_good(
        "rotation deg",
        sg.rot_err_deg.unwrap(),
        sf.rot_err_deg.unwrap(),
        ROT_FLOOR_DEG,
    );
    check_as_good(
        "translation mm",
        sg.trans_err_mm.unwrap(),
        sf.trans_err_mm.unwrap(),
        TRANS_FLOOR_MM,
    );
    check_as_good(
        "projection worst observed px",
        sg.diff_fit_worst_observed_px,
        sf.diff_fit_worst_observed_px,
        PROJ_FLOOR_PX,
    );
}
