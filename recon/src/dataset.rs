//! Reconstruction datasets: nerfstudio `transforms.json` (with Parallax's extension fields) and
//! Blender/NeRF-synthetic `transforms_{train,test}.json`.
//!
//! # nerfstudio fields read
//! Top level (any may also appear per frame, overriding the top level): `fl_x fl_y cx cy w h`,
//! `k1 k2 k3 k4 p1 p2`, `camera_model` (`PINHOLE`, `OPENCV` → mrcal OPENCV5 `k1 k2 p1 p2 k3`,
//! `OPENCV_FISHEYE` → KB4 `k1..k4`), `depth_unit_scale_factor` (metres per depth-PNG count,
//! default 1e-3). nerfstudio puts pixel centres at `i + 0.5`; Parallax at integers, so
//! `cx_parallax = cx - 0.5` (same for `cy`). Per frame: `file_path`, `transform_matrix`
//! (camera-to-world, OpenGL axes: x right, y up, z backward), `mask_path` (nerfstudio
//! semantics: 0 = ignore the pixel), `depth_file_path` (16-bit PNG of **z-depth**, 0 = invalid).
//!
//! # Parallax extension fields (all optional; written by the simulator)
//! * frame `parallax_clean_file_path`: the same view rendered without the removable object
//!   (ground truth for removal), RGB or RGBA PNG.
//! * frame `parallax_clean_depth_file_path`: its z-depth, same encoding as `depth_file_path`.
//! * frame `parallax_object_mask_path`: user mask of the object to remove (nonzero = object).
//! * frame `parallax_split`: `"train"` or `"test"`. Without it every 8th frame is a test frame
//!   (the protocol of Weder et al.'s synthetic set).
//! * frame `parallax_dynamic_mask_path`: ground-truth mask of moving objects in this frame
//!   (nonzero = moving object); used only to score dynamic-object masks.
//! * frame `parallax_camera_id`: which physical camera took the frame (frames of one camera
//!   at several times form a temporal stack; without it, frames with identical intrinsics and
//!   pose are grouped).
//! * frame `parallax_timestamp_ns` (capture clock, ns) and `parallax_frameset` (index of the
//!   synchronised capture).
//! * top level `parallax_removable_box: {"min": [x,y,z], "max": [x,y,z]}`: world-frame
//!   axis-aligned box around the object to remove (metres).
//! * top level `parallax_scene_box: {"min": .., "max": ..}`: world-frame bounds of the scene
//!   (the radiance field's grid). Without it the bounds are estimated (see [`estimate_scene_box`]).
//! * top level `parallax_background: [r, g, b]`: colour behind the scene in [0,1] (default white).
//!
//! # Blender / NeRF-synthetic
//! `camera_angle_x` (horizontal field of view, rad) gives `f = w / 2 / tan(angle / 2)`, principal
//! point at the image centre; `file_path` may omit `.png`. Images are RGBA (alpha used as is) or
//! RGB composited on white with `mask_path` holding the alpha (the files in bench/nerf). The
//! background is white and the scene box `[-1.5, 1.5]^3`.

use std::path::{Path, PathBuf};

use glam::DVec3;
use parallax_calib::{Lens, LensModelKind};
use parallax_core::ImageF32;
use serde::{Deserialize, Serialize};

use crate::camera::{opengl_from_world_from_cam, world_from_cam_from_opengl, Camera};
use crate::error::{ReconError, Result};
use crate::io::{read_png, write_depth_png, write_png_u8, write_png_unit};

/// An axis-aligned box in world coordinates (metres).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Largest coordinate a scene may use, metres (1000 km): far beyond any capture, and small
/// enough that grid sizes derived from it stay finite.
pub const MAX_SCENE_COORD_M: f64 = 1e6;
/// How far `RᵀR` of a `transform_matrix` may be from identity (largest entry): poses written
/// with 6 significant digits are within 1e-5; 1e-3 also admits float32 round trips.
pub const ROTATION_ORTHONORMAL_TOL: f64 = 1e-3;

impl Aabb {
    /// Refuses a box with a non-finite or huge corner, or `min >= max` on some axis.
    pub fn check(&self) -> std::result::Result<(), String> {
        for k in 0..3 {
            let (lo, hi) = (self.min[k], self.max[k]);
            if !(lo.is_finite() && hi.is_finite()) {
                return Err(format!("axis {k}: min {lo} / max {hi} must be finite"));
            }
            if lo.abs() > MAX_SCENE_COORD_M || hi.abs() > MAX_SCENE_COORD_M {
                return Err(format!(
                    "axis {k}: min {lo} / max {hi} beyond ±{MAX_SCENE_COORD_M} m"
                ));
            }
            if !(lo < hi) {
                return Err(format!("axis {k}: min {lo} must be below max {hi}"));
            }
        }
        Ok(())
    }

