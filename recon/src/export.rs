//! Export of a recording joined with a calibration into other tools' formats (`parallax
//! export`): nerfstudio `transforms.json`, a COLMAP text model, mrcal `.cameramodel`s, OpenCV
//! YAML, Kalibr `camchain.yaml`, each beside the images it names.
//!
//! * Images: one per camera per used frameset, `images/<camera>/<frameset:08>.png` (PNG frames
//!   copied byte for byte, JPEG and raw frames decoded through the calibration's image loader
//!   and written as 8-bit PNG). Framesets with a flagged frame or missing a calibrated camera
//!   are skipped and counted, as [`crate::recording`] does.
//! * A static array: the world frame is the calibration's rig frame, so every frameset has the
//!   same rig pose (identity) and an image's pose is its camera's `cam_from_rig`.
//! * Lenses are the calibrated ones scaled to the recorded frame size
//!   ([`crate::recording::scaled_lens`]).
//! * nerfstudio: its loader (`nerfstudio_dataparser.py`) takes `fl_x`, `fl_y`, `cx`, `cy`, `w`,
//!   `h` and the distortion keys (`k1`, `k2`, `k3`, `p1`, `p2`, `distortion_params`) from the
//!   top level for every frame when present there, and reads a frame's own only when the top
//!   level lacks the key. So when the cameras differ these go per frame only; when every frame
//!   has the same intrinsics they go to the top level. `camera_model` is read from the top level
//!   only (one per file; PINHOLE and OPENCV are both its perspective model, so a mix of the two
//!   is written as OPENCV), and is repeated per frame for readers that look there. OPENCV8
//!   (rational radial) has no nerfstudio equivalent: its nearest polynomial fit is written
//!   ([`fit_polynomial_radial`]) and the report gives the fit's error; other models are refused.
//!   `transform_matrix` is camera-to-world in OpenGL axes (x right, y up, z back).
//! * COLMAP: cameras.txt from the calibration's COLMAP writer (models mapped exactly: PINHOLE,
//!   OPENCV, FULL_OPENCV, OPENCV_FISHEYE; any other lens model is refused, naming the camera),
//!   images.txt with one image per camera per frameset, an empty points3D.txt. Camera ids are
//!   1.. in the order of the camera folder names and image ids 1.. in the order of the image
//!   names; `image_list.txt` lists the names in image id order. `colmap feature_extractor
//!   --image_path images --image_list_path image_list.txt
//!   --ImageReader.single_camera_per_folder 1 --SiftExtraction.num_threads 1` (COLMAP 3.8
//!   numbers images as its extraction threads finish) then gives the database the model's ids, so the
//!   model is a known-pose input for `colmap point_triangulator` (which requires equal ids).
//! * mrcal / OpenCV / Kalibr: the calibration's own writers in `parallax_calib::export`
//!   (`camera-<id>.cameramodel`, `camera-<id>.yaml`, `camchain.yaml`), for the scaled lenses.
//!   mrcal: where a camera's frames are at the calibrated size and
//!   [`ExportOptions::calibration_dir`] is given, its `.cameramodel` is the calibration's own
//!   file, copied byte for byte, so mrcal's `optimization_inputs` (what
//!   `mrcal-show-projection-uncertainty` and `mrcal.projection_uncertainty` need) stay with it;
//!   a scaled lens has no solve behind it at that size and is written without them.
//!   [`ExportedCamera::mrcal_optimization_inputs`] says which.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use parallax_calib::cameramodel::CameraModel;
use parallax_calib::detect::imageio::{self, ImageSource};
use parallax_calib::export::{colmap, kalibr, nerfstudio, opencv};
use parallax_calib::{CalibratedCamera, LensModelKind};
use parallax_capture::record::SessionReader;
use parallax_core::pose::rodrigues_to_quat;
use serde::Serialize;
use serde_json::{json, Map, Value};

use crate::error::{ReconError, Result};
use crate::recording::scaled_lens;

