//! An RGB-D phone stream (ARKit / LiDAR-like): a smooth handheld trajectory through the test
//! room, RGB frames, registered 256x192 metric depth with noise growing with depth², flying
//! pixels at depth edges removed, per-pixel confidence 0/1/2, poses and intrinsics.
//!
//! Written the way a phone app exports it ([`write_phone_as`], [`PhoneFormat`]: Record3D `.r3d`
//! by default, a Record3D folder export, or Stray Scanner), so `parallax ingest` reads it like a
//! phone's, with the truth beside it under `DIR/sim-truth/` (read only to score); or in
//! Parallax's own layout ([`write_phone`]): `DIR/rgb/<i:06>.png`, `DIR/depth/<i:06>.png`
//! (16-bit mm, 0 = invalid), `DIR/confidence/<i:06>.png` (8-bit 0 low, 1 medium, 2 high),
//! `DIR/depth_truth/<i:06>.png` (noise-free), `DIR/phone.json` (intrinsics, per-frame timestamp
//! and `world_from_cam`) and a nerfstudio-style `DIR/transforms.json` (as the scene writer, with
//! depth and confidence). The truth folder of an app format holds that layout.

use crate::render::scene::{depth_to_mm, Object, Scene};
use crate::render::{Imaging, RayMap};
use crate::session::files::{create_dir, write_png_u16, write_png_u8};
use crate::session::scene::{look_at, opengl_c2w};
use crate::SimError;
use glam::DVec3;
use parallax_calib::{Lens, LensModelKind};
use parallax_core::pose::RtJson;
use parallax_core::{time, ImageF32, ImageU8, Rng, Rt};
use serde_json::json;
use std::path::{Path, PathBuf};

/// LiDAR-class depth noise: σ = base + quad · z² (1 cm at 1.5 m, 4 cm at 3 m).
pub const DEPTH_NOISE_BASE_M: f64 = 0.002;
pub const DEPTH_NOISE_QUAD_PER_M: f64 = 0.004;
/// A pixel whose 4-neighbourhood spans more than this fraction of its depth straddles a depth
/// edge: a real time-of-flight pixel there mixes both surfaces ("flying pixel"), so it is removed.
pub const FLYING_PIXEL_REL: f64 = 0.05;
/// Incidence angles (deg) up to which confidence is high / medium.
pub const HIGH_CONFIDENCE_MAX_DEG: f64 = 60.0;
pub const MEDIUM_CONFIDENCE_MAX_DEG: f64 = 80.0;
/// Beyond this fraction of the maximum range confidence drops to medium.
pub const HIGH_CONFIDENCE_RANGE_FRAC: f64 = 0.7;

/// Phone stream settings.
#[derive(Clone, Debug)]
pub struct PhoneOptions {
    pub frames: usize,
    pub fps: f64,
    /// RGB lens (PINHOLE or OPENCV4) and size.
    pub rgb_lens: Lens,
    pub rgb_width: u32,
    pub rgb_height: u32,
    pub depth_width: u32,
    pub depth_height: u32,
    /// Valid depth range, metres.
    pub range_m: [f64; 2],
    pub imaging: Imaging,
    pub moving_object: bool,
    pub seed: u64,
}

impl Default for PhoneOptions {
    fn default() -> Self {
        // An iPhone-like 4:3 camera (1920x1440, f = 1450 px) scaled to 640x480.
        let s = 640.0 / 1920.0;
        PhoneOptions {
            frames: 60,
            fps: 30.0,
            rgb_lens: Lens {
                kind: LensModelKind::Pinhole,
                params: vec![
                    1450.0 * s,
                    1450.0 * s,
                    959.5 * s + 0.5 * s - 0.5,
                    719.5 * s + 0.5 * s - 0.5,
                ],
            },
            rgb_width: 640,
            rgb_height: 480,
            depth_width: 256,
            depth_height: 192,
            range_m: [0.2, 5.0],
            imaging: Imaging {
                exposure_gain: 1.0,
                vignetting: 0.0,
                blur_sigma_px: 0.6,
                read_noise: 2.5 / 255.0,
                shot_noise: 0.0,
            },
            moving_object: false,
            seed: 0,
        }
    }
}