    pub fn min_v(&self) -> DVec3 {
        DVec3::from(self.min)
    }
    pub fn max_v(&self) -> DVec3 {
        DVec3::from(self.max)
    }
    pub fn contains(&self, p: DVec3) -> bool {
        (0..3).all(|k| p[k] >= self.min[k] && p[k] <= self.max[k])
    }
    /// Grows the box by `margin` metres on every side.
    pub fn padded(&self, margin: f64) -> Aabb {
        Aabb {
            min: (self.min_v() - DVec3::splat(margin)).to_array(),
            max: (self.max_v() + DVec3::splat(margin)).to_array(),
        }
    }
    /// The 8 corners.
    pub fn corners(&self) -> [DVec3; 8] {
        let mut out = [DVec3::ZERO; 8];
        for (i, c) in out.iter_mut().enumerate() {
            *c = DVec3::new(
                if i & 1 == 0 { self.min[0] } else { self.max[0] },
                if i & 2 == 0 { self.min[1] } else { self.max[1] },
                if i & 4 == 0 { self.min[2] } else { self.max[2] },
            );
        }
        out
    }
    /// Entry and exit distances of the ray `o + t d` (slab method); `None` if it misses.
    pub fn intersect(&self, o: DVec3, d: DVec3) -> Option<(f64, f64)> {
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        for k in 0..3 {
            let inv = 1.0 / d[k];
            let (a, b) = ((self.min[k] - o[k]) * inv, (self.max[k] - o[k]) * inv);
            let (a, b) = if a <= b { (a, b) } else { (b, a) };
            // NaN from 0 * inf (ray in the slab plane) is ignored by max/min.
            t0 = t0.max(a);
            t1 = t1.min(b);
        }
        (t1 >= t0.max(0.0)).then_some((t0.max(0.0), t1))
    }
}

/// Which split a frame belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

/// Per-camera intrinsics fields shared by the top level and frames.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsJson {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_model: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fl_x: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fl_y: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cx: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cy: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub h: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k1: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k2: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k3: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k4: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p1: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p2: Option<f64>,
}

impl IntrinsicsJson {
    fn or(&self, top: &IntrinsicsJson) -> IntrinsicsJson {
        IntrinsicsJson {
            camera_model: self.camera_model.clone().or(top.camera_model.clone()),
            fl_x: self.fl_x.or(top.fl_x),
            fl_y: self.fl_y.or(top.fl_y),
            cx: self.cx.or(top.cx),
            cy: self.cy.or(top.cy),
            w: self.w.or(top.w),
            h: self.h.or(top.h),
            k1: self.k1.or(top.k1),
            k2: self.k2.or(top.k2),
            k3: self.k3.or(top.k3),
            k4: self.k4.or(top.k4),
            p1: self.p1.or(top.p1),
            p2: self.p2.or(top.p2),
        }
    }
}

/// One frame of a `transforms.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameJson {
    pub file_path: String,
    /// Camera-to-world, OpenGL axes, row-major.
    pub transform_matrix: [[f64; 4]; 4],
    #[serde(flatten)]
    pub intrinsics: IntrinsicsJson,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_file_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_clean_file_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_clean_depth_file_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_object_mask_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_split: Option<Split>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_dynamic_mask_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_camera_id: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_timestamp_ns: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_frameset: Option<u32>,
}

/// A whole `transforms.json` (nerfstudio or Blender), with Parallax's extensions.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformsJson {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_angle_x: Option<f64>,
    #[serde(flatten)]
    pub intrinsics: IntrinsicsJson,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_unit_scale_factor: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_removable_box: Option<Aabb>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_scene_box: Option<Aabb>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallax_background: Option<[f32; 3]>,
    pub frames: Vec<FrameJson>,
}

/// One view: camera, colour and optional depth, masks and object-free ground truth.
#[derive(Clone, Debug)]
pub struct View {
    pub name: String,
    pub camera: Camera,
    /// Colour premultiplied by `alpha` (3 channels, [0,1]); equal to the colour when opaque.
    pub rgb_premul: ImageF32,
    /// Coverage (1 channel); `None` = opaque everywhere (no random-background training).
    pub alpha: Option<ImageF32>,
    /// z-depth in metres (1 channel), 0 = invalid.
    pub depth_m: Option<ImageF32>,
    /// nerfstudio mask: 0 = ignore the pixel.
    pub valid: Option<ImageF32>,
    /// User mask of the object to remove (1 = object).
    pub object_mask: Option<ImageF32>,
    /// Object-free ground truth, composited on the dataset background.
    pub clean_rgb: Option<ImageF32>,
    /// Object-free z-depth, metres, 0 = invalid.
    pub clean_depth_m: Option<ImageF32>,
    /// Ground-truth mask of moving objects in this frame (1 = moving object); scoring only.
    pub dynamic_mask: Option<ImageF32>,
    /// Physical camera that took the frame (temporal stacks of a static array).
    pub camera_id: Option<String>,
    /// Capture time (capture clock), ns.
    pub timestamp_ns: Option<i64>,
    /// Index of the synchronised capture the frame belongs to.
    pub frameset: Option<u32>,
}

