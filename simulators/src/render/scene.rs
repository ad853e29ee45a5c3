//! The test scene: a textured room (floor, ceiling, four walls) with boxes and spheres, one object
//! flagged removable and optionally one moving object. Ray casting is analytic (ray–plane,
//! ray–AABB slabs, ray–sphere); shading is Lambertian under one point light with hard shadows
//! plus ambient, so appearance is view-independent (what photometric reconstruction assumes).
//! World frame: z up, metres.

use super::texture::{Pattern, Texture};
use super::RayMap;
use glam::DVec3;
use parallax_core::{ImageF32, ImageU8, Rt};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Ray offsets (m) for shadow rays, so a surface does not shadow itself through rounding.
const SHADOW_EPS_M: f64 = 1e-6;

/// A primitive, world frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Infinite plane through `point` with unit `normal` (facing the visible side).
    Plane {
        point: [f64; 3],
        normal: [f64; 3],
    },
    /// Axis-aligned box.
    Box {
        min: [f64; 3],
        max: [f64; 3],
    },
    Sphere {
        centre: [f64; 3],
        radius: f64,
    },
}

/// What an object is, for masks and removal ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    Static,
    /// The object removal should remove (masked, absent from the clean render).
    Removable,
    /// Moves across framesets (dynamic mask; absent from the clean render).
    Dynamic,
}

/// One object of the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub name: String,
    pub shape: Shape,
    pub texture: Texture,
    pub role: Role,
}

/// Where a ray hit.
#[derive(Clone, Copy, Debug)]
pub struct SceneHit {
    /// Distance along the unit ray, metres.
    pub t: f64,
    pub p: DVec3,
    /// Unit normal facing the ray origin.
    pub n: DVec3,
    pub object: usize,
}

/// Intersection of the ray `o + t d` (unit d) with a shape: nearest t > 0 and the normal there.
pub fn intersect_shape(shape: &Shape, o: DVec3, d: DVec3) -> Option<(f64, DVec3)> {
    match *shape {
        Shape::Plane { point, normal } => {
            let n = DVec3::from(normal);
            let den = n.dot(d);
            if den.abs() < 1e-12 {
                return None;
            }
            let t = n.dot(DVec3::from(point) - o) / den;
            (t > 0.0).then(|| (t, if den < 0.0 { n } else { -n }))
        }
        Shape::Sphere { centre, radius } => {
            let oc = o - DVec3::from(centre);
            let b = oc.dot(d);
            let c = oc.length_squared() - radius * radius;
            let disc = b * b - c;
            if disc < 0.0 {
                return None;
            }
            let s = disc.sqrt();
            let t = if -b - s > 0.0 { -b - s } else { -b + s };
            if !(t > 0.0) {
                return None;
            }
            let n = (o + t * d - DVec3::from(centre)) / radius;
            Some((t, if n.dot(d) < 0.0 { n } else { -n }))
        }
        Shape::Box { min, max } => {
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            let (mut axis0, mut axis1) = (0, 0);
            for k in 0..3 {
                let inv = 1.0 / d[k];
                let (mut a, mut b) = ((min[k] - o[k]) * inv, (max[k] - o[k]) * inv);
                if a > b {
                    std::mem::swap(&mut a, &mut b);
                }
                if a > t0 {
                    t0 = a;
                    axis0 = k;
                }
                if b < t1 {
                    t1 = b;
                    axis1 = k;
                }
            }
            if t0 > t1 || t1 <= 0.0 {
                return None;
            }
            let (t, axis) = if t0 > 0.0 { (t0, axis0) } else { (t1, axis1) };
            let mut n = DVec3::ZERO;
            n[axis] = -d[axis].signum();
            Some((t, n))
        }
    }
}

/// The scene: objects, one point light, ambient level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub objects: Vec<Object>,
    pub light_m: [f64; 3],
    /// Radiance of a white Lambertian surface facing the light at 1 m.
    pub light_power: f64,
    pub ambient: f64,
    /// Moving object path: the `Dynamic` object's centre goes from `[0]` to `[1]` over `t`∈[0,1].
    pub dynamic_path: Option<[[f64; 3]; 2]>,
}

/// Per-pixel outputs of one rendered view.
#[derive(Clone, Debug)]
pub struct SceneFrame {
    /// Linear RGB, 3 channels.
    pub rgb: ImageF32,
    /// z-depth (along the optical axis), metres; 0 where nothing was hit.
    pub depth_m: ImageF32,
    /// 255 where the centre ray hits the removable object.
    pub object_mask: ImageU8,
    /// 255 where the centre ray hits the moving object.
    pub dynamic_mask: ImageU8,
    /// The view without the removable and moving objects (static background only).
    pub clean_rgb: ImageF32,
    pub clean_depth_m: ImageF32,
}

