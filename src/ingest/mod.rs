//! RGB-D phone captures into the session layout: `parallax ingest --format record3d|r3d|stray
//! --input X --out SESSION_DIR`.
//!
//! Sources:
//! * `record3d` — a Record3D folder export: `metadata.json` (`K` column-major 3x3 at the RGB
//!   size, `w`, `h`, optional `fps`, `poses` as `[qx, qy, qz, qw, tx, ty, tz]` ARKit
//!   camera-to-world), `rgb/{i}.jpg`, `depth/{i}.exr` (metres, f16 or f32).
//! * `r3d` — a Record3D `.r3d` file: a zip with `metadata` (JSON: `w h dw dh K poses`, optional
//!   `fps frameTimestamps`), `rgbd/{i}.jpg`, `rgbd/{i}.depth` (LZFSE, little-endian f32 metres,
//!   `dh` rows of `dw`), optional `rgbd/{i}.conf` (LZFSE, u8 confidence).
//! * `stray` — a Stray Scanner folder: `camera_matrix.csv` (3x3 at the RGB size),
//!   `odometry.csv` (`timestamp, frame, x, y, z, qx, qy, qz, qw`), `depth/{frame:06}.png`
//!   (16-bit mm), optional `confidence/{frame:06}.png`, `rgb.mp4`. The RGB is an HEVC video and
//!   there is no pure-Rust HEVC decoder, so Stray RGB is reported as unavailable (the video's
//!   size is read from its MP4 header to place the intrinsics); depth, confidence and poses are
//!   ingested.
//!
//! Output `SESSION_DIR/` (must not exist or be empty):
//! * `cams/rgb/<frameset:08>.png` — RGB8 PNG (decoded from the app's JPEG);
//! * `cams/depth/<frameset:08>.raw` — little-endian f32 metres, row-major, no header, size from
//!   `frames.csv` (Record3D); or `.png` — 16-bit grey, millimetres (Stray, stored as the app
//!   wrote it). Depth is along the optical axis (z), 0 (or NaN) = no measurement;
//! * `cams/confidence/<frameset:08>.png` — 8-bit grey, 0 low, 1 medium, 2 high;
//! * `frames.csv` — the recorder's columns, one row per stored frame; `device_ns` (and, for want
//!   of a host clock, `host_mono_ns`) is the phone's timestamp; `realtime_ns` is 0;
//! * `poses.csv` — `frameset, device_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m`: `world_from_cam`
//!   (cam_to_world, `p_in_world = R(q)·p_in_cam + t`) with the camera frame x right, y down,
//!   z forward — Record3D's ARKit camera (y up, z backward) is rotated 180° about x; Stray
//!   already stores it that way. The world frame is the app's (ARKit: gravity-aligned, y up);
//! * `intrinsics.json` — pinhole `fx fy cx cy` per stream, pixel centres at integer
//!   coordinates (the apps measure the principal point from the image corner: −0.5 px); depth
//!   intrinsics are the RGB ones scaled to the depth size;
//! * `ingest.json` — source, counts, RGB availability, timestamp source, layouts, warnings;
//! * `manifest.json` — the recorder's manifest shape (`state` `stopped`, or `failed` with the
//!   error in `stop_reason`).
//!
//! Frames are written in order, each file before its `frames.csv` row, under their source
//! frame number (the frameset id). A frame whose files are absent is a gap, as real exports
//! have (an app that dropped a frame, a copy cut short): it is skipped, its number listed in
//! `ingest.json` `gaps` and in a warning, and the rest is ingested (a source with no frame at
//! all is refused). A frame that is there but bad (truncated depth, wrong size, undecodable)
//! stops the ingest with an error naming the file and frame; the frames before it stay in the
//! session and the manifest says `failed`.

pub mod dataset;
mod decode;
mod out;
mod record3d;
mod stray;

use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};
use parallax_core::image::{ImageF32, ImageU16, ImageU8};
use thiserror::Error;

pub use crate::record::rows::FRAMES_HEADER;
pub use out::{CONFIDENCE_CAMERA, DEPTH_CAMERA, POSES_HEADER, RGB_CAMERA};

/// Phone-app layouts `parallax ingest` reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// Record3D folder export (metadata.json, rgb/*.jpg, depth/*.exr).
    Record3d,
    /// Record3D .r3d file (zip with LZFSE depth).
    R3d,
    /// Stray Scanner folder (odometry.csv, depth/*.png, rgb.mp4).
    Stray,
}