impl View {
    /// Colour composited over a constant background.
    pub fn composited(&self, bg: [f32; 3]) -> ImageF32 {
        let mut out = self.rgb_premul.clone();
        if let Some(a) = &self.alpha {
            for (i, px) in out.data.chunks_exact_mut(3).enumerate() {
                let t = 1.0 - a.data[i];
                for c in 0..3 {
                    px[c] += t * bg[c];
                }
            }
        }
        out
    }
}

/// A dataset ready for training and evaluation.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub train: Vec<View>,
    pub test: Vec<View>,
    /// Colour behind the scene in the images.
    pub background: [f32; 3],
    /// World bounds for the radiance field.
    pub scene_box: Aabb,
    pub removable_box: Option<Aabb>,
}

/// Metres per count in depth PNGs when `depth_unit_scale_factor` is absent (millimetres).
pub const DEFAULT_DEPTH_UNIT_M: f64 = 1e-3;
/// Frames per test frame when `parallax_split` is absent (Weder et al.'s synthetic protocol).
pub const TEST_EVERY: usize = 8;
/// Blender/NeRF-synthetic objects fit in this cube (half-size, scene units).
const BLENDER_HALF_SIZE: f64 = 1.5;

fn lens_from(intr: &IntrinsicsJson, w: u32, h: u32, path: &Path) -> Result<Lens> {
    let (fx, fy) = match (intr.fl_x, intr.fl_y) {
        (Some(fx), fy) => (fx, fy.unwrap_or(fx)),
        _ => return Err(ReconError::dataset(path, "no fl_x and no camera_angle_x")),
    };
    // nerfstudio: pixel centres at i + 0.5.
    let cx = intr.cx.unwrap_or(w as f64 * 0.5) - 0.5;
    let cy = intr.cy.unwrap_or(h as f64 * 0.5) - 0.5;
    let k = |v: Option<f64>| v.unwrap_or(0.0);
    let model = intr
        .camera_model
        .as_deref()
        .unwrap_or("PINHOLE")
        .to_ascii_uppercase();
    let lens = match model.as_str() {
        "PINHOLE" | "SIMPLE_PINHOLE" => Lens::new(LensModelKind::Pinhole, vec![fx, fy, cx, cy])?,
        "OPENCV" | "SIMPLE_RADIAL" | "RADIAL" => {
            let all_zero = [intr.k1, intr.k2, intr.k3, intr.p1, intr.p2]
                .iter()
                .all(|v| k(*v) == 0.0);
            if all_zero {
                Lens::new(LensModelKind::Pinhole, vec![fx, fy, cx, cy])?
            } else {
                Lens::new(
                    LensModelKind::OpenCv5,
                    vec![
                        fx,
                        fy,
                        cx,
                        cy,
                        k(intr.k1),
                        k(intr.k2),
                        k(intr.p1),
                        k(intr.p2),
                        k(intr.k3),
                    ],
                )?
            }
        }
        "OPENCV_FISHEYE" => Lens::new(
            LensModelKind::Kb4,
            vec![
                fx,
                fy,
                cx,
                cy,
                k(intr.k1),
                k(intr.k2),
                k(intr.k3),
                k(intr.k4),
            ],
        )?,
        other => {
            return Err(ReconError::dataset(
                path,
                format!("camera_model `{other}` is not supported"),
            ))
        }
    };
    Ok(lens)
}

fn resolve_image_path(base: &Path, rel: &str) -> PathBuf {
    let p = base.join(rel);
    if p.exists() || p.extension().is_some_and(|e| e == "png") {
        return p;
    }
    let with = base.join(format!("{rel}.png"));
    if with.exists() {
        with
    } else {
        p
    }
}

fn channel(img: &ImageF32, c: u32) -> ImageF32 {
    ImageF32 {
        width: img.width,
        height: img.height,
        channels: 1,
        data: img
            .data
            .chunks_exact(img.channels as usize)
            .map(|p| p[c as usize])
            .collect(),
    }
}

fn rgb_of(img: &ImageF32) -> ImageF32 {
    let n = img.channels as usize;
    let data = img
        .data
        .chunks_exact(n)
        .flat_map(|p| {
            if n >= 3 {
                [p[0], p[1], p[2]]
            } else {
                [p[0]; 3]
            }
        })
        .collect();
    ImageF32 {
        width: img.width,
        height: img.height,
        channels: 3,
        data,
    }
}

fn read_mask(path: &Path) -> Result<ImageF32> {
    Ok(channel(&read_png(path)?.to_unit_f32(), 0))
}

fn read_depth(path: &Path, metres_per_unit: f64) -> Result<ImageF32> {
    let mut d = channel(&read_png(path)?.to_raw_f32(), 0);
    for v in &mut d.data {
        *v *= metres_per_unit as f32;
    }
    Ok(d)
}

