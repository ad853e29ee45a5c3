//! Frame payload <-> file bytes. MJPEG is stored exactly as received; 8-bit grey/RGB and 16-bit
//! single-channel images (depth, GREY16) become PNG, a `.pxc` container (Rice or LZ4, see
//! [`super::codec`]) or raw, by [`ImageEncoding`]; everything else is raw (as received,
//! little-endian).

use std::borrow::Cow;
use std::path::Path;

use parallax_core::{Frame, Image, Payload, PixelFormat};

use super::codec::{self, Codec, Layout, Samples};
use super::writer::ImageEncoding;

/// PNG zlib effort: the fastest level keeps a 1080p frame under ~10 ms on one core; storage
/// size is secondary to not falling behind the cameras.
const PNG_COMPRESSION: png::Compression = png::Compression::Fast;

/// Rig-file spelling of a pixel format.
pub fn format_name(f: PixelFormat) -> &'static str {
    match f {
        PixelFormat::Grey8 => "GREY8",
        PixelFormat::Rgb8 => "RGB8",
        PixelFormat::Yuyv => "YUYV",
        PixelFormat::Mjpeg => "MJPEG",
        PixelFormat::Depth16Mm => "DEPTH16_MM",
        PixelFormat::DepthF32M => "DEPTH_F32_M",
        PixelFormat::Grey16 => "GREY16",
        PixelFormat::BayerRggb8 => "BAYER_RGGB8",
        PixelFormat::BayerBggr8 => "BAYER_BGGR8",
        PixelFormat::BayerGrbg8 => "BAYER_GRBG8",
        PixelFormat::BayerGbrg8 => "BAYER_GBRG8",
    }
}

/// Inverse of [`format_name`].
pub fn parse_format(name: &str) -> Option<PixelFormat> {
    PixelFormat::ALL
        .into_iter()
        .find(|&f| format_name(f) == name)
}

/// How a pixel format's samples sit in a `.pxc` container: (bytes per sample, layout);
/// `None` for formats never stored as `.pxc` (YUYV, MJPEG, float depth).
pub fn pxc_layout(f: PixelFormat) -> Option<(u8, Layout)> {
    match f {
        PixelFormat::Grey8 => Some((1, Layout::MONO)),
        PixelFormat::Rgb8 => Some((1, Layout::interleaved(3))),
        PixelFormat::Grey16 | PixelFormat::Depth16Mm => Some((2, Layout::MONO)),
        f if f.bayer_pattern().is_some() => Some((1, Layout::MOSAIC)),
        _ => None,
    }
}

