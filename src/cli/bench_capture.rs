//! `parallax bench capture`: the live pipeline on N simulated cameras (default 16 x 1920x1080
//! GREY8 at 30 fps, software trigger).
//!
//! Phase 1 (real time, recording raw to `--storage`): sustained framesets/s, drops by reason,
//! trigger-to-complete-frameset latency p50/p99, process CPU per camera, recording throughput,
//! and beside it a `dd` write of the same number of bytes to the same directory.
//! Phase 2 (virtual run, not recording): `--virtual-minutes` of rig-clock time at
//! `--virtual-speed` x real time; peak resident memory (VmHWM) over the whole process.
//!
//! Frames come from a cached-pattern source (one memcpy per frame), so the numbers measure the
//! pipeline, not the simulator's renderer.

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use clap::Args;
use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::Rig;
use parallax_sim::rig::{FrameSource, RenderRequest};

use crate::capture::pipeline::{Pipeline, PipelineConfig, PipelineStatus};
use crate::capture::registry::open_rig;
use crate::record::{ImageEncoding, SessionOptions};

#[derive(Args, Debug)]
pub struct BenchCaptureArgs {
    #[arg(long, default_value_t = 16)]
    pub cameras: usize,
    #[arg(long, default_value_t = 1920)]
    pub width: u32,
    #[arg(long, default_value_t = 1080)]
    pub height: u32,
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Real-time recording phase, seconds.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Virtual run length, minutes of rig-clock time (0 skips phase 2).
    #[arg(long, default_value_t = 10.0)]
    pub virtual_minutes: f64,
    /// Virtual run speed, multiples of real time.
    #[arg(long, default_value_t = 1.0)]
    pub virtual_speed: f64,
    /// Where the recording and the dd file go (removed afterwards).
    #[arg(long, default_value = "/tmp/parallax-bench")]
    pub storage: PathBuf,
}

/// One cached GREY8 image per camera, cloned for every frame.
struct CachedSource {
    frames: Vec<Vec<u8>>,
}

impl FrameSource for CachedSource {
    fn supports(&self, f: PixelFormat) -> bool {
        f == PixelFormat::Grey8
    }
    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        Payload::Bytes(self.frames[req.camera_index % self.frames.len()].clone())
    }
}

fn bench_rig(a: &BenchCaptureArgs) -> anyhow::Result<Rig> {
    let mut t = format!(
        "[rig]\nid = \"bench-{n}\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\nrate_hz = {fps}\n\n",
        n = a.cameras,
        fps = a.fps
    );
    let exposure_us = (0.5e6 / a.fps).min(5000.0);
    for i in 0..a.cameras {
        t += &format!(
            "[[camera]]\nid = \"cam{i:02}\"\nbackend = \"sim\"\nserial = \"BENCH-{i:04}\"\nresolution = [{}, {}]\n\
             pixel_format = \"GREY8\"\nfps = {}\nexposure_us = {exposure_us}\n\n",
            a.width, a.height, a.fps
        );
    }
    t += "[sim]\nseed = 1\ntrigger_latency_us = 100.0\ntrigger_jitter_us = 20.0\nhost_latency_us = 3000.0\nhost_jitter_us = 300.0\n";
    Ok(Rig::parse(&t, "bench-rig.toml")?)
}

fn source(a: &BenchCaptureArgs) -> Box<dyn FrameSource> {
    let n = (a.width * a.height) as usize;
    Box::new(CachedSource {
        frames: (0..a.cameras)
            .map(|c| (0..n).map(|i| ((i + c * 17) % 251) as u8).collect())
            .collect(),
    })
}

/// Process user + system CPU time, seconds.
fn cpu_secs() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: valid out-pointer.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// Peak resident set size, bytes (VmHWM).
fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn ms(ns: Option<i64>) -> String {
    ns.map_or("-".into(), |v| format!("{:.2} ms", v as f64 * 1e-6))
}

fn drop_diff(a: &PipelineStatus, b: &PipelineStatus) -> String {
    let mut parts = Vec::new();
    for (k, v) in &b.frames_dropped {
        let d = v - a.frames_dropped.get(k).copied().unwrap_or(0);
        if d > 0 {
            parts.push(format!("{k}={d}"));
        }
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(" ")
    }
}