/// Reads colour as (premultiplied RGB, alpha). RGBA uses its alpha; RGB with an alpha file
/// (`alpha_path`) is taken as composited on `bg` and un-composited.
fn read_colour(
    path: &Path,
    alpha_path: Option<&Path>,
    bg: [f32; 3],
) -> Result<(ImageF32, Option<ImageF32>)> {
    let img = read_png(path)?.to_unit_f32();
    let mut rgb = rgb_of(&img);
    if img.channels == 4 || img.channels == 2 {
        let a = channel(&img, img.channels - 1);
        for (px, &av) in rgb.data.chunks_exact_mut(3).zip(&a.data) {
            for v in px.iter_mut() {
                *v *= av;
            }
        }
        return Ok((rgb, Some(a)));
    }
    if let Some(ap) = alpha_path {
        let a = read_mask(ap)?;
        if (a.width, a.height) != (rgb.width, rgb.height) {
            return Err(ReconError::dataset(ap, "alpha size differs from image"));
        }
        for (px, &av) in rgb.data.chunks_exact_mut(3).zip(&a.data) {
            for c in 0..3 {
                px[c] = (px[c] - (1.0 - av) * bg[c]).max(0.0);
            }
        }
        return Ok((rgb, Some(a)));
    }
    Ok((rgb, None))
}

fn composite_on(img: &ImageF32, bg: [f32; 3]) -> ImageF32 {
    if img.channels != 4 {
        return rgb_of(img);
    }
    let data = img
        .data
        .chunks_exact(4)
        .flat_map(|p| {
            let a = p[3];
            [0, 1, 2].map(|c| p[c] * a + (1.0 - a) * bg[c])
        })
        .collect();
    ImageF32 {
        width: img.width,
        height: img.height,
        channels: 3,
        data,
    }
}

fn read_json(path: &Path) -> Result<TransformsJson> {
    parse_transforms(&parallax_core::limits::read_text(path)?, path)
}

/// Parses and checks transforms.json text (`path` names it in errors): every matrix, focal
/// length and box is checked before any image is read.
pub fn parse_transforms(text: &str, path: &Path) -> Result<TransformsJson> {
    let tj: TransformsJson = serde_json::from_str(text).map_err(|source| ReconError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    check_transforms(path, &tj)?;
    Ok(tj)
}

/// A camera-to-world matrix: finite, last row `[0 0 0 1]`, rotation part orthonormal with
/// determinant +1 (within [`ROTATION_ORTHONORMAL_TOL`]), translation within
/// ±[`MAX_SCENE_COORD_M`].
pub fn check_transform_matrix(m: &[[f64; 4]; 4]) -> std::result::Result<(), String> {
    if let Some(v) = m.iter().flatten().find(|v| !v.is_finite()) {
        return Err(format!("transform_matrix holds {v}"));
    }
    let tol = ROTATION_ORTHONORMAL_TOL;
    let last = m[3];
    if (0..3).any(|k| last[k].abs() > tol) || (last[3] - 1.0).abs() > tol {
        return Err(format!(
            "transform_matrix last row {last:?} is not [0, 0, 0, 1]"
        ));
    }
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|r| m[r][i] * m[r][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > tol {
                return Err(format!(
                    "transform_matrix rotation is not orthonormal (column {i}·column {j} = {dot:.6})"
                ));
            }
        }
    }
    let r = glam::DMat3::from_cols_array_2d(&[
        [m[0][0], m[1][0], m[2][0]],
        [m[0][1], m[1][1], m[2][1]],
        [m[0][2], m[1][2], m[2][2]],
    ]);
    if r.determinant() < 0.0 {
        return Err("transform_matrix rotation is a reflection (determinant -1)".into());
    }
    if let Some(t) = (0..3)
        .map(|k| m[k][3])
        .find(|t| t.abs() > MAX_SCENE_COORD_M)
    {
        return Err(format!(
            "transform_matrix translation {t} m is beyond ±{MAX_SCENE_COORD_M} m"
        ));
    }
    Ok(())
}

fn check_intrinsics(intr: &IntrinsicsJson) -> std::result::Result<(), String> {
    for (name, v) in [("fl_x", intr.fl_x), ("fl_y", intr.fl_y)] {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("`{name}` = {v} must be a positive focal length"));
            }
        }
    }
    for (name, v) in [
        ("cx", intr.cx),
        ("cy", intr.cy),
        ("k1", intr.k1),
        ("k2", intr.k2),
        ("k3", intr.k3),
        ("k4", intr.k4),
        ("p1", intr.p1),
        ("p2", intr.p2),
    ] {
        if let Some(v) = v {
            if !v.is_finite() {
                return Err(format!("`{name}` = {v} must be finite"));
            }
        }
    }
    if let (Some(w), Some(h)) = (intr.w, intr.h) {
        parallax_core::limits::check_pixels(Path::new("transforms.json"), w.into(), h.into())
            .map_err(|e| format!("`w`, `h`: {e}"))?;
        if w == 0 || h == 0 {
            return Err(format!("`w` x `h` = {w}x{h} is empty"));
        }
    }
    Ok(())
}

