//! `parallax ingest` on fixtures written from a synthetic capture with known values: Record3D
//! folder export, Record3D `.r3d`, Stray Scanner. Round-trips depth, confidence, poses,
//! intrinsics and timestamps, checks that depth + pose + intrinsics agree geometrically, and
//! that bad input fails naming the file and frame while keeping the frames before it.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};
use parallax::ingest::{ingest, Format, IngestError, RgbStatus};
use parallax_core::pose::rodrigues_to_quat;
use parallax_sim::phone_export::{
    encode_jpeg, write_r3d, write_record3d_export, write_stray, PhoneCapture, PhoneCaptureOptions,
};

/// Poses go through f64 JSON/CSV text and one quaternion product: ~1e-15; margin for the
/// f64 → text → f64 round trip of Display.
const POSE_TOL: f64 = 1e-9;
/// Intrinsics: same path as poses.
const K_TOL_PX: f64 = 1e-9;
/// JPEG at quality 95 on smooth gradients: measured mean |error| 0.57–0.58 levels, max 3;
/// ~2.5x margin on the mean, 4x on the max (ringing at block edges varies with the encoder).
const RGB_MEAN_TOL: f64 = 1.5;
const RGB_MAX_TOL: u8 = 12;
/// Back-projected depth must land on the synthetic plane: f32 depth (a few ulps at 3 m) …
const PLANE_TOL_F32_M: f64 = 1e-4;
/// … and millimetre-quantised depth (Stray): 0.5 mm along z, scaled by the ray's slant.
const PLANE_TOL_MM_M: f64 = 1.5e-3;
/// Timestamps: f64 seconds → ns rounding.
const TIME_TOL_NS: i64 = 1;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-ingest-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let _ = std::fs::remove_file(&d);
    d
}

fn capture() -> PhoneCapture {
    PhoneCapture::synthetic(&PhoneCaptureOptions::default())
}

struct Row {
    frameset: u64,
    camera: String,
    device_ns: i64,
    width: u32,
    height: u32,
    pixel_format: String,
    file: String,
}

fn frames_csv(session: &Path) -> Vec<Row> {
    let text = std::fs::read_to_string(session.join("frames.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(parallax::ingest::FRAMES_HEADER));
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 14, "{l}");
            Row {
                frameset: f[0].parse().unwrap(),
                camera: f[1].to_string(),
                device_ns: f[4].parse().unwrap(),
                width: f[10].parse().unwrap(),
                height: f[11].parse().unwrap(),
                pixel_format: f[12].to_string(),
                file: f[13].to_string(),
            }
        })
        .collect()
}

/// `poses.csv` as `(frameset, device_ns, world_from_cam rotation, translation)`.
fn poses_csv(session: &Path) -> Vec<(u64, i64, DQuat, DVec3)> {
    let text = std::fs::read_to_string(session.join("poses.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(parallax::ingest::POSES_HEADER));
    lines
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|v| v.parse().unwrap()).collect();
            (
                f[0] as u64,
                f[1] as i64,
                DQuat::from_xyzw(f[3], f[4], f[5], f[2]),
                DVec3::new(f[6], f[7], f[8]),
            )
        })
        .collect()
}

fn intrinsics(session: &Path, camera: &str) -> Option<([f64; 4], (u32, u32), bool)> {
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(session.join("intrinsics.json")).unwrap()).unwrap();
    let c = v["cameras"].get(camera)?;
    let k: Vec<f64> = c["intrinsics"]
        .as_array()?
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Some((
        [k[0], k[1], k[2], k[3]],
        (c["width"].as_u64()? as u32, c["height"].as_u64()? as u32),
        c["has_frames"].as_bool()?,
    ))
}

fn read_png(path: &Path) -> (u32, u32, png::ColorType, png::BitDepth, Vec<u8>) {
    let dec = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (
        info.width,
        info.height,
        info.color_type,
        info.bit_depth,
        buf,
    )
}

fn read_raw_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn assert_k(name: &str, got: [f64; 4], want: [f64; 4]) {
    for (g, w) in got.iter().zip(want) {
        assert!(
            (g - w).abs() <= K_TOL_PX,
            "{name}: ours={got:?} truth={want:?} tol={K_TOL_PX:e}"
        );
    }
}

