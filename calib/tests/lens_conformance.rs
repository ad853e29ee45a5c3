//! One conformance test run over every lens model, with several parameter sets per model
//! (tiny and huge focal lengths, heavy barrel distortion, a 150° fisheye whose corners look
//! past 90°): pixel → ray → pixel and ray → pixel → ray round trips over the whole image,
//! analytic Jacobians against central differences, and bad input giving `None`.

// Index loops mirror the Jacobian layout (row, column).
#![allow(clippy::needless_range_loop)]

use parallax_calib::lens::ValidMemo;
use parallax_calib::{Lens, LensModelKind, MAX_PARAMS};
use parallax_core::Rng;

/// project(unproject(q)) on every grid pixel. Rounding is ~1e-12 px at f = 20000; the
/// iterative inversions stop at 1e-14 (normalized) and then polish to rounding.
const PIXEL_ROUNDTRIP_TOL_PX: f64 = 1e-9;

/// Angle between a ray and unproject(project(ray)): rounding level is ~1e-15 rad.
const RAY_ROUNDTRIP_TOL_RAD: f64 = 1e-12;

/// Unproject returns unit rays up to rounding.
const UNIT_NORM_TOL: f64 = 1e-14;

/// Analytic vs Richardson-extrapolated central differences, relative part.
const JAC_REL_TOL: f64 = 1e-6;

/// Rounding floor of the differences: the error of a difference quotient is ~ε|q|/h; the
/// Richardson combination amplifies it ~2x; 20x covers that with margin.
const JAC_ROUNDOFF_FACTOR: f64 = 20.0;

/// Difference step relative to the point's norm or the parameter's scale: the Richardson
/// truncation error O(h⁴) is then ~1e-16 while rounding stays ~1e-12 relative.
const JAC_STEP_REL: f64 = 1e-4;

/// Grid of test pixels per image (corners and edges included).
const GRID: (usize, usize) = (33, 25);

/// Random points per case for the ray round trip and the Jacobians.
const N_RANDOM_POINTS: usize = 60;

/// Random directions stay within this fraction of the widest corner angle, so they are in
/// the valid region (which contains the whole image) for every model.
const FIELD_FRACTION: f64 = 0.98;

struct Case {
    name: &'static str,
    lens: Lens,
    width: usize,
    height: usize,
}

fn case(
    name: &'static str,
    kind: LensModelKind,
    params: &[f64],
    width: usize,
    height: usize,
) -> Case {
    Case {
        name,
        lens: Lens::new(kind, params.to_vec()).unwrap_or_else(|e| panic!("{name}: {e}")),
        width,
        height,
    }
}

