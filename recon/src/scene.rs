//! A procedural, analytic test scene rendered by exact ray casting, so benchmarks and tests
//! have ground truth without external data: a textured ground square, textured boxes and a
//! sphere, and a removable box standing on the ground (the object-removal target). Shading is
//! Lambertian with a fixed light, so colour is view-independent and an SH-0 field can fit it.
//!
//! Dynamic scenes: with `times > 1` the training cameras form a static array that captures
//! `times` synchronised framesets while a cube (the moving object) slides across the floor
//! along [`MOVING_PATH_M`]; every frame knows its true moving-object mask, and the clean
//! renders show the static scene only. `blur_every` adds camera shake (horizontal motion blur)
//! to some training frames, for quality-based view selection.
//!
//! World frame: z up, metres; the ground is the square `|x|, |y| <= GROUND_HALF_M` at z = 0.

use glam::{DAffine3, DVec3};
use parallax_core::{ImageF32, Rng};
use rayon::prelude::*;

use crate::camera::{look_at, Camera};
use crate::dataset::{Aabb, Dataset, View};
use crate::error::Result;

/// Half-size of the ground square.
pub const GROUND_HALF_M: f64 = 1.0;

/// Options of the procedural dataset.
#[derive(Clone, Debug)]
pub struct SceneOptions {
    pub width: u32,
    pub height: u32,
    pub train_views: usize,
    pub test_views: usize,
    /// Include the removable box in the "with object" images (clean renders never have it).
    pub with_removable: bool,
    /// Sub-samples per pixel side (box filter); 1 = point-sampled.
    pub supersample: u32,
    /// Horizontal field of view, degrees.
    pub fov_x_deg: f64,
    /// Camera distance from the scene centre.
    pub radius_m: f64,
    pub seed: u64,
    /// Framesets captured by the static training array (1 = a static scene); test cameras
    /// capture one frame each, at time `i % times`.
    pub times: usize,
    /// Include the moving cube (it moves only when `times > 1`; clean renders never have it).
    pub with_moving: bool,
    /// Every `blur_every`-th training frame (0 = none) is smeared by camera shake.
    pub blur_every: usize,
}

impl Default for SceneOptions {
    fn default() -> Self {
        SceneOptions {
            width: 64,
            height: 64,
            train_views: 40,
            test_views: 10,
            with_removable: false,
            supersample: 2,
            fov_x_deg: 50.0,
            radius_m: 2.3,
            seed: 0,
            times: 1,
            with_moving: false,
            blur_every: 0,
        }
    }
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    Box {
        min: DVec3,
        max: DVec3,
    },
    Sphere {
        centre: DVec3,
        radius: f64,
    },
    /// A box with a spherical dent: the box minus the ball (`dent_centre`, `dent_radius`).
    DentedBox {
        min: DVec3,
        max: DVec3,
        dent_centre: DVec3,
        dent_radius: f64,
    },
}

#[derive(Clone, Copy, Debug)]
enum Texture {
    /// 3-D checker of cell size `cell` between two colours, plus a low-frequency tint. By
    /// default its edges are smoothed by a tanh of a product of cosines (band-limited);
    /// with [`ProceduralScene::area_sampled`] the edges are hard and the checker is box
    /// filtered over each sample's footprint (see [`filtered_square_wave`]).
    Checker { a: [f64; 3], b: [f64; 3], cell: f64 },
    /// Sinusoidal stripes along `axis` (world direction), period `period`.
    Stripes {
        a: [f64; 3],
        b: [f64; 3],
        axis: DVec3,
        period: f64,
    },
}

#[derive(Clone, Copy, Debug)]
struct Object {
    shape: Shape,
    texture: Texture,
    removable: bool,
}

/// The analytic scene.
#[derive(Clone, Debug)]
pub struct ProceduralScene {
    /// Hard-edged checkers, area-sampled over each sample's footprint, instead of the default
    /// tanh-smoothed ones.
    pub area_sampled: bool,
    objects: Vec<Object>,
    light_dir: DVec3,
    removable_box: Aabb,
    /// Texture of the moving cube.
    moving_texture: Texture,
}