fn tex(pattern: Pattern, scale_m: f64, a: [f32; 3], b: [f32; 3], seed: u64) -> Texture {
    Texture {
        pattern,
        scale_m,
        a,
        b,
        seed,
    }
}

impl Scene {
    /// The default room: 6 × 5 × 3 m (x ∈ [−3, 3], y ∈ [−2.5, 2.5], z ∈ [0, 3]); plank floor,
    /// brick and plaster walls, tiled ceiling, a marble plinth, striped and blotched spheres, a
    /// tiled cabinet and the removable object — a painted crate on the floor at the centre.
    pub fn room(seed: u64, moving_object: bool) -> Scene {
        let plane = |p: [f64; 3], n: [f64; 3]| Shape::Plane {
            point: p,
            normal: n,
        };
        let mut objects = vec![
            Object {
                name: "floor".into(),
                shape: plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
                texture: tex(
                    Pattern::Planks,
                    0.18,
                    [0.55, 0.38, 0.22],
                    [0.70, 0.52, 0.33],
                    seed ^ 1,
                ),
                role: Role::Static,
            },
            Object {
                name: "ceiling".into(),
                shape: plane([0.0, 0.0, 3.0], [0.0, 0.0, -1.0]),
                texture: tex(
                    Pattern::Tiles,
                    0.5,
                    [0.85, 0.85, 0.82],
                    [0.75, 0.76, 0.80],
                    seed ^ 2,
                ),
                role: Role::Static,
            },
            Object {
                name: "wall_north".into(),
                shape: plane([0.0, 2.5, 0.0], [0.0, -1.0, 0.0]),
                texture: tex(
                    Pattern::Bricks,
                    0.09,
                    [0.62, 0.25, 0.18],
                    [0.78, 0.42, 0.30],
                    seed ^ 3,
                ),
                role: Role::Static,
            },
            Object {
                name: "wall_south".into(),
                shape: plane([0.0, -2.5, 0.0], [0.0, 1.0, 0.0]),
                texture: tex(
                    Pattern::Blotches,
                    0.4,
                    [0.70, 0.72, 0.62],
                    [0.50, 0.58, 0.55],
                    seed ^ 4,
                ),
                role: Role::Static,
            },
            Object {
                name: "wall_east".into(),
                shape: plane([3.0, 0.0, 0.0], [-1.0, 0.0, 0.0]),
                texture: tex(
                    Pattern::Stripes,
                    0.25,
                    [0.30, 0.45, 0.65],
                    [0.80, 0.78, 0.70],
                    seed ^ 5,
                ),
                role: Role::Static,
            },
            Object {
                name: "wall_west".into(),
                shape: plane([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]),
                texture: tex(
                    Pattern::Bricks,
                    0.12,
                    [0.55, 0.55, 0.52],
                    [0.70, 0.66, 0.58],
                    seed ^ 6,
                ),
                role: Role::Static,
            },
            Object {
                name: "plinth".into(),
                shape: Shape::Box {
                    min: [-1.6, 1.0, 0.0],
                    max: [-0.9, 1.7, 0.8],
                },
                texture: tex(
                    Pattern::Marble,
                    0.3,
                    [0.92, 0.90, 0.86],
                    [0.35, 0.35, 0.40],
                    seed ^ 7,
                ),
                role: Role::Static,
            },
            Object {
                name: "ball_on_plinth".into(),
                shape: Shape::Sphere {
                    centre: [-1.25, 1.35, 1.05],
                    radius: 0.25,
                },
                texture: tex(
                    Pattern::Stripes,
                    0.08,
                    [0.85, 0.60, 0.10],
                    [0.15, 0.30, 0.60],
                    seed ^ 8,
                ),
                role: Role::Static,
            },
            Object {
                name: "cabinet".into(),
                shape: Shape::Box {
                    min: [1.0, 1.2, 0.0],
                    max: [2.2, 2.0, 1.1],
                },
                texture: tex(
                    Pattern::Tiles,
                    0.2,
                    [0.25, 0.50, 0.35],
                    [0.60, 0.75, 0.50],
                    seed ^ 9,
                ),
                role: Role::Static,
            },
            Object {
                name: "boulder".into(),
                shape: Shape::Sphere {
                    centre: [1.4, -0.6, 0.45],
                    radius: 0.45,
                },
                texture: tex(
                    Pattern::Blotches,
                    0.12,
                    [0.45, 0.40, 0.38],
                    [0.75, 0.70, 0.62],
                    seed ^ 10,
                ),
                role: Role::Static,
            },
            Object {
                name: "crate".into(),
                shape: Shape::Box {
                    min: [-0.35, 0.15, 0.0],
                    max: [0.35, 0.75, 0.6],
                },
                texture: tex(
                    Pattern::Stripes,
                    0.07,
                    [0.80, 0.15, 0.15],
                    [0.95, 0.85, 0.30],
                    seed ^ 11,
                ),
                role: Role::Removable,
            },
        ];
        let dynamic_path = moving_object.then_some([[-1.8, -0.8, 0.3], [0.2, -1.2, 0.3]]);
        if moving_object {
            objects.push(Object {
                name: "rolling_ball".into(),
                shape: Shape::Sphere {
                    centre: [-1.8, -0.8, 0.3],
                    radius: 0.3,
                },
                texture: tex(
                    Pattern::Tiles,
                    0.1,
                    [0.2, 0.2, 0.8],
                    [0.9, 0.9, 0.9],
                    seed ^ 12,
                ),
                role: Role::Dynamic,
            });
        }
        Scene {
            objects,
            light_m: [0.5, -0.8, 2.8],
            light_power: 5.0,
            ambient: 0.3,
            dynamic_path,
        }
    }

