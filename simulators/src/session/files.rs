//! Minimal writers for the calibration benchmark formats (../shared/bench/calib/FORMAT.md:
//! `calib-bench-dataset`, `calib-bench-truth`) and mrcal's `.cameramodel`, plus PNG output.
//! (Written here because calib's dataset / cameramodel modules had not landed yet; switch to
//! them when they do.)

use crate::SimError;
use parallax_core::pose::RtJson;
use parallax_core::{ImageU16, ImageU8};
use serde::Serialize;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;

/// FORMAT.md version written.
pub const FORMAT_VERSION: u32 = 1;
/// FORMAT.md: observations are rounded to 0.001 px.
pub const STORED_PRECISION_PX: f64 = 0.001;
pub const PIXEL_CONVENTION: &str =
    "pixel centers at integer coordinates; (0,0) is the center of the top-left pixel";

#[derive(Clone, Debug, Serialize)]
pub struct DatasetCamera {
    pub id: u32,
    pub image_width: u32,
    pub image_height: u32,
    pub focal_estimate_px: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nominal_rt_cam_from_rig: Option<RtJson>,
}

#[derive(Clone, Debug, Serialize)]
pub struct RigTolerance {
    pub rot_deg: f64,
    pub trans_mm: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct BoardJson {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(flatten)]
    pub fields: serde_json::Map<String, Value>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ObservationJson {
    pub camera: u32,
    pub frame: u32,
    pub corners: Vec<Option<[f64; 2]>>,
}

/// `calib-bench-dataset`.
#[derive(Clone, Debug, Serialize)]
pub struct DatasetFile {
    pub format: &'static str,
    pub format_version: u32,
    pub name: String,
    pub description: String,
    pub pixel_convention: &'static str,
    pub cameras: Vec<DatasetCamera>,
    pub rig_tolerance: Option<RigTolerance>,
    pub board: BoardJson,
    pub noise_px_stdev: f64,
    pub observations: Vec<ObservationJson>,
}

#[derive(Clone, Debug, Serialize)]
pub struct TruthCamera {
    pub id: u32,
    pub lensmodel: &'static str,
    pub intrinsics: Vec<f64>,
    pub image_width: u32,
    pub image_height: u32,
    pub rt_cam_from_rig: RtJson,
}

#[derive(Clone, Debug, Serialize)]
pub struct BoardWarpJson {
    pub model: &'static str,
    pub kx_m: f64,
    pub ky_m: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct BoardPoseJson {
    pub frame: u32,
    pub rt_rig_from_board: RtJson,
}

#[derive(Clone, Debug, Serialize)]
pub struct NoiseJson {
    pub pixel_stdev: f64,
    pub distribution: &'static str,
    pub outlier_frac: f64,
    pub outlier_px: f64,
    pub n_outliers_injected: u32,
    pub stored_precision_px: f64,
}

/// `calib-bench-truth`.
#[derive(Clone, Debug, Serialize)]
pub struct TruthFile {
    pub format: &'static str,
    pub format_version: u32,
    pub name: String,
    pub rig_frame: &'static str,
    pub cameras: Vec<TruthCamera>,
    pub board_warp: BoardWarpJson,
    pub board_poses: Vec<BoardPoseJson>,
    pub noise: NoiseJson,
}

pub const WARP_MODEL: &str = "mrcal calobject_warp: z += 4*kx*xr*(1-xr) + 4*ky*yr*(1-yr), \
                              xr=col/(cols-1), yr=row/(rows-1)";

/// JSON with every list of scalars (or of lists of scalars) on one line, like the bench's
/// files: one observation or board pose per line, diff-friendly and compact.
pub fn compact_json(v: &Value) -> String {
    let mut s = String::new();
    write_compact(v, 0, &mut s);
    s.push('\n');
    s
}

fn is_flat(v: &Value) -> bool {
    match v {
        Value::Array(a) => a.iter().all(|x| match x {
            Value::Array(b) => b.iter().all(|y| !y.is_array() && !y.is_object()),
            Value::Object(_) => false,
            _ => true,
        }),
        _ => false,
    }
}

fn write_compact(v: &Value, indent: usize, out: &mut String) {
    let pad = " ".repeat(indent);
    match v {
        Value::Object(m) if !m.is_empty() => {
            out.push_str("{\n");
            let n = m.len();
            for (i, (k, val)) in m.iter().enumerate() {
                let _ = write!(out, "{pad} {}: ", Value::String(k.clone()));
                write_compact(val, indent + 1, out);
                out.push_str(if i + 1 < n { ",\n" } else { "\n" });
            }
            out.push_str(&pad);
            out.push('}');
        }
        Value::Array(a) if !a.is_empty() && !is_flat(v) => {
            out.push_str("[\n");
            for (i, val) in a.iter().enumerate() {
                out.push_str(&pad);
                out.push(' ');
                write_compact(val, indent + 1, out);
                out.push_str(if i + 1 < a.len() { ",\n" } else { "\n" });
            }
            out.push_str(&pad);
            out.push(']');
        }
        _ => out.push_str(&v.to_string()),
    }
}

/// Writes `value` as compact JSON to `path`.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), SimError> {
    let v = serde_json::to_value(value).map_err(|source| SimError::Json {
        path: path.display().to_string(),
        source,
    })?;
    std::fs::write(path, compact_json(&v)).map_err(|e| SimError::io(path, e))
}

fn png_err(path: &Path, e: impl std::fmt::Display) -> SimError {
    SimError::Png {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Encodes an 8-bit grey or RGB image as PNG bytes (fast deflate: simulated sessions are large).
pub fn encode_png_u8(img: &ImageU8, path_for_errors: &Path) -> Result<Vec<u8>, SimError> {
    let color = match img.channels {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        n => return Err(png_err(path_for_errors, format!("{n} channels"))),
    };
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, img.width, img.height);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc
            .write_header()
            .map_err(|e| png_err(path_for_errors, e))?;
        w.write_image_data(&img.data)
            .map_err(|e| png_err(path_for_errors, e))?;
    }
    Ok(buf)
}

/// Writes an 8-bit grey or RGB PNG.
pub fn write_png_u8(path: &Path, img: &ImageU8) -> Result<(), SimError> {
    let bytes = encode_png_u8(img, path)?;
    std::fs::write(path, bytes).map_err(|e| SimError::io(path, e))
}

/// Writes a 16-bit grey PNG (depth in mm).
pub fn write_png_u16(path: &Path, img: &ImageU16) -> Result<(), SimError> {
    if img.channels != 1 {
        return Err(png_err(path, "16-bit PNGs are written grey only"));
    }
    let mut buf = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut buf, img.width, img.height);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header().map_err(|e| png_err(path, e))?;
        let be: Vec<u8> = img.data.iter().flat_map(|v| v.to_be_bytes()).collect();
        w.write_image_data(&be).map_err(|e| png_err(path, e))?;
    }
    std::fs::write(path, buf).map_err(|e| SimError::io(path, e))
}

/// Reads an 8-bit grey/RGB or 16-bit grey PNG into (width, height, channels, samples as u16).
pub fn read_png(path: &Path) -> Result<(u32, u32, u32, Vec<u16>), SimError> {
    let file = std::fs::File::open(path).map_err(|e| SimError::io(path, e))?;
    let dec = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = dec.read_info().map_err(|e| png_err(path, e))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| png_err(path, e))?;
    let ch = info.color_type.samples() as u32;
    let data = match info.bit_depth {
        png::BitDepth::Eight => buf[..info.buffer_size()]
            .iter()
            .map(|&v| v as u16)
            .collect(),
        png::BitDepth::Sixteen => buf[..info.buffer_size()]
            .chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect(),
        d => return Err(png_err(path, format!("unsupported bit depth {d:?}"))),
    };
    Ok((info.width, info.height, ch, data))
}

/// Creates a directory and its parents.
pub fn create_dir(path: &Path) -> Result<(), SimError> {
    std::fs::create_dir_all(path).map_err(|e| SimError::io(path, e))
}