/// Floor positions (x, y) of the moving cube's centre at the first and the last frameset: a
/// straight run through the open floor between the static objects, 1.1 m long, so that with 5
/// or more framesets consecutive footprints do not overlap and every floor pixel is free in
/// most frames (a temporal median then sees the background).
pub const MOVING_PATH_M: [[f64; 2]; 2] = [[-0.85, 0.0], [0.25, 0.0]];
/// Half the moving cube's edge.
pub const MOVING_HALF_M: f64 = 0.1;
/// The bowl block of [`ProceduralScene::with_bowl`]: a 0.5 m square block, 0.25 m tall, in the
/// open floor corner away from the other objects, the removable box and the moving cube's path.
pub const BOWL_BLOCK_M: [[f64; 3]; 2] = [[-0.9, -0.9, 0.0], [-0.4, -0.4, 0.25]];
/// The ball cut out of the block's top: centre 5 cm above the top face, radius 20 cm, so the
/// dent is 15 cm deep and 39 cm across, inside the block's outline (a 5.5 cm rim). No
/// silhouette from the camera ring shows it: only the interior's shading and texture do.
pub const BOWL_DENT_CENTRE_M: [f64; 3] = [-0.65, -0.65, 0.30];
pub const BOWL_DENT_RADIUS_M: f64 = 0.20;
/// Capture period of the simulated array (10 Hz).
pub const FRAME_PERIOD_NS: i64 = 100_000_000;
/// Length of the camera-shake smear, pixels (a 64² view; scaled with the width).
const SHAKE_PX_AT_64: f64 = 5.0;

/// Ambient share of the Lambertian shading (keeps faces turned from the light textured).
const AMBIENT: f64 = 0.45;
/// Edge sharpness of the default soft checker: tanh(3 x) spends about a fifth of each cell in
/// transition, so a cell of 4 px or more is resolved without aliasing.
const CHECKER_SHARPNESS: f64 = 3.0;
/// Ray offset against self-intersection.
const EPS_T: f64 = 1e-9;

fn mix(a: [f64; 3], b: [f64; 3], s: f64) -> [f64; 3] {
    [0, 1, 2].map(|c| a[c] + (b[c] - a[c]) * s)
}

/// The square wave `sign(cos(π x / cell))` averaged over `[x - w/2, x + w/2]`: the difference
/// of its antiderivative (a triangle wave of period `2 cell`) across the box, so a sample whose
/// footprint straddles an edge gets the edge's coverage instead of one side's colour.
/// `w = 0` is the point sample.
fn filtered_square_wave(x: f64, cell: f64, w: f64) -> f64 {
    let tri = |x: f64| {
        let phase = (x + 0.5 * cell).rem_euclid(2.0 * cell);
        if phase < cell {
            phase
        } else {
            2.0 * cell - phase
        }
    };
    if w <= 1e-9 * cell {
        return if (std::f64::consts::PI * x / cell).cos() >= 0.0 {
            1.0
        } else {
            -1.0
        };
    }
    (tri(x + 0.5 * w) - tri(x - 0.5 * w)) / w
}

impl Texture {
    /// Colour at `p`: with `footprint_m`, the hard checker averaged over a cube of that edge
    /// around `p` (separable, so exact for the axis-aligned cells); without, the soft checker.
    fn eval(&self, p: DVec3, footprint_m: Option<f64>) -> [f64; 3] {
        match *self {
            Texture::Checker { a, b, cell } => {
                let s = match footprint_m {
                    Some(w) => {
                        0.5 + 0.5
                            * filtered_square_wave(p.x, cell, w)
                            * filtered_square_wave(p.y, cell, w)
                            * filtered_square_wave(p.z, cell, w)
                    }
                    None => {
                        let q = p * (std::f64::consts::PI / cell);
                        0.5 + 0.5 * (CHECKER_SHARPNESS * q.x.cos() * q.y.cos() * q.z.cos()).tanh()
                    }
                };
                let tint = 0.85 + 0.15 * (2.1 * p.x + 1.3).sin() * (1.7 * p.y - 0.4).cos();
                mix(a, b, s).map(|v| (v * tint).clamp(0.0, 1.0))
            }
            Texture::Stripes { a, b, axis, period } => {
                let s = 0.5 + 0.5 * (std::f64::consts::TAU * p.dot(axis) / period).sin();
                mix(a, b, s)
            }
        }
    }
}

/// Outward normal of the box face nearest to `p` (a point on its surface).
fn box_normal(min: DVec3, max: DVec3, p: DVec3) -> DVec3 {
    let c = (min + max) * 0.5;
    let h = (max - min) * 0.5;
    let rel = (p - c) / h;
    let k = if rel.x.abs() >= rel.y.abs() && rel.x.abs() >= rel.z.abs() {
        0
    } else if rel.y.abs() >= rel.z.abs() {
        1
    } else {
        2
    };
    let mut n = DVec3::ZERO;
    n[k] = rel[k].signum();
    n
}

