//! Writes an ingested capture as a session folder (layout in [`super`]'s docs). Frame files are
//! written before their `frames.csv` rows, so an interrupted ingest leaves rows that all point at
//! complete files; `manifest.json`, `ingest.json` and `intrinsics.json` are replaced atomically
//! (temporary file, fsync, rename).

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use parallax_core::image::{ImageF32, ImageU16, ImageU8};
use serde::Serialize;

use super::{Depth, FrameData, Header, IngestError, IngestReport, RgbStatus};

/// `frames.csv` header, the same columns the daemon's recorder writes.
pub const FRAMES_HEADER: &str = "frameset,camera,seq,trigger_seq,device_ns,host_mono_ns,realtime_ns,exposure_us,gain_db,flags,width,height,pixel_format,file";
/// `poses.csv` header: `world_from_cam` per frameset (see the module docs for the convention).
pub const POSES_HEADER: &str = "frameset,device_ns,qw,qx,qy,qz,tx_m,ty_m,tz_m";
/// Camera ids of the three streams.
pub const RGB_CAMERA: &str = "rgb";
pub const DEPTH_CAMERA: &str = "depth";
pub const CONFIDENCE_CAMERA: &str = "confidence";

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> IngestError + '_ {
    move |source| IngestError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `bytes` to `path` via a temporary file, fsync and rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IngestError> {
    let tmp = path.with_extension("tmp");
    let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(bytes).map_err(io_err(&tmp))?;
    f.sync_all().map_err(io_err(&tmp))?;
    fs::rename(&tmp, path).map_err(io_err(path))
}

fn json_bytes(value: &impl Serialize, path: &Path) -> Result<Vec<u8>, IngestError> {
    serde_json::to_vec_pretty(value).map_err(|e| IngestError::Invalid {
        path: path.display().to_string(),
        what: format!("cannot serialise: {e}"),
    })
}

fn png_bytes(
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
    path: &Path,
) -> Result<Vec<u8>, IngestError> {
    let mut out = Vec::new();
    let fail = |e: png::EncodingError| IngestError::Invalid {
        path: path.display().to_string(),
        what: format!("PNG encode: {e}"),
    };
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(color);
        enc.set_depth(depth);
        let mut w = enc.write_header().map_err(fail)?;
        w.write_image_data(data).map_err(fail)?;
    }
    Ok(out)
}

/// What was written for one stream, for the manifest.
#[derive(Clone, Debug, Default)]
struct StreamInfo {
    width: u32,
    height: u32,
    pixel_format: &'static str,
    frames: u64,
}

/// An open output session.
pub struct SessionOut {
    dir: PathBuf,
    frames_csv: File,
    poses_csv: File,
    rgb: StreamInfo,
    depth: StreamInfo,
    confidence: StreamInfo,
    bytes_written: u64,
    started_realtime_ns: i64,
}

fn now_realtime_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
        .unwrap_or(0)
}

impl SessionOut {
    /// Creates the session folder; refuses one that exists and is not empty.
    pub fn create(dir: &Path) -> Result<SessionOut, IngestError> {
        if dir.exists() {
            let mut entries = fs::read_dir(dir).map_err(io_err(dir))?;
            if entries.next().is_some() {
                return Err(IngestError::OutputExists {
                    path: dir.display().to_string(),
                });
            }
        }
        for cam in [RGB_CAMERA, DEPTH_CAMERA, CONFIDENCE_CAMERA] {
            let d = dir.join("cams").join(cam);
            fs::create_dir_all(&d).map_err(io_err(&d))?;
        }
        let fp = dir.join("frames.csv");
        let mut frames_csv = File::create(&fp).map_err(io_err(&fp))?;
        writeln!(frames_csv, "{FRAMES_HEADER}").map_err(io_err(&fp))?;
        let pp = dir.join("poses.csv");
        let mut poses_csv = File::create(&pp).map_err(io_err(&pp))?;
        writeln!(poses_csv, "{POSES_HEADER}").map_err(io_err(&pp))?;
        Ok(SessionOut {
            dir: dir.to_path_buf(),
            frames_csv,
            poses_csv,
            rgb: StreamInfo::default(),
            depth: StreamInfo::default(),
            confidence: StreamInfo::default(),
            bytes_written: 0,
            started_realtime_ns: now_realtime_ns(),
        })
    }

    fn put(&mut self, rel: &str, bytes: &[u8]) -> Result<(), IngestError> {
        let path = self.dir.join(rel);
        fs::write(&path, bytes).map_err(io_err(&path))?;
        self.bytes_written += bytes.len() as u64;
        Ok(())
    }

