//! `parallax export`: a simulated scene recorded through the capture path (sim backend,
//! pipeline, recorder) with its true cameras as the calibration, exported for nerfstudio and
//! COLMAP. The nerfstudio file is read with nerfstudio's own loader rules (written out below)
//! and every frame must get its own camera's intrinsics; the COLMAP model is parsed by
//! `colmap model_converter` and used as the known-pose input of `colmap point_triangulator`
//! (skipped without colmap, failing under `PARALLAX_REQUIRE_TOOLS=1`).

mod record_support;

use std::path::Path;
use std::process::Command;

use parallax::capture::simrec::record_scene;
use parallax_calib::cameramodel::CameraModel;
use parallax_calib::{Lens, LensModelKind};
use parallax_core::Rig;
use parallax_recon::export::{export, ExportFormat, ExportOptions};
use parallax_sim::session::scene::SimSceneOptions;
use record_support::TempDir;
use serde_json::Value;

/// Intrinsics go through decimal JSON text: 1e-9 px keeps 17 significant digits' worth.
const INTRINSICS_TOL_PX: f64 = 1e-9;
/// Poses likewise (metres, unit vectors).
const POSE_TOL: f64 = 1e-9;

/// `n` RGB8 cameras of `w`x`h` on a 2-column grid at 120 mm pitch, each with its own focal
/// length and distortion (the case nerfstudio's top-level intrinsics get wrong).
fn rig(n: usize, w: u32, h: u32) -> Rig {
    let mut t = "[rig]\nid = \"exp\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\nrate_hz = 10.0\n\n".to_string();
    for i in 0..n {
        let (col, row) = (i % 2, i / 2);
        let f = w as f64 * (0.9 + 0.1 * i as f64);
        let (cx, cy) = ((w as f64 - 1.0) / 2.0 + i as f64, (h as f64 - 1.0) / 2.0);
        let k1 = -0.05 * i as f64;
        t += &format!(
            "[[camera]]\nid = \"cam{i}\"\nbackend = \"sim\"\nserial = \"EX{i}\"\n\
             resolution = [{w}, {h}]\npixel_format = \"RGB8\"\nfps = 10.0\n\
             exposure_us = 2000.0\ngain_db = 0.0\n\
             lens = {{ model = \"LENSMODEL_OPENCV4\", intrinsics = [{f}, {f}, {cx}, {cy}, {k1}, \
             0.01, 0.0, 0.0] }}\n\
             cam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}, {}, 0.0] }}\n\n",
            -120.0 * col as f64,
            -120.0 * row as f64
        );
    }
    t += "[sim]\nseed = 12\ndrop_rate = 0.0\ncorrupt_rate = 0.0\npixel_noise_dn = 0.5\n";
    Rig::parse(&t, "exp.toml").unwrap_or_else(|e| panic!("{e}"))
}

/// Records `framesets` framesets of the sim room and writes the scene's true cameras as a
/// calibration folder (`camera-<i>.cameramodel`). Returns (recording, calibration, options).
fn record(
    tmp: &Path,
    n: usize,
    w: u32,
    framesets: usize,
) -> (std::path::PathBuf, std::path::PathBuf, SimSceneOptions) {
    let rig = rig(n, w, w * 3 / 4);
    let mut o = SimSceneOptions::from_rig(&rig, None).expect("scene options");
    o.framesets = framesets;
    o.supersample = 1;
    let (rec, _) = record_scene(&rig, o.clone(), &tmp.join("rec")).expect("record scene");
    assert_eq!(rec.summary.framesets_complete, framesets as u64);
    let cal = tmp.join("cal");
    std::fs::create_dir_all(&cal).unwrap();
    for (i, c) in o.cameras.iter().enumerate() {
        CameraModel {
            lens: Lens::new(LensModelKind::OpenCv4, c.opencv.to_vec()).unwrap(),
            rt_cam_from_rig: c.cam_from_rig,
            image_width: c.width,
            image_height: c.height,
        }
        .write(&cal.join(format!("camera-{i}.cameramodel")))
        .unwrap();
    }
    (rec.dir, cal, o)
}