/// Every number of a transforms.json that later code trusts, checked before any image is read;
/// errors name the file and the frame (its index and `file_path`).
fn check_transforms(path: &Path, tj: &TransformsJson) -> Result<()> {
    check_intrinsics(&tj.intrinsics).map_err(|m| ReconError::dataset(path, m))?;
    if let Some(a) = tj.camera_angle_x {
        if !(a.is_finite() && a > 0.0 && a < std::f64::consts::PI) {
            return Err(ReconError::dataset(
                path,
                format!("`camera_angle_x` = {a} must be in (0, π) radians"),
            ));
        }
    }
    if let Some(d) = tj.depth_unit_scale_factor {
        if !(d.is_finite() && d > 0.0) {
            return Err(ReconError::dataset(
                path,
                format!("`depth_unit_scale_factor` = {d} must be > 0"),
            ));
        }
    }
    for (name, b) in [
        ("parallax_scene_box", &tj.parallax_scene_box),
        ("parallax_removable_box", &tj.parallax_removable_box),
    ] {
        if let Some(b) = b {
            b.check()
                .map_err(|m| ReconError::dataset(path, format!("`{name}`: {m}")))?;
        }
    }
    for (i, f) in tj.frames.iter().enumerate() {
        let frame =
            |m: String| ReconError::dataset(path, format!("frame {i} (`{}`): {m}", f.file_path));
        check_transform_matrix(&f.transform_matrix).map_err(frame)?;
        check_intrinsics(&f.intrinsics).map_err(frame)?;
    }
    Ok(())
}

fn load_frames(
    json_path: &Path,
    tj: &TransformsJson,
    blender: bool,
    bg: [f32; 3],
) -> Result<Vec<(View, Option<Split>)>> {
    let base = json_path.parent().unwrap_or(Path::new("."));
    let unit = tj.depth_unit_scale_factor.unwrap_or(DEFAULT_DEPTH_UNIT_M);
    let mut out = Vec::with_capacity(tj.frames.len());
    for f in &tj.frames {
        let img_path = resolve_image_path(base, &f.file_path);
        let alpha_path = if blender {
            f.mask_path.as_ref().map(|m| resolve_image_path(base, m))
        } else {
            None
        };
        let (rgb_premul, alpha) = read_colour(&img_path, alpha_path.as_deref(), bg)?;
        let (w, h) = (rgb_premul.width, rgb_premul.height);
        let mut intr = f.intrinsics.or(&tj.intrinsics);
        if let (Some(w0), Some(h0)) = (intr.w, intr.h) {
            if (w0, h0) != (w, h) {
                return Err(ReconError::dataset(
                    &img_path,
                    format!("image is {w}x{h}, transforms.json says {w0}x{h0}"),
                ));
            }
        }
        if intr.fl_x.is_none() {
            if let Some(angle) = tj.camera_angle_x {
                let f = 0.5 * w as f64 / (0.5 * angle).tan();
                intr.fl_x = Some(f);
                intr.fl_y = Some(f);
            }
        }
        let lens = lens_from(&intr, w, h, json_path)?;
        let camera = Camera {
            lens,
            width: w,
            height: h,
            world_from_cam: world_from_cam_from_opengl(&f.transform_matrix),
        };
        let valid = match (&f.mask_path, blender) {
            (Some(m), false) => Some(read_mask(&resolve_image_path(base, m))?),
            _ => None,
        };
        let opt_depth = |p: &Option<String>| -> Result<Option<ImageF32>> {
            p.as_ref()
                .map(|p| read_depth(&resolve_image_path(base, p), unit))
                .transpose()
        };
        let clean_rgb = f
            .parallax_clean_file_path
            .as_ref()
            .map(|p| {
                read_png(&resolve_image_path(base, p)).map(|i| composite_on(&i.to_unit_f32(), bg))
            })
            .transpose()?;
        let binary_mask = |p: &Option<String>| -> Result<Option<ImageF32>> {
            p.as_ref()
                .map(|p| {
                    read_mask(&resolve_image_path(base, p)).map(|mut m| {
                        m.data
                            .iter_mut()
                            .for_each(|v| *v = if *v > 0.0 { 1.0 } else { 0.0 });
                        m
                    })
                })
                .transpose()
        };
        let object_mask = binary_mask(&f.parallax_object_mask_path)?;
        let dynamic_mask = binary_mask(&f.parallax_dynamic_mask_path)?;
        let name = Path::new(&f.file_path)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| format!("frame_{}", out.len()));
        out.push((
            View {
                name,
                camera,
                rgb_premul,
                alpha,
                depth_m: opt_depth(&f.depth_file_path)?,
                valid,
                object_mask,
                clean_rgb,
                clean_depth_m: opt_depth(&f.parallax_clean_depth_file_path)?,
                dynamic_mask,
                camera_id: f.parallax_camera_id.clone(),
                timestamp_ns: f.parallax_timestamp_ns,
                frameset: f.parallax_frameset,
            },
            f.parallax_split,
        ));
    }
    Ok(out)
}