/// File extension and bytes for a frame.
pub fn encode_frame(
    frame: &Frame,
    encoding: ImageEncoding,
) -> Result<(&'static str, Cow<'_, [u8]>), String> {
    let (w, h) = (frame.width, frame.height);
    let pxc = match encoding {
        ImageEncoding::Rice => Some(Codec::Rice),
        ImageEncoding::Lz4 => Some(Codec::Lz4),
        ImageEncoding::Png | ImageEncoding::Raw => None,
    };
    let format = frame.pixel_format;
    // A Bayer frame is one channel of mosaic samples: same-colour prediction for Rice.
    let mosaic = format.bayer_pattern().is_some();
    let container = |w: u32, h: u32, channels: u32, s: Samples<'_>| {
        let mut out = Vec::new();
        let layout = if mosaic && channels == 1 {
            Layout::MOSAIC
        } else {
            Layout::interleaved(channels as u8)
        };
        codec::encode(pxc.unwrap_or(Codec::Stored), w, h, layout, s, &mut out)
            .map(|()| (codec::EXTENSION, Cow::Owned(out)))
            .map_err(|e| e.to_string())
    };
    // Bytes of an 8-bit format (grey, RGB, Bayer) whose length matches the frame's size.
    let whole = |b: &[u8]| {
        format
            .bytes_per_pixel()
            .map(|n| n * w as usize * h as usize)
            == Some(b.len())
    };
    let u8_channels = match format {
        PixelFormat::Grey8 => Some(1),
        PixelFormat::Rgb8 => Some(3),
        f if f.bayer_pattern().is_some() => Some(1),
        _ => None,
    };
    match (&frame.payload, format) {
        (Payload::Bytes(b), PixelFormat::Mjpeg) => Ok(("jpg", Cow::Borrowed(b))),
        // A frame whose size disagrees with its header (truncated by the device) is stored
        // raw, as received, below.
        (Payload::Bytes(b), _) if pxc.is_some() && u8_channels.is_some() && whole(b) => {
            container(w, h, u8_channels.unwrap_or(1), Samples::U8(b))
        }
        // GREY16 as received: little-endian sample pairs.
        (Payload::Bytes(b), PixelFormat::Grey16) if pxc.is_some() && whole(b) => {
            let s: Vec<u16> = b
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            container(w, h, 1, Samples::U16(&s))
        }
        (Payload::U8(img), _) if pxc.is_some() && matches!(img.channels, 1 | 3) => {
            container(img.width, img.height, img.channels, Samples::U8(&img.data))
        }
        (Payload::U16(img), _) if pxc.is_some() && img.channels == 1 => {
            container(img.width, img.height, 1, Samples::U16(&img.data))
        }
        (Payload::Bytes(b), _)
            if encoding == ImageEncoding::Png && u8_channels.is_some() && whole(b) =>
        {
            png_u8(w, h, u8_channels.unwrap_or(1), b).map(|v| ("png", Cow::Owned(v)))
        }
        (Payload::Bytes(b), PixelFormat::Grey16) if encoding == ImageEncoding::Png && whole(b) => {
            let be: Vec<u8> = b.chunks_exact(2).flat_map(|c| [c[1], c[0]]).collect();
            png_raw(w, h, png::ColorType::Grayscale, png::BitDepth::Sixteen, &be)
                .map(|v| ("png", Cow::Owned(v)))
        }
        (Payload::U8(img), _)
            if encoding == ImageEncoding::Png && matches!(img.channels, 1 | 3) =>
        {
            png_u8(img.width, img.height, img.channels, &img.data).map(|v| ("png", Cow::Owned(v)))
        }
        (Payload::U16(img), _) if encoding == ImageEncoding::Png && img.channels == 1 => {
            let be: Vec<u8> = img.data.iter().flat_map(|v| v.to_be_bytes()).collect();
            png_raw(
                img.width,
                img.height,
                png::ColorType::Grayscale,
                png::BitDepth::Sixteen,
                &be,
            )
            .map(|v| ("png", Cow::Owned(v)))
        }
        (Payload::Bytes(b), _) => Ok(("raw", Cow::Borrowed(b))),
        (Payload::U8(img), _) => Ok(("raw", Cow::Borrowed(&img.data))),
        (Payload::U16(img), _) => Ok((
            "raw",
            Cow::Owned(img.data.iter().flat_map(|v| v.to_le_bytes()).collect()),
        )),
        (Payload::F32(img), _) => Ok((
            "raw",
            Cow::Owned(img.data.iter().flat_map(|v| v.to_le_bytes()).collect()),
        )),
    }
}

fn png_u8(w: u32, h: u32, channels: u32, data: &[u8]) -> Result<Vec<u8>, String> {
    let color = match channels {
        1 => png::ColorType::Grayscale,
        3 => png::ColorType::Rgb,
        c => return Err(format!("{c} channels cannot be stored as PNG")),
    };
    png_raw(w, h, color, png::BitDepth::Eight, data)
}

