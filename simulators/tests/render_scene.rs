//! Scene renders: depth maps agree with an independent analytic ray caster, masks mark exactly
//! the removable object, clean renders only remove things, and the nerfstudio-style dataset's
//! conventions (OPENCV intrinsics with nerfstudio's +0.5, OpenGL camera-to-world) put the
//! removable object where its mask is.

use glam::DVec3;
use parallax_calib::{Lens, LensModelKind};
use parallax_core::Rt;
use parallax_sim::render::scene::{Role, Shape};
use parallax_sim::render::{RayMap, Scene};
use parallax_sim::session::files::read_png;
use parallax_sim::session::scene::look_at;
use parallax_sim::session::scene::{write_scene, SceneCamera, SimSceneOptions};

/// Depth is stored as f32 metres: 3 m has a 2.4e-7 m ulp; the two casters differ only in
/// rounding of the same formulas.
const DEPTH_TOL_M: f64 = 1e-5;

/// The test's own ray caster: nearest t over all objects (roles filtered by `keep`).
fn cast(scene: &Scene, o: DVec3, d: DVec3, keep: impl Fn(Role) -> bool) -> Option<(f64, usize)> {
    let mut best: Option<(f64, usize)> = None;
    for (i, obj) in scene.objects.iter().enumerate() {
        if !keep(obj.role) {
            continue;
        }
        let t = match obj.shape {
            Shape::Plane { point, normal } => {
                let n = DVec3::from(normal);
                let t = n.dot(DVec3::from(point) - o) / n.dot(d);
                (t > 0.0).then_some(t)
            }
            Shape::Sphere { centre, radius } => {
                // |o + t d − c|² = r²  →  t² + 2 b t + c = 0
                let oc = o - DVec3::from(centre);
                let (b, c) = (oc.dot(d), oc.dot(oc) - radius * radius);
                let disc = b * b - c;
                (disc >= 0.0)
                    .then(|| [-b - disc.sqrt(), -b + disc.sqrt()])
                    .and_then(|r| r.into_iter().find(|&t| t > 0.0))
            }
            Shape::Box { min, max } => {
                // Smallest positive t whose point lies on a face inside the box.
                let mut tbest: Option<f64> = None;
                for k in 0..3 {
                    for face in [min[k], max[k]] {
                        let t = (face - o[k]) / d[k];
                        if !(t > 0.0) {
                            continue;
                        }
                        let p = o + t * d;
                        let inside = (0..3)
                            .filter(|&j| j != k)
                            .all(|j| p[j] >= min[j] - 1e-12 && p[j] <= max[j] + 1e-12);
                        if inside && tbest.is_none_or(|b| t < b) {
                            tbest = Some(t);
                        }
                    }
                }
                tbest
            }
        };
        if let Some(t) = t {
            if best.is_none_or(|b| t < b.0) {
                best = Some((t, i));
            }
        }
    }
    best
}

fn test_lens(w: u32, h: u32) -> Lens {
    let f = 0.9 * w as f64;
    Lens::new(
        LensModelKind::OpenCv4,
        vec![
            f,
            f * 1.01,
            0.5 * (w as f64 - 1.0) + 1.3,
            0.5 * (h as f64 - 1.0) - 0.7,
            -0.08,
            0.02,
            1e-3,
            -5e-4,
        ],
    )
    .unwrap()
}

#[test]
fn depth_and_masks_match_independent_ray_casting() {
    let (w, h) = (96, 72);
    let lens = test_lens(w, h);
    let rays = RayMap::new(&lens, w, h, true);
    let scene = Scene::room(3, true).at(0.6);
    for (pos, target) in [
        (DVec3::new(0.3, -1.9, 1.3), DVec3::new(0.0, 0.45, 0.4)),
        (DVec3::new(-2.0, -1.0, 0.8), DVec3::new(0.0, 0.5, 0.3)),
    ] {
        let world_from_cam = look_at(pos, target);
        let f = scene.render(&rays, &world_from_cam, 1);
        let rot = world_from_cam.rotation();
        let (mut n, mut n_obj, mut n_dyn) = (0, 0, 0);
        for y in (0..h).step_by(3) {
            for x in (0..w).step_by(3) {
                let d_cam = DVec3::from(lens.unproject([x as f64, y as f64]).unwrap());
                let d = rot * d_cam;
                let (t, i) = cast(&scene, pos, d, |_| true).expect("the room is closed");
                let want = t * d_cam.z;
                let got = f.depth_m.get(x, y, 0) as f64;
                assert!(
                    (got - want).abs() <= DEPTH_TOL_M * want.max(1.0),
                    "pixel ({x},{y}): depth ours={got} ref={want} |d|={:e} tol={DEPTH_TOL_M:e}",
                    (got - want).abs()
                );
                let role = scene.objects[i].role;
                assert_eq!(
                    f.object_mask.get(x, y, 0) == 255,
                    role == Role::Removable,
                    "mask at ({x},{y})"
                );
                assert_eq!(
                    f.dynamic_mask.get(x, y, 0) == 255,
                    role == Role::Dynamic,
                    "dynamic mask at ({x},{y})"
                );
                let (tc, _) = cast(&scene, pos, d, |r| r == Role::Static).unwrap();
                let want_clean = tc * d_cam.z;
                let got_clean = f.clean_depth_m.get(x, y, 0) as f64;
                assert!(
                    (got_clean - want_clean).abs() <= DEPTH_TOL_M * want_clean.max(1.0),
                    "pixel ({x},{y}): clean depth ours={got_clean} ref={want_clean}"
                );
                assert!(
                    got_clean + DEPTH_TOL_M >= got,
                    "removal brought a surface closer at ({x},{y})"
                );
                n += 1;
                n_obj += (role == Role::Removable) as usize;
                n_dyn += (role == Role::Dynamic) as usize;
            }
        }
        assert!(
            n > 500 && n_obj > 10,
            "samples {n}, on the removable object {n_obj}"
        );
        eprintln!(
            "view from {pos:?}: {n} depth samples, {n_obj} on the crate, {n_dyn} on the ball"
        );
    }
}

