use super::*;
use crate::dataset::synth::{generate, SynthOptions};
use crate::dataset::RigTolerance;
use crate::detect::PointObservation;
use crate::LensModelKind;

#[test]
fn frame_ids_from_file_names() {
    for (name, want) in [
        ("000012.png", Some(12)),
        ("frame_0012.jpg", Some(12)),
        ("cam3_frame7.tif", Some(7)),
        ("still.png", None),
    ] {
        assert_eq!(frame_id_of(Path::new(name)), want, "{name}");
    }
}

/// Lattice coordinates are exact multiples of the pitch up to float round-off.
const LATTICE_POINT_TOL_M: f64 = 1e-12;

fn check_lattice(target: &Target) -> Lattice {
    let l = Lattice::of(target).unwrap();
    let board = crate::dataset::Board {
        rows: l.rows,
        cols: l.cols,
        spacing_m: l.spacing_m,
    };
    let mut seen = std::collections::HashSet::new();
    for id in 0..target.num_points() {
        let want = target.point(id).unwrap();
        let i = l.index_of_id[id];
        assert!(seen.insert(i), "lattice index {i} used twice");
        let got = board.point_flat(i);
        for k in 0..3 {
            let d = (got[k] - want[k]).abs();
            assert!(
                d <= LATTICE_POINT_TOL_M,
                "point {id}: lattice {got:?} target {want:?} |d|={d:e} tol={LATTICE_POINT_TOL_M:e}"
            );
        }
    }
    // An observation maps onto rows*cols entries with its points at their lattice slots.
    let obs = Observation {
        points: vec![PointObservation {
            id: 1,
            q: [3.0, 4.0],
        }],
        anchored: true,
    };
    let c = l.corners(&obs);
    assert_eq!(c.len(), l.rows * l.cols);
    assert_eq!(c.iter().flatten().count(), 1);
    assert_eq!(c[l.index_of_id[1]], Some([3.0, 4.0]));
    l
}

#[test]
fn chessboard_is_its_own_lattice() {
    let l = check_lattice(&Target::Chessboard {
        rows: 6,
        cols: 9,
        square_m: 0.03,
    });
    assert_eq!((l.rows, l.cols), (6, 9));
}

#[test]
fn aprilgrid_corners_on_a_finer_lattice() {
    let t = Target::Aprilgrid {
        tag_rows: 6,
        tag_cols: 6,
        tag_size_m: 0.088,
        spacing_ratio: 0.3,
        first_id: 0,
    };
    let l = check_lattice(&t);
    // 6 tags of 10 units with 3-unit gaps: 6*13 - 3 = 75 units → 76 lattice points.
    assert_eq!((l.rows, l.cols), (76, 76));
    let bad = Target::Aprilgrid {
        tag_rows: 2,
        tag_cols: 2,
        tag_size_m: 0.05,
        spacing_ratio: std::f64::consts::FRAC_1_PI,
        first_id: 0,
    };
    assert!(Lattice::of(&bad).is_err());
}

/// A rig file for the synthetic 2x2 array: nominal grid at 120 mm pitch, ±1° / ±2 mm, with
/// camera `displaced` drawn `offset_mm` away from where it really is.
fn rig_toml(displaced: usize, offset_mm: f64) -> String {
    let mut s = String::from(
        "[rig]\nid = \"synth-2x2\"\nsync_tolerance_us = 100.0\nrig_frame = \"free\"\n\n[trigger]\nsource = \"software\"\nrate_hz = 10.0\n",
    );
    for c in 0..4 {
        let (x, y) = ((c % 2) as f64 * 120.0, (c / 2) as f64 * 120.0);
        let dx = if c == displaced { offset_mm } else { 0.0 };
        s += &format!(
            "\n[[camera]]\nid = \"cam{c}\"\nbackend = \"sim\"\nserial = \"S-{c}\"\nresolution = [1280, 960]\n\
             pixel_format = \"GREY8\"\nfps = 30.0\nexposure_us = 1000.0\n\
             lens = {{ model = \"LENSMODEL_PINHOLE\", intrinsics = [1000.0, 1000.0, 639.5, 479.5] }}\n\
             cam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}, {}, 0.0] }}\n\
             tolerance = {{ rot_deg = 1.0, trans_mm = 2.0 }}\n",
            -(x + dx),
            -y
        );
    }
    s
}

/// Displacement of the drawn pose: 4x the 2 mm tolerance, far outside it.
const DISPLACEMENT_MM: f64 = 8.0;
/// The true poses deviate from the drawing by at most this (synthetic jitter, well inside).
const JITTER: RigTolerance = RigTolerance {
    rot_deg: 0.2,
    trans_mm: 0.5,
};

#[test]
fn rig_prior_reports_the_displaced_camera() {
    let (ds, _truth) = generate(&SynthOptions {
        tolerance: JITTER,
        frames: 24,
        seed: 7,
        ..Default::default()
    });
    for displaced in [0usize, 2] {
        let rig = Rig::parse(&rig_toml(displaced, DISPLACEMENT_MM), "synth-2x2.toml").unwrap();
        let ids: Vec<i64> = ds.cameras.iter().map(|c| c.id).collect();
        let prior = rig_prior(&rig, &ids).unwrap().expect("prior");
        assert_eq!(prior.cameras.len(), 4);
        let cal = calibrate(
            &ds,
            &CalibrateOptions {
                lens_model: Some(LensModelKind::Pinhole),
                uncertainty: false,
                rig_prior: Some(prior),
                ..Default::default()
            },
        )
        .unwrap();
        for c in &cal.report.cameras {
            let tc = c.tolerance_check.as_ref().expect("every camera is checked");
            let want_within = c.id as usize != displaced;
            assert_eq!(
                tc.within_tolerance, want_within,
                "displaced {displaced}: camera {}: {tc:?}",
                c.id
            );
        }
        let d = cal.report.cameras[displaced]
            .tolerance_check
            .as_ref()
            .unwrap()
            .centre_dist_mm;
        // The alignment spreads a little of the displacement over the others: ±25 %.
        assert!(
            (d - DISPLACEMENT_MM).abs() <= 0.25 * DISPLACEMENT_MM,
            "displaced camera's centre error {d} mm vs {DISPLACEMENT_MM} mm"
        );
        assert!(
            cal.report
                .warnings
                .iter()
                .any(|w| w.contains(&format!("camera {displaced}: outside mechanical tolerance"))),
            "{:?}",
            cal.report.warnings
        );
    }
}