    /// The scene at time `t` ∈ [0, 1] (the moving object placed on its path).
    pub fn at(&self, t: f64) -> Scene {
        let mut s = self.clone();
        if let Some([a, b]) = self.dynamic_path {
            let c = DVec3::from(a).lerp(DVec3::from(b), t.clamp(0.0, 1.0));
            for o in s.objects.iter_mut().filter(|o| o.role == Role::Dynamic) {
                if let Shape::Sphere { centre, .. } = &mut o.shape {
                    *centre = c.to_array();
                }
            }
        }
        s
    }

    /// World-frame axis-aligned bounds of the removable object(s), if any.
    pub fn removable_box(&self) -> Option<([f64; 3], [f64; 3])> {
        let mut out: Option<([f64; 3], [f64; 3])> = None;
        for o in self.objects.iter().filter(|o| o.role == Role::Removable) {
            let (lo, hi) = match o.shape {
                Shape::Box { min, max } => (min, max),
                Shape::Sphere { centre, radius } => {
                    (centre.map(|c| c - radius), centre.map(|c| c + radius))
                }
                Shape::Plane { .. } => continue,
            };
            out = Some(match out {
                None => (lo, hi),
                Some((a, b)) => (
                    [0, 1, 2].map(|k| a[k].min(lo[k])),
                    [0, 1, 2].map(|k| b[k].max(hi[k])),
                ),
            });
        }
        out
    }

    /// Nearest hit of the ray, ignoring objects for which `skip` is true.
    pub fn intersect(
        &self,
        o: DVec3,
        d: DVec3,
        skip: &dyn Fn(&Object) -> bool,
    ) -> Option<SceneHit> {
        let mut best: Option<SceneHit> = None;
        for (i, obj) in self.objects.iter().enumerate() {
            if skip(obj) {
                continue;
            }
            if let Some((t, n)) = intersect_shape(&obj.shape, o, d) {
                if best.as_ref().is_none_or(|b| t < b.t) {
                    best = Some(SceneHit {
                        t,
                        p: o + t * d,
                        n,
                        object: i,
                    });
                }
            }
        }
        best
    }

    /// Radiance of a hit: albedo × (ambient + light · cos / r², unless shadowed).
    pub fn shade(&self, hit: &SceneHit, skip: &dyn Fn(&Object) -> bool) -> [f32; 3] {
        let obj = &self.objects[hit.object];
        let albedo = obj.texture.albedo(hit.p, hit.n);
        let to_light = DVec3::from(self.light_m) - hit.p;
        let dist = to_light.length();
        let l = to_light / dist;
        let cos = hit.n.dot(l);
        let mut e = self.ambient;
        if cos > 0.0 {
            let origin = hit.p + hit.n * SHADOW_EPS_M;
            let blocked = self
                .intersect(origin, l, skip)
                .is_some_and(|h| h.t < dist - SHADOW_EPS_M);
            if !blocked {
                e += self.light_power * cos / (dist * dist);
            }
        }
        albedo.map(|a| (a as f64 * e * 0.5) as f32)
    }

