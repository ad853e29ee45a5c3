//! Where simulated pixels come from. The backend decides *when* a frame is exposed and what
//! goes wrong; a [`FrameSource`] decides what it shows. Scene and target renderers plug in
//! here; [`TestPattern`] is a cheap built-in that encodes camera and frame index in the image
//! so timing tests can check which exposure they received.

use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::image::{Image, ImageU16, ImageU8};

/// Everything a renderer may need to draw one exposure.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderRequest<'a> {
    /// Index into `Rig::cameras`.
    pub camera_index: usize,
    pub camera_id: &'a str,
    /// Exposures of this camera since the backend was created (dropped ones included), from 0.
    pub frame_index: u64,
    /// True (simulation) time of the middle of the exposure, ns; the clock scenes move on.
    pub time_ns: i64,
    pub width: u32,
    pub height: u32,
    pub pixel_format: PixelFormat,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// Gaussian blur σ the renderer should apply (the backend does not blur), px.
    pub blur_px: f64,
}

/// A pluggable image generator for the simulated backend.
pub trait FrameSource: Send {
    /// Whether this source can produce `format`; the backend refuses to stream others.
    fn supports(&self, format: PixelFormat) -> bool;
    /// The image for one exposure: `Payload::U8` (GREY8 1 channel / RGB8 3 channels),
    /// `Payload::U16` (DEPTH16_MM), `Payload::F32` (DEPTH_F32_M) or raw `Payload::Bytes`.
    /// The backend adds sensor noise, vignetting and exposure scaling to `U8` payloads.
    fn render(&mut self, req: &RenderRequest<'_>) -> Payload;
}

/// Bits in the test-pattern code: 16 camera-index bits then 32 frame-index bits.
const CODE_BITS: u32 = 48;
/// Code levels far enough from the 128 threshold to survive σ ≈ 20 DN noise and the centre
/// row's vignetting (the code sits on the middle row, where vignetting is smallest).
const CODE_LOW: u8 = 40;
const CODE_HIGH: u8 = 215;
const CODE_THRESHOLD: u8 = 128;

/// A diagonal gradient moving one step per frame, with camera and frame index written as a
/// 48-bit black/white code on the three middle rows. Needs `width >= 48` and `height >= 3` for
/// the code; smaller images get only the gradient. Depth formats get a tilted plane
/// (`1000 mm + frame + x`), no code.
#[derive(Clone, Copy, Debug, Default)]
pub struct TestPattern;

impl TestPattern {
    /// Reads back `(camera_index, frame_index)` from a GREY8 or RGB8 test-pattern image
    /// (channel 0). `None` if the image is too small to hold the code.
    pub fn decode(img: &ImageU8) -> Option<(usize, u64)> {
        if img.width < CODE_BITS || img.height < 3 || img.channels == 0 {
            return None;
        }
        let cell = img.width / CODE_BITS;
        let y = img.height / 2;
        let mut code: u64 = 0;
        for bit in 0..CODE_BITS {
            let x = bit * cell + cell / 2;
            if img.get(x, y, 0) >= CODE_THRESHOLD {
                code |= 1 << bit;
            }
        }
        Some(((code & 0xFFFF) as usize, code >> 16))
    }

    fn draw_u8(req: &RenderRequest<'_>, channels: u32) -> ImageU8 {
        let mut img = Image::new(req.width, req.height, channels);
        let shift = req.frame_index.wrapping_mul(4) as u32;
        for y in 0..req.height {
            for x in 0..req.width {
                let g = ((x + y).wrapping_add(shift) % 256) as u8;
                for c in 0..channels {
                    // Each channel offset by the camera index so RGB cameras differ in tint.
                    let v = g.wrapping_add((c * 32 + req.camera_index as u32 * 8) as u8);
                    img.set(x, y, c, v);
                }
            }
        }
        if req.width >= CODE_BITS && req.height >= 3 {
            let code = (req.camera_index as u64 & 0xFFFF) | ((req.frame_index & 0xFFFF_FFFF) << 16);
            let cell = req.width / CODE_BITS;
            let y0 = req.height / 2 - 1;
            for bit in 0..CODE_BITS {
                let v = if code >> bit & 1 == 1 { CODE_HIGH } else { CODE_LOW };
                for x in bit * cell..(bit + 1) * cell {
                    for y in y0..y0 + 3 {
                        for c in 0..channels {
                            img.set(x, y, c, v);
                        }
                    }
                }
            }
        }
        img
    }
}

impl FrameSource for TestPattern {
    fn supports(&self, format: PixelFormat) -> bool {
        !matches!(format, PixelFormat::Mjpeg | PixelFormat::Yuyv)
    }

    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        match req.pixel_format {
            PixelFormat::Rgb8 => Payload::U8(Self::draw_u8(req, 3)),
            PixelFormat::Depth16Mm => {
                let mut img: ImageU16 = Image::new(req.width, req.height, 1);
                for y in 0..req.height {
                    for x in 0..req.width {
                        let mm = 1000 + (req.frame_index % 1000) as u32 + x;
                        img.set(x, y, 0, mm.min(u16::MAX as u32) as u16);
                    }
                }
                Payload::U16(img)
            }
            PixelFormat::DepthF32M => {
                let mut img = Image::new(req.width, req.height, 1);
                for y in 0..req.height {
                    for x in 0..req.width {
                        let m = 1.0 + (req.frame_index % 1000) as f32 * 1e-3 + x as f32 * 1e-3;
                        img.set(x, y, 0, m);
                    }
                }
                Payload::F32(img)
            }
            // GREY8 (and, defensively, anything `supports` refused): one channel.
            _ => Payload::U8(Self::draw_u8(req, 1)),
        }
    }
}
