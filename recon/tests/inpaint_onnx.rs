//! The ONNX inpainter (feature `onnx`) through ONNX Runtime, on models the test builds
//! (recon::onnx_proto's reference diffusion inpainter, LaMa's interface).
//!
//! Needs an ONNX Runtime library (`bash tools/install-onnxruntime.sh`, `pip install
//! onnxruntime`, or ORT_DYLIB_PATH): skips without one, fails instead under
//! PARALLAX_REQUIRE_TOOLS=1 (set by .ci/run after installing it).
//! Run: `cargo test -p parallax-recon --features onnx --test inpaint_onnx`.
#![cfg(feature = "onnx")]

use std::path::Path;

use parallax_core::image::ImageF32;
use parallax_recon::inpaint::Inpainter;
use parallax_recon::inpaint_onnx::{runtime, OnnxInpainter, OnnxOptions, OutputRange};
use parallax_recon::onnx_proto::{diffusion_inpainter, diffusion_reference};

fn have_runtime() -> bool {
    match runtime(None) {
        Ok((_, lib)) => {
            eprintln!("ONNX Runtime: {}", lib.display());
            true
        }
        Err(e) => {
            if std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() == Ok("1") {
                panic!("PARALLAX_REQUIRE_TOOLS=1 but {e}");
            }
            eprintln!("skipping: {e}");
            false
        }
    }
}

/// Smooth colour field (different per channel) so a diffusion fill has a known answer.
fn smooth_rgb(w: u32, h: u32) -> ImageF32 {
    let mut img = ImageF32::new(w, h, 3);
    for y in 0..h {
        for x in 0..w {
            let (u, v) = (x as f32 / w as f32, y as f32 / h as f32);
            img.set(x, y, 0, 0.2 + 0.6 * u);
            img.set(x, y, 1, 0.7 - 0.5 * v);
            img.set(x, y, 2, 0.3 + 0.2 * u + 0.3 * v);
        }
    }
    img
}

fn disc_mask(w: u32, h: u32, cx: f32, cy: f32, r: f32) -> ImageF32 {
    let mut m = ImageF32::new(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            let d = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)).sqrt();
            m.set(x, y, 0, if d <= r { 1.0 } else { 0.0 });
        }
    }
    m
}

fn load(bytes: &[u8], name: &str, options: OnnxOptions) -> OnnxInpainter {
    OnnxInpainter::from_bytes(bytes, Path::new(name), None, options)
        .unwrap_or_else(|e| panic!("loading {name}: {e}"))
}

/// The runtime path must compute exactly what the model says: compared with the same
/// operations done directly in f32 (ONNX Runtime's pooling sums in another order).
const RUNTIME_VS_REFERENCE_TOL: f32 = 1e-5;

#[test]
fn dynamic_model_matches_the_reference_computation() {
    if !have_runtime() {
        return;
    }
    const ITERS: usize = 8;
    // 45x29 is padded to 48x32; the hole is more than ITERS pixels from the padding, so the
    // padding cannot reach the fill.
    let (w, h) = (45u32, 29u32);
    let mut rgb = smooth_rgb(w, h);
    // Texture so the fill is not trivially smooth.
    for (i, v) in rgb.data.iter_mut().enumerate() {
        *v = (*v + 0.15 * ((i * 7919) % 13) as f32 / 13.0).min(1.0);
    }
    let mask = disc_mask(w, h, 18.0, 12.0, 4.0);
    let inp = load(
        &diffusion_inpainter(ITERS, None, 1.0),
        "diffusion.onnx",
        OnnxOptions::default(),
    );
    assert_eq!(inp.fixed_size(), None);
    assert_eq!(inp.name(), "onnx:diffusion");
    let (out, _) = inp.inpaint(&rgb, None, &mask).unwrap();

    let n = (w * h) as usize;
    let mut chw = vec![0.0f32; 3 * n];
    for i in 0..n {
        for c in 0..3 {
            chw[c * n + i] = rgb.data[3 * i + c];
        }
    }
    let reference = diffusion_reference(&chw, &mask.data, 3, w as usize, h as usize, ITERS);
    let mut worst = 0.0f32;
    for i in 0..n {
        for c in 0..3 {
            let got = out.data[3 * i + c];
            if mask.data[i] > 0.5 {
                worst = worst.max((got - reference[c * n + i]).abs());
            } else {
                assert_eq!(
                    got,
                    rgb.data[3 * i + c],
                    "pixel {i} channel {c} outside the hole changed"
                );
            }
        }
    }
    assert!(
        worst <= RUNTIME_VS_REFERENCE_TOL,
        "runtime vs reference inside the hole: {worst} > {RUNTIME_VS_REFERENCE_TOL}"
    );
}

/// A hole of radius 4 in a linear colour field: the diffusion fill of a plane is the plane up
/// to the discrete ring averaging (a few thousandths on this slope).
const SMOOTH_FILL_TOL: f32 = 0.01;