impl PhoneOptions {
    /// The depth camera: the RGB intrinsics scaled to the depth resolution (registered depth).
    pub fn depth_lens(&self) -> Lens {
        let s = self.depth_width as f64 / self.rgb_width as f64;
        let mut p = self.rgb_lens.params.clone();
        p[0] *= s;
        p[1] *= s;
        p[2] = (p[2] + 0.5) * s - 0.5;
        p[3] = (p[3] + 0.5) * s - 0.5;
        Lens {
            kind: self.rgb_lens.kind,
            params: p,
        }
    }

    /// Timestamp of frame `i`, ns of the simulation clock.
    pub fn timestamp_ns(&self, i: usize) -> i64 {
        time::secs_to_ns(i as f64 / self.fps)
    }
}

/// `world_from_cam` of frame `i`: a slow walk on an arc around the room's centre object, eye
/// height bobbing, plus smooth hand shake (sums of sinusoids with seeded phases: C∞, no jumps).
pub fn trajectory(opts: &PhoneOptions, i: usize) -> Rt {
    let mut rng = Rng::derive(opts.seed, 0x9403);
    let ph: Vec<f64> = (0..8)
        .map(|_| rng.range(0.0, std::f64::consts::TAU))
        .collect();
    let t = i as f64 / opts.fps;
    let tau = std::f64::consts::TAU;
    let az = (-90.0 + 35.0 * (tau * t / 12.0 + ph[0]).sin()).to_radians();
    let r = 2.2 + 0.2 * (tau * t / 7.0 + ph[1]).sin();
    let shake = DVec3::new(
        (tau * 1.3 * t + ph[2]).sin(),
        (tau * 1.7 * t + ph[3]).sin(),
        (tau * 2.1 * t + ph[4]).sin(),
    ) * 0.006;
    let pos = DVec3::new(
        r * az.cos(),
        0.45 + r * az.sin(),
        1.4 + 0.05 * (tau * t / 3.0 + ph[5]).sin(),
    ) + shake;
    let target = DVec3::new(
        0.3 * (tau * t / 9.0 + ph[6]).sin(),
        0.5,
        0.5 + 0.1 * (tau * t / 5.0 + ph[7]).sin(),
    );
    look_at(pos, target)
}

/// One simulated frame.
#[derive(Clone, Debug)]
pub struct PhoneFrame {
    pub timestamp_ns: i64,
    pub world_from_cam: Rt,
    pub rgb: ImageU8,
    /// Noisy depth (z, metres), 0 = invalid.
    pub depth_m: ImageF32,
    pub depth_truth_m: ImageF32,
    /// 0 low, 1 medium, 2 high.
    pub confidence: ImageU8,
}