/// A frame's camera as nerfstudio's `nerfstudio_dataparser.py` builds it.
#[derive(Debug)]
struct NsCamera {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    w: f64,
    h: f64,
    /// k1 k2 k3 k4 p1 p2 (nerfstudio's `get_distortion_params` order).
    distortion: [f64; 6],
    camera_type: String,
    file: std::path::PathBuf,
    c2w: [[f64; 4]; 3],
}

/// nerfstudio's loader rules: a top-level `fl_x`/`fl_y`/`cx`/`cy`/`w`/`h` is used for EVERY
/// frame (a frame's own value is read only when the top level lacks the key); distortion is
/// taken from the top level for every frame when any of `k1 k2 k3 p1 p2 distortion_params` is
/// there (missing terms 0), else per frame (`distortion_params`, else `k1..k4 p1 p2`, missing
/// 0); `camera_model` only from the top level (PERSPECTIVE when absent); `file_path` relative to
/// the file's folder.
fn nerfstudio_cameras(meta: &Value, dir: &Path) -> Result<Vec<NsCamera>, String> {
    let top = |k: &str| meta.get(k).and_then(Value::as_f64);
    let distort_fixed = ["k1", "k2", "k3", "p1", "p2", "distortion_params"]
        .iter()
        .any(|k| meta.get(*k).is_some());
    let camera_type = match meta.get("camera_model").and_then(Value::as_str) {
        None => "PERSPECTIVE".to_string(),
        Some(m @ ("OPENCV" | "PINHOLE" | "SIMPLE_PINHOLE" | "RADIAL" | "SIMPLE_RADIAL")) => {
            format!("PERSPECTIVE ({m})")
        }
        Some("OPENCV_FISHEYE") => "FISHEYE".to_string(),
        Some(m) => return Err(format!("camera_model {m} unknown to nerfstudio")),
    };
    let dist = |o: &Value| -> [f64; 6] {
        if let Some(d) = o.get("distortion_params").and_then(Value::as_array) {
            let mut a = [0.0; 6];
            for (x, v) in a.iter_mut().zip(d) {
                *x = v.as_f64().unwrap_or(0.0);
            }
            return a;
        }
        ["k1", "k2", "k3", "k4", "p1", "p2"]
            .map(|k| o.get(k).and_then(Value::as_f64).unwrap_or(0.0))
    };
    let frames = meta["frames"].as_array().ok_or("no frames")?;
    let mut out = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let get = |k: &str| -> Result<f64, String> {
            match top(k) {
                Some(v) => Ok(v),
                None => f
                    .get(k)
                    .and_then(Value::as_f64)
                    .ok_or(format!("frame {i}: `{k}` not specified in frame")),
            }
        };
        let m = f["transform_matrix"]
            .as_array()
            .ok_or("no transform_matrix")?;
        let mut c2w = [[0.0; 4]; 3];
        for (r, row) in c2w.iter_mut().enumerate() {
            for (c, x) in row.iter_mut().enumerate() {
                *x = m[r][c].as_f64().ok_or("bad transform_matrix")?;
            }
        }
        out.push(NsCamera {
            fx: get("fl_x")?,
            fy: get("fl_y")?,
            cx: get("cx")?,
            cy: get("cy")?,
            w: get("w")?,
            h: get("h")?,
            distortion: if distort_fixed { dist(meta) } else { dist(f) },
            camera_type: camera_type.clone(),
            file: dir.join(f["file_path"].as_str().ok_or("no file_path")?),
            c2w,
        });
    }
    Ok(out)
}