#[test]
fn textures_are_not_flat_and_renders_are_reproducible() {
    let (w, h) = (64, 48);
    let rays = RayMap::new(&test_lens(w, h), w, h, true);
    let pose = look_at(DVec3::new(0.0, -1.9, 1.3), DVec3::new(0.0, 0.45, 0.4));
    let a = Scene::room(5, false).render(&rays, &pose, 2);
    let b = Scene::room(5, false).render(&rays, &pose, 2);
    assert_eq!(a.rgb.data, b.rgb.data);
    // Local texture: mean absolute difference between horizontal neighbours off the edges.
    let mut grad = 0.0;
    for y in 0..h {
        for x in 1..w {
            grad += (a.rgb.get(x, y, 1) - a.rgb.get(x - 1, y, 1)).abs() as f64;
        }
    }
    grad /= (h * (w - 1)) as f64;
    assert!(grad > 0.01, "images look flat: mean |∂x| = {grad}");
}

#[test]
fn dataset_conventions_put_the_object_under_its_mask() {
    let lens = test_lens(128, 96);
    let cams: Vec<SceneCamera> = [(0.0, 0.0), (-0.12, 0.0), (0.0, -0.12)]
        .iter()
        .enumerate()
        .map(|(i, &(tx, ty))| {
            SceneCamera::from_lens(
                &format!("cam{i}"),
                &lens,
                Rt {
                    r: [0.0; 3],
                    t: [tx, ty, 0.0],
                },
                128,
                96,
                Some(64),
            )
            .unwrap()
        })
        .collect();
    let opts = SimSceneOptions {
        cameras: cams,
        framesets: 3,
        moving_object: true,
        supersample: 1,
        test_every: 5,
        sweep_deg: 40.0,
        seed: 1,
    };
    let dir = std::env::temp_dir().join(format!("parallax-render-scene-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(write_scene(&opts, &dir).unwrap(), 9);
    let tj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("transforms.json")).unwrap())
            .unwrap();
    assert_eq!(tj["camera_model"], "OPENCV");
    assert_eq!(tj["depth_unit_scale_factor"], 0.001);
    let bx = &tj["parallax_removable_box"];
    let centre = DVec3::from(
        [0, 1, 2].map(|k| 0.5 * (bx["min"][k].as_f64().unwrap() + bx["max"][k].as_f64().unwrap())),
    );
    let frames = tj["frames"].as_array().unwrap();
    let n_test = frames
        .iter()
        .filter(|f| f["parallax_split"] == "test")
        .count();
    assert!(
        n_test >= 1 && n_test * 3 <= frames.len(),
        "test split {n_test} of {}",
        frames.len()
    );
    let [fx, fy, cx, cy] = ["fl_x", "fl_y", "cx", "cy"].map(|k| tj[k].as_f64().unwrap());
    for fr in frames {
        // OpenGL c2w → world_from_cam (flip y, z), then a pinhole projection with nerfstudio's
        // pixel convention (distortion is small at the image centre, where the crate is).
        let m: Vec<Vec<f64>> = serde_json::from_value(fr["transform_matrix"].clone()).unwrap();
        let col = |j: usize| DVec3::new(m[0][j], m[1][j], m[2][j]);
        let (x, y, z, t) = (col(0), -col(1), -col(2), col(3));
        let p = centre - t;
        let (pc_x, pc_y, pc_z) = (p.dot(x), p.dot(y), p.dot(z));
        let u_ns = fx * pc_x / pc_z + cx;
        let v_ns = fy * pc_y / pc_z + cy;
        let (u, v) = ((u_ns - 0.5).round() as u32, (v_ns - 0.5).round() as u32);
        let (mw, mh, _, mask) =
            read_png(&dir.join(fr["parallax_object_mask_path"].as_str().unwrap())).unwrap();
        assert!(
            u < mw && v < mh,
            "crate centre projects outside the image: ({u_ns}, {v_ns})"
        );
        assert_eq!(
            mask[(v * mw + u) as usize],
            255,
            "{}: mask not set at the crate's projection ({u},{v})",
            fr["file_path"]
        );
        for key in [
            "file_path",
            "depth_file_path",
            "parallax_clean_file_path",
            "parallax_clean_depth_file_path",
            "parallax_dynamic_mask_path",
        ] {
            assert!(
                dir.join(fr[key].as_str().unwrap()).exists(),
                "{key} missing"
            );
        }
        let (_, _, ch, depth) =
            read_png(&dir.join(fr["depth_file_path"].as_str().unwrap())).unwrap();
        assert_eq!(ch, 1);
        assert!(
            depth.iter().all(|&d| d > 200 && d < 8000),
            "depth (mm) outside the room"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
