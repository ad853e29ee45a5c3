//! The splined stereographic model against mrcal on the stored vectors in
//! `tests/data/splined_vectors.json` (written by `tools/splined_vectors.py` with
//! `mrcal.project(..., get_gradients=True)`), plus central differences of our own Jacobians
//! and the unprojection round trip. mrcal is not needed here.

// Index loops mirror the per-coordinate comparisons (pixel rows, Jacobian columns).
#![allow(clippy::needless_range_loop)]

use parallax_calib::{Lens, LensModelKind, SplinedConfig};
use serde::Deserialize;

/// mrcal evaluates the same closed-form expressions in f64; only rounding separates us
/// (the brief asks for 1e-9 relative). Relative to the row's largest entry (and at least 1),
/// so a tiny entry next to large ones is compared at the row's scale.
const REL_TOL: f64 = 1e-9;

/// mrcal's splined unprojection is a numerical solve (its own tolerance); ours is Newton to
/// 1e-13 in u. Measured differences ≤ 3.6e-11 rad; 1e-9 rad.
const UNPROJECT_MRCAL_TOL_RAD: f64 = 1e-9;

/// Our unprojection inverts our projection to [`parallax_calib::lens::splined::UNPROJECT_TOL_U`]
/// in u (focal units); an angle that small (×10 for the stereographic map's slope) is far
/// below any pixel.
const ROUND_TRIP_TOL_RAD: f64 = 1e-11;

/// Outside the knots only the pixel is checked: 1e-13 in u times f ≤ 1000 px, with margin.
const ROUND_TRIP_PX: f64 = 1e-8;

/// Central differences with steps ~1e-6 of the variable's scale: truncation ~h², rounding
/// ~ε/h — 1e-6 relative is tight enough to catch any missing term (those are O(1)).
const FD_REL_TOL: f64 = 1e-6;

#[derive(Deserialize)]
struct Vectors {
    format: String,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct CaseConfig {
    order: u16,
    #[serde(rename = "Nx")]
    nx: u16,
    #[serde(rename = "Ny")]
    ny: u16,
    fov_x_deg: u16,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    lensmodel: String,
    config: CaseConfig,
    knots_x: Vec<f64>,
    knots_y: Vec<f64>,
    intrinsics: Vec<f64>,
    points: Vec<[f64; 3]>,
    pixels: Vec<[f64; 2]>,
    dq_dp: Vec<[[f64; 3]; 2]>,
    /// Per point: `[index, dqx, dqy]` for every column mrcal left non-zero.
    dq_dintrinsics: Vec<Vec<(usize, f64, f64)>>,
    unproject_pixels: Vec<[f64; 2]>,
    unproject_rays: Vec<[f64; 3]>,
}

fn load() -> Vectors {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/splined_vectors.json"
    );
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let v: Vectors = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(v.format, "parallax-splined-vectors");
    v
}

fn lens_of(c: &Case) -> Lens {
    let kind = LensModelKind::from_name(&c.lensmodel).unwrap_or_else(|e| panic!("{}: {e}", c.name));
    Lens::new(kind, c.intrinsics.clone()).unwrap_or_else(|e| panic!("{}: {e}", c.name))
}

/// Asserts and returns the relative difference `|d| / max(scale, 1)`.
fn close(what: &str, ours: f64, reference: f64, scale: f64) -> f64 {
    let tol = REL_TOL * scale.max(1.0);
    let d = (ours - reference).abs();
    assert!(
        d <= tol,
        "{what}: ours={ours} mrcal={reference} |d|={d:e} tol={tol:e}"
    );
    d / scale.max(1.0)
}

fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dot: f64 = (0..3).map(|i| a[i] * b[i]).sum();
    let cross = [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ];
    let cn = (cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2]).sqrt();
    cn.atan2(dot)
}

