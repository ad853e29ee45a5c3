//! `parallax recon --inpainter onnx --onnx-model M`: object removal with an ONNX inpainting model
//! (the reference diffusion model in LaMa's interface, written by the test) through ONNX Runtime;
//! without the `onnx` feature the flag fails with a clear error before any work.
//!
//! With the feature, needs an ONNX Runtime library (tools/install-onnxruntime.sh): skips without
//! one, fails under PARALLAX_REQUIRE_TOOLS=1. Run:
//! `cargo test --features onnx --test recon_onnx_cli`.

use std::path::{Path, PathBuf};

use clap::Parser;
use parallax::cli::{run, Cli};

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax_recon_onnx_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn recon(out: &Path, model: &Path) -> anyhow::Result<()> {
    let out = out.display().to_string();
    let model = model.display().to_string();
    let argv = vec![
        "parallax",
        "recon",
        "--dataset",
        "procedural-removal",
        "--size",
        "24",
        "--grid",
        "24",
        "--steps",
        "60",
        "--batch",
        "1024",
        "--inpainter",
        "onnx",
        "--onnx-model",
        &model,
        "--out",
        &out,
        // The model file lives in the output folder.
        "--force",
    ];
    run(Cli::try_parse_from(argv)?)
}

#[cfg(not(feature = "onnx"))]
#[test]
fn onnx_inpainter_without_the_feature_says_so() {
    let out = tempdir("nofeature");
    let err = recon(&out, Path::new("model.onnx"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("onnx") && err.contains("features onnx"),
        "unexpected error: {err}"
    );
    assert!(
        !out.join("metrics.json").exists(),
        "trained despite the error"
    );
}

#[cfg(feature = "onnx")]
#[test]
fn removal_runs_through_an_onnx_model() {
    use parallax_recon::inpaint_onnx::runtime;
    use parallax_recon::onnx_proto::{diffusion_inpainter, DIFFUSION_DEFAULT_ITERATIONS};
    if let Err(e) = runtime(None) {
        if std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() == Ok("1") {
            panic!("PARALLAX_REQUIRE_TOOLS=1 but {e}");
        }
        eprintln!("skipping: {e}");
        return;
    }
    let out = tempdir("run");
    std::fs::create_dir_all(&out).unwrap();
    let model = out.join("diffusion.onnx");
    std::fs::write(
        &model,
        diffusion_inpainter(DIFFUSION_DEFAULT_ITERATIONS, None, 1.0),
    )
    .unwrap();
    recon(&out, &model).unwrap();
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["inpainter"], "onnx:diffusion", "metrics.json: {m}");
    // The per-frame fill is scored against the object-free truth inside the mask; a diffusion
    // fill of the procedural background is far from perfect but nowhere near noise.
    let a = m["inpaint_only"]["psnr_masked_db"].as_f64();
    assert!(
        a.is_some_and(|v| v > 12.0),
        "inpaint-only masked PSNR {a:?}: {m}"
    );
    // Missing model: the error names the file.
    let err = recon(&out.join("run2"), &out.join("absent.onnx"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("absent.onnx"), "{err}");
}