/// nerfstudio and COLMAP put the top-left pixel's centre at (0.5, 0.5); Parallax at (0, 0).
const PIXEL_CENTRE_SHIFT: f64 = 0.5;

/// Export formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    Nerfstudio,
    Colmap,
    Mrcal,
    Opencv,
    Kalibr,
}

/// Options of [`export`].
#[derive(Clone, Debug)]
pub struct ExportOptions {
    pub format: ExportFormat,
    /// Inclusive range of frameset indices; all when `None`.
    pub framesets: Option<(u64, u64)>,
    /// The folder the calibration was read from (`camera-<id>.cameramodel`): mrcal exports copy
    /// its files where the frames are at the calibrated size, keeping mrcal's
    /// `optimization_inputs`. `None`: every model is rewritten from the lens.
    pub calibration_dir: Option<PathBuf>,
}

/// What [`export`] wrote and skipped.
#[derive(Clone, Debug, Serialize)]
pub struct ExportReport {
    pub format: ExportFormat,
    pub session_id: String,
    /// Framesets in the requested range.
    pub framesets: usize,
    pub framesets_exported: usize,
    pub incomplete_framesets_skipped: usize,
    pub corrupt_framesets_skipped: usize,
    pub corrupt_frames: usize,
    /// Framesets a studio gather flagged OUT_OF_SYNC (trigger spread, clock step).
    pub out_of_sync_framesets_skipped: usize,
    pub images: usize,
    /// Images decoded and written as PNG (the rest were PNG files, copied).
    pub images_converted: usize,
    /// Files the export wrote besides the images, relative to the output folder.
    pub files: Vec<String>,
    /// Per camera: the format's lens model and whether it is the calibrated model exactly.
    pub cameras: Vec<ExportedCamera>,
}

/// How one camera was exported.
#[derive(Clone, Debug, Serialize)]
pub struct ExportedCamera {
    /// Recording camera id (image folder name).
    pub camera: String,
    pub calibrated_id: u32,
    pub calibrated_model: String,
    pub format_model: String,
    pub width: u32,
    pub height: u32,
    /// Where the format's model is a nearest fit of the calibrated one (nerfstudio for
    /// OPENCV8: [`fit_polynomial_radial`]): the fit's largest radial error, px; else `None`.
    pub fit_max_error_px: Option<f64>,
    /// mrcal format only: whether the exported `.cameramodel` carries mrcal's
    /// `optimization_inputs` (the calibration's own file, copied); `false` where the frames are
    /// not at the calibrated size, the calibration folder was not given or its file has none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mrcal_optimization_inputs: Option<bool>,
}

/// One exported image.
struct Image {
    /// Index into the camera list.
    cam: usize,
    frameset: u64,
    /// Relative to the output folder.
    name: String,
}

fn ds(path: &Path, m: impl Into<String>) -> ReconError {
    ReconError::dataset(path, m)
}

fn calib_err(e: impl std::fmt::Display) -> ReconError {
    ReconError::Config(e.to_string())
}