impl Format {
    /// The command-line spelling.
    pub fn name(self) -> &'static str {
        match self {
            Format::Record3d => "record3d",
            Format::R3d => "r3d",
            Format::Stray => "stray",
        }
    }
}

/// Ingest failures. Paths name the file (for `.r3d`, `archive.r3d:entry`).
#[derive(Debug, Error)]
pub enum IngestError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A file the layout requires is absent.
    #[error("{path}: missing ({what})")]
    Missing { path: String, what: String },
    /// A file exists but its contents are wrong.
    #[error("{path}: {what}")]
    Invalid { path: String, what: String },
    /// Frame `frame` could not be ingested; `kept` frames before it were written and kept.
    #[error("{path}: frame {frame}: {what} (stopped; the {kept} frames before it were ingested and kept)")]
    Frame {
        path: String,
        frame: u64,
        what: String,
        kept: u64,
    },
    /// The output folder already holds something.
    #[error("{path}: output folder exists and is not empty")]
    OutputExists { path: String },
}

/// Whether RGB frames were ingested.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RgbStatus {
    Ingested,
    /// Not ingested, and why (no decoder for the app's video, file absent…).
    Unavailable {
        reason: String,
    },
}

/// What an ingest did (`parallax ingest --json`).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct IngestReport {
    pub format: Format,
    /// Frames in the source (poses / odometry rows).
    pub frames_in_source: usize,
    /// Framesets written (ids = source frame numbers, without the gaps).
    pub frames_ingested: u64,
    /// Source frames skipped because their files are absent.
    pub gaps: Vec<u64>,
    pub rgb: RgbStatus,
    /// Depth size, pixels (known once a frame was read).
    pub depth_size: Option<(u32, u32)>,
    /// Depth intrinsics `fx fy cx cy`, Parallax convention.
    pub k_depth: Option<[f64; 4]>,
    /// RGB intrinsics `fx fy cx cy` and size, Parallax convention.
    pub k_rgb: Option<[f64; 4]>,
    pub rgb_size: Option<(u32, u32)>,
    /// Whether confidence maps were ingested.
    pub confidence: bool,
    pub warnings: Vec<String>,
}

/// Depth as the source stores it.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Depth {
    MetresF32(ImageF32),
    MillimetresU16(ImageU16),
}

impl Depth {
    fn size(&self) -> (u32, u32) {
        match self {
            Depth::MetresF32(i) => (i.width, i.height),
            Depth::MillimetresU16(i) => (i.width, i.height),
        }
    }
}

/// One source frame, already in Parallax conventions.
pub(crate) struct FrameData {
    /// Frame number in the source.
    pub index: u64,
    /// Phone clock, ns.
    pub device_ns: i64,
    /// `world_from_cam` rotation and translation (m).
    pub world_from_cam: Option<(DQuat, DVec3)>,
    pub rgb: Option<ImageU8>,
    pub depth: Depth,
    pub confidence: Option<ImageU8>,
    /// Where each stream came from, for error messages.
    pub rgb_file: String,
    pub depth_file: String,
    pub confidence_file: String,
}

/// A per-frame failure inside a source: the file (or archive entry) and what is wrong.
pub(crate) struct FrameError {
    pub path: String,
    pub what: String,
}

/// [`FrameError::what`] of an absent frame file / archive entry: a gap, not damage.
pub(crate) const FILE_MISSING: &str = "file missing";
pub(crate) const ENTRY_MISSING: &str = "entry missing";

impl FrameError {
    /// The frame's file is absent (a gap in the export).
    fn is_gap(&self) -> bool {
        self.what == FILE_MISSING || self.what == ENTRY_MISSING
    }
}

/// What a source knows before reading frames.
#[derive(Clone, Debug)]
pub(crate) struct Header {
    pub format: Format,
    pub source: PathBuf,
    pub frames: usize,
    /// RGB size the intrinsics refer to.
    pub rgb_size: Option<(u32, u32)>,
    /// RGB intrinsics, Parallax convention.
    pub k_rgb: Option<[f64; 4]>,
    pub rgb: RgbStatus,
    /// Depth size the metadata promises, if it says.
    pub depth_size: Option<(u32, u32)>,
    /// Where `device_ns` comes from, in words.
    pub timestamps: String,
    /// Which file the intrinsics came from.
    pub intrinsics_source: String,
    pub warnings: Vec<String>,
}

