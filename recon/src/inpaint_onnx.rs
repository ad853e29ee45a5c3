//! Inpainting with a user-supplied ONNX model (feature `onnx`), e.g. LaMa exported to ONNX.
//!
//! The model follows LaMa's interface: a colour input `[1, 3, H, W]` in [0, 1], a mask input
//! `[1, 1, H, W]` with 1 = fill, and one output `[1, 3, H, W]` — in [0, 1] or in [0, 255]
//! (exports differ; [`OutputRange::Auto`] tells them apart on the pixels outside the hole).
//! Inputs are recognised by name (`mask`, else the 1-channel input) and channel count. Hole
//! pixels are zeroed before the model sees them, so no trace of the removed object reaches it.
//! Models with a fixed input size (LaMa exports are often 512×512) get the image resampled to it
//! (area-averaged down, bilinear up; the mask dilated by the resampling so it covers at least
//! the hole) and the fill resampled back; dynamic-size models run at the image's size, padded
//! by edge replication to a multiple of [`OnnxOptions::pad_multiple`]. Only masked pixels are
//! replaced: every pixel outside the mask is returned exactly as given.
//!
//! Depth is inpainted by the same model as a grey image: valid depth outside the hole is mapped
//! to [0, 1] over its range, replicated into the three channels, the channel mean of the fill
//! mapped back to metres. Invalid depth (0) is part of the depth's hole.
//!
//! ONNX Runtime is loaded at run time (ort's load-dynamic): nothing is linked at build time.
//! [`find_runtime`] looks for the shared library in this order: an explicit path,
//! `ORT_DYLIB_PATH`, `$PARALLAX_ORT_DIR` or else `$HOME/.cache/parallax-ort` (where
//! `tools/install-onnxruntime.sh` puts the PyPI wheel's library), the `onnxruntime` package of
//! a Python interpreter (`PARALLAX_PYTHON`, `python3`, `/usr/bin/python3`), and finally the
//! system loader's `libonnxruntime.so`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{Tensor, ValueType};
use parallax_core::image::ImageF32;

use crate::error::{ReconError, Result};
use crate::inpaint::Inpainter;

/// How the model's output is scaled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputRange {
    /// [0, 1].
    Unit,
    /// [0, 255] (e.g. the common LaMa ONNX export).
    Byte,
    /// Decided per call from the pixels outside the hole, which the model reproduces: Byte when
    /// their median output exceeds [`AUTO_BYTE_THRESHOLD`] times their median input.
    Auto,
}

/// A [0, 255] output reproduces known pixels ~255× larger than the [0, 1] input; anything above
/// 16× cannot be a [0, 1] model's reconstruction of them.
pub const AUTO_BYTE_THRESHOLD: f32 = 16.0;

/// LaMa's encoder downsamples 3 times by 2 (and its FFC blocks need even sizes there): dynamic
/// inputs are padded to a multiple of 8.
pub const DEFAULT_PAD_MULTIPLE: u32 = 8;

#[derive(Clone, Debug)]
pub struct OnnxOptions {
    pub output_range: OutputRange,
    pub pad_multiple: u32,
    /// ONNX Runtime's intra-op threads (0 = its default, one per core).
    pub threads: usize,
    /// Inpaint depth with the model too (else depth is returned with the hole left invalid).
    pub inpaint_depth: bool,
}

impl Default for OnnxOptions {
    fn default() -> Self {
        OnnxOptions {
            output_range: OutputRange::Auto,
            pad_multiple: DEFAULT_PAD_MULTIPLE,
            threads: 0,
            inpaint_depth: true,
        }
    }
}

/// The ONNX Runtime environment is process-wide (ort allows one per process), created with the
/// first library found.
static ENVIRONMENT: OnceLock<std::result::Result<(Environment, PathBuf), String>> = OnceLock::new();

const INSTALL_HINT: &str = "install ONNX Runtime: `bash tools/install-onnxruntime.sh` (the PyPI \
    wheel's library into ~/.cache/parallax-ort), `pip install onnxruntime`, or set ORT_DYLIB_PATH \
    to libonnxruntime.so (>= 1.17)";

