//! Detectors on the bench's real images against OpenCV's reference corners
//! (`shared/bench/real`). Skips when shared/ is absent; fails then under PARALLAX_REQUIRE_TOOLS=1.
//! The reference is OpenCV (cornerSubPix 11x11 / aruco), not ground truth: the tolerances
//! bound the disagreement between two sub-pixel extractors.

use parallax_calib::calibration::{calibrate, CalibrateOptions, WarpMode};
use parallax_calib::dataset::Dataset;
use parallax_calib::detect::imageio::load_gray;
use parallax_calib::detect::{
    AprilgridDetector, ChessboardDetector, ChessboardOrientation, CornerRefinement, Detector,
    Observation,
};
use parallax_calib::LensModelKind;
use parallax_calib::Target;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Two sub-pixel extractors on 640x480 JPEG boards agree to this RMS per coordinate
/// (measured 0.05–0.06 px; OpenCV's own repeatability is ~0.05 px).
const CHESS_RMS_TOL_PX: f64 = 0.1;
/// AprilGrid corners vs cv2.aruco (window-3 cornerSubPix on the 8-bit image): REFERENCE.md
/// reports some aruco corners 3 px off at grazing angles, so the RMS is taken over corners
/// that agree within `TAG_OUTLIER_PX`.
const TAG_RMS_TOL_PX: f64 = 0.2;
const TAG_OUTLIER_PX: f64 = 1.5;