impl Shape {
    /// Nearest hit distance and outward normal.
    fn intersect(&self, o: DVec3, d: DVec3) -> Option<(f64, DVec3)> {
        match *self {
            Shape::Box { min, max } => {
                let b = Aabb {
                    min: min.to_array(),
                    max: max.to_array(),
                };
                let (t0, _) = b.intersect(o, d)?;
                if t0 <= EPS_T {
                    return None;
                }
                Some((t0, box_normal(min, max, o + d * t0)))
            }
            Shape::DentedBox {
                min,
                max,
                dent_centre,
                dent_radius,
            } => {
                let b = Aabb {
                    min: min.to_array(),
                    max: max.to_array(),
                };
                let (a0, a1) = b.intersect(o, d)?;
                if a0 <= EPS_T {
                    return None;
                }
                // The ball's interval along the ray (empty when it misses).
                let oc = o - dent_centre;
                let bq = oc.dot(d);
                let disc = bq * bq - (oc.length_squared() - dent_radius * dent_radius);
                let (s0, s1) = if disc > 0.0 {
                    (-bq - disc.sqrt(), -bq + disc.sqrt())
                } else {
                    (f64::INFINITY, f64::NEG_INFINITY)
                };
                if !(a0 > s0 && a0 < s1) {
                    // Enters through a box face outside the dent.
                    Some((a0, box_normal(min, max, o + d * a0)))
                } else if s1 < a1 {
                    // Enters the box inside the dent's cavity, then meets the dent's wall; the
                    // solid's outward normal there points into the ball.
                    Some((s1, (dent_centre - (o + d * s1)) / dent_radius))
                } else {
                    None
                }
            }
            Shape::Sphere { centre, radius } => {
                let oc = o - centre;
                let b = oc.dot(d);
                let c = oc.length_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                if t <= EPS_T {
                    return None;
                }
                Some((t, (o + d * t - centre) / radius))
            }
        }
    }
}

/// A solid of the scene, world frame (geometry ground truth for surface reconstruction).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Solid {
    Box {
        min: [f64; 3],
        max: [f64; 3],
    },
    Sphere {
        centre: [f64; 3],
        radius: f64,
    },
    /// The box minus the ball: a bowl-shaped dent in the box's top.
    DentedBox {
        min: [f64; 3],
        max: [f64; 3],
        dent_centre: [f64; 3],
        dent_radius: f64,
    },
}

/// What a ray sees.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f64,
    pub rgb: [f64; 3],
    pub removable: bool,
    pub moving: bool,
}

/// One rendered view of the procedural scene.
#[derive(Clone, Debug)]
pub struct SceneRender {
    /// Colour premultiplied by alpha.
    pub rgb_premul: ImageF32,
    pub alpha: ImageF32,
    /// z-depth, metres (0 where the centre ray misses).
    pub depth_m: ImageF32,
    /// Centre ray hits the removable object.
    pub removable_mask: ImageF32,
    /// Centre ray hits the moving object.
    pub moving_mask: ImageF32,
}

/// Horizontal box blur of `len` pixels (camera shake), each channel, edges clamped.
fn shake(img: &ImageF32, len: usize) -> ImageF32 {
    let (w, c) = (img.width as usize, img.channels as usize);
    let mut out = img.clone();
    let half = (len / 2) as i64;
    for y in 0..img.height as usize {
        for x in 0..w {
            for ch in 0..c {
                let mut acc = 0.0;
                for dx in -half..=half {
                    let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as usize;
                    acc += img.data[(y * w + xx) * c + ch];
                }
                out.data[(y * w + x) * c + ch] = acc / (2 * half + 1) as f32;
            }
        }
    }
    out
}

impl ProceduralScene {
    /// The scene; `seed` picks the texture colours.
    pub fn new(seed: u64) -> Self {
        let mut rng = Rng::derive(seed, 0x5CE7E);
        let mut colour = |lo: f64, hi: f64| [0; 3].map(|_| rng.range(lo, hi));
        let g = GROUND_HALF_M;
        let ground = Object {
            shape: Shape::Box {
                min: DVec3::new(-g, -g, -0.02),
                max: DVec3::new(g, g, 0.0),
            },
            texture: Texture::Checker {
                a: colour(0.15, 0.45),
                b: colour(0.6, 0.95),
                cell: 0.25,
            },
            removable: false,
        };
        let tall_box = Object {
            shape: Shape::Box {
                min: DVec3::new(-0.65, 0.15, 0.0),
                max: DVec3::new(-0.25, 0.55, 0.55),
            },
            texture: Texture::Stripes {
                a: colour(0.1, 0.5),
                b: colour(0.5, 1.0),
                axis: DVec3::new(0.3, 0.2, 1.0).normalize(),
                period: 0.18,
            },
            removable: false,
        };
        let sphere = Object {
            shape: Shape::Sphere {
                centre: DVec3::new(0.45, 0.4, 0.28),
                radius: 0.28,
            },
            texture: Texture::Checker {
                a: colour(0.1, 0.4),
                b: colour(0.5, 0.9),
                cell: 0.14,
            },
            removable: false,
        };
        let low_box = Object {
            shape: Shape::Box {
                min: DVec3::new(0.35, -0.75, 0.0),
                max: DVec3::new(0.75, -0.45, 0.2),
            },
            texture: Texture::Stripes {
                a: colour(0.2, 0.6),
                b: colour(0.4, 0.9),
                axis: DVec3::new(1.0, -0.5, 0.0).normalize(),
                period: 0.2,
            },
            removable: false,
        };
        let removable_box = Aabb {
            min: [-0.25, -0.45, 0.0],
            max: [0.05, -0.15, 0.35],
        };
        let removable = Object {
            shape: Shape::Box {
                min: removable_box.min_v(),
                max: removable_box.max_v(),
            },
            texture: Texture::Checker {
                a: [0.9, 0.2, 0.1],
                b: [0.1, 0.2, 0.8],
                cell: 0.1,
            },
            removable: true,
        };
        ProceduralScene {
            objects: vec![ground, tall_box, sphere, low_box, removable],
            light_dir: DVec3::new(0.4, -0.3, 1.0).normalize(),
            removable_box,
            area_sampled: false,
            moving_texture: Texture::Checker {
                a: [0.95, 0.15, 0.85],
                b: [0.15, 0.85, 0.25],
                cell: 0.1,
            },
        }
    }