fn cases() -> Vec<Case> {
    use LensModelKind::*;
    vec![
        case(
            "pinhole_mono",
            Pinhole,
            &[1800.0, 1801.5, 958.2, 542.7],
            1920,
            1080,
        ),
        case(
            "pinhole_f20000",
            Pinhole,
            &[20000.0, 20000.0, 2047.5, 1499.5],
            4096,
            3000,
        ),
        case(
            "pinhole_f50",
            Pinhole,
            &[50.0, 50.5, 319.5, 239.5],
            640,
            480,
        ),
        case(
            "opencv4_warp",
            OpenCv4,
            &[1500.0, 1500.0, 1023.5, 767.5, -0.08, 0.03, 0.0001, 0.0002],
            2048,
            1536,
        ),
        case(
            "opencv4_barrel",
            OpenCv4,
            &[900.0, 901.0, 1023.5, 767.5, -0.28, 0.07, 0.0005, -0.0004],
            2048,
            1536,
        ),
        case(
            "opencv4_f50",
            OpenCv4,
            &[50.0, 50.0, 79.5, 59.5, -0.05, 0.002, 0.001, -0.001],
            160,
            120,
        ),
        case(
            "opencv5_f20000",
            OpenCv5,
            &[
                20000.0, 20001.0, 2047.5, 1499.5, -0.3, 2.0, 0.0002, -0.0001, -5.0,
            ],
            4096,
            3000,
        ),
        case(
            "opencv5_mono",
            OpenCv5,
            &[
                1300.0, 1300.5, 1031.4, 762.8, -0.2, 0.05, 0.0004, -0.0003, -0.004,
            ],
            2048,
            1536,
        ),
        case(
            "opencv5_f50",
            OpenCv5,
            &[50.0, 50.5, 79.5, 59.5, -0.05, 0.002, 0.001, -0.001, 0.0001],
            160,
            120,
        ),
        case(
            "opencv8_mono_34pct",
            OpenCv8,
            &[
                1300.0, 1300.5, 1031.4, 762.8, -0.25, 0.08, 0.0004, -0.0003, -0.008, 0.05, 0.005,
                0.0005,
            ],
            2048,
            1536,
        ),
        case(
            "opencv8_huge_59pct",
            OpenCv8,
            &[
                1000.0, 1000.0, 1020.0, 770.0, 0.25, 0.01, 0.001, -0.0008, 0.0, 0.7, 0.03, 0.0,
            ],
            2048,
            1536,
        ),
        case(
            "opencv8_f50",
            OpenCv8,
            &[
                50.0, 50.0, 79.5, 59.5, 0.2, 0.01, 0.001, 0.0005, 0.0, 0.5, 0.02, 0.0,
            ],
            160,
            120,
        ),
        case(
            "opencv12_mono",
            OpenCv12,
            &[
                1300.0, 1300.5, 1031.4, 762.8, -0.25, 0.08, 0.0004, -0.0003, -0.008, 0.05, 0.005,
                0.0005, 0.001, -0.0005, 0.0008, 0.0002,
            ],
            2048,
            1536,
        ),
        case(
            "opencv12_huge_prism",
            OpenCv12,
            &[
                1000.0, 1000.0, 1020.0, 770.0, 0.25, 0.01, 0.001, -0.0008, 0.0, 0.7, 0.03, 0.0,
                0.002, -0.0003, 0.001, 0.0001,
            ],
            2048,
            1536,
        ),
        case(
            "opencv12_f20000",
            OpenCv12,
            &[
                20000.0, 20000.0, 2047.5, 1499.5, -0.1, 0.05, 0.0001, 0.0001, 0.01, 0.0, 0.0, 0.0,
                0.001, 0.0005, -0.001, 0.0002,
            ],
            4096,
            3000,
        ),
        case(
            "stereographic_fisheye150",
            Stereographic,
            &[620.0, 620.0, 961.5, 598.5],
            1920,
            1200,
        ),
        case(
            "stereographic_f50",
            Stereographic,
            &[50.0, 50.2, 99.5, 79.5],
            200,
            160,
        ),
        case(
            "stereographic_f20000",
            Stereographic,
            &[20000.0, 20000.0, 2047.5, 1499.5],
            4096,
            3000,
        ),
        case(
            "kb4_fisheye_corners_past_90deg",
            Kb4,
            &[600.0, 600.5, 961.5, 598.5, 0.02, -0.005, 0.001, -0.0001],
            1920,
            1200,
        ),
        case(
            "kb4_stereo_like",
            Kb4,
            &[
                620.0,
                620.0,
                961.5,
                598.5,
                1.0 / 12.0,
                1.0 / 120.0,
                17.0 / 20160.0,
                31.0 / 362880.0,
            ],
            1920,
            1200,
        ),
        case(
            "kb4_f50",
            Kb4,
            &[50.0, 50.0, 99.5, 79.5, -0.01, 0.002, 0.0, 0.0],
            200,
            160,
        ),
        case(
            "kb4_f20000",
            Kb4,
            &[20000.0, 20000.0, 2047.5, 1499.5, 0.1, -0.02, 0.0, 0.0],
            4096,
            3000,
        ),
    ]
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dot: f64 = (0..3).map(|i| a[i] * b[i]).sum();
    let c = [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ];
    norm(c).atan2(dot)
}

fn grid(width: usize, height: usize) -> impl Iterator<Item = [f64; 2]> {
    let (nu, nv) = GRID;
    (0..nv).flat_map(move |j| {
        (0..nu).map(move |i| {
            [
                i as f64 * (width - 1) as f64 / (nu - 1) as f64,
                j as f64 * (height - 1) as f64 / (nv - 1) as f64,
            ]
        })
    })
}

