//! Record3D: folder export (`metadata.json`, `rgb/{i}.jpg`, `depth/{i}.exr`) and `.r3d` zip
//! (`metadata`, `rgbd/{i}.jpg`, `rgbd/{i}.depth`, `rgbd/{i}.conf`). Both store ARKit
//! camera-to-world poses with ARKit's camera axes (x right, y up, z backward) and `K`
//! column-major at the RGB size.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};
use parallax_core::image::{ImageF32, ImageU8};
use serde::Deserialize;

use super::decode;
use super::{
    read_frame_file, read_required, secs_to_ns, unit_quat, Depth, Format, FrameData, FrameError,
    Header, IngestError, RgbStatus, Source, APP_PRINCIPAL_POINT_SHIFT_PX,
};

/// The metadata fields the importer uses (export and `.r3d` share them).
#[derive(Deserialize)]
struct Metadata {
    #[serde(rename = "K")]
    k: Vec<f64>,
    w: u32,
    h: u32,
    dw: Option<u32>,
    dh: Option<u32>,
    fps: Option<f64>,
    poses: Vec<Vec<f64>>,
    #[serde(rename = "frameTimestamps")]
    frame_timestamps: Option<Vec<f64>>,
}

/// Parsed, checked metadata.
struct Parsed {
    header: Header,
    /// `world_from_cam` in Parallax camera axes.
    poses: Vec<(DQuat, DVec3)>,
    /// Per-frame phone time, ns.
    times_ns: Vec<i64>,
}

/// ARKit camera (y up, z back) → Parallax camera (y down, z forward): 180° about x, applied on
/// the camera side: `world_from_cam = world_from_arkit_cam · arkit_cam_from_cam`.
fn arkit_cam_from_cam() -> DQuat {
    DQuat::from_xyzw(1.0, 0.0, 0.0, 0.0)
}

fn parse_metadata(
    bytes: &[u8],
    path: &str,
    format: Format,
    source: &Path,
) -> Result<Parsed, IngestError> {
    let invalid = |what: String| IngestError::Invalid {
        path: path.to_string(),
        what,
    };
    let m: Metadata =
        serde_json::from_slice(bytes).map_err(|e| invalid(format!("metadata JSON: {e}")))?;
    if m.k.len() != 9 {
        return Err(invalid(format!(
            "K has {} numbers, want 9 (3x3 column-major)",
            m.k.len()
        )));
    }
    // Column-major: K[0] = fx, K[4] = fy, K[6] = cx, K[7] = cy.
    let (fx, fy, cx, cy) = (m.k[0], m.k[4], m.k[6], m.k[7]);
    if !(fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite()) || m.k[8] != 1.0 {
        return Err(invalid(format!(
            "K {:?} is not a column-major pinhole matrix (want fx, fy > 0 at [0], [4], cx, cy at [6], [7], 1 at [8])",
            m.k
        )));
    }
    if m.w == 0 || m.h == 0 {
        return Err(invalid(format!("image size {}x{}", m.w, m.h)));
    }
    let mut poses = Vec::with_capacity(m.poses.len());
    for (i, p) in m.poses.iter().enumerate() {
        if p.len() != 7 {
            return Err(invalid(format!(
                "pose {i} has {} numbers, want 7 (qx qy qz qw tx ty tz)",
                p.len()
            )));
        }
        let q = unit_quat(p[0], p[1], p[2], p[3]).map_err(|e| invalid(format!("pose {i}: {e}")))?;
        poses.push((q * arkit_cam_from_cam(), DVec3::new(p[4], p[5], p[6])));
    }
    if poses.is_empty() {
        return Err(invalid("no poses: the capture has no frames".into()));
    }
    let mut warnings = Vec::new();
    let n = poses.len();
    let (times_ns, timestamps) = match (&m.frame_timestamps, m.fps) {
        (Some(ts), _) if ts.len() >= n => (
            ts[..n].iter().map(|&s| secs_to_ns(s)).collect(),
            "phone clock (metadata frameTimestamps)".to_string(),
        ),
        (ts, Some(fps)) if fps > 0.0 => {
            if let Some(ts) = ts {
                warnings.push(format!(
                    "{path}: frameTimestamps has {} entries for {n} poses; timestamps synthesised from fps",
                    ts.len()
                ));
            }
            (
                (0..n).map(|i| secs_to_ns(i as f64 / fps)).collect(),
                format!("synthesised: frame index / fps ({fps} Hz) from metadata; no per-frame timestamps"),
            )
        }
        _ => {
            warnings.push(format!(
                "{path}: no frameTimestamps and no fps; device_ns is 0"
            ));
            (
                vec![0; n],
                "none: the metadata has neither frameTimestamps nor fps".to_string(),
            )
        }
    };
    let depth_size = match (m.dw, m.dh) {
        (Some(w), Some(h)) => Some((w, h)),
        _ => None,
    };
    Ok(Parsed {
        header: Header {
            format,
            source: source.to_path_buf(),
            frames: n,
            rgb_size: Some((m.w, m.h)),
            k_rgb: Some([
                fx,
                fy,
                cx - APP_PRINCIPAL_POINT_SHIFT_PX,
                cy - APP_PRINCIPAL_POINT_SHIFT_PX,
            ]),
            rgb: RgbStatus::Ingested,
            depth_size,
            timestamps,
            intrinsics_source: path.to_string(),
            warnings,
        },
        poses,
        times_ns,
    })
}

