//! A recording (`parallax daemon`, `parallax session record`: manifest.json, rig.toml,
//! frames.csv, cams/<camera>/<frameset>.png|jpg|raw) joined with a calibration into a
//! reconstruction dataset, for a static array.
//!
//! * World frame = the calibration's rig frame. Each frame of a used frameset is a view whose
//!   lens is its camera's calibrated lens scaled to the frame's size ([`scaled_lens`]) and whose
//!   pose is `rig_from_cam` from the calibration. A static scene's framesets all train together
//!   (and the dynamic-object path sees them as per-camera temporal stacks: `camera_id`,
//!   `frameset`, `timestamp_ns` are set).
//! * Recording camera → calibrated camera: its index in the recording's `rig.toml` (the
//!   calibration's ids, as `parallax calibrate --session` on a recording assigns them), else its
//!   id parsed as an integer.
//! * Framesets with a frame the recorder flagged (ERROR / CORRUPT / INCOMPLETE) or missing a
//!   calibrated camera are skipped and counted; a frame file that does not decode is an error
//!   naming the file (reconstruction would otherwise train on a silently smaller set).
//! * Split: every [`crate::dataset::TEST_EVERY`]-th view (in frameset, camera order) is a test
//!   view, the nerfstudio loader's protocol.
//! * Scene box: given, or [`estimate_scene_box`]: the bounding box of every camera's viewing
//!   frustum between the near and far depth of [`DEFAULT_DEPTH_RANGE_M`] (or the one given).
//!   A box a little larger than the scene costs resolution, one smaller loses geometry; the
//!   frustums bound what any camera can see within that range.

use std::collections::BTreeMap;
use std::path::Path;

use glam::{DAffine3, DVec3};
use parallax_calib::detect::imageio::{self, ImageSource};
use parallax_calib::{CalibratedCamera, Lens};
use parallax_capture::record::manifest::Manifest;
use parallax_capture::record::SessionReader;
use parallax_core::image::ImageF32;
use parallax_core::rig::Rig;
use serde::Serialize;

use crate::camera::Camera;
use crate::dataset::{Aabb, Dataset, View, TEST_EVERY};
use crate::error::{ReconError, Result};

/// Depths (m) the estimated scene box spans in front of every camera: a studio array sees its
/// subject from about half a metre to the far wall of a room.
pub const DEFAULT_DEPTH_RANGE_M: [f64; 2] = [0.5, 5.0];

/// Relative difference of a frame's aspect ratio from the calibrated image's above which the
/// frame is not a scaled copy of the calibrated image (a crop): 1 px in 1000.
const ASPECT_TOL: f64 = 1e-3;

/// Options of [`load_recording`].
#[derive(Clone, Debug, Default)]
pub struct RecordingOptions {
    /// Inclusive range of frameset indices; all when `None`.
    pub framesets: Option<(u64, u64)>,
    /// World (= rig frame) box; estimated when `None`.
    pub scene_box: Option<Aabb>,
    /// Near and far depth of the estimated box, m; [`DEFAULT_DEPTH_RANGE_M`] when `None`.
    pub depth_range_m: Option<[f64; 2]>,
    /// View width, px: frames are area-averaged down by the integer factor `frame width /
    /// width` (which must divide both sides); full size when `None`.
    pub width: Option<u32>,
}

/// `img` area-averaged by `factor` along both axes (each output pixel the mean of a
/// `factor`×`factor` block); with pixel centres at integers a block's centre maps as
/// [`scaled_lens`] assumes. `None` when `factor` does not divide both sides.
pub fn downsample_area(img: &ImageF32, factor: u32) -> Option<ImageF32> {
    if factor == 0 || !img.width.is_multiple_of(factor) || !img.height.is_multiple_of(factor) {
        return None;
    }
    if factor == 1 {
        return Some(img.clone());
    }
    let (w, h, ch) = (img.width / factor, img.height / factor, img.channels);
    let mut out = ImageF32::new(w, h, ch);
    let norm = 1.0 / (factor * factor) as f32;
    for y in 0..h {
        for x in 0..w {
            for c in 0..ch {
                let mut sum = 0.0f32;
                for dy in 0..factor {
                    for dx in 0..factor {
                        sum += img.get(x * factor + dx, y * factor + dy, c);
                    }
                }
                out.set(x, y, c, sum * norm);
            }
        }
    }
    Some(out)
}