/// The nerfstudio export of 4 cameras with different lenses, through the CLI: nerfstudio's
/// rules give each frame its own camera's intrinsics (pixel centres +0.5) and OpenGL pose, and
/// every file a frame names exists. A frameset made incomplete is skipped and counted.
#[test]
fn nerfstudio_export_gives_each_frame_its_camera() {
    let tmp = TempDir::new("export-ns");
    let (rec, cal, o) = record(tmp.path(), 4, 96, 3);
    // Frameset 1 loses cam2's frame: incomplete.
    let csv_path = rec.join("frames.csv");
    let csv = std::fs::read_to_string(&csv_path).unwrap();
    let kept: Vec<&str> = csv
        .lines()
        .filter(|l| !(l.contains("cams/cam2/00000001.")))
        .collect();
    assert_eq!(kept.len() + 1, csv.lines().count(), "one row removed");
    std::fs::write(&csv_path, kept.join("\n") + "\n").unwrap();

    let out = tmp.path().join("ns");
    let st = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["export", "--format", "nerfstudio", "--json", "--recording"])
        .arg(&rec)
        .arg("--calibration")
        .arg(&cal)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let report: Value = serde_json::from_slice(&st.stdout).expect("--json report");
    assert_eq!(report["framesets_exported"], 2);
    assert_eq!(report["incomplete_framesets_skipped"], 1);
    assert_eq!(report["images"], 8);

    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("transforms.json")).unwrap())
            .unwrap();
    let cams = nerfstudio_cameras(&meta, &out).expect("nerfstudio rules");
    assert_eq!(cams.len(), 8);
    for (f, ns) in meta["frames"].as_array().unwrap().iter().zip(&cams) {
        let id = f["parallax_calibrated_id"].as_u64().unwrap() as usize;
        let truth = &o.cameras[id];
        let p = truth.opencv;
        let want = [p[0], p[1], p[2] + 0.5, p[3] + 0.5];
        let got = [ns.fx, ns.fy, ns.cx, ns.cy];
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() < INTRINSICS_TOL_PX,
                "{}: intrinsics {got:?}, camera {id} has {want:?}",
                ns.file.display()
            );
        }
        assert_eq!((ns.w, ns.h), (truth.width as f64, truth.height as f64));
        // nerfstudio's k1 k2 k3 k4 p1 p2 from OpenCV's k1 k2 p1 p2.
        assert_eq!(ns.distortion, [p[4], p[5], 0.0, 0.0, p[6], p[7]]);
        assert_eq!(ns.camera_type, "PERSPECTIVE (OPENCV)");
        assert!(ns.file.is_file(), "{} missing", ns.file.display());
        let png = parallax_sim::session::files::read_png(&ns.file).expect("png");
        assert_eq!((png.0, png.1), (truth.width, truth.height));
        // c2w in OpenGL axes: translation = the camera's centre in the rig frame, third
        // column = minus its optical axis.
        let rig_from_cam = truth.cam_from_rig.inverse();
        let c = rig_from_cam.translation();
        let axis = rig_from_cam.rotation() * glam::DVec3::Z;
        for k in 0..3 {
            assert!(
                (ns.c2w[k][3] - c[k]).abs() < POSE_TOL,
                "{:?} vs {c:?}",
                ns.c2w
            );
            assert!(
                (ns.c2w[k][2] + axis[k]).abs() < POSE_TOL,
                "{:?} vs {axis:?}",
                ns.c2w
            );
        }
    }
    // The same rules on a file with cam0's intrinsics at the top level (what a writer that
    // puts them there produces) give every frame cam0's lens: the check above would fail.
    let mut wrong = meta.clone();
    for k in ["fl_x", "fl_y", "cx", "cy"] {
        wrong[k] = meta["frames"][0][k].clone();
    }
    let wrong_cams = nerfstudio_cameras(&wrong, &out).unwrap();
    assert!(wrong_cams.iter().all(|c| c.fx == wrong_cams[0].fx));
    assert!(
        every_named_file_exists(&out) >= 8,
        "the frames' images are checked"
    );

    // --out refuses a non-empty folder without --force.
    let st = Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["export", "--format", "colmap", "--recording"])
        .arg(&rec)
        .arg("--calibration")
        .arg(&cal)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("--force"));
}

