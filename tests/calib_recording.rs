//! Recording → calibration: a calibration dance recorded through the capture path (sim
//! backend, pipeline, recorder) calibrates through the recording reader. The raw-encoded
//! recording gives the PNG twin's calibration; frames the recorder flagged, framesets missing
//! a camera and frames whose file no longer decodes are skipped and counted in report.json.

use std::path::{Path, PathBuf};

use parallax::capture::simrec::record_dance_with;
use parallax::record::ImageEncoding;
use parallax_calib::calibration::CalibrateOptions;
use parallax_calib::session::{self, SessionOptions, SessionOutput};
use parallax_calib::{LensModelKind, Target};
use parallax_core::Rig;
use parallax_sim::session::SimSessionOptions;

const CAMERAS: usize = 4;
/// Enough board poses for 4 cameras' OPENCV8 models with a few framesets to spare.
const POSES: usize = 16;
/// The PNG and raw twins hold the same pixels, so detection and the solve see the same
/// numbers; only a parallel reduction's summation order may differ, far below this.
const TWIN_PARAM_REL_TOL: f64 = 1e-9;

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// `CAMERAS` GREY8 cameras of 320x240 on a 2-column grid at 120 mm pitch, software trigger.
fn rig() -> Rig {
    rig_with("GREY8")
}