/// What [`load_recording`] used and skipped (metrics.json).
#[derive(Clone, Debug, Serialize)]
pub struct RecordingReport {
    pub session_id: String,
    /// Framesets in the requested range.
    pub framesets: usize,
    pub framesets_used: usize,
    /// Framesets missing a calibrated camera's frame.
    pub incomplete_framesets_skipped: usize,
    /// Framesets skipped because a frame was flagged bad; the flagged frames counted.
    pub corrupt_framesets_skipped: usize,
    pub corrupt_frames: usize,
    /// Framesets a studio gather flagged OUT_OF_SYNC (trigger spread, clock step).
    pub out_of_sync_framesets_skipped: usize,
    pub views: usize,
    /// `given`, or how it was estimated.
    pub scene_box_source: String,
    pub scene_box: Aabb,
}

impl RecordingReport {
    /// One line: the framesets used and skipped, the views and the scene box.
    pub fn summary(&self) -> String {
        format!(
            "recording {}: {} of {} framesets used ({} incomplete, {} with flagged frames, {} out of sync skipped), {} views; scene box {:?} ({})",
            self.session_id,
            self.framesets_used,
            self.framesets,
            self.incomplete_framesets_skipped,
            self.corrupt_framesets_skipped,
            self.out_of_sync_framesets_skipped,
            self.views,
            self.scene_box,
            self.scene_box_source
        )
    }
}

/// The calibrated lens for an image of `width`×`height` taken by the camera calibrated at
/// `cam.width`×`cam.height`. mrcal's models (all here) are fx fy cx cy followed by unitless
/// distortion terms, so scaling the image scales the first four; with pixel centres at integers
/// a centre maps as `c' = s·(c + 0.5) − 0.5`.
pub fn scaled_lens(cam: &CalibratedCamera, width: u32, height: u32) -> Result<Lens> {
    let sx = width as f64 / cam.width as f64;
    let sy = height as f64 / cam.height as f64;
    if !(((sx - sy) / sx).abs() <= ASPECT_TOL) {
        return Err(ReconError::Config(format!(
            "camera {}: view is {width}x{height} but the calibration is {}x{}: not the same \
             aspect ratio (a crop?), cannot scale the intrinsics",
            cam.id, cam.width, cam.height
        )));
    }
    let mut p = cam.lens.params.clone();
    p[0] *= sx;
    p[1] *= sy;
    p[2] = sx * (p[2] + 0.5) - 0.5;
    p[3] = sy * (p[3] + 0.5) - 0.5;
    Ok(Lens::new(cam.lens.kind, p)?)
}

/// The bounding box of every camera's frustum between `depth_m[0]` and `depth_m[1]` (z-depth
/// along each camera's axis), through the image's corners and edge midpoints (a wide lens'
/// frustum bulges between the corners).
pub fn estimate_scene_box(cameras: &[Camera], depth_m: [f64; 2]) -> Option<Aabb> {
    let mut lo = DVec3::splat(f64::INFINITY);
    let mut hi = DVec3::splat(f64::NEG_INFINITY);
    for c in cameras {
        let (w, h) = (c.width as f64 - 1.0, c.height as f64 - 1.0);
        for (u, v) in [0.0, 0.5, 1.0]
            .iter()
            .flat_map(|&a| [0.0, 0.5, 1.0].map(|b| (a * w, b * h)))
        {
            let Some(ray) = c.lens.unproject([u, v]) else {
                continue;
            };
            let ray = DVec3::from(ray);
            if !(ray.z > 0.0) {
                continue;
            }
            for d in depth_m {
                let p = c.world_from_cam.transform_point3(ray * (d / ray.z));
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
    }
    (lo.is_finite() && hi.is_finite()).then(|| Aabb {
        min: lo.to_array(),
        max: hi.to_array(),
    })
}

/// Recording camera id → its calibrated camera, by the camera's index in the recording's
/// `rig.toml` (or, without one, its id read as a number); a recording camera without a
/// calibration is an error naming it. Sorted by recording id (the export folders' order).
pub(crate) fn calibrated_cameras<'a>(
    dir: &Path,
    m: &Manifest,
    cams: &'a [CalibratedCamera],
) -> Result<BTreeMap<String, &'a CalibratedCamera>> {
    let rig_path = dir.join(&m.rig_file);
    let rig = if rig_path.is_file() {
        Some(Rig::load(&rig_path).map_err(|e| dataset_err(&rig_path, e.to_string()))?)
    } else {
        None
    };
    let by_id: BTreeMap<u32, &CalibratedCamera> = cams.iter().map(|c| (c.id, c)).collect();
    let mut cal_of = BTreeMap::new();
    for c in &m.cameras {
        let id = match &rig {
            Some(r) => r
                .cameras
                .iter()
                .position(|rc| rc.id == c.id)
                .map(|i| i as u32),
            None => c.id.parse::<u32>().ok(),
        };
        let cal = id.and_then(|id| by_id.get(&id)).ok_or_else(|| {
            dataset_err(
                dir,
                format!(
                    "recording camera `{}` has no calibrated camera (calibrated ids: {:?})",
                    c.id,
                    by_id.keys().collect::<Vec<_>>()
                ),
            )
        })?;
        cal_of.insert(c.id.clone(), *cal);
    }
    Ok(cal_of)
}