/// mrcal / OpenCV / Kalibr exports: the calibration's writers beside the images; every image
/// the folder holds is one per camera per frameset and the models read back.
#[test]
fn calibration_formats_sit_beside_the_images() {
    let tmp = TempDir::new("export-cal");
    let (rec, cal, o) = record(tmp.path(), 2, 64, 2);
    let cams = parallax_calib::calibration::folder::CalibrationFolder::read(&cal)
        .unwrap()
        .cameras;
    for (format, files) in [
        (
            ExportFormat::Mrcal,
            vec!["camera-0.cameramodel", "camera-1.cameramodel"],
        ),
        (ExportFormat::Opencv, vec!["camera-0.yaml", "camera-1.yaml"]),
        (ExportFormat::Kalibr, vec!["camchain.yaml"]),
    ] {
        let out = tmp.path().join(format!("{format:?}"));
        let r = export(
            &rec,
            &cams,
            &out,
            &ExportOptions {
                format,
                framesets: None,
                calibration_dir: Some(cal.clone()),
            },
        )
        .unwrap();
        assert_eq!(r.files, files);
        assert_eq!(r.images, 4);
        every_named_file_exists(&out);
        if format == ExportFormat::Mrcal {
            // Frames at the calibrated size: the calibration's own files (these have no
            // optimization_inputs: the true cameras, not a solve).
            for (i, c) in r.cameras.iter().enumerate() {
                assert_eq!(c.mrcal_optimization_inputs, Some(false));
                let name = format!("camera-{i}.cameramodel");
                assert_eq!(
                    std::fs::read(out.join(&name)).unwrap(),
                    std::fs::read(cal.join(&name)).unwrap()
                );
            }
            mrcal_reads_the_export(&out, &cams);
        }
        for c in &o.cameras {
            for fs in 0..2 {
                let p = out.join(format!("images/{}/{fs:08}.png", c.id));
                assert!(p.is_file(), "{} missing", p.display());
            }
        }
        let back = match format {
            ExportFormat::Mrcal => {
                parallax_calib::calibration::folder::CalibrationFolder::read(&out)
                    .unwrap()
                    .cameras
            }
            ExportFormat::Opencv => (0..2)
                .map(|i| {
                    parallax_calib::export::opencv::read(&out.join(format!("camera-{i}.yaml")))
                        .unwrap()
                })
                .collect(),
            _ => parallax_calib::export::kalibr::read(&out.join("camchain.yaml")).unwrap(),
        };
        for (a, b) in cams.iter().zip(&back) {
            for (x, y) in a.lens.params.iter().zip(&b.lens.params) {
                assert!(
                    (x - y).abs() < INTRINSICS_TOL_PX,
                    "{format:?}: {a:?} vs {b:?}"
                );
            }
        }
    }
}

/// A Python with mrcal (`PARALLAX_PYTHON`, else `/usr/bin/python3`); `None` skips, and
/// fails under `PARALLAX_REQUIRE_TOOLS=1`.
fn mrcal_python() -> Option<String> {
    let py = std::env::var("PARALLAX_PYTHON").unwrap_or_else(|_| "/usr/bin/python3".into());
    let ok = Command::new(&py)
        .args(["-c", "import mrcal"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            !parallax_core::require_tools(),
            "{py} cannot import mrcal and PARALLAX_REQUIRE_TOOLS=1"
        );
        eprintln!("skipped mrcal's reading of the export: {py} has no mrcal");
        return None;
    }
    Some(py)
}

