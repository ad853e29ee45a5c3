//! Simulated scene datasets for reconstruction and object removal, written nerfstudio-style:
//! `DIR/transforms.json` (camera_model "OPENCV", OpenGL camera-to-world `transform_matrix`,
//! 16-bit millimetre depth) with Parallax extensions for the removable object's mask, the clean
//! (object-free) ground truth, a train/test split, camera ids and framesets.
//!
//! Intrinsics follow nerfstudio's pixel convention: the top-left pixel's centre is (0.5, 0.5),
//! so `cx = cx_parallax + 0.5` (`parallax_pixel_convention` says so in the file).

use super::files::{create_dir, write_png_u16, write_png_u8};
use super::rig::rig_cameras;
use crate::render::scene::{depth_to_mm, Scene};
use crate::render::RayMap;
use crate::SimError;
use glam::{DMat3, DQuat, DVec3};
use parallax_calib::{Lens, LensModelKind};
use parallax_core::rig::Rig;
use parallax_core::{ImageF32, Rt};
use serde_json::{json, Value};
use std::path::Path;

/// One scene camera: an OPENCV (k1 k2 p1 p2) or PINHOLE lens and its pose in the rig.
#[derive(Clone, Debug)]
pub struct SceneCamera {
    pub id: String,
    /// `[fx, fy, cx, cy, k1, k2, p1, p2]` at the output resolution (Parallax pixel convention).
    pub opencv: [f64; 8],
    pub cam_from_rig: Rt,
    pub width: u32,
    pub height: u32,
}

impl SceneCamera {
    /// The true lens the scene is rendered through (OPENCV4).
    pub fn lens(&self) -> Lens {
        Lens {
            kind: LensModelKind::OpenCv4,
            params: self.opencv.to_vec(),
        }
    }

    /// A camera from any PINHOLE or OPENCV* lens, resampled to `width` (keeps k1 k2 p1 p2 and
    /// drops higher terms: the scene is rendered through exactly the OPENCV model it writes).
    pub fn from_lens(
        id: &str,
        lens: &Lens,
        cam_from_rig: Rt,
        w: u32,
        h: u32,
        width: Option<u32>,
    ) -> Result<Self, SimError> {
        let p = &lens.params;
        let dist = match lens.kind {
            LensModelKind::Pinhole => [0.0; 4],
            LensModelKind::OpenCv4
            | LensModelKind::OpenCv5
            | LensModelKind::OpenCv8
            | LensModelKind::OpenCv12 => [p[4], p[5], p[6], p[7]],
            k => {
                return Err(SimError::invalid(
                    "lens",
                    format!(
                        "camera `{id}`: the scene writer needs a PINHOLE or OPENCV* lens, not {}",
                        k.mrcal_name()
                    ),
                ))
            }
        };
        let out_w = width.unwrap_or(w).max(2);
        let s = out_w as f64 / w as f64;
        let out_h = ((h as f64 * s).round() as u32).max(2);
        Ok(SceneCamera {
            id: id.to_string(),
            opencv: [
                p[0] * s,
                p[1] * s,
                (p[2] + 0.5) * s - 0.5,
                (p[3] + 0.5) * s - 0.5,
                dist[0],
                dist[1],
                dist[2],
                dist[3],
            ],
            cam_from_rig,
            width: out_w,
            height: out_h,
        })
    }
}

/// Options of a simulated scene dataset.
#[derive(Clone, Debug)]
pub struct SimSceneOptions {
    pub cameras: Vec<SceneCamera>,
    /// Framesets: rig poses along the path (each gives one view per camera).
    pub framesets: usize,
    pub moving_object: bool,
    /// Supersampling per axis for RGB.
    pub supersample: u32,
    /// Every `test_every`-th view (by global index) is held out for testing.
    pub test_every: usize,
    /// Sweep of the rig's path around the removable object, degrees of azimuth, centred on
    /// the view from the south (−y). Up to 360° (an orbit: the background behind the object
    /// is seen from the far side); the path comes closer where a wall would be in the way.
    pub sweep_deg: f64,
    pub seed: u64,
}

/// ~20 % held out.
pub const DEFAULT_TEST_EVERY: usize = 5;