pub(crate) trait Source {
    fn header(&self) -> &Header;
    /// Reads frame `i` (0-based position in the pose list).
    fn frame(&mut self, i: usize) -> Result<FrameData, FrameError>;
}

/// Scales pinhole intrinsics to an image resampled by `sx, sy` with pixel centres at integer
/// coordinates: the corner-origin principal point `c + 0.5` scales, so `c' = (c + 0.5)·s − 0.5`.
pub fn scale_intrinsics(k: [f64; 4], sx: f64, sy: f64) -> [f64; 4] {
    [
        k[0] * sx,
        k[1] * sy,
        (k[2] + 0.5) * sx - 0.5,
        (k[3] + 0.5) * sy - 0.5,
    ]
}

/// Phone apps (ARKit) measure the principal point from the top-left image corner; Parallax puts
/// pixel centres at integers.
pub(crate) const APP_PRINCIPAL_POINT_SHIFT_PX: f64 = 0.5;

/// A quaternion read from a file: normalised, or an error when it is not a rotation.
pub(crate) fn unit_quat(x: f64, y: f64, z: f64, w: f64) -> Result<DQuat, String> {
    /// Apps write f32 quaternions; anything this far from unit length is not a rotation.
    const QUAT_NORM_TOL: f64 = 1e-2;
    let q = DQuat::from_xyzw(x, y, z, w);
    let n = q.length();
    if !n.is_finite() || (n - 1.0).abs() > QUAT_NORM_TOL {
        return Err(format!(
            "quaternion [{x}, {y}, {z}, {w}] has norm {n}, want 1 ± {QUAT_NORM_TOL}"
        ));
    }
    Ok(q / n)
}

/// Ingests `input` (a folder or, for `r3d`, a file) in `format` into the session folder `out`.
pub fn ingest(format: Format, input: &Path, out: &Path) -> Result<IngestReport, IngestError> {
    let mut src: Box<dyn Source> = match format {
        Format::Record3d => Box::new(record3d::ExportSource::open(input)?),
        Format::R3d => Box::new(record3d::R3dSource::open(input)?),
        Format::Stray => Box::new(stray::StraySource::open(input)?),
    };
    let header = src.header().clone();
    let mut report = IngestReport {
        format,
        frames_in_source: header.frames,
        frames_ingested: 0,
        gaps: Vec::new(),
        rgb: header.rgb.clone(),
        depth_size: header.depth_size,
        k_depth: None,
        k_rgb: header.k_rgb,
        rgb_size: header.rgb_size,
        confidence: false,
        warnings: header.warnings.clone(),
    };
    // The first frame that is there is read first: it says which streams (confidence) and
    // sizes the session has. Frames before it with absent files are gaps.
    let mut first = None;
    for i in 0..header.frames {
        match src.frame(i) {
            Err(e) if e.is_gap() => report.gaps.push(i as u64),
            r => {
                first = Some((i, r.and_then(|f| check_frame(&header, &report, true, f))));
                break;
            }
        }
    }
    if header.frames > 0 && first.is_none() {
        return Err(IngestError::Invalid {
            path: header.source.display().to_string(),
            what: format!(
                "none of its {} frames has its files (every one is missing)",
                header.frames
            ),
        });
    }
    let first_index = first.as_ref().map_or(0, |(i, _)| *i);
    let first_ok = first.as_ref().and_then(|(_, r)| r.as_ref().ok());
    let mut session = out::SessionOut::create(out, &header, first_ok)?;
    let mut failure: Option<IngestError> = None;
    for i in first_index..header.frames {
        let frame = match first.take() {
            Some((_, f)) => f,
            None => src
                .frame(i)
                .and_then(|f| check_frame(&header, &report, false, f)),
        };
        match frame {
            Err(e) if e.is_gap() => report.gaps.push(i as u64),
            Ok(f) => {
                if i == first_index {
                    let size = f.depth.size();
                    report.depth_size = Some(size);
                    report.confidence = f.confidence.is_some();
                    report.k_depth = match (header.k_rgb, header.rgb_size) {
                        (Some(k), Some((w, h))) => Some(scale_intrinsics(
                            k,
                            size.0 as f64 / w as f64,
                            size.1 as f64 / h as f64,
                        )),
                        _ => None,
                    };
                }
                if let Err(e) = session.write_frame(i as u64, f) {
                    failure = Some(e);
                    break;
                }
                report.frames_ingested += 1;
            }
            Err(FrameError { path, what }) => {
                failure = Some(IngestError::Frame {
                    path,
                    frame: i as u64,
                    what,
                    kept: report.frames_ingested,
                });
                break;
            }
        }
    }
    if !report.gaps.is_empty() {
        report.warnings.push(format!(
            "{} of {} frames have no files and were skipped (gaps: {})",
            report.gaps.len(),
            header.frames,
            gap_ranges(&report.gaps)
        ));
    }
    session.finish(&header, &report, failure.as_ref().map(|e| e.to_string()))?;
    match failure {
        Some(e) => Err(e),
        None => Ok(report),
    }
}

