//! The real OpenCV stereo JPEGs (shared/bench/real/images/opencv_stereo) as a new user has them,
//! `cams/0/leftNN.jpg` and `cams/1/rightNN.jpg`: `parallax calibrate --session` →
//! `parallax rectify --images` (JPEG frames through the same loader) → the vertical disparity on
//! the detected corners sits at the floor the corners' own noise sets, which rectify reports.
//! A truncated JPEG in the session is an error naming the file. Skips without shared/ (fails
//! then under PARALLAX_REQUIRE_TOOLS=1).

use std::path::{Path, PathBuf};
use std::process::Command;

/// Rectified vertical disparity on detected corners may exceed the corner-noise floor by this
/// factor: the floor comes from the calibration's post-fit residuals, which underestimate the
/// noise by the fitted parameters' share, and calibration error adds on top.
const FLOOR_FACTOR: f64 = 1.5;
/// A focal guess a user without a spec sheet gives for a 640-px webcam (~65° across):
/// calibration only needs it to seed the solve.
const FOCAL_GUESS_PX: &str = "500";

fn opencv_stereo() -> Option<PathBuf> {
    let found = Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join("shared/bench/real/images/opencv_stereo"))
        .find(|p| p.join("left01.jpg").is_file());
    if found.is_none() {
        assert!(
            std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
            "shared/bench/real not found and PARALLAX_REQUIRE_TOOLS=1"
        );
        eprintln!("skipping: shared/bench/real/images/opencv_stereo not found");
    }
    found
}

fn parallax(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(args)
        .output()
        .expect("running parallax");
    eprintln!(
        "parallax {}\n{}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn opencv_stereo_jpegs_rectify_to_the_corner_noise_floor() {
    let Some(src) = opencv_stereo() else { return };
    let tmp = std::env::temp_dir().join(format!("parallax-rectify-jpeg-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let session = tmp.join("session");
    for (cam, side) in [(0, "left"), (1, "right")] {
        let d = session.join(format!("cams/{cam}"));
        std::fs::create_dir_all(&d).unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_str().unwrap().to_string();
            if name.starts_with(side) {
                std::fs::copy(&p, d.join(&name)).unwrap();
            }
        }
    }
    let target =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/targets/checkerboard-9x6-30mm.toml");
    let (s, t) = (session.to_str().unwrap(), target.to_str().unwrap());
    let cal = tmp.join("cal");
    let rect = tmp.join("rect");
    let o = parallax(&[
        "calibrate",
        "--session",
        s,
        "--target",
        t,
        "--focal-px",
        FOCAL_GUESS_PX,
        "--out",
        cal.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "calibrate failed");
    let o = parallax(&[
        "rectify",
        "--calibration",
        cal.to_str().unwrap(),
        "--images",
        s,
        "--target",
        t,
        "--out",
        rect.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "rectify failed");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rect.join("rectification.json")).unwrap())
            .unwrap();
    let pair = &v["pairs"][0];
    assert_eq!(pair["source"], "detected_corners");
    assert!(pair["points"].as_u64().unwrap() > 500, "{pair}");
    for q in ["median", "p99"] {
        let got = pair["vertical_disparity_px"][q].as_f64().unwrap();
        let floor = pair["noise_floor_px"][q].as_f64().unwrap();
        assert!(floor > 0.0 && floor.is_finite(), "{q} floor {floor}");
        assert!(
            got <= FLOOR_FACTOR * floor,
            "{q}: vertical disparity {got:.4} px > {FLOOR_FACTOR} × floor {floor:.4} px"
        );
    }
    assert!(rect.join("000001/camera-0.png").is_file());

    // A JPEG cut short: rectify names it.
    let bad = session.join("cams/1/right05.jpg");
    let bytes = std::fs::read(&bad).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    let o = parallax(&[
        "rectify",
        "--calibration",
        cal.to_str().unwrap(),
        "--images",
        s,
        "--out",
        tmp.join("rect2").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("right05.jpg"),
        "error does not name the file: {err}"
    );
    let _ = std::fs::remove_dir_all(&tmp);
}
