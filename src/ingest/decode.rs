//! Decoders for the files phone apps write: JPEG, 8/16-bit grey PNG, single-channel EXR depth,
//! LZFSE blobs, and the track size in an MP4 header. Errors are plain strings; the caller
//! knows the file and frame and wraps them.

use parallax_core::image::{ImageF32, ImageU16, ImageU8};
use parallax_core::limits;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// The pixel budget of [`limits::check_pixels`], for a decoder that knows no file name (the
/// caller names the file and frame).
fn check_budget(what: &str, width: u64, height: u64) -> Result<(), String> {
    limits::check_pixels(std::path::Path::new(what), width, height).map_err(|e| e.to_string())
}

/// Decodes a JPEG to RGB8.
pub fn jpeg_rgb(bytes: &[u8]) -> Result<ImageU8, String> {
    let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut dec = JpegDecoder::new_with_options(bytes, opts);
    dec.decode_headers()
        .map_err(|e| format!("JPEG header: {e:?}"))?;
    if let Some(i) = dec.info() {
        check_budget("JPEG header", u64::from(i.width), u64::from(i.height))?;
    }
    let data = dec
        .decode()
        .map_err(|e| format!("JPEG decode failed: {e:?}"))?;
    let info = dec
        .info()
        .ok_or_else(|| "JPEG decoder returned no image info".to_string())?;
    let (width, height) = (info.width as u32, info.height as u32);
    if data.len() != width as usize * height as usize * 3 {
        return Err(format!(
            "JPEG decoded to {} bytes, want {width}x{height}x3",
            data.len()
        ));
    }
    Ok(ImageU8 {
        width,
        height,
        channels: 3,
        data,
    })
}

/// A decoded single-channel PNG.
pub enum GreyPng {
    U8(ImageU8),
    U16(ImageU16),
}

/// Decodes a single-channel (grey) PNG of 8 or 16 bits.
pub fn png_grey(bytes: &[u8]) -> Result<GreyPng, String> {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = dec.read_info().map_err(|e| format!("PNG header: {e}"))?;
    check_budget(
        "PNG header",
        u64::from(reader.info().width),
        u64::from(reader.info().height),
    )?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("PNG data: {e}"))?;
    if info.color_type != png::ColorType::Grayscale {
        return Err(format!(
            "PNG is {:?}, want single-channel grey",
            info.color_type
        ));
    }
    let (width, height) = (info.width, info.height);
    let n = width as usize * height as usize;
    match info.bit_depth {
        png::BitDepth::Eight => Ok(GreyPng::U8(ImageU8 {
            width,
            height,
            channels: 1,
            data: buf[..n].to_vec(),
        })),
        png::BitDepth::Sixteen => Ok(GreyPng::U16(ImageU16 {
            width,
            height,
            channels: 1,
            data: buf[..2 * n]
                .chunks_exact(2)
                .map(|b| u16::from_be_bytes([b[0], b[1]]))
                .collect(),
        })),
        d => Err(format!("PNG bit depth {d:?}, want 8 or 16")),
    }
}

/// Channel names that hold depth in an EXR, in order of preference; a file with a single
/// channel of any name is also accepted.
const EXR_DEPTH_CHANNELS: [&str; 4] = ["Z", "depth", "Y", "R"];

/// Reads the depth channel of an EXR file (f16 or f32 samples) as f32. The file is read
/// bounded and every layer's size checked against the pixel budget before any is decoded.
pub fn exr_depth(path: &std::path::Path) -> Result<ImageF32, String> {
    use exr::prelude::traits::{ReadChannels as _, ReadLayers as _};
    let bytes = limits::read_file(path, limits::MAX_IMAGE_FILE_BYTES).map_err(|e| e.to_string())?;
    let meta = exr::meta::MetaData::read_from_buffered(std::io::Cursor::new(&bytes), false)
        .map_err(|e| format!("EXR header: {e}"))?;
    for h in meta.headers.iter() {
        check_budget(
            "EXR header",
            h.layer_size.x() as u64,
            h.layer_size.y() as u64,
        )?;
    }
    let image = exr::prelude::read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(std::io::Cursor::new(bytes))
        .map_err(|e| format!("EXR read failed: {e}"))?;
    let layer = &image.layer_data;
    let channels = &layer.channel_data.list;
    let chosen = EXR_DEPTH_CHANNELS
        .iter()
        .find_map(|want| {
            channels
                .iter()
                .find(|c| c.name.to_string().eq_ignore_ascii_case(want))
        })
        .or(if channels.len() == 1 {
            channels.first()
        } else {
            None
        })
        .ok_or_else(|| {
            let names: Vec<String> = channels.iter().map(|c| c.name.to_string()).collect();
            format!("EXR has no depth channel (channels: {names:?}; want one of {EXR_DEPTH_CHANNELS:?})")
        })?;
    let (width, height) = (layer.size.width(), layer.size.height());
    let data: Vec<f32> = chosen.sample_data.values_as_f32().collect();
    if data.len() != width * height {
        return Err(format!(
            "EXR channel `{}` has {} samples, want {width}x{height}",
            chosen.name,
            data.len()
        ));
    }
    Ok(ImageF32 {
        width: width as u32,
        height: height as u32,
        channels: 1,
        data,
    })
}

