//! Reading calibration images as grey floats in [0, 1]: PNG (8/16-bit, via `png`), baseline
//! JPEG (via `jpeg-decoder`, pure Rust) and uncompressed TIFF strips (our own reader: that is
//! what camera toolboxes such as Bouguet's write, and a full TIFF crate is not worth its weight).

use super::GrayImage;
use std::path::Path;
use thiserror::Error;

/// Errors reading an image file.
#[derive(Debug, Error)]
pub enum ImageIoError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Decode { path: String, message: String },
    #[error("{path}: unsupported image: {message}")]
    Unsupported { path: String, message: String },
    /// Refused before decoding: not a regular file, too large, or over the pixel budget.
    #[error(transparent)]
    Limit(#[from] parallax_core::limits::LimitError),
}

/// The pixel budget, checked from the header before any pixel buffer is allocated.
fn check_pixels(p: &str, w: u32, h: u32) -> Result<(), ImageIoError> {
    Ok(parallax_core::limits::check_pixels(
        Path::new(p),
        u64::from(w),
        u64::from(h),
    )?)
}

/// Reads `path` (by extension: .png, .jpg/.jpeg, .tif/.tiff) as a grey image in [0, 1].
pub fn load_gray(path: &Path) -> Result<GrayImage, ImageIoError> {
    let p = path.display().to_string();
    let bytes =
        parallax_core::limits::read_file(path, parallax_core::limits::MAX_IMAGE_FILE_BYTES)?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match ext.as_str() {
        "png" => decode_png(&bytes, &p),
        "jpg" | "jpeg" => decode_jpeg(&bytes, &p),
        "tif" | "tiff" => decode_tiff(&bytes, &p),
        _ => Err(ImageIoError::Unsupported {
            path: p,
            message: format!("unknown extension `{ext}` (png, jpg, tif)"),
        }),
    }
}

/// Writes an 8-bit grey or RGB PNG.
pub fn save_png_u8(
    path: &Path,
    width: u32,
    height: u32,
    channels: u32,
    data: &[u8],
) -> Result<(), ImageIoError> {
    let p = path.display().to_string();
    let file = std::fs::File::create(path).map_err(|source| ImageIoError::Io {
        path: p.clone(),
        source,
    })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(match channels {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        _ => {
            return Err(ImageIoError::Unsupported {
                path: p,
                message: format!("{channels} channels"),
            })
        }
    });
    enc.set_depth(png::BitDepth::Eight);
    let dec_err = |e: png::EncodingError| ImageIoError::Decode {
        path: p.clone(),
        message: e.to_string(),
    };
    let mut w = enc.write_header().map_err(dec_err)?;
    w.write_image_data(data).map_err(dec_err)?;
    Ok(())
}

fn decode_png(bytes: &[u8], p: &str) -> Result<GrayImage, ImageIoError> {
    let err = |e: png::DecodingError| ImageIoError::Decode {
        path: p.to_string(),
        message: e.to_string(),
    };
    let mut dec = png::Decoder::new(bytes);
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(err)?;
    check_pixels(p, reader.info().width, reader.info().height)?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(err)?;
    let (w, h) = (info.width, info.height);
    let ch = info.color_type.samples();
    // Alpha is dropped: grey+alpha → grey, RGBA → RGB.
    let colour = if ch >= 3 { 3 } else { 1 };
    let n = w as usize * h as usize;
    let mut out = GrayImage::new(w, h);
    match info.bit_depth {
        png::BitDepth::Sixteen => {
            for i in 0..n {
                let mut s = 0.0f32;
                for c in 0..colour {
                    let k = 2 * (i * ch + c);
                    s += u16::from_be_bytes([buf[k], buf[k + 1]]) as f32;
                }
                out.data[i] = s / (colour as f32 * 65535.0);
            }
        }
        _ => {
            for i in 0..n {
                let s: f32 = (0..colour).map(|c| buf[i * ch + c] as f32).sum();
                out.data[i] = s / (colour as f32 * 255.0);
            }
        }
    }
    Ok(out)
}

