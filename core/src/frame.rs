//! One frame as a capture backend delivers it: who took it, when (on every clock we can read),
//! with which settings, whether the device flagged it, and the pixels as received.
//!
//! Timestamps follow [`crate::time`]: `i64` nanoseconds with the clock in the name.
//! `device_ns` is the camera's own clock (drifts, has an unknown offset); `host_mono_ns` is the
//! host's `CLOCK_MONOTONIC` when the frame was dequeued; `realtime_ns` is wall-clock time at the
//! same instant (for file names and humans, never for sync).

use serde::{Deserialize, Serialize};

use crate::image::{ImageF32, ImageU16, ImageU8};

/// Pixel encodings a backend can deliver. The string forms (`"GREY8"`, …) are the rig-file
/// spelling of `pixel_format`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum PixelFormat {
    /// 8-bit luminance, 1 byte per pixel.
    #[serde(rename = "GREY8")]
    Grey8,
    /// 8-bit RGB interleaved, 3 bytes per pixel.
    #[serde(rename = "RGB8")]
    Rgb8,
    /// Packed YUV 4:2:2 (Y0 U Y1 V), 2 bytes per pixel.
    #[serde(rename = "YUYV")]
    Yuyv,
    /// One JPEG image per frame, as the device sent it (may be corrupt: decode to find out).
    #[serde(rename = "MJPEG")]
    Mjpeg,
    /// 16-bit depth in millimetres, 0 = no measurement.
    #[serde(rename = "DEPTH16_MM")]
    Depth16Mm,
    /// 32-bit float depth in metres, NaN or 0 = no measurement.
    #[serde(rename = "DEPTH_F32_M")]
    DepthF32M,
    /// 16-bit luminance, little-endian, 2 bytes per pixel (sensors of 10–16 bits keep their
    /// values as they are: the format does not rescale).
    #[serde(rename = "GREY16")]
    Grey16,
    /// 8-bit Bayer colour-filter mosaic, 1 byte per pixel; the 2×2 tile's top-left site is red
    /// and its bottom-right blue (V4L2 SRGGB8, GenICam BayerRG8).
    #[serde(rename = "BAYER_RGGB8")]
    BayerRggb8,
    /// 8-bit Bayer mosaic, tile `B G / G R` (V4L2 SBGGR8, GenICam BayerBG8).
    #[serde(rename = "BAYER_BGGR8")]
    BayerBggr8,
    /// 8-bit Bayer mosaic, tile `G R / B G` (V4L2 SGRBG8, GenICam BayerGR8).
    #[serde(rename = "BAYER_GRBG8")]
    BayerGrbg8,
    /// 8-bit Bayer mosaic, tile `G B / R G` (V4L2 SGBRG8, GenICam BayerGB8).
    #[serde(rename = "BAYER_GBRG8")]
    BayerGbrg8,
}

/// Colour of a colour-filter site.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CfaColour {
    Red,
    Green,
    Blue,
}

/// The 2×2 tile of a Bayer mosaic.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BayerPattern {
    Rggb,
    Bggr,
    Grbg,
    Gbrg,
}

impl BayerPattern {
    /// Every pattern, for tests and tables.
    pub const ALL: [BayerPattern; 4] = [
        BayerPattern::Rggb,
        BayerPattern::Bggr,
        BayerPattern::Grbg,
        BayerPattern::Gbrg,
    ];

    /// Colour of pixel (x, y): the tile repeats every two columns and rows from (0, 0).
    pub fn colour_at(self, x: u32, y: u32) -> CfaColour {
        use CfaColour::*;
        let tile = match self {
            BayerPattern::Rggb => [[Red, Green], [Green, Blue]],
            BayerPattern::Bggr => [[Blue, Green], [Green, Red]],
            BayerPattern::Grbg => [[Green, Red], [Blue, Green]],
            BayerPattern::Gbrg => [[Green, Blue], [Red, Green]],
        };
        tile[(y & 1) as usize][(x & 1) as usize]
    }

    /// The 8-bit pixel format of this pattern.
    pub fn format8(self) -> PixelFormat {
        match self {
            BayerPattern::Rggb => PixelFormat::BayerRggb8,
            BayerPattern::Bggr => PixelFormat::BayerBggr8,
            BayerPattern::Grbg => PixelFormat::BayerGrbg8,
            BayerPattern::Gbrg => PixelFormat::BayerGbrg8,
        }
    }
}

impl PixelFormat {
    /// Bytes per pixel for fixed-size formats; `None` for compressed ones (MJPEG).
    pub fn bytes_per_pixel(self) -> Option<usize> {
        match self {
            PixelFormat::Grey8
            | PixelFormat::BayerRggb8
            | PixelFormat::BayerBggr8
            | PixelFormat::BayerGrbg8
            | PixelFormat::BayerGbrg8 => Some(1),
            PixelFormat::Rgb8 => Some(3),
            PixelFormat::Yuyv | PixelFormat::Depth16Mm | PixelFormat::Grey16 => Some(2),
            PixelFormat::DepthF32M => Some(4),
            PixelFormat::Mjpeg => None,
        }
    }

    /// The mosaic of a Bayer format; `None` for every other format.
    pub fn bayer_pattern(self) -> Option<BayerPattern> {
        match self {
            PixelFormat::BayerRggb8 => Some(BayerPattern::Rggb),
            PixelFormat::BayerBggr8 => Some(BayerPattern::Bggr),
            PixelFormat::BayerGrbg8 => Some(BayerPattern::Grbg),
            PixelFormat::BayerGbrg8 => Some(BayerPattern::Gbrg),
            _ => None,
        }
    }

