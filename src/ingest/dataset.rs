//! An ingested RGB-D phone session (the layout in [`super`]'s docs) as a reconstruction
//! [`Dataset`]: one view per frameset with RGB, z-depth and the app's pose.
//!
//! Views are made at the depth stream's resolution, with the depth intrinsics, so every depth
//! sample has its own pixel: the RGB is area-averaged down to it (each depth pixel averages
//! the RGB pixels whose centres fall inside its footprint). Depth below
//! [`MIN_DEPTH_CONFIDENCE`] is marked invalid (0). A session without depth keeps the RGB size.
//! Every [`TEST_EVERY`]-th frameset is a test view.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use glam::{DAffine3, DMat3, DQuat, DVec3};
use parallax_calib::{Lens, LensModelKind};
use parallax_core::image::{ImageF32, ImageU8};
use parallax_recon::camera::Camera;
use parallax_recon::dataset::{estimate_scene_box, Dataset, View, TEST_EVERY};

use super::{CONFIDENCE_CAMERA, DEPTH_CAMERA, RGB_CAMERA};
use crate::record::encode::StoredImage;
use crate::record::reader::BAD_FLAGS;
use crate::record::SessionReader;

/// ARKit confidence 0 = low, 1 = medium, 2 = high. Low-confidence LiDAR depth is where the
/// sensor mixes foreground and background (edges, flying pixels) or sees dark/specular
/// surfaces; medium and high are within the sensor's stated accuracy, so both supervise.
pub const MIN_DEPTH_CONFIDENCE: u8 = 1;
/// Background colour for opaque real captures: only seen where rays leave the scene box;
/// mid-grey keeps that error smallest on average.
const PHONE_BACKGROUND: [f32; 3] = [0.5, 0.5, 0.5];

/// True if `dir` is a session written by `parallax ingest`.
pub fn is_phone_session(dir: &Path) -> bool {
    dir.join("ingest.json").is_file() && dir.join("poses.csv").is_file()
}

struct Stream {
    k: [f64; 4],
    width: u32,
    height: u32,
}

fn read_intrinsics(dir: &Path) -> Result<BTreeMap<String, Stream>> {
    let path = dir.join("intrinsics.json");
    let v: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("{}: not JSON", path.display()))?;
    let mut out = BTreeMap::new();
    let Some(cams) = v["cameras"].as_object() else {
        bail!("{}: no `cameras` object", path.display());
    };
    for (name, c) in cams {
        let k: Vec<f64> = c["intrinsics"]
            .as_array()
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        let (Some(w), Some(h)) = (c["width"].as_u64(), c["height"].as_u64()) else {
            bail!(
                "{}: camera `{name}`: `width`/`height` missing",
                path.display()
            );
        };
        if k.len() != 4 || k.iter().any(|x| !x.is_finite()) {
            bail!(
                "{}: camera `{name}`: `intrinsics` must be 4 finite numbers fx fy cx cy",
                path.display()
            );
        }
        out.insert(
            name.clone(),
            Stream {
                k: [k[0], k[1], k[2], k[3]],
                width: w as u32,
                height: h as u32,
            },
        );
    }
    Ok(out)
}

/// `poses.csv`: frameset → world_from_cam (camera x right, y down, z forward).
fn read_poses(dir: &Path) -> Result<BTreeMap<u64, DAffine3>> {
    let path = dir.join("poses.csv");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let num = |k: usize| -> Result<f64> {
            f.get(k)
                .and_then(|s| s.trim().parse::<f64>().ok())
                .filter(|x| x.is_finite())
                .with_context(|| {
                    format!(
                        "{}:{}: column {} not a finite number",
                        path.display(),
                        i + 1,
                        k + 1
                    )
                })
        };
        let fs = f
            .first()
            .and_then(|s| s.trim().parse::<u64>().ok())
            .with_context(|| format!("{}:{}: frameset not an integer", path.display(), i + 1))?;
        let q = DQuat::from_xyzw(num(3)?, num(4)?, num(5)?, num(2)?);
        if (q.length() - 1.0).abs() > 1e-3 {
            bail!(
                "{}:{}: quaternion norm {} is not 1",
                path.display(),
                i + 1,
                q.length()
            );
        }
        let t = DVec3::new(num(6)?, num(7)?, num(8)?);
        out.insert(
            fs,
            DAffine3::from_mat3_translation(DMat3::from_quat(q.normalize()), t),
        );
    }
    Ok(out)
}

fn rgb_unit(img: &ImageU8) -> ImageF32 {
    let mut out = ImageF32::new(img.width, img.height, 3);
    for (o, p) in out.data.iter_mut().zip(&img.data) {
        *o = *p as f32 / 255.0;
    }
    out
}