impl SimSceneOptions {
    /// A scene dataset for a rig file's cameras (true lenses and poses), at output `width`.
    pub fn from_rig(rig: &Rig, width: Option<u32>) -> Result<Self, SimError> {
        let cams = rig_cameras(rig)?
            .iter()
            .map(|c| {
                SceneCamera::from_lens(&c.id, &c.lens, c.cam_from_rig, c.width, c.height, width)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(SimSceneOptions {
            cameras: cams,
            framesets: 5,
            moving_object: false,
            supersample: 2,
            test_every: DEFAULT_TEST_EVERY,
            sweep_deg: 40.0,
            seed: rig.sim.as_ref().map_or(0, |s| s.seed),
        })
    }
}

/// Where the rig looks: the removable crate's centre.
const LOOK_AT_M: [f64; 3] = [0.0, 0.45, 0.4];
const PATH_RADIUS_M: f64 = 2.6;
const PATH_HEIGHT_M: f64 = 1.3;
/// Inner half-extents (x, y) of [`crate::render::scene::Scene::room`]'s walls about the origin.
const ROOM_HALF_XY_M: [f64; 2] = [3.0, 2.5];
/// How far the path keeps from the walls: a wide sweep (an orbit of the object) comes closer
/// to the look-at point where the room is short instead of leaving the room. The default
/// 40° sweep is 0.35 m from the south wall, so it is unchanged.
const WALL_CLEARANCE_M: f64 = 0.35;

/// Distance from the look-at point along azimuth `az` (radians) that keeps the rig inside the
/// room: [`PATH_RADIUS_M`], or less where a wall is nearer.
fn path_radius_m(az: f64, target: DVec3) -> f64 {
    let dir = [az.cos(), az.sin()];
    let mut r = PATH_RADIUS_M;
    for k in 0..2 {
        let lim = ROOM_HALF_XY_M[k] - WALL_CLEARANCE_M;
        if dir[k].abs() > 1e-9 {
            let wall = if dir[k] > 0.0 { lim } else { -lim };
            r = r.min((wall - target[k]) / dir[k]);
        }
    }
    r
}

/// `world_from_cam` of a look-at camera at `pos` aimed at `target` (z up in the world).
pub fn look_at(pos: DVec3, target: DVec3) -> Rt {
    let z = (target - pos).normalize();
    let x = z.cross(DVec3::Z).normalize();
    let y = z.cross(x);
    Rt::from_rotation_translation(DMat3::from_cols(x, y, z), pos)
}

/// `world_from_rig` for frameset `k` of `n`: the rig's camera centroid moves on an arc around the
/// look-at point with its mean viewing direction aimed at it (a rig whose cameras face every
/// way, like a dome, is placed with its own origin at the look-at point, y down).
pub fn rig_pose(cameras: &[SceneCamera], k: usize, n: usize, sweep_deg: f64) -> Rt {
    let centres: Vec<DVec3> = cameras
        .iter()
        .map(|c| c.cam_from_rig.inverse().translation())
        .collect();
    let dirs: Vec<DVec3> = cameras
        .iter()
        .map(|c| c.cam_from_rig.rotation().transpose() * DVec3::Z)
        .collect();
    let centroid = centres.iter().copied().sum::<DVec3>() / centres.len().max(1) as f64;
    let mean_dir = dirs.iter().copied().sum::<DVec3>() / dirs.len().max(1) as f64;
    let u = if n > 1 {
        k as f64 / (n - 1) as f64 - 0.5
    } else {
        0.0
    };
    let az = (-90.0 + sweep_deg * u).to_radians();
    let target = DVec3::from(LOOK_AT_M);
    if mean_dir.length() < 0.5 {
        // y down, z along +y of the world, origin at the target, turned by the sweep.
        let rot = DMat3::from_rotation_z(az + std::f64::consts::FRAC_PI_2)
            * DMat3::from_cols(DVec3::X, -DVec3::Z, DVec3::Y);
        return Rt::from_rotation_translation(rot, target);
    }
    let radius = path_radius_m(az, target);
    let pos = target
        + DVec3::new(
            radius * az.cos(),
            radius * az.sin(),
            PATH_HEIGHT_M - target.z,
        );
    let world_from_view = look_at(pos, target);
    let rig_from_view = Rt::from_rotation_translation(
        DMat3::from_quat(DQuat::from_rotation_arc(DVec3::Z, mean_dir.normalize())),
        centroid,
    );
    world_from_view.compose(&rig_from_view.inverse())
}

/// OpenGL camera-to-world (x right, y up, z back) from `world_from_cam` (x right, y down, z fwd).
pub fn opengl_c2w(world_from_cam: &Rt) -> [[f64; 4]; 4] {
    let mut m = world_from_cam.to_matrix4();
    for row in m.iter_mut().take(3) {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    m
}

fn to_u8_rgb(img: &ImageF32) -> parallax_core::ImageU8 {
    img.to_u8()
}

pub(crate) fn intrinsics_json(c: &SceneCamera) -> serde_json::Map<String, Value> {
    let p = c.opencv;
    let v = json!({"fl_x": p[0], "fl_y": p[1], "cx": p[2] + 0.5, "cy": p[3] + 0.5,
                   "w": c.width, "h": c.height, "k1": p[4], "k2": p[5], "p1": p[6], "p2": p[7]});
    match v {
        Value::Object(m) => m,
        _ => serde_json::Map::new(),
    }
}

/// Renders and writes the dataset; returns the number of views.
pub fn write_scene(opts: &SimSceneOptions, dir: &Path) -> Result<usize, SimError> {
    write_scene_with(opts, dir, &|_, _| {})
}

/// [`write_scene`], calling `progress(views written, views in all)` after each view (a long
/// render shows how far it got).
pub fn write_scene_with(
    opts: &SimSceneOptions,
    dir: &Path,
    progress: &dyn Fn(usize, usize),
) -> Result<usize, SimError> {
    if opts.cameras.is_empty() || opts.framesets == 0 {
        return Err(SimError::invalid(
            "cameras/framesets",
            "need at least one of each",
        ));
    }
    for sub in [
        "images",
        "depth",
        "masks",
        "clean",
        "clean_depth",
        "dynamic_masks",
    ] {
        if sub != "dynamic_masks" || opts.moving_object {
            create_dir(&dir.join(sub))?;
        }
    }
    let base = Scene::room(opts.seed, opts.moving_object);
    let same_intrinsics = opts.cameras.iter().all(|c| {
        c.opencv == opts.cameras[0].opencv
            && c.width == opts.cameras[0].width
            && c.height == opts.cameras[0].height
    });
    let rays: Vec<RayMap> = opts
        .cameras
        .iter()
        .map(|c| RayMap::new(&c.lens(), c.width, c.height, true))
        .collect();
    let mut frames = Vec::new();
    let mut index = 0usize;
    for fs in 0..opts.framesets {
        let t = if opts.framesets > 1 {
            fs as f64 / (opts.framesets - 1) as f64
        } else {
            0.0
        };
        let scene = base.at(t);
        let world_from_rig = rig_pose(&opts.cameras, fs, opts.framesets, opts.sweep_deg);
        for (ci, cam) in opts.cameras.iter().enumerate() {
            let world_from_cam = world_from_rig.compose(&cam.cam_from_rig.inverse());
            let f = scene.render(&rays[ci], &world_from_cam, opts.supersample);
            let stem = format!("fs{fs:03}_{}", cam.id);
            let rel = |d: &str| format!("{d}/{stem}.png");
            write_png_u8(&dir.join(rel("images")), &to_u8_rgb(&f.rgb))?;
            write_png_u8(&dir.join(rel("clean")), &to_u8_rgb(&f.clean_rgb))?;
            write_png_u16(&dir.join(rel("depth")), &depth_to_mm(&f.depth_m))?;
            write_png_u16(
                &dir.join(rel("clean_depth")),
                &depth_to_mm(&f.clean_depth_m),
            )?;
            write_png_u8(&dir.join(rel("masks")), &f.object_mask)?;
            let split = if index % opts.test_every.max(1) == opts.test_every.max(1) - 1 {
                "test"
            } else {
                "train"
            };
            let mut fr = json!({
                "file_path": rel("images"),
                "transform_matrix": opengl_c2w(&world_from_cam),
                "depth_file_path": rel("depth"),
                "parallax_object_mask_path": rel("masks"),
                "parallax_clean_file_path": rel("clean"),
                "parallax_clean_depth_file_path": rel("clean_depth"),
                "parallax_split": split,
                "parallax_camera_id": cam.id,
                "parallax_frameset": fs,
            });
            if opts.moving_object {
                write_png_u8(&dir.join(rel("dynamic_masks")), &f.dynamic_mask)?;
                fr["parallax_dynamic_mask_path"] = json!(rel("dynamic_masks"));
            }
            if !same_intrinsics {
                if let Value::Object(m) = &mut fr {
                    m.extend(intrinsics_json(cam));
                }
            }
            frames.push(fr);
            index += 1;
            progress(index, opts.framesets * opts.cameras.len());
        }
    }
    write_transforms(dir, &opts.cameras[0], &base, frames, None)?;
    Ok(index)
}

/// Writes `dir/transforms.json`: the scene-wide keys, `first`'s intrinsics at the top level,
/// the removable object's box, `frames`, and `recorded` (how the RGB frames were made) if given.
pub(crate) fn write_transforms(
    dir: &Path,
    first: &SceneCamera,
    base: &Scene,
    frames: Vec<Value>,
    recorded: Option<&str>,
) -> Result<(), SimError> {
    let mut top = json!({
        "camera_model": "OPENCV",
        "depth_unit_scale_factor": 0.001,
        "parallax_pixel_convention": "nerfstudio: the top-left pixel's centre is (0.5, 0.5); cx = parallax cx + 0.5",
        "parallax_world_frame": "z up, metres; transform_matrix is OpenGL camera-to-world (x right, y up, z back)",
        "parallax_depth": "z-depth along the optical axis, 16-bit PNG millimetres, 0 = no hit",
        "parallax_clean": "clean frames show the static scene: without the removable object and without the moving object",
    });
    if let Value::Object(m) = &mut top {
        if let Some(r) = recorded {
            m.insert("parallax_recorded".into(), json!(r));
        }
        m.extend(intrinsics_json(first));
        if let Some((lo, hi)) = base.removable_box() {
            m.insert(
                "parallax_removable_box".into(),
                json!({"min": lo, "max": hi}),
            );
        }
        m.insert("frames".into(), Value::Array(frames));
    }
    let path = dir.join("transforms.json");
    let text = serde_json::to_string_pretty(&top).map_err(|source| SimError::Json {
        path: path.display().to_string(),
        source,
    })?;
    std::fs::write(&path, text + "\n").map_err(|e| SimError::io(&path, e))
}
