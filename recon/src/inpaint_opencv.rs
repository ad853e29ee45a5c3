//! OpenCV's inpainters (Telea's fast marching method, Navier–Stokes) behind feature `opencv`.
//!
//! The default build links no system library, and the Rust OpenCV bindings need libopencv-dev
//! and libclang at build time; this backend instead runs `cv2.inpaint` from the Python OpenCV
//! bindings (`apt-get install python3-opencv`) in a child process, exchanging raw little-endian
//! f32 arrays through a private temporary folder. `cv2.inpaint` fills 8-bit 3-channel colour and
//! 32-bit float 1-channel images: colour is quantised to 8 bits for the fill only — pixels
//! outside the mask are returned exactly as given. Depth is filled as 16-bit fixed point over
//! the valid depth range outside the hole (a 10 m range quantises to 0.15 mm): OpenCV 4.6's
//! Telea fill of 32-bit float images scatters values across the hole (mean error 0.78 m on a
//! 2–2.75 m ramp where the 16-bit fill is within 0.018 m — measured with python3-opencv 4.6),
//! while its 16-bit path is sound. Invalid depth (0) is part of the hole, so no zero is
//! diffused into it.

use std::path::{Path, PathBuf};
use std::process::Command;

use parallax_core::image::ImageF32;

use crate::error::{ReconError, Result};
use crate::inpaint::Inpainter;

/// OpenCV's two inpainting methods.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OpenCvMethod {
    /// Telea 2004, fast marching (cv2.INPAINT_TELEA).
    Telea,
    /// Bertalmío et al. 2001, Navier–Stokes (cv2.INPAINT_NS).
    NavierStokes,
}

/// `cv2.inpaint` through the Python bindings.
#[derive(Clone, Debug)]
pub struct OpenCvInpainter {
    pub method: OpenCvMethod,
    /// Neighbourhood radius of each filled pixel (OpenCV's `inpaintRadius`), pixels.
    pub radius_px: f64,
    /// Python interpreter with `cv2` and `numpy`.
    pub python: PathBuf,
}

/// OpenCV's examples use 3 px: large enough to average across JPEG-scale noise, small enough
/// not to blur structure into the hole.
pub const DEFAULT_RADIUS_PX: f64 = 3.0;

/// `PARALLAX_PYTHON` if set, else the system interpreter `/usr/bin/python3` where apt's
/// python3-opencv lives (a pyenv or venv `python3` first on PATH usually lacks it), else
/// `python3`.
pub fn default_python() -> PathBuf {
    if let Some(p) = std::env::var_os("PARALLAX_PYTHON") {
        return PathBuf::from(p);
    }
    let system = Path::new("/usr/bin/python3");
    if system.exists() {
        return system.to_path_buf();
    }
    PathBuf::from("python3")
}

impl OpenCvInpainter {
    pub fn new(method: OpenCvMethod) -> Self {
        OpenCvInpainter {
            method,
            radius_px: DEFAULT_RADIUS_PX,
            python: default_python(),
        }
    }

    /// Whether the interpreter can import cv2 (for callers that want to skip cleanly).
    pub fn available(&self) -> bool {
        Command::new(&self.python)
            .args(["-c", "import cv2, numpy"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
    }
}

const SCRIPT: &str = r#"
import sys, numpy as np, cv2
d, w, h, method, radius, has_depth = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], float(sys.argv[5]), sys.argv[6] == "1"
flag = cv2.INPAINT_TELEA if method == "telea" else cv2.INPAINT_NS
rgb = np.fromfile(d + "/rgb.f32", dtype="<f4").reshape(h, w, 3)
mask = np.fromfile(d + "/mask.u8", dtype=np.uint8).reshape(h, w)
rgb8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
out = cv2.inpaint(rgb8, mask, radius, flag).astype(np.float32) / 255.0
out.astype("<f4").tofile(d + "/rgb_out.f32")
if has_depth:
    z = np.fromfile(d + "/depth.f32", dtype="<f4").reshape(h, w)
    valid = z > 0
    zmask = ((mask > 0) | ~valid).astype(np.uint8)
    keep = valid & (mask == 0)
    lo, hi = (float(z[keep].min()), float(z[keep].max())) if keep.any() else (0.0, 1.0)
    span = max(hi - lo, 1e-6)
    q = np.clip(np.rint((z - lo) / span * 65535.0), 0, 65535).astype(np.uint16)
    zo = cv2.inpaint(q, zmask, radius, flag).astype(np.float64) / 65535.0 * span + lo
    zo.astype("<f4").tofile(d + "/depth_out.f32")
"#;

fn write_f32(path: &Path, data: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).map_err(|e| ReconError::io(path, e))
}

