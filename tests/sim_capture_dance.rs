//! A simulated calibration dance (and a scene) recorded through the capture path: sim backend
//! drawing from the dance source → pipeline (camera threads, grouping, writer) → session
//! directory, with the truth files beside it. Checked against a direct render with the same
//! seed, the virtual clock's timing model and the truth files.

use std::path::Path;

use parallax::capture::simrec::{record_dance, record_scene, SimRecording};
use parallax::record::FrameRow;
use parallax_core::Rig;
use parallax_sim::rig::REALTIME_EPOCH_NS;
use parallax_sim::session::files::read_png;
use parallax_sim::session::scene::{write_scene, SimSceneOptions};
use parallax_sim::session::source::optical_image;
use parallax_sim::session::{SimSession, SimSessionOptions};

const CAMERAS: usize = 4;
const POSES: usize = 6;
const RATE_HZ: f64 = 10.0;
const EXPOSURE_US: f64 = 2000.0;
const TRIGGER_LATENCY_US: f64 = 150.0;
const TRIGGER_JITTER_US: f64 = 40.0;
const HOST_LATENCY_US: f64 = 6000.0;
const HOST_JITTER_US: f64 = 800.0;
/// Gaussian timing jitter: a draw beyond 6σ has probability ~2e-9; 24 frames never see one.
const JITTER_SIGMAS: f64 = 6.0;

