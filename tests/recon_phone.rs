//! An RGB-D phone capture (Record3D .r3d written from the synthetic capture with known values)
//! → `parallax ingest` → the reconstruction dataset `parallax recon --dataset SESSION` trains
//! on: intrinsics, poses, confidence-filtered depth and RGB must arrive intact, and every
//! valid depth pixel, back-projected through the dataset's own camera rays, must land on the
//! capture's plane (catches any pose, intrinsics or depth-layout convention slip end to end).

use std::path::PathBuf;

use glam::DVec3;
use parallax::ingest::dataset::{load_phone_session, MIN_DEPTH_CONFIDENCE};
use parallax::ingest::{ingest, Format};
use parallax_core::pose::rodrigues_to_matrix;
use parallax_sim::phone_export::{write_r3d, PhoneCapture, PhoneCaptureOptions};

/// Poses and intrinsics pass through f64 text once: ~1e-15, margin for Display round trips.
const POSE_TOL: f64 = 1e-9;
/// f32 depth at 3 m (a few ulps) and f32 ray directions: back-projection error ~1e-5 m.
const PLANE_TOL_M: f64 = 1e-4;
/// JPEG (quality 95) on smooth gradients: mean |error| ~0.6 levels; the area average keeps the
/// image mean, so the means of the view and of the true RGB agree to well under 1.5 levels.
const RGB_MEAN_TOL: f64 = 1.5 / 255.0;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "parallax-recon-phone-{}-{name}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    let _ = std::fs::remove_file(&d);
    d
}

#[test]
fn phone_session_reads_as_a_reconstruction_dataset() {
    // 9 frames: every 8th is a test view, so one is held out.
    let cap = PhoneCapture::synthetic(&PhoneCaptureOptions {
        frames: 9,
        ..Default::default()
    });
    let r3d = tmp("in.r3d");
    let session = tmp("session");
    write_r3d(&cap, &r3d).unwrap();
    ingest(Format::R3d, &r3d, &session).unwrap();
    let ds = load_phone_session(&session).unwrap();
    assert_eq!((ds.train.len(), ds.test.len()), (8, 1));

    let k = cap.k_depth();
    let (n, d_plane) = cap.plane.map(|(n, d)| (DVec3::from(n), d)).unwrap();
    let mut checked = 0usize;
    for v in ds.train.iter().chain(&ds.test) {
        let fs = v.frameset.unwrap() as usize;
        let truth = &cap.frames[fs];
        let c = &v.camera;
        assert_eq!((c.width, c.height), (cap.depth_width, cap.depth_height));
        for (i, (&got, want)) in c.lens.params.iter().zip(k).enumerate() {
            assert!(
                (got - want).abs() <= POSE_TOL,
                "frame {fs}: k[{i}] {got} vs {want}"
            );
        }
        let rot = rodrigues_to_matrix(truth.world_from_cam.r);
        let dr = (c.world_from_cam.matrix3 - rot).abs().to_cols_array();
        let dt = (c.world_from_cam.translation - DVec3::from(truth.world_from_cam.t)).length();
        let dr = dr.iter().cloned().fold(0.0, f64::max);
        assert!(
            dr <= POSE_TOL && dt <= POSE_TOL,
            "frame {fs}: pose off by {dr:e} (rotation) / {dt:e} m (tol {POSE_TOL:e})"
        );
        let depth = v.depth_m.as_ref().unwrap();
        let conf = &truth.confidence;
        for y in 0..c.height {
            for x in 0..c.width {
                let z = depth.get(x, y, 0) as f64;
                let keep = conf.get(x, y, 0) >= MIN_DEPTH_CONFIDENCE;
                let want = if keep {
                    truth.depth_m.get(x, y, 0) as f64
                } else {
                    0.0
                };
                assert_eq!(
                    z, want,
                    "frame {fs} pixel ({x},{y}): depth {z} vs {want} (confidence filter)"
                );
                if z > 0.0 {
                    let r = c.ray(x as f64, y as f64).unwrap();
                    let p = r.origin + r.dir * (z / r.z_per_t);
                    let off = (n.dot(p) - d_plane).abs();
                    assert!(
                        off <= PLANE_TOL_M,
                        "frame {fs} pixel ({x},{y}): back-projected point {off} m off the plane (tol {PLANE_TOL_M})"
                    );
                    checked += 1;
                }
            }
        }
        let mean_view = v.rgb_premul.data.iter().map(|&x| x as f64).sum::<f64>()
            / v.rgb_premul.data.len() as f64;
        let mean_truth = truth
            .rgb
            .data
            .iter()
            .map(|&x| x as f64 / 255.0)
            .sum::<f64>()
            / truth.rgb.data.len() as f64;
        assert!(
            (mean_view - mean_truth).abs() <= RGB_MEAN_TOL,
            "frame {fs}: RGB mean {mean_view} vs truth {mean_truth} (tol {RGB_MEAN_TOL})"
        );
    }
    // Confidence cycles 0, 1, 2: about two thirds of the pixels survive the filter.
    let total = (ds.train.len() + ds.test.len()) * (cap.depth_width * cap.depth_height) as usize;
    assert!(
        checked * 2 > total && checked < total,
        "{checked} of {total} depth pixels valid: the confidence filter did not act as expected"
    );
}

#[test]
fn a_session_without_rgb_frames_is_refused_with_the_reason() {
    let session = tmp("norgb");
    std::fs::create_dir_all(&session).unwrap();
    std::fs::write(session.join("ingest.json"), "{}").unwrap();
    std::fs::write(session.join("poses.csv"), "frameset\n").unwrap();
    let e = format!("{:#}", load_phone_session(&session).unwrap_err());
    assert!(e.contains(&session.display().to_string()), "{e}");
}
