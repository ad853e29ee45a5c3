//! Reading calibration images: PNG (8/16-bit, via `png`), baseline JPEG (via `jpeg-decoder`,
//! pure Rust), uncompressed TIFF strips (our own reader: that is what camera toolboxes such as
//! Bouguet's write, and a full TIFF crate is not worth its weight) and a recording's raw frames
//! (pixel format and size from its `frames.csv` row), and a recording's compressed `.pxc`
//! frames (Rice or LZ4, decoded by `parallax_capture::record::codec`, which checks the header
//! against the pixel budget and the payload size before allocating). This is the one loading path of
//! calibration and rectification: [`load`] keeps colour and bit depth (rectification warps
//! the pixels), [`load_gray`] gives the detector's grey floats in [0, 1]. Every error names
//! the file.

use super::GrayImage;
use parallax_core::PixelFormat;
use std::path::{Path, PathBuf};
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

/// Where an image comes from: a file that says what it is (by extension), or a recording's
/// frame, whose pixel format and size only the recording knows.
#[derive(Clone, Debug, PartialEq)]
pub enum ImageSource {
    File(PathBuf),
    /// A recording's frame: raw bytes decode by `format` and size; PNG and `.pxc` files by
    /// their own headers, which must agree with the row (a `.pxc` header is checked before
    /// decoding); a Bayer frame is demosaiced (bilinear, [`parallax_core::bayer`]) to RGB.
    Recorded {
        path: PathBuf,
        format: PixelFormat,
        width: u32,
        height: u32,
    },
}