/// `n` GREY8 cameras of `w`x`h` on a 2-column grid at 120 mm pitch, the bench's array lens
/// scaled to `w`, software trigger at 10 Hz, no drops or corruption.
fn rig_text(n: usize, w: u32, h: u32, format: &str, sim: &str) -> String {
    let s = w as f64 / 2048.0;
    let (f, cx, cy) = (1500.0 * s, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let mut t = format!(
        "[rig]\nid = \"simcap\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\n\
         rate_hz = {RATE_HZ}\n\n"
    );
    for i in 0..n {
        let (col, row) = (i % 2, i / 2);
        t += &format!(
            "[[camera]]\nid = \"cam{i}\"\nbackend = \"sim\"\nserial = \"SC{i}\"\n\
             resolution = [{w}, {h}]\npixel_format = \"{format}\"\nfps = {RATE_HZ}\n\
             exposure_us = {EXPOSURE_US}\ngain_db = 0.0\n\
             lens = {{ model = \"LENSMODEL_OPENCV8\", intrinsics = [{f}, {f}, {cx}, {cy}, -0.12, \
             0.05, 0.0002, -0.0001, -0.005, 0.02, 0.004, 0.0005] }}\n\
             cam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}, {}, 0.0] }}\n\n",
            -120.0 * col as f64,
            -120.0 * row as f64
        );
    }
    t += &format!(
        "[sim]\nseed = 77\n{sim}\nclock_offset_spread_us = 3000.0\ndrift_spread_ppm = 20.0\n\
         trigger_latency_us = {TRIGGER_LATENCY_US}\ntrigger_jitter_us = {TRIGGER_JITTER_US}\n\
         host_latency_us = {HOST_LATENCY_US}\nhost_jitter_us = {HOST_JITTER_US}\n\
         drop_rate = 0.0\ncorrupt_rate = 0.0\n"
    );
    t
}

fn rig(sim: &str) -> Rig {
    Rig::parse(&rig_text(CAMERAS, 320, 240, "GREY8", sim), "simcap.toml")
        .unwrap_or_else(|e| panic!("{e}"))
}

fn options(rig: &Rig) -> SimSessionOptions {
    let mut o = SimSessionOptions::from_rig(rig).expect("session options");
    o.dance.n_poses = POSES;
    o
}

/// Grey samples of a recorded frame.
fn load(dir: &Path, row: &FrameRow) -> Vec<u16> {
    let (w, h, ch, data) = read_png(&dir.join(&row.file)).expect("png");
    assert_eq!((w, h, ch), (row.width, row.height, 1), "{}", row.file);
    data
}

/// Every frameset complete, framesets = triggers = poses, and the rows follow the virtual
/// clock's timing model: trigger `s` fires at `s · period`, the exposure starts after the
/// camera's trigger latency (± jitter) and arrives after the host latency (± jitter).
fn check_recording(rig: &Rig, rec: &SimRecording) {
    assert_eq!(rec.summary.framesets_written, POSES as u64);
    assert_eq!(rec.summary.framesets_complete, POSES as u64);
    assert_eq!(rec.summary.frames_written, (POSES * CAMERAS) as u64);
    assert_eq!(rec.waits_timed_out, 0);
    assert_eq!(rec.rows.len(), POSES * CAMERAS);
    for f in ["manifest.json", "frames.csv", "events.jsonl", "rig.toml"] {
        assert!(rec.dir.join(f).is_file(), "{f} missing");
    }
    let period = rec.period_ns as f64;
    let mut last_host = [i64::MIN; CAMERAS];
    for r in &rec.rows {
        let ci = rig
            .cameras
            .iter()
            .position(|c| c.id == r.camera)
            .expect("rig camera");
        assert_eq!(
            r.file,
            format!("cams/{}/{:08}.png", r.camera, r.frameset),
            "file naming"
        );
        let s = r.trigger_seq.expect("triggered frame");
        assert_eq!(s, r.frameset, "frameset index = trigger sequence");
        assert_eq!(r.flags & 0b111, 0, "no error flags on {}", r.file);
        let truth = rig.sim_camera(ci).expect("sim truth");
        let t_fire = s as f64 * period;
        let start = t_fire + truth.trigger_latency_ns;
        let mid = start + EXPOSURE_US * 1e3 / 2.0;
        let dev_expect = truth.device_ns(mid.round() as i64);
        let dev_tol = JITTER_SIGMAS * truth.trigger_jitter_ns * (1.0 + 1e-3) + 2.0;
        let dev_err = (r.device_ns - dev_expect) as f64;
        assert!(
            dev_err.abs() <= dev_tol,
            "{}: device_ns {} expected {dev_expect} ± {dev_tol} (err {dev_err})",
            r.file,
            r.device_ns
        );
        let host_expect = start + EXPOSURE_US * 1e3 + truth.host_latency_ns;
        let host_tol =
            JITTER_SIGMAS * (truth.trigger_jitter_ns.powi(2) + truth.host_jitter_ns.powi(2)).sqrt();
        let host_err = r.host_mono_ns as f64 - host_expect;
        assert!(
            host_err.abs() <= host_tol,
            "{}: host_mono_ns {} expected {host_expect:.0} ± {host_tol:.0}",
            r.file,
            r.host_mono_ns
        );
        assert_eq!(r.realtime_ns, r.host_mono_ns + REALTIME_EPOCH_NS);
        assert!(
            r.host_mono_ns > last_host[ci],
            "{}: host time not increasing",
            r.file
        );
        last_host[ci] = r.host_mono_ns;
    }
}

/// Truth files present and keyed by the recorded frameset indices.
fn check_truth(dir: &Path, truth: &SimSession) {
    for f in ["truth.json", "observations.json"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    for i in 0..CAMERAS {
        let p = dir.join("truth").join(format!("camera-{i}.cameramodel"));
        assert!(p.is_file(), "{} missing", p.display());
    }
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).expect("read"))
            .expect("truth.json");
    let frames: Vec<u64> = t["board_poses"]
        .as_array()
        .expect("board_poses")
        .iter()
        .map(|p| p["frame"].as_u64().expect("frame"))
        .collect();
    assert_eq!(frames, (0..POSES as u64).collect::<Vec<_>>());
    let o: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("observations.json")).expect("read"),
    )
    .expect("observations.json");
    let obs = o["observations"].as_array().expect("observations");
    assert_eq!(obs.len(), truth.observations.len());
    assert!(!obs.is_empty(), "no camera saw the board");
    for ob in obs {
        let (c, f) = (
            ob["camera"].as_u64().expect("camera"),
            ob["frame"].as_u64().expect("frame"),
        );
        let img = dir.join(format!("cams/cam{c}/{f:08}.png"));
        assert!(img.is_file(), "observation without image {}", img.display());
    }
}