/// mrcal itself opens every `camera-<i>.cameramodel` of the export: the lens model, its
/// intrinsics, the imager size and `rt_fromref` are the calibration's.
fn mrcal_reads_the_export(out: &Path, cams: &[parallax_calib::CalibratedCamera]) {
    let Some(py) = mrcal_python() else { return };
    const SCRIPT: &str = r#"
import json, sys, mrcal
out = []
for p in sys.argv[1:]:
    m = mrcal.cameramodel(p)
    lensmodel, intrinsics = m.intrinsics()
    out.append({"lensmodel": lensmodel, "intrinsics": intrinsics.tolist(),
                "imagersize": m.imagersize().tolist(),
                "rt_fromref": m.extrinsics_rt_fromref().tolist()})
print(json.dumps(out))
"#;
    let files: Vec<String> = (0..cams.len())
        .map(|i| {
            out.join(format!("camera-{i}.cameramodel"))
                .display()
                .to_string()
        })
        .collect();
    let o = Command::new(&py)
        .args(["-c", SCRIPT])
        .args(&files)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "mrcal cannot read the export: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let read: Vec<Value> = serde_json::from_slice(&o.stdout).unwrap();
    for (c, m) in cams.iter().zip(&read) {
        assert_eq!(m["lensmodel"], c.lens.kind.mrcal_name(), "camera {}", c.id);
        assert_eq!(
            m["imagersize"],
            serde_json::json!([c.width, c.height]),
            "camera {}",
            c.id
        );
        let theirs: Vec<f64> = m["intrinsics"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(theirs.len(), c.lens.params.len(), "camera {}", c.id);
        for (k, (x, y)) in c.lens.params.iter().zip(&theirs).enumerate() {
            let d = (x - y).abs();
            assert!(
                d <= INTRINSICS_TOL_PX,
                "camera {} intrinsic {k}: ours={x} mrcal={y} |d|={d:e} tol={INTRINSICS_TOL_PX:e}",
                c.id
            );
        }
        let rt = &c.cam_from_rig;
        let ours = [rt.r[0], rt.r[1], rt.r[2], rt.t[0], rt.t[1], rt.t[2]];
        for (k, (x, y)) in ours
            .iter()
            .zip(m["rt_fromref"].as_array().unwrap())
            .enumerate()
        {
            let y = y.as_f64().unwrap();
            let d = (x - y).abs();
            assert!(
                d <= POSE_TOL,
                "camera {} rt_fromref[{k}]: ours={x} mrcal={y} |d|={d:e} tol={POSE_TOL:e}",
                c.id
            );
        }
    }
}

fn colmap_present() -> bool {
    let present = Command::new("colmap").arg("help").output().is_ok();
    if !present {
        assert!(
            std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
            "colmap not found and PARALLAX_REQUIRE_TOOLS=1"
        );
        eprintln!("colmap not on PATH: skipping");
    }
    present
}

fn colmap(args: &[&str], what: &str) -> String {
    let (ok, log) = colmap_run(args);
    assert!(ok, "colmap {what} failed:\n{log}");
    log
}

fn colmap_run(args: &[&str]) -> (bool, String) {
    let o = Command::new("colmap")
        .args(args)
        .env("QT_QPA_PLATFORM", "offscreen")
        .output()
        .unwrap();
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (o.status.success(), log)
}

/// Triangulated points: at least this many, so the mean error below is a statistic and the
/// control comparison is not between two handfuls.
const MIN_POINTS: usize = 20;
/// Mean reprojection error of the triangulated points (px): SIFT keypoints on rendered images
/// sit within a fraction of a pixel; poses in the wrong convention (world_from_cam, a
/// transposed quaternion) reproject tens of pixels off or triangulate nothing.
const MAX_MEAN_REPROJ_PX: f64 = 1.0;

/// Our poses triangulate at least this many times more points than the inverted-pose
/// control: wrong poses leave only chance matches inside the triangulator's filters.
const CONTROL_RATIO: usize = 5;

/// `colmap point_triangulator` on `model` with database `db`; returns each triangulated
/// point's reprojection error, checking it lies in front of every camera of `cams`.
fn triangulate(
    tmp: &Path,
    db: &str,
    images: &str,
    model: &Path,
    tag: &str,
    cams: &[parallax_calib::CalibratedCamera],
) -> Vec<f64> {
    let s = |p: &Path| p.display().to_string();
    let tri = tmp.join(tag);
    std::fs::create_dir_all(&tri).unwrap();
    let (ok, log) = colmap_run(&[
        "point_triangulator",
        "--database_path",
        db,
        "--image_path",
        images,
        "--input_path",
        &s(model),
        "--output_path",
        &s(&tri),
    ]);
    if !ok {
        // COLMAP 3.8 aborts in its final bundle adjustment when nothing was triangulated.
        assert!(
            log.contains("Triangulated 0 points") && log.contains("bundle_adjuster.Solve"),
            "colmap point_triangulator failed:\n{log}"
        );
        let n = log.matches("Triangulated 0 points").count();
        let images_seen = log.matches("Image sees").count();
        assert_eq!(
            n, images_seen,
            "aborted after triangulating some points:\n{log}"
        );
        return Vec::new();
    }
    let txt = tmp.join(format!("{tag}-txt"));
    std::fs::create_dir_all(&txt).unwrap();
    colmap(
        &[
            "model_converter",
            "--input_path",
            &s(&tri),
            "--output_path",
            &s(&txt),
            "--output_type",
            "TXT",
        ],
        "model_converter (triangulated)",
    );
    let pts = std::fs::read_to_string(txt.join("points3D.txt")).unwrap();
    let mut errors = Vec::new();
    for l in pts
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
    {
        let f: Vec<f64> = l
            .split_whitespace()
            .take(8)
            .map(|x| x.parse().unwrap())
            .collect();
        let p = glam::DVec3::new(f[1], f[2], f[3]);
        for c in cams {
            let z = c.cam_from_rig.transform(p).z;
            assert!(z > 0.0, "point {p:?} behind camera {}", c.id);
        }
        errors.push(f[7]);
    }
    errors
}

/// COLMAP reads our model (model_converter) and triangulates the recording's SIFT matches with
/// our poses as known (point_triangulator): enough points, small reprojection error, and in
/// front of every camera.
#[test]
fn colmap_triangulates_with_our_poses() {
    if !colmap_present() {
        return;
    }
    let tmp = TempDir::new("export-colmap");
    let (rec, cal, _) = record(tmp.path(), 4, 320, 1);
    let cams = parallax_calib::calibration::folder::CalibrationFolder::read(&cal)
        .unwrap()
        .cameras;
    let out = tmp.path().join("colmap");
    let r = export(
        &rec,
        &cams,
        &out,
        &ExportOptions {
            format: ExportFormat::Colmap,
            framesets: Some((0, 0)),
            calibration_dir: None,
        },
    )
    .unwrap();
    assert_eq!(r.images, 4);
    assert!(r.cameras.iter().all(|c| c.format_model == "OPENCV"));
    let named = every_named_file_exists(&out);
    assert!(
        named >= 4,
        "{named} names checked: images.txt names the 4 images"
    );
    let s = |p: &Path| p.display().to_string();
    let parsed = tmp.path().join("parsed");
    std::fs::create_dir_all(&parsed).unwrap();
    colmap(
        &[
            "model_converter",
            "--input_path",
            &s(&out.join("sparse")),
            "--output_path",
            &s(&parsed),
            "--output_type",
            "BIN",
        ],
        "model_converter (our text model)",
    );
    let db = s(&tmp.path().join("db.db"));
    let images = s(&out.join("images"));
    colmap(
        &[
            "feature_extractor",
            "--database_path",
            &db,
            "--image_path",
            &images,
            "--image_list_path",
            &s(&out.join("image_list.txt")),
            "--ImageReader.single_camera_per_folder",
            "1",
            "--ImageReader.camera_model",
            "OPENCV",
            "--SiftExtraction.use_gpu",
            "0",
            // One extraction thread: COLMAP 3.8 numbers images as the extractors finish, so
            // only a single one keeps the list's order (the model's image ids).
            "--SiftExtraction.num_threads",
            "1",
        ],
        "feature_extractor",
    );
    colmap(
        &[
            "exhaustive_matcher",
            "--database_path",
            &db,
            "--SiftMatching.use_gpu",
            "0",
            "--SiftMatching.num_threads",
            "2",
        ],
        "exhaustive_matcher",
    );
    let errors = triangulate(tmp.path(), &db, &images, &out.join("sparse"), "tri", &cams);
    // Control: the same export with every camera's pose inverted (the world_from_cam /
    // cam_from_world mix-up) triangulates (almost) nothing from the same matches.
    let inverted: Vec<_> = cams
        .iter()
        .map(|c| parallax_calib::CalibratedCamera {
            cam_from_rig: c.cam_from_rig.inverse(),
            ..c.clone()
        })
        .collect();
    let bad_out = tmp.path().join("colmap-inverted");
    export(
        &rec,
        &inverted,
        &bad_out,
        &ExportOptions {
            format: ExportFormat::Colmap,
            framesets: Some((0, 0)),
            calibration_dir: None,
        },
    )
    .unwrap();
    let control = triangulate(
        tmp.path(),
        &db,
        &images,
        &bad_out.join("sparse"),
        "tri-inv",
        &[],
    );
    eprintln!("control (inverted poses): {} points", control.len());
    assert!(
        control.len() * CONTROL_RATIO <= errors.len(),
        "inverted poses triangulate {} points, ours {}",
        control.len(),
        errors.len()
    );
    let mean = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
    eprintln!(
        "colmap point_triangulator: {} points, mean reprojection error {mean:.3} px",
        errors.len()
    );
    assert!(
        errors.len() >= MIN_POINTS,
        "{} points triangulated",
        errors.len()
    );
    assert!(
        mean <= MAX_MEAN_REPROJ_PX,
        "mean reprojection error {mean} px"
    );
}

/// File extensions a folder's JSON strings are taken to name files by.
const FILE_EXTENSIONS: [&str; 13] = [
    "png",
    "jpg",
    "jpeg",
    "tif",
    "tiff",
    "pxc",
    "raw",
    "cameramodel",
    "yaml",
    "yml",
    "txt",
    "json",
    "ply",
];

/// Every file the folder `root` names exists, and returns how many names were checked: each
/// whitespace-free JSON string (any `*.json` under `root`) ending in one of
/// [`FILE_EXTENSIONS`], resolved against the naming file's folder (as nerfstudio resolves
/// `file_path`) or `root` (or as is, when absolute); each image NAME of a COLMAP
/// `images.txt`, under `images/` beside it or its parent's `images/`.
fn every_named_file_exists(root: &Path) -> usize {
    fn walk(dir: &Path, files: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, files);
            } else {
                files.push(p);
            }
        }
    }
    fn strings<'a>(v: &'a Value, out: &mut Vec<&'a str>) {
        match v {
            Value::String(s) => out.push(s),
            Value::Array(a) => a.iter().for_each(|x| strings(x, out)),
            Value::Object(m) => m.values().for_each(|x| strings(x, out)),
            _ => {}
        }
    }
    let mut files = Vec::new();
    walk(root, &mut files);
    let mut checked = 0;
    for f in &files {
        let dir = f.parent().unwrap();
        let names: Vec<String> = match f.file_name().and_then(|n| n.to_str()) {
            Some(n) if n.ends_with(".json") => {
                let v: Value = serde_json::from_str(&std::fs::read_to_string(f).unwrap())
                    .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
                let mut s = Vec::new();
                strings(&v, &mut s);
                s.into_iter()
                    .filter(|s| !s.contains(char::is_whitespace))
                    .filter(|s| {
                        s.rsplit_once('.')
                            .is_some_and(|(_, e)| FILE_EXTENSIONS.contains(&e))
                    })
                    .map(str::to_string)
                    .collect()
            }
            Some("images.txt") => std::fs::read_to_string(f)
                .unwrap()
                .lines()
                .filter(|l| !l.starts_with('#'))
                .filter_map(|l| {
                    let w: Vec<&str> = l.split_whitespace().collect();
                    (w.len() == 10).then(|| format!("images/{}", w[9]))
                })
                .collect(),
            _ => continue,
        };
        for n in names {
            let p = Path::new(&n);
            let found = if p.is_absolute() {
                p.exists()
            } else {
                [dir, root, dir.parent().unwrap_or(dir)]
                    .iter()
                    .any(|d| d.join(p).exists())
            };
            assert!(
                found,
                "{} names `{n}`, which is not there",
                f.strip_prefix(root).unwrap_or(f).display()
            );
            checked += 1;
        }
    }
    checked
}