    /// Every format, in declaration order (rig-file spellings through serde).
    pub const ALL: [PixelFormat; 11] = [
        PixelFormat::Grey8,
        PixelFormat::Rgb8,
        PixelFormat::Yuyv,
        PixelFormat::Mjpeg,
        PixelFormat::Depth16Mm,
        PixelFormat::DepthF32M,
        PixelFormat::Grey16,
        PixelFormat::BayerRggb8,
        PixelFormat::BayerBggr8,
        PixelFormat::BayerGrbg8,
        PixelFormat::BayerGbrg8,
    ];

    /// Whether the format holds depth rather than light.
    pub fn is_depth(self) -> bool {
        matches!(self, PixelFormat::Depth16Mm | PixelFormat::DepthF32M)
    }
}

/// Per-frame status bits, V4L2-like. A plain `u32` newtype so it serialises as a number in
/// `frames.csv` and combines with `|`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct FrameFlags(pub u32);

impl FrameFlags {
    /// No flags.
    pub const NONE: FrameFlags = FrameFlags(0);
    /// The device or driver reported an error for this buffer (V4L2_BUF_FLAG_ERROR).
    pub const ERROR: FrameFlags = FrameFlags(1 << 0);
    /// The payload is known or detected to be damaged (bad JPEG markers, checksum…).
    pub const CORRUPT: FrameFlags = FrameFlags(1 << 1);
    /// Fewer bytes than the format needs arrived (lost packets, short USB transfer).
    pub const INCOMPLETE: FrameFlags = FrameFlags(1 << 2);
    /// The pixels are fine but the frame's frameset is not one moment: a studio gather sets it
    /// on every frame of a frameset whose hosts' triggers spread beyond the rig's sync
    /// tolerance or were timed by a clock in doubt (a step). Consumers skip the frameset.
    pub const OUT_OF_SYNC: FrameFlags = FrameFlags(1 << 3);
    /// `device_ns` marks the start of exposure (V4L2 TSTAMP_SRC_SOE).
    pub const TS_START_OF_EXPOSURE: FrameFlags = FrameFlags(1 << 8);
    /// `device_ns` marks the middle of exposure (simulator, some GenICam devices).
    pub const TS_MID_EXPOSURE: FrameFlags = FrameFlags(1 << 9);
    /// `device_ns` marks the end of readout (V4L2 TSTAMP_SRC_EOF).
    pub const TS_END_OF_FRAME: FrameFlags = FrameFlags(1 << 10);
    /// First frame after the device (re)connected: sequence numbers restart here.
    pub const RESTARTED: FrameFlags = FrameFlags(1 << 16);

    /// Whether every bit of `other` is set.
    pub fn contains(self, other: FrameFlags) -> bool {
        self.0 & other.0 == other.0
    }

    /// Whether any of ERROR, CORRUPT or INCOMPLETE is set: the pixels must not be trusted.
    pub fn is_bad(self) -> bool {
        self.0 & (Self::ERROR.0 | Self::CORRUPT.0 | Self::INCOMPLETE.0) != 0
    }

    /// Whether a consumer must leave the frame's frameset out: bad pixels ([`Self::is_bad`])
    /// or [`Self::OUT_OF_SYNC`].
    pub fn is_unusable(self) -> bool {
        self.is_bad() || self.contains(Self::OUT_OF_SYNC)
    }
}

impl std::ops::BitOr for FrameFlags {
    type Output = FrameFlags;
    fn bitor(self, rhs: FrameFlags) -> FrameFlags {
        FrameFlags(self.0 | rhs.0)
    }
}

impl std::ops::BitOrAssign for FrameFlags {
    fn bitor_assign(&mut self, rhs: FrameFlags) {
        self.0 |= rhs.0;
    }
}

/// The pixels of a frame: raw bytes exactly as received (GREY8/RGB8/YUYV rows without padding,
/// MJPEG as one JPEG), or an already decoded image (simulator, decoded depth).
#[derive(Clone, Debug, PartialEq)]
pub enum Payload {
    /// Bytes in the frame's [`PixelFormat`].
    Bytes(Vec<u8>),
    /// 8-bit image (GREY8 or RGB8 by `channels`; one channel of mosaic samples for a Bayer
    /// format).
    U8(ImageU8),
    /// 16-bit image (DEPTH16_MM or GREY16).
    U16(ImageU16),
    /// Float image (DEPTH_F32_M, linear intensity).
    F32(ImageF32),
}

impl Payload {
    /// Size of the payload in bytes.
    pub fn byte_len(&self) -> usize {
        match self {
            Payload::Bytes(b) => b.len(),
            Payload::U8(i) => i.data.len(),
            Payload::U16(i) => i.data.len() * 2,
            Payload::F32(i) => i.data.len() * 4,
        }
    }
}

/// One frame from one camera.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Rig camera id (`[[camera]] id` in the rig file).
    pub camera_id: String,
    /// Device frame counter; gaps mean dropped frames. Restarts at 0 after a reconnect
    /// (then [`FrameFlags::RESTARTED`] is set).
    pub sequence: u64,
    /// Sequence number of the trigger that exposed this frame, when the trigger is known
    /// (software / trigger box / action command); `None` in free-run.
    pub trigger_seq: Option<u64>,
    /// Device clock, ns; which instant of the exposure it marks is in `flags` (TS_*).
    pub device_ns: i64,
    /// Host monotonic clock when the frame reached the host, ns.
    pub host_mono_ns: i64,
    /// Host wall clock at the same instant as `host_mono_ns`, ns since the Unix epoch.
    pub realtime_ns: i64,
    /// Exposure time actually used, µs.
    pub exposure_us: f64,
    /// Analogue gain actually used, dB.
    pub gain_db: f64,
    /// Status bits.
    pub flags: FrameFlags,
    /// Encoding of `payload`.
    pub pixel_format: PixelFormat,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// The pixels.
    pub payload: Payload,
}