fn assert_poses(cap: &PhoneCapture, session: &Path) {
    let poses = poses_csv(session);
    assert_eq!(poses.len(), cap.frames.len());
    for (i, (fs, _, q, t)) in poses.iter().enumerate() {
        assert_eq!(*fs, i as u64);
        let want_q = rodrigues_to_quat(cap.frames[i].world_from_cam.r);
        let want_t = DVec3::from(cap.frames[i].world_from_cam.t);
        // q and -q are the same rotation.
        let dq = (*q - want_q).length().min((*q + want_q).length());
        let dt = (*t - want_t).length();
        assert!(
            dq <= POSE_TOL && dt <= POSE_TOL,
            "frame {i}: q ours={q} truth={want_q} |dq|={dq:e}; t ours={t} truth={want_t} |dt|={dt:e}; tol={POSE_TOL:e}"
        );
    }
}

/// Back-projects every depth pixel through the ingested intrinsics and pose: all must land on
/// the capture's plane. Catches a wrong pose convention, intrinsics scaling or depth layout.
fn assert_depth_on_plane(
    cap: &PhoneCapture,
    session: &Path,
    depth_of: &dyn Fn(&Path) -> Vec<f64>,
    tol: f64,
) {
    let (k, (w, h), _) = intrinsics(session, "depth").unwrap();
    let poses = poses_csv(session);
    let (n, d) = cap.plane.map(|(n, d)| (DVec3::from(n), d)).unwrap();
    let rows = frames_csv(session);
    let mut worst = 0.0f64;
    for row in rows.iter().filter(|r| r.camera == "depth") {
        let z = depth_of(&session.join(&row.file));
        assert_eq!(z.len(), (w * h) as usize);
        let (_, _, q, t) = *poses
            .iter()
            .find(|p| p.0 == row.frameset)
            .expect("a pose per frameset");
        for y in 0..h {
            for x in 0..w {
                let zz = z[(y * w + x) as usize];
                let p_in_cam = DVec3::new(
                    (x as f64 - k[2]) / k[0] * zz,
                    (y as f64 - k[3]) / k[1] * zz,
                    zz,
                );
                let p_in_world = q * p_in_cam + t;
                worst = worst.max((n.dot(p_in_world) - d).abs());
            }
        }
    }
    assert!(
        worst <= tol,
        "depth off the plane by {worst:e} m, tol={tol:e}"
    );
}

fn assert_rgb_close(cap: &PhoneCapture, session: &Path) {
    let rows = frames_csv(session);
    let rgb_rows: Vec<&Row> = rows.iter().filter(|r| r.camera == "rgb").collect();
    assert_eq!(rgb_rows.len(), cap.frames.len());
    for r in rgb_rows {
        let (w, h, ct, bd, data) = read_png(&session.join(&r.file));
        assert_eq!(
            (w, h, ct, bd),
            (
                cap.rgb_width,
                cap.rgb_height,
                png::ColorType::Rgb,
                png::BitDepth::Eight
            )
        );
        let truth = &cap.frames[r.frameset as usize].rgb.data;
        let mut sum = 0.0;
        let mut max = 0u8;
        for (a, b) in data.iter().zip(truth) {
            let d = a.abs_diff(*b);
            sum += d as f64;
            max = max.max(d);
        }
        let mean = sum / truth.len() as f64;
        assert!(
            mean <= RGB_MEAN_TOL && max <= RGB_MAX_TOL,
            "frame {}: RGB mean |err|={mean} (tol {RGB_MEAN_TOL}) max={max} (tol {RGB_MAX_TOL})",
            r.frameset
        );
    }
}

