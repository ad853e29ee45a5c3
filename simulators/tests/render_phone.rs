//! RGB-D phone stream: depth noise follows σ = a + b·z², flying pixels at depth edges are removed
//! with confidence 0, the trajectory is smooth, files have the promised sizes.

use parallax_sim::phone::{
    render_frame, trajectory, write_phone, PhoneOptions, DEPTH_NOISE_BASE_M,
    DEPTH_NOISE_QUAD_PER_M, FLYING_PIXEL_REL,
};
use parallax_sim::render::{RayMap, Scene};
use parallax_sim::session::files::read_png;

/// Sample σ of ~10⁴ residuals per bin is within a few % of the truth; the bin spans a range of
/// z so the model σ varies across it: 15 %.
const SIGMA_REL_TOL: f64 = 0.15;
/// Hand shake is ≤ 6 mm per axis at ≤ 2.1 Hz: second differences at 30 fps are bounded by
/// 6 mm·(2π·2.1/30)²·√3 ≈ 2 mm (the walk adds far less); a discontinuity would be centimetres.
const MAX_ACCEL_STEP_M: f64 = 2.5e-3;

fn small_opts() -> PhoneOptions {
    let mut o = PhoneOptions::default();
    let s = 160.0 / 640.0;
    o.rgb_width = 160;
    o.rgb_height = 120;
    o.rgb_lens.params = o
        .rgb_lens
        .params
        .iter()
        .enumerate()
        .map(|(i, &p)| if i < 2 { p * s } else { (p + 0.5) * s - 0.5 })
        .collect();
    o.frames = 6;
    o
}

#[test]
fn depth_noise_edges_and_confidence() {
    let o = small_opts();
    let scene = Scene::room(o.seed, false);
    let rgb_rays = RayMap::new(&o.rgb_lens, o.rgb_width, o.rgb_height, true);
    let depth_rays = RayMap::new(&o.depth_lens(), o.depth_width, o.depth_height, true);
    let (mut bins, mut n_flying) = (vec![(0.0f64, 0.0f64, 0usize); 2], 0);
    for i in 0..3 {
        let f = render_frame(&o, &scene, &rgb_rays, &depth_rays, i);
        assert_eq!((f.depth_m.width, f.depth_m.height), (256, 192));
        let (w, h) = (f.depth_m.width, f.depth_m.height);
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let z = f.depth_truth_m.get(x, y, 0) as f64;
                let span = [(x - 1, y), (x + 1, y), (x, y - 1), (x, y + 1)]
                    .iter()
                    .map(|&(a, b)| (f.depth_truth_m.get(a, b, 0) as f64 - z).abs())
                    .fold(0.0, f64::max);
                let d = f.depth_m.get(x, y, 0) as f64;
                if span > FLYING_PIXEL_REL * z {
                    assert!(
                        d == 0.0 && f.confidence.get(x, y, 0) == 0,
                        "flying pixel kept at ({x},{y})"
                    );
                    n_flying += 1;
                    continue;
                }
                if d == 0.0 {
                    continue;
                }
                let k = if z < 2.2 {
                    0
                } else if z > 2.8 && z < 3.6 {
                    1
                } else {
                    continue;
                };
                let sigma = DEPTH_NOISE_BASE_M + DEPTH_NOISE_QUAD_PER_M * z * z;
                bins[k].0 += ((d - z) / sigma).powi(2);
                bins[k].2 += 1;
                bins[k].1 += (d - z).powi(2);
            }
        }
    }
    assert!(n_flying > 50, "no depth edges in view? ({n_flying})");
    for (k, (normalised, _, n)) in bins.iter().enumerate() {
        assert!(*n > 2000, "bin {k}: only {n} samples");
        let ratio = (normalised / *n as f64).sqrt();
        assert!(
            (ratio - 1.0).abs() < SIGMA_REL_TOL,
            "bin {k}: σ_measured/σ_model = {ratio}, tol {SIGMA_REL_TOL}"
        );
    }
    // Noise grows with depth: the far bin's absolute σ is larger.
    let s0 = (bins[0].1 / bins[0].2 as f64).sqrt();
    let s1 = (bins[1].1 / bins[1].2 as f64).sqrt();
    assert!(s1 > 1.5 * s0, "σ(near)={s0} σ(far)={s1}");
}

#[test]
fn trajectory_is_smooth_and_files_are_written() {
    let o = small_opts();
    let p: Vec<_> = (0..90).map(|i| trajectory(&o, i).translation()).collect();
    for i in 1..p.len() - 1 {
        let a = (p[i + 1] - 2.0 * p[i] + p[i - 1]).length();
        assert!(
            a < MAX_ACCEL_STEP_M,
            "frame {i}: |Δ²p| = {a} m, tol {MAX_ACCEL_STEP_M}"
        );
    }
    let dir = std::env::temp_dir().join(format!("parallax-render-phone-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(write_phone(&o, &dir).unwrap(), 6);
    let (w, h, ch, _) = read_png(&dir.join("depth/000003.png")).unwrap();
    assert_eq!((w, h, ch), (256, 192, 1));
    let (w, h, ch, _) = read_png(&dir.join("rgb/000003.png")).unwrap();
    assert_eq!((w, h, ch), (160, 120, 3));
    let (_, _, _, conf) = read_png(&dir.join("confidence/000003.png")).unwrap();
    assert!(conf.iter().all(|&c| c <= 2) && conf.contains(&2));
    let pj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("phone.json")).unwrap()).unwrap();
    assert_eq!(pj["frames"].as_array().unwrap().len(), 6);
    assert_eq!(pj["depth_intrinsics"]["w"], 256);
    let _ = std::fs::remove_dir_all(&dir);
}
