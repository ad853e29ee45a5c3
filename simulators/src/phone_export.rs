//! A synthetic RGB-D phone capture with exact ground truth, and writers that store it the way
//! phone apps export (Record3D folder export, Record3D `.r3d`, Stray Scanner), so that the
//! importers in `parallax ingest` can be tested on files with known contents.
//!
//! The scene is one world plane seen by a moving camera, so depth, pose and intrinsics must
//! agree: back-projecting any depth pixel through the intrinsics and pose lands on the plane.
//! Truth is in Parallax conventions (camera x right, y down, z forward; pixel centres at
//! integer coordinates); the writers convert to what each app stores:
//!
//! * Record3D stores ARKit's `camera.transform` (camera x right, **y up, z backward**) as
//!   `[qx, qy, qz, qw, tx, ty, tz]`, and `K` column-major at the RGB resolution.
//! * Stray Scanner rotates ARKit's camera by 180° about x before writing `odometry.csv`, so its
//!   camera frame is already x right, y down, z forward.
//! * Both apps' principal points are measured from the top-left image *corner* (ARKit), i.e.
//!   `cx_app = cx_parallax + 0.5`.
//!
//! The writers are also what `parallax sim phone` writes its rendered room stream with
//! ([`crate::phone::write_phone_as`]), so its output goes through `parallax ingest` like a
//! phone's. They write what the importer reads, not every field an app writes.

use glam::{DMat3, DQuat, DVec3};
use parallax_core::image::{ImageF32, ImageU8};
use parallax_core::pose::{rodrigues_to_matrix, Rt};
use parallax_core::Rng;

/// Options for [`PhoneCapture::synthetic`].
#[derive(Clone, Debug, PartialEq)]
pub struct PhoneCaptureOptions {
    pub frames: usize,
    pub rgb_width: u32,
    pub rgb_height: u32,
    pub depth_width: u32,
    pub depth_height: u32,
    pub fps: f64,
    /// Seed for the trajectory jitter.
    pub seed: u64,
}

impl Default for PhoneCaptureOptions {
    /// Small enough for debug-build tests: 4 frames, 64x48 RGB, 32x24 depth (the 4:3 aspect and
    /// 1/2 depth scale of a LiDAR phone, scaled down).
    fn default() -> Self {
        PhoneCaptureOptions {
            frames: 4,
            rgb_width: 64,
            rgb_height: 48,
            depth_width: 32,
            depth_height: 24,
            fps: 60.0,
            seed: 0,
        }
    }
}

/// One synthetic frame, in Parallax conventions.
#[derive(Clone, Debug, PartialEq)]
pub struct PhoneFrame {
    /// Phone clock, seconds.
    pub timestamp_s: f64,
    /// RGB8, `rgb_width x rgb_height`.
    pub rgb: ImageU8,
    /// Metres along the optical axis (z), `depth_width x depth_height`, 1 channel.
    pub depth_m: ImageF32,
    /// ARKit confidence 0, 1, 2; same size as the depth.
    pub confidence: ImageU8,
    /// Camera pose: `p_in_world = world_from_cam · p_in_cam`.
    pub world_from_cam: Rt,
}

/// A synthetic phone capture with its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct PhoneCapture {
    pub fps: f64,
    pub rgb_width: u32,
    pub rgb_height: u32,
    pub depth_width: u32,
    pub depth_height: u32,
    /// Pinhole `fx fy cx cy` of the RGB image, pixels, Parallax convention.
    pub k_rgb: [f64; 4],
    /// The world plane `n · p_in_world = d` every depth pixel sees: `(n, d)`, `n` unit
    /// ([`PhoneCapture::synthetic`]; `None` for a rendered scene, `crate::phone`).
    pub plane: Option<([f64; 3], f64)>,
    pub frames: Vec<PhoneFrame>,
}

/// World plane the camera looks at: `z_world = 3 m`, facing the camera.
const PLANE_Z_M: f64 = 3.0;
/// Horizontal field of view of the synthetic camera (a phone's wide camera is ~60–70°).
const HFOV_RAD: f64 = 1.1;