/// Exports recording `rec` with calibration `cams` into `out` (created; its content is
/// overwritten where names collide: the CLI checks the folder is empty).
pub fn export(
    rec: &Path,
    cams: &[CalibratedCamera],
    out: &Path,
    opts: &ExportOptions,
) -> Result<ExportReport> {
    let reader = SessionReader::open(rec).map_err(|e| ds(rec, e.to_string()))?;
    let m = reader.manifest();
    // Recording cameras sorted by id string (the image folders' order), with their calibration.
    let rcams: Vec<(String, &CalibratedCamera)> =
        crate::recording::calibrated_cameras(rec, m, cams)?
            .into_iter()
            .collect();
    if let Some((id, _)) = rcams
        .iter()
        .find(|(id, _)| id.is_empty() || id.contains(['/', '\\']) || id.starts_with('.'))
    {
        return Err(ds(rec, format!("camera id `{id}` is not a folder name")));
    }
    let index_of: BTreeMap<&str, usize> = rcams
        .iter()
        .enumerate()
        .map(|(i, (id, _))| (id.as_str(), i))
        .collect();

    let mkdir = |d: &Path| std::fs::create_dir_all(d).map_err(|e| ReconError::io(d, e));
    for (id, _) in &rcams {
        mkdir(&out.join("images").join(id))?;
    }
    let mut report = ExportReport {
        format: opts.format,
        session_id: m.session_id.clone(),
        framesets: 0,
        framesets_exported: 0,
        incomplete_framesets_skipped: 0,
        corrupt_framesets_skipped: 0,
        corrupt_frames: 0,
        out_of_sync_framesets_skipped: 0,
        images: 0,
        images_converted: 0,
        files: Vec::new(),
        cameras: Vec::new(),
    };
    // Frame size per camera (all of a camera's frames must share it: one lens per camera).
    let mut size: Vec<Option<(u32, u32)>> = vec![None; rcams.len()];
    let mut images: Vec<Image> = Vec::new();
    let ids: Vec<&str> = rcams.iter().map(|(id, _)| id.as_str()).collect();
    let (sets, counts) = reader.usable_framesets(opts.framesets, &ids);
    report.framesets = counts.framesets;
    report.framesets_exported = counts.used;
    report.incomplete_framesets_skipped = counts.incomplete_framesets_skipped;
    report.corrupt_framesets_skipped = counts.corrupt_framesets_skipped;
    report.corrupt_frames = counts.corrupt_frames;
    report.out_of_sync_framesets_skipped = counts.out_of_sync_framesets_skipped;
    for (index, rows) in sets {
        for r in rows {
            let Some(&ci) = index_of.get(r.camera.as_str()) else {
                continue;
            };
            let src = ImageSource::of_row(rec, r).map_err(|e| ds(rec, e.to_string()))?;
            let src_path = src.path().to_path_buf();
            let name = format!("images/{}/{index:08}.png", r.camera);
            let dst = out.join(&name);
            let (w, h) = if r.file.ends_with(".png") {
                std::fs::copy(&src_path, &dst).map_err(|e| ReconError::io(&src_path, e))?;
                png_size(&src_path)?
            } else {
                let img = imageio::load(&src).map_err(|e| ds(&src_path, e.to_string()))?;
                imageio::save_png_u8(&dst, img.width, img.height, img.channels, &img.to_u8())
                    .map_err(|e| ds(&dst, e.to_string()))?;
                report.images_converted += 1;
                (img.width, img.height)
            };
            match size[ci] {
                None => size[ci] = Some((w, h)),
                Some(s) if s != (w, h) => {
                    return Err(ds(
                        &src_path,
                        format!(
                            "camera `{}`: frame is {w}x{h}, earlier frames {}x{}",
                            r.camera, s.0, s.1
                        ),
                    ))
                }
                Some(_) => {}
            }
            images.push(Image {
                cam: ci,
                frameset: index,
                name,
            });
        }
    }
    if images.is_empty() {
        return Err(ds(
            rec,
            format!(
                "no usable frameset ({} in range: {} incomplete, {} with flagged frames, {} out of sync)",
                report.framesets,
                report.incomplete_framesets_skipped,
                report.corrupt_framesets_skipped,
                report.out_of_sync_framesets_skipped
            ),
        ));
    }
    report.images = images.len();
    images.sort_by(|a, b| a.name.cmp(&b.name));
    // The calibration at the recorded sizes, `id` = index in `rcams` (COLMAP camera id − 1).
    let mut scaled: Vec<CalibratedCamera> = Vec::with_capacity(rcams.len());
    for (i, (_, cal)) in rcams.iter().enumerate() {
        let (w, h) = size[i].unwrap_or((cal.width, cal.height));
        scaled.push(CalibratedCamera {
            id: i as u32,
            lens: scaled_lens(cal, w, h)?,
            cam_from_rig: cal.cam_from_rig,
            width: w,
            height: h,
        });
    }
    let with_cal_ids = || -> Vec<CalibratedCamera> {
        scaled
            .iter()
            .zip(&rcams)
            .map(|(s, (_, cal))| CalibratedCamera {
                id: cal.id,
                ..s.clone()
            })
            .collect()
    };
    let write = |name: &str, text: &str| -> Result<String> {
        let p = out.join(name);
        std::fs::write(&p, text).map_err(|e| ReconError::io(&p, e))?;
        Ok(name.to_string())
    };
    let mut models: Vec<String> = rcams
        .iter()
        .map(|(_, c)| c.lens.kind.mrcal_name().to_string())
        .collect();
    // mrcal format: per camera, whether its file kept mrcal's optimization_inputs.
    let mut mrcal_inputs: Vec<bool> = Vec::new();
    match opts.format {
        ExportFormat::Nerfstudio => {
            let (v, names) = transforms_json(&scaled, &rcams, &images)?;
            models = names;
            let text = serde_json::to_string_pretty(&v)
                .map_err(|e| ReconError::Config(format!("transforms.json: {e}")))?;
            report.files.push(write("transforms.json", &text)?);
        }
        ExportFormat::Colmap => {
            let (cameras_txt, _) = colmap::to_strings(&scaled).map_err(calib_err)?;
            models = cameras_txt
                .lines()
                .filter(|l| !l.starts_with('#'))
                .filter_map(|l| l.split_whitespace().nth(1).map(str::to_string))
                .collect();
            let mut im = String::from(
                "# Image list with two lines of data per image:\n\
                 #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
                 #   POINTS2D[] as (X, Y, POINT3D_ID)\n",
            );
            im += &format!("# Number of images: {}\n", images.len());
            for (k, img) in images.iter().enumerate() {
                // Rig pose of every frameset: identity (static array, world = rig frame).
                let cam_from_world = scaled[img.cam].cam_from_rig;
                let q = rodrigues_to_quat(cam_from_world.r);
                let t = cam_from_world.t;
                let name = img.name.strip_prefix("images/").unwrap_or(&img.name);
                im += &format!(
                    "{} {:.17e} {:.17e} {:.17e} {:.17e} {:.17e} {:.17e} {:.17e} {} {name}\n\n",
                    k + 1,
                    q.w,
                    q.x,
                    q.y,
                    q.z,
                    t[0],
                    t[1],
                    t[2],
                    img.cam + 1
                );
            }
            mkdir(&out.join("sparse"))?;
            report
                .files
                .push(write("sparse/cameras.txt", &cameras_txt)?);
            report.files.push(write("sparse/images.txt", &im)?);
            let list: String = images
                .iter()
                .map(|img| {
                    format!(
                        "{}\n",
                        img.name.strip_prefix("images/").unwrap_or(&img.name)
                    )
                })
                .collect();
            report.files.push(write("image_list.txt", &list)?);
            report.files.push(write(
                "sparse/points3D.txt",
                "# 3D point list with one line of data per point:\n\
                 #   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n\
                 # Number of points: 0\n",
            )?);
        }
        ExportFormat::Mrcal => {
            for (c, (_, cal)) in with_cal_ids().into_iter().zip(&rcams) {
                let name = format!("camera-{}.cameramodel", c.id);
                let dst = out.join(&name);
                let own = opts
                    .calibration_dir
                    .as_ref()
                    .map(|d| d.join(&name))
                    .filter(|p| (c.width, c.height) == (cal.width, cal.height) && p.is_file());
                let with_inputs = match own {
                    Some(src) => {
                        let text = std::fs::read(&src).map_err(|e| ReconError::io(&src, e))?;
                        std::fs::write(&dst, &text).map_err(|e| ReconError::io(&dst, e))?;
                        String::from_utf8_lossy(&text).contains("'optimization_inputs'")
                    }
                    None => {
                        CameraModel {
                            lens: c.lens.clone(),
                            rt_cam_from_rig: c.cam_from_rig,
                            image_width: c.width,
                            image_height: c.height,
                        }
                        .write(&dst)
                        .map_err(calib_err)?;
                        false
                    }
                };
                mrcal_inputs.push(with_inputs);
                report.files.push(name);
            }
        }
        ExportFormat::Opencv => {
            for c in with_cal_ids() {
                let name = format!("camera-{}.yaml", c.id);
                opencv::write(&out.join(&name), &c).map_err(calib_err)?;
                report.files.push(name);
            }
        }
        ExportFormat::Kalibr => {
            kalibr::write(&out.join("camchain.yaml"), &with_cal_ids()).map_err(calib_err)?;
            report.files.push("camchain.yaml".into());
        }
    }
    let mut mrcal_inputs = mrcal_inputs.into_iter();
    report.cameras = rcams
        .iter()
        .zip(&scaled)
        .zip(models)
        .map(|(((id, cal), s), model)| -> Result<ExportedCamera> {
            Ok(ExportedCamera {
                camera: id.clone(),
                calibrated_id: cal.id,
                calibrated_model: cal.lens.kind.mrcal_name().to_string(),
                format_model: model,
                width: s.width,
                height: s.height,
                fit_max_error_px: (opts.format == ExportFormat::Nerfstudio
                    && s.lens.kind == LensModelKind::OpenCv8)
                    .then(|| fit_polynomial_radial(s).map(|f| f.1))
                    .transpose()?,
                mrcal_optimization_inputs: mrcal_inputs.next(),
            })
        })
        .collect::<Result<_>>()?;
    let p = out.join("export.json");
    let text = serde_json::to_string_pretty(&report)
        .map_err(|e| ReconError::Config(format!("export.json: {e}")))?;
    std::fs::write(&p, text).map_err(|e| ReconError::io(&p, e))?;
    Ok(report)
}