impl ImageSource {
    /// The frame of a recording's `frames.csv` row, with the row's pixel format and size.
    /// A path that leaves the recording or an unknown pixel format is refused, naming the file.
    pub fn of_row(
        dir: &Path,
        row: &parallax_capture::record::rows::FrameRow,
    ) -> Result<ImageSource, ImageIoError> {
        use parallax_capture::record::{encode::parse_format, reader::row_path};
        let path = row_path(dir, row).map_err(|e| ImageIoError::Unsupported {
            path: dir.display().to_string(),
            message: e.to_string(),
        })?;
        let format = parse_format(&row.pixel_format).ok_or_else(|| ImageIoError::Unsupported {
            path: path.display().to_string(),
            message: format!("unknown pixel format `{}`", row.pixel_format),
        })?;
        Ok(ImageSource::Recorded {
            path,
            format,
            width: row.width,
            height: row.height,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        match self {
            ImageSource::File(p) | ImageSource::Recorded { path: p, .. } => p,
        }
    }
}

impl From<PathBuf> for ImageSource {
    fn from(p: PathBuf) -> Self {
        ImageSource::File(p)
    }
}

/// A decoded image: 1 (grey) or 3 (RGB) channels, alpha dropped, samples up to `max`
/// (255 for 8-bit sources, 65535 for 16-bit ones).
#[derive(Clone, Debug, PartialEq)]
pub struct DecodedImage {
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub max: u16,
    /// Row-major, interleaved.
    pub samples: Vec<u16>,
}

impl DecodedImage {
    /// Grey in [0, 1]: the channels' mean over `max`.
    pub fn to_gray(&self) -> GrayImage {
        let ch = self.channels as usize;
        // A division, not a reciprocal's product: the same floats the detector always saw.
        let denom = ch as f32 * self.max as f32;
        let mut out = GrayImage::new(self.width, self.height);
        for (o, px) in out.data.iter_mut().zip(self.samples.chunks_exact(ch)) {
            *o = px.iter().map(|&v| v as f32).sum::<f32>() / denom;
        }
        out
    }

    /// 8-bit samples (16-bit ones keep their high byte).
    pub fn to_u8(&self) -> Vec<u8> {
        if self.max <= 255 {
            self.samples.iter().map(|&v| v as u8).collect()
        } else {
            self.samples.iter().map(|&v| (v >> 8) as u8).collect()
        }
    }
}

/// Reads `path` (by extension: .png, .jpg/.jpeg, .tif/.tiff) as a grey image in [0, 1].
pub fn load_gray(path: &Path) -> Result<GrayImage, ImageIoError> {
    Ok(load(&ImageSource::File(path.to_path_buf()))?.to_gray())
}

/// Reads an image of any supported source, keeping its channels and depth.
pub fn load(src: &ImageSource) -> Result<DecodedImage, ImageIoError> {
    let path = src.path();
    let p = path.display().to_string();
    let bytes =
        parallax_core::limits::read_file(path, parallax_core::limits::MAX_IMAGE_FILE_BYTES)?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let ImageSource::Recorded {
        format,
        width,
        height,
        ..
    } = *src
    else {
        return decode_by_extension(&bytes, &ext, &p);
    };
    let img = match ext.as_str() {
        "raw" => decode_raw(&bytes, format, width, height, &p)?,
        parallax_capture::record::codec::EXTENSION => {
            parallax_capture::record::encode::check_pxc_header(&bytes, format, width, height)
                .map_err(|message| ImageIoError::Decode {
                    path: p.clone(),
                    message,
                })?;
            decode_pxc(&bytes, &p)?
        }
        _ => decode_by_extension(&bytes, &ext, &p)?,
    };
    if (img.width, img.height) != (width, height) {
        return Err(ImageIoError::Decode {
            path: p,
            message: format!(
                "{}x{} pixels, the recording's row says {width}x{height}",
                img.width, img.height
            ),
        });
    }
    match format.bayer_pattern() {
        Some(pattern) => demosaic(img, pattern, &p),
        None => Ok(img),
    }
}

/// A Bayer frame (one 8-bit channel of mosaic samples) demosaiced to RGB.
fn demosaic(
    img: DecodedImage,
    pattern: parallax_core::BayerPattern,
    p: &str,
) -> Result<DecodedImage, ImageIoError> {
    if img.channels != 1 || img.max != 255 {
        return Err(ImageIoError::Unsupported {
            path: p.to_string(),
            message: format!(
                "a Bayer frame must hold one 8-bit channel, this one has {} of max {}",
                img.channels, img.max
            ),
        });
    }
    let mosaic = parallax_core::ImageU8 {
        width: img.width,
        height: img.height,
        channels: 1,
        data: img.samples.iter().map(|&v| v as u8).collect(),
    };
    let rgb = parallax_core::bayer::demosaic_bilinear(&mosaic, pattern);
    Ok(DecodedImage {
        width: rgb.width,
        height: rgb.height,
        channels: 3,
        max: 255,
        samples: rgb.data.iter().map(|&v| u16::from(v)).collect(),
    })
}

fn decode_by_extension(bytes: &[u8], ext: &str, p: &str) -> Result<DecodedImage, ImageIoError> {
    let (bytes, p) = (bytes, p.to_string());
    match ext {
        "png" => decode_png(bytes, &p),
        "jpg" | "jpeg" => decode_jpeg(bytes, &p),
        "tif" | "tiff" => decode_tiff(bytes, &p),
        parallax_capture::record::codec::EXTENSION => decode_pxc(bytes, &p),
        _ => Err(ImageIoError::Unsupported {
            path: p,
            message: format!("unknown extension `{ext}` (png, jpg, tif, pxc)"),
        }),
    }
}

fn check_size(w: u32, h: u32, p: &str) -> Result<(), ImageIoError> {
    if w == 0 || h == 0 {
        return Err(ImageIoError::Unsupported {
            path: p.to_string(),
            message: format!("{w}x{h} pixels"),
        });
    }
    check_pixels(p, w, h)
}

/// A recording's raw frame: bytes as received, little-endian (see the recorder's `encode`).
/// YUYV gives its luma; depth formats are not images of light and are refused.
fn decode_raw(
    b: &[u8],
    format: PixelFormat,
    w: u32,
    h: u32,
    p: &str,
) -> Result<DecodedImage, ImageIoError> {
    check_size(w, h, p)?;
    let n = w as usize * h as usize;
    let unsupported = |m: String| ImageIoError::Unsupported {
        path: p.to_string(),
        message: m,
    };
    let Some(bpp) = format.bytes_per_pixel() else {
        return Err(unsupported(format!("raw {format:?} frame")));
    };
    if b.len() != n * bpp {
        return Err(ImageIoError::Decode {
            path: p.to_string(),
            message: format!(
                "raw {format:?} {w}x{h} needs {} bytes, the file has {}",
                n * bpp,
                b.len()
            ),
        });
    }
    let (channels, max, samples) = match format {
        // Bayer: the mosaic samples, demosaiced by the caller.
        f if f == PixelFormat::Grey8 || f.bayer_pattern().is_some() => {
            (1, 255, b.iter().map(|&v| v as u16).collect())
        }
        PixelFormat::Rgb8 => (3, 255, b.iter().map(|&v| v as u16).collect()),
        // Y0 U Y1 V: every even byte is a pixel's luma.
        PixelFormat::Yuyv => (1, 255, b.iter().step_by(2).map(|&v| v as u16).collect()),
        PixelFormat::Grey16 => (
            1,
            u16::MAX,
            b.chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect(),
        ),
        f => {
            return Err(unsupported(format!(
                "{f:?} is depth, not an image to detect in"
            )))
        }
    };
    Ok(DecodedImage {
        width: w,
        height: h,
        channels,
        max,
        samples,
    })
}

/// A `.pxc` frame: grey or RGB, 8 or 16 bits (a mosaic decodes as its sensor values; a
/// recording's Bayer row demosaics them, see [`ImageSource::Recorded`]).
fn decode_pxc(b: &[u8], p: &str) -> Result<DecodedImage, ImageIoError> {
    use parallax_capture::record::codec::{decode, CodecError, Decoded};
    let img = decode(b).map_err(|e| match e {
        CodecError::Limit(parallax_core::limits::LimitError::Pixels {
            width,
            height,
            pixels,
            budget,
            ..
        }) => ImageIoError::Limit(parallax_core::limits::LimitError::Pixels {
            path: PathBuf::from(p),
            width,
            height,
            pixels,
            budget,
        }),
        e => ImageIoError::Decode {
            path: p.to_string(),
            message: e.to_string(),
        },
    })?;
    let (w, h, ch, max, samples): (u32, u32, u32, u16, Vec<u16>) = match img {
        Decoded::U8(i) => (
            i.width,
            i.height,
            i.channels,
            255,
            i.data.iter().map(|&v| u16::from(v)).collect(),
        ),
        Decoded::U16(i) => (i.width, i.height, i.channels, 65535, i.data),
    };
    if !matches!(ch, 1 | 3) {
        return Err(ImageIoError::Unsupported {
            path: p.to_string(),
            message: format!("PXC frame with {ch} channels (grey or RGB)"),
        });
    }
    Ok(DecodedImage {
        width: w,
        height: h,
        channels: ch,
        max,
        samples,
    })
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

fn decode_png(bytes: &[u8], p: &str) -> Result<DecodedImage, ImageIoError> {
    let err = |e: png::DecodingError| ImageIoError::Decode {
        path: p.to_string(),
        message: e.to_string(),
    };
    let mut dec = png::Decoder::new(bytes);
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().map_err(err)?;
    {
        let info = reader.info();
        check_size(info.width, info.height, p)?;
    }
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(err)?;
    let (w, h) = (info.width, info.height);
    let ch = info.color_type.samples();
    // Alpha is dropped: grey+alpha → grey, RGBA → RGB.
    let colour = if ch >= 3 { 3 } else { 1 };
    let n = w as usize * h as usize;
    let sixteen = info.bit_depth == png::BitDepth::Sixteen;
    let mut samples = Vec::with_capacity(n * colour);
    for i in 0..n {
        for c in 0..colour {
            let k = i * ch + c;
            samples.push(if sixteen {
                u16::from_be_bytes([buf[2 * k], buf[2 * k + 1]])
            } else {
                buf[k] as u16
            });
        }
    }
    Ok(DecodedImage {
        width: w,
        height: h,
        channels: colour as u32,
        max: if sixteen { 65535 } else { 255 },
        samples,
    })
}

/// Whether a JPEG's entropy-coded data ends: the decoder fills a truncated scan with zeros
/// without complaint, so a file cut short would decode as a half-grey image. The last
/// end-of-image marker must follow the last start-of-scan (an EXIF thumbnail's own EOI comes
/// before the main image's scan).
fn jpeg_is_complete(b: &[u8]) -> bool {
    let last = |m: u8| b.windows(2).rposition(|w| w == [0xFF, m]);
    match (last(0xDA), last(0xD9)) {
        (Some(sos), Some(eoi)) => eoi > sos,
        _ => false,
    }
}

fn decode_jpeg(bytes: &[u8], p: &str) -> Result<DecodedImage, ImageIoError> {
    let mut dec = jpeg_decoder::Decoder::new(bytes);
    let derr = |message: String| ImageIoError::Decode {
        path: p.to_string(),
        message,
    };
    dec.read_info().map_err(|e| derr(e.to_string()))?;
    let info = dec.info().ok_or_else(|| derr("no image info".into()))?;
    check_size(info.width as u32, info.height as u32, p)?;
    if !jpeg_is_complete(bytes) {
        return Err(derr(
            "truncated JPEG (no end-of-image marker after the scan)".into(),
        ));
    }
    let pixels = dec.decode().map_err(|e| derr(e.to_string()))?;
    let (w, h) = (info.width as u32, info.height as u32);
    let (channels, max, samples): (u32, u16, Vec<u16>) = match info.pixel_format {
        jpeg_decoder::PixelFormat::L8 => (1, 255, pixels.iter().map(|&v| v as u16).collect()),
        jpeg_decoder::PixelFormat::L16 => (
            1,
            65535,
            pixels
                .chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect(),
        ),
        jpeg_decoder::PixelFormat::RGB24 => (3, 255, pixels.iter().map(|&v| v as u16).collect()),
        jpeg_decoder::PixelFormat::CMYK32 => {
            return Err(ImageIoError::Unsupported {
                path: p.to_string(),
                message: "CMYK JPEG".into(),
            })
        }
    };
    if samples.len() != w as usize * h as usize * channels as usize {
        return Err(derr(format!(
            "decoded {} samples for {w}x{h}x{channels}",
            samples.len()
        )));
    }
    Ok(DecodedImage {
        width: w,
        height: h,
        channels,
        max,
        samples,
    })
}

/// Baseline TIFF: one image, uncompressed, chunky, 8 or 16 bits, grey or RGB.
fn decode_tiff(b: &[u8], p: &str) -> Result<DecodedImage, ImageIoError> {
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
    check_size(w, h, p)?;
    // Uncompressed strips: the file must hold every declared row before anything is
    // allocated for them (a 100-byte file cannot declare a 100 MP image into memory).
    if (row_bytes as u64).saturating_mul(u64::from(h)) > b.len() as u64 {
        return Err(bad(&format!(
            "{w}x{h} needs {} bytes of pixels, the file has {}",
            row_bytes as u64 * u64::from(h),
            b.len()
        )));
    }
    let maxv: u16 = if bps == 8 { 255 } else { 65535 };
    let mut samples = Vec::with_capacity(w as usize * h as usize * colour);
    for y in 0..h as usize {
        let strip = y / rows_per_strip;
        let start = offsets.get(strip).ok_or_else(|| bad("missing strip"))?
            + (y % rows_per_strip) * row_bytes;
        let row = b
            .get(start..start + row_bytes)
            .ok_or_else(|| bad("truncated pixel data"))?;
        for x in 0..w as usize {
            for c in 0..colour {
                let k = (x * spp + c) * bytes_ps;
                let v = if bytes_ps == 1 {
                    row[k] as u16
                } else if le {
                    u16::from_le_bytes([row[k], row[k + 1]])
                } else {
                    u16::from_be_bytes([row[k], row[k + 1]])
                };
                // Photometric 0 = WhiteIsZero.
                samples.push(if photo == 0 { maxv - v.min(maxv) } else { v });
            }
        }
    }
    Ok(DecodedImage {
        width: w,
        height: h,
        channels: colour as u32,
        max: maxv,
        samples,
    })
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
        let g = decode_tiff(&t, "t.tif").unwrap().to_gray();
        assert_eq!((g.width, g.height), (3, 2));
        assert_eq!(g.at(0, 1), 0.6);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// TIFF headers declaring more pixels than the budget, or more than the file holds, are
    /// refused before any pixel buffer is allocated, naming the file.
    #[test]
    fn tiff_header_bombs_are_refused() {
        let tiff = |w: u32, h: u32| {
            let mut t = b"II*\0".to_vec();
            t.extend_from_slice(&8u32.to_le_bytes());
            let entries: [(u16, u16, u32, u32); 7] = [
                (256, 4, 1, w),
                (257, 4, 1, h),
                (258, 3, 1, 8),
                (259, 3, 1, 1),
                (262, 3, 1, 1),
                (277, 3, 1, 3),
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
            t
        };
        // Over the pixel budget.
        let e = decode_tiff(&tiff(20000, 20000), "bomb.tif").unwrap_err();
        assert!(matches!(e, ImageIoError::Limit(_)), "{e}");
        assert!(e.to_string().contains("bomb.tif"), "{e}");
        // Within the budget, but the file holds a few bytes of the 300 MB it declares.
        let e = decode_tiff(&tiff(10000, 10000), "short.tif").unwrap_err();
        assert!(e.to_string().contains("short.tif"), "{e}");
        assert!(e.to_string().contains("bytes of pixels"), "{e}");
    }

    /// A recording's raw frames decode with the row's format and size; a short file is an
    /// error naming it.
    #[test]
    fn raw_frames_decode_and_short_ones_name_the_file() {
        let dir = std::env::temp_dir().join(format!("parallax-imageio-raw-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let grey: Vec<u8> = (0..12u8).map(|i| i * 20).collect();
        let p = dir.join("1.raw");
        std::fs::write(&p, &grey).unwrap();
        let raw = |path: &Path, format| ImageSource::Recorded {
            path: path.to_path_buf(),
            format,
            width: 4,
            height: 3,
        };
        let g = load(&raw(&p, PixelFormat::Grey8)).unwrap();
        assert_eq!((g.width, g.height, g.channels), (4, 3, 1));
        assert_eq!(g.to_gray().at(3, 2), 220.0 / 255.0);
        // YUYV: luma in the even bytes.
        let yuyv: Vec<u8> = grey.iter().flat_map(|&y| [y, 128]).collect();
        let py = dir.join("2.raw");
        std::fs::write(&py, &yuyv).unwrap();
        assert_eq!(load(&raw(&py, PixelFormat::Yuyv)).unwrap().to_u8(), grey);
        let e = load(&raw(&p, PixelFormat::Rgb8)).unwrap_err().to_string();
        assert!(e.contains("1.raw") && e.contains("36 bytes"), "{e}");
        let e = load(&raw(&py, PixelFormat::Depth16Mm))
            .unwrap_err()
            .to_string();
        assert!(e.contains("2.raw") && e.contains("depth"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A JPEG cut short is an error naming the file, not a half-grey image.
    #[test]
    fn truncated_jpeg_names_the_file() {
        let Some(src) = Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .map(|a| a.join("shared/bench/real/images/opencv_stereo/left01.jpg"))
            .find(|p| p.is_file())
        else {
            assert!(
                std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
                "shared/bench/real not found and PARALLAX_REQUIRE_TOOLS=1"
            );
            eprintln!("skipping: shared/bench/real not found");
            return;
        };
        let bytes = std::fs::read(&src).unwrap();
        let whole = load_gray(&src).unwrap();
        assert_eq!((whole.width, whole.height), (640, 480));
        let dir = std::env::temp_dir().join(format!("parallax-imageio-jpg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("07.jpg");
        std::fs::write(&p, &bytes[..bytes.len() * 2 / 3]).unwrap();
        let e = load_gray(&p).unwrap_err().to_string();
        assert!(e.contains("07.jpg") && e.contains("truncated"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