/// A Record3D folder export.
pub struct ExportSource {
    dir: PathBuf,
    parsed: Parsed,
}

impl ExportSource {
    pub fn open(dir: &Path) -> Result<ExportSource, IngestError> {
        let meta = dir.join("metadata.json");
        let bytes = read_required(
            &meta,
            "a Record3D export has metadata.json with K, w, h, poses",
        )?;
        let parsed = parse_metadata(&bytes, &meta.display().to_string(), Format::Record3d, dir)?;
        Ok(ExportSource {
            dir: dir.to_path_buf(),
            parsed,
        })
    }
}

fn frame_err(path: impl std::fmt::Display) -> impl FnOnce(String) -> FrameError {
    move |what| FrameError {
        path: path.to_string(),
        what,
    }
}

impl Source for ExportSource {
    fn header(&self) -> &Header {
        &self.parsed.header
    }

    fn frame(&mut self, i: usize) -> Result<FrameData, FrameError> {
        let rgb_path = self.dir.join(format!("rgb/{i}.jpg"));
        let rgb = decode::jpeg_rgb(&read_frame_file(&rgb_path)?)
            .map_err(frame_err(rgb_path.display()))?;
        let depth_path = self.dir.join(format!("depth/{i}.exr"));
        if !depth_path.exists() {
            return Err(FrameError {
                path: depth_path.display().to_string(),
                what: super::FILE_MISSING.into(),
            });
        }
        let depth = decode::exr_depth(&depth_path).map_err(frame_err(depth_path.display()))?;
        Ok(FrameData {
            index: i as u64,
            device_ns: self.parsed.times_ns[i],
            world_from_cam: Some(self.parsed.poses[i]),
            rgb: Some(rgb),
            depth: Depth::MetresF32(depth),
            confidence: None,
            rgb_file: rgb_path.display().to_string(),
            depth_file: depth_path.display().to_string(),
            confidence_file: String::new(),
        })
    }
}

/// A Record3D `.r3d` archive.
pub struct R3dSource {
    path: PathBuf,
    zip: zip::ZipArchive<File>,
    parsed: Parsed,
    has_conf: bool,
}

/// Largest zip entry inflated: an entry is one JPEG or LZFSE blob of at most a
/// [`parallax_core::limits::MAX_IMAGE_FILE_BYTES`] image, or the metadata JSON.
const MAX_ZIP_ENTRY_BYTES: u64 = parallax_core::limits::MAX_IMAGE_FILE_BYTES;
/// Most an entry may inflate (uncompressed / compressed): JPEG and LZFSE entries barely
/// compress and JSON ~10:1, while deflate bombs reach its ceiling of 1032:1.
const MAX_ZIP_RATIO: u64 = 100;
/// Entries smaller than this are exempt from the ratio rule (a few KB of zeros compress
/// 100:1 and cost nothing).
const ZIP_RATIO_FLOOR_BYTES: u64 = 1 << 20;

