//! The studio's moving object end to end: a rig whose `[sim.moving_object]` puts a ball
//! rolling across the daemon studio's room; a calibration session and a scene session recorded
//! through the daemon's HTTP API (sim backend); `calibrate --session` on the first recording;
//! `recon --dataset REC --calibration CAL --remove-dynamic` on the second, which sees the static
//! array's framesets as per-camera temporal stacks. No truth file is read before scoring; then
//! the recon's dynamic masks are scored against the studio's per-frame truth masks
//! (`sim-truth/dynamic_masks/<camera>/<frameset>.png`) and its held-out renders, inside the
//! ball's true mask of that view, against the object-free room and against the captured frame
//! (which shows the ball): the field must show the room behind the ball, not the ball.
//!
//! Small sizes (4 cameras of 320×240, 16 poses, 6 scene framesets, 64 px views, a short
//! training) so it runs in a debug build.

use std::path::{Path, PathBuf};
use std::process::Command;

mod daemon_support;

use parallax::cli::daemon::{daemon_state, studio_options, SimFrames};
use parallax::cli::demo::{record_session, LocalDaemon};
use parallax_calib::calibration::CalibrateOptions;
use parallax_calib::session::{self, SessionOptions};
use parallax_calib::{LensModelKind, Target};
use parallax_core::ImageF32;
use parallax_recon::io::read_png;
use parallax_recon::masks::iou;
use parallax_recon::metrics::psnr;
use parallax_recon::recording::{downsample_area, load_recording, RecordingOptions};

use daemon_support::CAMERAS;

/// Enough board poses for 4 cameras' OPENCV8 models with a few framesets to spare.
const POSES: usize = 16;
/// The ball (0.6 m across) crosses its 1.9 m path in 6 framesets, 0.38 m a step: a point of
/// the floor is covered in at most 2 of the 6 framesets, so each camera's temporal median over
/// the session is the room without it.
const CROSSING_FRAMESETS: u32 = 6;
const SCENE_FRAMESETS: usize = 6;
/// Reconstruction views: 320 / 5.
const VIEW_WIDTH: u32 = 64;
const STEPS: &str = "300";
const GRID: &str = "32";
/// Share of the ball's true pixels (centre rays, area-averaged to 64 px: the ball is ~14 px
/// across) inside the mask recon found, mean over the training frames. Well below 1 on these
/// GREY8 cameras: the ball's blue tiles are as dark in grey (~0.4) as the floor planks behind
/// them, a change below the detector's contrast floor (`dynamic::MIN_RESIDUAL` = 0.1), so only
/// its white tiles are found — and a change that small is also one the field need not be
/// kept from (the removal check below measures what matters). Measured 0.47 on average, 0.27
/// in the worst frame; a mask in the wrong place, or none, scores ~0.
const MIN_MASK_RECALL: f64 = 0.3;
/// Overlap of those masks with the ball's (the found masks also hold the rim grown by a pixel
/// and some of the moving shadow): measured 0.39 on average, 0.26 in the worst frame; a mask
/// in the wrong place scores ~0.
const MIN_MASK_IOU: f64 = 0.25;
/// Inside the ball's true mask of a held-out view, the render is this much closer (PSNR, dB)
/// to the object-free room than to the captured frame: a field that kept the ball would
/// match the capture instead (the ball's tiles against the floor and crate differ by far more
/// than the 1 DN sensor noise). Measured 11.7–17.1 dB.
const MIN_REMOVAL_MARGIN_DB: f64 = 3.0;
/// Held-out views that show the ball (after area-averaging to 64 px) and are scored: the ball
/// crosses most of each camera's view, so most of the 4 held-out views (every 5th of 24)
/// show it.
const MIN_SCORED_VIEWS: usize = 2;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn target_path() -> PathBuf {
    repo("calib/targets/checkerboard-11x8-40mm.toml")
}