fn manifest(session: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(session.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn record3d_export_round_trip() {
    let cap = capture();
    let input = tmp("r3dexport-in");
    let out = tmp("r3dexport-out");
    write_record3d_export(&cap, &input).unwrap();
    let report = ingest(Format::Record3d, &input, &out).unwrap();
    assert_eq!(report.frames_ingested, cap.frames.len() as u64);
    assert_eq!(report.rgb, RgbStatus::Ingested);
    assert!(!report.confidence);

    let (k_rgb, size, has) = intrinsics(&out, "rgb").unwrap();
    assert_k("rgb", k_rgb, cap.k_rgb);
    assert_eq!((size, has), ((cap.rgb_width, cap.rgb_height), true));
    let (k_depth, dsize, _) = intrinsics(&out, "depth").unwrap();
    assert_k("depth", k_depth, cap.k_depth());
    assert_eq!(dsize, (cap.depth_width, cap.depth_height));
    assert_poses(&cap, &out);

    let rows = frames_csv(&out);
    assert_eq!(rows.len(), 2 * cap.frames.len());
    for r in rows.iter().filter(|r| r.camera == "depth") {
        assert_eq!(r.pixel_format, "DEPTH_F32_M");
        assert_eq!((r.width, r.height), (cap.depth_width, cap.depth_height));
        let depth = read_raw_f32(&out.join(&r.file));
        assert_eq!(
            depth, cap.frames[r.frameset as usize].depth_m.data,
            "frame {}",
            r.frameset
        );
        // No per-frame timestamps in a folder export: index / fps.
        let want = parallax_core::time::secs_to_ns(r.frameset as f64 / cap.fps);
        assert!(
            (r.device_ns - want).abs() <= TIME_TOL_NS,
            "{} vs {want}",
            r.device_ns
        );
    }
    assert_rgb_close(&cap, &out);
    assert_depth_on_plane(
        &cap,
        &out,
        &|p| read_raw_f32(p).into_iter().map(f64::from).collect(),
        PLANE_TOL_F32_M,
    );
    let m = manifest(&out);
    assert_eq!(m["state"], "stopped");
    assert_eq!(m["counts"]["framesets_written"], cap.frames.len() as u64);
    // Written by the recorder's session writer: the session tools read it like a recording.
    let check = parallax::record::check_session(&out, false).unwrap();
    assert!(check.is_clean(), "{check:?}");
    assert_eq!(check.rows_ok, rows.len() as u64);
}

#[test]
fn r3d_round_trip_with_confidence_and_timestamps() {
    let cap = capture();
    let input = tmp("r3d-in.r3d");
    let out = tmp("r3d-out");
    write_r3d(&cap, &input).unwrap();
    let report = ingest(Format::R3d, &input, &out).unwrap();
    assert_eq!(report.frames_ingested, cap.frames.len() as u64);
    assert!(report.confidence);
    assert_poses(&cap, &out);
    assert_k("depth", intrinsics(&out, "depth").unwrap().0, cap.k_depth());
    let rows = frames_csv(&out);
    assert_eq!(rows.len(), 3 * cap.frames.len());
    for r in &rows {
        let f = &cap.frames[r.frameset as usize];
        let want_ns = parallax_core::time::secs_to_ns(f.timestamp_s);
        assert!(
            (r.device_ns - want_ns).abs() <= TIME_TOL_NS,
            "{}: {} vs {want_ns}",
            r.file,
            r.device_ns
        );
        match r.camera.as_str() {
            "depth" => assert_eq!(read_raw_f32(&out.join(&r.file)), f.depth_m.data),
            "confidence" => {
                let (w, h, ct, bd, data) = read_png(&out.join(&r.file));
                assert_eq!(
                    (w, h, ct, bd),
                    (
                        cap.depth_width,
                        cap.depth_height,
                        png::ColorType::Grayscale,
                        png::BitDepth::Eight
                    )
                );
                assert_eq!(data, f.confidence.data, "confidence frame {}", r.frameset);
            }
            "rgb" => {}
            other => panic!("unexpected camera {other}"),
        }
    }
    assert_rgb_close(&cap, &out);
    assert_depth_on_plane(
        &cap,
        &out,
        &|p| read_raw_f32(p).into_iter().map(f64::from).collect(),
        PLANE_TOL_F32_M,
    );
}

fn read_png_u16_m(p: &Path) -> Vec<f64> {
    let (_, _, ct, bd, data) = read_png(p);
    assert_eq!(
        (ct, bd),
        (png::ColorType::Grayscale, png::BitDepth::Sixteen)
    );
    data.chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]) as f64 / 1000.0)
        .collect()
}

