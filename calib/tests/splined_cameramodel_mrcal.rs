//! `.cameramodel` round trip of the splined model with mrcal itself: our writer's file read
//! by `mrcal.cameramodel()` projects (through `mrcal.project`) as ours does, and a splined
//! model written by mrcal reads back into the same lens. Needs a Python with mrcal
//! (`PARALLAX_PYTHON`, else `python3` on PATH, else Debian's `/usr/bin/python3`); skips
//! without one and fails then under `PARALLAX_REQUIRE_TOOLS=1`.

// Index loops mirror the per-coordinate comparisons (pixel rows, Jacobian columns).
#![allow(clippy::needless_range_loop)]

use std::io::Write;
use std::process::{Command, Stdio};

use parallax_calib::cameramodel::CameraModel;
use parallax_calib::{Lens, LensModelKind};
use parallax_core::{Rng, Rt};

/// mrcal and we evaluate the same f64 expressions (splined_vectors.rs measures 1.2e-14); the
/// file stores shortest round-tripping decimals, so nothing is lost on the way.
const PROJECT_REL_TOL: f64 = 1e-9;

/// mrcal's `.cameramodel` reader is not correctly rounded: some shortest-round-trip decimals
/// come back 1 ulp off (measured: 1 ulp on 10 % of 388 values); 4 ulp relative.
const READ_REL_TOL: f64 = 4.0 * f64::EPSILON;

/// `mrcal.cameramodel.write` prints intrinsics with `%.10g`-like precision (seen: 10
/// significant digits), so what it read back differs from what it was given by < 1e-9.
const MRCAL_WRITE_REL_TOL: f64 = 1e-9;

const MODELS: [&str; 2] = [
    "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120",
    "LENSMODEL_SPLINED_STEREOGRAPHIC_order=2_Nx=9_Ny=7_fov_x_deg=170",
];

