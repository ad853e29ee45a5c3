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

/// Peak resident memory a `session check` of a one-frame recording may reach whatever its
/// `.pxc` file claims: the binary's own baseline (~20 MB) plus the file read whole (< 10 MB),
/// with room for the allocator; the bombs below claim 1.15 GB and 128 MB.
const PXC_CHECK_PEAK_RSS_BYTES: u64 = 128 << 20;

/// Runs `parallax args…` under the limits, waits with `wait4` for its own peak RSS, and
/// returns (exit status, stdout + stderr, peak RSS in bytes).
fn run_limited_rss(
    args: &[&std::ffi::OsStr],
    log: &Path,
) -> (std::process::ExitStatus, String, u64) {
    use std::os::unix::process::ExitStatusExt;
    let out = std::fs::File::create(log).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_parallax"));
    cmd.args(args)
        .env("MALLOC_ARENA_MAX", "2")
        .env("RAYON_NUM_THREADS", "2")
        .stdout(out.try_clone().unwrap())
        .stderr(out);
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
    // Reaped by `wait4` below (for its rusage), not by `Child::wait`.
    #[allow(clippy::zombie_processes)]
    let child = cmd.spawn().unwrap();
    let mut status = 0;
    // SAFETY: rusage is plain data; wait4 fills it for this child only.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = child.id() as libc::pid_t;
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
    assert_eq!(r, pid, "wait4: {}", std::io::Error::last_os_error());
    let text = std::fs::read_to_string(log).unwrap();
    // ru_maxrss is in KiB on Linux.
    (
        std::process::ExitStatus::from_raw(status),
        text,
        ru.ru_maxrss as u64 * 1024,
    )
}

/// A one-camera GREY8 40x30 recording with one Rice frame; returns (session dir, frame file).
fn pxc_recording(root: &Path) -> (PathBuf, PathBuf) {
    use parallax::record::{ImageEncoding, SessionOptions, SessionWriter};
    use parallax_capture::{CloseReason, FrameTiming, Frameset, Member};
    use parallax_core::{Frame, FrameFlags, Payload, PixelFormat, Rig};
    let rig = Rig::parse(
        "[rig]\nid = \"bomb\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\n\
         rate_hz = 10.0\n\n[storage]\nroot = \"sessions\"\nmin_free_mb = 0\n\n[[camera]]\n\
         id = \"c0\"\nbackend = \"sim\"\nserial = \"B0\"\nresolution = [40, 30]\n\
         pixel_format = \"GREY8\"\nfps = 10.0\nexposure_us = 1000.0\n",
        "bomb.toml",
    )
    .unwrap();
    let opts = SessionOptions {
        id: Some("b".into()),
        encoding: ImageEncoding::Rice,
        direct_io: false,
        ..Default::default()
    };
    let mut w = SessionWriter::create(root, &rig, &opts).unwrap();
    let frame = Frame {
        camera_id: "c0".into(),
        sequence: 0,
        trigger_seq: Some(0),
        device_ns: 0,
        host_mono_ns: 0,
        realtime_ns: 0,
        exposure_us: 1000.0,
        gain_db: 0.0,
        flags: FrameFlags::TS_MID_EXPOSURE,
        pixel_format: PixelFormat::Grey8,
        width: 40,
        height: 30,
        payload: Payload::Bytes((0..1200).map(|i| (i % 251) as u8).collect()),
    };
    let set = Frameset {
        index: 0,
        trigger_seq: Some(0),
        ref_ns: 0,
        members: vec![Some(Member {
            time_ns: 0,
            from_device_clock: false,
            timing: FrameTiming {
                sequence: 0,
                trigger_seq: Some(0),
                device_ns: 0,
                host_mono_ns: 0,
                bad: false,
                restarted: false,
            },
            item: frame,
        })],
        skew_ns: 0,
        closed_by: CloseReason::Complete,
    };
    w.write_frameset(&set).unwrap();
    w.finish("test").unwrap();
    let dir = root.join("b");
    let file = dir.join("cams/c0/00000000.pxc");
    assert!(file.is_file(), "{}", file.display());
    (dir, file)
}

