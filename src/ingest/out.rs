//! Writes an ingested capture as a session folder (layout in [`super`]'s docs) through the
//! recorder's [`SessionWriter`]: frame files before their `frames.csv` rows, the manifest
//! replaced atomically, so an ingested session reads (and `session check`s) like a recording.
//! Ingest adds `poses.csv`, `intrinsics.json` and `ingest.json` beside it.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use parallax_core::{Frame, FrameFlags, Payload, PixelFormat};
use serde::Serialize;

use super::{Depth, Format, FrameData, Header, IngestError, IngestReport, RgbStatus};
use crate::capture::{CloseReason, FrameTiming, Frameset, Member};
use crate::record::atomic::write_atomic;
use crate::record::encode::format_name;
use crate::record::{
    ImageEncoding, ManifestCamera, RecordError, SessionKind, SessionLayout, SessionOptions,
    SessionWriter,
};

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

fn json_bytes(value: &impl Serialize, path: &Path) -> Result<Vec<u8>, IngestError> {
    serde_json::to_vec_pretty(value).map_err(|e| IngestError::Invalid {
        path: path.display().to_string(),
        what: format!("cannot serialise: {e}"),
    })
}

/// A recorder error in ingest's terms; `dir` names the session where the recorder does not.
fn record_err(dir: &Path, e: RecordError) -> IngestError {
    match e {
        RecordError::Io { path, source } => IngestError::Io { path, source },
        RecordError::DiskFull { path } => IngestError::Invalid {
            path,
            what: "disk full".into(),
        },
        RecordError::Format { path, what } => IngestError::Invalid { path, what },
        RecordError::Invalid(what) => IngestError::Invalid {
            path: dir.display().to_string(),
            what,
        },
        other @ (RecordError::InvalidId { .. }
        | RecordError::SessionExists { .. }
        | RecordError::DirNotEmpty { .. }
        | RecordError::BelowReserve { .. }) => IngestError::Invalid {
            path: dir.display().to_string(),
            what: other.to_string(),
        },
    }
}

/// The stream a source's depth comes in.
fn depth_format(format: Format) -> PixelFormat {
    match format {
        Format::Record3d | Format::R3d => PixelFormat::DepthF32M,
        Format::Stray => PixelFormat::Depth16Mm,
    }
}

/// The session's cameras: RGB when the source has it, depth always, confidence when frame 0
/// has it. Sizes from frame 0 where it was read, else from the header.
fn layout(header: &Header, first: Option<&FrameData>) -> SessionLayout {
    let cam = |id: &str, (width, height): (u32, u32), f: PixelFormat| ManifestCamera {
        id: id.to_string(),
        serial: None,
        width,
        height,
        pixel_format: format_name(f).to_string(),
    };
    let mut cameras = Vec::new();
    if header.rgb == RgbStatus::Ingested {
        let size = first
            .and_then(|f| f.rgb.as_ref().map(|i| (i.width, i.height)))
            .or(header.rgb_size)
            .unwrap_or((0, 0));
        cameras.push(cam(RGB_CAMERA, size, PixelFormat::Rgb8));
    }
    let depth_size = first
        .map(|f| f.depth.size())
        .or(header.depth_size)
        .unwrap_or((0, 0));
    cameras.push(cam(DEPTH_CAMERA, depth_size, depth_format(header.format)));
    if let Some(c) = first.and_then(|f| f.confidence.as_ref()) {
        cameras.push(cam(
            CONFIDENCE_CAMERA,
            (c.width, c.height),
            PixelFormat::Grey8,
        ));
    }
    SessionLayout {
        rig_id: format!("phone-ingest-{}", header.format.name()),
        rig_toml: None,
        cameras,
    }
}

/// An open output session.
pub struct SessionOut {
    dir: PathBuf,
    writer: SessionWriter,
    /// Camera ids in frameset member order.
    cameras: Vec<String>,
    poses_csv: File,
}

impl SessionOut {
    /// Creates the session folder for `header`'s streams (`first`: frame 0, when it could be
    /// read); refuses a folder that exists and is not empty.
    pub fn create(
        dir: &Path,
        header: &Header,
        first: Option<&FrameData>,
    ) -> Result<SessionOut, IngestError> {
        if let Ok(mut entries) = std::fs::read_dir(dir) {
            if entries.next().is_some() {
                return Err(IngestError::OutputExists {
                    path: dir.display().to_string(),
                });
            }
        }
        let layout = layout(header, first);
        let opts = SessionOptions {
            id: None,
            kind: SessionKind::Scene,
            calibration_id: None,
            encoding: ImageEncoding::Png,
            direct_io: false,
            write_limit_mb_s: None,
            // `parallax ingest …`.
            command: parallax_core::command::current(),
        };
        let writer =
            SessionWriter::create_at(dir, &layout, &opts).map_err(|e| record_err(dir, e))?;
        let pp = dir.join("poses.csv");
        let mut poses_csv = File::create(&pp).map_err(io_err(&pp))?;
        writeln!(poses_csv, "{POSES_HEADER}").map_err(io_err(&pp))?;
        Ok(SessionOut {
            dir: dir.to_path_buf(),
            writer,
            cameras: layout.cameras.into_iter().map(|c| c.id).collect(),
            poses_csv,
        })
    }