/// [`rig`] with every camera delivering `pixel_format`.
fn rig_with(pixel_format: &str) -> Rig {
    let (w, h) = (320u32, 240u32);
    let s = w as f64 / 2048.0;
    let (f, cx, cy) = (1500.0 * s, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let mut t = "[rig]\nid = \"simrec\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\nrate_hz = 10.0\n\n".to_string();
    for i in 0..CAMERAS {
        let (col, row) = (i % 2, i / 2);
        t += &format!(
            "[[camera]]\nid = \"cam{i}\"\nbackend = \"sim\"\nserial = \"SR{i}\"\n\
             resolution = [{w}, {h}]\npixel_format = \"{pixel_format}\"\nfps = 10.0\n\
             exposure_us = 2000.0\ngain_db = 0.0\n\
             lens = {{ model = \"LENSMODEL_OPENCV8\", intrinsics = [{f}, {f}, {cx}, {cy}, -0.12, \
             0.05, 0.0002, -0.0001, -0.005, 0.02, 0.004, 0.0005] }}\n\
             cam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}, {}, 0.0] }}\n\n",
            -120.0 * col as f64,
            -120.0 * row as f64
        );
    }
    t += "[sim]\nseed = 5\ndrop_rate = 0.0\ncorrupt_rate = 0.0\n";
    Rig::parse(&t, "simrec.toml").unwrap_or_else(|e| panic!("{e}"))
}

fn target() -> Target {
    Target::load(&repo("calib/targets/checkerboard-11x8-40mm.toml")).unwrap()
}

fn record(rig: &Rig, dir: &Path, encoding: ImageEncoding) {
    let mut o = SimSessionOptions::from_rig(rig).expect("session options");
    o.target = target();
    o.dance.n_poses = POSES;
    let (rec, _) = record_dance_with(rig, o, dir, encoding).expect("record");
    assert_eq!(rec.summary.framesets_complete, POSES as u64);
}

/// Calibrates a recording with the recording's own rig file (no --rig).
fn calibrate(dir: &Path, out: &Path) -> SessionOutput {
    session::run(
        dir,
        out,
        &SessionOptions {
            target: target(),
            rig: None,
            focal_px: None,
            calibrate: CalibrateOptions {
                lens_model: Some(LensModelKind::OpenCv8),
                ..Default::default()
            },
        },
    )
    .unwrap_or_else(|e| panic!("calibrating {}: {e}", dir.display()))
}

#[test]
fn raw_recording_calibrates_like_its_png_twin_and_bad_frames_are_counted() {
    let tmp = tmp_dir("calib-recording");
    let rig = rig();
    let (png, raw) = (tmp.join("png"), tmp.join("raw"));
    record(&rig, &png, ImageEncoding::Png);
    record(&rig, &raw, ImageEncoding::Raw);
    let csv = std::fs::read_to_string(raw.join("frames.csv")).unwrap();
    assert!(
        csv.lines().skip(1).all(|l| l.ends_with(".raw")),
        "the raw twin stores raw frames"
    );

    let a = calibrate(&png, &tmp.join("cal-png"));
    let b = calibrate(&raw, &tmp.join("cal-raw"));
    let ra = a.report.recording.as_ref().expect("recording counts");
    assert_eq!(ra.framesets, POSES);
    assert_eq!(ra.framesets_used, POSES);
    assert_eq!(
        ra.corrupt_frames_skipped + ra.incomplete_framesets_skipped + ra.unreadable_frames_skipped,
        0
    );
    assert_eq!(a.calibration.models.len(), CAMERAS);
    for (ma, mb) in a.calibration.models.iter().zip(&b.calibration.models) {
        let (ra, rb) = (&ma.rt_cam_from_rig, &mb.rt_cam_from_rig);
        let pa = ma.lens.params.iter().chain(&ra.r).chain(&ra.t);
        let pb = mb.lens.params.iter().chain(&rb.r).chain(&rb.t);
        for (x, y) in pa.zip(pb) {
            assert!(
                (x - y).abs() <= TWIN_PARAM_REL_TOL * x.abs().max(1.0),
                "raw twin differs: {x} vs {y}"
            );
        }
    }
    for (x, y) in a.report.detection.iter().zip(&b.report.detection) {
        assert_eq!((x.images, x.detected), (y.images, y.detected));
    }

    // The raw recording rectifies through the same reader (raw frames decoded by the loader).
    let rect = tmp.join("rect");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["rectify", "--calibration"])
        .arg(tmp.join("cal-raw"))
        .arg("--images")
        .arg(&raw)
        .arg("--target")
        .arg(repo("calib/targets/checkerboard-11x8-40mm.toml"))
        .arg("--out")
        .arg(&rect)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "rectify failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rect.join("rectification.json")).unwrap())
            .unwrap();
    assert_eq!(v["framesets"], POSES, "{v}");
    assert!(v["pairs"][0]["noise_floor_px"]["median"].as_f64().unwrap() > 0.0);

    // The raw recording + its calibration reconstruct (a short run: the path, not quality).
    let recon = tmp.join("recon");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["recon", "--dataset"])
        .arg(&raw)
        .arg("--calibration")
        .arg(tmp.join("cal-raw"))
        .args([
            "--framesets",
            "2..9",
            "--steps",
            "20",
            "--grid",
            "16",
            "--out",
        ])
        .arg(&recon)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "recon failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(recon.join("metrics.json")).unwrap())
            .unwrap();
    let r = &m["cameras"]["recording"];
    assert_eq!(r["framesets_used"], 8, "{m}");
    assert_eq!(r["views"], 8 * CAMERAS, "{m}");

    // An mrcal export of the recording keeps the calibration's own models, mrcal's
    // optimization_inputs with them (mrcal's uncertainty tools need the solve; the models'
    // agreement with mrcal is calib/tests/mrcal_optimization_inputs.rs).
    let exp = tmp.join("export-mrcal");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["export", "--format", "mrcal", "--json", "--recording"])
        .arg(&raw)
        .arg("--calibration")
        .arg(tmp.join("cal-raw"))
        .arg("--out")
        .arg(&exp)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "export failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for c in v["cameras"].as_array().unwrap() {
        assert_eq!(c["mrcal_optimization_inputs"], true, "{c}");
        let name = format!("camera-{}.cameramodel", c["calibrated_id"]);
        assert_eq!(
            std::fs::read(exp.join(&name)).unwrap(),
            std::fs::read(tmp.join("cal-raw").join(&name)).unwrap(),
            "{name} is the calibration's file"
        );
    }

    // Damage the PNG recording: flag one frame corrupt, drop another frameset's row of
    // camera 1, truncate a third frameset's file of camera 2.
    let lines: Vec<String> = std::fs::read_to_string(png.join("frames.csv"))
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    let field = |l: &str, k: usize| l.split(',').nth(k).unwrap().to_string();
    let mut out = vec![lines[0].clone()];
    let mut truncated = String::new();
    for l in &lines[1..] {
        let (fs, cam) = (field(l, 0), field(l, 1));
        let mut f: Vec<String> = l.split(',').map(str::to_string).collect();
        match (fs.as_str().parse::<u64>().unwrap(), cam.as_str()) {
            (1, "cam0") => f[9] = (f[9].parse::<u32>().unwrap() | 2).to_string(),
            (3, "cam1") => continue,
            (5, "cam2") => {
                let p = png.join(&f[13]);
                let bytes = std::fs::read(&p).unwrap();
                std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
                truncated = f[13].clone();
            }
            _ => {}
        }
        out.push(f.join(","));
    }
    std::fs::write(png.join("frames.csv"), out.join("\n") + "\n").unwrap();
    let c = calibrate(&png, &tmp.join("cal-damaged"));
    let r = c.report.recording.as_ref().expect("recording counts");
    assert_eq!(r.corrupt_frames_skipped, 1);
    assert_eq!(r.incomplete_framesets_skipped, 1);
    assert_eq!(r.unreadable_frames_skipped, 1);
    assert_eq!(r.framesets_used, POSES - 2);
    assert!(
        r.warnings.iter().any(|w| w.contains(&truncated)),
        "the unreadable frame is named: {:?}",
        r.warnings
    );
    let cam2 = &c.report.detection[2];
    assert_eq!(cam2.images, POSES - 3, "camera 2 lost its truncated frame");
    let json = std::fs::read_to_string(tmp.join("cal-damaged/report/report.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["recording"]["corrupt_frames_skipped"], 1);
    assert_eq!(v["recording"]["incomplete_framesets_skipped"], 1);
    let _ = std::fs::remove_dir_all(&tmp);
}

/// A Bayer calibration dance beside the calibration of its GREY8 twin: focal lengths agree to
/// this fraction. The mosaic's colour responses and the bilinear demosaic change the corner
/// noise (not its mean), which moves a 320 px OPENCV8 fit by ~0.1 %; a reader that skipped
/// the demosaic (detecting on the 2×2 response pattern) or mislabelled the colours misses by
/// far more or finds no board.
const BAYER_FOCAL_REL_TOL: f64 = 0.01;

/// Issue 16: a rig of BAYER_RGGB8 sim cameras records the dance as Bayer (rows say so, Rice
/// with same-colour prediction), and the recording calibrates through the reader (demosaiced)
/// like the GREY8 recording of the same dance.
#[test]
fn bayer_recording_calibrates_like_its_grey_twin() {
    let tmp = tmp_dir("calib-bayer");
    let (grey, bayer) = (tmp.join("grey"), tmp.join("bayer"));
    record(&rig(), &grey, ImageEncoding::Png);
    record(&rig_with("BAYER_RGGB8"), &bayer, ImageEncoding::Rice);
    let csv = std::fs::read_to_string(bayer.join("frames.csv")).unwrap();
    assert!(
        csv.lines()
            .skip(1)
            .all(|l| l.ends_with(".pxc") && l.contains(",BAYER_RGGB8,")),
        "Bayer rows stored as .pxc: {}",
        csv.lines().nth(1).unwrap_or("")
    );
    let first = csv.lines().nth(1).unwrap().rsplit(',').next().unwrap();
    let h =
        parallax::record::codec::read_header(&std::fs::read(bayer.join(first)).unwrap()).unwrap();
    assert!(h.layout.mosaic, "{first}: {h:?}");
    let g = calibrate(&grey, &tmp.join("cal-grey"));
    let b = calibrate(&bayer, &tmp.join("cal-bayer"));
    for (x, y) in g.report.detection.iter().zip(&b.report.detection) {
        eprintln!(
            "camera {}: grey {} / Bayer {} of {} views detected",
            x.id, x.detected, y.detected, x.images
        );
        assert!(
            y.detected + 1 >= x.detected,
            "Bayer camera {}: {} vs grey {}",
            y.id,
            y.detected,
            x.detected
        );
    }
    for (mg, mb) in g.calibration.models.iter().zip(&b.calibration.models) {
        let (fg, fb) = (mg.lens.params[0], mb.lens.params[0]);
        let d = (fb - fg).abs() / fg;
        eprintln!("fx grey {fg:.3} Bayer {fb:.3} |d|={d:.2e}");
        assert!(
            d <= BAYER_FOCAL_REL_TOL,
            "fx: Bayer={fb} grey={fg} |d|={d:e} tol={BAYER_FOCAL_REL_TOL:e}"
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// JPEG quality of the MJPEG twin: what UVC cameras stream at their default setting.
const MJPEG_QUALITY: u8 = 90;
/// The MJPEG twin's focal lengths agree with the PNG recording's to this fraction. JPEG at
/// quality 90 adds block noise along the board's edges (it does not move their mean), which
/// moves a 320 px OPENCV8 fit by far less; a reader that paired a frame with another frameset
/// or decoded it at the wrong size finds no board or misses by far more.
const MJPEG_FOCAL_REL_TOL: f64 = 0.01;

/// An MJPEG recording (what a UVC camera's stream is stored as: its JPEG bytes, `.jpg`, the
/// manifest and rows saying MJPEG) calibrates through the recording reader like the PNG
/// recording it was encoded from: png, jpg and raw frames all decode.
#[test]
fn mjpeg_recording_calibrates_like_its_png_twin() {
    let tmp = tmp_dir("calib-mjpeg");
    let (png_dir, jpg_dir) = (tmp.join("png"), tmp.join("mjpeg"));
    record(&rig(), &png_dir, ImageEncoding::Png);
    // The twin: every frame re-encoded as JPEG under its frameset's name, frames.csv and the
    // manifest rewritten as an MJPEG camera's recorder writes them.
    std::fs::create_dir_all(&jpg_dir).unwrap();
    let csv = std::fs::read_to_string(png_dir.join("frames.csv")).unwrap();
    let mut rows = Vec::new();
    for (k, l) in csv.lines().enumerate() {
        if k == 0 {
            rows.push(l.to_string());
            continue;
        }
        let mut f: Vec<String> = l.split(',').map(str::to_string).collect();
        let file = f.last().unwrap().clone();
        let dec = png::Decoder::new(std::io::BufReader::new(
            std::fs::File::open(png_dir.join(&file)).unwrap(),
        ));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0u8; r.output_buffer_size()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Grayscale, "{file}");
        let jpg = file.replace(".png", ".jpg");
        let p = jpg_dir.join(&jpg);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        jpeg_encoder::Encoder::new_file(&p, MJPEG_QUALITY)
            .unwrap()
            .encode(
                &buf[..info.buffer_size()],
                info.width as u16,
                info.height as u16,
                jpeg_encoder::ColorType::Luma,
            )
            .unwrap();
        for x in f.iter_mut() {
            if x == "GREY8" {
                *x = "MJPEG".into();
            }
        }
        *f.last_mut().unwrap() = jpg;
        rows.push(f.join(","));
    }
    std::fs::write(jpg_dir.join("frames.csv"), rows.join("\n") + "\n").unwrap();
    let rig_text = std::fs::read_to_string(png_dir.join("rig.toml")).unwrap();
    std::fs::write(jpg_dir.join("rig.toml"), rig_text.replace("GREY8", "MJPEG")).unwrap();
    let manifest = std::fs::read_to_string(png_dir.join("manifest.json")).unwrap();
    std::fs::write(
        jpg_dir.join("manifest.json"),
        manifest.replace("\"GREY8\"", "\"MJPEG\""),
    )
    .unwrap();
    assert!(
        !std::fs::read_to_string(jpg_dir.join("frames.csv"))
            .unwrap()
            .contains(".png"),
        "the twin has no PNG frame"
    );

    let p = calibrate(&png_dir, &tmp.join("cal-png"));
    let j = calibrate(&jpg_dir, &tmp.join("cal-mjpeg"));
    let r = j.report.recording.as_ref().expect("recording counts");
    assert_eq!(
        (r.framesets_used, r.unreadable_frames_skipped),
        (POSES, 0),
        "every MJPEG frameset decodes and is used"
    );
    for (x, y) in p.report.detection.iter().zip(&j.report.detection) {
        assert!(
            y.detected + 1 >= x.detected,
            "MJPEG camera {}: {} vs PNG {} boards detected",
            y.id,
            y.detected,
            x.detected
        );
    }
    for (mp, mj) in p.calibration.models.iter().zip(&j.calibration.models) {
        for k in [0, 1] {
            let (a, b) = (mp.lens.params[k], mj.lens.params[k]);
            let d = (b - a).abs() / a;
            eprintln!("f[{k}] PNG {a:.3} MJPEG {b:.3} |d|={d:.2e}");
            assert!(
                d <= MJPEG_FOCAL_REL_TOL,
                "f[{k}]: MJPEG={b} PNG={a} |d|={d:e} tol={MJPEG_FOCAL_REL_TOL:e}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