pub fn run(a: BenchCaptureArgs) -> anyhow::Result<()> {
    let rig = bench_rig(&a)?;
    let frame_bytes = (a.width * a.height) as f64;
    println!(
        "bench capture: {} cameras {}x{} GREY8 @ {} fps ({:.0} MB/s offered), storage {}",
        a.cameras,
        a.width,
        a.height,
        a.fps,
        frame_bytes * a.cameras as f64 * a.fps / 1e6,
        a.storage.display()
    );
    std::fs::create_dir_all(&a.storage)?;

    // Phase 1: real time, recording raw.
    let cfg = PipelineConfig::new(&rig, a.storage.clone());
    let p = Pipeline::start(rig.clone(), open_rig(&rig, Some(source(&a)))?, cfg)?;
    std::thread::sleep(Duration::from_secs(1)); // let clocks and queues settle
    let id = format!("bench-{}", std::process::id());
    p.start_recording(&SessionOptions {
        id: Some(id.clone()),
        encoding: ImageEncoding::Raw,
        ..Default::default()
    })?;
    let (s0, c0, t0) = (p.status(), cpu_secs(), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(a.seconds));
    let (s1, c1, wall) = (p.status(), cpu_secs(), t0.elapsed().as_secs_f64());
    let rec = s1.recording.clone();
    let summary = p.stop_recording()?;
    p.shutdown();
    let sets = (s1.framesets_complete - s0.framesets_complete) as f64;
    let incomplete = s1.framesets_incomplete - s0.framesets_incomplete;
    let frames = (s1.frames_total - s0.frames_total) as f64;
    let bytes = rec.map_or(0, |r| r.bytes_written);
    let rec_mb_s = bytes as f64 / wall / 1e6;
    println!("phase 1: {wall:.1} s real time, recording raw");
    println!(
        "  framesets/s complete {:.2} (target {}), incomplete {incomplete}, frames/s {:.1}",
        sets / wall,
        a.fps,
        frames / wall
    );
    println!("  drops: {}", drop_diff(&s0, &s1));
    println!(
        "  trigger -> frameset complete latency p50 {} p99 {}",
        ms(s1.latency_p50_ns),
        ms(s1.latency_p99_ns)
    );
    println!(
        "  CPU: process {:.0}% of one core, {:.1}% per camera",
        (c1 - c0) / wall * 100.0,
        (c1 - c0) / wall * 100.0 / a.cameras as f64
    );
    println!(
        "  recording: {} framesets, {:.1} MB written, {rec_mb_s:.1} MB/s",
        summary.framesets_written,
        bytes as f64 / 1e6
    );
    let session_dir = a.storage.join(&id);
    let _ = std::fs::remove_dir_all(&session_dir);

    // dd of the same size, same directory, flushed like our periodic syncs.
    if bytes > 0 {
        let dd_path = a.storage.join("dd.bin");
        let bs = 4 << 20;
        let count = bytes.div_ceil(bs);
        let t = Instant::now();
        let st = Command::new("dd")
            .arg("if=/dev/zero")
            .arg(format!("of={}", dd_path.display()))
            .arg(format!("bs={bs}"))
            .arg(format!("count={count}"))
            .arg("conv=fdatasync")
            .stderr(std::process::Stdio::null())
            .status();
        let dd_s = t.elapsed().as_secs_f64();
        let _ = std::fs::remove_file(&dd_path);
        match st {
            Ok(s) if s.success() => {
                let dd_mb_s = (count * bs) as f64 / dd_s / 1e6;
                println!(
                    "  dd same size: {:.1} MB in {dd_s:.2} s = {dd_mb_s:.1} MB/s; recorder/dd = {:.2}",
                    (count * bs) as f64 / 1e6,
                    rec_mb_s / dd_mb_s
                );
            }
            _ => println!("  dd: could not run"),
        }
    }

    // Phase 2: virtual run for peak memory.
    if a.virtual_minutes > 0.0 {
        let mut cfg = PipelineConfig::new(&rig, a.storage.clone());
        cfg.speed = a.virtual_speed;
        let p = Pipeline::start(rig.clone(), open_rig(&rig, Some(source(&a)))?, cfg)?;
        let s0 = p.status();
        let t = Instant::now();
        let target_ns = (a.virtual_minutes * 60e9) as i64;
        let mut peak_queue = 0;
        loop {
            std::thread::sleep(Duration::from_millis(200));
            let s = p.status();
            peak_queue = peak_queue.max(s.frame_queue_depth);
            if s.clock_ns - s0.clock_ns >= target_ns {
                break;
            }
        }
        let s1 = p.status();
        p.shutdown();
        println!(
            "phase 2: {:.1} virtual minutes in {:.1} s real ({:.1}x)",
            (s1.clock_ns - s0.clock_ns) as f64 / 60e9,
            t.elapsed().as_secs_f64(),
            (s1.clock_ns - s0.clock_ns) as f64 * 1e-9 / t.elapsed().as_secs_f64()
        );
        println!(
            "  framesets complete {} incomplete {}, drops: {}, peak frame queue {peak_queue}",
            s1.framesets_complete - s0.framesets_complete,
            s1.framesets_incomplete - s0.framesets_incomplete,
            drop_diff(&s0, &s1)
        );
    }
    match peak_rss_bytes() {
        Some(b) => println!(
            "peak resident memory (VmHWM, whole run): {:.0} MB",
            b as f64 / 1e6
        ),
        None => println!("peak resident memory: unavailable"),
    }
    println!(
        "reproduce: parallax bench capture --cameras {} --width {} --height {} --fps {} --seconds {} --virtual-minutes {} --virtual-speed {} --storage {}",
        a.cameras,
        a.width,
        a.height,
        a.fps,
        a.seconds,
        a.virtual_minutes,
        a.virtual_speed,
        a.storage.display()
    );
    Ok(())
}
