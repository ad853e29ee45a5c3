//! Object removal on the simulator's room (`Scene::room`, the crate at the centre), the
//! condition of the removal goal: the background behind the object is seen from other views
//! because the planar 4x2 array orbits the crate across framesets.

use std::path::PathBuf;

use parallax::cli::recon::{
    sim_room_orbit_scene, sim_room_scene, SIM_ROOM_FRAMESETS, SIM_ROOM_WIDTH,
};
use parallax_recon::bench::{run_removal_on, RemovalScene};
use parallax_recon::removal::{object_masks, seen_from_other_views};

/// The removal goal of issue 6: view selection beats per-frame inpainting by this much.
const MIN_GAIN_OVER_INPAINT_DB: f64 = 2.0;
/// Orbiting the crate, nearly all of what it hides in a held-out view (all but the floor
/// under it and slivers at its foot) is seen by some training view: measured 0.87 (the 40°
/// arc: 0.63).
const ORBIT_MIN_SEEN_SHARE: f64 = 0.8;
/// `parallax sim scene`'s default path: 5 positions over 40° in front of the crate.
const ARC_SWEEP_DEG: f64 = 40.0;
const ARC_FRAMESETS: usize = 5;

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax_rm_room_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Share of the held-out views' object-mask pixels (the simulator's exact masks) whose
/// object-free surface some training view sees.
fn seen_share(sc: &RemovalScene) -> f64 {
    let masks = object_masks(&sc.dataset.test, None, &Default::default()).unwrap();
    let seen = seen_from_other_views(&sc.dataset, &masks);
    let count = |v: &[f32]| v.iter().filter(|&&x| x > 0.5).count() as f64;
    let m: f64 = masks.iter().map(|m| count(&m.data)).sum();
    let s: f64 = seen.iter().map(|m| count(&m.data)).sum();
    assert!(m > 0.0, "no held-out view sees the crate");
    s / m
}

#[test]
fn orbit_sees_behind_the_crate_and_the_front_arc_does_not() {
    let (d1, d2) = (tempdir("orbit"), tempdir("arc"));
    let orbit = sim_room_orbit_scene(&d1, SIM_ROOM_WIDTH, SIM_ROOM_FRAMESETS).unwrap();
    let arc = sim_room_scene(&d2, SIM_ROOM_WIDTH, ARC_FRAMESETS, ARC_SWEEP_DEG).unwrap();
    let (so, sa) = (seen_share(&orbit), seen_share(&arc));
    eprintln!("seen from other views: orbit {so:.3}, 40° arc {sa:.3}");
    assert!(
        so >= ORBIT_MIN_SEEN_SHARE,
        "orbit: seen share {so:.3} < {ORBIT_MIN_SEEN_SHARE}"
    );
    assert!(so > sa, "orbit seen share {so:.3} <= arc's {sa:.3}");
    let _ = std::fs::remove_dir_all(&d1);
    let _ = std::fs::remove_dir_all(&d2);
}

/// Three 900-step trainings at 64 px ((b), (c), and (c) with the multi-view check toggled;
/// ~2.5 min in release on 2 contended cores, far longer in debug):
/// `cargo test --release --test recon_removal_room -- --ignored`. Measured (a) 30.83,
/// (b) 33.16, (c) 34.04 dB, bit-identical with RAYON_NUM_THREADS=1 and 2.
#[test]
#[ignore]
fn view_selection_beats_all_views_and_inpainting_on_the_room() {
    let dir = tempdir("goal");
    let sc = sim_room_orbit_scene(&dir, SIM_ROOM_WIDTH, SIM_ROOM_FRAMESETS).unwrap();
    let r = run_removal_on(&sc, &|s| eprintln!("{s}")).unwrap();
    let (a, b, c) = (
        r.inpaint_only_db.unwrap(),
        r.all_views_db.unwrap(),
        r.view_selection_db.unwrap(),
    );
    eprintln!(
        "masked PSNR: (a) {a:.2} (b) {b:.2} (c) {c:.2} dB, seen share {:?}",
        r.seen_share
    );
    assert!(
        c >= b,
        "(c) view selection {c:.2} dB < (b) all views {b:.2} dB"
    );
    assert!(
        c >= a + MIN_GAIN_OVER_INPAINT_DB,
        "(c) view selection {c:.2} dB < (a) inpaint-only {a:.2} dB + {MIN_GAIN_OVER_INPAINT_DB} dB"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
