//! Common rectification of a 4x2 array and pairwise rectification, with the true calibration.

use parallax_calib::rectify::{apply_remap_u8, disparity_residuals, rectify_array, rectify_pair};
use parallax_calib::{CalibratedCamera, Lens, LensModelKind};
use parallax_core::{Rng, Rt};

/// The goal for the true calibration.
const MEDIAN_GOAL_PX: f64 = 0.05;
const P99_GOAL_PX: f64 = 0.2;

/// 4 columns × 2 rows, 12 cm pitch, OPENCV5 lenses, each camera turned by up to ±2° and
/// its centre off the grid by σ = 0.02 mm (a machined mount).
fn array(seed: u64) -> Vec<CalibratedCamera> {
    let mut rng = Rng::new(seed);
    let mut cams = Vec::new();
    for row in 0..2 {
        for col in 0..4 {
            let id = (row * 4 + col) as u32;
            let r = [
                rng.range(-0.035, 0.035),
                rng.range(-0.035, 0.035),
                rng.range(-0.035, 0.035),
            ];
            let c = glam::DVec3::new(
                0.12 * col as f64 + rng.gauss(2e-5),
                0.12 * row as f64 + rng.gauss(2e-5),
                rng.gauss(2e-5),
            );
            let rot = parallax_core::pose::rodrigues_to_matrix(r);
            let t = -(rot * c);
            cams.push(CalibratedCamera {
                id,
                lens: Lens::new(
                    LensModelKind::OpenCv5,
                    vec![
                        800.0 + rng.range(-10.0, 10.0),
                        800.0 + rng.range(-10.0, 10.0),
                        640.0 + rng.range(-8.0, 8.0),
                        400.0 + rng.range(-8.0, 8.0),
                        -0.12,
                        0.03,
                        0.0004,
                        -0.0003,
                        0.002,
                    ],
                )
                .unwrap(),
                cam_from_rig: Rt { r, t: t.to_array() },
                width: 1280,
                height: 800,
            });
        }
    }
    cams
}

fn held_out_points(seed: u64) -> Vec<[f64; 3]> {
    let mut rng = Rng::new(seed ^ 0x5eed);
    (0..4000)
        .map(|_| {
            let z = rng.range(0.8, 6.0);
            [
                0.18 + rng.range(-0.6, 0.6) * z,
                0.06 + rng.range(-0.4, 0.4) * z,
                z,
            ]
        })
        .collect()
}

#[test]
fn array_rectification_aligns_rows_and_columns() {
    let cams = array(7);
    let rect = rectify_array(&cams).expect("rectification");
    // Grid recovered: 2 rows, 4 columns, in order.
    for (k, c) in rect.cameras.iter().enumerate() {
        assert_eq!((c.row, c.col), (k / 4, k % 4), "camera {k} cell");
    }
    let res = disparity_residuals(&rect, &cams, &cams, &held_out_points(7));
    let rows = res.iter().filter(|p| p.kind == "row").count();
    let cols = res.iter().filter(|p| p.kind == "column").count();
    assert_eq!((rows, cols), (6, 4), "adjacent pairs");
    for p in &res {
        eprintln!(
            "pair {}-{} {}: median {:.4} px p99 {:.4} px over {} points",
            p.a, p.b, p.kind, p.median_px, p.p99_px, p.points
        );
        assert!(
            p.points > 500,
            "pair {}-{}: only {} points",
            p.a,
            p.b,
            p.points
        );
        assert!(
            p.median_px <= MEDIAN_GOAL_PX && p.p99_px <= P99_GOAL_PX,
            "pair {}-{} {}: median={:.4} p99={:.4} goals {MEDIAN_GOAL_PX}/{P99_GOAL_PX}",
            p.a,
            p.b,
            p.kind,
            p.median_px,
            p.p99_px
        );
    }
}

#[test]
fn pairwise_rectification_of_a_diagonal_pair() {
    let cams = array(3);
    let rect = rectify_pair(&cams[0], &cams[5]).unwrap();
    let pair = [cams[0].clone(), cams[5].clone()];
    let res = disparity_residuals(&rect, &pair, &pair, &held_out_points(3));
    assert_eq!(res.len(), 1);
    let p = &res[0];
    assert!(
        p.median_px <= MEDIAN_GOAL_PX && p.p99_px <= P99_GOAL_PX,
        "diagonal pair: median={:.4} p99={:.4}",
        p.median_px,
        p.p99_px
    );
}

/// Bilinear remap of a smooth pattern: the interpolation error of a pattern with a 20 px
/// period is below 1 DN of 255.
const REMAP_TOL_DN: f64 = 2.0;