#[test]
fn stray_round_trip_reports_rgb_unavailable() {
    let cap = capture();
    let input = tmp("stray-in");
    let out = tmp("stray-out");
    write_stray(&cap, &input).unwrap();
    let report = ingest(Format::Stray, &input, &out).unwrap();
    assert_eq!(report.frames_ingested, cap.frames.len() as u64);
    match &report.rgb {
        RgbStatus::Unavailable { reason } => {
            assert!(
                reason.contains("rgb.mp4") && reason.contains("no video decoder"),
                "{reason}"
            )
        }
        RgbStatus::Ingested => panic!("Stray RGB cannot be decoded in this build"),
    }
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    // The RGB size comes from the MP4 header; the intrinsics are still recorded for it.
    let (k_rgb, size, has) = intrinsics(&out, "rgb").unwrap();
    assert_k("rgb", k_rgb, cap.k_rgb);
    assert_eq!((size, has), ((cap.rgb_width, cap.rgb_height), false));
    assert_k("depth", intrinsics(&out, "depth").unwrap().0, cap.k_depth());
    assert_poses(&cap, &out);
    let rows = frames_csv(&out);
    assert!(rows.iter().all(|r| r.camera != "rgb"));
    assert_eq!(rows.len(), 2 * cap.frames.len());
    for r in rows.iter().filter(|r| r.camera == "depth") {
        assert_eq!(r.pixel_format, "DEPTH16_MM");
        let f = &cap.frames[r.frameset as usize];
        let got = read_png_u16_m(&out.join(&r.file));
        for (g, t) in got.iter().zip(&f.depth_m.data) {
            let want = (*t as f64 * 1000.0).round() / 1000.0;
            assert!((g - want).abs() < 1e-9, "depth {g} m vs {want} m");
        }
        let want_ns = parallax_core::time::secs_to_ns(f.timestamp_s);
        assert!((r.device_ns - want_ns).abs() <= TIME_TOL_NS);
    }
    assert_depth_on_plane(&cap, &out, &read_png_u16_m, PLANE_TOL_MM_M);
    let ing: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("ingest.json")).unwrap()).unwrap();
    assert_eq!(ing["rgb"]["status"], "unavailable");
}

#[test]
fn missing_metadata_names_the_file() {
    let cap = capture();
    let input = tmp("nometa-in");
    write_record3d_export(&cap, &input).unwrap();
    std::fs::remove_file(input.join("metadata.json")).unwrap();
    let err = ingest(Format::Record3d, &input, &tmp("nometa-out")).unwrap_err();
    match &err {
        IngestError::Missing { path, .. } => assert!(path.ends_with("metadata.json"), "{err}"),
        other => panic!("want Missing, got {other}"),
    }

    let r3d = tmp("nometa.r3d");
    write_r3d(&cap, &r3d).unwrap();
    rewrite_zip(
        &r3d,
        |name, _| if name == "metadata" { None } else { Some(None) },
    );
    let err = ingest(Format::R3d, &r3d, &tmp("nometa-r3d-out")).unwrap_err();
    assert!(
        matches!(&err, IngestError::Missing { path, .. } if path.ends_with(".r3d:metadata")),
        "{err}"
    );
}

/// Copies a zip in place; `edit(name, bytes)` returns `None` to drop the entry, `Some(None)` to
/// keep it and `Some(Some(b))` to replace its contents.
fn rewrite_zip(path: &Path, edit: impl Fn(&str, &[u8]) -> Option<Option<Vec<u8>>>) {
    let mut src = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut entries = Vec::new();
    for i in 0..src.len() {
        let mut f = src.by_index(i).unwrap();
        let mut b = Vec::new();
        f.read_to_end(&mut b).unwrap();
        entries.push((f.name().to_string(), b));
    }
    let mut dst = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    for (name, bytes) in entries {
        let bytes = match edit(&name, &bytes) {
            None => continue,
            Some(None) => bytes,
            Some(Some(b)) => b,
        };
        dst.start_file(name, zip::write::SimpleFileOptions::default())
            .unwrap();
        dst.write_all(&bytes).unwrap();
    }
    dst.finish().unwrap();
}