fn decode_jpeg(bytes: &[u8], p: &str) -> Result<GrayImage, ImageIoError> {
    let mut dec = jpeg_decoder::Decoder::new(bytes);
    dec.read_info().map_err(|e| ImageIoError::Decode {
        path: p.to_string(),
        message: e.to_string(),
    })?;
    if let Some(i) = dec.info() {
        check_pixels(p, u32::from(i.width), u32::from(i.height))?;
    }
    let pixels = dec.decode().map_err(|e| ImageIoError::Decode {
        path: p.to_string(),
        message: e.to_string(),
    })?;
    let info = dec.info().ok_or_else(|| ImageIoError::Decode {
        path: p.to_string(),
        message: "no image info".into(),
    })?;
    let (w, h) = (info.width as u32, info.height as u32);
    let n = w as usize * h as usize;
    let mut out = GrayImage::new(w, h);
    match info.pixel_format {
        jpeg_decoder::PixelFormat::L8 => {
            for (o, &v) in out.data.iter_mut().zip(&pixels) {
                *o = v as f32 / 255.0;
            }
        }
        jpeg_decoder::PixelFormat::L16 => {
            for (i, o) in out.data.iter_mut().enumerate() {
                *o = u16::from_be_bytes([pixels[2 * i], pixels[2 * i + 1]]) as f32 / 65535.0;
            }
        }
        jpeg_decoder::PixelFormat::RGB24 => {
            for i in 0..n {
                let s: f32 = (0..3).map(|c| pixels[3 * i + c] as f32).sum();
                out.data[i] = s / (3.0 * 255.0);
            }
        }
        jpeg_decoder::PixelFormat::CMYK32 => {
            return Err(ImageIoError::Unsupported {
                path: p.to_string(),
                message: "CMYK JPEG".into(),
            })
        }
    }
    Ok(out)
}