    /// Writes one frameset's files, then its rows.
    pub fn write_frame(&mut self, frameset: u64, f: &FrameData) -> Result<(), IngestError> {
        let mut rows = String::new();
        let row = |rows: &mut String, cam: &str, w: u32, h: u32, fmt: &str, file: &str| {
            // host_mono_ns carries the phone clock too: there is no host clock in an export.
            rows.push_str(&format!(
                "{frameset},{cam},{},,{},{},0,0,0,0,{w},{h},{fmt},{file}\n",
                f.index, f.device_ns, f.device_ns
            ));
        };
        if let Some(rgb) = &f.rgb {
            let rel = format!("cams/{RGB_CAMERA}/{frameset:08}.png");
            let path = self.dir.join(&rel);
            let bytes = png_rgb(rgb, &path)?;
            self.put(&rel, &bytes)?;
            row(&mut rows, RGB_CAMERA, rgb.width, rgb.height, "RGB8", &rel);
            self.rgb = StreamInfo {
                width: rgb.width,
                height: rgb.height,
                pixel_format: "RGB8",
                frames: self.rgb.frames + 1,
            };
        }
        let (dw, dh, fmt, rel) = match &f.depth {
            Depth::MetresF32(img) => {
                let rel = format!("cams/{DEPTH_CAMERA}/{frameset:08}.raw");
                self.put(&rel, &raw_f32(img))?;
                (img.width, img.height, "DEPTH_F32_M", rel)
            }
            Depth::MillimetresU16(img) => {
                let rel = format!("cams/{DEPTH_CAMERA}/{frameset:08}.png");
                let path = self.dir.join(&rel);
                let bytes = png_u16(img, &path)?;
                self.put(&rel, &bytes)?;
                (img.width, img.height, "DEPTH16_MM", rel)
            }
        };
        row(&mut rows, DEPTH_CAMERA, dw, dh, fmt, &rel);
        self.depth = StreamInfo {
            width: dw,
            height: dh,
            pixel_format: fmt,
            frames: self.depth.frames + 1,
        };
        if let Some(conf) = &f.confidence {
            let rel = format!("cams/{CONFIDENCE_CAMERA}/{frameset:08}.png");
            let path = self.dir.join(&rel);
            let bytes = png_bytes(
                conf.width,
                conf.height,
                png::ColorType::Grayscale,
                png::BitDepth::Eight,
                &conf.data,
                &path,
            )?;
            self.put(&rel, &bytes)?;
            row(
                &mut rows,
                CONFIDENCE_CAMERA,
                conf.width,
                conf.height,
                "GREY8",
                &rel,
            );
            self.confidence = StreamInfo {
                width: conf.width,
                height: conf.height,
                pixel_format: "GREY8",
                frames: self.confidence.frames + 1,
            };
        }
        let fp = self.dir.join("frames.csv");
        self.frames_csv
            .write_all(rows.as_bytes())
            .map_err(io_err(&fp))?;
        if let Some((q, t)) = f.world_from_cam {
            let pp = self.dir.join("poses.csv");
            writeln!(
                self.poses_csv,
                "{frameset},{},{},{},{},{},{},{},{}",
                f.device_ns, q.w, q.x, q.y, q.z, t.x, t.y, t.z
            )
            .map_err(io_err(&pp))?;
        }
        Ok(())
    }