fn python_with_mrcal() -> Option<String> {
    let mut candidates = Vec::new();
    if let Ok(p) = std::env::var("PARALLAX_PYTHON") {
        candidates.push(p);
    }
    candidates.push("python3".into());
    candidates.push("/usr/bin/python3".into());
    let found = candidates.into_iter().find(|py| {
        Command::new(py)
            .args(["-c", "import mrcal"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    });
    if found.is_none() {
        assert!(
            std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
            "PARALLAX_REQUIRE_TOOLS=1 but no Python imports mrcal (set PARALLAX_PYTHON)"
        );
        eprintln!("skipping: no Python with mrcal (PARALLAX_PYTHON, python3, /usr/bin/python3)");
    }
    found
}

/// Runs `script` with a JSON value on stdin; returns its JSON stdout.
fn run_py(py: &str, script: &str, input: &serde_json::Value) -> serde_json::Value {
    let mut child = Command::new(py)
        .args(["-c", script])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn python");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.to_string().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("python JSON")
}

const SCRIPT: &str = r#"
import json, sys
import numpy as np
import mrcal
a = json.load(sys.stdin)
m = mrcal.cameramodel(a["ours"])
lensmodel, intrinsics = m.intrinsics()
q = mrcal.project(np.array(a["points"]), lensmodel, intrinsics)
# A model written by mrcal itself, for our reader.
theirs = mrcal.cameramodel(intrinsics=(a["model"], np.array(a["their_intrinsics"])),
                           imagersize=np.array(a["imagersize"]),
                           extrinsics_rt_fromref=np.array(a["their_rt"]))
theirs.write(a["theirs"])
# mrcal writes ~10 significant digits: what it reads back is the reference for our reader.
back = mrcal.cameramodel(a["theirs"])
print(json.dumps({"their_read": back.intrinsics()[1].tolist(),
                  "their_q": mrcal.project(np.array(a["points"]), *back.intrinsics()).tolist(),
                  "lensmodel": lensmodel, "intrinsics": intrinsics.tolist(),
                  "imagersize": m.imagersize().tolist(),
                  "extrinsics": m.extrinsics_rt_fromref().tolist(),
                  "q": q.tolist()}))
"#;

fn random_lens(kind: LensModelKind, rng: &mut Rng) -> Lens {
    let mut p = vec![
        rng.range(400.0, 700.0),
        rng.range(400.0, 700.0),
        rng.range(600.0, 680.0),
        rng.range(440.0, 520.0),
    ];
    for _ in 4..kind.num_params() {
        p.push(rng.range(-0.03, 0.03));
    }
    Lens::new(kind, p).unwrap()
}

#[test]
fn splined_cameramodel_round_trips_with_mrcal() {
    let Some(py) = python_with_mrcal() else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("parallax-splined-cm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut rng = Rng::new(20261221);
    for name in MODELS {
        let kind = LensModelKind::from_name(name).unwrap();
        let ours = CameraModel {
            lens: random_lens(kind, &mut rng),
            rt_cam_from_rig: Rt {
                r: [0.01, -0.02, 0.005],
                t: [-0.1, 0.002, 0.003],
            },
            image_width: 1280,
            image_height: 960,
        };
        let ours_path = dir.join("ours.cameramodel");
        let theirs_path = dir.join("theirs.cameramodel");
        ours.write(&ours_path).unwrap();
        let their_lens = random_lens(kind, &mut rng);
        // Directions over ±70° (inside the knots of both configurations) and a few past 90°.
        let mut points: Vec<[f64; 3]> = (0..200)
            .map(|_| {
                let th = rng.range(0.0, 70f64.to_radians());
                let az = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
                let r = rng.range(0.5, 20.0);
                [
                    r * th.sin() * az.cos(),
                    r * th.sin() * az.sin(),
                    r * th.cos(),
                ]
            })
            .collect();
        points.push([1.0, 0.2, -0.1]);
        points.push([-0.3, -1.0, -0.05]);
        let got = run_py(
            &py,
            SCRIPT,
            &serde_json::json!({
                "ours": ours_path.display().to_string(),
                "theirs": theirs_path.display().to_string(),
                "model": name,
                "their_intrinsics": their_lens.params,
                "imagersize": [1280, 960],
                "their_rt": [0.0, 0.01, -0.02, 0.05, 0.0, 0.01],
                "points": points,
            }),
        );
        // mrcal read our file as written.
        assert_eq!(got["lensmodel"].as_str(), Some(name));
        let intr: Vec<f64> = serde_json::from_value(got["intrinsics"].clone()).unwrap();
        assert_eq!(
            intr.len(),
            ours.lens.params.len(),
            "{name}: intrinsics count"
        );
        for (i, (m, o)) in intr.iter().zip(&ours.lens.params).enumerate() {
            let tol = READ_REL_TOL * o.abs();
            assert!(
                (m - o).abs() <= tol,
                "{name}: intrinsic {i} as mrcal read it: {m} wrote {o} tol={tol:e}"
            );
        }
        let ext: Vec<f64> = serde_json::from_value(got["extrinsics"].clone()).unwrap();
        let want: Vec<f64> = ours
            .rt_cam_from_rig
            .r
            .iter()
            .chain(&ours.rt_cam_from_rig.t)
            .copied()
            .collect();
        assert_eq!(ext, want, "{name}: extrinsics");
        // mrcal.project on our file = our projection.
        let q: Vec<[f64; 2]> = serde_json::from_value(got["q"].clone()).unwrap();
        let mut worst = 0.0f64;
        for (p, qm) in points.iter().zip(&q) {
            let qo = ours.lens.project(*p).expect("our projection");
            for r in 0..2 {
                let scale = qm[r].abs().max(1.0);
                let d = (qo[r] - qm[r]).abs();
                worst = worst.max(d / scale);
                assert!(
                    d <= PROJECT_REL_TOL * scale,
                    "{name} point {p:?}: ours={} mrcal={} |d|={d:e} tol={:e}",
                    qo[r],
                    qm[r],
                    PROJECT_REL_TOL * scale
                );
            }
        }
        eprintln!("{name}: mrcal.project on our file vs ours: worst relative {worst:e}");
        // Our reader on mrcal's file: the same lens, pose and imager.
        let back = CameraModel::read(&theirs_path).unwrap();
        assert_eq!(back.lens.kind, kind, "{name}: kind from mrcal's file");
        let their_read: Vec<f64> = serde_json::from_value(got["their_read"].clone()).unwrap();
        assert_eq!(back.lens.params.len(), their_read.len());
        for (i, (o, m)) in back.lens.params.iter().zip(&their_read).enumerate() {
            let tol = READ_REL_TOL * m.abs();
            assert!(
                (o - m).abs() <= tol,
                "{name}: intrinsic {i} of mrcal's file: ours {o} mrcal {m} tol={tol:e}"
            );
            // mrcal stores ~10 significant digits of what it was given.
            let given = their_lens.params[i];
            assert!(
                (o - given).abs() <= MRCAL_WRITE_REL_TOL * given.abs().max(1e-3),
                "{name}: intrinsic {i}: read {o}, mrcal was given {given}"
            );
        }
        let their_q: Vec<[f64; 2]> = serde_json::from_value(got["their_q"].clone()).unwrap();
        for (p, qm) in points.iter().zip(&their_q) {
            let qo = back.lens.project(*p).expect("projection of mrcal's model");
            for r in 0..2 {
                let scale = qm[r].abs().max(1.0);
                assert!(
                    (qo[r] - qm[r]).abs() <= PROJECT_REL_TOL * scale,
                    "{name} mrcal's file, point {p:?}: ours={} mrcal={}",
                    qo[r],
                    qm[r]
                );
            }
        }
        assert_eq!((back.image_width, back.image_height), (1280, 960));
        assert_eq!(back.rt_cam_from_rig.r, [0.0, 0.01, -0.02]);
        assert_eq!(back.rt_cam_from_rig.t, [0.05, 0.0, 0.01]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