    /// The scene with a bowl added: a block with a spherical dent in its top
    /// ([`BOWL_BLOCK_M`], [`BOWL_DENT_CENTRE_M`]), a concave region no silhouette reveals, for
    /// surface reconstruction. Its colours come from their own stream, so the other objects
    /// look as in [`Self::new`].
    pub fn with_bowl(mut self, seed: u64) -> Self {
        let mut rng = Rng::derive(seed, 0xB0E1);
        let mut colour = |lo: f64, hi: f64| [0; 3].map(|_| rng.range(lo, hi));
        let [lo, hi] = BOWL_BLOCK_M;
        self.objects.push(Object {
            shape: Shape::DentedBox {
                min: DVec3::from_array(lo),
                max: DVec3::from_array(hi),
                dent_centre: DVec3::from_array(BOWL_DENT_CENTRE_M),
                dent_radius: BOWL_DENT_RADIUS_M,
            },
            texture: Texture::Checker {
                a: colour(0.1, 0.45),
                b: colour(0.55, 0.95),
                cell: 0.08,
            },
            removable: false,
        });
        self
    }

    /// World box of the moving cube at path position `s` ∈ [0, 1].
    pub fn moving_box(&self, s: f64) -> Aabb {
        let [a, b] = MOVING_PATH_M;
        let s = s.clamp(0.0, 1.0);
        let (x, y) = (a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s);
        let h = MOVING_HALF_M;
        Aabb {
            min: [x - h, y - h, 0.0],
            max: [x + h, y + h, 2.0 * h],
        }
    }

    /// Path position of frameset `k` of `n`.
    pub fn moving_s(k: usize, n: usize) -> f64 {
        if n > 1 {
            k as f64 / (n - 1) as f64
        } else {
            0.5
        }
    }

    /// The removable object's box (tight).
    pub fn removable_box(&self) -> Aabb {
        self.removable_box
    }

    /// Bounds of everything in the scene, padded by a few centimetres.
    pub fn scene_box(&self) -> Aabb {
        let g = GROUND_HALF_M;
        Aabb {
            min: [-g, -g, -0.02],
            max: [g, g, 0.62],
        }
        .padded(0.05)
    }

    /// The static solids (ground, boxes, sphere), and the removable box when asked.
    pub fn solids(&self, with_removable: bool) -> Vec<Solid> {
        self.objects
            .iter()
            .filter(|o| with_removable || !o.removable)
            .map(|o| match o.shape {
                Shape::Box { min, max } => Solid::Box {
                    min: min.to_array(),
                    max: max.to_array(),
                },
                Shape::Sphere { centre, radius } => Solid::Sphere {
                    centre: centre.to_array(),
                    radius,
                },
                Shape::DentedBox {
                    min,
                    max,
                    dent_centre,
                    dent_radius,
                } => Solid::DentedBox {
                    min: min.to_array(),
                    max: max.to_array(),
                    dent_centre: dent_centre.to_array(),
                    dent_radius,
                },
            })
            .collect()
    }

    /// Nearest hit along `o + t d` (unit `d`), optionally ignoring the removable object.
    pub fn cast(&self, o: DVec3, d: DVec3, with_removable: bool) -> Option<Hit> {
        self.cast_at(o, d, with_removable, None)
    }