/// The widest angle off the axis among the image's corners.
fn corner_angle(c: &Case) -> f64 {
    let (w, h) = ((c.width - 1) as f64, (c.height - 1) as f64);
    [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]
        .iter()
        .map(|q| {
            let ray = c
                .lens
                .unproject(*q)
                .unwrap_or_else(|| panic!("{}: corner {q:?} does not unproject", c.name));
            angle(ray, [0.0, 0.0, 1.0])
        })
        .fold(0.0, f64::max)
}

/// Seeded points inside the image's field at depths from 5 cm to 100 m, plus the optical
/// axis and points just off it.
fn test_points(c: &Case, seed: u64) -> Vec<[f64; 3]> {
    let theta_max = FIELD_FRACTION * corner_angle(c);
    let mut rng = Rng::new(seed);
    let mut pts = vec![
        [0.0, 0.0, 1.0],
        [0.0, 0.0, 3.7],
        [1e-9, -2e-9, 1.0],
        [2e-6, 1e-6, 0.5],
    ];
    for _ in 0..N_RANDOM_POINTS {
        let theta = theta_max * rng.uniform().sqrt();
        let phi = rng.range(0.0, std::f64::consts::TAU);
        let depth = (rng.range(0.05_f64.ln(), 100.0_f64.ln())).exp();
        pts.push([
            depth * theta.sin() * phi.cos(),
            depth * theta.sin() * phi.sin(),
            depth * theta.cos(),
        ]);
    }
    pts
}

fn check_pixel_roundtrip(c: &Case) {
    let mut worst = 0.0_f64;
    for q in grid(c.width, c.height) {
        let ray = c
            .lens
            .unproject(q)
            .unwrap_or_else(|| panic!("{}: unproject({q:?}) = None inside the image", c.name));
        let n = norm(ray);
        assert!(
            (n - 1.0).abs() <= UNIT_NORM_TOL,
            "{}: |unproject({q:?})| = {n} tol={UNIT_NORM_TOL:e}",
            c.name
        );
        let q2 = c
            .lens
            .project(ray)
            .unwrap_or_else(|| panic!("{}: project(unproject({q:?})) = None", c.name));
        let d = (q2[0] - q[0]).hypot(q2[1] - q[1]);
        worst = worst.max(d);
        assert!(
            d <= PIXEL_ROUNDTRIP_TOL_PX,
            "{}: q={q:?} project(unproject(q))={q2:?} |d|={d:e} px tol={PIXEL_ROUNDTRIP_TOL_PX:e}",
            c.name
        );
    }
    println!("{:32} pixel round trip worst {worst:.2e} px", c.name);
}

fn check_ray_roundtrip(c: &Case, pts: &[[f64; 3]]) {
    let mut worst = 0.0_f64;
    for p in pts {
        let q = c
            .lens
            .project(*p)
            .unwrap_or_else(|| panic!("{}: project({p:?}) = None inside the field", c.name));
        let ray = c
            .lens
            .unproject(q)
            .unwrap_or_else(|| panic!("{}: unproject(project({p:?})) = None", c.name));
        let d = angle(ray, *p);
        worst = worst.max(d);
        assert!(
            d <= RAY_ROUNDTRIP_TOL_RAD,
            "{}: p={p:?} q={q:?} ray={ray:?} angle={d:e} rad tol={RAY_ROUNDTRIP_TOL_RAD:e}",
            c.name
        );
    }
    println!("{:32} ray round trip worst {worst:.2e} rad", c.name);
}

/// Richardson-extrapolated central difference of `f` along one coordinate.
fn richardson(f: &dyn Fn(f64) -> [f64; 2], h: f64) -> [f64; 2] {
    let d = |h: f64| {
        let (a, b) = (f(h), f(-h));
        [(a[0] - b[0]) / (2.0 * h), (a[1] - b[1]) / (2.0 * h)]
    };
    let (d1, d2) = (d(h), d(0.5 * h));
    [(4.0 * d2[0] - d1[0]) / 3.0, (4.0 * d2[1] - d1[1]) / 3.0]
}