fn png_size(path: &Path) -> Result<(u32, u32)> {
    let f = std::fs::File::open(path).map_err(|e| ReconError::io(path, e))?;
    let r = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .map_err(|e| ReconError::PngDecode {
            path: PathBuf::from(path),
            message: e.to_string(),
        })?;
    let info = r.info();
    Ok((info.width, info.height))
}

/// Samples of the radial fit across the image's field.
const FIT_SAMPLES: usize = 256;

/// nerfstudio's perspective distortion (`camera_utils.radial_and_tangential_undistort`) is
/// polynomial, `1 + k1 r² + k2 r⁴ + k3 r⁶ + k4 r⁸`, with OpenCV's tangential terms; OpenCV8's
/// rational radial factor `(1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)` has no
/// exact equivalent. The nearest fit: least squares of the radial displacement in pixels
/// (`f·r·Δfactor`) over r² uniform up to the image corners' (the field the images hold).
/// Returns the polynomial's k1..k4 and the fit's largest radial error, px.
pub fn fit_polynomial_radial(c: &CalibratedCamera) -> Result<([f64; 4], f64)> {
    let p = &c.lens.params;
    if c.lens.kind != LensModelKind::OpenCv8 || p.len() < 12 {
        return Err(ReconError::Config(format!(
            "camera {}: the polynomial fit is for OPENCV8 lenses",
            c.id
        )));
    }
    let (w, h) = (c.width as f64 - 1.0, c.height as f64 - 1.0);
    let mut r2max: f64 = 0.0;
    for (u, v) in [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)] {
        if let Some(ray) = c.lens.unproject([u, v]) {
            if ray[2] > 0.0 {
                r2max = r2max.max((ray[0] * ray[0] + ray[1] * ray[1]) / (ray[2] * ray[2]));
            }
        }
    }
    if !(r2max.is_finite() && r2max > 0.0) {
        return Err(ReconError::Config(format!(
            "camera {}: the image corners do not unproject: no field to fit the lens over",
            c.id
        )));
    }
    let rational = |r2: f64| {
        (1.0 + r2 * (p[4] + r2 * (p[5] + r2 * p[8])))
            / (1.0 + r2 * (p[9] + r2 * (p[10] + r2 * p[11])))
    };
    let f = p[0].max(p[1]);
    // Unknowns b_i = k_i · r2max^i (scaled for conditioning), rows weighted by f·r.
    let mut ata = glam::DMat4::ZERO;
    let mut atb = glam::DVec4::ZERO;
    let rows: Vec<(glam::DVec4, f64)> = (1..=FIT_SAMPLES)
        .map(|i| {
            let s = i as f64 / FIT_SAMPLES as f64;
            let r2 = s * r2max;
            let wgt = f * r2.sqrt();
            (
                glam::DVec4::new(s, s * s, s * s * s, s * s * s * s) * wgt,
                (rational(r2) - 1.0) * wgt,
            )
        })
        .collect();
    for (a, b) in &rows {
        ata += glam::DMat4::from_cols(*a * a.x, *a * a.y, *a * a.z, *a * a.w);
        atb += *a * *b;
    }
    if ata.determinant().abs() < f64::MIN_POSITIVE {
        return Err(ReconError::Config(format!(
            "camera {}: singular radial fit",
            c.id
        )));
    }
    let b = ata.inverse() * atb;
    let k = [
        b.x / r2max,
        b.y / (r2max * r2max),
        b.z / (r2max * r2max * r2max),
        b.w / (r2max * r2max * r2max * r2max),
    ];
    let max_err = rows
        .iter()
        .map(|(a, y)| (a.dot(b) - y).abs())
        .fold(0.0, f64::max);
    Ok((k, max_err))
}

