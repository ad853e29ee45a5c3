//! Issue 13 acceptance: no input file under 10 MB makes a command use more than 1 GB or run
//! longer than 60 s before refusing. Each bomb is fed to the real `parallax` binary in a child
//! process under `setrlimit` (address space and CPU time); the child must exit with a clear
//! refusal, not be killed by a limit or abort on a failed allocation.
//!
//! Bombs: a PNG declaring 20000 × 20000 pixels (recon and Stray ingest), a zip entry inflating
//! 1000:1 (`.r3d` ingest), an all-zero `transform_matrix` (recon).

use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Address-space limit of the child: the acceptance bound.
const AS_LIMIT_BYTES: u64 = 1 << 30;
/// CPU-time limit of the child, s: the acceptance bound (SIGXCPU past it).
const CPU_LIMIT_S: u64 = 60;
/// Largest bomb file: the acceptance bound on input size.
const MAX_BOMB_BYTES: u64 = 10 << 20;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("parallax-bomb-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `parallax args…` under the limits and returns its output.
fn run_limited(args: &[&std::ffi::OsStr]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_parallax"));
    cmd.args(args)
        // glibc reserves 64 MB of address space per malloc arena; keep that out of the budget.
        .env("MALLOC_ARENA_MAX", "2")
        .env("RAYON_NUM_THREADS", "2");
    // SAFETY: only async-signal-safe calls (setrlimit) between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            for (res, v) in [
                (libc::RLIMIT_AS, AS_LIMIT_BYTES),
                (libc::RLIMIT_CPU, CPU_LIMIT_S),
            ] {
                let lim = libc::rlimit {
                    rlim_cur: v,
                    rlim_max: v,
                };
                if libc::setrlimit(res, &lim) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
            }
            Ok(())
        });
    }
    cmd.output().unwrap()
}

/// The child exited by itself (not killed by a signal), non-zero, saying `want`.
fn assert_refused(what: &str, out: &Output, want: &[&str]) {
    use std::os::unix::process::ExitStatusExt;
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.signal().is_none(),
        "{what}: killed by signal {:?} (a limit was hit):\n{err}",
        out.status.signal()
    );
    assert!(!out.status.success(), "{what}: accepted the bomb");
    assert!(
        !err.contains("panicked") && !err.contains("memory allocation"),
        "{what}: {err}"
    );
    for w in want {
        assert!(err.contains(w), "{what}: stderr lacks `{w}`:\n{err}");
    }
}

fn small(p: &Path) {
    let n = std::fs::metadata(p).unwrap().len();
    assert!(n < MAX_BOMB_BYTES, "{}: {n} bytes", p.display());
}

/// A grey PNG declaring `w` × `h` with a few KB of real zlib data.
fn png_declaring(w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().unwrap();
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
        // 8 MB of zero rows: deflates to ~8 KB.
        z.write_all(&vec![0u8; 8 << 20]).unwrap();
        wr.write_chunk(png::chunk::IDAT, &z.finish().unwrap())
            .unwrap();
    }
    out
}

fn transforms(dir: &Path, matrix: &str) {
    let text = format!(
        r#"{{"fl_x": 500, "fl_y": 500, "cx": 10000, "cy": 10000,
            "frames": [{{"file_path": "a.png", "transform_matrix": {matrix}}}]}}"#
    );
    std::fs::write(dir.join("transforms.json"), text).unwrap();
}

const IDENTITY: &str = "[[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]";

#[test]
fn recon_refuses_a_png_declaring_20000_squared() {
    let d = tmp("recon-png");
    let ds = d.join("ds");
    std::fs::create_dir_all(&ds).unwrap();
    std::fs::write(ds.join("a.png"), png_declaring(20000, 20000)).unwrap();
    small(&ds.join("a.png"));
    transforms(&ds, IDENTITY);
    let out = run_limited(&[
        "recon".as_ref(),
        "--dataset".as_ref(),
        ds.as_os_str(),
        "--out".as_ref(),
        d.join("out").as_os_str(),
    ]);
    assert_refused("recon, 20000² PNG", &out, &["a.png", "pixel budget"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn recon_refuses_an_all_zero_transform_matrix() {
    let d = tmp("recon-zero");
    let ds = d.join("ds");
    std::fs::create_dir_all(&ds).unwrap();
    std::fs::write(ds.join("a.png"), png_declaring(64, 48)).unwrap();
    transforms(&ds, "[[0,0,0,0],[0,0,0,0],[0,0,0,0],[0,0,0,0]]");
    let out = run_limited(&[
        "recon".as_ref(),
        "--dataset".as_ref(),
        ds.as_os_str(),
        "--out".as_ref(),
        d.join("out").as_os_str(),
    ]);
    assert_refused(
        "recon, zero matrix",
        &out,
        &["transforms.json", "frame 0", "transform_matrix"],
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn r3d_ingest_refuses_a_zip_bomb() {
    let d = tmp("r3d");
    let cap = parallax_sim::phone_export::PhoneCapture::synthetic(&Default::default());
    let good = d.join("good.r3d");
    parallax_sim::phone_export::write_r3d(&cap, &good).unwrap();
    // The same archive with a 256 MB entry of zeros (~250 KB deflated, 1000:1) in place of
    // frame 0's depth.
    let mut src = zip::ZipArchive::new(std::fs::File::open(&good).unwrap()).unwrap();
    let bomb = d.join("bomb.r3d");
    let mut dst = zip::ZipWriter::new(std::fs::File::create(&bomb).unwrap());
    for i in 0..src.len() {
        let mut f = src.by_index(i).unwrap();
        let name = f.name().to_string();
        dst.start_file(name.as_str(), zip::write::SimpleFileOptions::default())
            .unwrap();
        if name == "rgbd/0.depth" {
            let chunk = vec![0u8; 1 << 20];
            for _ in 0..256 {
                dst.write_all(&chunk).unwrap();
            }
        } else {
            std::io::copy(&mut f, &mut dst).unwrap();
        }
    }
    dst.finish().unwrap();
    small(&bomb);
    let out = run_limited(&[
        "ingest".as_ref(),
        "--format".as_ref(),
        "r3d".as_ref(),
        "--input".as_ref(),
        bomb.as_os_str(),
        "--out".as_ref(),
        d.join("out").as_os_str(),
    ]);
    assert_refused("r3d zip bomb", &out, &["rgbd/0.depth", "ratio"]);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn stray_ingest_refuses_a_png_declaring_20000_squared() {
    let d = tmp("stray");
    let cap = parallax_sim::phone_export::PhoneCapture::synthetic(&Default::default());
    let input = d.join("in");
    parallax_sim::phone_export::write_stray(&cap, &input).unwrap();
    std::fs::write(input.join("depth/000000.png"), png_declaring(20000, 20000)).unwrap();
    let out = run_limited(&[
        "ingest".as_ref(),
        "--format".as_ref(),
        "stray".as_ref(),
        "--input".as_ref(),
        input.as_os_str(),
        "--out".as_ref(),
        d.join("out").as_os_str(),
    ]);
    assert_refused("stray 20000² PNG", &out, &["000000.png", "pixel budget"]);
    let _ = std::fs::remove_dir_all(&d);
}