fn assert_close(what: &str, analytic: f64, numeric: f64, q_scale: f64, h: f64) {
    let floor = JAC_ROUNDOFF_FACTOR * f64::EPSILON * (q_scale + 1.0) / h;
    let tol = JAC_REL_TOL * analytic.abs().max(numeric.abs()) + floor;
    let d = (analytic - numeric).abs();
    assert!(
        analytic.is_finite() && d <= tol,
        "{what}: analytic={analytic:e} numeric={numeric:e} |d|={d:e} tol={tol:e}"
    );
}

fn check_jacobians(c: &Case, pts: &[[f64; 3]]) {
    let lens = &c.lens;
    let np = lens.kind.num_params();
    for p in pts {
        let pr = lens
            .project_jac(*p)
            .unwrap_or_else(|| panic!("{}: project_jac({p:?}) = None", c.name));
        let q_scale = pr.q[0].abs().max(pr.q[1].abs());
        let hp = JAC_STEP_REL * norm(*p);
        for k in 0..3 {
            let f = |h: f64| {
                let mut pp = *p;
                pp[k] += h;
                lens.project(pp).unwrap_or([f64::NAN; 2])
            };
            let num = richardson(&f, hp);
            for row in 0..2 {
                let what = format!("{}: dq{row}/dp{k} at p={p:?}", c.name);
                assert_close(&what, pr.dq_dp[row][k], num[row], q_scale, hp);
            }
        }
        let fx = lens.params[0].abs();
        for j in 0..np {
            // Focal and principal point scale with the focal; distortion coefficients are
            // O(1) or smaller.
            let scale = if j < 4 {
                fx
            } else {
                lens.params[j].abs().max(1e-2)
            };
            let hj = JAC_STEP_REL * scale;
            let f = |h: f64| {
                let mut l = lens.clone();
                l.params[j] += h;
                l.project(*p).unwrap_or([f64::NAN; 2])
            };
            let num = richardson(&f, hj);
            for row in 0..2 {
                let what = format!(
                    "{}: dq{row}/d{} at p={p:?}",
                    c.name,
                    lens.kind.param_names()[j]
                );
                assert_close(&what, pr.dq_dparams[row][j], num[row], q_scale, hj);
            }
        }
        for row in 0..2 {
            for j in np..MAX_PARAMS {
                assert_eq!(
                    pr.dq_dparams[row][j], 0.0,
                    "{}: unused column {j} must stay zero",
                    c.name
                );
            }
        }
    }
}

fn check_bad_input(c: &Case) {
    let lens = &c.lens;
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        for k in 0..3 {
            let mut p = [0.1, -0.2, 1.0];
            p[k] = bad;
            assert!(lens.project_jac(p).is_none(), "{}: project({p:?})", c.name);
        }
        for k in 0..2 {
            let mut q = [10.0, 20.0];
            q[k] = bad;
            assert!(lens.unproject(q).is_none(), "{}: unproject({q:?})", c.name);
        }
    }
    assert!(lens.project([0.0; 3]).is_none(), "{}: origin", c.name);
    // The backward axis has no image in any model.
    assert!(
        lens.project([0.0, 0.0, -1.0]).is_none(),
        "{}: -z axis",
        c.name
    );
    if lens.kind.is_wide() {
        // Wide models accept points behind the image plane exactly while θ is valid.
        let valid = lens.valid_angle_rad();
        for theta_deg in [90.0_f64, 100.0, 135.0, 170.0] {
            let th = theta_deg.to_radians();
            let p = [th.sin(), 0.0, th.cos()];
            let got = lens.project(p).is_some();
            assert_eq!(
                got,
                th < valid,
                "{}: θ={theta_deg}° valid up to {:.3}°: project gave {got}",
                c.name,
                valid.to_degrees()
            );
        }
    } else {
        for p in [[1.0, 0.0, -1.0], [0.3, 0.2, 0.0], [0.0, 0.0, -0.0]] {
            assert!(lens.project(p).is_none(), "{}: behind camera {p:?}", c.name);
        }
    }
    // On the axis the Jacobians have no NaN.
    for z in [1e-3, 1.0, 1e4] {
        let pr = lens
            .project_jac([0.0, 0.0, z])
            .unwrap_or_else(|| panic!("{}: axis z={z}", c.name));
        let all = pr
            .dq_dp
            .iter()
            .flatten()
            .chain(pr.dq_dparams.iter().flatten());
        assert!(
            all.clone().all(|v| v.is_finite()),
            "{}: axis z={z}: {pr:?}",
            c.name
        );
    }
    // A lens whose public params were resized wrongly fails softly.
    let mut broken = lens.clone();
    broken.params.pop();
    assert!(
        broken.project([0.1, 0.1, 1.0]).is_none(),
        "{}: short params",
        c.name
    );
    assert!(
        broken.unproject([1.0, 1.0]).is_none(),
        "{}: short params",
        c.name
    );
}