fn library_in(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.starts_with("libonnxruntime.so")
                    || n == "libonnxruntime.dylib"
                    || n == "onnxruntime.dll"
            })
        })
        .collect();
    // Prefer the versioned file (libonnxruntime.so.1.x.y) over links.
    found.sort_by_key(|p| std::cmp::Reverse(p.as_os_str().len()));
    found.into_iter().next()
}

fn python_candidates() -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(p) = std::env::var_os("PARALLAX_PYTHON") {
        v.push(PathBuf::from(p));
    }
    v.push(PathBuf::from("python3"));
    v.push(PathBuf::from("/usr/bin/python3"));
    v
}

/// Where the ONNX Runtime shared library is (see the module docs for the search order), or why
/// none was found.
pub fn find_runtime(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        return if p.exists() {
            Ok(p.to_path_buf())
        } else {
            Err(ReconError::Tool(format!(
                "ONNX Runtime library {} does not exist",
                p.display()
            )))
        };
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        return if p.exists() {
            Ok(p)
        } else {
            Err(ReconError::Tool(format!(
                "ORT_DYLIB_PATH={} does not exist",
                p.display()
            )))
        };
    }
    let install_dir = std::env::var_os("PARALLAX_ORT_DIR")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/parallax-ort")));
    if let Some(dir) = install_dir {
        if let Some(p) = library_in(&dir.join("onnxruntime/capi")) {
            return Ok(p);
        }
    }
    for py in python_candidates() {
        let out = Command::new(&py)
            .args([
                "-c",
                "import os, onnxruntime; print(os.path.dirname(onnxruntime.__file__))",
            ])
            .output();
        if let Ok(o) = out {
            if o.status.success() {
                let dir = PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()).join("capi");
                if let Some(p) = library_in(&dir) {
                    return Ok(p);
                }
            }
        }
    }
    for dir in [
        "/usr/lib/x86_64-linux-gnu",
        "/usr/lib",
        "/usr/local/lib",
        "/usr/lib64",
    ] {
        if let Some(p) = library_in(Path::new(dir)) {
            return Ok(p);
        }
    }
    Err(ReconError::Tool(format!(
        "no ONNX Runtime library found; {INSTALL_HINT}"
    )))
}

/// The process's ONNX Runtime environment, loading the library on first use. Returns the
/// library actually loaded (a later call's `explicit` path is ignored once one is loaded).
pub fn runtime(explicit: Option<&Path>) -> Result<(&'static Environment, &'static Path)> {
    let r = ENVIRONMENT.get_or_init(|| {
        let lib = find_runtime(explicit).map_err(|e| match e {
            ReconError::Tool(m) => m,
            other => other.to_string(),
        })?;
        let builder =
            ort::init_from(&lib).map_err(|e| format!("{}: {e}; {INSTALL_HINT}", lib.display()))?;
        let env = builder.with_name("parallax").build().map_err(|e| {
            format!(
                "{}: creating the ONNX Runtime environment: {e}",
                lib.display()
            )
        })?;
        Ok((env, lib))
    });
    match r {
        Ok((env, lib)) => Ok((env, lib.as_path())),
        Err(e) => Err(ReconError::Tool(e.clone())),
    }
}

/// Whether an ONNX Runtime library can be loaded (for callers that want to skip cleanly).
pub fn runtime_available() -> bool {
    runtime(None).is_ok()
}

/// A loaded model, run under a lock (ONNX Runtime sessions run one call at a time here; the
/// runtime itself uses `threads` cores per call).
pub struct OnnxInpainter {
    session: Mutex<Session>,
    model: PathBuf,
    image_input: String,
    mask_input: String,
    output: String,
    /// (width, height) when the model's spatial size is fixed.
    fixed_size: Option<(u32, u32)>,
    pub options: OnnxOptions,
    name: String,
}

fn tensor_dims(t: &ValueType) -> Option<Vec<i64>> {
    match t {
        ValueType::Tensor { shape, .. } => Some(shape.to_vec()),
        _ => None,
    }
}