/// Scene bounds when the dataset gives none: the box around the back-projected depth (if any),
/// else a cube around the point nearest to all optical axes with half-size 0.6 × the mean
/// camera distance to it.
pub fn estimate_scene_box(views: &[View]) -> Aabb {
    let mut lo = DVec3::splat(f64::INFINITY);
    let mut hi = DVec3::splat(f64::NEG_INFINITY);
    let mut any = false;
    for v in views {
        let Some(d) = &v.depth_m else { continue };
        let step = (v.camera.width.max(v.camera.height) / 32).max(1);
        for y in (0..v.camera.height).step_by(step as usize) {
            for x in (0..v.camera.width).step_by(step as usize) {
                let z = d.get(x, y, 0) as f64;
                if z <= 0.0 {
                    continue;
                }
                if let Some(r) = v.camera.ray(x as f64, y as f64) {
                    let p = r.origin + r.dir * (z / r.z_per_t);
                    lo = lo.min(p);
                    hi = hi.max(p);
                    any = true;
                }
            }
        }
    }
    if any {
        let pad = 0.05 * (hi - lo).length();
        return Aabb {
            min: (lo - DVec3::splat(pad)).to_array(),
            max: (hi + DVec3::splat(pad)).to_array(),
        };
    }
    // Least-squares point nearest to all optical axes: Σ (I - d dᵀ) p = Σ (I - d dᵀ) c.
    let mut a = glam::DMat3::ZERO;
    let mut b = DVec3::ZERO;
    for v in views {
        let d = v.camera.forward();
        let c = v.camera.centre();
        let m = glam::DMat3::IDENTITY - glam::DMat3::from_cols(d * d.x, d * d.y, d * d.z);
        a += m;
        b += m * c;
    }
    let centre = if a.determinant().abs() > 1e-9 {
        a.inverse() * b
    } else {
        DVec3::ZERO
    };
    let dist = views
        .iter()
        .map(|v| (v.camera.centre() - centre).length())
        .sum::<f64>()
        / views.len().max(1) as f64;
    let half = 0.6 * dist.max(1e-3);
    Aabb {
        min: (centre - DVec3::splat(half)).to_array(),
        max: (centre + DVec3::splat(half)).to_array(),
    }
}

/// Loads a dataset from a folder holding `transforms.json` (nerfstudio) or
/// `transforms_train.json` + `transforms_test.json` (Blender), or from a path to a
/// `transforms.json` itself.
pub fn load_dataset(path: &Path) -> Result<Dataset> {
    let white = [1.0f32; 3];
    let (json_path, blender_dir) = if path.is_file() {
        (path.to_path_buf(), None)
    } else if path.join("transforms.json").is_file() {
        (path.join("transforms.json"), None)
    } else if path.join("transforms_train.json").is_file() {
        (path.join("transforms_train.json"), Some(path.to_path_buf()))
    } else {
        return Err(ReconError::dataset(
            path,
            "no transforms.json or transforms_train.json",
        ));
    };
    if let Some(dir) = blender_dir {
        let tj = read_json(&json_path)?;
        let train: Vec<View> = load_frames(&json_path, &tj, true, white)?
            .into_iter()
            .map(|(v, _)| v)
            .collect();
        let test_path = dir.join("transforms_test.json");
        let test = if test_path.is_file() {
            let tt = read_json(&test_path)?;
            load_frames(&test_path, &tt, true, white)?
                .into_iter()
                .map(|(v, _)| v)
                .collect()
        } else {
            Vec::new()
        };
        let bg = tj.parallax_background.unwrap_or(white);
        let h = BLENDER_HALF_SIZE;
        return Ok(Dataset {
            train,
            test,
            background: bg,
            scene_box: tj.parallax_scene_box.unwrap_or(Aabb {
                min: [-h; 3],
                max: [h; 3],
            }),
            removable_box: tj.parallax_removable_box,
        });
    }
    let tj = read_json(&json_path)?;
    let blender = tj.camera_angle_x.is_some() && tj.intrinsics.fl_x.is_none();
    let bg = tj.parallax_background.unwrap_or(white);
    let frames = load_frames(&json_path, &tj, blender, bg)?;
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for (i, (v, split)) in frames.into_iter().enumerate() {
        let is_test = match split {
            Some(s) => s == Split::Test,
            None => i % TEST_EVERY == TEST_EVERY - 1,
        };
        if is_test {
            test.push(v)
        } else {
            train.push(v)
        }
    }
    if train.is_empty() {
        return Err(ReconError::dataset(&json_path, "no training frames"));
    }
    let scene_box = tj
        .parallax_scene_box
        .unwrap_or_else(|| estimate_scene_box(&train));
    scene_box.check().map_err(|m| {
        ReconError::dataset(
            &json_path,
            format!(
                "scene box estimated from the cameras and depth: {m}; give `parallax_scene_box`"
            ),
        )
    })?;
    Ok(Dataset {
        train,
        test,
        background: bg,
        scene_box,
        removable_box: tj.parallax_removable_box,
    })
}