fn png_raw(
    w: u32,
    h: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(data.len() / 2 + 1024);
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        enc.set_compression(PNG_COMPRESSION);
        let mut writer = enc.write_header().map_err(|e| e.to_string())?;
        writer.write_image_data(data).map_err(|e| e.to_string())?;
        writer.finish().map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// A stored frame read back.
#[derive(Clone, Debug, PartialEq)]
pub enum StoredImage {
    /// 8-bit image from PNG, PXC or raw GREY8/RGB8.
    U8(Image<u8>),
    /// 16-bit image from PNG, PXC or raw DEPTH16.
    U16(Image<u16>),
    /// JPEG bytes (checked for SOI/EOI markers only: no decoder in the default build).
    Jpeg(Vec<u8>),
    /// Raw bytes of another format.
    Raw(Vec<u8>),
}

/// Decodes a stored file; `Err` says why it is unreadable (short, truncated PNG, …).
pub fn decode_file(
    bytes: &[u8],
    ext: &str,
    format: PixelFormat,
    w: u32,
    h: u32,
) -> Result<StoredImage, String> {
    match ext {
        "png" => decode_png(bytes),
        codec::EXTENSION => {
            check_pxc_header(bytes, format, w, h)?;
            match codec::decode(bytes).map_err(|e| e.to_string())? {
                codec::Decoded::U8(img) => Ok(StoredImage::U8(img)),
                codec::Decoded::U16(img) => Ok(StoredImage::U16(img)),
            }
        }
        "jpg" => {
            if bytes.len() >= 4
                && bytes[..2] == [0xFF, 0xD8]
                && bytes[bytes.len() - 2..] == [0xFF, 0xD9]
            {
                Ok(StoredImage::Jpeg(bytes.to_vec()))
            } else {
                Err("JPEG without SOI/EOI markers".into())
            }
        }
        "raw" => {
            let want = format
                .bytes_per_pixel()
                .map(|b| b * w as usize * h as usize);
            if let Some(want) = want {
                if bytes.len() != want {
                    return Err(format!("raw file has {} bytes, want {want}", bytes.len()));
                }
            }
            Ok(match format {
                PixelFormat::Rgb8 => StoredImage::U8(Image {
                    width: w,
                    height: h,
                    channels: 3,
                    data: bytes.to_vec(),
                }),
                f if f == PixelFormat::Grey8 || f.bayer_pattern().is_some() => {
                    StoredImage::U8(Image {
                        width: w,
                        height: h,
                        channels: 1,
                        data: bytes.to_vec(),
                    })
                }
                PixelFormat::Depth16Mm | PixelFormat::Grey16 => StoredImage::U16(Image {
                    width: w,
                    height: h,
                    channels: 1,
                    data: bytes
                        .chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect(),
                }),
                _ => StoredImage::Raw(bytes.to_vec()),
            })
        }
        other => Err(format!("unknown file type `{other}`")),
    }
}

/// A `.pxc` frame's header must describe the frame its row declares (size, bytes per sample,
/// channels, mosaic), checked before anything is decoded: the decoded image is then bounded by
/// the row's own size, so a container claiming a bigger or deeper image than its recording
/// (a decompression bomb within the codec's ratio bound) allocates nothing.
pub fn check_pxc_header(bytes: &[u8], format: PixelFormat, w: u32, h: u32) -> Result<(), String> {
    let hd = codec::read_header(bytes).map_err(|e| e.to_string())?;
    let Some((sample_bytes, layout)) = pxc_layout(format) else {
        return Err(format!(
            "a {} frame is never stored as .{}",
            format_name(format),
            codec::EXTENSION
        ));
    };
    if (hd.width, hd.height, hd.sample_bytes, hd.layout) != (w, h, sample_bytes, layout) {
        return Err(format!(
            "PXC header declares {}x{} with {} channel(s) of {} byte(s){}, the recording's row \
             says {} {w}x{h}",
            hd.width,
            hd.height,
            hd.layout.channels,
            hd.sample_bytes,
            if hd.layout.mosaic { " (mosaic)" } else { "" },
            format_name(format)
        ));
    }
    Ok(())
}

fn decode_png(bytes: &[u8]) -> Result<StoredImage, String> {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().map_err(|e| e.to_string())?;
    let (w, h) = (reader.info().width, reader.info().height);
    parallax_core::limits::check_pixels(Path::new("PNG header"), w.into(), h.into())
        .map_err(|e| e.to_string())?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    let channels = info.color_type.samples() as u32;
    match info.bit_depth {
        png::BitDepth::Eight => Ok(StoredImage::U8(Image {
            width: info.width,
            height: info.height,
            channels,
            data: buf,
        })),
        png::BitDepth::Sixteen => Ok(StoredImage::U16(Image {
            width: info.width,
            height: info.height,
            channels,
            data: buf
                .chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect(),
        })),
        d => Err(format!("unsupported PNG bit depth {d:?}")),
    }
}