/// Area average of a 3-channel image down to `w`×`h`: each output pixel averages the input
/// pixels whose centres fall in its footprint.
fn area_downsample(src: &ImageF32, w: u32, h: u32) -> ImageF32 {
    let (sx, sy) = (src.width as f64 / w as f64, src.height as f64 / h as f64);
    let mut out = ImageF32::new(w, h, 3);
    for y in 0..h {
        let y0 = ((y as f64 * sy).ceil() as u32).min(src.height - 1);
        let y1 = (((y + 1) as f64 * sy).ceil() as u32).clamp(y0 + 1, src.height);
        for x in 0..w {
            let x0 = ((x as f64 * sx).ceil() as u32).min(src.width - 1);
            let x1 = (((x + 1) as f64 * sx).ceil() as u32).clamp(x0 + 1, src.width);
            let mut acc = [0f64; 3];
            for yy in y0..y1 {
                for xx in x0..x1 {
                    let i = ((yy * src.width + xx) * 3) as usize;
                    for (a, &v) in acc.iter_mut().zip(&src.data[i..i + 3]) {
                        *a += v as f64;
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as f64;
            let o = ((y * w + x) * 3) as usize;
            for (dst, a) in out.data[o..o + 3].iter_mut().zip(acc) {
                *dst = (a / n) as f32;
            }
        }
    }
    out
}

fn depth_metres(img: StoredImage, w: u32, h: u32, what: &str) -> Result<ImageF32> {
    let n = (w * h) as usize;
    let data: Vec<f32> = match img {
        StoredImage::Raw(bytes) if bytes.len() == 4 * n => bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        StoredImage::U16(im) if im.data.len() == n => {
            im.data.iter().map(|&mm| mm as f32 * 1e-3).collect()
        }
        _ => bail!(
            "{what}: depth is neither {w}x{h} little-endian f32 metres nor 16-bit millimetres"
        ),
    };
    let mut out = ImageF32::new(w, h, 1);
    for (o, d) in out.data.iter_mut().zip(data) {
        *o = if d.is_finite() && d > 0.0 { d } else { 0.0 };
    }
    Ok(out)
}

/// Reads an ingested phone session as a dataset (see the module docs).
pub fn load_phone_session(dir: &Path) -> Result<Dataset> {
    let reader = SessionReader::open(dir).with_context(|| format!("opening {}", dir.display()))?;
    let streams = read_intrinsics(dir)?;
    let poses = read_poses(dir)?;
    let Some(rgb_stream) = streams.get(RGB_CAMERA) else {
        bail!(
            "{}: intrinsics.json has no `{RGB_CAMERA}` stream",
            dir.display()
        );
    };
    let depth_stream = streams.get(DEPTH_CAMERA);
    let mut train = Vec::new();
    let mut test = Vec::new();
    let mut index = 0usize;
    for (fs, rows) in reader.framesets() {
        let by_cam = |c: &str| {
            rows.iter()
                .find(|r| r.camera == c && r.flags & BAD_FLAGS == 0)
        };
        let Some(rgb_row) = by_cam(RGB_CAMERA) else {
            continue;
        };
        let Some(world_from_cam) = poses.get(&fs) else {
            tracing::warn!(
                "{}: frameset {fs} has no pose in poses.csv; skipped",
                dir.display()
            );
            continue;
        };
        let what = format!("{} frameset {fs}", dir.display());
        let rgb = match reader
            .load(rgb_row)
            .map_err(|e| anyhow::anyhow!("{what}: {e}"))?
        {
            StoredImage::U8(im) if im.channels == 3 => rgb_unit(&im),
            _ => bail!(
                "{what}: RGB frame `{}` is not an 8-bit RGB image",
                rgb_row.file
            ),
        };
        let depth_row = by_cam(DEPTH_CAMERA);
        let (stream, rgb, depth) = match (depth_stream, depth_row) {
            (Some(ds), Some(dr)) => {
                let mut d = depth_metres(
                    reader
                        .load(dr)
                        .map_err(|e| anyhow::anyhow!("{what}: {e}"))?,
                    ds.width,
                    ds.height,
                    &what,
                )?;
                if let Some(cr) = by_cam(CONFIDENCE_CAMERA) {
                    match reader
                        .load(cr)
                        .map_err(|e| anyhow::anyhow!("{what}: {e}"))?
                    {
                        StoredImage::U8(c) if c.data.len() == d.data.len() => {
                            for (z, &conf) in d.data.iter_mut().zip(&c.data) {
                                if conf < MIN_DEPTH_CONFIDENCE {
                                    *z = 0.0;
                                }
                            }
                        }
                        _ => bail!(
                            "{what}: confidence `{}` is not {}x{} 8-bit",
                            cr.file,
                            ds.width,
                            ds.height
                        ),
                    }
                }
                (ds, area_downsample(&rgb, ds.width, ds.height), Some(d))
            }
            _ => (rgb_stream, rgb, None),
        };
        if rgb.width != stream.width || rgb.height != stream.height {
            bail!(
                "{what}: image is {}x{} but intrinsics.json says {}x{}",
                rgb.width,
                rgb.height,
                stream.width,
                stream.height
            );
        }
        let view = View {
            name: format!("{fs:08}"),
            camera: Camera {
                lens: Lens::new(LensModelKind::Pinhole, stream.k.to_vec())?,
                width: stream.width,
                height: stream.height,
                world_from_cam: *world_from_cam,
            },
            rgb_premul: rgb,
            alpha: None,
            depth_m: depth,
            valid: None,
            object_mask: None,
            clean_rgb: None,
            clean_depth_m: None,
            dynamic_mask: None,
            camera_id: Some(RGB_CAMERA.into()),
            timestamp_ns: Some(rgb_row.device_ns),
            frameset: Some(fs as u32),
        };
        if index % TEST_EVERY == TEST_EVERY - 1 {
            test.push(view);
        } else {
            train.push(view);
        }
        index += 1;
    }
    if train.is_empty() {
        bail!(
            "{}: no frameset with an RGB frame and a pose (Stray Scanner RGB is an HEVC video \
             that is not ingested: see ingest.json)",
            dir.display()
        );
    }
    let scene_box = estimate_scene_box(&train);
    Ok(Dataset {
        train,
        test,
        background: PHONE_BACKGROUND,
        scene_box,
        removable_box: None,
    })
}
