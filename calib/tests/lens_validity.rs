//! Valid regions (fold-over rejection), metadata (parameter groups, wide models), model
//! expansion and the stereographic → KB4 seed.

use parallax_calib::lens::ParamGroups;
use parallax_calib::{Lens, LensError, LensModelKind};

/// The valid radius is found by bisection to f64 resolution on an exact predicate.
const VALID_RADIUS_TOL: f64 = 1e-12;

/// Expanded models compute the same sums with extra zero terms: identical up to rounding.
const EXPAND_TOL_PX: f64 = 1e-9;

/// KB4's 4 odd terms fitted to 2·tan(θ/2) over 0..85°: measured worst 0.0023 px at f = 620
/// px; 0.02 px leaves margin while still being far tighter than a seed needs.
const KB4_SEED_TOL_PX: f64 = 0.02;

fn lens(kind: LensModelKind, params: &[f64]) -> Lens {
    Lens::new(kind, params.to_vec()).expect("valid parameters")
}

#[test]
fn opencv_fold_is_rejected() {
    // r s(r) = r (1 − 0.3 r²): d/dr = 1 − 0.9 r², fold at r = 1/√0.9, where r_d = 2/3 r.
    let l = lens(
        LensModelKind::OpenCv4,
        &[1000.0, 1000.0, 500.0, 400.0, -0.3, 0.0, 0.0, 0.0],
    );
    let r_fold = (1.0_f64 / 0.9).sqrt();
    let r = l.valid_radius();
    assert!(
        (r - r_fold).abs() <= VALID_RADIUS_TOL,
        "valid_radius={r} expected={r_fold} tol={VALID_RADIUS_TOL:e}"
    );
    assert!((l.valid_angle_rad() - r_fold.atan()).abs() <= VALID_RADIUS_TOL);
    assert!(l.project([0.99 * r_fold, 0.0, 1.0]).is_some());
    assert!(l.project([1.01 * r_fold, 0.0, 1.0]).is_none());
    assert!(!l.is_in_valid_region([0.0, 1.01 * r_fold, 1.0]));
    // Pixels beyond the largest distorted radius have no preimage on the valid branch.
    let rd_max = r_fold * (1.0 - 0.3 * r_fold * r_fold);
    assert!(l
        .unproject([500.0 + 1000.0 * 1.001 * rd_max, 400.0])
        .is_none());
    let ray = l
        .unproject([500.0 + 1000.0 * 0.999 * rd_max, 400.0])
        .expect("inside the valid image");
    assert!(ray[0] / ray[2] < r_fold, "ray {ray:?} beyond the fold");
}

#[test]
fn rational_denominator_zero_is_rejected() {
    // den = 1 − 0.5 r² vanishes at r = √2 (the numerator stays monotone up to there).
    let l = lens(
        LensModelKind::OpenCv8,
        &[
            1000.0, 1000.0, 500.0, 400.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.5, 0.0, 0.0,
        ],
    );
    let r = l.valid_radius();
    assert!(r <= 2.0_f64.sqrt() + VALID_RADIUS_TOL, "valid_radius={r}");
    assert!(l.project([1.5, 0.0, 1.0]).is_none());
}

#[test]
fn no_fold_means_infinite_radius() {
    let l = lens(
        LensModelKind::OpenCv8,
        &[
            1000.0, 1000.0, 1020.0, 770.0, 0.25, 0.01, 0.001, -0.0008, 0.0, 0.7, 0.03, 0.0,
        ],
    );
    assert_eq!(l.valid_radius(), f64::INFINITY);
    let p = lens(LensModelKind::Pinhole, &[1000.0, 1000.0, 500.0, 400.0]);
    assert_eq!(p.valid_radius(), f64::INFINITY);
    assert!((p.valid_angle_rad() - std::f64::consts::FRAC_PI_2).abs() <= 1e-15);
}

#[test]
fn kb4_fold_is_rejected() {
    // dθ_d/dθ = 1 − 0.6 θ²: fold at θ = 1/√0.6 = 74.0°.
    let l = lens(
        LensModelKind::Kb4,
        &[600.0, 600.0, 960.0, 600.0, -0.2, 0.0, 0.0, 0.0],
    );
    let th_fold = (1.0_f64 / 0.6).sqrt();
    let th = l.valid_radius();
    assert!(
        (th - th_fold).abs() <= VALID_RADIUS_TOL,
        "valid θ={th} expected={th_fold} tol={VALID_RADIUS_TOL:e}"
    );
    let dir = |t: f64| [t.sin(), 0.0, t.cos()];
    assert!(l.project(dir(0.99 * th_fold)).is_some());
    assert!(l.project(dir(1.01 * th_fold)).is_none());
    let thd_max = th_fold * (1.0 - 0.2 * th_fold * th_fold);
    assert!(l
        .unproject([960.0 + 600.0 * 1.001 * thd_max, 600.0])
        .is_none());
    assert!(l
        .unproject([960.0 + 600.0 * 0.999 * thd_max, 600.0])
        .is_some());
    // No fold: valid up to π.
    let l = lens(
        LensModelKind::Kb4,
        &[600.0, 600.0, 960.0, 600.0, 0.0, 0.0, 0.0, 0.0],
    );
    assert_eq!(l.valid_radius(), std::f64::consts::PI);
    let s = lens(LensModelKind::Stereographic, &[600.0, 600.0, 960.0, 600.0]);
    assert_eq!(s.valid_radius(), std::f64::consts::PI);
}