    /// As [`Self::cast`], with the moving cube at path position `moving` (`None` = absent).
    pub fn cast_at(
        &self,
        o: DVec3,
        d: DVec3,
        with_removable: bool,
        moving: Option<f64>,
    ) -> Option<Hit> {
        self.cast_filtered(o, d, with_removable, moving, 0.0)
    }

    /// As [`Self::cast_at`], with textures averaged over a footprint of `footprint_per_m`
    /// metres per metre of ray length (the sample's angular size).
    fn cast_filtered(
        &self,
        o: DVec3,
        d: DVec3,
        with_removable: bool,
        moving: Option<f64>,
        footprint_per_m: f64,
    ) -> Option<Hit> {
        let cube = moving.map(|s| {
            let b = self.moving_box(s);
            Object {
                shape: Shape::Box {
                    min: b.min_v(),
                    max: b.max_v(),
                },
                texture: self.moving_texture,
                removable: false,
            }
        });
        let mut best: Option<(f64, DVec3, &Object, bool)> = None;
        if let Some(obj) = &cube {
            if let Some((t, n)) = obj.shape.intersect(o, d) {
                best = Some((t, n, obj, true));
            }
        }
        for obj in &self.objects {
            if obj.removable && !with_removable {
                continue;
            }
            if let Some((t, n)) = obj.shape.intersect(o, d) {
                if best.is_none_or(|b| t < b.0) {
                    best = Some((t, n, obj, false));
                }
            }
        }
        let (t, n, obj, moving) = best?;
        let p = o + d * t;
        let shade = AMBIENT + (1.0 - AMBIENT) * n.dot(self.light_dir).max(0.0);
        Some(Hit {
            t,
            rgb: obj
                .texture
                .eval(p, self.area_sampled.then_some(t * footprint_per_m))
                .map(|v| (v * shade).clamp(0.0, 1.0)),
            removable: obj.removable,
            moving,
        })
    }

    /// Renders a view: (premultiplied RGB, alpha, z-depth m, removable-object mask). Colour
    /// and alpha are box-filtered over `ss × ss` sub-samples; depth and mask come from the
    /// pixel-centre ray (depth 0 where it misses).
    pub fn render(
        &self,
        cam: &Camera,
        with_removable: bool,
        ss: u32,
    ) -> (ImageF32, ImageF32, ImageF32, ImageF32) {
        let r = self.render_at(cam, with_removable, None, ss);
        (r.rgb_premul, r.alpha, r.depth_m, r.removable_mask)
    }

    /// Renders a view with the moving cube at path position `moving` (`None` = absent).
    pub fn render_at(
        &self,
        cam: &Camera,
        with_removable: bool,
        moving: Option<f64>,
        ss: u32,
    ) -> SceneRender {
        let (w, h) = (cam.width, cam.height);
        let ss = ss.max(1);
        // Angular size of a sub-sample at the image centre (footprint per metre of range).
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let footprint_per_m = match (cam.ray(cx, cy), cam.ray(cx + 1.0, cy)) {
            (Some(a), Some(b)) => a.dir.angle_between(b.dir) / ss as f64,
            _ => 0.0,
        };
        let rows: Vec<Vec<[f32; 7]>> = (0..h)
            .into_par_iter()
            .map(|y| {
                (0..w)
                    .map(|x| {
                        let mut acc = [0.0f64; 4];
                        for sy in 0..ss {
                            for sx in 0..ss {
                                let ox = (sx as f64 + 0.5) / ss as f64 - 0.5;
                                let oy = (sy as f64 + 0.5) / ss as f64 - 0.5;
                                let Some(r) = cam.ray(x as f64 + ox, y as f64 + oy) else {
                                    continue;
                                };
                                if let Some(hit) = self.cast_filtered(
                                    r.origin,
                                    r.dir,
                                    with_removable,
                                    moving,
                                    footprint_per_m,
                                ) {
                                    for c in 0..3 {
                                        acc[c] += hit.rgb[c];
                                    }
                                    acc[3] += 1.0;
                                }
                            }
                        }
                        let n = (ss * ss) as f64;
                        let (depth, obj, mov) = match cam.ray(x as f64, y as f64) {
                            Some(r) => {
                                match self.cast_at(r.origin, r.dir, with_removable, moving) {
                                    Some(hit) => (
                                        hit.t * r.z_per_t,
                                        hit.removable as u8 as f64,
                                        hit.moving as u8 as f64,
                                    ),
                                    None => (0.0, 0.0, 0.0),
                                }
                            }
                            None => (0.0, 0.0, 0.0),
                        };
                        [
                            (acc[0] / n) as f32,
                            (acc[1] / n) as f32,
                            (acc[2] / n) as f32,
                            (acc[3] / n) as f32,
                            depth as f32,
                            obj as f32,
                            mov as f32,
                        ]
                    })
                    .collect()
            })
            .collect();
        let mut rgb = ImageF32::new(w, h, 3);
        let mut alpha = ImageF32::new(w, h, 1);
        let mut depth = ImageF32::new(w, h, 1);
        let mut mask = ImageF32::new(w, h, 1);
        let mut mov = ImageF32::new(w, h, 1);
        for (y, row) in rows.iter().enumerate() {
            for (x, px) in row.iter().enumerate() {
                let i = y * w as usize + x;
                rgb.data[3 * i..3 * i + 3].copy_from_slice(&px[..3]);
                alpha.data[i] = px[3];
                depth.data[i] = px[4];
                mask.data[i] = px[5];
                mov.data[i] = px[6];
            }
        }
        SceneRender {
            rgb_premul: rgb,
            alpha,
            depth_m: depth,
            removable_mask: mask,
            moving_mask: mov,
        }
    }