impl PhoneCapture {
    /// A capture of the plane `z_world = 3 m` from a camera that moves sideways and turns
    /// slightly; colours are smooth gradients (so JPEG error stays small), confidence cycles
    /// through 0, 1, 2.
    pub fn synthetic(opts: &PhoneCaptureOptions) -> PhoneCapture {
        let (w, h) = (opts.rgb_width as f64, opts.rgb_height as f64);
        let f = 0.5 * w / (0.5 * HFOV_RAD).tan();
        // Principal point slightly off centre so a half-pixel convention error shows.
        let k_rgb = [f, f * 1.01, 0.5 * (w - 1.0) + 0.75, 0.5 * (h - 1.0) - 0.5];
        let plane_n = DVec3::new(0.0, 0.0, 1.0);
        let k_depth = scale_intrinsics(
            k_rgb,
            opts.depth_width as f64 / w,
            opts.depth_height as f64 / h,
        );
        let mut rng = Rng::new(opts.seed);
        let frames = (0..opts.frames)
            .map(|i| {
                let s = i as f64;
                let world_from_cam = Rt {
                    r: [
                        0.03 * s + rng.range(-0.01, 0.01),
                        -0.05 * s + rng.range(-0.01, 0.01),
                        0.02 * s,
                    ],
                    t: [0.1 * s, -0.02 * s, 0.05 * s + rng.range(-0.01, 0.01)],
                };
                PhoneFrame {
                    timestamp_s: 1000.0 + s / opts.fps + rng.range(0.0, 1e-4),
                    rgb: rgb_pattern(opts.rgb_width, opts.rgb_height, i),
                    depth_m: plane_depth(
                        opts.depth_width,
                        opts.depth_height,
                        k_depth,
                        &world_from_cam,
                        plane_n,
                        PLANE_Z_M,
                    ),
                    confidence: confidence_pattern(opts.depth_width, opts.depth_height, i),
                    world_from_cam,
                }
            })
            .collect();
        PhoneCapture {
            fps: opts.fps,
            rgb_width: opts.rgb_width,
            rgb_height: opts.rgb_height,
            depth_width: opts.depth_width,
            depth_height: opts.depth_height,
            k_rgb,
            plane: Some((plane_n.to_array(), PLANE_Z_M)),
            frames,
        }
    }

    /// Pinhole `fx fy cx cy` of the depth image (the RGB intrinsics scaled), Parallax convention.
    pub fn k_depth(&self) -> [f64; 4] {
        scale_intrinsics(
            self.k_rgb,
            self.depth_width as f64 / self.rgb_width as f64,
            self.depth_height as f64 / self.rgb_height as f64,
        )
    }
}

/// Scales pinhole intrinsics to an image resampled by `sx, sy`, keeping pixel centres at
/// integer coordinates: the corner-origin principal point `c + 0.5` scales, so
/// `c' = (c + 0.5)·s − 0.5`.
pub fn scale_intrinsics(k: [f64; 4], sx: f64, sy: f64) -> [f64; 4] {
    [
        k[0] * sx,
        k[1] * sy,
        (k[2] + 0.5) * sx - 0.5,
        (k[3] + 0.5) * sy - 0.5,
    ]
}

fn rgb_pattern(w: u32, h: u32, frame: usize) -> ImageU8 {
    let mut img = ImageU8::new(w, h, 3);
    for y in 0..h {
        for x in 0..w {
            img.set(x, y, 0, (40 + x * 160 / w.max(1)) as u8);
            img.set(x, y, 1, (30 + y * 180 / h.max(1)) as u8);
            img.set(x, y, 2, (50 + (frame as u32 * 37) % 150) as u8);
        }
    }
    img
}

fn confidence_pattern(w: u32, h: u32, frame: usize) -> ImageU8 {
    let mut img = ImageU8::new(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            img.set(x, y, 0, ((x / 4 + y / 4 + frame as u32) % 3) as u8);
        }
    }
    img
}

/// z-depth of the plane `n · p_in_world = d` at every pixel centre.
fn plane_depth(w: u32, h: u32, k: [f64; 4], world_from_cam: &Rt, n: DVec3, d: f64) -> ImageF32 {
    let rot = rodrigues_to_matrix(world_from_cam.r);
    let t = world_from_cam.translation();
    let mut img = ImageF32::new(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            let ray_in_cam = DVec3::new((x as f64 - k[2]) / k[0], (y as f64 - k[3]) / k[1], 1.0);
            let z = (d - n.dot(t)) / n.dot(rot * ray_in_cam);
            img.set(x, y, 0, z as f32);
        }
    }
    img
}

