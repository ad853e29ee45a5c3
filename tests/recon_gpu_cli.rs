//! `parallax recon --gpu`: the field trained by the WGSL training step (the same seeded
//! batches as the CPU trainer) and rendered by the wgpu forward kernel scores as the CPU run
//! does; without the `gpu` feature the flag fails with a clear error before any work.

use std::path::{Path, PathBuf};

use clap::Parser;
use parallax::cli::{run, Cli};

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax_recon_gpu_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn recon(out: &Path, gpu: bool) -> anyhow::Result<()> {
    let out = out.display().to_string();
    let mut argv = vec![
        "parallax",
        "recon",
        "--dataset",
        "procedural",
        "--size",
        "24",
        "--grid",
        "24",
        "--steps",
        "60",
        "--batch",
        "1024",
        "--out",
        &out,
    ];
    if gpu {
        argv.push("--gpu");
    }
    run(Cli::try_parse_from(argv)?)
}

#[cfg(not(feature = "gpu"))]
#[test]
fn gpu_flag_without_the_feature_says_so() {
    let out = tempdir("nofeature");
    let err = recon(&out, true).unwrap_err().to_string();
    assert!(
        err.contains("--gpu") && err.contains("features gpu"),
        "unexpected error: {err}"
    );
    assert!(
        !out.join("metrics.json").exists(),
        "trained despite the error"
    );
}

/// GPU and CPU renders agree to 1e-5 per output, and GPU training follows the CPU's (same
/// batches; gradients equal to f32 rounding, which Adam's normalised steps amplify only where a
/// gradient is near zero): `gpu_train`'s parity test measured < 1e-3 dB after 100 steps and
/// allows 0.05 dB, as here.
#[cfg(feature = "gpu")]
const PSNR_TOL_DB: f64 = 0.05;

#[cfg(feature = "gpu")]
#[test]
fn gpu_renders_score_as_cpu_renders() {
    let read = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("metrics.json")).unwrap()).unwrap()
    };
    let (cpu, gpu) = (tempdir("cpu"), tempdir("gpu"));
    if let Err(e) = recon(&gpu, true) {
        let msg = e.to_string();
        if std::env::var("PARALLAX_REQUIRE_GPU").as_deref() == Ok("1")
            || !msg.contains("no GPU adapter")
        {
            panic!("recon --gpu failed: {msg}");
        }
        eprintln!("skipping: {msg}");
        return;
    }
    recon(&cpu, false).unwrap();
    let (mc, mg) = (read(&cpu), read(&gpu));
    eprintln!("renderer: {}, trainer: {}", mg["renderer"], mg["trainer"]);
    assert!(
        mg["trainer"].as_str().unwrap().starts_with("gpu"),
        "{}",
        mg["trainer"]
    );
    assert_eq!(mc["trainer"].as_str(), Some("cpu"));
    assert!(
        mg["renderer"].as_str().unwrap().starts_with("gpu"),
        "{}",
        mg["renderer"]
    );
    let (pc, pg) = (
        mc["heldout_psnr_db"].as_f64().unwrap(),
        mg["heldout_psnr_db"].as_f64().unwrap(),
    );
    assert!(
        (pc - pg).abs() <= PSNR_TOL_DB,
        "held-out PSNR cpu={pc} gpu={pg} |d|={:e} tol={PSNR_TOL_DB:e}",
        (pc - pg).abs()
    );
    assert!(
        gpu.join("renders").read_dir().unwrap().count() > 0,
        "no renders written"
    );
}
