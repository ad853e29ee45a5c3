//! Live calibration guidance on the daemon's own sim studio: a daemon started with a target
//! (as `parallax daemon --target T.toml`) whose sim cameras show the calibration dance while a
//! calibration session records must fill `/status` `calibration_guide` — accepted board poses,
//! one entry per camera, a `done` flag — from the frames it records, with no test pattern and
//! no simulator file involved.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

mod daemon_support;

use parallax::cli::daemon::{daemon_state, studio_options, SimFrames};
use parallax::cli::demo::{record_guided_session, LocalDaemon};
use parallax::daemon::live::{rig_tolerance, LiveOptions};
use parallax_calib::guide::GuideOptions;
use parallax_calib::Target;

use daemon_support::CAMERAS;
/// Board poses the dance shows (one trigger each).
const POSES: usize = 12;
/// The live worker detects on previews behind the recorder; it may still be working when the
/// session stops. Bounded so a guide that never fills fails instead of hanging.
const GUIDE_WAIT: Duration = Duration::from_secs(300);
/// Accepted poses the guide must report at least.
const MIN_POSES: usize = 4;
/// Framesets the guide must have looked at, of those recorded: the guided session waits for
/// the guide before each pose, but the live worker still skips a frameset that arrives
/// within its preview interval of the one before (two in flight can arrive together), so
/// not all; unguided on an idle machine it saw under a third.
const MIN_SEEN_FRACTION: f64 = 0.5;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

#[test]
fn calibration_guide_fills_from_the_studio_dance() {
    let tmp = std::env::temp_dir().join(format!("parallax-live-guide-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let target_path = repo("calib/targets/checkerboard-11x8-40mm.toml");
    let target = Target::load(&target_path).unwrap();
    let studio = studio_options(SimFrames::Studio, POSES, Some(&target_path)).unwrap();
    let state = daemon_state(
        daemon_support::small_array("liveguide", "LG", ""),
        tmp.join("sessions"),
        1.0,
        false,
        &studio,
        |p| {
            Ok(Some(LiveOptions {
                target: Some(target.clone()),
                guide: GuideOptions {
                    rig_tolerance: rig_tolerance(p.rig()),
                    ..Default::default()
                },
                calibration: None,
                drift: Default::default(),
            }))
        },
    )
    .unwrap();
    assert!(state.live.is_some() && state.studio.is_some());
    let daemon = LocalDaemon::start(state).unwrap();
    let (_, stop) = record_guided_session(&daemon.client, "cal", POSES).unwrap();
    eprintln!(
        "guided session: {} poses shown, done: {}",
        stop.triggers,
        stop.done.is_some()
    );

    let t0 = Instant::now();
    let guide = loop {
        let st = daemon.client.get("/status").unwrap().json().unwrap();
        let g = st["calibration_guide"].clone();
        let poses = g["poses"].as_u64().unwrap_or(0) as usize;
        // The guide has caught up with every frameset it took.
        if poses >= MIN_POSES && st["live_jobs_pending"].as_u64() == Some(0) {
            break g;
        }
        assert!(
            t0.elapsed() < GUIDE_WAIT,
            "calibration_guide did not reach {MIN_POSES} poses in {GUIDE_WAIT:?}: {st}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    daemon.shutdown().unwrap();
    eprintln!(
        "guide: {} poses, done {}, worst σ {}, status {}",
        guide["poses"], guide["done"], guide["worst_sigma_px"], guide["status"]
    );
    assert_eq!(
        guide["cameras"].as_array().map(Vec::len),
        Some(CAMERAS),
        "{guide}"
    );
    assert!(guide["done"].is_boolean(), "{guide}");
    let seen = guide["framesets_seen"].as_u64().unwrap_or(0) as usize;
    assert!(
        seen as f64 >= MIN_SEEN_FRACTION * stop.triggers as f64 && seen >= MIN_POSES,
        "{seen} of {} framesets seen: {guide}",
        stop.triggers
    );
    let _ = std::fs::remove_dir_all(&tmp);
}