#[test]
fn remap_table_undistorts_through_the_lens() {
    let cams = array(1);
    let cam = &cams[2];
    let rect = rectify_array(&cams).unwrap();
    // Source image: a smooth function of the ray direction, sampled at real pixels.
    let pattern = |ray: [f64; 3]| {
        let (a, b) = (ray[0] / ray[2], ray[1] / ray[2]);
        127.5 + 100.0 * (40.0 * a).sin() * (30.0 * b).cos()
    };
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut src = vec![0u8; w * h];
    for v in 0..h {
        for u in 0..w {
            let ray = cam.lens.unproject([u as f64, v as f64]).unwrap();
            src[v * w + u] = pattern(ray).round() as u8;
        }
    }
    let map = rect.remap(2, cam);
    let out = apply_remap_u8(&src, cam.width, cam.height, 1, &map);
    let rc = &rect.cameras[2];
    let r = parallax_calib::export::rot_from_rows(rc.rect_from_cam).transpose();
    let (mut worst, mut n) = (0.0f64, 0);
    for v in (0..rect.height as usize).step_by(7) {
        for u in (0..rect.width as usize).step_by(7) {
            if !map[v * rect.width as usize + u][0].is_finite() {
                continue;
            }
            let ray = r * glam::DVec3::new(
                (u as f64 - rect.cx) / rect.f_px,
                (v as f64 - rect.cy) / rect.f_px,
                1.0,
            );
            let want = pattern(ray.to_array());
            worst = worst.max((out[v * rect.width as usize + u] as f64 - want).abs());
            n += 1;
        }
    }
    assert!(n > 10_000, "only {n} mapped samples");
    assert!(
        worst <= REMAP_TOL_DN + 1.0,
        "worst remap error {worst:.2} DN tol {REMAP_TOL_DN}+1 (rounding)"
    );
}

/// The floor is exactly what the common rectification of PERFECT models leaves (same
/// rectified pinholes at the same centres): agreement to round-off.
const FLOOR_MATCH_PX: f64 = 1e-6;

/// A 4x2 array whose centres are off their rows and off the plane by ~1.5 mm, as a machined
/// array within a 2 mm tolerance: with the true models, (a) the common rectification equals
/// (c) the floor it predicts, the floor is far above the goal at 1 m and gone at 1 km, and
/// (b) the pairwise rectification is exact at every depth.
#[test]
fn common_floor_explains_finite_depth_disparity_and_pairwise_removes_it() {
    use parallax_calib::rectify::depth::{heldout_depth_report, DEPTH_BINS_M};
    let mut cams = array(11);
    let mut rng = Rng::new(99);
    for c in &mut cams {
        let rot = c.cam_from_rig.rotation();
        let centre = -(rot.transpose() * glam::DVec3::from(c.cam_from_rig.t));
        let moved = centre + glam::DVec3::new(0.0, rng.gauss(1.5e-3), rng.gauss(1.5e-3));
        c.cam_from_rig.t = (-(rot * moved)).to_array();
    }
    let rect = rectify_array(&cams).unwrap();
    let report = heldout_depth_report(&rect, &cams, &cams, &DEPTH_BINS_M, 800, 5);
    assert_eq!(report.len(), 10, "adjacent pairs");
    let mut near_floor_p99 = 0.0f64;
    for p in &report {
        for b in &p.bins {
            let name = format!("{} {}-{} at {:?} m", p.kind, p.a, p.b, b.depth_m);
            assert!(b.points >= 400, "{name}: {} points", b.points);
            let d = b.common_beyond_floor;
            assert!(
                d.median <= FLOOR_MATCH_PX && d.p99 <= FLOOR_MATCH_PX,
                "{name}: common − floor {d:?} tol {FLOOR_MATCH_PX:e}"
            );
            assert!(
                b.pairwise.median <= FLOOR_MATCH_PX && b.pairwise.p99 <= FLOOR_MATCH_PX,
                "{name}: pairwise {:?} tol {FLOOR_MATCH_PX:e}",
                b.pairwise
            );
            if b.depth_m[0] >= 1000.0 {
                assert!(
                    b.common.meets_goal() && b.meets_goal.contains(&"common".to_string()),
                    "{name}: common {:?} at 1 km",
                    b.common
                );
            }
            if b.depth_m[0] < 1.0 {
                near_floor_p99 = near_floor_p99.max(b.common_floor.p99);
            }
        }
    }
    // f·d/z with f = 800 px, d ≈ 1.5 mm, z ≈ 1 m: about 1 px, far above the 0.2 px goal.
    assert!(
        near_floor_p99 > P99_GOAL_PX,
        "floor at 0.8–1.5 m p99 {near_floor_p99} px, expected above the goal {P99_GOAL_PX}"
    );
}
