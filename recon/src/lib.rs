//! Parallax reconstruction: datasets, radiance fields, object removal, inpainting, metrics.
//!
//! * [`dataset`] — nerfstudio / Blender `transforms.json` readers (with Parallax's extension
//!   fields for object removal) and a nerfstudio writer.
//! * [`camera`] — posed cameras over `parallax_calib::Lens`; rays through any lens model.
//! * [`scene`] — an analytic procedural scene with exact ground truth (benchmarks, tests).
//! * [`field`], [`render`], [`train`] — the dense voxel radiance field, its fused per-ray
//!   forward/backward kernels, and the trainer (Adam, occupancy skipping, coarse-to-fine).
//! * `gpu` (feature `gpu`) — the forward kernel in WGSL on wgpu/Vulkan, with CPU parity tests.
//! * [`metrics`] — PSNR, SSIM, depth errors, full-frame and inside a mask.
//! * [`masks`], [`inpaint`], [`removal`] — object removal after Weder et al.: box masks refined
//!   by depth, the `Inpainter` trait with a CPU PatchMatch inpainter, confidence-based view
//!   selection.
//! * [`dynamic`] — moving objects of a calibrated array: masks from temporal and multi-view
//!   inconsistency, quality-scored frame selection, removal by exclusion or inpainting.
//! * [`surface`] — a NeuS-style SDF on the same grid machinery, trained without masks, and
//!   watertight meshes (PLY / OBJ) with Chamfer evaluation against analytic surfaces.
//! * [`lightfield`] — planar-array light fields: disparity (BM/SGM), merging, refinement, DIBR,
//!   admissible observation volume, HCI benchmark I/O.
//! * [`calibrated`] — a dataset's cameras replaced by a calibration folder's (joined by camera
//!   id and frameset); [`recording`] — a recording joined with a calibration into a dataset.
//! * [`job`] — the reconstruction stage as one call (typed options, metrics.json report).
//! * [`budget`] — training against a time budget: grid, colour degree and schedule from the
//!   dataset and the measured step cost.
//! * [`bench`] — the `parallax bench recon` measurements.

// Numeric kernels index several parallel arrays by the same counter; iterator chains there
// obscure the maths.
#![allow(clippy::needless_range_loop)]

pub mod bench;
pub mod budget;
pub mod calibrated;
pub mod camera;
pub mod dataset;
pub mod dynamic;
pub mod error;
pub mod export;
pub mod field;
#[cfg(feature = "gpu")]
pub mod gpu;
#[cfg(feature = "gpu")]
pub mod gpu_remap;
#[cfg(feature = "gpu")]
pub mod gpu_train;
pub mod inpaint;
#[cfg(feature = "onnx")]
pub mod inpaint_onnx;
#[cfg(feature = "opencv")]
pub mod inpaint_opencv;
pub mod io;
pub mod job;
pub mod lightfield;
pub mod masks;
pub mod metrics;
#[cfg(feature = "onnx")]
pub mod onnx_proto;
pub mod recording;
pub mod removal;
pub mod render;
pub mod scene;
pub mod surface;
pub mod train;

pub use error::{ReconError, Result};

#[cfg(test)]
pub(crate) mod test_util {
    use std::path::PathBuf;

    /// A fresh, empty folder under the system temp dir, unique per test and process.
    pub fn temp_dir(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("parallax_recon_{name}_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}
