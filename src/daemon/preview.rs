//! Preview thumbnails as JPEG (or PNG) bytes.

use parallax_core::ImageU8;

use crate::capture::pipeline::{Preview, PreviewImage};

/// Thumbnail JPEG quality: small files for a low-rate browser preview.
const PREVIEW_JPEG_QUALITY: u8 = 80;

/// JPEG bytes of a preview (MJPEG frames are passed through as received).
pub fn preview_jpeg(p: &Preview) -> Result<Vec<u8>, String> {
    match &p.image {
        PreviewImage::Jpeg(b) => Ok(b.clone()),
        PreviewImage::Pixels(img) => encode_jpeg(img),
    }
}

/// PNG bytes of a preview; `None` for MJPEG previews (serve the JPEG instead).
pub fn preview_png(p: &Preview) -> Result<Option<Vec<u8>>, String> {
    match &p.image {
        PreviewImage::Jpeg(_) => Ok(None),
        PreviewImage::Pixels(img) => {
            let mut out = Vec::new();
            {
                let mut enc = png::Encoder::new(&mut out, img.width, img.height);
                enc.set_color(if img.channels == 3 {
                    png::ColorType::Rgb
                } else {
                    png::ColorType::Grayscale
                });
                enc.set_depth(png::BitDepth::Eight);
                let mut w = enc.write_header().map_err(|e| e.to_string())?;
                w.write_image_data(&img.data).map_err(|e| e.to_string())?;
            }
            Ok(Some(out))
        }
    }
}

/// Baseline JPEG of a GREY8 or RGB8 image.
pub fn encode_jpeg(img: &ImageU8) -> Result<Vec<u8>, String> {
    let color = match img.channels {
        1 => jpeg_encoder::ColorType::Luma,
        3 => jpeg_encoder::ColorType::Rgb,
        c => return Err(format!("{c}-channel image cannot be a JPEG preview")),
    };
    let (w, h) = (u16::try_from(img.width), u16::try_from(img.height));
    let (Ok(w), Ok(h)) = (w, h) else {
        return Err(format!(
            "{}x{} is too large for JPEG",
            img.width, img.height
        ));
    };
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, PREVIEW_JPEG_QUALITY)
        .encode(&img.data, w, h, color)
        .map_err(|e| e.to_string())?;
    Ok(out)
}