/// Baseline TIFF: one image, uncompressed, chunky, 8 or 16 bits, grey or RGB.
fn decode_tiff(b: &[u8], p: &str) -> Result<GrayImage, ImageIoError> {
    let bad = |m: &str| ImageIoError::Unsupported {
        path: p.to_string(),
        message: format!("TIFF: {m}"),
    };
    if b.len() < 8 {
        return Err(bad("truncated header"));
    }
    let le = match &b[0..2] {
        b"II" => true,
        b"MM" => false,
        _ => return Err(bad("not a TIFF")),
    };
    let u16_at = |o: usize| -> Option<u32> {
        let s = b.get(o..o + 2)?;
        Some(if le {
            u16::from_le_bytes([s[0], s[1]])
        } else {
            u16::from_be_bytes([s[0], s[1]])
        } as u32)
    };
    let u32_at = |o: usize| -> Option<u32> {
        let s = b.get(o..o + 4)?;
        let a = [s[0], s[1], s[2], s[3]];
        Some(if le {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        })
    };
    let ifd = u32_at(4).ok_or_else(|| bad("truncated"))? as usize;
    let n = u16_at(ifd).ok_or_else(|| bad("truncated IFD"))? as usize;
    let (mut w, mut h, mut bps, mut comp, mut photo, mut spp) = (0, 0, 8, 1, 1, 1);
    let (mut offsets, mut rows_per_strip) = (Vec::new(), u32::MAX);
    for e in 0..n {
        let o = ifd + 2 + 12 * e;
        let (tag, typ, count) = (
            u16_at(o).ok_or_else(|| bad("truncated IFD"))?,
            u16_at(o + 2).ok_or_else(|| bad("truncated IFD"))?,
            u32_at(o + 4).ok_or_else(|| bad("truncated IFD"))? as usize,
        );
        // Values: SHORT (3) or LONG (4); inline when they fit in 4 bytes.
        let size = if typ == 3 { 2 } else { 4 };
        let base = if size * count <= 4 {
            o + 8
        } else {
            u32_at(o + 8).ok_or_else(|| bad("truncated IFD"))? as usize
        };
        let val = |i: usize| -> Option<u32> {
            if typ == 3 {
                u16_at(base + 2 * i)
            } else {
                u32_at(base + 4 * i)
            }
        };
        let first = val(0).ok_or_else(|| bad("truncated value"))?;
        match tag {
            256 => w = first,
            257 => h = first,
            258 => bps = first,
            259 => comp = first,
            262 => photo = first,
            273 => {
                offsets = (0..count)
                    .map(|i| val(i).map(|v| v as usize))
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| bad("truncated strip offsets"))?
            }
            277 => spp = first,
            278 => rows_per_strip = first,
            284 if first != 1 => return Err(bad("planar configuration")),
            _ => {}
        }
    }
    if comp != 1 {
        return Err(bad(&format!("compression {comp} (only uncompressed)")));
    }
    if !(bps == 8 || bps == 16) || w == 0 || h == 0 || offsets.is_empty() {
        return Err(bad(&format!("{w}x{h}, {bps} bits")));
    }
    check_pixels(p, w, h)?;
    let bytes_ps = (bps / 8) as usize;
    let spp = spp.max(1) as usize;
    let row_bytes = w as usize * spp * bytes_ps;
    let rows_per_strip = rows_per_strip.min(h) as usize;
    let colour = if spp >= 3 { 3 } else { 1 };
    let maxv = if bps == 8 { 255.0 } else { 65535.0 };
    let mut out = GrayImage::new(w, h);
    for y in 0..h as usize {
        let strip = y / rows_per_strip;
        let start = offsets.get(strip).ok_or_else(|| bad("missing strip"))?
            + (y % rows_per_strip) * row_bytes;
        let row = b
            .get(start..start + row_bytes)
            .ok_or_else(|| bad("truncated pixel data"))?;
        for x in 0..w as usize {
            let mut s = 0.0f32;
            for c in 0..colour {
                let k = (x * spp + c) * bytes_ps;
                s += if bytes_ps == 1 {
                    row[k] as f32
                } else if le {
                    u16::from_le_bytes([row[k], row[k + 1]]) as f32
                } else {
                    u16::from_be_bytes([row[k], row[k + 1]]) as f32
                };
            }
            let v = s / (colour as f32 * maxv);
            // Photometric 0 = WhiteIsZero.
            out.data[y * w as usize + x] = if photo == 0 { 1.0 - v } else { v };
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_and_tiff_strip() {
        let dir = std::env::temp_dir().join(format!("parallax-imageio-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.png");
        let data: Vec<u8> = (0..12u8).map(|i| i * 20).collect();
        save_png_u8(&path, 4, 3, 1, &data).unwrap();
        let g = load_gray(&path).unwrap();
        assert_eq!((g.width, g.height), (4, 3));
        assert_eq!(g.at(3, 2), 220.0 / 255.0);
        // A 3x2 8-bit grey little-endian TIFF with one strip at offset 8 + IFD after it.
        let mut t = b"II*\0".to_vec();
        let pix = [0u8, 51, 102, 153, 204, 255];
        t.extend_from_slice(&(8u32 + 6).to_le_bytes());
        t.extend_from_slice(&pix);
        let entries: [(u16, u16, u32, u32); 6] = [
            (256, 3, 1, 3),
            (257, 3, 1, 2),
            (258, 3, 1, 8),
            (259, 3, 1, 1),
            (262, 3, 1, 1),
            (273, 4, 1, 8),
        ];
        t.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        for (tag, typ, count, val) in entries {
            t.extend_from_slice(&tag.to_le_bytes());
            t.extend_from_slice(&typ.to_le_bytes());
            t.extend_from_slice(&count.to_le_bytes());
            t.extend_from_slice(&val.to_le_bytes());
        }
        t.extend_from_slice(&0u32.to_le_bytes());
        let g = decode_tiff(&t, "t.tif").unwrap();
        assert_eq!((g.width, g.height), (3, 2));
        assert_eq!(g.at(0, 1), 0.6);
        std::fs::remove_dir_all(&dir).ok();
    }
}