impl OnnxInpainter {
    /// Loads `model` (ONNX file) with the runtime from [`find_runtime`] (`runtime_lib` first).
    pub fn load(
        model: &Path,
        runtime_lib: Option<&Path>,
        options: OnnxOptions,
    ) -> Result<OnnxInpainter> {
        let bytes = std::fs::read(model).map_err(|e| ReconError::io(model, e))?;
        Self::from_bytes(&bytes, model, runtime_lib, options)
    }

    /// Loads a model held in memory; `label` names it in errors and reports.
    pub fn from_bytes(
        bytes: &[u8],
        label: &Path,
        runtime_lib: Option<&Path>,
        options: OnnxOptions,
    ) -> Result<OnnxInpainter> {
        let (env, _) = runtime(runtime_lib)?;
        let err =
            |what: &str, e: String| ReconError::Tool(format!("{}: {what}: {e}", label.display()));
        let mut builder = Session::builder(env).map_err(|e| err("session", e.to_string()))?;
        if options.threads > 0 {
            builder = builder
                .with_intra_threads(options.threads)
                .map_err(|e| err("threads", e.to_string()))?;
        }
        let session = builder
            .commit_from_memory(bytes)
            .map_err(|e| err("loading the model", e.to_string()))?;

        let inputs: Vec<(String, Vec<i64>)> = session
            .inputs()
            .iter()
            .map(|o| {
                (
                    o.name().to_string(),
                    tensor_dims(o.dtype()).unwrap_or_default(),
                )
            })
            .collect();
        let describe = || {
            inputs
                .iter()
                .map(|(n, d)| format!("{n}{d:?}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        if inputs.len() != 2 || inputs.iter().any(|(_, d)| d.len() != 4) {
            return Err(err(
                "expected two 4-D inputs (image [1,3,H,W], mask [1,1,H,W])",
                format!("model has {}", describe()),
            ));
        }
        let mask_idx = inputs
            .iter()
            .position(|(n, _)| n.to_ascii_lowercase().contains("mask"))
            .or_else(|| inputs.iter().position(|(_, d)| d[1] == 1))
            .ok_or_else(|| {
                err(
                    "no mask input (named `mask`, or with 1 channel)",
                    describe(),
                )
            })?;
        let image_idx = 1 - mask_idx;
        let (image_input, idims) = inputs[image_idx].clone();
        let (mask_input, mdims) = inputs[mask_idx].clone();
        if !(idims[1] == 3 || idims[1] < 0) || !(mdims[1] == 1 || mdims[1] < 0) {
            return Err(err("image must have 3 channels and mask 1", describe()));
        }
        let fixed_size = match (idims[2], idims[3]) {
            (h, w) if h > 0 && w > 0 => Some((w as u32, h as u32)),
            (h, w) if h <= 0 && w <= 0 => None,
            _ => {
                return Err(err(
                    "one spatial dimension fixed and one dynamic is not supported",
                    describe(),
                ))
            }
        };
        let outputs: Vec<String> = session
            .outputs()
            .iter()
            .map(|o| o.name().to_string())
            .collect();
        let output = outputs
            .first()
            .cloned()
            .ok_or_else(|| err("model has no output", String::new()))?;
        let stem = label
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("model");
        Ok(OnnxInpainter {
            session: Mutex::new(session),
            model: label.to_path_buf(),
            image_input,
            mask_input,
            output,
            fixed_size,
            options,
            name: format!("onnx:{stem}"),
        })
    }

    pub fn model_path(&self) -> &Path {
        &self.model
    }

    /// The model's fixed input size (width, height), if it has one.
    pub fn fixed_size(&self) -> Option<(u32, u32)> {
        self.fixed_size
    }

    /// Runs the model on planar CHW colour (3 × w × h, hole already zeroed) and a mask
    /// (w × h); returns planar CHW at the same size in [0, 1].
    fn run_planar(&self, chw: Vec<f32>, mask: Vec<f32>, w: u32, h: u32) -> Result<Vec<f32>> {
        let (wu, hu) = (w as usize, h as usize);
        let known_in: Vec<f32> = (0..3)
            .flat_map(|c| {
                (0..wu * hu)
                    .filter(|&i| mask[i] < 0.5)
                    .map(move |i| c * wu * hu + i)
            })
            .map(|k| chw[k])
            .collect();
        let err = |e: String| ReconError::Tool(format!("{}: {e}", self.model.display()));
        let image =
            Tensor::from_array(([1usize, 3, hu, wu], chw)).map_err(|e| err(e.to_string()))?;
        let mask_t = Tensor::from_array(([1usize, 1, hu, wu], mask.clone()))
            .map_err(|e| err(e.to_string()))?;
        let mut session = self
            .session
            .lock()
            .map_err(|_| err("session lock poisoned by an earlier panic".into()))?;
        let outputs = session
            .run(ort::inputs![
                self.image_input.as_str() => image,
                self.mask_input.as_str() => mask_t,
            ])
            .map_err(|e| err(format!("run: {e}")))?;
        let value = outputs
            .get(&self.output)
            .ok_or_else(|| err(format!("no output `{}`", self.output)))?;
        let (shape, data) = value
            .try_extract_tensor::<f32>()
            .map_err(|e| err(format!("output `{}`: {e}", self.output)))?;
        if **shape != [1, 3, hu as i64, wu as i64] {
            return Err(err(format!(
                "output `{}` has shape {:?}, expected [1, 3, {hu}, {wu}]",
                self.output, &**shape
            )));
        }
        let mut out = data.to_vec();
        let byte = match self.options.output_range {
            OutputRange::Unit => false,
            OutputRange::Byte => true,
            OutputRange::Auto => {
                let known_out: Vec<f32> = (0..3)
                    .flat_map(|c| {
                        (0..wu * hu)
                            .filter(|&i| mask[i] < 0.5)
                            .map(move |i| c * wu * hu + i)
                    })
                    .map(|k| out[k])
                    .collect();
                let med_in = median(known_in);
                let med_out = median(known_out);
                med_out > AUTO_BYTE_THRESHOLD * med_in.max(1.0 / 255.0) && med_out > 1.5
            }
        };
        if byte {
            for v in &mut out {
                *v /= 255.0;
            }
        }
        if let Some(bad) = out.iter().position(|v| !v.is_finite()) {
            return Err(err(format!(
                "output `{}` is not finite at element {bad}",
                self.output
            )));
        }
        Ok(out)
    }

    /// Fills the masked pixels of an interleaved 3-channel image in [0, 1].
    fn fill_rgb(&self, rgb: &ImageF32, hole: &[bool]) -> Result<ImageF32> {
        let (w, h) = (rgb.width, rgb.height);
        let n = (w * h) as usize;
        let mut chw = vec![0.0f32; 3 * n];
        for i in 0..n {
            if !hole[i] {
                for c in 0..3 {
                    chw[c * n + i] = rgb.data[3 * i + c];
                }
            }
        }
        let mask: Vec<f32> = hole.iter().map(|&m| f32::from(u8::from(m))).collect();
        let filled = match self.fixed_size {
            Some((mw, mh)) => {
                let small = resample_planar(&chw, 3, w, h, mw, mh);
                // A model pixel is hole if any part of it is: the mask is area-averaged, then
                // anything above zero counts.
                let m_small: Vec<f32> = resample_planar(&mask, 1, w, h, mw, mh)
                    .into_iter()
                    .map(|v| f32::from(u8::from(v > MASK_COVER_EPS)))
                    .collect();
                let small_zeroed: Vec<f32> = (0..3 * (mw * mh) as usize)
                    .map(|k| small[k] * (1.0 - m_small[k % (mw * mh) as usize]))
                    .collect();
                let out = self.run_planar(small_zeroed, m_small, mw, mh)?;
                resample_planar(&out, 3, mw, mh, w, h)
            }
            None => {
                let m = self.options.pad_multiple.max(1);
                let (pw, ph) = (w.div_ceil(m) * m, h.div_ceil(m) * m);
                let padded = pad_edge(&chw, 3, w, h, pw, ph);
                // Padding is known (replicated) content, never hole.
                let pmask = pad_zero(&mask, w, h, pw, ph);
                let padded: Vec<f32> = (0..3 * (pw * ph) as usize)
                    .map(|k| padded[k] * (1.0 - pmask[k % (pw * ph) as usize]))
                    .collect();
                let out = self.run_planar(padded, pmask, pw, ph)?;
                crop(&out, 3, pw, w, h)
            }
        };
        let mut res = rgb.clone();
        for i in 0..n {
            if hole[i] {
                for c in 0..3 {
                    res.data[3 * i + c] = filled[c * n + i].clamp(0.0, 1.0);
                }
            }
        }
        Ok(res)
    }
}

/// Share of a model pixel the hole must cover to count as hole after area resampling: any.
const MASK_COVER_EPS: f32 = 1e-6;

fn median(mut v: Vec<f32>) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let k = v.len() / 2;
    v.select_nth_unstable_by(k, f32::total_cmp);
    v[k]
}

/// Resamples planar images: area average when shrinking an axis, bilinear (pixel centres
/// aligned) when enlarging it.
pub(crate) fn resample_planar(src: &[f32], c: usize, w: u32, h: u32, nw: u32, nh: u32) -> Vec<f32> {
    let tmp = resample_axis(src, c, w, h, nw, true);
    resample_axis(&tmp, c, nw, h, nh, false)
}

/// Resamples along x (`horizontal`) or y, keeping the other axis.
fn resample_axis(src: &[f32], c: usize, w: u32, h: u32, n_new: u32, horizontal: bool) -> Vec<f32> {
    let (w, h) = (w as usize, h as usize);
    let n_old = if horizontal { w } else { h };
    let n_new = n_new as usize;
    let (ow, oh) = if horizontal { (n_new, h) } else { (w, n_new) };
    let mut out = vec![0.0f32; c * ow * oh];
    // Weights per output position along the axis.
    let scale = n_old as f64 / n_new as f64;
    let weights: Vec<Vec<(usize, f32)>> = (0..n_new)
        .map(|j| {
            if scale > 1.0 {
                let (a, b) = (j as f64 * scale, (j + 1) as f64 * scale);
                let mut ws = Vec::new();
                let mut k = a.floor() as usize;
                while (k as f64) < b && k < n_old {
                    let lo = a.max(k as f64);
                    let hi = b.min((k + 1) as f64);
                    if hi > lo {
                        ws.push((k, ((hi - lo) / scale) as f32));
                    }
                    k += 1;
                }
                ws
            } else {
                let x = ((j as f64 + 0.5) * scale - 0.5).clamp(0.0, (n_old - 1) as f64);
                let k0 = x.floor() as usize;
                let k1 = (k0 + 1).min(n_old - 1);
                let t = (x - k0 as f64) as f32;
                vec![(k0, 1.0 - t), (k1, t)]
            }
        })
        .collect();
    for ch in 0..c {
        for y in 0..oh {
            for x in 0..ow {
                let (j, fixed) = if horizontal { (x, y) } else { (y, x) };
                let mut s = 0.0f32;
                for &(k, wgt) in &weights[j] {
                    let idx = if horizontal {
                        fixed * w + k
                    } else {
                        k * w + fixed
                    };
                    s += wgt * src[ch * w * h + idx];
                }
                out[ch * ow * oh + y * ow + x] = s;
            }
        }
    }
    out
}

fn pad_edge(src: &[f32], c: usize, w: u32, h: u32, pw: u32, ph: u32) -> Vec<f32> {
    let (w, h, pw, ph) = (w as usize, h as usize, pw as usize, ph as usize);
    let mut out = vec![0.0f32; c * pw * ph];
    for ch in 0..c {
        for y in 0..ph {
            for x in 0..pw {
                out[ch * pw * ph + y * pw + x] = src[ch * w * h + y.min(h - 1) * w + x.min(w - 1)];
            }
        }
    }
    out
}

fn pad_zero(src: &[f32], w: u32, h: u32, pw: u32, ph: u32) -> Vec<f32> {
    let (w, h, pw, ph) = (w as usize, h as usize, pw as usize, ph as usize);
    let mut out = vec![0.0f32; pw * ph];
    for y in 0..h {
        out[y * pw..y * pw + w].copy_from_slice(&src[y * w..(y + 1) * w]);
    }
    out
}

fn crop(src: &[f32], c: usize, pw: u32, w: u32, h: u32) -> Vec<f32> {
    let (pw, w, h) = (pw as usize, w as usize, h as usize);
    let ph = src.len() / c / pw;
    let mut out = vec![0.0f32; c * w * h];
    for ch in 0..c {
        for y in 0..h {
            let s = ch * pw * ph + y * pw;
            out[ch * w * h + y * w..ch * w * h + (y + 1) * w].copy_from_slice(&src[s..s + w]);
        }
    }
    out
}

impl Inpainter for OnnxInpainter {
    fn name(&self) -> &str {
        &self.name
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
                "onnx inpaint: rgb {}x{}x{} and mask {}x{}x{} must be WxHx3 and WxHx1",
                w, h, rgb.channels, mask.width, mask.height, mask.channels
            )));
        }
        let hole: Vec<bool> = mask.data.iter().map(|&m| m > 0.5).collect();
        if !hole.iter().any(|&m| m) {
            return Ok((rgb.clone(), depth.cloned()));
        }
        let out_rgb = self.fill_rgb(rgb, &hole)?;
        let out_depth = match depth {
            None => None,
            Some(d) => {
                if d.width != w || d.height != h || d.channels != 1 {
                    return Err(ReconError::Config(format!(
                        "onnx inpaint: depth is {}x{}x{}, expected {w}x{h}x1",
                        d.width, d.height, d.channels
                    )));
                }
                if !self.options.inpaint_depth {
                    let mut z = d.clone();
                    for i in 0..n {
                        if hole[i] {
                            z.data[i] = 0.0;
                        }
                    }
                    Some(z)
                } else {
                    Some(self.fill_depth(d, &hole)?)
                }
            }
        };
        Ok((out_rgb, out_depth))
    }
}