#[test]
fn truncated_r3d_depth_stops_and_keeps_earlier_frames() {
    let cap = capture();
    let r3d = tmp("trunc.r3d");
    let out = tmp("trunc-out");
    write_r3d(&cap, &r3d).unwrap();
    rewrite_zip(&r3d, |name, b| {
        Some((name == "rgbd/2.depth").then(|| b[..b.len() / 2].to_vec()))
    });
    let err = ingest(Format::R3d, &r3d, &out).unwrap_err();
    match &err {
        IngestError::Frame {
            path, frame, kept, ..
        } => {
            assert!(path.ends_with(".r3d:rgbd/2.depth"), "{err}");
            assert_eq!((*frame, *kept), (2, 2), "{err}");
        }
        other => panic!("want Frame, got {other}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("frame 2") && msg.contains("rgbd/2.depth"),
        "{msg}"
    );
    // Frames 0 and 1 are complete on disk and listed; the manifest says why it stopped.
    let rows = frames_csv(&out);
    assert_eq!(rows.len(), 2 * 3);
    assert!(rows
        .iter()
        .all(|r| r.frameset < 2 && out.join(&r.file).is_file()));
    assert_eq!(poses_csv(&out).len(), 2);
    let m = manifest(&out);
    assert_eq!(m["state"], "failed");
    assert!(m["stop_reason"].as_str().unwrap().contains("rgbd/2.depth"));
}

#[test]
fn wrong_depth_size_in_r3d_is_a_frame_error() {
    let cap = capture();
    let r3d = tmp("size.r3d");
    write_r3d(&cap, &r3d).unwrap();
    // A depth blob that decodes fine but holds one row too few.
    let short = parallax_sim::phone_export::lzfse_encode(&vec![
        0u8;
        4 * (cap.depth_width * (cap.depth_height - 1))
            as usize
    ])
    .unwrap();
    rewrite_zip(&r3d, |name, _| {
        Some((name == "rgbd/1.depth").then(|| short.clone()))
    });
    let err = ingest(Format::R3d, &r3d, &tmp("size-out")).unwrap_err();
    assert!(
        matches!(&err, IngestError::Frame { frame: 1, kept: 1, what, .. } if what.contains("want 32x24")),
        "{err}"
    );
}

#[test]
fn mismatched_rgb_size_in_export_names_the_image() {
    let cap = capture();
    let input = tmp("mismatch-in");
    let out = tmp("mismatch-out");
    write_record3d_export(&cap, &input).unwrap();
    let small = parallax_core::image::ImageU8::filled(16, 12, 3, 128);
    std::fs::write(input.join("rgb/3.jpg"), encode_jpeg(&small).unwrap()).unwrap();
    let err = ingest(Format::Record3d, &input, &out).unwrap_err();
    match &err {
        IngestError::Frame {
            path,
            frame: 3,
            kept: 3,
            what,
        } => {
            assert!(path.ends_with("rgb/3.jpg"), "{err}");
            assert!(what.contains("16x12") && what.contains("64x48"), "{err}");
        }
        other => panic!("want Frame at 3, got {other}"),
    }
    assert_eq!(frames_csv(&out).len(), 2 * 3);
}

#[test]
fn stray_truncated_and_missing_depth() {
    let cap = capture();
    let input = tmp("stray-bad-in");
    write_stray(&cap, &input).unwrap();
    let p = input.join("depth/000001.png");
    let b = std::fs::read(&p).unwrap();
    std::fs::write(&p, &b[..b.len() / 2]).unwrap();
    let out = tmp("stray-bad-out");
    let err = ingest(Format::Stray, &input, &out).unwrap_err();
    assert!(
        matches!(&err, IngestError::Frame { path, frame: 1, kept: 1, .. } if path.ends_with("depth/000001.png")),
        "{err}"
    );
    assert_eq!(frames_csv(&out).len(), 2);

    // A depth file that is absent is a gap (skipped and reported), not damage.
    std::fs::remove_file(&p).unwrap();
    let out2 = tmp("stray-bad-out2");
    let r = ingest(Format::Stray, &input, &out2).unwrap();
    assert_eq!((r.frames_ingested, r.gaps.clone()), (3, vec![1]), "{r:?}");
}

/// Real Record3D exports have gaps (frames whose files are absent): the rest is ingested under
/// their own frame numbers and the gaps are reported; nerfstudio reads the frames that exist.
#[test]
fn record3d_export_with_missing_frames_ingests_the_rest() {
    let cap = capture();
    let input = tmp("r3dgaps-in");
    write_record3d_export(&cap, &input).unwrap();
    // Frame 0 loses both files (the first frame ingested is then frame 1), frame 2 its depth.
    std::fs::remove_file(input.join("rgb/0.jpg")).unwrap();
    std::fs::remove_file(input.join("depth/0.exr")).unwrap();
    std::fs::remove_file(input.join("depth/2.exr")).unwrap();
    let out = tmp("r3dgaps-out");
    let report = ingest(Format::Record3d, &input, &out).unwrap();
    let n = cap.frames.len() as u64;
    assert_eq!(report.frames_ingested, n - 2);
    assert_eq!(report.gaps, vec![0, 2]);
    assert!(
        report.warnings.iter().any(|w| w.contains("gaps: 0, 2")),
        "{:?}",
        report.warnings
    );
    let sets: std::collections::BTreeSet<u64> =
        frames_csv(&out).iter().map(|r| r.frameset).collect();
    assert_eq!(sets, (0..n).filter(|i| *i != 0 && *i != 2).collect());
    assert_eq!(poses_csv(&out).len() as u64, n - 2);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("ingest.json")).unwrap()).unwrap();
    assert_eq!(v["gaps"], serde_json::json!([0, 2]));
    assert_eq!(manifest(&out)["state"], "stopped");
    // The depth that is there still lands on the plane, frame by frame.
    assert_depth_on_plane(
        &cap,
        &out,
        &|p| read_raw_f32(p).into_iter().map(f64::from).collect(),
        PLANE_TOL_F32_M,
    );
    // Every file gone: refused, naming the source.
    for i in 0..n {
        let _ = std::fs::remove_file(input.join(format!("rgb/{i}.jpg")));
    }
    let err = ingest(Format::Record3d, &input, &tmp("r3dgaps-out2")).unwrap_err();
    assert!(err.to_string().contains("every one is missing"), "{err}");
}