/// `calibrate --session` on a simulated session: the calibration folder names no file it
/// lacks (no nerfstudio transforms.json and no COLMAP image, for a calibration has no scene
/// images), its `exports.json` says so and gives the `parallax export` command that writes
/// datasets; what it still writes opens in the tools it is for: COLMAP reads `colmap/` as a
/// model of the cameras alone with our intrinsics, mrcal reads the `.cameramodel`s.
#[test]
fn calibration_folder_names_only_files_it_has() {
    let tmp = TempDir::new("export-calfolder");
    let rig = rig(2, 320, 240);
    let rig_path = tmp.path().join("rig.toml");
    std::fs::write(&rig_path, &rig.source_toml).unwrap();
    let sim = tmp.path().join("sim");
    let cal = tmp.path().join("cal");
    let target =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/targets/checkerboard-11x8-40mm.toml");
    let run = |args: &[&std::ffi::OsStr]| {
        let o = Command::new(env!("CARGO_BIN_EXE_parallax"))
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "parallax {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    run(&[
        "sim".as_ref(),
        "session".as_ref(),
        "--rig".as_ref(),
        rig_path.as_os_str(),
        "--poses".as_ref(),
        "10".as_ref(),
        "--out".as_ref(),
        sim.as_os_str(),
    ]);
    let stdout = run(&[
        "calibrate".as_ref(),
        "--session".as_ref(),
        sim.as_os_str(),
        "--target".as_ref(),
        target.as_os_str(),
        "--rig".as_ref(),
        rig_path.as_os_str(),
        "--lens-model".as_ref(),
        "LENSMODEL_OPENCV4".as_ref(),
        "--out".as_ref(),
        cal.as_os_str(),
    ]);
    assert!(
        stdout.contains("parallax export --recording"),
        "calibrate points to `parallax export`: {stdout}"
    );
    for gone in ["transforms.json", "images"] {
        assert!(!cal.join(gone).exists(), "{gone} in the calibration folder");
    }
    let checked = every_named_file_exists(&cal);
    eprintln!("calibration folder: {checked} file names checked");
    let exports: Value =
        serde_json::from_str(&std::fs::read_to_string(cal.join("exports.json")).unwrap()).unwrap();
    let d = &exports["datasets"];
    assert!(
        d["why"]
            .as_str()
            .is_some_and(|w| w.contains("parallax export")),
        "{exports}"
    );
    let cmd = d["command"].as_str().unwrap_or_default();
    assert!(
        cmd.starts_with("parallax export --recording REC --calibration ")
            && cmd.contains(&cal.display().to_string()),
        "{cmd}"
    );
    let formats: Vec<&str> = exports["entries"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["written"] == true)
        .filter_map(|e| e["format"].as_str())
        .collect();
    assert_eq!(
        formats,
        ["opencv", "opencv", "colmap", "kalibr"],
        "{exports}"
    );
    let cams = parallax_calib::calibration::folder::CalibrationFolder::read(&cal)
        .unwrap()
        .cameras;
    assert_eq!(cams.len(), 2);
    let ours = parallax_calib::export::colmap::read(&cal.join("colmap")).unwrap();
    for (a, b) in cams.iter().zip(&ours) {
        assert_eq!((a.id, a.lens.kind), (b.id, b.lens.kind));
    }
    if colmap_present() {
        let s = |p: &Path| p.display().to_string();
        let parsed = tmp.path().join("parsed");
        std::fs::create_dir_all(&parsed).unwrap();
        colmap(
            &[
                "model_converter",
                "--input_path",
                &s(&cal.join("colmap")),
                "--output_path",
                &s(&parsed),
                "--output_type",
                "TXT",
            ],
            "model_converter (the calibration's cameras)",
        );
        let text = |n: &str| std::fs::read_to_string(parsed.join(n)).unwrap();
        let theirs = parallax_calib::export::colmap::parse(
            &text("cameras.txt"),
            &text("images.txt"),
            "colmap",
        )
        .unwrap();
        assert_eq!(theirs.len(), cams.len(), "COLMAP's cameras: {theirs:?}");
        assert!(
            text("images.txt")
                .lines()
                .all(|l| l.starts_with('#') || l.trim().is_empty()),
            "COLMAP reads no image"
        );
        for c in &cams {
            let t = theirs
                .iter()
                .find(|t| t.id == c.id)
                .unwrap_or_else(|| panic!("camera {} not in COLMAP's model", c.id));
            assert_eq!(
                (t.width, t.height, t.lens.kind),
                (c.width, c.height, c.lens.kind)
            );
            for (k, (x, y)) in c.lens.params.iter().zip(&t.lens.params).enumerate() {
                let d = (x - y).abs();
                assert!(
                    d <= INTRINSICS_TOL_PX,
                    "camera {} intrinsic {k}: ours={x} COLMAP={y} |d|={d:e} tol={INTRINSICS_TOL_PX:e}",
                    c.id
                );
            }
        }
    }
    mrcal_reads_the_export(&cal, &cams);
}