#[test]
fn names_and_knots_match_mrcal() {
    for c in load().cases {
        let lens = lens_of(&c);
        let cfg = lens.kind.splined().expect("splined");
        assert_eq!(
            cfg,
            SplinedConfig::new(c.config.order, c.config.nx, c.config.ny, c.config.fov_x_deg)
                .unwrap()
        );
        assert_eq!(
            lens.kind.mrcal_name(),
            c.lensmodel,
            "{}: name round trip",
            c.name
        );
        assert_eq!(lens.kind.num_params(), c.intrinsics.len(), "{}", c.name);
        let (kx, ky) = cfg.knots();
        for (ours, theirs) in kx.iter().chain(&ky).zip(c.knots_x.iter().chain(&c.knots_y)) {
            close(&format!("{} knot", c.name), *ours, *theirs, theirs.abs());
        }
    }
}

#[test]
fn projection_and_jacobians_match_mrcal() {
    let (mut worst, mut worst_dp, mut worst_di) = (0.0f64, 0.0f64, 0.0f64);
    for c in load().cases {
        let lens = lens_of(&c);
        for (k, p) in c.points.iter().enumerate() {
            let what = format!("{} point {k} {p:?}", c.name);
            let (pr, cols) = lens
                .project_jac_sparse(*p)
                .unwrap_or_else(|| panic!("{what}: no projection"));
            let q_plain = lens.project(*p).expect("project");
            for r in 0..2 {
                let qs = c.pixels[k][r].abs();
                close(&format!("{what} q[{r}]"), pr.q[r], c.pixels[k][r], qs);
                assert_eq!(pr.q[r], q_plain[r], "{what}: project vs project_jac");
                worst = worst.max((pr.q[r] - c.pixels[k][r]).abs() / qs.max(1.0));
                let row_scale = c.dq_dp[k][r].iter().fold(0.0f64, |m, v| m.max(v.abs()));
                for a in 0..3 {
                    worst_dp = worst_dp.max(close(
                        &format!("{what} dq{r}/dp{a}"),
                        pr.dq_dp[r][a],
                        c.dq_dp[k][r][a],
                        row_scale,
                    ));
                }
            }
            let theirs = &c.dq_dintrinsics[k];
            let scale = theirs
                .iter()
                .fold(0.0f64, |m, &(_, a, b)| m.max(a.abs()).max(b.abs()));
            for &(i, gx, gy) in theirs {
                let ours = cols
                    .iter()
                    .find(|(j, _)| *j == i)
                    .unwrap_or_else(|| panic!("{what}: mrcal has column {i}, we do not"));
                worst_di = worst_di.max(close(&format!("{what} dqx/di{i}"), ours.1[0], gx, scale));
                worst_di = worst_di.max(close(&format!("{what} dqy/di{i}"), ours.1[1], gy, scale));
            }
            for (j, g) in &cols {
                if !theirs.iter().any(|&(i, _, _)| i == *j) {
                    // mrcal's gradient is zero there (a basis weight that vanishes exactly).
                    close(&format!("{what} dq/di{j} (mrcal 0)"), g[0], 0.0, scale);
                    close(&format!("{what} dq/di{j} (mrcal 0)"), g[1], 0.0, scale);
                }
            }
        }
    }
    eprintln!(
        "worst relative difference vs mrcal: q {worst:e}, dq/dp {worst_dp:e}, dq/dintrinsics {worst_di:e}"
    );
}