/// nerfstudio's keys for one camera: intrinsics (its pixel convention) and distortion.
fn nerfstudio_intrinsics(c: &CalibratedCamera) -> Result<(&'static str, Map<String, Value>)> {
    let p = &c.lens.params;
    let d = |i: usize| p.get(i).copied().unwrap_or(0.0);
    let (model, k) = match c.lens.kind {
        LensModelKind::Pinhole => ("OPENCV", [0.0; 6]),
        LensModelKind::OpenCv4 | LensModelKind::OpenCv5 => {
            ("OPENCV", [d(4), d(5), d(8), 0.0, d(6), d(7)])
        }
        LensModelKind::Kb4 => ("OPENCV_FISHEYE", [d(4), d(5), d(6), d(7), 0.0, 0.0]),
        LensModelKind::OpenCv8 => {
            let (a, _) = fit_polynomial_radial(c)?;
            ("OPENCV", [a[0], a[1], a[2], a[3], d(6), d(7)])
        }
        k => {
            return Err(ReconError::Config(format!(
                "nerfstudio: camera {}: lens model {} has no nerfstudio equivalent \
                 (PINHOLE, OPENCV4/5, KB4)",
                c.id,
                k.mrcal_name()
            )))
        }
    };
    let mut m = Map::new();
    for (key, v) in [
        ("fl_x", p[0]),
        ("fl_y", p[1]),
        ("cx", p[2] + PIXEL_CENTRE_SHIFT),
        ("cy", p[3] + PIXEL_CENTRE_SHIFT),
    ] {
        m.insert(key.into(), json!(v));
    }
    m.insert("w".into(), json!(c.width));
    m.insert("h".into(), json!(c.height));
    for (key, v) in ["k1", "k2", "k3", "k4", "p1", "p2"].iter().zip(k) {
        m.insert((*key).into(), json!(v));
    }
    Ok((model, m))
}

