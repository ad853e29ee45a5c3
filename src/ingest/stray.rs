//! Stray Scanner folders: `camera_matrix.csv`, `odometry.csv`, `depth/{frame:06}.png` (u16 mm),
//! `confidence/{frame:06}.png`, `rgb.mp4` (HEVC; not decoded: only its size is read).
//! Stray writes ARKit's pose with the camera already turned to x right, y down, z forward.

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};

use super::decode::{self, GreyPng};
use super::{
    read_frame_file, read_required, secs_to_ns, unit_quat, Depth, Format, FrameData, FrameError,
    Header, IngestError, RgbStatus, Source, APP_PRINCIPAL_POINT_SHIFT_PX,
};

/// Largest `moov` box read to find the video size: a long phone video's sample tables are a
/// few MB; anything far larger is not an MP4 header.
const MP4_MAX_MOOV_BYTES: u64 = 64 << 20;

struct OdometryRow {
    frame: u64,
    time_ns: Option<i64>,
    world_from_cam: (DQuat, DVec3),
}

/// A Stray Scanner dataset folder.
pub struct StraySource {
    dir: PathBuf,
    header: Header,
    rows: Vec<OdometryRow>,
    has_conf: bool,
}

fn parse_numbers(line: &str) -> Result<Vec<f64>, String> {
    line.split(',')
        .map(|f| {
            let f = f.trim();
            match f.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                Ok(_) => Err(format!("`{f}` is not a finite number")),
                Err(_) => Err(format!("`{f}` is not a number")),
            }
        })
        .collect()
}

fn parse_camera_matrix(text: &str, path: &str) -> Result<[f64; 4], IngestError> {
    let invalid = |what: String| IngestError::Invalid {
        path: path.to_string(),
        what,
    };
    let rows: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| parse_numbers(l).map_err(|e| invalid(format!("line {}: {e}", i + 1))))
        .collect::<Result<_, _>>()?;
    if rows.len() != 3 || rows.iter().any(|r| r.len() != 3) {
        return Err(invalid(
            "want a 3x3 matrix, 3 comma-separated numbers per line".into(),
        ));
    }
    let (fx, fy, cx, cy) = (rows[0][0], rows[1][1], rows[0][2], rows[1][2]);
    if !(fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite()) {
        return Err(invalid(format!("not a pinhole matrix: {rows:?}")));
    }
    Ok([fx, fy, cx, cy])
}

fn parse_odometry(text: &str, path: &str) -> Result<Vec<OdometryRow>, IngestError> {
    let mut rows = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || (ln == 0 && line.starts_with(|c: char| c.is_ascii_alphabetic())) {
            // The header (`timestamp, frame, x, …`) and blank lines.
            continue;
        }
        let invalid = |what: String| IngestError::Invalid {
            path: format!("{path}:{}", ln + 1),
            what,
        };
        let v = parse_numbers(line).map_err(invalid)?;
        // Current Stray: timestamp, frame, x, y, z, qx, qy, qz, qw. Early Stray: x … qw only.
        let (time_ns, frame, p) = match v.len() {
            9 => (Some(secs_to_ns(v[0])), v[1] as u64, &v[2..]),
            7 => (None, rows.len() as u64, &v[..]),
            n => {
                return Err(invalid(format!(
                    "{n} fields, want 9 (timestamp, frame, x, y, z, qx, qy, qz, qw)"
                )))
            }
        };
        let q = unit_quat(p[3], p[4], p[5], p[6]).map_err(invalid)?;
        rows.push(OdometryRow {
            frame,
            time_ns,
            world_from_cam: (q, DVec3::new(p[0], p[1], p[2])),
        });
    }
    if rows.is_empty() {
        return Err(IngestError::Invalid {
            path: path.to_string(),
            what: "no pose rows: the capture has no frames".into(),
        });
    }
    Ok(rows)
}

/// The video track size from an MP4's `moov` box, found by walking the top-level boxes (the
/// `moov` of a phone recording is often at the end of the file).
fn mp4_size(path: &Path) -> Result<Option<(u32, u32)>, std::io::Error> {
    let (mut f, meta) = parallax_core::limits::open_regular(path).map_err(|e| match e {
        parallax_core::limits::LimitError::Io { source, .. } => source,
        other => std::io::Error::other(other.to_string()),
    })?;
    let len = meta.len();
    let mut pos = 0u64;
    while pos + 8 <= len {
        f.seek(SeekFrom::Start(pos))?;
        let mut hdr = [0u8; 16];
        f.read_exact(&mut hdr[..8])?;
        let size32 = u32::from_be_bytes([hdr[0], hdr[1], hdr[2], hdr[3]]) as u64;
        let size = match size32 {
            1 => {
                f.read_exact(&mut hdr[8..16])?;
                u64::from_be_bytes([
                    hdr[8], hdr[9], hdr[10], hdr[11], hdr[12], hdr[13], hdr[14], hdr[15],
                ])
            }
            0 => len - pos,
            s => s,
        };
        let inside = pos.checked_add(size).is_some_and(|end| end <= len);
        if size < 8 || !inside {
            return Ok(None);
        }
        if &hdr[4..8] == b"moov" {
            if size > MP4_MAX_MOOV_BYTES {
                return Ok(None);
            }
            f.seek(SeekFrom::Start(pos))?;
            let mut buf = vec![0u8; size as usize];
            f.read_exact(&mut buf)?;
            return Ok(decode::mp4_track_size(&buf));
        }
        pos += size;
    }
    Ok(None)
}