/// `0-3, 7, 9-10`: frame numbers (sorted) as ranges.
fn gap_ranges(gaps: &[u64]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < gaps.len() {
        let mut j = i;
        while j + 1 < gaps.len() && gaps[j + 1] == gaps[j] + 1 {
            j += 1;
        }
        out.push(if i == j {
            gaps[i].to_string()
        } else {
            format!("{}-{}", gaps[i], gaps[j])
        });
        i = j + 1;
    }
    out.join(", ")
}

/// Checks a frame against the header and the first frame ingested (`first`: this is it):
/// sizes and which streams are present.
fn check_frame(
    header: &Header,
    report: &IngestReport,
    first: bool,
    f: FrameData,
) -> Result<FrameData, FrameError> {
    let at = |path: &str, what: String| FrameError {
        path: path.to_string(),
        what,
    };
    if let (Some(rgb), Some((w, h))) = (&f.rgb, header.rgb_size) {
        if (rgb.width, rgb.height) != (w, h) {
            return Err(at(
                &f.rgb_file,
                format!(
                    "RGB is {}x{}, the metadata says {w}x{h}",
                    rgb.width, rgb.height
                ),
            ));
        }
    }
    let (dw, dh) = f.depth.size();
    if let Some((w, h)) = report.depth_size.or(header.depth_size) {
        if (dw, dh) != (w, h) {
            let whose = if first {
                "the metadata says"
            } else {
                "the first frame has"
            };
            return Err(at(
                &f.depth_file,
                format!("depth is {dw}x{dh}, {whose} {w}x{h}"),
            ));
        }
    }
    if let Some(c) = &f.confidence {
        if (c.width, c.height) != (dw, dh) {
            return Err(at(
                &f.confidence_file,
                format!("confidence is {}x{}, depth is {dw}x{dh}", c.width, c.height),
            ));
        }
    }
    if !first && f.confidence.is_some() != report.confidence {
        return Err(at(
            &f.confidence_file,
            format!(
                "confidence map {} here but {} in the first frame",
                if f.confidence.is_some() {
                    "present"
                } else {
                    "absent"
                },
                if report.confidence {
                    "present"
                } else {
                    "absent"
                }
            ),
        ));
    }
    Ok(f)
}

/// Reads a file, mapping absence to [`IngestError::Missing`].
pub(crate) fn read_required(path: &Path, what: &str) -> Result<Vec<u8>, IngestError> {
    bounded_read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            IngestError::Missing {
                path: path.display().to_string(),
                what: what.to_string(),
            }
        } else {
            IngestError::Io {
                path: path.display().to_string(),
                source: e,
            }
        }
    })
}

/// Reads a frame's file, as a [`FrameError`] naming it.
pub(crate) fn read_frame_file(path: &Path) -> Result<Vec<u8>, FrameError> {
    bounded_read(path).map_err(|e| FrameError {
        path: path.display().to_string(),
        what: if e.kind() == std::io::ErrorKind::NotFound {
            FILE_MISSING.to_string()
        } else {
            e.to_string()
        },
    })
}

/// Reads a user-named file through [`parallax_core::limits::read_file`] (regular files only, at
/// most an image's worth of bytes), as an `io::Error` for the callers above.
fn bounded_read(path: &Path) -> std::io::Result<Vec<u8>> {
    use parallax_core::limits::{read_file, LimitError, MAX_IMAGE_FILE_BYTES};
    read_file(path, MAX_IMAGE_FILE_BYTES).map_err(|e| match e {
        LimitError::Io { source, .. } => source,
        other => std::io::Error::other(other.to_string()),
    })
}

/// Seconds (f64) to integer nanoseconds.
pub(crate) fn secs_to_ns(s: f64) -> i64 {
    parallax_core::time::secs_to_ns(s)
}