/// Older `.r3d` files have no `dw`/`dh` in their metadata: the depth size comes from the data.
#[test]
fn r3d_without_depth_size_infers_it_from_the_data() {
    let cap = capture();
    let r3d = tmp("nodwdh.r3d");
    write_r3d(&cap, &r3d).unwrap();
    rewrite_zip(&r3d, |name, b| {
        Some((name == "metadata").then(|| {
            let mut m: serde_json::Value = serde_json::from_slice(b).unwrap();
            let o = m.as_object_mut().unwrap();
            assert!(o.remove("dw").is_some() && o.remove("dh").is_some());
            serde_json::to_vec(&m).unwrap()
        }))
    });
    let out = tmp("nodwdh-out");
    let report = ingest(Format::R3d, &r3d, &out).unwrap();
    assert_eq!(report.frames_ingested, cap.frames.len() as u64);
    assert_eq!(report.depth_size, Some((cap.depth_width, cap.depth_height)));
    assert!(
        report.warnings.iter().any(|w| w.contains("inferred")),
        "{:?}",
        report.warnings
    );
    let (_, dsize, _) = intrinsics(&out, "depth").unwrap();
    assert_eq!(dsize, (cap.depth_width, cap.depth_height));
}

#[test]
fn refuses_a_non_empty_output_folder() {
    let cap = capture();
    let input = tmp("exists-in");
    write_stray(&cap, &input).unwrap();
    let out = tmp("exists-out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"do not overwrite").unwrap();
    let err = ingest(Format::Stray, &input, &out).unwrap_err();
    assert!(matches!(err, IngestError::OutputExists { .. }), "{err}");
    assert_eq!(
        std::fs::read(out.join("keep.txt")).unwrap(),
        b"do not overwrite"
    );
}

#[test]
fn cli_ingest_prints_what_it_did() {
    let cap = capture();
    let input = tmp("cli-in");
    let out = tmp("cli-out");
    write_stray(&cap, &input).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["ingest", "--format", "stray", "--input"])
        .arg(&input)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("4 of 4 frames"), "{stdout}");
    assert!(stdout.contains("rgb unavailable"), "{stdout}");
    // Bad input: non-zero exit and the file in the message.
    std::fs::remove_file(input.join("odometry.csv")).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_parallax"))
        .args(["ingest", "--format", "stray", "--input"])
        .arg(&input)
        .arg("--out")
        .arg(tmp("cli-out2"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("odometry.csv"));
}