/// Reads a whole zip entry; `Ok(None)` when it is absent. The declared size is checked against
/// [`MAX_ZIP_ENTRY_BYTES`] and [`MAX_ZIP_RATIO`] before reading, and the actual inflated size
/// while reading (a header can lie); nothing is allocated from the declared size.
fn entry(zip: &mut zip::ZipArchive<File>, name: &str) -> Result<Option<Vec<u8>>, String> {
    match zip.by_name(name) {
        Ok(f) => {
            let (size, packed) = (f.size(), f.compressed_size());
            if size > MAX_ZIP_ENTRY_BYTES {
                return Err(format!(
                    "entry declares {size} bytes, over the {MAX_ZIP_ENTRY_BYTES}-byte limit"
                ));
            }
            let ratio_cap = packed
                .saturating_mul(MAX_ZIP_RATIO)
                .max(ZIP_RATIO_FLOOR_BYTES);
            if size > ratio_cap {
                return Err(format!(
                    "entry declares {size} bytes from {packed} compressed: over the {MAX_ZIP_RATIO}:1 \
                     ratio a real export reaches (a zip bomb?)"
                ));
            }
            let cap = MAX_ZIP_ENTRY_BYTES.min(ratio_cap);
            let mut buf = Vec::new();
            f.take(cap + 1)
                .read_to_end(&mut buf)
                .map_err(|e| format!("read failed: {e}"))?;
            if buf.len() as u64 > size || buf.len() as u64 > cap {
                return Err(format!(
                    "entry inflates past its declared {size} bytes (limit {cap}): refused"
                ));
            }
            Ok(Some(buf))
        }
        Err(zip::result::ZipError::FileNotFound) => Ok(None),
        Err(e) => Err(e.to_string()),
    }
}

/// The depth size of a `.r3d` without `dw`/`dh`: the first depth entry present is decoded
/// (at most the RGB's pixel count of f32: depth is never finer than RGB) and its sample count
/// `n` split at the RGB's aspect, `dh = √(n·h/w)`, `dw = n/dh`, which must be exact. Returns the
/// size and the entry it came from.
fn infer_depth_size(
    zip: &mut zip::ZipArchive<File>,
    header: &Header,
) -> Result<((u32, u32), String), String> {
    let (w, h) = header
        .rgb_size
        .filter(|&(w, h)| w > 0 && h > 0)
        .ok_or("the metadata has no RGB size either")?;
    let max = 4 * w as usize * h as usize;
    for i in 0..header.frames {
        let name = format!("rgbd/{i}.depth");
        let Some(blob) = entry(zip, &name)? else {
            continue;
        };
        let raw = decode::lzfse(&blob, max).map_err(|e| format!("{name}: {e}"))?;
        if raw.is_empty() || raw.len() % 4 != 0 {
            return Err(format!(
                "{name}: {} bytes is not a whole number of f32 samples",
                raw.len()
            ));
        }
        let n = (raw.len() / 4) as u64;
        let dh = ((n as f64 * h as f64 / w as f64).sqrt()).round() as u64;
        if dh == 0 || !n.is_multiple_of(dh) {
            return Err(format!(
                "{name}: {n} samples do not form an image at the RGB's aspect {w}:{h}"
            ));
        }
        let dw = n / dh;
        // The aspect must match to a pixel: dw·h = dh·w within one column's worth.
        if (dw * h as u64).abs_diff(dh * w as u64) > h as u64 {
            return Err(format!(
                "{name}: {n} samples as {dw}x{dh} do not have the RGB's aspect {w}:{h}"
            ));
        }
        return Ok(((dw as u32, dh as u32), name));
    }
    Err("no rgbd/<i>.depth entry".into())
}

