//! PNG reading and writing through the `png` crate: 8-bit grey/RGB/RGBA colour, 16-bit grey
//! depth (millimetres by the nerfstudio convention), and float images converted on the way.

use crate::error::{ReconError, Result};
use parallax_core::{ImageF32, ImageU16, ImageU8};
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;

/// A decoded PNG: 8-bit or 16-bit samples.
#[derive(Clone, Debug)]
pub enum PngImage {
    U8(ImageU8),
    U16(ImageU16),
}

impl PngImage {
    /// Samples scaled to [0, 1] (8-bit / 255, 16-bit / 65535).
    pub fn to_unit_f32(&self) -> ImageF32 {
        match self {
            PngImage::U8(img) => img.to_f32(),
            PngImage::U16(img) => ImageF32 {
                width: img.width,
                height: img.height,
                channels: img.channels,
                data: img.data.iter().map(|&v| v as f32 / 65535.0).collect(),
            },
        }
    }

    /// Raw sample values as floats (8-bit 0..255, 16-bit 0..65535): depth PNGs store integers.
    pub fn to_raw_f32(&self) -> ImageF32 {
        match self {
            PngImage::U8(img) => ImageF32 {
                width: img.width,
                height: img.height,
                channels: img.channels,
                data: img.data.iter().map(|&v| v as f32).collect(),
            },
            PngImage::U16(img) => ImageF32 {
                width: img.width,
                height: img.height,
                channels: img.channels,
                data: img.data.iter().map(|&v| v as f32).collect(),
            },
        }
    }

    pub fn channels(&self) -> u32 {
        match self {
            PngImage::U8(i) => i.channels,
            PngImage::U16(i) => i.channels,
        }
    }
}

/// Reads a PNG of any colour type; palettes and sub-byte depths are expanded to 8 bits.
pub fn read_png(path: &Path) -> Result<PngImage> {
    let (file, _) = parallax_core::limits::open_regular(path)?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let err = |e: png::DecodingError| ReconError::PngDecode {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut reader = decoder.read_info().map_err(err)?;
    // From the header, before the pixel buffer exists.
    parallax_core::limits::check_pixels(
        path,
        u64::from(reader.info().width),
        u64::from(reader.info().height),
    )?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(err)?;
    buf.truncate(info.buffer_size());
    let channels = info.color_type.samples() as u32;
    let (width, height) = (info.width, info.height);
    match info.bit_depth {
        png::BitDepth::Sixteen => {
            let data = buf
                .chunks_exact(2)
                .map(|b| u16::from_be_bytes([b[0], b[1]]))
                .collect();
            Ok(PngImage::U16(ImageU16 {
                width,
                height,
                channels,
                data,
            }))
        }
        png::BitDepth::Eight => Ok(PngImage::U8(ImageU8 {
            width,
            height,
            channels,
            data: buf,
        })),
        other => Err(ReconError::PngDecode {
            path: path.to_path_buf(),
            message: format!("unsupported bit depth {other:?} after expansion"),
        }),
    }
}

fn color_type(channels: u32, path: &Path) -> Result<png::ColorType> {
    Ok(match channels {
        1 => png::ColorType::Grayscale,
        2 => png::ColorType::GrayscaleAlpha,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        c => {
            return Err(ReconError::PngEncode {
                path: path.to_path_buf(),
                message: format!("{c} channels"),
            })
        }
    })
}

fn write_raw(
    path: &Path,
    width: u32,
    height: u32,
    channels: u32,
    depth: png::BitDepth,
    bytes: &[u8],
) -> Result<()> {
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| ReconError::io(dir, e))?;
        }
    }
    let file = File::create(path).map_err(|e| ReconError::io(path, e))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(color_type(channels, path)?);
    enc.set_depth(depth);
    let err = |e: png::EncodingError| ReconError::PngEncode {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut writer = enc.write_header().map_err(err)?;
    writer.write_image_data(bytes).map_err(err)?;
    writer.finish().map_err(err)
}

/// Writes an 8-bit PNG (1–4 channels).
pub fn write_png_u8(path: &Path, img: &ImageU8) -> Result<()> {
    write_raw(
        path,
        img.width,
        img.height,
        img.channels,
        png::BitDepth::Eight,
        &img.data,
    )
}

/// Writes a 16-bit PNG (1–4 channels).
pub fn write_png_u16(path: &Path, img: &ImageU16) -> Result<()> {
    let bytes: Vec<u8> = img.data.iter().flat_map(|v| v.to_be_bytes()).collect();
    write_raw(
        path,
        img.width,
        img.height,
        img.channels,
        png::BitDepth::Sixteen,
        &bytes,
    )
}

/// Writes a [0,1] float image as 8-bit PNG (clamped, rounded).
pub fn write_png_unit(path: &Path, img: &ImageF32) -> Result<()> {
    write_png_u8(path, &img.to_u8())
}

/// Writes metric depth (metres, 0 = invalid) as a 16-bit PNG with `metres_per_unit` per
/// count (nerfstudio's `depth_unit_scale_factor`, 1e-3 for millimetres). Depths beyond the
/// 16-bit range saturate.
pub fn write_depth_png(path: &Path, depth_m: &ImageF32, metres_per_unit: f32) -> Result<()> {
    let data = depth_m
        .data
        .iter()
        .map(|&d| {
            if d.is_finite() && d > 0.0 {
                (d / metres_per_unit).round().clamp(0.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    write_png_u16(
        path,
        &ImageU16 {
            width: depth_m.width,
            height: depth_m.height,
            channels: 1,
            data,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_u8_and_u16() {
        let dir = crate::test_util::temp_dir("png_rt");
        let mut img = ImageU8::new(5, 3, 3);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = (i * 7 % 256) as u8;
        }
        let p = dir.join("a.png");
        write_png_u8(&p, &img).unwrap();
        match read_png(&p).unwrap() {
            PngImage::U8(back) => assert_eq!(back, img),
            other => panic!("expected 8-bit, got {other:?}"),
        }
        let depth = ImageF32 {
            width: 2,
            height: 2,
            channels: 1,
            data: vec![0.0, 1.234, 65.0, f32::NAN],
        };
        let p = dir.join("d.png");
        write_depth_png(&p, &depth, 1e-3).unwrap();
        let back = read_png(&p).unwrap().to_raw_f32();
        assert_eq!(back.data, vec![0.0, 1234.0, 65000.0, 0.0]);
    }
}
