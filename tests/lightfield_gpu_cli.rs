//! `parallax lightfield render --gpu`: the view an HCI-format scene renders through the wgpu
//! DIBR kernels matches the CPU render of the same disparity (the matcher is deterministic,
//! so both renders start from the same maps); without the `gpu` feature the flag fails with a
//! clear error before any work. The scene is a small synthetic 3×3 array written in the HCI
//! layout (`input_CamNNN.png`, NNN = 9·row + col around the centre view 040).

use std::path::{Path, PathBuf};

use clap::Parser;
use parallax::cli::{run, Cli};
#[cfg(feature = "gpu")]
use parallax_recon::io::{read_png, write_png_unit};
#[cfg(feature = "gpu")]
use parallax_recon::lightfield::synthetic::{self, SyntheticArray};

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax_lf_gpu_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 3×3 synthetic array at 96×72 as HCI views 030–032, 039–041, 048–050. Its disparity
/// (f·pitch/Z) is about 1.5–3.5 px per step, 0 where a ray misses the scene: `--disp-range
/// 0,6` below covers it.
#[cfg(feature = "gpu")]
fn write_scene(dir: &Path) {
    let (lf, _) = synthetic::render(&SyntheticArray {
        width: 96,
        height: 72,
        ..Default::default()
    })
    .unwrap();
    for (k, v) in lf.views.iter().enumerate() {
        let (row, col) = (3 + k / 3, 3 + k % 3);
        let p = dir.join(format!("input_Cam{:03}.png", 9 * row + col));
        write_png_unit(&p, &v.rgb).unwrap();
    }
}

fn render(scene: &Path, out: &Path, gpu: bool) -> anyhow::Result<()> {
    let (scene, out) = (scene.display().to_string(), out.display().to_string());
    let mut argv = vec![
        "parallax",
        "lightfield",
        "render",
        "--hci",
        &scene,
        "--disp-range",
        "0,6",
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
fn lightfield_gpu_flag_without_the_feature_says_so() {
    let dir = tempdir("nofeature");
    let out = dir.join("out");
    let err = render(&dir.join("no-scene"), &out, true)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("--gpu") && err.contains("features gpu"),
        "unexpected error: {err}"
    );
    assert!(!out.exists(), "worked despite the error");
}

/// The kernels' parity (recon/src/lightfield/gpu.rs) allows 0.1 % of pixels a different
/// sample set; written as 8-bit PNG the rest differ by at most one rounding step.
#[cfg(feature = "gpu")]
const MAX_DN: i32 = 1;
#[cfg(feature = "gpu")]
const MAX_DIFFERENT_FRAC: f64 = 1e-3;

#[cfg(feature = "gpu")]
#[test]
fn lightfield_gpu_render_matches_the_cpu_render() {
    let dir = tempdir("parity");
    let scene = dir.join("scene");
    std::fs::create_dir_all(&scene).unwrap();
    write_scene(&scene);
    let (cpu, gpu) = (dir.join("cpu"), dir.join("gpu"));
    if let Err(e) = render(&scene, &gpu, true) {
        let msg = format!("{e:#}");
        if std::env::var("PARALLAX_REQUIRE_GPU").as_deref() == Ok("1")
            || !msg.contains("no GPU adapter")
        {
            panic!("lightfield render --gpu failed: {msg}");
        }
        eprintln!("skipping: {msg}");
        return;
    }
    render(&scene, &cpu, false).unwrap();
    let read = |d: &Path| read_png(&d.join("view.png")).unwrap().to_unit_f32();
    let (a, b) = (read(&cpu), read(&gpu));
    assert_eq!(
        (a.width, a.height, a.channels),
        (b.width, b.height, b.channels)
    );
    let ch = a.channels as usize;
    let (mut worst, mut differ) = (0i32, 0usize);
    for (p, q) in a.data.chunks_exact(ch).zip(b.data.chunks_exact(ch)) {
        let d = p
            .iter()
            .zip(q)
            .map(|(x, y)| ((x * 255.0).round() as i32 - (y * 255.0).round() as i32).abs())
            .max()
            .unwrap();
        worst = worst.max(d);
        differ += usize::from(d > MAX_DN);
    }
    let n = (a.width * a.height) as f64;
    eprintln!("{differ} of {n} pixels differ by > {MAX_DN} DN (worst {worst})");
    assert!(
        differ as f64 <= MAX_DIFFERENT_FRAC * n,
        "{differ} of {n} pixels differ by > {MAX_DN} DN (worst {worst})"
    );
}