    /// Camera poses: a ring around the scene with elevations between 25° and 55°; train and
    /// test views interleave in azimuth so test views are novel.
    pub fn cameras(&self, opts: &SceneOptions) -> Result<(Vec<Camera>, Vec<Camera>)> {
        let n = opts.train_views + opts.test_views;
        let fx = 0.5 * opts.width as f64 / (0.5 * opts.fov_x_deg.to_radians()).tan();
        let intr = [
            fx,
            fx,
            (opts.width as f64 - 1.0) * 0.5,
            (opts.height as f64 - 1.0) * 0.5,
        ];
        let target = DVec3::new(0.0, 0.0, 0.12);
        let mut rng = Rng::derive(opts.seed, 0xCA3);
        let (mut train, mut test) = (Vec::new(), Vec::new());
        let test_stride = n
            .checked_div(opts.test_views)
            .map_or(usize::MAX, |s| s.max(1));
        for i in 0..n {
            let az = std::f64::consts::TAU * (i as f64 + rng.range(-0.3, 0.3)) / n as f64;
            // Golden-ratio sequence spreads elevations evenly over the ring.
            let frac = (i as f64 * 0.618_033_988_75).fract();
            let el = (25.0 + 30.0 * frac).to_radians();
            let r = opts.radius_m * rng.range(0.92, 1.08);
            let eye = target + r * DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let pose: DAffine3 = look_at(eye, target, DVec3::Z);
            let cam = Camera::pinhole(intr, opts.width, opts.height, pose)?;
            let is_test = test.len() < opts.test_views && i % test_stride == test_stride / 2;
            if is_test {
                test.push(cam)
            } else {
                train.push(cam)
            }
        }
        Ok((train, test))
    }

    /// One frame of `cam` at frameset `k` (of `opts.times`); `shaken` smears it.
    fn view(
        &self,
        name: String,
        cam: Camera,
        opts: &SceneOptions,
        k: usize,
        camera_id: String,
        shaken: bool,
    ) -> View {
        let moving = opts
            .with_moving
            .then(|| Self::moving_s(k, opts.times.max(1)));
        let mut r = self.render_at(&cam, opts.with_removable, moving, opts.supersample);
        if shaken {
            let len = (SHAKE_PX_AT_64 * cam.width as f64 / 64.0).round().max(3.0) as usize;
            r.rgb_premul = shake(&r.rgb_premul, len);
            r.alpha = shake(&r.alpha, len);
        }
        let has_gt = opts.with_removable || opts.with_moving;
        let (clean_rgb, clean_depth) = if has_gt {
            let c = self.render_at(&cam, false, None, opts.supersample);
            // Clean ground truth composited on the white dataset background.
            let mut rgb = c.rgb_premul;
            for (px, a) in rgb.data.chunks_exact_mut(3).zip(&c.alpha.data) {
                px.iter_mut().for_each(|v| *v += 1.0 - a);
            }
            (Some(rgb), Some(c.depth_m))
        } else {
            (None, None)
        };
        let dynamic = opts.times > 1 || opts.with_moving;
        View {
            name,
            camera: cam,
            rgb_premul: r.rgb_premul,
            alpha: Some(r.alpha),
            depth_m: Some(r.depth_m),
            valid: None,
            object_mask: opts.with_removable.then_some(r.removable_mask),
            clean_rgb,
            clean_depth_m: clean_depth,
            dynamic_mask: opts.with_moving.then_some(r.moving_mask),
            camera_id: dynamic.then_some(camera_id),
            timestamp_ns: dynamic.then_some(k as i64 * FRAME_PERIOD_NS),
            frameset: dynamic.then_some(k as u32),
        }
    }