impl StraySource {
    pub fn open(dir: &Path) -> Result<StraySource, IngestError> {
        let km = dir.join("camera_matrix.csv");
        let text = String::from_utf8_lossy(&read_required(
            &km,
            "Stray intrinsics, 3x3 at the RGB size",
        )?)
        .into_owned();
        let k_app = parse_camera_matrix(&text, &km.display().to_string())?;
        let odo = dir.join("odometry.csv");
        let text = String::from_utf8_lossy(&read_required(&odo, "Stray poses")?).into_owned();
        let rows = parse_odometry(&text, &odo.display().to_string())?;

        let mut warnings = Vec::new();
        let video = dir.join("rgb.mp4");
        let (rgb_size, reason) = if video.exists() {
            let size = mp4_size(&video).map_err(|source| IngestError::Io {
                path: video.display().to_string(),
                source,
            })?;
            (
                size,
                format!(
                    "{} is an HEVC video and this build has no video decoder: depth, confidence \
                     and poses were ingested, RGB frames were not (extract them with a video \
                     tool, e.g. one PNG per frame, if needed)",
                    video.display()
                ),
            )
        } else {
            (
                None,
                format!("{} is absent: no RGB in this capture", video.display()),
            )
        };
        let rgb_size = rgb_size.unwrap_or_else(|| {
            // The principal point of a phone camera sits at the image centre to within a few
            // pixels, so twice it gives the size the intrinsics refer to.
            let guess = (
                (2.0 * k_app[2]).round() as u32,
                (2.0 * k_app[3]).round() as u32,
            );
            warnings.push(format!(
                "RGB size unknown (no readable rgb.mp4 header); assumed {}x{} from the principal \
                 point to scale the intrinsics to the depth size",
                guess.0, guess.1
            ));
            guess
        });
        let times_known = rows.iter().all(|r| r.time_ns.is_some());
        let has_conf = dir.join("confidence").is_dir();
        Ok(StraySource {
            dir: dir.to_path_buf(),
            header: Header {
                format: Format::Stray,
                source: dir.to_path_buf(),
                frames: rows.len(),
                rgb_size: Some(rgb_size),
                k_rgb: Some([
                    k_app[0],
                    k_app[1],
                    k_app[2] - APP_PRINCIPAL_POINT_SHIFT_PX,
                    k_app[3] - APP_PRINCIPAL_POINT_SHIFT_PX,
                ]),
                rgb: RgbStatus::Unavailable { reason },
                depth_size: None,
                timestamps: if times_known {
                    "phone clock (odometry.csv timestamp)".into()
                } else {
                    "none: odometry.csv has no timestamp column; device_ns is 0".into()
                },
                intrinsics_source: km.display().to_string(),
                warnings,
            },
            rows,
            has_conf,
        })
    }
}

impl Source for StraySource {
    fn header(&self) -> &Header {
        &self.header
    }

    fn frame(&mut self, i: usize) -> Result<FrameData, FrameError> {
        let row = &self.rows[i];
        let dpath = self.dir.join(format!("depth/{:06}.png", row.frame));
        let at = |p: &Path| {
            let p = p.display().to_string();
            move |what: String| FrameError { path: p, what }
        };
        let depth = match decode::png_grey(&read_frame_file(&dpath)?).map_err(at(&dpath))? {
            GreyPng::U16(img) => img,
            GreyPng::U8(_) => {
                return Err(FrameError {
                    path: dpath.display().to_string(),
                    what: "depth PNG is 8-bit, want 16-bit millimetres".into(),
                })
            }
        };
        let cpath = self.dir.join(format!("confidence/{:06}.png", row.frame));
        let confidence = if self.has_conf {
            match decode::png_grey(&read_frame_file(&cpath)?).map_err(at(&cpath))? {
                GreyPng::U8(img) => Some(img),
                GreyPng::U16(_) => {
                    return Err(FrameError {
                        path: cpath.display().to_string(),
                        what: "confidence PNG is 16-bit, want 8-bit 0..2".into(),
                    })
                }
            }
        } else {
            None
        };
        Ok(FrameData {
            index: row.frame,
            device_ns: row.time_ns.unwrap_or(0),
            world_from_cam: Some(row.world_from_cam),
            rgb: None,
            depth: Depth::MillimetresU16(depth),
            confidence,
            rgb_file: String::new(),
            depth_file: dpath.display().to_string(),
            confidence_file: cpath.display().to_string(),
        })
    }
}