/// ARKit's camera (y up, z backward) from Parallax's (y down, z forward): 180° about x.
pub fn arkit_cam_from_cam() -> DMat3 {
    DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0))
}

/// `world_from_cam` (Parallax camera) as ARKit's `world_from_arkit_cam` quaternion `[x, y, z, w]`
/// and translation.
pub fn to_arkit_pose(world_from_cam: &Rt) -> ([f64; 4], [f64; 3]) {
    let rot = rodrigues_to_matrix(world_from_cam.r) * arkit_cam_from_cam();
    let q = DQuat::from_mat3(&rot).normalize();
    ([q.x, q.y, q.z, q.w], world_from_cam.t)
}

pub use writers::*;

mod writers {
    use std::fs;
    use std::io::{self, Write};
    use std::path::Path;

    use glam::DQuat;
    use parallax_core::image::{ImageU16, ImageU8};
    use parallax_core::pose::rodrigues_to_quat;

    use super::{to_arkit_pose, PhoneCapture};

    /// JPEG quality of the fixtures: high, so the importer's colour check can be tight.
    pub const FIXTURE_JPEG_QUALITY: u8 = 95;

    fn other(e: impl std::fmt::Display) -> io::Error {
        io::Error::other(e.to_string())
    }

    /// Encodes an RGB8 image as JPEG.
    pub fn encode_jpeg(img: &ImageU8) -> io::Result<Vec<u8>> {
        let mut out = Vec::new();
        let enc = jpeg_encoder::Encoder::new(&mut out, FIXTURE_JPEG_QUALITY);
        let (w, h) = (
            u16::try_from(img.width).map_err(other)?,
            u16::try_from(img.height).map_err(other)?,
        );
        enc.encode(&img.data, w, h, jpeg_encoder::ColorType::Rgb)
            .map_err(other)?;
        Ok(out)
    }