/// Renders frame `i` of the stream.
pub fn render_frame(
    opts: &PhoneOptions,
    scene: &Scene,
    rgb_rays: &RayMap,
    depth_rays: &RayMap,
    i: usize,
) -> PhoneFrame {
    let world_from_cam = trajectory(opts, i);
    let t = if opts.frames > 1 {
        i as f64 / (opts.frames - 1) as f64
    } else {
        0.0
    };
    let scene = scene.at(t);
    let mut f = scene.render(rgb_rays, &world_from_cam, 2);
    let rgb = opts.imaging.develop(&mut f.rgb, opts.seed, 2 * i as u64);
    let (w, h) = (opts.depth_width, opts.depth_height);
    let rot = world_from_cam.rotation();
    let o = world_from_cam.translation();
    let mut truth = ImageF32::new(w, h, 1);
    let mut incidence_deg = ImageF32::new(w, h, 1);
    let all = |_: &Object| false;
    for y in 0..h {
        for x in 0..w {
            let d = DVec3::from(depth_rays.centre(x, y));
            if !d.x.is_finite() {
                continue;
            }
            let dw = rot * d;
            if let Some(hit) = scene.intersect(o, dw, &all) {
                truth.set(x, y, 0, (hit.t * d.z) as f32);
                incidence_deg.set(
                    x,
                    y,
                    0,
                    hit.n.dot(-dw).clamp(-1.0, 1.0).acos().to_degrees() as f32,
                );
            }
        }
    }
    let mut rng = Rng::derive(opts.seed, 2 * i as u64 + 1);
    let mut depth = ImageF32::new(w, h, 1);
    let mut conf = ImageU8::new(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            let z = truth.get(x, y, 0) as f64;
            if !(z >= opts.range_m[0] && z <= opts.range_m[1]) {
                continue;
            }
            let mut span = 0.0f64;
            for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                if xx >= 0 && yy >= 0 && xx < w as i64 && yy < h as i64 {
                    span = span.max((truth.get(xx as u32, yy as u32, 0) as f64 - z).abs());
                }
            }
            if span > FLYING_PIXEL_REL * z {
                continue; // flying pixel: removed, confidence 0
            }
            let sigma = DEPTH_NOISE_BASE_M + DEPTH_NOISE_QUAD_PER_M * z * z;
            depth.set(x, y, 0, (z + rng.gauss(sigma)) as f32);
            let inc = incidence_deg.get(x, y, 0) as f64;
            let c = if inc <= HIGH_CONFIDENCE_MAX_DEG
                && z <= HIGH_CONFIDENCE_RANGE_FRAC * opts.range_m[1]
            {
                2
            } else if inc <= MEDIUM_CONFIDENCE_MAX_DEG {
                1
            } else {
                0
            };
            conf.set(x, y, 0, c);
        }
    }
    PhoneFrame {
        timestamp_ns: opts.timestamp_ns(i),
        world_from_cam,
        rgb,
        depth_m: depth,
        depth_truth_m: truth,
        confidence: conf,
    }
}

fn intrinsics(lens: &Lens, w: u32, h: u32) -> serde_json::Value {
    let p = &lens.params;
    let k = |i: usize| p.get(i).copied().unwrap_or(0.0);
    json!({"fl_x": p[0], "fl_y": p[1], "cx": p[2] + 0.5, "cy": p[3] + 0.5, "w": w, "h": h,
           "k1": k(4), "k2": k(5), "p1": k(6), "p2": k(7)})
}

/// The layout [`write_phone_as`] writes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PhoneFormat {
    /// Record3D `.r3d` (RGB JPEG, f32 depth, confidence, timestamps): `DIR/capture.r3d`.
    #[default]
    R3d,
    /// Record3D's folder export: `DIR/metadata.json`, `DIR/rgb/<i>.jpg`, `DIR/depth/<i>.exr`
    /// (no confidence, no timestamps: what the app exports).
    Record3d,
    /// Stray Scanner: `DIR/camera_matrix.csv`, `odometry.csv`, `depth/`, `confidence/` and an
    /// `rgb.mp4` holding only the video's size (the app's RGB is an HEVC video, which ingest
    /// does not decode: a Stray capture reconstructs without colour).
    Stray,
    /// Parallax's own layout (see the module doc), truth included.
    Parallax,
}

/// The `.r3d` file of [`PhoneFormat::R3d`], under the output folder.
pub const R3D_FILE: &str = "capture.r3d";
/// The truth beside an app format (Parallax's layout of the same frames: the rendered RGB,
/// noisy and noise-free depth, confidence, poses and intrinsics in phone.json).
pub const TRUTH_DIR: &str = "sim-truth";

/// What [`write_phone_as`] wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PhoneWritten {
    pub format: PhoneFormat,
    pub frames: usize,
    /// What `parallax ingest` reads: the export folder or the `.r3d` file.
    pub input: PathBuf,
    /// The truth folder (the output itself for [`PhoneFormat::Parallax`]).
    pub truth: PathBuf,
}