/// `project`, `project_memo` and `project_jac_memo` (one memo reused over all points, in
/// an order that visits far points first and near ones later) give exactly the pixel and
/// the validity of `project_jac`, also for points past the valid region and behind the
/// camera. Exact equality: the projection-only path uses the same expressions.
fn check_projection_paths(c: &Case, pts: &[[f64; 3]]) {
    let mut all: Vec<[f64; 3]> = pts.to_vec();
    // Points well outside the image (and the valid region of the folding models).
    for k in 0..40 {
        let a = 0.25 * k as f64;
        all.push([a * (k as f64).cos(), a * (k as f64).sin(), 1.0]);
        all.push([a, -0.5 * a, -1.0]);
    }
    all.reverse();
    let mut memo = ValidMemo::default();
    let mut memo_jac = ValidMemo::default();
    for p in &all {
        let want = c.lens.project_jac(*p).map(|pr| pr.q);
        let plain = c.lens.project(*p);
        let memo_q = c.lens.project_memo(*p, &mut memo);
        let memo_jac_q = c.lens.project_jac_memo(*p, &mut memo_jac).map(|pr| pr.q);
        for (what, got) in [
            ("project", plain),
            ("project_memo", memo_q),
            ("project_jac_memo", memo_jac_q),
        ] {
            assert!(
                got == want,
                "{}: {what} at {p:?}: got {got:?} want (project_jac) {want:?} (tolerance: exact)",
                c.name
            );
        }
    }
}

/// The generic conformance suite for one lens and image size.
fn conformance(c: &Case, seed: u64) {
    check_pixel_roundtrip(c);
    let pts = test_points(c, seed);
    check_ray_roundtrip(c, &pts);
    check_jacobians(c, &pts);
    check_projection_paths(c, &pts);
    check_bad_input(c);
}

#[test]
fn every_model_passes_conformance() {
    let all = cases();
    for kind in LensModelKind::ALL {
        let n = all.iter().filter(|c| c.lens.kind == kind).count();
        assert!(n >= 3, "{}: only {n} parameter sets", kind.mrcal_name());
    }
    for (i, c) in all.iter().enumerate() {
        conformance(c, 1000 + i as u64);
    }
}

/// Prints the cost of `project_jac` and `unproject` per model (nothing asserted).
/// `cargo test -p parallax-calib --test lens_conformance -- --ignored --nocapture timing`
#[test]
#[ignore]
fn timing() {
    for c in cases() {
        let pts = test_points(&c, 7);
        let reps = 2000;
        let t0 = std::time::Instant::now();
        let mut acc = 0.0;
        for _ in 0..reps {
            for p in &pts {
                if let Some(pr) = c.lens.project_jac(std::hint::black_box(*p)) {
                    acc += pr.q[0] + pr.dq_dparams[0][4];
                }
            }
        }
        let ns_proj = t0.elapsed().as_nanos() as f64 / (reps * pts.len()) as f64;
        let qs: Vec<_> = grid(c.width, c.height).collect();
        let t0 = std::time::Instant::now();
        for _ in 0..reps / 10 {
            for q in &qs {
                if let Some(r) = c.lens.unproject(std::hint::black_box(*q)) {
                    acc += r[2];
                }
            }
        }
        let ns_unproj = t0.elapsed().as_nanos() as f64 / (reps / 10 * qs.len()) as f64;
        println!(
            "{:32} project_jac {ns_proj:7.1} ns  unproject {ns_unproj:7.1} ns  ({acc:.0})",
            c.name
        );
    }
}