#[test]
fn param_groups_and_wide_flags() {
    for kind in LensModelKind::ALL {
        let g = kind.param_groups();
        let n = kind.num_params();
        assert_eq!(g.focal, 0..2);
        assert_eq!(g.principal_point, 2..4);
        assert_eq!(g.distortion, 4..n);
        let names = kind.param_names();
        assert_eq!(&names[g.focal.clone()], &["fx", "fy"]);
        assert_eq!(&names[g.principal_point.clone()], &["cx", "cy"]);
        assert_eq!(
            kind.is_wide(),
            matches!(kind, LensModelKind::Stereographic | LensModelKind::Kb4)
        );
    }
    assert_eq!(
        LensModelKind::Pinhole.param_groups(),
        ParamGroups {
            focal: 0..2,
            principal_point: 2..4,
            distortion: 4..4
        }
    );
}

#[test]
fn expansion_preserves_projection() {
    use LensModelKind::*;
    let ladder = [Pinhole, OpenCv4, OpenCv5, OpenCv8, OpenCv12];
    let base = lens(
        OpenCv4,
        &[1300.0, 1300.5, 1031.4, 762.8, -0.25, 0.08, 0.0004, -0.0003],
    );
    let pin = lens(Pinhole, &[1300.0, 1300.5, 1031.4, 762.8]);
    let pts = [
        [0.0, 0.0, 1.0],
        [0.3, -0.2, 1.0],
        [-0.5, 0.4, 2.0],
        [0.6, 0.45, 1.1],
    ];
    for (small, from) in [(Pinhole, &pin), (OpenCv4, &base)] {
        for big in ladder {
            let ok = small.expands_to(big);
            let pos = |k| ladder.iter().position(|&x| x == k);
            assert_eq!(ok, pos(small) <= pos(big), "{small:?} -> {big:?}");
            let Ok(e) = from.expand_to(big) else {
                assert!(!ok);
                continue;
            };
            assert_eq!(e.kind, big);
            assert_eq!(&e.params[..from.params.len()], &from.params[..]);
            for p in pts {
                let (a, b) = (from.project_jac(p).unwrap(), e.project_jac(p).unwrap());
                let d = (a.q[0] - b.q[0]).hypot(a.q[1] - b.q[1]);
                assert!(d <= EXPAND_TOL_PX, "{small:?}->{big:?} p={p:?} |d|={d:e}");
                for r in 0..2 {
                    for j in 0..small.num_params() {
                        let (x, y) = (a.dq_dparams[r][j], b.dq_dparams[r][j]);
                        assert!((x - y).abs() <= 1e-9 * x.abs().max(1.0), "col {j}: {x} {y}");
                    }
                }
            }
        }
    }
    assert!(matches!(
        base.expand_to(Kb4),
        Err(LensError::Conversion { .. })
    ));
    assert!(!Stereographic.expands_to(Kb4));
    assert!(OpenCv8.expands_to(OpenCv8));
}

#[test]
fn stereographic_to_kb4_seed() {
    let s = lens(LensModelKind::Stereographic, &[620.0, 620.0, 961.5, 598.5]);
    let theta_max = 85.0_f64.to_radians();
    let k = s.to_kb4_seed(theta_max).expect("seed");
    assert_eq!(k.kind, LensModelKind::Kb4);
    assert_eq!(&k.params[..4], &s.params[..]);
    let mut worst = 0.0_f64;
    for i in 0..=200 {
        let th = theta_max * i as f64 / 200.0;
        let p = [th.sin() * 0.6, th.sin() * 0.8, th.cos()];
        let (a, b) = (s.project(p).unwrap(), k.project(p).unwrap());
        worst = worst.max((a[0] - b[0]).hypot(a[1] - b[1]));
    }
    println!("KB4 seed vs stereographic over 0..85°: worst {worst:.4} px");
    assert!(
        worst <= KB4_SEED_TOL_PX,
        "worst={worst} tol={KB4_SEED_TOL_PX}"
    );
    assert!(lens(
        LensModelKind::OpenCv4,
        &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    )
    .to_kb4_seed(1.0)
    .is_err());
}