/// Renders every frame of the stream.
pub fn render_stream(opts: &PhoneOptions) -> Result<Vec<PhoneFrame>, SimError> {
    if !matches!(
        opts.rgb_lens.kind,
        LensModelKind::Pinhole | LensModelKind::OpenCv4
    ) {
        return Err(SimError::invalid(
            "rgb_lens",
            "the phone simulator writes PINHOLE or OPENCV4 intrinsics",
        ));
    }
    let scene = Scene::room(opts.seed, opts.moving_object);
    let rgb_rays = RayMap::new(&opts.rgb_lens, opts.rgb_width, opts.rgb_height, true);
    let depth_rays = RayMap::new(
        &opts.depth_lens(),
        opts.depth_width,
        opts.depth_height,
        true,
    );
    Ok((0..opts.frames)
        .map(|i| render_frame(opts, &scene, &rgb_rays, &depth_rays, i))
        .collect())
}

/// Renders and writes the stream in Parallax's layout; returns the number of frames.
pub fn write_phone(opts: &PhoneOptions, dir: &Path) -> Result<usize, SimError> {
    let frames = render_stream(opts)?;
    write_parallax_layout(opts, &frames, dir)?;
    Ok(frames.len())
}

/// Renders the stream and writes it as `format` into `dir` (with the truth under
/// [`TRUTH_DIR`] for an app format). The apps store pinhole intrinsics only: a lens with
/// distortion is refused for them.
pub fn write_phone_as(
    opts: &PhoneOptions,
    dir: &Path,
    format: PhoneFormat,
) -> Result<PhoneWritten, SimError> {
    if format != PhoneFormat::Parallax && opts.rgb_lens.params.iter().skip(4).any(|&k| k != 0.0) {
        return Err(SimError::invalid(
            "rgb_lens",
            format!(
                "{format:?} stores pinhole intrinsics only; this lens has distortion                  (write --format parallax)"
            ),
        ));
    }
    let frames = render_stream(opts)?;
    if format == PhoneFormat::Parallax {
        write_parallax_layout(opts, &frames, dir)?;
        return Ok(PhoneWritten {
            format,
            frames: frames.len(),
            input: dir.to_path_buf(),
            truth: dir.to_path_buf(),
        });
    }
    create_dir(dir)?;
    let cap = app_capture(opts, &frames);
    let (input, written) = match format {
        PhoneFormat::R3d => {
            let p = dir.join(R3D_FILE);
            (p.clone(), crate::phone_export::write_r3d(&cap, &p))
        }
        PhoneFormat::Record3d => (
            dir.to_path_buf(),
            crate::phone_export::write_record3d_export(&cap, dir),
        ),
        PhoneFormat::Stray | PhoneFormat::Parallax => (
            dir.to_path_buf(),
            crate::phone_export::write_stray(&cap, dir),
        ),
    };
    written.map_err(|e| SimError::io(&input, e))?;
    let truth = dir.join(TRUTH_DIR);
    write_parallax_layout(opts, &frames, &truth)?;
    Ok(PhoneWritten {
        format,
        frames: frames.len(),
        input,
        truth,
    })
}

/// The frames as the app-format writers take them (pinhole `K` of the RGB image, poses,
/// noisy depth and confidence; timestamps in seconds of the simulation clock).
fn app_capture(opts: &PhoneOptions, frames: &[PhoneFrame]) -> crate::phone_export::PhoneCapture {
    let p = &opts.rgb_lens.params;
    crate::phone_export::PhoneCapture {
        fps: opts.fps,
        rgb_width: opts.rgb_width,
        rgb_height: opts.rgb_height,
        depth_width: opts.depth_width,
        depth_height: opts.depth_height,
        k_rgb: [p[0], p[1], p[2], p[3]],
        plane: None,
        frames: frames
            .iter()
            .map(|f| crate::phone_export::PhoneFrame {
                timestamp_s: time::ns_to_secs(f.timestamp_ns),
                rgb: f.rgb.clone(),
                depth_m: f.depth_m.clone(),
                confidence: f.confidence.clone(),
                world_from_cam: f.world_from_cam,
            })
            .collect(),
    }
}