fn read_f32(path: &Path, n: usize) -> Result<Vec<f32>> {
    let bytes = std::fs::read(path).map_err(|e| ReconError::io(path, e))?;
    if bytes.len() != 4 * n {
        return Err(ReconError::Tool(format!(
            "{}: {} bytes from cv2.inpaint, expected {}",
            path.display(),
            bytes.len(),
            4 * n
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

/// A private scratch folder, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new() -> Result<Scratch> {
        use std::sync::atomic::{AtomicU64, Ordering};
        static N: AtomicU64 = AtomicU64::new(0);
        let dir = std::env::temp_dir().join(format!(
            "parallax-cv2-inpaint-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&dir).map_err(|e| ReconError::io(&dir, e))?;
        Ok(Scratch(dir))
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

impl Inpainter for OpenCvInpainter {
    fn name(&self) -> &str {
        match self.method {
            OpenCvMethod::Telea => "opencv-telea",
            OpenCvMethod::NavierStokes => "opencv-ns",
        }
    }

    fn inpaint(
        &self,
        rgb: &ImageF32,
        depth: Option<&ImageF32>,
        mask: &ImageF32,
    ) -> Result<(ImageF32, Option<ImageF32>)> {
        let (w, h) = (rgb.width, rgb.height);
        let n = (w * h) as usize;
        if rgb.channels != 3 || mask.width != w || mask.height != h || mask.channels != 1 {
            return Err(ReconError::Config(format!(
                "opencv inpaint: rgb {}x{}x{} and mask {}x{}x{} must be WxHx3 and WxHx1",
                w, h, rgb.channels, mask.width, mask.height, mask.channels
            )));
        }
        if let Some(d) = depth {
            if d.width != w || d.height != h || d.channels != 1 {
                return Err(ReconError::Config(format!(
                    "opencv inpaint: depth is {}x{}x{}, expected {w}x{h}x1",
                    d.width, d.height, d.channels
                )));
            }
        }
        let scratch = Scratch::new()?;
        let dir = &scratch.0;
        write_f32(&dir.join("rgb.f32"), &rgb.data)?;
        let mask_u8: Vec<u8> = mask.data.iter().map(|&m| u8::from(m > 0.5)).collect();
        let mask_path = dir.join("mask.u8");
        std::fs::write(&mask_path, &mask_u8).map_err(|e| ReconError::io(&mask_path, e))?;
        if let Some(d) = depth {
            write_f32(&dir.join("depth.f32"), &d.data)?;
        }
        let method = match self.method {
            OpenCvMethod::Telea => "telea",
            OpenCvMethod::NavierStokes => "ns",
        };
        let out = Command::new(&self.python)
            .arg("-c")
            .arg(SCRIPT)
            .arg(dir)
            .arg(w.to_string())
            .arg(h.to_string())
            .arg(method)
            .arg(self.radius_px.to_string())
            .arg(if depth.is_some() { "1" } else { "0" })
            .output()
            .map_err(|e| {
                ReconError::Tool(format!(
                    "running {}: {e} (install python3-opencv)",
                    self.python.display()
                ))
            })?;
        if !out.status.success() {
            return Err(ReconError::Tool(format!(
                "cv2.inpaint via {} failed: {} (install python3-opencv)",
                self.python.display(),
                String::from_utf8_lossy(&out.stderr).trim()
            )));
        }
        let filled = read_f32(&dir.join("rgb_out.f32"), 3 * n)?;
        let mut rgb_out = rgb.clone();
        for (i, &m) in mask_u8.iter().enumerate() {
            if m > 0 {
                rgb_out.data[3 * i..3 * i + 3].copy_from_slice(&filled[3 * i..3 * i + 3]);
            }
        }
        let depth_out = match depth {
            Some(d) => {
                let filled = read_f32(&dir.join("depth_out.f32"), n)?;
                let mut z = d.clone();
                for (i, (&m, zi)) in mask_u8.iter().zip(z.data.iter_mut()).enumerate() {
                    if m > 0 {
                        *zi = filled[i];
                    }
                }
                Some(z)
            }
            None => None,
        };
        Ok((rgb_out, depth_out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth colour ramp and a tilted depth plane with a square hole: both OpenCV methods
    /// must fill it close to the ramp, and leave every pixel outside the mask untouched.
    #[test]
    fn opencv_inpainters_fill_a_ramp() {
        let require = std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() == Ok("1");
        let (w, h) = (48u32, 40u32);
        let mut rgb = ImageF32::new(w, h, 3);
        let mut depth = ImageF32::new(w, h, 1);
        let mut mask = ImageF32::new(w, h, 1);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f32 / w as f32, y as f32 / h as f32);
                rgb.set(x, y, 0, 0.2 + 0.6 * u);
                rgb.set(x, y, 1, 0.3 + 0.4 * v);
                rgb.set(x, y, 2, 0.5);
                depth.set(x, y, 0, 2.0 + 0.5 * u + 0.25 * v);
                if (18..30).contains(&x) && (14..26).contains(&y) {
                    mask.set(x, y, 0, 1.0);
                    rgb.set(x, y, 0, 1.0); // the object: must be replaced
                    depth.set(x, y, 0, 1.0);
                }
            }
        }
        for method in [OpenCvMethod::Telea, OpenCvMethod::NavierStokes] {
            let inp = OpenCvInpainter::new(method);
            if !inp.available() {
                assert!(
                    !require,
                    "python3 with cv2 is required (PARALLAX_REQUIRE_TOOLS=1)"
                );
                eprintln!("skipping: python3 cannot import cv2 (apt-get install python3-opencv)");
                return;
            }
            let (c, z) = inp.inpaint(&rgb, Some(&depth), &mask).unwrap();
            let z = z.unwrap();
            let (mut err_c, mut err_z, mut n) = (0f64, 0f64, 0usize);
            for y in 0..h {
                for x in 0..w {
                    let (u, v) = (x as f64 / w as f64, y as f64 / h as f64);
                    if mask.get(x, y, 0) > 0.5 {
                        err_c += (c.get(x, y, 0) as f64 - (0.2 + 0.6 * u)).abs();
                        err_z += (z.get(x, y, 0) as f64 - (2.0 + 0.5 * u + 0.25 * v)).abs();
                        n += 1;
                    } else {
                        assert_eq!(
                            c.get(x, y, 0),
                            rgb.get(x, y, 0),
                            "{method:?} changed ({x},{y})"
                        );
                        assert_eq!(
                            z.get(x, y, 0),
                            depth.get(x, y, 0),
                            "{method:?} changed depth ({x},{y})"
                        );
                    }
                }
            }
            let (err_c, err_z) = (err_c / n as f64, err_z / n as f64);
            // Diffusion-type fills flatten a ramp towards the hole's centre: the 12 px hole
            // spans 0.15 of the red ramp and 0.125 m of depth; a fill within a third of that
            // (mean) is a fill from the border, while the object's value (1.0, 1 m) is far off.
            // Measured: Telea 0.018 / 0.018 m, Navier-Stokes 0.014 / 0.013 m.
            eprintln!(
                "{method:?}: mean |error| in the hole: colour {err_c:.4}, depth {err_z:.4} m"
            );
            assert!(err_c < 0.05, "{method:?}: colour error {err_c} (tol 0.05)");
            assert!(err_z < 0.04, "{method:?}: depth error {err_z} m (tol 0.04)");
        }
    }
}