fn dataset_err(path: &Path, message: impl Into<String>) -> ReconError {
    ReconError::Dataset {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Reads recording `dir` with calibration `cams` (see the module docs).
pub fn load_recording(
    dir: &Path,
    cams: &[CalibratedCamera],
    opts: &RecordingOptions,
) -> Result<(Dataset, RecordingReport)> {
    let reader = SessionReader::open(dir).map_err(|e| dataset_err(dir, e.to_string()))?;
    let m = reader.manifest();
    let cal_of = calibrated_cameras(dir, m, cams)?;
    let mut report = RecordingReport {
        session_id: m.session_id.clone(),
        framesets: 0,
        framesets_used: 0,
        incomplete_framesets_skipped: 0,
        corrupt_framesets_skipped: 0,
        corrupt_frames: 0,
        out_of_sync_framesets_skipped: 0,
        views: 0,
        scene_box_source: String::new(),
        scene_box: Aabb {
            min: [0.0; 3],
            max: [0.0; 3],
        },
    };
    let mut views: Vec<View> = Vec::new();
    let ids: Vec<&str> = m.cameras.iter().map(|c| c.id.as_str()).collect();
    let (sets, counts) = reader.usable_framesets(opts.framesets, &ids);
    report.framesets = counts.framesets;
    report.framesets_used = counts.used;
    report.incomplete_framesets_skipped = counts.incomplete_framesets_skipped;
    report.corrupt_framesets_skipped = counts.corrupt_framesets_skipped;
    report.corrupt_frames = counts.corrupt_frames;
    report.out_of_sync_framesets_skipped = counts.out_of_sync_framesets_skipped;
    for (index, rows) in sets {
        let fs = u32::try_from(index)
            .map_err(|_| dataset_err(dir, format!("frameset index {index} out of range")))?;
        let mut rows = rows;
        rows.sort_by_key(|r| cal_of.get(&r.camera).map(|c| c.id));
        for r in rows {
            let Some(cal) = cal_of.get(&r.camera) else {
                continue;
            };
            let src = ImageSource::of_row(dir, r).map_err(|e| dataset_err(dir, e.to_string()))?;
            let path = src.path().to_path_buf();
            let img = imageio::load(&src).map_err(|e| dataset_err(&path, e.to_string()))?;
            let mut rgb = ImageF32::new(img.width, img.height, 3);
            let ch = img.channels as usize;
            let max = img.max as f32;
            for (o, px) in rgb
                .data
                .chunks_exact_mut(3)
                .zip(img.samples.chunks_exact(ch))
            {
                for c in 0..3 {
                    o[c] = px[c.min(ch - 1)] as f32 / max;
                }
            }
            let rgb = match opts.width {
                Some(w) if w != img.width => {
                    let factor = img.width / w.max(1);
                    downsample_area(&rgb, factor).ok_or_else(|| {
                        dataset_err(
                            &path,
                            format!(
                                "view width {w}: the frame is {}x{}; the width must divide it                                  by an integer that divides the height too",
                                img.width, img.height
                            ),
                        )
                    })?
                }
                _ => rgb,
            };
            let world_from_cam = cal.cam_from_rig.inverse();
            views.push(View {
                name: format!("{}/{}", r.camera, index),
                camera: Camera {
                    lens: scaled_lens(cal, rgb.width, rgb.height)?,
                    width: rgb.width,
                    height: rgb.height,
                    world_from_cam: DAffine3::from_mat3_translation(
                        world_from_cam.rotation(),
                        world_from_cam.translation(),
                    ),
                },
                rgb_premul: rgb,
                alpha: None,
                depth_m: None,
                valid: None,
                object_mask: None,
                clean_rgb: None,
                clean_depth_m: None,
                dynamic_mask: None,
                camera_id: Some(r.camera.clone()),
                timestamp_ns: Some(r.host_mono_ns),
                frameset: Some(fs),
            });
        }
    }
    if views.is_empty() {
        return Err(dataset_err(
            dir,
            format!(
                "no usable frameset ({} in range: {} incomplete, {} with flagged frames, {} out of sync)",
                report.framesets,
                report.incomplete_framesets_skipped,
                report.corrupt_framesets_skipped,
                report.out_of_sync_framesets_skipped
            ),
        ));
    }
    report.views = views.len();
    let (scene_box, source) = match opts.scene_box {
        Some(b) => (b, "given".to_string()),
        None => {
            let d = opts.depth_range_m.unwrap_or(DEFAULT_DEPTH_RANGE_M);
            let first: Vec<Camera> = views
                .iter()
                .filter(|v| v.frameset == views[0].frameset)
                .map(|v| v.camera.clone())
                .collect();
            let b = estimate_scene_box(&first, d)
                .ok_or_else(|| dataset_err(dir, "no camera sees forward: no scene box"))?;
            (
                b,
                format!(
                    "estimated: the cameras' frustums between {} and {} m",
                    d[0], d[1]
                ),
            )
        }
    };
    report.scene_box = scene_box;
    report.scene_box_source = source;
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for (i, v) in views.into_iter().enumerate() {
        if i % TEST_EVERY == TEST_EVERY - 1 {
            test.push(v);
        } else {
            train.push(v);
        }
    }
    Ok((
        Dataset {
            train,
            test,
            background: [1.0; 3],
            scene_box,
            removable_box: None,
        },
        report,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_calib::LensModelKind;
    use parallax_capture::record::manifest::{FRAMES_FILE, MANIFEST_FORMAT};
    use parallax_capture::record::rows::FRAMES_HEADER;
    use parallax_capture::record::{
        FrameRow, Manifest, ManifestCamera, SessionCounts, SessionKind, SessionState,
    };
    use parallax_core::Rt;

    const W: u32 = 32;
    const H: u32 = 24;

    fn cal(id: u32, x_m: f64) -> CalibratedCamera {
        CalibratedCamera {
            id,
            lens: Lens::new(
                LensModelKind::OpenCv4,
                vec![600.0, 600.0, 319.5, 239.5, -0.05, 0.01, 0.0, 0.0],
            )
            .unwrap(),
            // The camera sits at x = x_m in the rig frame, looking along +z.
            cam_from_rig: Rt::from_rotation_translation(
                glam::DMat3::IDENTITY,
                DVec3::new(-x_m, 0.0, 0.0),
            ),
            width: 640,
            height: 480,
        }
    }

    fn png(path: &Path, value: u8) {
        let f = std::fs::File::create(path).unwrap();
        let mut e = png::Encoder::new(f, W, H);
        e.set_color(png::ColorType::Grayscale);
        e.set_depth(png::BitDepth::Eight);
        e.write_header()
            .unwrap()
            .write_image_data(&vec![value; (W * H) as usize])
            .unwrap();
    }

    /// A 2-camera recording of 4 framesets: 0 and 3 complete, 1 missing cam1, 2 with a frame
    /// flagged CORRUPT; cam1's frames raw, cam0's PNG.
    fn recording(dir: &Path) {
        std::fs::create_dir_all(dir.join("cams/a")).unwrap();
        std::fs::create_dir_all(dir.join("cams/b")).unwrap();
        std::fs::write(
            dir.join("rig.toml"),
            "[rig]\nid = \"t\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\nrate_hz = 10.0\n\n[[camera]]\nid = \"a\"\nbackend = \"sim\"\nserial = \"A\"\nresolution = [32, 24]\n\
             pixel_format = \"GREY8\"\nfps = 10.0\nexposure_us = 1000.0\ngain_db = 0.0\n\n[[camera]]\nid = \"b\"\nbackend = \"sim\"\nserial = \"B\"\n\
             resolution = [32, 24]\npixel_format = \"GREY8\"\nfps = 10.0\nexposure_us = 1000.0\ngain_db = 0.0\n",
        )
        .unwrap();
        let m = Manifest {
            format: MANIFEST_FORMAT.into(),
            session_id: "t1".into(),
            kind: SessionKind::Scene,
            rig_id: "t".into(),
            rig_file: "rig.toml".into(),
            calibration_id: None,
            encoding: "png".into(),
            started_realtime_ns: 0,
            stopped_realtime_ns: Some(1),
            state: SessionState::Stopped,
            stop_reason: None,
            cameras: ["a", "b"]
                .map(|id| ManifestCamera {
                    id: id.into(),
                    serial: None,
                    width: W,
                    height: H,
                    pixel_format: "GREY8".into(),
                })
                .to_vec(),
            counts: SessionCounts::default(),
            command: None,
        };
        m.store(dir).unwrap();
        let mut csv = format!("{FRAMES_HEADER}\n");
        for fs in 0..4u64 {
            for cam in ["a", "b"] {
                if fs == 1 && cam == "b" {
                    continue;
                }
                let file = if cam == "a" {
                    let f = format!("cams/a/{fs:08}.png");
                    png(&dir.join(&f), 10 * fs as u8);
                    f
                } else {
                    let f = format!("cams/b/{fs:08}.raw");
                    std::fs::write(dir.join(&f), vec![200u8; (W * H) as usize]).unwrap();
                    f
                };
                csv += &FrameRow {
                    frameset: fs,
                    camera: cam.into(),
                    seq: fs,
                    trigger_seq: Some(fs),
                    device_ns: 0,
                    host_mono_ns: fs as i64 * 100,
                    realtime_ns: 0,
                    exposure_us: 1000.0,
                    gain_db: 0.0,
                    flags: if fs == 2 && cam == "a" { 2 } else { 0 },
                    width: W,
                    height: H,
                    pixel_format: "GREY8".into(),
                    file,
                }
                .to_line();
            }
        }
        std::fs::write(dir.join(FRAMES_FILE), csv).unwrap();
    }

    /// Views in the rig frame with the scaled calibrated lens; bad framesets skipped and
    /// counted; the estimated box holds both cameras' frustums.
    #[test]
    fn recording_views_take_the_calibration() {
        let dir = std::env::temp_dir().join(format!("parallax-recon-rec-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        recording(&dir);
        let cams = [cal(0, 0.0), cal(1, 0.2)];
        let (ds, r) = load_recording(&dir, &cams, &RecordingOptions::default()).unwrap();
        assert_eq!((r.framesets, r.framesets_used), (4, 2));
        assert_eq!(r.incomplete_framesets_skipped, 1);
        assert_eq!((r.corrupt_framesets_skipped, r.corrupt_frames), (1, 1));
        let views: Vec<&View> = ds.train.iter().chain(&ds.test).collect();
        assert_eq!(views.len(), 4);
        let b = views
            .iter()
            .find(|v| v.camera_id.as_deref() == Some("b") && v.frameset == Some(3))
            .unwrap();
        // 640 → 32 px: s = 1/20.
        assert!((b.camera.lens.params[0] - 30.0).abs() < 1e-12);
        assert!((b.camera.lens.params[2] - ((319.5 + 0.5) / 20.0 - 0.5)).abs() < 1e-12);
        let centre = b.camera.world_from_cam.translation;
        assert!((centre - DVec3::new(0.2, 0.0, 0.0)).length() < 1e-12);
        assert!(
            (b.rgb_premul.data[0] - 200.0 / 255.0).abs() < 1e-6,
            "raw frame read"
        );
        let bx = ds.scene_box;
        for v in &views {
            let c = v.camera.world_from_cam.translation;
            let far = v.camera.world_from_cam.transform_point3(DVec3::new(
                0.0,
                0.0,
                DEFAULT_DEPTH_RANGE_M[1],
            ));
            for p in [c + DVec3::new(0.0, 0.0, DEFAULT_DEPTH_RANGE_M[0]), far] {
                assert!(Aabb::contains(&bx, p), "{p:?} outside {bx:?}");
            }
        }
        // A range that holds only the incomplete frameset leaves nothing.
        let e = load_recording(
            &dir,
            &cams,
            &RecordingOptions {
                framesets: Some((1, 1)),
                ..Default::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("no usable frameset"), "{e}");
        // A camera the calibration lacks is named.
        let e = load_recording(&dir, &cams[..1], &RecordingOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("`b`"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