/// Writes a dataset as nerfstudio `transforms.json` with Parallax's extension fields: colour as
/// RGBA PNG when the view has alpha, depth as 16-bit mm PNG, clean renders and object masks when
/// present. Lenses must be PINHOLE (the writer is for synthetic scenes).
pub fn write_nerfstudio(dir: &Path, ds: &Dataset) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| ReconError::io(dir, e))?;
    let mut frames = Vec::new();
    for (split, views) in [(Split::Train, &ds.train), (Split::Test, &ds.test)] {
        for v in views {
            let cam = &v.camera;
            if cam.lens.kind != LensModelKind::Pinhole {
                return Err(ReconError::Config(format!(
                    "write_nerfstudio: view {} has lens {:?}; only PINHOLE is written",
                    v.name, cam.lens.kind
                )));
            }
            let p = &cam.lens.params;
            let rel = |kind: &str| format!("{kind}/{}.png", v.name);
            let img_rel = rel("images");
            match &v.alpha {
                Some(a) => {
                    let mut rgba = parallax_core::ImageU8::new(cam.width, cam.height, 4);
                    for i in 0..a.data.len() {
                        let av = a.data[i];
                        for c in 0..3 {
                            let straight = if av > 0.0 {
                                v.rgb_premul.data[3 * i + c] / av
                            } else {
                                0.0
                            };
                            rgba.data[4 * i + c] = (straight.clamp(0.0, 1.0) * 255.0).round() as u8;
                        }
                        rgba.data[4 * i + 3] = (av.clamp(0.0, 1.0) * 255.0).round() as u8;
                    }
                    write_png_u8(&dir.join(&img_rel), &rgba)?;
                }
                None => write_png_unit(&dir.join(&img_rel), &v.rgb_premul)?,
            }
            let mut f = FrameJson {
                file_path: img_rel,
                transform_matrix: opengl_from_world_from_cam(&cam.world_from_cam),
                intrinsics: IntrinsicsJson {
                    fl_x: Some(p[0]),
                    fl_y: Some(p[1]),
                    cx: Some(p[2] + 0.5),
                    cy: Some(p[3] + 0.5),
                    w: Some(cam.width),
                    h: Some(cam.height),
                    ..Default::default()
                },
                parallax_split: Some(split),
                ..Default::default()
            };
            if let Some(d) = &v.depth_m {
                let r = rel("depth");
                write_depth_png(&dir.join(&r), d, DEFAULT_DEPTH_UNIT_M as f32)?;
                f.depth_file_path = Some(r);
            }
            if let Some(c) = &v.clean_rgb {
                let r = rel("clean");
                write_png_unit(&dir.join(&r), c)?;
                f.parallax_clean_file_path = Some(r);
            }
            if let Some(d) = &v.clean_depth_m {
                let r = rel("clean_depth");
                write_depth_png(&dir.join(&r), d, DEFAULT_DEPTH_UNIT_M as f32)?;
                f.parallax_clean_depth_file_path = Some(r);
            }
            if let Some(m) = &v.object_mask {
                let r = rel("object_masks");
                write_png_unit(&dir.join(&r), m)?;
                f.parallax_object_mask_path = Some(r);
            }
            if let Some(m) = &v.dynamic_mask {
                let r = rel("dynamic_masks");
                write_png_unit(&dir.join(&r), m)?;
                f.parallax_dynamic_mask_path = Some(r);
            }
            f.parallax_camera_id = v.camera_id.clone();
            f.parallax_timestamp_ns = v.timestamp_ns;
            f.parallax_frameset = v.frameset;
            frames.push(f);
        }
    }
    let tj = TransformsJson {
        intrinsics: IntrinsicsJson {
            camera_model: Some("PINHOLE".into()),
            ..Default::default()
        },
        depth_unit_scale_factor: Some(DEFAULT_DEPTH_UNIT_M),
        parallax_removable_box: ds.removable_box,
        parallax_scene_box: Some(ds.scene_box),
        parallax_background: Some(ds.background),
        frames,
        ..Default::default()
    };
    let path = dir.join("transforms.json");
    let text = serde_json::to_string_pretty(&tj).map_err(|source| ReconError::Json {
        path: path.clone(),
        source,
    })?;
    std::fs::write(&path, text).map_err(|e| ReconError::io(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_extension_fields() {
        let text = r#"{
            "fl_x": 100, "fl_y": 101, "cx": 32, "cy": 24, "w": 64, "h": 48,
            "camera_model": "OPENCV", "k1": 0.1, "k2": -0.01, "p1": 0.001, "p2": 0.0,
            "depth_unit_scale_factor": 0.001,
            "parallax_removable_box": {"min": [-0.1, -0.2, 0.0], "max": [0.1, 0.2, 0.3]},
            "frames": [{
                "file_path": "images/a.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],
                "mask_path": "m.png", "depth_file_path": "d.png",
                "parallax_clean_file_path": "c.png", "parallax_clean_depth_file_path": "cd.png",
                "parallax_split": "test", "rotation": 0.1
            }]
        }"#;
        let tj: TransformsJson = serde_json::from_str(text).unwrap();
        assert_eq!(tj.intrinsics.fl_y, Some(101.0));
        assert_eq!(tj.intrinsics.camera_model.as_deref(), Some("OPENCV"));
        let b = tj.parallax_removable_box.unwrap();
        assert_eq!(b.max, [0.1, 0.2, 0.3]);
        let f = &tj.frames[0];
        assert_eq!(f.parallax_split, Some(Split::Test));
        assert_eq!(f.parallax_clean_depth_file_path.as_deref(), Some("cd.png"));
        let lens = lens_from(&tj.intrinsics, 64, 48, Path::new("x")).unwrap();
        assert_eq!(lens.kind, LensModelKind::OpenCv5);
        assert_eq!(
            lens.params,
            vec![100.0, 101.0, 31.5, 23.5, 0.1, -0.01, 0.001, 0.0, 0.0]
        );
    }

    /// Issue 13 cases 4 and 10: bad matrices, focal lengths and boxes are refused from the
    /// JSON, naming the file and the frame, before any image is read.
    #[test]
    fn transforms_refuses_bad_matrices_focals_and_boxes() {
        let doc = |top: &str, m: &str| {
            format!(
                r#"{{"fl_x": 100, "w": 64, "h": 48 {top},
                    "frames": [{{"file_path": "ok.png", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}},
                               {{"file_path": "bad.png", "transform_matrix": {m}}}]}}"#
            )
        };
        let id = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
        let p = Path::new("scene/transforms.json");
        assert!(parse_transforms(&doc("", id), p).is_ok());
        for (m, want) in [
            ("[[0,0,0,0],[0,0,0,0],[0,0,0,0],[0,0,0,0]]", "last row"),
            ("[[0,0,0,0],[0,0,0,0],[0,0,0,0],[0,0,0,1]]", "orthonormal"),
            (
                "[[1,0,0,1e300],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
                "translation",
            ),
            ("[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "orthonormal"),
            ("[[-1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "reflection"),
            ("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]", "last row"),
        ] {
            let e = parse_transforms(&doc("", m), p).unwrap_err().to_string();
            assert!(
                e.contains("scene/transforms.json")
                    && e.contains("frame 1")
                    && e.contains("bad.png")
                    && e.contains(want),
                "{m}: {e}"
            );
        }
        for top in [
            r#", "fl_y": -5"#,
            r#", "fl_y": 0"#,
            r#", "parallax_scene_box": {"min": [1,1,1], "max": [-1,-1,-1]}"#,
            r#", "parallax_removable_box": {"min": [0,0,0], "max": [1e300,1,1]}"#,
            r#", "w": 20000, "h": 20000"#,
        ] {
            let text = doc(top, id).replacen(
                r#", "w": 64, "h": 48"#,
                "",
                usize::from(top.contains("\"w\"")),
            );
            assert!(parse_transforms(&text, p).is_err(), "accepted {top}");
        }
        let neg = doc("", id).replacen(r#""fl_x": 100"#, r#""fl_x": -100"#, 1);
        let e = parse_transforms(&neg, p).unwrap_err().to_string();
        assert!(e.contains("fl_x"), "{e}");
    }

    #[test]
    fn aabb_intersection() {
        let b = Aabb {
            min: [-1.0; 3],
            max: [1.0; 3],
        };
        let (t0, t1) = b.intersect(DVec3::new(-3.0, 0.0, 0.0), DVec3::X).unwrap();
        assert!(
            (t0 - 2.0).abs() < 1e-12 && (t1 - 4.0).abs() < 1e-12,
            "{t0} {t1}"
        );
        assert!(b.intersect(DVec3::new(-3.0, 2.0, 0.0), DVec3::X).is_none());
        let (t0, _) = b.intersect(DVec3::ZERO, DVec3::Y).unwrap();
        assert_eq!(t0, 0.0);
    }

    /// 8-bit rounding of the alpha/colour PNGs: half a count.
    const PNG_TOL: f32 = 0.5 / 255.0 + 1e-6;

    #[test]
    fn loads_bench_lego_when_present() {
        let dir = parallax_core::shared_dir().join("bench/nerf/lego_100");
        if !dir.is_dir() {
            assert!(
                !parallax_core::require_tools(),
                "{} not present and PARALLAX_REQUIRE_TOOLS=1",
                dir.display()
            );
            eprintln!("skipping: {} not present", dir.display());
            return;
        }
        let ds = load_dataset(&dir).unwrap();
        assert_eq!((ds.train.len(), ds.test.len()), (40, 10));
        let v = &ds.train[0];
        assert_eq!(v.camera.lens.params[2], 49.5);
        // Re-compositing on white gives back the file's pixels.
        let white = v.composited([1.0; 3]);
        let orig = read_png(&dir.join("train/r_0.png")).unwrap().to_unit_f32();
        let worst = white
            .data
            .iter()
            .zip(&orig.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= PNG_TOL, "recomposite error {worst} tol {PNG_TOL}");
        // Camera looks at the origin from ~4 units.
        let c = v.camera.centre();
        let miss = (c + v.camera.forward() * c.length()).length();
        assert!(
            miss < 0.1 * c.length(),
            "camera axis misses the origin by {miss}"
        );
    }
}