#[test]
fn unprojection_matches_mrcal_and_round_trips() {
    let (mut worst_mrcal, mut worst_trip) = (0.0f64, 0.0f64);
    for c in load().cases {
        let lens = lens_of(&c);
        for (k, (q, ray)) in c.unproject_pixels.iter().zip(&c.unproject_rays).enumerate() {
            let ours = lens
                .unproject(*q)
                .unwrap_or_else(|| panic!("{} pixel {k}: no unprojection", c.name));
            let a = angle(ours, *ray);
            worst_mrcal = worst_mrcal.max(a);
            assert!(
                a <= UNPROJECT_MRCAL_TOL_RAD,
                "{} pixel {k}: ours={ours:?} mrcal={ray:?} angle={a:e} tol={UNPROJECT_MRCAL_TOL_RAD:e}",
                c.name
            );
        }
        for (k, p) in c.points.iter().enumerate() {
            let q = lens.project(*p).expect("project");
            let cfg = lens.kind.splined().unwrap();
            let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let d = n + p[2];
            let inside = cfg.in_domain([2.0 * p[0] / d, 2.0 * p[1] / d]);
            let Some(ray) = lens.unproject(q) else {
                assert!(
                    !inside,
                    "{} point {k}: no unprojection inside the knots",
                    c.name
                );
                continue;
            };
            if !inside {
                // Past the knots the extrapolated patch may fold (mrcal's docs say so), so
                // the ray found need not be the one projected; it must still hit the pixel.
                let back = lens.project(ray).expect("reproject");
                let e = (back[0] - q[0]).hypot(back[1] - q[1]);
                assert!(
                    e <= ROUND_TRIP_PX,
                    "{} point {k}: outside the knots, reprojection error {e:e} px tol={ROUND_TRIP_PX:e}",
                    c.name
                );
                continue;
            }
            let a = angle(ray, *p);
            worst_trip = worst_trip.max(a);
            assert!(
                a <= ROUND_TRIP_TOL_RAD,
                "{} point {k}: round trip angle={a:e} tol={ROUND_TRIP_TOL_RAD:e}",
                c.name
            );
        }
    }
    eprintln!(
        "unprojection: worst angle vs mrcal {worst_mrcal:e} rad, round trip {worst_trip:e} rad"
    );
}

#[test]
fn jacobians_match_central_differences() {
    for c in load().cases {
        let lens = lens_of(&c);
        for (k, p) in c.points.iter().enumerate().step_by(3) {
            let what = format!("{} point {k}", c.name);
            let (pr, cols) = lens.project_jac_sparse(*p).unwrap();
            let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            for a in 0..3 {
                let h = 1e-6 * n;
                let (mut pp, mut pm) = (*p, *p);
                pp[a] += h;
                pm[a] -= h;
                let (qp, qm) = (lens.project(pp).unwrap(), lens.project(pm).unwrap());
                for r in 0..2 {
                    let fd = (qp[r] - qm[r]) / (2.0 * h);
                    let an = pr.dq_dp[r][a];
                    let tol = FD_REL_TOL * (1.0 + an.abs().max(fd.abs()));
                    assert!(
                        (fd - an).abs() <= tol,
                        "{what} dq{r}/dp{a}: analytic={an} numeric={fd} |d|={:e} tol={tol:e}",
                        (fd - an).abs()
                    );
                }
            }
            for (i, g) in &cols {
                // q is linear in every intrinsic: a large step is exact and keeps the
                // rounding (ε·|q|/h) small.
                let h = 1e-2;
                let (mut lp, mut lm) = (lens.clone(), lens.clone());
                lp.params[*i] += h;
                lm.params[*i] -= h;
                let (qp, qm) = (lp.project(*p).unwrap(), lm.project(*p).unwrap());
                for r in 0..2 {
                    let fd = (qp[r] - qm[r]) / (2.0 * h);
                    let tol = FD_REL_TOL * (1.0 + g[r].abs().max(fd.abs()));
                    assert!(
                        (fd - g[r]).abs() <= tol,
                        "{what} dq{r}/di{i}: analytic={} numeric={fd} tol={tol:e}",
                        g[r]
                    );
                }
            }
        }
    }
}

#[test]
fn bad_configurations_are_refused_with_the_reason() {
    for (name, want) in [
        (
            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=4_Nx=16_Ny=12_fov_x_deg=120",
            "order",
        ),
        (
            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=3_Ny=12_fov_x_deg=120",
            "knots",
        ),
        (
            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=0",
            "fov_x_deg",
        ),
        (
            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12",
            "_fov_x_deg=",
        ),
        ("LENSMODEL_SPLINED_STEREOGRAPHIC", "_order="),
        (
            "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120_x=1",
            "unexpected",
        ),
    ] {
        let e = LensModelKind::from_name(name).expect_err(name).to_string();
        assert!(
            e.contains(want),
            "{name}: error `{e}` should mention `{want}`"
        );
    }
    let k = LensModelKind::from_name("splined_stereographic_order=3_Nx=16_Ny=12_fov_x_deg=120")
        .expect("family prefix is case-insensitive, like the other models");
    assert_eq!(
        k.mrcal_name(),
        "LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=120"
    );
}