    /// Writes one frameset's files, then its rows (through the recorder), then its pose.
    pub fn write_frame(&mut self, frameset: u64, f: FrameData) -> Result<(), IngestError> {
        let (index, device_ns, world_from_cam) = (f.index, f.device_ns, f.world_from_cam);
        let member = |payload: Payload, format: PixelFormat, (width, height): (u32, u32)| {
            Some(Member {
                time_ns: device_ns,
                from_device_clock: true,
                timing: FrameTiming {
                    sequence: index,
                    trigger_seq: None,
                    device_ns,
                    host_mono_ns: device_ns,
                    bad: false,
                    restarted: false,
                },
                item: Frame {
                    camera_id: String::new(),
                    sequence: index,
                    trigger_seq: None,
                    device_ns,
                    // There is no host clock in an export: host_mono_ns carries the phone's.
                    host_mono_ns: device_ns,
                    realtime_ns: 0,
                    exposure_us: 0.0,
                    gain_db: 0.0,
                    flags: FrameFlags::NONE,
                    pixel_format: format,
                    width,
                    height,
                    payload,
                },
            })
        };
        let mut rgb = f.rgb.map(|i| {
            let size = (i.width, i.height);
            member(Payload::U8(i), PixelFormat::Rgb8, size)
        });
        let mut depth = Some(match f.depth {
            Depth::MetresF32(i) => {
                let size = (i.width, i.height);
                member(Payload::F32(i), PixelFormat::DepthF32M, size)
            }
            Depth::MillimetresU16(i) => {
                let size = (i.width, i.height);
                member(Payload::U16(i), PixelFormat::Depth16Mm, size)
            }
        });
        let mut confidence = f.confidence.map(|i| {
            let size = (i.width, i.height);
            member(Payload::U8(i), PixelFormat::Grey8, size)
        });
        let members = self
            .cameras
            .iter()
            .map(|id| {
                let slot = match id.as_str() {
                    RGB_CAMERA => rgb.take(),
                    DEPTH_CAMERA => depth.take(),
                    _ => confidence.take(),
                };
                slot.flatten().map(|mut m| {
                    m.item.camera_id = id.clone();
                    m
                })
            })
            .collect();
        let set = Frameset {
            index: frameset,
            trigger_seq: None,
            ref_ns: device_ns,
            members,
            skew_ns: 0,
            closed_by: CloseReason::Complete,
        };
        self.writer
            .write_frameset(&set)
            .map_err(|e| record_err(&self.dir, e))?;
        if let Some((q, t)) = world_from_cam {
            let pp = self.dir.join("poses.csv");
            writeln!(
                self.poses_csv,
                "{frameset},{device_ns},{},{},{},{},{},{},{}",
                q.w, q.x, q.y, q.z, t.x, t.y, t.z
            )
            .map_err(io_err(&pp))?;
        }
        Ok(())
    }

    /// Flushes `poses.csv`, writes `intrinsics.json` and `ingest.json`, then closes the session
    /// (manifest `stopped`, or `failed` with `error` — the failure that stopped the ingest).
    pub fn finish(
        mut self,
        header: &Header,
        report: &IngestReport,
        error: Option<String>,
    ) -> Result<(), IngestError> {
        let pp = self.dir.join("poses.csv");
        self.poses_csv.flush().map_err(io_err(&pp))?;
        self.poses_csv.sync_all().map_err(io_err(&pp))?;

        let intr = self.dir.join("intrinsics.json");
        let bytes = json_bytes(&intrinsics_json(header, report), &intr)?;
        write_atomic(&intr, &bytes).map_err(io_err(&intr))?;

        let ing = self.dir.join("ingest.json");
        let bytes = json_bytes(&ingest_json(header, report, error.as_deref()), &ing)?;
        write_atomic(&ing, &bytes).map_err(io_err(&ing))?;

        let dir = self.dir.clone();
        match error {
            Some(e) => self.writer.fail(&e),
            None => self.writer.finish("ingest complete"),
        }
        .map(|_| ())
        .map_err(|e| record_err(&dir, e))
    }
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
        "gaps": report.gaps,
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