/// Writes rendered frames in Parallax's layout (see the module doc).
fn write_parallax_layout(
    opts: &PhoneOptions,
    frames: &[PhoneFrame],
    dir: &Path,
) -> Result<(), SimError> {
    for sub in ["rgb", "depth", "confidence", "depth_truth"] {
        create_dir(&dir.join(sub))?;
    }
    let depth_lens = opts.depth_lens();
    let (mut frames_phone, mut frames_ns) = (Vec::new(), Vec::new());
    for (i, f) in frames.iter().enumerate() {
        let name = format!("{i:06}.png");
        write_png_u8(&dir.join("rgb").join(&name), &f.rgb)?;
        write_png_u16(&dir.join("depth").join(&name), &depth_to_mm(&f.depth_m))?;
        write_png_u16(
            &dir.join("depth_truth").join(&name),
            &depth_to_mm(&f.depth_truth_m),
        )?;
        write_png_u8(&dir.join("confidence").join(&name), &f.confidence)?;
        frames_phone.push(json!({
            "index": i, "timestamp_ns": f.timestamp_ns,
            "rgb": format!("rgb/{name}"), "depth": format!("depth/{name}"),
            "confidence": format!("confidence/{name}"), "depth_truth": format!("depth_truth/{name}"),
            "world_from_cam": RtJson::from(f.world_from_cam),
        }));
        frames_ns.push(json!({
            "file_path": format!("rgb/{name}"),
            "depth_file_path": format!("depth/{name}"),
            "transform_matrix": opengl_c2w(&f.world_from_cam),
            "parallax_confidence_path": format!("confidence/{name}"),
            "parallax_timestamp_ns": f.timestamp_ns,
            "parallax_split": if i % 5 == 4 { "test" } else { "train" },
        }));
    }
    let phone = json!({
        "format": "parallax-sim-phone", "format_version": 1,
        "pixel_convention": "intrinsics: nerfstudio's (top-left pixel centre at (0.5, 0.5))",
        "camera_frame": "world_from_cam maps camera (x right, y down, z forward) to world (z up), metres",
        "rgb_intrinsics": intrinsics(&opts.rgb_lens, opts.rgb_width, opts.rgb_height),
        "depth_intrinsics": intrinsics(&depth_lens, opts.depth_width, opts.depth_height),
        "depth_unit_scale_factor": 0.001,
        "depth_range_m": opts.range_m,
        "depth_noise": {"sigma_m": format!("{DEPTH_NOISE_BASE_M} + {DEPTH_NOISE_QUAD_PER_M} * z^2"),
                        "flying_pixel_rel": FLYING_PIXEL_REL},
        "confidence": "0 low (removed/out of range/grazing), 1 medium, 2 high",
        "fps": opts.fps,
        "frames": frames_phone,
    });
    let mut ns = intrinsics(&opts.rgb_lens, opts.rgb_width, opts.rgb_height);
    ns["camera_model"] = json!("OPENCV");
    ns["depth_unit_scale_factor"] = json!(0.001);
    ns["parallax_pixel_convention"] =
        json!("nerfstudio: the top-left pixel's centre is (0.5, 0.5); cx = parallax cx + 0.5");
    ns["frames"] = json!(frames_ns);
    for (file, v) in [("phone.json", phone), ("transforms.json", ns)] {
        let path = dir.join(file);
        let text = serde_json::to_string_pretty(&v).map_err(|source| SimError::Json {
            path: path.display().to_string(),
            source,
        })?;
        std::fs::write(&path, text + "\n").map_err(|e| SimError::io(&path, e))?;
    }
    Ok(())
}