impl R3dSource {
    pub fn open(path: &Path) -> Result<R3dSource, IngestError> {
        let file = parallax_core::limits::open_regular(path)
            .map(|(f, _)| f)
            .map_err(|e| match e {
                parallax_core::limits::LimitError::Io { source, .. } => source,
                other => std::io::Error::other(other.to_string()),
            })
            .map_err(|e| {
                if e.kind() == std::io::ErrorKind::NotFound {
                    IngestError::Missing {
                        path: path.display().to_string(),
                        what: "the .r3d file".into(),
                    }
                } else {
                    IngestError::Io {
                        path: path.display().to_string(),
                        source: e,
                    }
                }
            })?;
        let mut zip = zip::ZipArchive::new(file).map_err(|e| IngestError::Invalid {
            path: path.display().to_string(),
            what: format!("not a readable zip archive: {e}"),
        })?;
        let meta_name = format!("{}:metadata", path.display());
        let bytes = entry(&mut zip, "metadata")
            .map_err(|what| IngestError::Invalid {
                path: meta_name.clone(),
                what,
            })?
            .ok_or_else(|| IngestError::Missing {
                path: meta_name.clone(),
                what: "a .r3d archive has a `metadata` entry with w, h, dw, dh, K, poses".into(),
            })?;
        let mut parsed = parse_metadata(&bytes, &meta_name, Format::R3d, path)?;
        if parsed.header.depth_size.is_none() {
            // Older Record3D versions wrote no dw/dh: the size follows from the data.
            let (size, from) = infer_depth_size(&mut zip, &parsed.header).map_err(|what| {
                IngestError::Invalid {
                    path: meta_name.clone(),
                    what: format!("no dw/dh, and the depth size cannot be inferred: {what}"),
                }
            })?;
            parsed.header.warnings.push(format!(
                "{meta_name}: no dw/dh (an older Record3D file); depth size {}x{} inferred from \
                 {from} (its sample count at the RGB's aspect)",
                size.0, size.1
            ));
            parsed.header.depth_size = Some(size);
        }
        let has_conf = zip.index_for_name("rgbd/0.conf").is_some();
        Ok(R3dSource {
            path: path.to_path_buf(),
            zip,
            parsed,
            has_conf,
        })
    }

    fn required(&mut self, name: &str) -> Result<Vec<u8>, FrameError> {
        let at = format!("{}:{name}", self.path.display());
        entry(&mut self.zip, name)
            .map_err(frame_err(&at))?
            .ok_or_else(|| FrameError {
                path: at,
                what: super::ENTRY_MISSING.into(),
            })
    }
}

impl Source for R3dSource {
    fn header(&self) -> &Header {
        &self.parsed.header
    }

    fn frame(&mut self, i: usize) -> Result<FrameData, FrameError> {
        let (dw, dh) = self.parsed.header.depth_size.unwrap_or((0, 0));
        let n = dw as usize * dh as usize;
        let jpg = format!("rgbd/{i}.jpg");
        let base = self.path.display().to_string();
        let at = |name: &str| format!("{base}:{name}");
        let rgb = decode::jpeg_rgb(&self.required(&jpg)?).map_err(frame_err(at(&jpg)))?;
        let dname = format!("rgbd/{i}.depth");
        let raw = decode::lzfse(&self.required(&dname)?, 4 * n).map_err(frame_err(at(&dname)))?;
        if raw.len() != 4 * n {
            return Err(FrameError {
                path: at(&dname),
                what: format!(
                    "truncated or wrong-size depth: {} bytes decoded, want {dw}x{dh} f32 = {}",
                    raw.len(),
                    4 * n
                ),
            });
        }
        let depth = ImageF32 {
            width: dw,
            height: dh,
            channels: 1,
            data: raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        };
        let cname = format!("rgbd/{i}.conf");
        let confidence = if self.has_conf {
            let c = decode::lzfse(&self.required(&cname)?, n).map_err(frame_err(at(&cname)))?;
            if c.len() != n {
                return Err(FrameError {
                    path: at(&cname),
                    what: format!(
                        "truncated or wrong-size confidence: {} bytes decoded, want {dw}x{dh} = {n}",
                        c.len()
                    ),
                });
            }
            Some(ImageU8 {
                width: dw,
                height: dh,
                channels: 1,
                data: c,
            })
        } else {
            None
        };
        Ok(FrameData {
            index: i as u64,
            device_ns: self.parsed.times_ns[i],
            world_from_cam: Some(self.parsed.poses[i]),
            rgb: Some(rgb),
            depth: Depth::MetresF32(depth),
            confidence,
            rgb_file: at(&jpg),
            depth_file: at(&dname),
            confidence_file: at(&cname),
        })
    }
}