impl OnnxInpainter {
    fn fill_depth(&self, d: &ImageF32, hole: &[bool]) -> Result<ImageF32> {
        let n = hole.len();
        let zhole: Vec<bool> = (0..n)
            .map(|i| hole[i] || !(d.data[i] > 0.0 && d.data[i].is_finite()))
            .collect();
        let keep: Vec<f32> = (0..n).filter(|&i| !zhole[i]).map(|i| d.data[i]).collect();
        if keep.is_empty() {
            return Ok(d.clone());
        }
        let lo = keep.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = keep.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let span = (hi - lo).max(1e-6);
        let mut grey = ImageF32::new(d.width, d.height, 3);
        for i in 0..n {
            let v = if zhole[i] {
                0.0
            } else {
                (d.data[i] - lo) / span
            };
            for c in 0..3 {
                grey.data[3 * i + c] = v;
            }
        }
        let filled = self.fill_rgb(&grey, &zhole)?;
        let mut z = d.clone();
        for i in 0..n {
            if zhole[i] {
                let g =
                    (filled.data[3 * i] + filled.data[3 * i + 1] + filled.data[3 * i + 2]) / 3.0;
                z.data[i] = lo + g * span;
            }
        }
        Ok(z)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_keeps_constants_and_means() {
        let (w, h) = (10u32, 6u32);
        let src: Vec<f32> = (0..2 * 60)
            .map(|i| if i < 60 { 0.25 } else { (i % 10) as f32 })
            .collect();
        let down = resample_planar(&src, 2, w, h, 5, 3);
        for v in &down[..15] {
            assert!((v - 0.25).abs() < 1e-6, "constant channel: {v}");
        }
        // Area averaging preserves the mean.
        let mean_src: f32 = src[60..].iter().sum::<f32>() / 60.0;
        let mean_down: f32 = down[15..].iter().sum::<f32>() / 15.0;
        assert!(
            (mean_src - mean_down).abs() < 1e-5,
            "{mean_src} vs {mean_down}"
        );
        let up = resample_planar(&src, 2, w, h, 17, 11);
        for v in &up[..17 * 11] {
            assert!((v - 0.25).abs() < 1e-6, "constant channel up: {v}");
        }
    }

    #[test]
    fn pad_and_crop_round_trip() {
        let src: Vec<f32> = (0..3 * 5 * 3).map(|i| i as f32).collect();
        let p = pad_edge(&src, 3, 5, 3, 8, 8);
        assert_eq!(crop(&p, 3, 8, 5, 3), src);
        assert_eq!(p[7], src[4], "edge replicated along x");
    }
}