    /// Renders one view through `rays` from `world_from_cam`, `ss × ss` supersampled RGB;
    /// depth and masks from the exact centre rays (build `rays` `with_centres`).
    pub fn render(&self, rays: &RayMap, world_from_cam: &Rt, ss: u32) -> SceneFrame {
        let (w, h) = (rays.width, rays.height);
        let rot = world_from_cam.rotation();
        let o = world_from_cam.translation();
        let all = |_: &Object| false;
        let clean = |ob: &Object| ob.role != Role::Static;
        let ss = ss.max(1);
        let n = w as usize;
        let rows: Vec<_> = (0..h)
            .into_par_iter()
            .map(|y| {
                let mut rgb = vec![0.0f32; 3 * n];
                let mut crgb = vec![0.0f32; 3 * n];
                let mut depth = vec![0.0f32; n];
                let mut cdepth = vec![0.0f32; n];
                let mut mask = vec![0u8; n];
                let mut dmask = vec![0u8; n];
                for x in 0..w {
                    let xi = x as usize;
                    let dc = DVec3::from(rays.centre(x, y));
                    if !dc.x.is_finite() {
                        continue;
                    }
                    let dw = rot * dc;
                    if let Some(hit) = self.intersect(o, dw, &all) {
                        depth[xi] = (hit.t * dc.z) as f32;
                        match self.objects[hit.object].role {
                            Role::Removable => mask[xi] = 255,
                            Role::Dynamic => dmask[xi] = 255,
                            Role::Static => {}
                        }
                    }
                    if let Some(hit) = self.intersect(o, dw, &clean) {
                        cdepth[xi] = (hit.t * dc.z) as f32;
                    }
                    let (mut acc, mut cacc) = ([0.0f32; 3], [0.0f32; 3]);
                    for sy in 0..ss {
                        for sx in 0..ss {
                            let fx = (sx as f64 + 0.5) / ss as f64;
                            let fy = (sy as f64 + 0.5) / ss as f64;
                            let d = rot * DVec3::from(rays.interpolate(x, y, fx, fy));
                            if let Some(hit) = self.intersect(o, d, &all) {
                                let c = self.shade(&hit, &all);
                                (0..3).for_each(|k| acc[k] += c[k]);
                            }
                            if let Some(hit) = self.intersect(o, d, &clean) {
                                let c = self.shade(&hit, &clean);
                                (0..3).for_each(|k| cacc[k] += c[k]);
                            }
                        }
                    }
                    let inv = 1.0 / (ss * ss) as f32;
                    for k in 0..3 {
                        rgb[3 * xi + k] = acc[k] * inv;
                        crgb[3 * xi + k] = cacc[k] * inv;
                    }
                }
                (rgb, crgb, depth, cdepth, mask, dmask)
            })
            .collect();
        let mut f = SceneFrame {
            rgb: ImageF32::new(w, h, 3),
            depth_m: ImageF32::new(w, h, 1),
            object_mask: ImageU8::new(w, h, 1),
            dynamic_mask: ImageU8::new(w, h, 1),
            clean_rgb: ImageF32::new(w, h, 3),
            clean_depth_m: ImageF32::new(w, h, 1),
        };
        for (y, (rgb, crgb, depth, cdepth, mask, dmask)) in rows.into_iter().enumerate() {
            let (a, b) = (y * 3 * n, (y + 1) * 3 * n);
            f.rgb.data[a..b].copy_from_slice(&rgb);
            f.clean_rgb.data[a..b].copy_from_slice(&crgb);
            let (a, b) = (y * n, (y + 1) * n);
            f.depth_m.data[a..b].copy_from_slice(&depth);
            f.clean_depth_m.data[a..b].copy_from_slice(&cdepth);
            f.object_mask.data[a..b].copy_from_slice(&mask);
            f.dynamic_mask.data[a..b].copy_from_slice(&dmask);
        }
        f
    }
}

/// Depth in metres → 16-bit millimetres (0 = none; saturates at 65.535 m).
pub fn depth_to_mm(depth_m: &ImageF32) -> parallax_core::ImageU16 {
    parallax_core::Image {
        width: depth_m.width,
        height: depth_m.height,
        channels: 1,
        data: depth_m
            .data
            .iter()
            .map(|&z| {
                if z > 0.0 {
                    (z as f64 * 1000.0).round().min(65535.0) as u16
                } else {
                    0
                }
            })
            .collect(),
    }
}