    /// Encodes a 1-channel 8-bit image as a grey PNG.
    pub fn encode_png_u8(img: &ImageU8) -> io::Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, img.width, img.height);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(other)?;
            w.write_image_data(&img.data).map_err(other)?;
        }
        Ok(out)
    }

    /// Encodes a 1-channel 16-bit image as a grey PNG (big-endian samples, as PNG stores them).
    pub fn encode_png_u16(img: &ImageU16) -> io::Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, img.width, img.height);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            let mut w = enc.write_header().map_err(other)?;
            let bytes: Vec<u8> = img.data.iter().flat_map(|v| v.to_be_bytes()).collect();
            w.write_image_data(&bytes).map_err(other)?;
        }
        Ok(out)
    }

    /// Column-major K at the RGB resolution, ARKit corner-origin principal point.
    fn k_column_major(cap: &PhoneCapture) -> [f64; 9] {
        let [fx, fy, cx, cy] = cap.k_rgb;
        [fx, 0.0, 0.0, 0.0, fy, 0.0, cx + 0.5, cy + 0.5, 1.0]
    }

    fn record3d_poses(cap: &PhoneCapture) -> Vec<[f64; 7]> {
        cap.frames
            .iter()
            .map(|f| {
                let (q, t) = to_arkit_pose(&f.world_from_cam);
                [q[0], q[1], q[2], q[3], t[0], t[1], t[2]]
            })
            .collect()
    }

    /// Writes a Record3D folder export: `metadata.json` (`K` column-major, `w`, `h`, `fps`,
    /// `poses` `[qx,qy,qz,qw,tx,ty,tz]` ARKit camera-to-world), `rgb/{i}.jpg`, `depth/{i}.exr`
    /// (one FLOAT channel `R`, metres).
    pub fn write_record3d_export(cap: &PhoneCapture, dir: &Path) -> io::Result<()> {
        fs::create_dir_all(dir.join("rgb"))?;
        fs::create_dir_all(dir.join("depth"))?;
        let meta = serde_json::json!({
            "K": k_column_major(cap),
            "w": cap.rgb_width,
            "h": cap.rgb_height,
            "fps": cap.fps,
            "poses": record3d_poses(cap),
        });
        fs::write(
            dir.join("metadata.json"),
            serde_json::to_vec(&meta).map_err(other)?,
        )?;
        for (i, f) in cap.frames.iter().enumerate() {
            fs::write(dir.join(format!("rgb/{i}.jpg")), encode_jpeg(&f.rgb)?)?;
            write_exr_depth(&dir.join(format!("depth/{i}.exr")), &f.depth_m.data, cap)?;
        }
        Ok(())
    }

    fn write_exr_depth(path: &Path, depth_m: &[f32], cap: &PhoneCapture) -> io::Result<()> {
        use exr::prelude::*;
        let size = (cap.depth_width as usize, cap.depth_height as usize);
        let channel = AnyChannel::new("R", FlatSamples::F32(depth_m.to_vec()));
        let image =
            Image::from_channels(size, AnyChannels::sort(SmallVec::from_vec(vec![channel])));
        image.write().to_file(path).map_err(other)
    }

    /// Writes a Record3D `.r3d` file: a zip with `metadata` (JSON: `w h dw dh fps K poses
    /// initPose frameTimestamps`), `rgbd/{i}.jpg`, `rgbd/{i}.depth` (LZFSE of little-endian f32
    /// metres, `dh` rows of `dw`) and `rgbd/{i}.conf` (LZFSE of u8 0..2).
    pub fn write_r3d(cap: &PhoneCapture, path: &Path) -> io::Result<()> {
        let file = fs::File::create(path)?;
        let mut zip = zip::ZipWriter::new(file);
        let deflated = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        let stored = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        let poses = record3d_poses(cap);
        let meta = serde_json::json!({
            "w": cap.rgb_width,
            "h": cap.rgb_height,
            "dw": cap.depth_width,
            "dh": cap.depth_height,
            "fps": cap.fps,
            "K": k_column_major(cap),
            "poses": poses,
            "initPose": poses.first().copied().unwrap_or([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]),
            "frameTimestamps": cap.frames.iter().map(|f| f.timestamp_s).collect::<Vec<_>>(),
        });
        zip.start_file("metadata", deflated).map_err(other)?;
        zip.write_all(&serde_json::to_vec(&meta).map_err(other)?)?;
        for (i, f) in cap.frames.iter().enumerate() {
            zip.start_file(format!("rgbd/{i}.jpg"), stored)
                .map_err(other)?;
            zip.write_all(&encode_jpeg(&f.rgb)?)?;
            let raw: Vec<u8> = f
                .depth_m
                .data
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            zip.start_file(format!("rgbd/{i}.depth"), stored)
                .map_err(other)?;
            zip.write_all(&lzfse_encode(&raw)?)?;
            zip.start_file(format!("rgbd/{i}.conf"), stored)
                .map_err(other)?;
            zip.write_all(&lzfse_encode(&f.confidence.data)?)?;
        }
        zip.finish().map_err(other)?;
        Ok(())
    }

    /// LZFSE-compresses `data`.
    pub fn lzfse_encode(data: &[u8]) -> io::Result<Vec<u8>> {
        let mut out = Vec::new();
        lzfse_rust::encode_bytes(data, &mut out).map_err(other)?;
        Ok(out)
    }

    /// Writes a Stray Scanner folder: `camera_matrix.csv` (RGB resolution, ARKit corner-origin
    /// principal point), `odometry.csv` (`timestamp, frame, x, y, z, qx, qy, qz, qw`, camera
    /// x right y down z forward), `depth/{frame:06}.png` (u16 mm), `confidence/{frame:06}.png`
    /// and an `rgb.mp4` that holds only the container boxes giving the video track's size
    /// (no samples: the importer cannot decode HEVC anyway and must say so).
    pub fn write_stray(cap: &PhoneCapture, dir: &Path) -> io::Result<()> {
        fs::create_dir_all(dir.join("depth"))?;
        fs::create_dir_all(dir.join("confidence"))?;
        let [fx, fy, cx, cy] = cap.k_rgb;
        fs::write(
            dir.join("camera_matrix.csv"),
            format!(
                "{fx},0.0,{}\n0.0,{fy},{}\n0.0,0.0,1.0\n",
                cx + 0.5,
                cy + 0.5
            ),
        )?;
        let mut odo = String::from("timestamp, frame, x, y, z, qx, qy, qz, qw\n");
        for (i, f) in cap.frames.iter().enumerate() {
            let q: DQuat = rodrigues_to_quat(f.world_from_cam.r);
            let t = f.world_from_cam.t;
            odo.push_str(&format!(
                "{}, {:06}, {}, {}, {}, {}, {}, {}, {}\n",
                f.timestamp_s, i, t[0], t[1], t[2], q.x, q.y, q.z, q.w
            ));
            let mm = ImageU16 {
                width: f.depth_m.width,
                height: f.depth_m.height,
                channels: 1,
                data: f
                    .depth_m
                    .data
                    .iter()
                    .map(|&m| (m as f64 * 1000.0).round().clamp(0.0, 65535.0) as u16)
                    .collect(),
            };
            fs::write(dir.join(format!("depth/{i:06}.png")), encode_png_u16(&mm)?)?;
            fs::write(
                dir.join(format!("confidence/{i:06}.png")),
                encode_png_u8(&f.confidence)?,
            )?;
        }
        fs::write(dir.join("odometry.csv"), odo)?;
        fs::write(
            dir.join("rgb.mp4"),
            mp4_header(cap.rgb_width, cap.rgb_height),
        )?;
        Ok(())
    }

    fn mp4_box(kind: &[u8; 4], body: &[u8]) -> Vec<u8> {
        let mut b = Vec::with_capacity(8 + body.len());
        b.extend_from_slice(&(8 + body.len() as u32).to_be_bytes());
        b.extend_from_slice(kind);
        b.extend_from_slice(body);
        b
    }

    /// `ftyp` + `moov/trak/tkhd` (version 0) with the track size as 16.16 fixed point.
    pub fn mp4_header(width: u32, height: u32) -> Vec<u8> {
        let mut ftyp = Vec::new();
        ftyp.extend_from_slice(b"isom");
        ftyp.extend_from_slice(&0u32.to_be_bytes());
        ftyp.extend_from_slice(b"isomiso2");
        let mut tkhd = vec![0u8; 4]; // version 0, flags 0
        tkhd.extend_from_slice(&[0u8; 20]); // creation, modification, track id, reserved, duration
        tkhd.extend_from_slice(&[0u8; 16]); // reserved, layer, alternate group, volume, reserved
        for m in [0x0001_0000u32, 0, 0, 0, 0x0001_0000, 0, 0, 0, 0x4000_0000] {
            tkhd.extend_from_slice(&m.to_be_bytes());
        }
        tkhd.extend_from_slice(&(width << 16).to_be_bytes());
        tkhd.extend_from_slice(&(height << 16).to_be_bytes());
        let trak = mp4_box(b"trak", &mp4_box(b"tkhd", &tkhd));
        let moov = mp4_box(b"moov", &trak);
        let mut out = mp4_box(b"ftyp", &ftyp);
        out.extend_from_slice(&moov);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f32 depth of a plane a few metres away: a few ulps of 3 m.
    const PLANE_TOL_M: f64 = 1e-5;

    #[test]
    fn synthetic_depth_lies_on_the_plane() {
        let cap = PhoneCapture::synthetic(&PhoneCaptureOptions::default());
        let k = cap.k_depth();
        for f in &cap.frames {
            let (x, y) = (5u32, 17u32);
            let z = f.depth_m.get(x, y, 0) as f64;
            let p_in_cam = DVec3::new(
                (x as f64 - k[2]) / k[0] * z,
                (y as f64 - k[3]) / k[1] * z,
                z,
            );
            let p_in_world = f.world_from_cam.transform(p_in_cam);
            let err = (p_in_world.z - PLANE_Z_M).abs();
            assert!(
                err <= PLANE_TOL_M,
                "z_world={} want {PLANE_Z_M} tol={PLANE_TOL_M:e}",
                p_in_world.z
            );
        }
    }

    #[test]
    fn arkit_pose_flips_y_and_z_axes() {
        let rt = Rt {
            r: [0.2, -0.1, 0.3],
            t: [1.0, 2.0, 3.0],
        };
        let (q, t) = to_arkit_pose(&rt);
        let q = DQuat::from_xyzw(q[0], q[1], q[2], q[3]);
        let fwd_arkit = q * DVec3::new(0.0, 0.0, -1.0);
        let fwd = rodrigues_to_matrix(rt.r) * DVec3::Z;
        assert!((fwd_arkit - fwd).length() < 1e-12, "{fwd_arkit} vs {fwd}");
        assert_eq!(t, rt.t);
    }
}
