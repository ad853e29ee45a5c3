//! The OpenCV FileStorage export loads in OpenCV itself (`cv2.FileStorage`) with the same
//! numbers. Skips without `/usr/bin/python3 -c 'import cv2'`; fails then under
//! PARALLAX_REQUIRE_TOOLS=1.

use parallax_calib::export::opencv;
use parallax_calib::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::Rt;
use std::process::Command;

/// FileStorage prints doubles with 17 significant digits: the values come back exactly up to
/// decimal rounding.
const CV2_TOL: f64 = 1e-12;

fn cv2_available() -> bool {
    let ok = Command::new("/usr/bin/python3")
        .args(["-c", "import cv2"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        assert!(
            std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
            "python3 cv2 not available and PARALLAX_REQUIRE_TOOLS=1"
        );
        eprintln!("skipping: /usr/bin/python3 cannot import cv2");
    }
    ok
}

#[test]
fn opencv_yaml_loads_in_cv2_filestorage() {
    if !cv2_available() {
        return;
    }
    let cam = CalibratedCamera {
        id: 3,
        lens: Lens::new(
            LensModelKind::OpenCv5,
            vec![
                533.1, 533.2, 341.6, 234.3, -0.2895, 0.1033, 0.00104, -0.00029, 0.0123,
            ],
        )
        .unwrap(),
        cam_from_rig: Rt {
            r: [0.0067, 0.0045, -0.0035],
            t: [-0.0998, 0.0011, 0.00005],
        },
        width: 640,
        height: 480,
    };
    let dir = std::env::temp_dir().join(format!("parallax-cv2-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("camera-3.yaml");
    opencv::write(&path, &cam).unwrap();
    let script = format!(
        "import cv2, json\nfs = cv2.FileStorage({:?}, cv2.FILE_STORAGE_READ)\n\
         print(json.dumps({{'K': fs.getNode('camera_matrix').mat().tolist(), \
         'D': fs.getNode('distortion_coefficients').mat().ravel().tolist(), \
         'R': fs.getNode('R').mat().tolist(), 'T': fs.getNode('T').mat().ravel().tolist(), \
         'w': fs.getNode('image_width').real(), 'h': fs.getNode('image_height').real()}}))",
        path.display().to_string()
    );
    let out = Command::new("/usr/bin/python3")
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let p = &cam.lens.params;
    let k = &v["K"];
    let close = |a: f64, b: f64, what: &str| {
        assert!(
            (a - b).abs() <= CV2_TOL * b.abs().max(1.0),
            "{what}: cv2={a} ours={b}"
        )
    };
    close(k[0][0].as_f64().unwrap(), p[0], "fx");
    close(k[1][1].as_f64().unwrap(), p[1], "fy");
    close(k[0][2].as_f64().unwrap(), p[2], "cx");
    close(k[1][2].as_f64().unwrap(), p[3], "cy");
    for i in 0..5 {
        close(v["D"][i].as_f64().unwrap(), p[4 + i], "distortion");
    }
    let r = cam.cam_from_rig.rotation();
    for i in 0..3 {
        for j in 0..3 {
            close(v["R"][i][j].as_f64().unwrap(), r.col(j)[i], "R");
        }
        close(v["T"][i].as_f64().unwrap(), cam.cam_from_rig.t[i], "T");
    }
    assert_eq!(
        (v["w"].as_f64(), v["h"].as_f64()),
        (Some(640.0), Some(480.0))
    );
    // And our reader gets the camera back.
    let back = opencv::read(&path).unwrap();
    assert_eq!(back.lens.kind, LensModelKind::OpenCv5);
    std::fs::remove_dir_all(&dir).ok();
}