    /// Renders the whole dataset (white background).
    pub fn dataset(&self, opts: &SceneOptions) -> Result<Dataset> {
        let (train_cams, test_cams) = self.cameras(opts)?;
        let times = opts.times.max(1);
        let mut train = Vec::new();
        for k in 0..times {
            for (i, c) in train_cams.iter().enumerate() {
                let name = if times > 1 {
                    format!("train_{i:03}_t{k}")
                } else {
                    format!("train_{i:03}")
                };
                let j = train.len();
                let shaken = opts.blur_every > 0 && j % opts.blur_every == opts.blur_every / 2;
                train.push(self.view(name, c.clone(), opts, k, format!("cam{i:03}"), shaken));
            }
        }
        let test = test_cams
            .into_iter()
            .enumerate()
            .map(|(i, c)| {
                let id = format!("test{i:03}");
                self.view(format!("test_{i:03}"), c, opts, i % times, id, false)
            })
            .collect();
        Ok(Dataset {
            train,
            test,
            background: [1.0; 3],
            scene_box: self.scene_box(),
            removable_box: opts.with_removable.then_some(self.removable_box),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Midpoint sums of 20 000 point samples over the box: error ≤ 2 / 20 000 from the one or
    /// two edges inside it.
    const BOX_AVERAGE_TOL: f64 = 2e-4;

    #[test]
    fn filtered_square_wave_is_the_box_average_of_the_point_samples() {
        let mut rng = parallax_core::Rng::new(7);
        for _ in 0..50 {
            let (x, cell) = (rng.range(-3.0, 3.0), rng.range(0.05, 0.5));
            let w = rng.range(0.0, 1.5) * cell;
            let n = 20_000;
            let numeric: f64 = (0..n)
                .map(|i| {
                    let xi = x - 0.5 * w + (i as f64 + 0.5) / n as f64 * w;
                    filtered_square_wave(xi, cell, 0.0)
                })
                .sum::<f64>()
                / n as f64;
            let got = filtered_square_wave(x, cell, w);
            assert!(
                (got - numeric).abs() <= BOX_AVERAGE_TOL,
                "x {x} cell {cell} w {w}: filtered {got} vs box average {numeric} tol {BOX_AVERAGE_TOL}"
            );
        }
        // A whole period averages to zero; a vanishing box is the point sample.
        assert!(filtered_square_wave(0.3, 0.2, 0.4).abs() < 1e-12);
        assert_eq!(filtered_square_wave(0.05, 0.2, 0.0), 1.0);
        assert_eq!(filtered_square_wave(0.15, 0.2, 0.0), -1.0);
    }
    use crate::dataset::{load_dataset, write_nerfstudio};

    /// Ray-march step of the bowl test, metres: hits agree with the march within one step.
    const MARCH_STEP_M: f64 = 1e-4;
    /// Analytic hits lie on the solid's zero set up to f64 rounding of the quadratic.
    const ON_SURFACE_TOL_M: f64 = 1e-9;

    #[test]
    fn bowl_hits_are_the_first_points_inside_the_dented_solid() {
        use crate::surface::eval::solid_sdf;
        let scene = ProceduralScene::new(0).with_bowl(0);
        let obj = scene.objects.last().copied().unwrap();
        let solid = scene.solids(false).last().copied().unwrap();
        assert!(matches!(solid, Solid::DentedBox { .. }), "{solid:?}");
        let [lo, hi] = BOWL_BLOCK_M;
        let mut rng = parallax_core::Rng::new(5);
        let (mut on_dent, mut on_faces, mut misses) = (0, 0, 0);
        for _ in 0..400 {
            // From above the block at camera-ring elevations, aimed at a point of its top.
            let target = DVec3::new(
                rng.range(lo[0] - 0.05, hi[0] + 0.05),
                rng.range(lo[1] - 0.05, hi[1] + 0.05),
                rng.range(0.0, hi[2]),
            );
            let (az, el) = (
                rng.range(0.0, std::f64::consts::TAU),
                rng.range(25f64, 60.0).to_radians(),
            );
            let o = target + 2.0 * DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let d = (target - o).normalize();
            let hit = obj.shape.intersect(o, d);
            // The first march point inside the solid.
            let marched = (0..40_000)
                .map(|i| i as f64 * MARCH_STEP_M)
                .find(|&t| solid_sdf(&solid, o + d * t).0 < 0.0);
            match (hit, marched) {
                (Some((t, n)), Some(tm)) => {
                    assert!(
                        (t - tm).abs() <= MARCH_STEP_M,
                        "hit t {t} vs march {tm} step {MARCH_STEP_M}"
                    );
                    let p = o + d * t;
                    let (f, g) = solid_sdf(&solid, p);
                    assert!(f.abs() <= ON_SURFACE_TOL_M, "sdf {f} at the hit {p}");
                    assert!(n.dot(g) > 0.999, "normal {n} vs sdf gradient {g} at {p}");
                    assert!(n.dot(d) < 0.0, "normal {n} faces away from the ray {d}");
                    let ball = (p - DVec3::from_array(BOWL_DENT_CENTRE_M)).length();
                    if (ball - BOWL_DENT_RADIUS_M).abs() < ON_SURFACE_TOL_M {
                        on_dent += 1;
                    } else {
                        on_faces += 1;
                    }
                }
                (None, None) => misses += 1,
                (h, m) => panic!("intersect {h:?} vs march {m:?} along {o} + t {d}"),
            }
        }
        assert!(
            on_dent > 50 && on_faces > 50 && misses > 5,
            "dent {on_dent}, faces {on_faces}, misses {misses}"
        );
    }

    #[test]
    fn depth_reprojects_onto_surfaces() {
        let scene = ProceduralScene::new(0);
        let opts = SceneOptions {
            width: 24,
            height: 24,
            train_views: 3,
            test_views: 1,
            with_removable: true,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        assert_eq!((ds.train.len(), ds.test.len()), (3, 1));
        let v = &ds.train[0];
        let d = v.depth_m.as_ref().unwrap();
        let hits = d.data.iter().filter(|&&z| z > 0.0).count();
        assert!(
            hits > d.data.len() * 2 / 5,
            "only {hits} of {} pixels hit",
            d.data.len()
        );
        // Removable box is in view and its mask pixels lie inside the box in 3-D.
        let m = v.object_mask.as_ref().unwrap();
        let nm = m.data.iter().filter(|&&x| x > 0.5).count();
        assert!(nm > 0, "removable object not visible in view 0");
        let bx = scene.removable_box().padded(1e-6);
        for y in 0..24 {
            for x in 0..24 {
                if m.get(x, y, 0) > 0.5 {
                    let r = v.camera.ray(x as f64, y as f64).unwrap();
                    let p = r.origin + r.dir * (d.get(x, y, 0) as f64 / r.z_per_t);
                    assert!(bx.contains(p), "mask pixel ({x},{y}) at {p} outside {bx:?}");
                }
            }
        }
    }

    /// Depth PNGs quantise to 1 mm; colour PNGs to 1/255 (half a count after rounding).
    const DEPTH_TOL_M: f32 = 0.5e-3 + 1e-6;
    const COLOUR_TOL: f32 = 1.0 / 255.0 + 1e-6;

    #[test]
    fn nerfstudio_round_trip() {
        let scene = ProceduralScene::new(1);
        let opts = SceneOptions {
            width: 16,
            height: 12,
            train_views: 3,
            test_views: 2,
            with_removable: true,
            supersample: 1,
            ..Default::default()
        };
        let ds = scene.dataset(&opts).unwrap();
        let dir = crate::test_util::temp_dir("ns_rt");
        write_nerfstudio(&dir, &ds).unwrap();
        let back = load_dataset(&dir).unwrap();
        assert_eq!((back.train.len(), back.test.len()), (3, 2));
        assert_eq!(back.removable_box, ds.removable_box);
        for (a, b) in ds.train.iter().zip(&back.train) {
            assert_eq!(a.camera.lens.params.len(), b.camera.lens.params.len());
            for (p, q) in a.camera.lens.params.iter().zip(&b.camera.lens.params) {
                assert!((p - q).abs() < 1e-9, "intrinsics {p} vs {q}");
            }
            let (ca, cb) = (a.camera.centre(), b.camera.centre());
            assert!((ca - cb).length() < 1e-9, "centre {ca} vs {cb}");
            let (fa, fb) = (a.camera.forward(), b.camera.forward());
            assert!((fa - fb).length() < 1e-9, "forward {fa} vs {fb}");
            let da = a.depth_m.as_ref().unwrap();
            let db = b.depth_m.as_ref().unwrap();
            for (x, y) in da.data.iter().zip(&db.data) {
                assert!(
                    (x - y).abs() <= DEPTH_TOL_M,
                    "depth {x} vs {y} tol {DEPTH_TOL_M}"
                );
            }
            let (wa, wb) = (a.composited([1.0; 3]), b.composited([1.0; 3]));
            for (x, y) in wa.data.iter().zip(&wb.data) {
                assert!(
                    (x - y).abs() <= COLOUR_TOL,
                    "colour {x} vs {y} tol {COLOUR_TOL}"
                );
            }
            let (ma, mb) = (
                a.object_mask.as_ref().unwrap(),
                b.object_mask.as_ref().unwrap(),
            );
            assert_eq!(ma.data, mb.data);
            assert!(b.clean_rgb.is_some() && b.clean_depth_m.is_some());
        }
    }
}