fn transforms_json(
    scaled: &[CalibratedCamera],
    rcams: &[(String, &CalibratedCamera)],
    images: &[Image],
) -> Result<(Value, Vec<String>)> {
    let per_cam: Vec<(&'static str, Map<String, Value>)> = scaled
        .iter()
        .map(nerfstudio_intrinsics)
        .collect::<Result<_>>()?;
    let model = per_cam[0].0;
    if let Some((i, _)) = per_cam.iter().enumerate().find(|(_, (m, _))| *m != model) {
        return Err(ReconError::Config(format!(
            "nerfstudio: one camera_model per file, but camera `{}` is {} and camera `{}` {}",
            rcams[0].0, per_cam[0].0, rcams[i].0, per_cam[i].0
        )));
    }
    let all_same = per_cam.iter().all(|(_, m)| *m == per_cam[0].1);
    let mut top = Map::new();
    top.insert("camera_model".into(), json!(model));
    if all_same {
        top.extend(per_cam[0].1.clone());
    }
    let frames: Vec<Value> = images
        .iter()
        .map(|img| {
            let mut f = Map::new();
            f.insert("file_path".into(), json!(img.name));
            f.insert(
                "transform_matrix".into(),
                json!(nerfstudio::c2w_opengl(&scaled[img.cam].cam_from_rig)),
            );
            if !all_same {
                f.extend(per_cam[img.cam].1.clone());
            }
            f.insert("camera_model".into(), json!(model));
            f.insert("parallax_camera_id".into(), json!(rcams[img.cam].0));
            f.insert("parallax_calibrated_id".into(), json!(rcams[img.cam].1.id));
            f.insert("parallax_frameset".into(), json!(img.frameset));
            Value::Object(f)
        })
        .collect();
    top.insert("frames".into(), Value::Array(frames));
    Ok((
        Value::Object(top),
        per_cam.iter().map(|(m, _)| m.to_string()).collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use parallax_calib::Lens;
    use parallax_core::Rt;

    /// An exactly representable lens through the 4×4 normal equations (which square the
    /// quartic basis' condition number): 1e-6 px, far below any pixel effect.
    const EXACT_FIT_TOL_PX: f64 = 1e-6;

    /// The fit reproduces an OPENCV8 lens through nerfstudio's polynomial model within the
    /// error it reports, checked by projecting points independently of the fit's samples; a
    /// lens whose rational terms are zero is fitted exactly.
    #[test]
    fn opencv8_polynomial_fit_is_within_its_reported_error() {
        for (dist, exact) in [
            (
                [-0.28, 0.09, 0.001, -0.0005, 0.01, 0.02, -0.03, 0.004],
                false,
            ),
            ([-0.2, 0.05, 0.001, -0.0005, 0.01, 0.0, 0.0, 0.0], true),
        ] {
            let mut p = vec![530.0, 531.0, 319.5, 239.5];
            p.extend(dist);
            let cam = CalibratedCamera {
                id: 0,
                lens: Lens::new(LensModelKind::OpenCv8, p.clone()).unwrap(),
                cam_from_rig: Rt::IDENTITY,
                width: 640,
                height: 480,
            };
            let (k, max_err) = fit_polynomial_radial(&cam).unwrap();
            if exact {
                assert!(max_err < EXACT_FIT_TOL_PX, "max error {max_err}");
                assert!(
                    (k[0] - p[4]).abs() < 1e-6 && (k[2] - p[8]).abs() < 1e-6,
                    "{k:?}"
                );
            }
            // nerfstudio's model: polynomial radial + OpenCV tangential.
            let ns = |x: f64, y: f64| {
                let r2 = x * x + y * y;
                let d = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * (k[2] + r2 * k[3])));
                let (p1, p2) = (p[6], p[7]);
                let xd = x * d + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                let yd = y * d + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
                [p[0] * xd + p[2], p[1] * yd + p[3]]
            };
            let mut worst: f64 = 0.0;
            for (u, v) in [
                (0.0, 0.0),
                (639.0, 479.0),
                (100.0, 300.0),
                (320.0, 10.0),
                (600.0, 240.0),
            ] {
                let ray = cam.lens.unproject([u, v]).unwrap();
                let (x, y) = (ray[0] / ray[2], ray[1] / ray[2]);
                let q = ns(x, y);
                worst = worst.max(((q[0] - u).powi(2) + (q[1] - v).powi(2)).sqrt());
            }
            eprintln!("OPENCV8 → nerfstudio OPENCV fit: reported max {max_err:.3e} px, checked {worst:.3e} px");
            // Radial error bound, plus the unprojection's own round-off.
            assert!(
                worst <= max_err + 1e-6,
                "worst {worst} px, reported {max_err} px"
            );
        }
    }
}