// ---- Issue 13: hostile input -------------------------------------------------------------

/// A grey PNG whose header declares `w` × `h` pixels and whose data is 4 KB of zero rows (a
/// real zlib stream): a decoder that trusts the header allocates all of it.
pub fn png_declaring(w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().unwrap();
        let data = vec![0u8; 4096];
        // zlib, one stored block: header, block header, data, Adler-32 of zeros.
        let n = data.len() as u16;
        let mut z = vec![0x78, 0x01, 0x01];
        z.extend_from_slice(&n.to_le_bytes());
        z.extend_from_slice(&(!n).to_le_bytes());
        z.extend_from_slice(&data);
        let adler: u32 = (u32::from(n) % 65521) << 16 | 1;
        z.extend_from_slice(&adler.to_be_bytes());
        wr.write_chunk(png::chunk::IDAT, &z).unwrap();
    }
    out
}

/// Case 7: `nan` / `inf` in Stray's CSVs are refused, naming the file and line, and no output
/// with null intrinsics or NaN poses is written.
#[test]
fn stray_refuses_nan_and_inf_in_csvs() {
    let cap = capture();
    for (file, bad) in [("odometry.csv", "nan"), ("camera_matrix.csv", "inf")] {
        let input = tmp(&format!("stray-nan-{bad}"));
        write_stray(&cap, &input).unwrap();
        let p = input.join(file);
        let text = std::fs::read_to_string(&p).unwrap();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        // The second line: the first pose row, or the matrix's second row.
        let mut fields: Vec<String> = lines[1].split(',').map(String::from).collect();
        let k = fields.len() - 2;
        fields[k] = bad.into();
        lines[1] = fields.join(",");
        std::fs::write(&p, lines.join("\n") + "\n").unwrap();
        let out = tmp(&format!("stray-nan-{bad}-out"));
        let err = ingest(Format::Stray, &input, &out).unwrap_err().to_string();
        assert!(
            err.contains(file) && err.contains("finite"),
            "{file} with {bad}: {err}"
        );
        if let Ok(t) = std::fs::read_to_string(out.join("intrinsics.json")) {
            assert!(!t.contains("null"), "{t}");
        }
    }
}

/// Case 3: a zip entry inflating 1000:1 (a bomb) is refused from its declared sizes, before it
/// is read; the ingest fails naming the entry.
#[test]
fn r3d_zip_bomb_is_refused() {
    let cap = capture();
    let r3d = tmp("bomb.r3d");
    write_r3d(&cap, &r3d).unwrap();
    // 64 MB of zeros deflate to ~64 KB.
    rewrite_zip(&r3d, |name, _| {
        Some((name == "rgbd/0.depth").then(|| vec![0u8; 64 << 20]))
    });
    assert!(std::fs::metadata(&r3d).unwrap().len() < 10 << 20);
    let err = ingest(Format::R3d, &r3d, &tmp("bomb-out"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("rgbd/0.depth") && err.contains("ratio"),
        "{err}"
    );
}

/// Case 2 (ingest): a JPEG/PNG header declaring more pixels than the budget is refused
/// before decoding.
#[test]
fn stray_png_declaring_20000_squared_is_refused() {
    let cap = capture();
    let input = tmp("stray-bomb");
    write_stray(&cap, &input).unwrap();
    std::fs::write(input.join("depth/000000.png"), png_declaring(20000, 20000)).unwrap();
    let err = ingest(Format::Stray, &input, &tmp("stray-bomb-out"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("000000.png") && err.contains("pixel budget"),
        "{err}"
    );
}

/// Case 8: a FIFO given as a frame file is refused at once instead of hanging the reader.
#[test]
fn fifo_as_a_frame_is_refused() {
    let cap = capture();
    let input = tmp("stray-fifo");
    write_stray(&cap, &input).unwrap();
    let p = input.join("depth/000000.png");
    std::fs::remove_file(&p).unwrap();
    let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let err = ingest(Format::Stray, &input, &tmp("stray-fifo-out"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("000000.png") && err.contains("FIFO"), "{err}");
}