/// A PNG as [0, 1] RGB (grey replicated).
fn rgb(path: &Path) -> ImageF32 {
    let img = read_png(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_unit_f32();
    if img.channels == 3 {
        return img;
    }
    let mut out = ImageF32::new(img.width, img.height, 3);
    for (o, &v) in out.data.chunks_exact_mut(3).zip(&img.data) {
        o.fill(v);
    }
    out
}

/// The first channel of a [0, 1] image.
fn first_channel(img: &ImageF32) -> ImageF32 {
    let mut out = ImageF32::new(img.width, img.height, 1);
    for (o, p) in out
        .data
        .iter_mut()
        .zip(img.data.chunks_exact(img.channels as usize))
    {
        *o = p[0];
    }
    out
}

/// A truth mask (full size, 0/255) area-averaged to `width`: > 0.5 where the ball covers more
/// than half of the view pixel.
fn truth_mask(path: &Path, width: u32) -> ImageF32 {
    let m = first_channel(&read_png(path).unwrap().to_unit_f32());
    downsample_area(&m, m.width / width).expect("an integer factor")
}

fn set(m: &ImageF32) -> usize {
    m.data.iter().filter(|v| **v > 0.5).count()
}

#[test]
fn daemon_recording_with_a_moving_object_removes_it() {
    let tmp = tmp_dir("daemon-moving");
    let rig = daemon_support::small_array(
        "daemonmove",
        "DM",
        &format!(
            "lens_jitter = {{ focal_rel = 0.01, center_px = 2.0, distortion_abs = 0.002 }}\n\
             pose_jitter = {{ rot_deg = 0.3, trans_mm = 0.6 }}\n\
             moving_object = {{ crossing_framesets = {CROSSING_FRAMESETS} }}\n"
        ),
    );
    let studio = studio_options(SimFrames::Studio, POSES, Some(&target_path())).unwrap();
    let state = daemon_state(
        rig.clone(),
        tmp.join("sessions"),
        1.0,
        false,
        &studio,
        |_| Ok(None),
    )
    .unwrap();
    let daemon = LocalDaemon::start(state).unwrap();
    let cal_rec = record_session(&daemon.client, "cal", "calibration", POSES).unwrap();
    let scene = record_session(&daemon.client, "scene", "scene", SCENE_FRAMESETS).unwrap();
    daemon.shutdown().unwrap();

    // Calibrate from the recording (the dance has no ball).
    let cal = tmp.join("cal");
    let out = session::run(
        &cal_rec,
        &cal,
        &SessionOptions {
            target: Target::load(&target_path()).unwrap(),
            rig: None,
            focal_px: None,
            calibrate: CalibrateOptions {
                lens_model: Some(LensModelKind::OpenCv8),
                ..Default::default()
            },
        },
    )
    .unwrap_or_else(|e| panic!("calibrating {}: {e}", cal_rec.display()));
    assert_eq!(
        out.report.recording.as_ref().map(|r| r.framesets_used),
        Some(POSES)
    );

    // Dynamic-object removal on the scene recording.
    let recon = tmp.join("recon");
    let o = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["recon", "--remove-dynamic", "--dataset"])
        .arg(&scene)
        .arg("--calibration")
        .arg(&cal)
        .args(["--width", &VIEW_WIDTH.to_string()])
        .args(["--depth-range", "0.5,7", "--steps", STEPS, "--grid", GRID])
        .arg("--out")
        .arg(&recon)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "recon --remove-dynamic failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(recon.join("metrics.json")).unwrap())
            .unwrap();
    assert_eq!(m["mode"], "remove_dynamic", "{m}");
    let used = &m["cameras"]["recording"];
    assert_eq!(used["framesets_used"], SCENE_FRAMESETS, "{m}");
    assert_eq!(used["views"], SCENE_FRAMESETS * CAMERAS, "{m}");
    let d = &m["dynamic"];
    assert_eq!(
        d["temporal_frames"], d["frames_total"],
        "every frame masked from its camera's temporal stack: {m}"
    );
    assert!(
        d["iou"].is_null() && d["masked_db"].is_null(),
        "no truth reaches the reconstruction of a recording: {m}"
    );

    // Scoring: the truth from here on only.
    let truth = scene.join(parallax_sim::session::studio::TRUTH_DIR);
    let cams = parallax_calib::calibration::folder::CalibrationFolder::read(&cal)
        .unwrap()
        .cameras;
    let (ds, _) = load_recording(
        &scene,
        &cams,
        &RecordingOptions {
            width: Some(VIEW_WIDTH),
            depth_range_m: Some([0.5, 7.0]),
            ..Default::default()
        },
    )
    .unwrap();
    // 1. The masks recon found against the ball's true masks, every training frame.
    let (mut ious, mut recalls) = (Vec::new(), Vec::new());
    for v in &ds.train {
        let found = first_channel(
            &read_png(&recon.join("dynamic_masks").join(format!("{}.png", v.name)))
                .unwrap()
                .to_unit_f32(),
        );
        let want = truth_mask(
            &truth.join("dynamic_masks").join(format!("{}.png", v.name)),
            VIEW_WIDTH,
        );
        ious.push(iou(&found, &want));
        let inside = found
            .data
            .iter()
            .zip(&want.data)
            .filter(|(f, w)| **f > 0.5 && **w > 0.5)
            .count();
        if set(&want) > 0 {
            recalls.push(inside as f64 / set(&want) as f64);
        }
    }
    let mean_iou = ious.iter().sum::<f64>() / ious.len() as f64;
    let mean_recall = recalls.iter().sum::<f64>() / recalls.len().max(1) as f64;
    // 2. Held-out renders inside the ball's true mask: the room behind it, not the ball.
    let mut scored = Vec::new();
    for v in &ds.test {
        let mask = truth_mask(
            &truth.join("dynamic_masks").join(format!("{}.png", v.name)),
            VIEW_WIDTH,
        );
        if set(&mask) == 0 {
            continue;
        }
        let cam = v.camera_id.as_deref().unwrap();
        let clean = rgb(&truth.join("clean").join(format!("{cam}.png")));
        let clean = downsample_area(&clean, clean.width / VIEW_WIDTH).unwrap();
        let render = rgb(&recon.join("renders").join(format!("{}.png", v.name)));
        let to_clean = psnr(&render, &clean, Some(&mask)).unwrap();
        let to_capture = psnr(&render, &v.rgb_premul, Some(&mask)).unwrap();
        scored.push((v.name.clone(), to_clean, to_capture, set(&mask)));
    }
    eprintln!(
        "moving object: mean mask IoU {mean_iou:.3} over {} frames ({:?}), mean recall \
         {mean_recall:.3} ({:?}); held-out views (name, PSNR to the object-free room, PSNR to \
         the capture, ball pixels): {scored:?}",
        ious.len(),
        ious.iter()
            .map(|x| (x * 100.0).round() / 100.0)
            .collect::<Vec<_>>(),
        recalls
            .iter()
            .map(|x| (x * 100.0).round() / 100.0)
            .collect::<Vec<_>>()
    );
    assert!(
        mean_recall >= MIN_MASK_RECALL,
        "the masks hold {mean_recall:.3} of the ball's pixels < {MIN_MASK_RECALL}"
    );
    assert!(
        mean_iou >= MIN_MASK_IOU,
        "mean mask IoU {mean_iou:.3} < {MIN_MASK_IOU}"
    );
    assert!(
        scored.len() >= MIN_SCORED_VIEWS,
        "{} held-out views show the ball (< {MIN_SCORED_VIEWS})",
        scored.len()
    );
    for (name, to_clean, to_capture, _) in &scored {
        assert!(
            *to_clean >= *to_capture + MIN_REMOVAL_MARGIN_DB,
            "{name}: inside the ball the render is {to_clean:.2} dB from the object-free room \
             and {to_capture:.2} dB from the capture: margin < {MIN_REMOVAL_MARGIN_DB} dB"
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