/// A PXC1 header: codec, bytes per sample, channels, width, height.
fn pxc_header(codec: u8, sample_bytes: u8, channels: u8, w: u32, h: u32) -> Vec<u8> {
    let mut b = b"PXC1".to_vec();
    b.extend_from_slice(&[codec, sample_bytes, channels, 0]);
    b.extend_from_slice(&w.to_le_bytes());
    b.extend_from_slice(&h.to_le_bytes());
    b
}

/// An LZ4 block that decodes to `n` zero bytes: one literal, one match of offset 1 whose length
/// runs on in 255-byte extension steps (LZ4's ~255:1 best case), then the 5 closing literals.
fn lz4_zeros(n: usize) -> Vec<u8> {
    let ml = n - 6; // 1 literal + match + 5 final literals
    let mut b = vec![0x1F, 0x00, 0x01, 0x00];
    let mut rest = ml - 4 - 15;
    while rest >= 255 {
        b.push(255);
        rest -= 255;
    }
    b.push(rest as u8);
    b.push(0x50);
    b.extend_from_slice(&[0; 5]);
    b
}

/// Issue 16: `.pxc` bombs in a recording, checked by `parallax session check` under the
/// address-space limit: a header claiming an image over the pixel budget, an LZ4 payload of
/// 4.5 MB that would really decode to 1.15 GB (12000² × 4 channels × 16 bits: inside the pixel
/// budget and LZ4's ratio bound, but not the 40x30 GREY8 frame the row declares), and a Rice
/// one that would decode to 128 MB (8 MB of codes). Each is reported unreadable naming the file, the child
/// exits by itself, and its peak RSS stays bounded.
#[test]
fn session_check_refuses_pxc_bombs_with_bounded_memory() {
    let lz4 = {
        let mut b = pxc_header(2, 2, 4, 12_000, 12_000);
        b.extend(lz4_zeros(12_000 * 12_000 * 4 * 2));
        b
    };
    let rice = {
        // 8000² 16-bit samples: Rice's floor of one bit per sample is 8 MB of codes, which
        // the header check accepts, for 128 MB of samples.
        let mut b = pxc_header(1, 2, 1, 8_000, 8_000);
        b.extend(vec![0xFFu8; 8_000 * 8_000 / 8]);
        b
    };
    let cases: [(&str, Vec<u8>, &[&str]); 3] = [
        (
            "header over the pixel budget",
            pxc_header(1, 1, 1, 20_000, 20_000),
            &["pixel budget"],
        ),
        (
            "LZ4 to 1.15 GB",
            lz4,
            &["PXC header declares 12000x12000", "GREY8 40x30"],
        ),
        (
            "Rice to 128 MB",
            rice,
            &["PXC header declares 8000x8000", "GREY8 40x30"],
        ),
    ];
    for (what, bytes, want) in cases {
        let root = tmp(&format!("pxc-{}", what.len()));
        let (dir, file) = pxc_recording(&root);
        std::fs::write(&file, &bytes).unwrap();
        small(&file);
        let (status, text, rss) = run_limited_rss(
            &[
                "session".as_ref(),
                "check".as_ref(),
                dir.as_os_str(),
                "--dry-run".as_ref(),
            ],
            &root.join("log.txt"),
        );
        use std::os::unix::process::ExitStatusExt;
        eprintln!(
            "{what}: exit {status:?}, peak RSS {:.1} MB",
            rss as f64 / 1e6
        );
        assert!(
            status.signal().is_none(),
            "{what}: killed by signal {:?} (a limit was hit):\n{text}",
            status.signal()
        );
        assert_eq!(
            status.code(),
            Some(1),
            "{what}: session check must report it unclean:\n{text}"
        );
        assert!(
            !text.contains("panicked") && !text.contains("memory allocation"),
            "{what}: {text}"
        );
        for w in want
            .iter()
            .chain(&["cams/c0/00000000.pxc", "unreadable: 1"])
        {
            assert!(text.contains(w), "{what}: output lacks `{w}`:\n{text}");
        }
        assert!(
            rss <= PXC_CHECK_PEAK_RSS_BYTES,
            "{what}: peak RSS {rss} bytes > {PXC_CHECK_PEAK_RSS_BYTES}"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
