//! Projections and unprojections agree with mrcal (and OpenCV's `cv2.fisheye` for KB4) on the
//! stored vectors in `tests/data/lens_vectors.json`, written by `tools/lens_vectors.py`.
//! Neither mrcal nor OpenCV is needed here.

use parallax_calib::{Lens, LensModelKind};
use serde::Deserialize;

/// mrcal's projection is closed form in f64, as is ours: only rounding separates them
/// (≈1e-13 relative measured; the brief asks for 1e-9).
const PROJECT_REL_TOL: f64 = 1e-9;

/// mrcal's unprojection of the closed-form models (pinhole, stereographic) is exact; its
/// OPENCV* unprojection is an iterative solve that stops earlier than ours: measured
/// differences are ≤ 1.5e-10 rad (worst: OPENCV8 at f = 50 px), so 1e-9 rad.
const UNPROJECT_MRCAL_TOL_RAD: f64 = 1e-9;

/// OpenCV's fisheye undistortion stops when its θ step falls below the 1e-14 the script
/// sets (measured differences ≤ 1e-15 rad); 1e-8 rad leaves room for other OpenCV versions.
const UNPROJECT_OPENCV_TOL_RAD: f64 = 1e-8;

#[derive(Deserialize)]
struct Vectors {
    format: String,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    lensmodel: String,
    intrinsics: Vec<f64>,
    reference: String,
    points: Vec<[f64; 3]>,
    pixels: Vec<[f64; 2]>,
    unproject_pixels: Vec<[f64; 2]>,
    unproject_rays: Vec<[f64; 3]>,
}

fn load() -> Vectors {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/lens_vectors.json");
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let v: Vectors = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(v.format, "parallax-lens-vectors");
    v
}

fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dot: f64 = (0..3).map(|i| a[i] * b[i]).sum();
    let cross = [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ];
    let c = (cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2]).sqrt();
    c.atan2(dot)
}

#[test]
fn every_model_is_covered() {
    let v = load();
    for kind in LensModelKind::ALL {
        assert!(
            v.cases.iter().any(|c| c.lensmodel == kind.mrcal_name()),
            "no stored vectors for {}",
            kind.mrcal_name()
        );
    }
}

#[test]
fn projections_match_reference() {
    let v = load();
    for case in &v.cases {
        let kind = LensModelKind::from_name(&case.lensmodel).expect("model name");
        let lens = Lens::new(kind, case.intrinsics.clone()).expect("intrinsics");
        assert_eq!(case.points.len(), case.pixels.len(), "{}", case.name);
        let mut worst = 0.0_f64;
        for (p, q_ref) in case.points.iter().zip(&case.pixels) {
            let q = lens
                .project(*p)
                .unwrap_or_else(|| panic!("{}: project({p:?}) = None", case.name));
            let scale = q_ref[0].hypot(q_ref[1]).max(1.0);
            let d = (q[0] - q_ref[0]).hypot(q[1] - q_ref[1]);
            worst = worst.max(d / scale);
            assert!(
                d <= PROJECT_REL_TOL * scale,
                "{}: p={p:?} ours={q:?} {}={q_ref:?} |d|={d:e} tol={:e}",
                case.name,
                case.reference,
                PROJECT_REL_TOL * scale
            );
        }
        println!(
            "{:24} {:4} points  worst relative |Δq| = {worst:.2e}",
            case.name,
            case.points.len()
        );
    }
}

#[test]
fn unprojections_match_reference() {
    let v = load();
    for case in &v.cases {
        let kind = LensModelKind::from_name(&case.lensmodel).expect("model name");
        let lens = Lens::new(kind, case.intrinsics.clone()).expect("intrinsics");
        let tol = if case.reference == "mrcal" {
            UNPROJECT_MRCAL_TOL_RAD
        } else {
            UNPROJECT_OPENCV_TOL_RAD
        };
        let mut worst = 0.0_f64;
        for (q, ray_ref) in case.unproject_pixels.iter().zip(&case.unproject_rays) {
            let ray = lens
                .unproject(*q)
                .unwrap_or_else(|| panic!("{}: unproject({q:?}) = None", case.name));
            let d = angle(ray, *ray_ref);
            worst = worst.max(d);
            assert!(
                d <= tol,
                "{}: q={q:?} ours={ray:?} {}={ray_ref:?} angle={d:e} rad tol={tol:e}",
                case.name,
                case.reference
            );
        }
        println!(
            "{:24} {:4} pixels  worst ray angle = {worst:.2e} rad",
            case.name,
            case.unproject_pixels.len()
        );
    }
}