/// Noise-free sensor (no pixel noise, no vignetting): every recorded frame equals the direct
/// render of the same session (same seed) pixel for pixel.
#[test]
fn dance_through_capture_matches_direct_render() {
    let rig = rig("pixel_noise_dn = 0.0\nblur_px = 0.6\nvignetting = 0.0");
    let tmp = tempdir("exact");
    let dir = tmp.join("session");
    let (rec, truth) = record_dance(&rig, options(&rig), &dir).expect("record");
    check_recording(&rig, &rec);
    check_truth(&rec.dir, &truth);

    let direct = SimSession::new(options(&rig)).expect("session");
    for ci in 0..CAMERAS {
        let rays = direct.ray_map(ci);
        for k in 0..POSES {
            let row = rec
                .rows
                .iter()
                .find(|r| r.camera == format!("cam{ci}") && r.frameset == k as u64)
                .expect("row");
            let got = load(&rec.dir, row);
            let want = direct.render(ci, k, &rays);
            let differ = got
                .iter()
                .zip(&want.data)
                .filter(|(a, b)| **a != **b as u16)
                .count();
            assert_eq!(differ, 0, "camera {ci} pose {k}: {differ} pixels differ");
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// Sensor noise and vignetting are the backend's: recorded = round(optical · vignetting + n),
/// n ~ N(0, σ²). Against the noise-free optical image with the same vignetting the residual has
/// mean ≈ 0 and standard deviation √(σ² + 1/12) (the second quantisation).
#[test]
fn dance_through_capture_noise_is_the_backends() {
    const NOISE_DN: f64 = 2.0;
    const VIGNETTING: f64 = 0.2;
    const BLUR_PX: f64 = 0.6;
    // ~1.8 M residuals: the mean's standard error is 0.0015 DN and the standard deviation's
    // relative standard error 0.05 %; these bounds leave room for the vignetting being applied
    // after the blur instead of before (a sub-0.01 DN effect on this smooth gain).
    const MEAN_TOL_DN: f64 = 0.05;
    const STD_REL_TOL: f64 = 0.03;
    // Residuals where the optical image is within this of 0 or 255 are clipped: skipped.
    const CLIP_MARGIN_DN: f64 = 4.0 * NOISE_DN;
    let rig = rig(&format!(
        "pixel_noise_dn = {NOISE_DN}\nblur_px = {BLUR_PX}\nvignetting = {VIGNETTING}"
    ));
    let tmp = tempdir("noisy");
    let dir = tmp.join("session");
    let (rec, _) = record_dance(&rig, options(&rig), &dir).expect("record");
    check_recording(&rig, &rec);
    let direct = SimSession::new(options(&rig)).expect("session");
    let (mut n, mut s1, mut s2) = (0usize, 0.0f64, 0.0f64);
    for ci in 0..CAMERAS {
        let rays = direct.ray_map(ci);
        for k in 0..POSES {
            let row = rec
                .rows
                .iter()
                .find(|r| r.camera == format!("cam{ci}") && r.frameset == k as u64)
                .expect("row");
            let got = load(&rec.dir, row);
            let optical = optical_image(&direct, ci, k, &rays, BLUR_PX);
            let (w, h) = (optical.width, optical.height);
            let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
            let r2c = cx * cx + cy * cy;
            for y in 0..h {
                for x in 0..w {
                    let r2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                    let i = (y * w + x) as usize;
                    let e = optical.data[i] as f64 * (1.0 - VIGNETTING * r2 / r2c);
                    if !(CLIP_MARGIN_DN..=255.0 - CLIP_MARGIN_DN).contains(&e) {
                        continue;
                    }
                    let d = got[i] as f64 - e;
                    n += 1;
                    s1 += d;
                    s2 += d * d;
                }
            }
        }
    }
    let mean = s1 / n as f64;
    let std = (s2 / n as f64 - mean * mean).sqrt();
    let want_std = (NOISE_DN * NOISE_DN + 1.0 / 12.0).sqrt();
    eprintln!("residual: n = {n}, mean {mean:.4} DN, σ {std:.4} DN (expected {want_std:.4})");
    assert!(
        mean.abs() < MEAN_TOL_DN,
        "residual mean {mean:.4} DN, tolerance {MEAN_TOL_DN} (n = {n})"
    );
    assert!(
        (std / want_std - 1.0).abs() < STD_REL_TOL,
        "residual σ {std:.4} DN, expected {want_std:.4} ± {:.1} % (n = {n})",
        STD_REL_TOL * 100.0
    );
    let _ = std::fs::remove_dir_all(&tmp);
}

/// A 2-camera, 2-frameset scene recorded through the capture path with a noise-free, blur-free
/// sensor: the RGB frames equal the direct writer's images, the ground truth is beside them and
/// `transforms.json` points at the recorded frames.
#[test]
fn scene_through_capture_matches_direct_writer() {
    const W: u32 = 64;
    const H: u32 = 48;
    let text = rig_text(
        2,
        W,
        H,
        "RGB8",
        "pixel_noise_dn = 0.0\nblur_px = 0.0\nvignetting = 0.0",
    );
    let rig = Rig::parse(&text, "simcap-scene.toml").unwrap_or_else(|e| panic!("{e}"));
    let mut o = SimSceneOptions::from_rig(&rig, None).expect("scene options");
    o.framesets = 2;
    o.supersample = 1;
    let tmp = tempdir("scene");
    let dir = tmp.join("scene");
    let (rec, views) = record_scene(&rig, o.clone(), &dir).expect("record scene");
    assert_eq!(views, 4);
    assert_eq!(rec.summary.framesets_complete, 2);
    let direct_dir = tmp.join("direct");
    std::fs::create_dir_all(&direct_dir).expect("mkdir");
    write_scene(&o, &direct_dir).expect("direct scene");
    let t: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(rec.dir.join("transforms.json")).expect("read"),
    )
    .expect("transforms.json");
    let frames = t["frames"].as_array().expect("frames");
    assert_eq!(frames.len(), 4);
    for fr in frames {
        let img = fr["file_path"].as_str().expect("file_path");
        let fs = fr["parallax_frameset"].as_u64().expect("frameset");
        let cam = fr["parallax_camera_id"].as_str().expect("camera");
        assert_eq!(img, format!("cams/{cam}/{fs:08}.png"));
        for key in [
            "depth_file_path",
            "parallax_object_mask_path",
            "parallax_clean_file_path",
            "parallax_clean_depth_file_path",
        ] {
            let p = rec.dir.join(fr[key].as_str().expect("path"));
            assert!(p.is_file(), "{} missing", p.display());
        }
        let got = read_png(&rec.dir.join(img)).expect("recorded png");
        let want = read_png(&direct_dir.join(format!("images/fs{fs:03}_{cam}.png"))).expect("png");
        assert_eq!(got.0, want.0);
        assert_eq!(got.2, 3);
        assert!(
            got.3 == want.3,
            "{img}: recorded RGB differs from the direct writer"
        );
        let depth = fr["depth_file_path"].as_str().expect("depth");
        let got_d = read_png(&rec.dir.join(depth)).expect("depth png");
        let want_d = read_png(&direct_dir.join(depth)).expect("depth png");
        assert!(got_d.3 == want_d.3, "{depth}: ground truth differs");
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

fn tempdir(tag: &str) -> std::path::PathBuf {
    let p = std::env::temp_dir().join(format!(
        "parallax-simcap-{tag}-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ));
    std::fs::create_dir_all(&p).expect("tempdir");
    p
}