#[test]
fn byte_scaled_output_is_detected_and_fixed_size_models_are_resampled() {
    if !have_runtime() {
        return;
    }
    let (w, h) = (48u32, 32u32);
    let rgb = smooth_rgb(w, h);
    let mask = disc_mask(w, h, 20.0, 15.0, 4.0);
    let unit = load(
        &diffusion_inpainter(12, None, 1.0),
        "unit.onnx",
        OnnxOptions::default(),
    );
    let byte = load(
        &diffusion_inpainter(12, None, 255.0),
        "byte.onnx",
        OnnxOptions::default(),
    );
    let (a, _) = unit.inpaint(&rgb, None, &mask).unwrap();
    let (b, _) = byte.inpaint(&rgb, None, &mask).unwrap();
    let worst_ab = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst_ab <= 1e-5,
        "auto range: byte model vs unit model differ by {worst_ab}"
    );
    // Forcing the wrong range is visible (the check above can fail).
    let forced = load(
        &diffusion_inpainter(12, None, 255.0),
        "forced.onnx",
        OnnxOptions {
            output_range: OutputRange::Unit,
            ..OnnxOptions::default()
        },
    );
    let (c, _) = forced.inpaint(&rgb, None, &mask).unwrap();
    let worst_ac = a
        .data
        .iter()
        .zip(&c.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst_ac > 0.1,
        "a [0,255] output read as [0,1] should saturate: {worst_ac}"
    );

    // Fixed 24x16 input: the image is area-averaged down, filled, and the fill resampled up.
    let fixed = load(
        &diffusion_inpainter(12, Some((24, 16)), 1.0),
        "fixed.onnx",
        OnnxOptions::default(),
    );
    assert_eq!(fixed.fixed_size(), Some((24, 16)));
    let (f, _) = fixed.inpaint(&rgb, None, &mask).unwrap();
    let mut worst = 0.0f32;
    for i in 0..(w * h) as usize {
        for ch in 0..3 {
            if mask.data[i] > 0.5 {
                worst = worst.max((f.data[3 * i + ch] - rgb.data[3 * i + ch]).abs());
                worst = worst.max((a.data[3 * i + ch] - rgb.data[3 * i + ch]).abs());
            } else {
                assert_eq!(f.data[3 * i + ch], rgb.data[3 * i + ch]);
            }
        }
    }
    assert!(
        worst <= SMOOTH_FILL_TOL,
        "fill of a linear field off by {worst} > {SMOOTH_FILL_TOL}"
    );
}

/// Depth goes through the model as a grey image over its valid range (2–3 m here): a planar
/// ramp's fill is the ramp to the same relative accuracy as colour, times the 1 m range.
const DEPTH_FILL_TOL_M: f32 = 0.01;

#[test]
fn depth_is_filled_including_invalid_pixels() {
    if !have_runtime() {
        return;
    }
    let (w, h) = (40u32, 24u32);
    let rgb = smooth_rgb(w, h);
    let mut depth = ImageF32::new(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            depth.set(x, y, 0, 2.0 + x as f32 / (w - 1) as f32);
        }
    }
    let truth = depth.clone();
    // A few invalid samples outside the object mask: filled as holes too.
    depth.set(30, 5, 0, 0.0);
    depth.set(31, 5, 0, 0.0);
    let mask = disc_mask(w, h, 14.0, 12.0, 4.0);
    let inp = load(
        &diffusion_inpainter(12, None, 1.0),
        "depth.onnx",
        OnnxOptions::default(),
    );
    let (_, z) = inp.inpaint(&rgb, Some(&depth), &mask).unwrap();
    let z = z.expect("depth returned");
    let mut worst = 0.0f32;
    for i in 0..(w * h) as usize {
        if mask.data[i] > 0.5 || depth.data[i] == 0.0 {
            worst = worst.max((z.data[i] - truth.data[i]).abs());
        } else {
            assert_eq!(
                z.data[i], depth.data[i],
                "valid depth outside the hole changed at {i}"
            );
        }
    }
    assert!(
        worst <= DEPTH_FILL_TOL_M,
        "depth fill off by {worst} m > {DEPTH_FILL_TOL_M}"
    );
}

#[test]
fn a_model_without_the_inpainting_interface_is_refused_by_name() {
    if !have_runtime() {
        return;
    }
    use parallax_recon::onnx_proto::{Dim, Graph};
    let mut g = Graph::new("one_input");
    let x = g.input(
        "x",
        vec![Dim::Fixed(1), Dim::Fixed(3), Dim::Fixed(4), Dim::Fixed(4)],
    );
    g.op_named("Identity", &[&x], "y", vec![]);
    g.output(
        "y",
        vec![Dim::Fixed(1), Dim::Fixed(3), Dim::Fixed(4), Dim::Fixed(4)],
    );
    let err = OnnxInpainter::from_bytes(
        &g.to_model_bytes("test"),
        Path::new("weird.onnx"),
        None,
        OnnxOptions::default(),
    )
    .err()
    .expect("a one-input model must be refused")
    .to_string();
    assert!(
        err.contains("weird.onnx") && err.contains("two 4-D inputs"),
        "{err}"
    );
    // Not an ONNX file at all.
    let err = OnnxInpainter::from_bytes(
        b"not a model",
        Path::new("junk.onnx"),
        None,
        OnnxOptions::default(),
    )
    .err()
    .expect("junk must be refused")
    .to_string();
    assert!(err.contains("junk.onnx"), "{err}");
}
