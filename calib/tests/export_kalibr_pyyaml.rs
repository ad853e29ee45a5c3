//! Kalibr's camchain as Kalibr reads it: PyYAML's `safe_load` (through `/usr/bin/python3`)
//! must give floats for every number, ints for the resolution and `cam_overlaps`. Skips
//! without python3-yaml; fails under `PARALLAX_REQUIRE_TOOLS=1`.
//!
//! Also: every calibration writes the exports, and a model a format lacks goes out through
//! the fitted nearest model, recorded in `exports.json` with its worst projection difference.

use std::path::Path;
use std::process::Command;

use parallax_calib::calibration::{calibrate, CalibrateOptions};
use parallax_calib::dataset::synth::{generate, SynthOptions};
use parallax_calib::export::kalibr;
use parallax_calib::export::nearest::NEAREST_MAX_DIFF_PX;
use parallax_calib::session::write_exports;
use parallax_calib::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::Rt;

const PY: &str = "/usr/bin/python3";

fn have_pyyaml() -> bool {
    let ok = Command::new(PY)
        .args(["-c", "import yaml"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            !std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1"),
            "PARALLAX_REQUIRE_TOOLS=1 but {PY} has no yaml module (apt-get install python3-yaml)"
        );
        eprintln!("skipping: {PY} -c 'import yaml' failed");
    }
    ok
}

/// Checks the types Kalibr's ConfigReader needs; prints the loaded camera count.
const CHECK: &str = r#"
import sys, yaml
d = yaml.safe_load(open(sys.argv[1]))
n = len(d)
for name, c in d.items():
    for k in ('intrinsics', 'distortion_coeffs'):
        for v in c[k]:
            assert type(v) is float, (name, k, repr(v))
    for row in c.get('T_cn_cnm1', []):
        for v in row:
            assert type(v) is float, (name, 'T_cn_cnm1', repr(v))
    assert all(type(v) is int for v in c['resolution']), c['resolution']
    assert all(type(v) is int and 0 <= v < n for v in c['cam_overlaps']), c['cam_overlaps']
    assert c['camera_model'] == 'pinhole'
print(n)
"#;

fn safe_load_ok(path: &Path) -> usize {
    let out = Command::new(PY)
        .args(["-c", CHECK, path.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}:\n{}\n{}",
        path.display(),
        String::from_utf8_lossy(&out.stderr),
        std::fs::read_to_string(path).unwrap_or_default()
    );
    String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
}

#[test]
fn camchain_numbers_are_floats_for_pyyaml() {
    if !have_pyyaml() {
        return;
    }
    // The issue's troublesome values: a focal with many digits, exact zeros, tiny and huge.
    let cams: Vec<CalibratedCamera> = (0..3)
        .map(|i| CalibratedCamera {
            id: i,
            lens: Lens::new(
                LensModelKind::OpenCv4,
                vec![
                    1_481.607_419_618_702_6,
                    1481.0,
                    640.0,
                    0.0,
                    0.0,
                    -1e-7,
                    2.5e-12,
                    1e20,
                ],
            )
            .unwrap(),
            cam_from_rig: if i == 0 {
                Rt::IDENTITY
            } else {
                Rt {
                    r: [0.0, 1e-9 * i as f64, 0.0],
                    t: [-0.1 * i as f64, 0.0, 0.0],
                }
            },
            width: 1280,
            height: 1024,
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("parallax-kalibr-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("camchain.yaml");
    let overlaps = kalibr::overlaps_from_frames(&[vec![0, 1], vec![1, 2], vec![2]]);
    kalibr::write_with_overlaps(&p, &cams, &overlaps).unwrap();
    assert_eq!(safe_load_ok(&p), 3);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn every_calibration_writes_exports_through_the_nearest_model() {
    // A 2-camera OPENCV5 rig (no OPENCV5 in Kalibr): written as the fitted radtan model.
    let lens = Lens::new(
        LensModelKind::OpenCv5,
        vec![1000.0, 1000.0, 639.5, 479.5, -0.1, 0.02, 0.0, 0.0, 0.0005],
    )
    .unwrap();
    let (ds, _) = generate(&SynthOptions {
        cameras: 2,
        grid_cols: 2,
        frames: 20,
        lens,
        seed: 11,
        ..Default::default()
    });
    let cal = calibrate(
        &ds,
        &CalibrateOptions {
            lens_model: Some(LensModelKind::OpenCv5),
            uncertainty: false,
            ..Default::default()
        },
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("parallax-exports-{}", std::process::id()));
    let rep = write_exports(&dir, &cal).unwrap();
    let k = rep
        .entries
        .iter()
        .find(|e| e.format == "kalibr")
        .expect("a kalibr entry");
    if k.written {
        assert_eq!(k.lensmodel, "LENSMODEL_OPENCV4");
        assert!(
            k.worst_diff_px > 0.0 && k.worst_diff_px <= NEAREST_MAX_DIFF_PX,
            "{k:?}"
        );
        assert!(dir.join("camchain.yaml").is_file());
        if have_pyyaml() {
            assert_eq!(safe_load_ok(&dir.join("camchain.yaml")), 2);
        }
    } else {
        // Skipped only above the bound, and it says by how much.
        assert!(k.reason.contains("departs by"), "{k:?}");
    }
    // Every entry is written or says why not.
    assert!(rep
        .entries
        .iter()
        .all(|e| e.written || !e.reason.is_empty()));
    assert!(dir.join("exports.json").is_file());
    assert!(dir.join("opencv/camera-0.yaml").is_file());
    std::fs::remove_dir_all(&dir).ok();
}