/// A writer that refuses to grow past `max` bytes: decompression stops there.
struct Bounded {
    out: Vec<u8>,
    max: usize,
}

impl std::io::Write for Bounded {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.out.len() + buf.len() > self.max {
            return Err(std::io::Error::other(format!(
                "decompresses to more than the {} bytes expected",
                self.max
            )));
        }
        self.out.extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Decompresses an LZFSE blob that should hold at most `max_out` bytes; a blob that would
/// inflate further is refused while decoding, not after.
pub fn lzfse(bytes: &[u8], max_out: usize) -> Result<Vec<u8>, String> {
    let mut w = Bounded {
        out: Vec::new(),
        max: max_out,
    };
    let mut src = bytes;
    lzfse_rust::LzfseRingDecoder::default()
        .decode(&mut src, &mut w)
        .map_err(|e| format!("LZFSE decode failed: {e}"))?;
    Ok(w.out)
}

/// Boxes an MP4 parser descends into on the way to `tkhd`.
const MP4_CONTAINERS: [&[u8; 4]; 2] = [b"moov", b"trak"];
/// Deepest box nesting followed (moov/trak/tkhd is 3): stops malformed files from recursing.
const MP4_MAX_DEPTH: usize = 4;

/// The size of the first track with a non-zero size in an MP4 file's `moov/trak/tkhd` boxes,
/// pixels. Reads only the container structure, not the video.
pub fn mp4_track_size(bytes: &[u8]) -> Option<(u32, u32)> {
    fn walk(buf: &[u8], depth: usize) -> Option<(u32, u32)> {
        let mut pos = 0usize;
        while pos + 8 <= buf.len() {
            let size32 = u32::from_be_bytes(buf[pos..pos + 4].try_into().ok()?) as usize;
            let kind: &[u8] = &buf[pos + 4..pos + 8];
            let (header, size) = match size32 {
                1 => {
                    let s = u64::from_be_bytes(buf.get(pos + 8..pos + 16)?.try_into().ok()?);
                    (16usize, usize::try_from(s).ok()?)
                }
                0 => (8, buf.len() - pos),
                s => (8, s),
            };
            if size < header || pos + size > buf.len() {
                return None;
            }
            let body = &buf[pos + header..pos + size];
            if kind == b"tkhd" {
                if let Some(wh) = tkhd_size(body).filter(|&(w, h)| w > 0 && h > 0) {
                    return Some(wh);
                }
            } else if depth < MP4_MAX_DEPTH && MP4_CONTAINERS.iter().any(|c| kind == &c[..]) {
                if let Some(wh) = walk(body, depth + 1) {
                    return Some(wh);
                }
            }
            pos += size;
        }
        None
    }
    fn tkhd_size(body: &[u8]) -> Option<(u32, u32)> {
        // version 0: 4 (version+flags) + 20 (times, id, reserved, duration); version 1: 4 + 32.
        let times = if *body.first()? == 1 { 32 } else { 20 };
        // then 8 reserved, 2 layer, 2 alternate group, 2 volume, 2 reserved, 36 matrix.
        let off = 4 + times + 16 + 36;
        let w = u32::from_be_bytes(body.get(off..off + 4)?.try_into().ok()?);
        let h = u32::from_be_bytes(body.get(off + 4..off + 8)?.try_into().ok()?);
        Some((w >> 16, h >> 16))
    }
    walk(bytes, 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mp4_size_from_header_and_garbage() {
        let bytes = parallax_sim::phone_export::mp4_header(1920, 1440);
        assert_eq!(mp4_track_size(&bytes), Some((1920, 1440)));
        assert_eq!(mp4_track_size(&bytes[..bytes.len() - 3]), None);
        assert_eq!(mp4_track_size(b"not an mp4 file at all"), None);
    }

    #[test]
    fn lzfse_round_trip_and_truncation() {
        let data: Vec<u8> = (0..5000u32).map(|i| (i * 7 % 251) as u8).collect();
        let enc = parallax_sim::phone_export::lzfse_encode(&data).unwrap();
        assert_eq!(lzfse(&enc, data.len()).unwrap(), data);
        assert!(lzfse(&enc[..enc.len() / 2], data.len()).is_err());
        // Issue 13 case 3: a blob inflating past what the frame needs is stopped.
        let e = lzfse(&enc, data.len() - 1).unwrap_err();
        assert!(e.contains("more than"), "{e}");
    }
}