fn shared_real() -> Option<PathBuf> {
    if let Ok(d) = std::env::var("PARALLAX_SHARED_DIR") {
        return Some(PathBuf::from(d).join("bench/real"));
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .map(|a| a.join("shared/bench/real"))
        .find(|p| p.join("data").is_dir())
}

fn require() -> Option<PathBuf> {
    let found = shared_real();
    if found.is_none() {
        assert!(
            std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
            "shared/bench/real not found and PARALLAX_REQUIRE_TOOLS=1"
        );
        eprintln!("skipping: shared/bench/real not found");
    }
    found
}

fn load_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// (sum of squared per-coordinate diffs, count, max) between a detection and reference
/// corners, with the reference's ids optionally reversed (180° renumbering).
fn compare(det: &Observation, reference: &[[f64; 2]], flip: bool) -> (f64, usize, f64) {
    let n = reference.len();
    let (mut ss, mut k, mut worst) = (0.0, 0, 0.0f64);
    for p in &det.points {
        let id = if flip { n - 1 - p.id } else { p.id };
        if let Some(r) = reference.get(id) {
            let d2 = (p.q[0] - r[0]).powi(2) + (p.q[1] - r[1]).powi(2);
            ss += 0.5 * d2;
            k += 1;
            worst = worst.max(d2.sqrt());
        }
    }
    (ss, k, worst)
}

fn corners(o: &Value) -> Vec<[f64; 2]> {
    o["corners"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| [c[0].as_f64().unwrap(), c[1].as_f64().unwrap()])
        .collect()
}

fn chessboard_set(file: &str, image_of: impl Fn(i64, i64) -> String) {
    let Some(root) = require() else { return };
    let data = load_json(&root.join("data").join(file));
    let board = &data["board"];
    let target = Target::Chessboard {
        rows: board["rows"].as_u64().unwrap() as u32,
        cols: board["cols"].as_u64().unwrap() as u32,
        square_m: board["spacing_m"].as_f64().unwrap(),
    };
    let n_points = target.num_points();
    // Gradient shares cornerSubPix's principle, so the two agree closely; the default
    // (Symmetry) departs from both by a bias of theirs, judged by calibration residual in
    // `real_bouguet_refinements_by_calibration_residual`.
    let top_left = ChessboardDetector {
        refinement: CornerRefinement::Gradient,
        ..Default::default()
    };
    let colour = ChessboardDetector {
        orientation: ChessboardOrientation::Colour,
        refinement: CornerRefinement::Gradient,
    };
    let (mut ss, mut count, mut worst, mut found, mut total) = (0.0, 0usize, 0.0f64, 0, 0);
    let mut colour_flips: Vec<(i64, bool)> = Vec::new();
    let mut topleft_mismatch = Vec::new();
    for o in data["observations"].as_array().unwrap() {
        let (cam, frame) = (o["camera"].as_i64().unwrap(), o["frame"].as_i64().unwrap());
        let name = image_of(cam, frame);
        let img = load_gray(&root.join("images").join(&name)).unwrap();
        let reference = corners(o);
        total += 1;
        let Some(det) = top_left.detect(&img, &target).unwrap() else {
            eprintln!("{name}: not detected");
            continue;
        };
        if det.points.len() != n_points {
            eprintln!("{name}: partial ({} of {n_points})", det.points.len());
            continue;
        }
        found += 1;
        let direct = compare(&det, &reference, false);
        let flipped = compare(&det, &reference, true);
        let best = if direct.0 <= flipped.0 {
            direct
        } else {
            flipped
        };
        if direct.0 > flipped.0 {
            topleft_mismatch.push((cam, frame));
        }
        ss += best.0;
        count += best.1;
        worst = worst.max(best.2);
        let c = colour.detect(&img, &target).unwrap().expect("same image");
        colour_flips.push((
            frame,
            compare(&c, &reference, true).0 < compare(&c, &reference, false).0,
        ));
    }
    let rms = (ss / count.max(1) as f64).sqrt();
    eprintln!(
        "{file}: detected {found}/{total} boards, corner rms vs OpenCV {rms:.4} px, max {worst:.3} px; \
         TopLeft numbering differs from the reference in {topleft_mismatch:?}; \
         Colour numbering reversed vs reference in {}/{} images",
        colour_flips.iter().filter(|f| f.1).count(),
        colour_flips.len()
    );
    assert_eq!(found, total, "{file}: boards detected {found}/{total}");
    assert!(
        rms <= CHESS_RMS_TOL_PX,
        "{file}: rms={rms:.4} tol={CHESS_RMS_TOL_PX}"
    );
    // Reference numbering is TopLeft in camera 0; camera 1 follows camera 0 physically.
    assert!(
        topleft_mismatch.iter().all(|&(cam, _)| cam != 0),
        "{file}: TopLeft disagrees with the reference in camera 0: {topleft_mismatch:?}"
    );
    // The printed colours give a physical numbering; the reference numbers camera 1 to match
    // camera 0 physically, so within a frame both cameras must agree with it alike.
    for &(frame, flip) in &colour_flips {
        assert!(
            colour_flips.iter().all(|&(f, fl)| f != frame || fl == flip),
            "{file}: Colour numbering differs between the cameras of frame {frame}: {colour_flips:?}"
        );
    }
}

#[test]
fn real_opencv_stereo_chessboard_9x6() {
    chessboard_set("real_opencv_stereo.json", |cam, frame| {
        format!(
            "opencv_stereo/{}{frame:02}.jpg",
            if cam == 0 { "left" } else { "right" }
        )
    });
}

#[test]
fn real_bouguet_chessboard_13x12() {
    chessboard_set("real_bouguet_mono.json", |_, frame| {
        format!("bouguet_calib_example/Image{frame}.tif")
    });
}

/// Symmetry's OPENCV4 residual on the Bouguet set must undercut OpenCV's corners' by at least
/// this fraction (measured 0.096 vs 0.127 px, 24 %): less would not show it more accurate.
const SYMMETRY_RESIDUAL_GAIN_FRAC: f64 = 0.1;
/// Bouguet's published focal lengths (px) and their quoted ≈3σ (REFERENCE.md table 1).
const BOUGUET_FX_FY_PX: [f64; 2] = [657.463, 657.947];
const BOUGUET_FOCAL_3SIGMA_PX: [f64; 2] = [0.32, 0.34];
/// Bouguet's published principal point (px) and its quoted ≈3σ (REFERENCE.md table 1): the
/// default refinement must land inside it (the bar for reproducing a real calibration).
const BOUGUET_CX_CY_PX: [f64; 2] = [303.137, 242.569];
const BOUGUET_PP_3SIGMA_PX: [f64; 2] = [0.65, 0.59];

/// One OPENCV4 calibration (no warp, no outlier rejection: every corner counts alike) of the
/// Bouguet dataset file with `corners` per observation, or the file's own (OpenCV's) corners.
/// Returns (residual RMS per coordinate, the polarity-alternating residual's magnitude, fx, fy,
/// cx, cy). The alternating part is half the difference of the mean residual vectors of the
/// two corner classes (c + r even / odd): a camera model moves neighbouring corners alike, so
/// it cannot absorb that, and it is the corner extractor's own error.
fn bouguet_calibration(data: &Value, cols: usize) -> (f64, f64, [f64; 4]) {
    let ds = Dataset::from_json_str(&data.to_string(), "bouguet").unwrap();
    let opts = CalibrateOptions {
        lens_model: Some(LensModelKind::OpenCv4),
        uncertainty: false,
        outlier_rejection: false,
        warp: WarpMode::Off,
        ..Default::default()
    };
    let c = calibrate(&ds, &opts).unwrap();
    let res = parallax_calib::problem::residuals(&c.fit.state, &c.fit.cfg, &c.fit.meas);
    let mut class = [[0.0f64; 3]; 2];
    for (o, r) in c.fit.meas.obs.iter().zip(&res) {
        for ((id, _), r) in o.points.iter().zip(r) {
            if let Some(r) = r {
                let k = (id % cols + id / cols) % 2;
                class[k] = [class[k][0] + r[0], class[k][1] + r[1], class[k][2] + 1.0];
            }
        }
    }
    let mean = |k: usize| [class[k][0] / class[k][2], class[k][1] / class[k][2]];
    let (a, b) = (mean(0), mean(1));
    let alternating = 0.5 * (a[0] - b[0]).hypot(a[1] - b[1]);
    let p = &c.models[0].lens.params;
    (c.report.rms_px, alternating, [p[0], p[1], p[2], p[3]])
}

#[test]
fn real_bouguet_refinements_by_calibration_residual() {
    let Some(root) = require() else { return };
    let data = load_json(&root.join("data/real_bouguet_mono.json"));
    let (rows, cols) = (
        data["board"]["rows"].as_u64().unwrap() as u32,
        data["board"]["cols"].as_u64().unwrap() as u32,
    );
    let target = Target::Chessboard {
        rows,
        cols,
        square_m: data["board"]["spacing_m"].as_f64().unwrap(),
    };
    let n = target.num_points();
    let reference = bouguet_calibration(&data, cols as usize);
    eprintln!(
        "OpenCV corners: OPENCV4 rms {:.4} px, alternating {:.4} px, fx fy cx cy {:.3?}",
        reference.0, reference.1, reference.2
    );
    let mut results = Vec::new();
    for refinement in [CornerRefinement::Gradient, CornerRefinement::Symmetry] {
        let det = ChessboardDetector {
            refinement,
            ..Default::default()
        };
        let mut d = data.clone();
        for o in d["observations"].as_array_mut().unwrap() {
            let frame = o["frame"].as_i64().unwrap();
            let img = load_gray(
                &root
                    .join("images/bouguet_calib_example")
                    .join(format!("Image{frame}.tif")),
            )
            .unwrap();
            let found = det.detect(&img, &target).unwrap().expect("board found");
            assert_eq!(found.points.len(), n, "frame {frame}: partial board");
            // Our TopLeft numbering may be the reference's 180° turn.
            let refs = corners(o);
            let flip = compare(&found, &refs, true).0 < compare(&found, &refs, false).0;
            let mut ours = vec![[0.0; 2]; n];
            for p in &found.points {
                ours[if flip { n - 1 - p.id } else { p.id }] = p.q;
            }
            o["corners"] = serde_json::json!(ours);
        }
        let r = bouguet_calibration(&d, cols as usize);
        eprintln!(
            "{refinement:?}: OPENCV4 rms {:.4} px, alternating {:.4} px, fx fy cx cy {:.3?}",
            r.0, r.1, r.2
        );
        results.push((refinement, r));
    }
    for (refinement, (rms, alternating, k)) in &results {
        assert!(
            rms <= &reference.0 && alternating <= &reference.1,
            "{refinement:?}: rms {rms:.4} alternating {alternating:.4} vs OpenCV's {:.4} / {:.4}",
            reference.0,
            reference.1
        );
        for i in 0..2 {
            let d = (k[i] - BOUGUET_FX_FY_PX[i]).abs();
            assert!(
                d <= BOUGUET_FOCAL_3SIGMA_PX[i],
                "{refinement:?}: focal {i} {:.3} vs published {} |d|={d:.3} tol={}",
                k[i],
                BOUGUET_FX_FY_PX[i],
                BOUGUET_FOCAL_3SIGMA_PX[i]
            );
        }
    }
    let (_, (_, _, k)) = results
        .iter()
        .find(|(r, _)| *r == CornerRefinement::default())
        .expect("the default refinement was measured");
    for i in 0..2 {
        let d = (k[2 + i] - BOUGUET_CX_CY_PX[i]).abs();
        assert!(
            d <= BOUGUET_PP_3SIGMA_PX[i],
            "default refinement: principal point {i} {:.3} vs published {} |d|={d:.3} tol={}",
            k[2 + i],
            BOUGUET_CX_CY_PX[i],
            BOUGUET_PP_3SIGMA_PX[i]
        );
    }
    let sym = results[1].1 .0;
    assert!(
        sym <= (1.0 - SYMMETRY_RESIDUAL_GAIN_FRAC) * reference.0,
        "Symmetry rms {sym:.4} vs OpenCV {:.4}: gain below {SYMMETRY_RESIDUAL_GAIN_FRAC}",
        reference.0
    );
}

#[test]
fn real_tumvi_aprilgrid() {
    let Some(root) = require() else { return };
    let data = load_json(&root.join("data/real_tumvi_aprilgrid.json"));
    let t = &data["target"];
    let target = Target::Aprilgrid {
        tag_rows: t["tag_rows"].as_u64().unwrap() as u32,
        tag_cols: t["tag_cols"].as_u64().unwrap() as u32,
        tag_size_m: t["tag_size_m"].as_f64().unwrap(),
        spacing_ratio: t["tag_spacing"].as_f64().unwrap(),
        first_id: 0,
    };
    let det = AprilgridDetector::default();
    let (mut ref_tags, mut both, mut extra, mut ss, mut n, mut outliers) = (0, 0, 0, 0.0, 0, 0);
    for o in data["observations"].as_array().unwrap() {
        let name = o["image"].as_str().unwrap();
        let path = root.join("images/tumvi_aprilgrid").join(name);
        if !path.exists() {
            continue;
        }
        let img = load_gray(&path).unwrap();
        let found = det.detect(&img, &target).unwrap().unwrap_or_default();
        let dense = found.dense(&target);
        let tags = o["tags"].as_array().unwrap();
        let ref_ids: Vec<usize> = tags
            .iter()
            .map(|t| t["id"].as_u64().unwrap() as usize)
            .collect();
        let ours: std::collections::BTreeSet<usize> =
            found.points.iter().map(|p| p.id / 4).collect();
        extra += ours.iter().filter(|id| !ref_ids.contains(id)).count();
        for tag in tags {
            ref_tags += 1;
            let id = tag["id"].as_u64().unwrap() as usize;
            let rc = corners(tag);
            if !(0..4).all(|k| dense[id * 4 + k].is_some()) {
                continue;
            }
            both += 1;
            for (k, r) in rc.iter().enumerate() {
                let q = dense[id * 4 + k].unwrap();
                let d = (q[0] - r[0]).hypot(q[1] - r[1]);
                if d > TAG_OUTLIER_PX {
                    outliers += 1;
                    continue;
                }
                ss += 0.5 * d * d;
                n += 1;
            }
        }
        eprintln!(
            "{name}: reference {} tags, ours {}",
            ref_ids.len(),
            ours.len()
        );
    }
    let rms = (ss / n.max(1) as f64).sqrt();
    eprintln!(
        "TUM VI: {both}/{ref_tags} reference tags found, {extra} tags only ours, corner rms vs aruco \
         {rms:.4} px over {n} corners, {outliers} corners > {TAG_OUTLIER_PX} px apart"
    );
    assert!(ref_tags > 0, "no reference images found");
    assert!(
        both * 10 >= ref_tags * 9,
        "found {both} of {ref_tags} reference tags"
    );
    assert!(rms <= TAG_RMS_TOL_PX, "rms={rms:.4} tol={TAG_RMS_TOL_PX}");
    assert!(outliers * 50 <= n, "{outliers} outlier corners of {n}");
}