    /// Flushes the row files and writes `intrinsics.json`, `ingest.json` and `manifest.json`.
    /// `error` is the message of the failure that stopped the ingest, if one did.
    pub fn finish(
        mut self,
        header: &Header,
        report: &IngestReport,
        error: Option<String>,
    ) -> Result<(), IngestError> {
        let fp = self.dir.join("frames.csv");
        self.frames_csv.sync_all().map_err(io_err(&fp))?;
        let pp = self.dir.join("poses.csv");
        self.poses_csv.flush().map_err(io_err(&pp))?;
        self.poses_csv.sync_all().map_err(io_err(&pp))?;

        let intr = self.dir.join("intrinsics.json");
        let bytes = json_bytes(&intrinsics_json(header, report), &intr)?;
        write_atomic(&intr, &bytes)?;

        let ing = self.dir.join("ingest.json");
        let bytes = json_bytes(&ingest_json(header, report, error.as_deref()), &ing)?;
        write_atomic(&ing, &bytes)?;

        let man = self.dir.join("manifest.json");
        let bytes = json_bytes(&self.manifest_json(header, report, error.as_deref()), &man)?;
        write_atomic(&man, &bytes)?;
        if let Ok(d) = File::open(&self.dir) {
            // Makes the renames durable; failure to sync a directory is not worth failing for.
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// `manifest.json` in the daemon's `parallax-session/1` shape, so session tools can read an
    /// ingested capture like a recording.
    fn manifest_json(
        &self,
        header: &Header,
        report: &IngestReport,
        error: Option<&str>,
    ) -> serde_json::Value {
        let cams: Vec<serde_json::Value> = [
            (RGB_CAMERA, &self.rgb),
            (DEPTH_CAMERA, &self.depth),
            (CONFIDENCE_CAMERA, &self.confidence),
        ]
        .iter()
        .filter(|(_, s)| s.frames > 0)
        .map(|(id, s)| {
            serde_json::json!({
                "id": id, "serial": null, "width": s.width, "height": s.height,
                "pixel_format": s.pixel_format,
            })
        })
        .collect();
        let frames = self.rgb.frames + self.depth.frames + self.confidence.frames;
        let session_id = self
            .dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        serde_json::json!({
            "format": "parallax-session/1",
            "session_id": session_id,
            "kind": "scene",
            "rig_id": format!("phone-ingest-{}", header.format.name()),
            "rig_file": "",
            "calibration_id": null,
            "encoding": "png",
            "started_realtime_ns": self.started_realtime_ns,
            "stopped_realtime_ns": now_realtime_ns(),
            "state": if error.is_some() { "failed" } else { "stopped" },
            "stop_reason": error,
            "cameras": cams,
            "counts": {
                "frames_written": frames,
                "framesets_written": report.frames_ingested,
                "framesets_complete": report.frames_ingested,
                "framesets_incomplete": 0,
                "bytes_written": self.bytes_written,
                "frames_dropped": {},
            },
        })
    }
}

fn png_rgb(img: &ImageU8, path: &Path) -> Result<Vec<u8>, IngestError> {
    png_bytes(
        img.width,
        img.height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &img.data,
        path,
    )
}

fn png_u16(img: &ImageU16, path: &Path) -> Result<Vec<u8>, IngestError> {
    let bytes: Vec<u8> = img.data.iter().flat_map(|v| v.to_be_bytes()).collect();
    png_bytes(
        img.width,
        img.height,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &bytes,
        path,
    )
}

fn raw_f32(img: &ImageF32) -> Vec<u8> {
    img.data.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn intrinsics_json(header: &Header, report: &IngestReport) -> serde_json::Value {
    let mut cams = serde_json::Map::new();
    let entry = |w: u32, h: u32, k: [f64; 4], frames: bool| {
        serde_json::json!({
            "width": w, "height": h, "model": "LENSMODEL_PINHOLE", "intrinsics": k,
            "has_frames": frames,
        })
    };
    if let (Some((w, h)), Some(k)) = (header.rgb_size, header.k_rgb) {
        cams.insert(
            RGB_CAMERA.into(),
            entry(w, h, k, matches!(report.rgb, RgbStatus::Ingested)),
        );
    }
    if let (Some((w, h)), Some(k)) = (report.depth_size, report.k_depth) {
        cams.insert(DEPTH_CAMERA.into(), entry(w, h, k, true));
        if report.confidence {
            cams.insert(CONFIDENCE_CAMERA.into(), entry(w, h, k, true));
        }
    }
    serde_json::json!({
        "convention": "pinhole fx fy cx cy in pixels (mrcal order), pixel centres at integer \
            coordinates (0,0 = centre of the top-left pixel); the app's corner-origin principal \
            point minus 0.5; depth intrinsics are the RGB ones scaled to the depth size",
        "source": header.intrinsics_source,
        "cameras": cams,
    })
}

fn ingest_json(header: &Header, report: &IngestReport, error: Option<&str>) -> serde_json::Value {
    let rgb = match &report.rgb {
        RgbStatus::Ingested => serde_json::json!({"status": "ingested"}),
        RgbStatus::Unavailable { reason } => {
            serde_json::json!({"status": "unavailable", "reason": reason})
        }
    };
    serde_json::json!({
        "source_format": header.format.name(),
        "source": header.source.display().to_string(),
        "frames_in_source": header.frames,
        "frames_ingested": report.frames_ingested,
        "error": error,
        "rgb": rgb,
        "timestamps": header.timestamps,
        "depth": {
            "DEPTH_F32_M": "cams/depth/<frameset>.raw: little-endian f32, row-major, width x \
                height from frames.csv, no header; metres along the optical axis (z); 0 or NaN \
                = no measurement",
            "DEPTH16_MM": "cams/depth/<frameset>.png: 16-bit grey PNG, millimetres along the \
                optical axis (z); 0 = no measurement",
        },
        "confidence": "cams/confidence/<frameset>.png: 8-bit grey, ARKit confidence 0 (low), \
            1 (medium), 2 (high)",
        "poses": "poses.csv: world_from_cam (cam_to_world) per frameset: p_in_world = R(q) \
            p_in_cam + t; camera frame x right, y down, z forward (ARKit's y-up/z-back camera \
            rotated 180 deg about x where the app stores it that way); world frame = the app's \
            (ARKit: gravity-aligned, y up, origin at session start); metres",
        "warnings": report.warnings,
    })
}
