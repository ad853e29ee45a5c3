//! `parallax bench capture`: the live pipeline on N simulated cameras (default 16 x 1920x1080
//! GREY8 at 30 fps, software trigger), in six phases:
//!
//! 1. **Capture path, null sink** (real time, `--seconds`): cameras → grouping → writer queue →
//!    a writer that discards. Sustained framesets/s, drops by reason, trigger-to-complete
//!    latency p50/p99, process CPU per camera: what the pipeline sustains without a disk.
//! 2. **Recorder vs `dd`, like for like**, in both I/O modes: the session writer stores
//!    `--compare-mb` of raw framesets as fast as it can and flushes them to stable storage at the
//!    end (its own periodic `syncfs` included); `dd` writes the same bytes in frame-sized blocks
//!    the same way — buffered: through the page cache, `conv=fdatasync`; direct: `O_DIRECT`
//!    (`oflag=direct conv=fdatasync`). Both times run from the first write to data on disk.
//!    `--repeats` pairs per mode, run back to back with the order inside a pair alternating;
//!    the disk is shared with other jobs and its speed swings 2x within a minute, so the
//!    figure reported is the **median of the per-pair ratios** (each ratio compares two runs
//!    seconds apart), beside the ratio of the medians and the range.
//! 3. **Recording at the offered rate** (real time, `--seconds`, raw to `--storage`, direct I/O
//!    unless `--buffered`): when the
//!    offered rate exceeds the disk, the backpressure policy drops whole framesets at the writer
//!    queue and counts them; triggering and capture must not drop anything.
//! 4. **Virtual run** (`--virtual-minutes` of rig-clock time at `--virtual-speed` x real time,
//!    recording to the null sink): resident memory sampled once per virtual minute, and the
//!    peak over the phase (VmHWM reset before it).
//!
//! 5. **Codecs** (`--codec-repeats`, 0 skips): every lossless candidate on the simulator's and
//!    on real images, GREY8 / GREY16 / Bayer: ratio, encode and decode MB/s per core measured
//!    single-threaded (see [`super::bench_codec`]), with the load average.
//! 6. **Rates beyond the disk** (`--disk-mb-s`, 0 skips): the recorder's writes capped at that
//!    rate (a rate-limited writer: [`SessionOptions::write_limit_mb_s`]), and for each encoding
//!    the largest rig (cameras at `--width` x `--height` x `--fps`, frames from the
//!    simulator's noisy board renders or tiled real images, `--ladder-images`) recorded for
//!    `--ladder-seconds` with zero drops while the writer keeps pace; then the goal rig
//!    (`--cameras`) per encoding with what limited it (disk bytes or CPU).
//!
//! Frames come from a pool of pre-filled buffers that the pipeline hands back when it is done
//! with them (as a camera driver re-queues its DMA buffers), so the simulated cameras cost no
//! copy or allocation once the pool is warm; the pool's copies are counted and printed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use parallax_core::frame::{Payload, PixelFormat};
use parallax_core::{Frame, FrameFlags, Rig};
use parallax_sim::rig::{FrameSource, RenderRequest};

use crate::capture::pipeline::{
    FrameRecycler, Pipeline, PipelineConfig, PipelineStatus, RecordSink,
};
use crate::capture::registry::open_rig;
use crate::capture::{CloseReason, FrameTiming, Frameset, Member};
use crate::record::{ImageEncoding, SessionOptions, SessionWriter};

#[derive(Args, Debug, Clone)]
pub struct BenchCaptureArgs {
    #[arg(long, default_value_t = 16)]
    pub cameras: usize,
    #[arg(long, default_value_t = 1920)]
    pub width: u32,
    #[arg(long, default_value_t = 1080)]
    pub height: u32,
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Length of each real-time phase (1 and 3), seconds.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Bytes per recorder-vs-dd run (phase 2), MB (0 skips phase 2).
    #[arg(long, default_value_t = 1000.0)]
    pub compare_mb: f64,
    /// Recorder/dd pairs per I/O mode in phase 2 (the disk is noisy: the headline is the
    /// median of the per-pair ratios).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Virtual run length, minutes of rig-clock time (0 skips phase 4).
    #[arg(long, default_value_t = 10.0)]
    pub virtual_minutes: f64,
    /// Virtual run speed, multiples of real time.
    #[arg(long, default_value_t = 10.0)]
    pub virtual_speed: f64,
    /// Record phase 3 with buffered writes instead of direct I/O.
    #[arg(long)]
    pub buffered: bool,
    /// Where the recordings and the dd files go (removed afterwards).
    #[arg(long, default_value = "/tmp/parallax-bench")]
    pub storage: PathBuf,
    /// Timed repeats per cell of the codec table (phase 5; 0 skips it).
    #[arg(long, default_value_t = 3)]
    pub codec_repeats: usize,
    /// Disk speed emulated in phase 6, MB/s (0 skips it).
    #[arg(long, default_value_t = 300.0)]
    pub disk_mb_s: f64,
    /// Length of each recording of phase 6, seconds.
    #[arg(long, default_value_t = 10.0)]
    pub ladder_seconds: f64,
    /// What the cameras show in phase 6.
    #[arg(long, value_enum, default_value_t = LadderImages::Sim)]
    pub ladder_images: LadderImages,
    /// Largest camera count phase 6 tries.
    #[arg(long, default_value_t = 32)]
    pub max_cameras: usize,
    /// Real images for phases 5 and 6 (default: `../shared/bench/real/images` from the
    /// workspace root).
    #[arg(long)]
    pub real_images: Option<PathBuf>,
}

/// Frame content of phase 6.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LadderImages {
    /// The simulator's board, rendered with blur and sensor noise (a few poses).
    Sim,
    /// Real 8-bit camera frames (Bouguet's TIFFs), tiled to the frame size.
    Real,
}

/// Camera counts phase 6 tries, in order, up to `--max-cameras`.
const LADDER_CAMERAS: [usize; 9] = [1, 2, 4, 6, 8, 12, 16, 24, 32];

/// Distinct frames the phase-6 pool renders (cameras share them round-robin): enough that the
/// encoder does not see one image only, few enough to render in seconds.
const LADDER_DISTINCT_FRAMES: usize = 4;

/// Share of the framesets triggered inside a phase-6 window that the writer must have stored
/// *within* the window (queued ones do not count). A writer that keeps up lags by the one or
/// two framesets in flight (< 1 % of 300); one that falls 2 % behind would hide in the writer
/// queue for a while without dropping, and this catches it.
const KEPT_PACE_PCT: f64 = 98.0;

/// Free buffers kept per camera. The pool holds at most what was in flight at once, which the
/// pipeline's bounded queues already cap (~3 x 256 MB); this only guards against a bug there.
const POOL_MAX_PER_CAMERA: usize = 128;

/// Share of the triggered framesets (percent) a recording phase must store to count as having
/// stored every one (the last trigger's frameset may still be in flight when the phase ends).
const STORED_ALL_PCT: f64 = 99.0;

/// Pre-filled GREY8 buffers, one pattern per camera; buffers come back through the
/// pipeline's recycler and are handed out again without being touched.
struct FramePool {
    patterns: Vec<Vec<u8>>,
    free: Vec<Mutex<Vec<Vec<u8>>>>,
    camera_index: HashMap<String, usize>,
    /// Buffers filled by copying a pattern (pool misses).
    copies: AtomicU64,
    /// Buffers handed out.
    taken: AtomicU64,
}

impl FramePool {
    fn new(rig: &Rig, width: u32, height: u32) -> FramePool {
        let n = (width * height) as usize;
        let ramps = (0..rig.cameras.len())
            .map(|c| (0..n).map(|i| ((i + c * 17) % 251) as u8).collect())
            .collect();
        FramePool::with_patterns(rig, ramps)
    }

    /// A pool whose camera `c` shows `images[c % images.len()]` (each `width * height` bytes).
    fn with_patterns(rig: &Rig, images: Vec<Vec<u8>>) -> FramePool {
        FramePool {
            patterns: (0..rig.cameras.len())
                .map(|c| images[c % images.len().max(1)].clone())
                .collect(),
            free: rig.cameras.iter().map(|_| Mutex::new(Vec::new())).collect(),
            camera_index: rig
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| (c.id.clone(), i))
                .collect(),
            copies: AtomicU64::new(0),
            taken: AtomicU64::new(0),
        }
    }

    fn take(&self, camera: usize) -> Vec<u8> {
        let c = camera % self.patterns.len();
        self.taken.fetch_add(1, Ordering::Relaxed);
        let reused = self.free[c].lock().ok().and_then(|mut f| f.pop());
        reused.unwrap_or_else(|| {
            self.copies.fetch_add(1, Ordering::Relaxed);
            self.patterns[c].clone()
        })
    }

    fn give(&self, frame: Frame) {
        let Payload::Bytes(b) = frame.payload else {
            return;
        };
        let Some(&c) = self.camera_index.get(&frame.camera_id) else {
            return;
        };
        // Only untouched buffers go back (a damaged frame would be truncated).
        if b.len() == self.patterns[c].len() && !frame.flags.is_bad() {
            if let Ok(mut f) = self.free[c].lock() {
                if f.len() < POOL_MAX_PER_CAMERA {
                    f.push(b);
                }
            }
        }
    }

    /// Bytes held in free buffers.
    fn free_bytes(&self) -> u64 {
        self.free
            .iter()
            .zip(&self.patterns)
            .map(|(f, p)| f.lock().map_or(0, |f| f.len() * p.len()) as u64)
            .sum()
    }

    fn counts(&self) -> (u64, u64) {
        (
            self.taken.load(Ordering::Relaxed),
            self.copies.load(Ordering::Relaxed),
        )
    }
}

struct PooledSource(Arc<FramePool>);

impl FrameSource for PooledSource {
    fn supports(&self, f: PixelFormat) -> bool {
        f == PixelFormat::Grey8
    }
    fn render(&mut self, req: &RenderRequest<'_>) -> Payload {
        Payload::Bytes(self.0.take(req.camera_index))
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

/// Process user + system CPU time, seconds.
fn cpu_secs() -> f64 {
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: valid out-pointer.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// A `/proc/self/status` field in bytes (`VmRSS`, `VmHWM`).
fn proc_status_bytes(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resets VmHWM to the current RSS (Linux `clear_refs` value 5).
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn mb(b: Option<u64>) -> String {
    b.map_or("-".into(), |b| format!("{:.0} MB", b as f64 / 1e6))
}

fn ms(ns: Option<i64>) -> String {
    ns.map_or("-".into(), |v| format!("{:.2} ms", v as f64 * 1e-6))
}

fn drop_diff(a: &PipelineStatus, b: &PipelineStatus) -> (u64, String) {
    let mut parts = Vec::new();
    let mut total = 0;
    for (k, v) in &b.frames_dropped {
        let d = v - a.frames_dropped.get(k).copied().unwrap_or(0);
        if d > 0 {
            total += d;
            parts.push(format!("{k}={d}"));
        }
    }
    let text = if parts.is_empty() {
        "none".into()
    } else {
        parts.join(" ")
    };
    (total, text)
}

fn dropped(a: &PipelineStatus, b: &PipelineStatus, reason: &str) -> u64 {
    b.frames_dropped.get(reason).copied().unwrap_or(0)
        - a.frames_dropped.get(reason).copied().unwrap_or(0)
}

fn start_pipeline(
    a: &BenchCaptureArgs,
    rig: &Rig,
    pool: &Arc<FramePool>,
    sink: RecordSink,
    speed: f64,
) -> anyhow::Result<Pipeline> {
    let mut cfg = PipelineConfig::new(rig, a.storage.clone());
    cfg.sink = sink;
    cfg.speed = speed;
    let p2 = pool.clone();
    cfg.recycle = Some(FrameRecycler(Arc::new(move |f| p2.give(f))));
    let source = Box::new(PooledSource(pool.clone()));
    Ok(Pipeline::start(
        rig.clone(),
        open_rig(rig, Some(source))?,
        cfg,
    )?)
}

/// What one real-time phase measured.
struct Phase {
    wall_s: f64,
    s0: PipelineStatus,
    s1: PipelineStatus,
    cpu_s: f64,
    /// Stop (queue drain + final flush), seconds.
    stop_s: f64,
    bytes: u64,
    framesets_written: u64,
    session_dir: PathBuf,
}

/// How a real-time phase records.
struct Recording {
    encoding: ImageEncoding,
    direct_io: bool,
    write_limit_mb_s: Option<f64>,
    seconds: f64,
}

fn real_time_phase(
    a: &BenchCaptureArgs,
    rig: &Rig,
    pool: &Arc<FramePool>,
    sink: RecordSink,
    rec_opts: &Recording,
    name: &str,
) -> anyhow::Result<Phase> {
    let p = start_pipeline(a, rig, pool, sink, 1.0)?;
    std::thread::sleep(Duration::from_secs(1)); // clocks, queues and the pool settle
    let id = format!("bench-{}-{name}", std::process::id());
    p.start_recording(&SessionOptions {
        id: Some(id.clone()),
        encoding: rec_opts.encoding,
        direct_io: rec_opts.direct_io,
        write_limit_mb_s: rec_opts.write_limit_mb_s,
        ..Default::default()
    })?;
    let (s0, c0, t0) = (p.status(), cpu_secs(), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(rec_opts.seconds));
    let (s1, c1, wall_s) = (p.status(), cpu_secs(), t0.elapsed().as_secs_f64());
    let t_stop = Instant::now();
    let summary = p.stop_recording()?;
    let stop_s = t_stop.elapsed().as_secs_f64();
    let rec = s1.recording.clone();
    p.shutdown();
    Ok(Phase {
        wall_s,
        cpu_s: c1 - c0,
        stop_s,
        bytes: rec.as_ref().map_or(0, |r| r.bytes_written),
        framesets_written: match sink {
            RecordSink::Disk => summary.framesets_written,
            RecordSink::Null => rec.map_or(0, |r| r.framesets_written),
        },
        session_dir: a.storage.join(&id),
        s0,
        s1,
    })
}

fn print_capture_figures(a: &BenchCaptureArgs, ph: &Phase) {
    let (s0, s1) = (&ph.s0, &ph.s1);
    let sets = (s1.framesets_complete - s0.framesets_complete) as f64;
    let incomplete = s1.framesets_incomplete - s0.framesets_incomplete;
    let frames = (s1.frames_total - s0.frames_total) as f64;
    println!(
        "  framesets/s complete {:.2} (trigger rate {}), incomplete {incomplete}, frames/s {:.1}",
        sets / ph.wall_s,
        a.fps,
        frames / ph.wall_s
    );
    println!("  drops: {}", drop_diff(s0, s1).1);
    println!(
        "  trigger -> frameset complete latency p50 {} p99 {}",
        ms(s1.latency_p50_ns),
        ms(s1.latency_p99_ns)
    );
    println!(
        "  CPU: process {:.0}% of one core, {:.1}% per camera",
        ph.cpu_s / ph.wall_s * 100.0,
        ph.cpu_s / ph.wall_s * 100.0 / a.cameras as f64
    );
}

/// The median (mean of the middle two for an even count); NaN for none.
fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Runs `dd` writing `count` blocks of `bs` bytes to `path` with `flags`; MB/s.
fn dd(path: &Path, bs: u64, count: u64, flags: &[&str]) -> anyhow::Result<f64> {
    let t = Instant::now();
    let st = Command::new("dd")
        .arg("if=/dev/zero")
        .arg(format!("of={}", path.display()))
        .arg(format!("bs={bs}"))
        .arg(format!("count={count}"))
        .args(flags)
        .stderr(Stdio::null())
        .status()
        .context("running dd")?;
    let secs = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(path);
    anyhow::ensure!(st.success(), "dd {} failed: {st}", flags.join(" "));
    Ok((bs * count) as f64 / secs / 1e6)
}

/// The session writer alone storing `framesets` raw framesets as fast as it can, from the
/// first write to the final flush; MB/s.
fn recorder_max(
    rig: &Rig,
    pool: &FramePool,
    root: &Path,
    framesets: u64,
    direct_io: bool,
) -> anyhow::Result<f64> {
    let id = format!("bench-{}-max", std::process::id());
    let opts = SessionOptions {
        id: Some(id.clone()),
        encoding: ImageEncoding::Raw,
        direct_io,
        ..Default::default()
    };
    let mut writer = SessionWriter::create(root, rig, &opts)?;
    let spec0 = &rig.cameras[0].settings;
    // The frames are built before the clock starts: this times storage, not the pool.
    let mut sets: Vec<Frameset<Frame>> = (0..framesets)
        .map(|k| Frameset {
            index: k,
            trigger_seq: Some(k),
            ref_ns: k as i64,
            members: (0..rig.cameras.len())
                .map(|c| {
                    let timing = FrameTiming {
                        sequence: k,
                        trigger_seq: Some(k),
                        device_ns: k as i64,
                        host_mono_ns: k as i64,
                        bad: false,
                        restarted: false,
                    };
                    Some(Member {
                        time_ns: k as i64,
                        from_device_clock: false,
                        timing,
                        item: Frame {
                            camera_id: rig.cameras[c].id.clone(),
                            sequence: k,
                            trigger_seq: Some(k),
                            device_ns: k as i64,
                            host_mono_ns: k as i64,
                            realtime_ns: k as i64,
                            exposure_us: spec0.exposure_us,
                            gain_db: 0.0,
                            flags: FrameFlags::TS_MID_EXPOSURE,
                            pixel_format: PixelFormat::Grey8,
                            width: spec0.width,
                            height: spec0.height,
                            payload: Payload::Bytes(pool.take(c)),
                        },
                    })
                })
                .collect(),
            skew_ns: 0,
            closed_by: CloseReason::Complete,
        })
        .collect();
    let t = Instant::now();
    for set in &sets {
        writer.write_frameset(set)?;
    }
    let bytes = writer.manifest().counts.bytes_written;
    writer.finish("benchmark")?;
    let secs = t.elapsed().as_secs_f64();
    for set in sets.drain(..) {
        for m in set.members.into_iter().flatten() {
            pool.give(m.item);
        }
    }
    let _ = std::fs::remove_dir_all(root.join(&id));
    Ok(bytes as f64 / secs / 1e6)
}

pub fn run(a: BenchCaptureArgs, out: &mut super::bench_out::BenchResults) -> anyhow::Result<()> {
    let rig = bench_rig(&a)?;
    let frame_bytes = u64::from(a.width) * u64::from(a.height);
    let offered_mb_s = frame_bytes as f64 * a.cameras as f64 * a.fps / 1e6;
    println!(
        "bench capture: {} cameras {}x{} GREY8 @ {} fps = {offered_mb_s:.0} MB/s offered, storage {}",
        a.cameras,
        a.width,
        a.height,
        a.fps,
        a.storage.display()
    );
    std::fs::create_dir_all(&a.storage)?;
    let pool = Arc::new(FramePool::new(&rig, a.width, a.height));

    let raw_at = |direct_io| Recording {
        encoding: ImageEncoding::Raw,
        direct_io,
        write_limit_mb_s: None,
        seconds: a.seconds,
    };
    if a.seconds > 0.0 {
        // Phase 1: the capture path without storage.
        let ph = real_time_phase(&a, &rig, &pool, RecordSink::Null, &raw_at(false), "null")?;
        println!(
            "phase 1: capture path, null sink, {:.1} s real time",
            ph.wall_s
        );
        print_capture_figures(&a, &ph);
        println!(
            "  writer (null sink): {:.2} framesets/s taken off its queue",
            ph.framesets_written as f64 / ph.wall_s
        );
        let _ = std::fs::remove_dir_all(&ph.session_dir);
        let (taken, copies) = pool.counts();
        println!("  frame pool: {taken} frames handed out, {copies} buffers filled by copying (warm-up and refills)");
    }

    // Phase 2: recorder vs dd, the same bytes the same way, in both I/O modes.
    let direct = !a.buffered;
    let mut dd_same_mode = None;
    if a.compare_mb > 0.0 && a.repeats > 0 {
        let set_bytes = frame_bytes * a.cameras as u64;
        let framesets = ((a.compare_mb * 1e6) / set_bytes as f64).ceil().max(1.0) as u64;
        let blocks = framesets * a.cameras as u64;
        println!(
            "phase 2: recorder vs dd, {framesets} framesets = {:.0} MB per run, flushed to disk at the end",
            (framesets * set_bytes) as f64 / 1e6
        );
        let dd_path = a.storage.join("dd.bin");
        // (mode, dd flags, direct, [(recorder, dd)] MB/s)
        type Pairs = Vec<(f64, f64)>;
        let mut modes: [(&str, Vec<&str>, bool, Pairs); 2] = [
            ("buffered", vec!["conv=fdatasync"], false, Vec::new()),
            (
                "direct",
                vec!["oflag=direct", "conv=fdatasync"],
                true,
                Vec::new(),
            ),
        ];
        for r in 0..a.repeats {
            for (name, flags, direct_io, pairs) in modes.iter_mut() {
                // Alternate which of the pair goes first, so a disk that speeds up or slows
                // down over the run favours neither.
                let dd_first = r % 2 == 1;
                let mut d = 0.0;
                if dd_first {
                    d = dd(&dd_path, frame_bytes, blocks, flags)?;
                }
                let rec = recorder_max(&rig, &pool, &a.storage, framesets, *direct_io)?;
                if !dd_first {
                    d = dd(&dd_path, frame_bytes, blocks, flags)?;
                }
                println!(
                    "  pair {} {name:<8}: recorder {rec:>5.0} MB/s   dd bs={frame_bytes} {:<28} {d:>5.0} MB/s   recorder/dd {:.2}{}",
                    r + 1,
                    flags.join(" "),
                    rec / d,
                    if dd_first { "  (dd first)" } else { "" }
                );
                pairs.push((rec, d));
            }
        }
        let mut curve = super::bench_out::Curve::new(
            "write-rate",
            "recorder against dd, the same bytes the same way",
            "pair",
            "MB/s (flushed to disk)",
            false,
        );
        curve.note = "Each pair runs the recorder and dd on the same bytes back to back (order \
                      alternating); dd is the reference the recorder's writer is held to."
            .into();
        for (name, _, _, pairs) in &modes {
            let pts = |k: usize| -> Vec<(f64, f64, String)> {
                pairs
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        super::bench_out::pt(
                            (i + 1) as f64,
                            if k == 0 { p.0 } else { p.1 },
                            format!("pair {}", i + 1),
                        )
                    })
                    .collect()
            };
            curve.series(&format!("recorder, {name}"), false, pts(0));
            curve.series(&format!("dd, {name} (reference)"), true, pts(1));
        }
        out.curve(curve);
        for (name, _, direct_io, pairs) in &modes {
            let ratios: Vec<f64> = pairs.iter().map(|(r, d)| r / d).collect();
            let recs: Vec<f64> = pairs.iter().map(|p| p.0).collect();
            let dds: Vec<f64> = pairs.iter().map(|p| p.1).collect();
            let (lo, hi) = ratios
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
                    (lo.min(x), hi.max(x))
                });
            println!(
                "  {name:<8}: recorder/dd median of {} per-pair ratios {:.2} (range {lo:.2}-{hi:.2}); \
                 medians: recorder {:.0} MB/s, dd {:.0} MB/s, ratio of medians {:.2}",
                ratios.len(),
                median(&ratios),
                median(&recs),
                median(&dds),
                median(&recs) / median(&dds)
            );
            if *direct_io == direct {
                dd_same_mode = Some(median(&dds));
            }
        }
    }

    if a.seconds > 0.0 {
        // Phase 3: recording at the offered rate.
        let mode = if direct { "direct I/O" } else { "buffered" };
        let ph = real_time_phase(&a, &rig, &pool, RecordSink::Disk, &raw_at(direct), "disk")?;
        let durable_mb_s = ph.bytes as f64 / (ph.wall_s + ph.stop_s) / 1e6;
        println!(
            "phase 3: recording raw ({mode}) at the offered rate, {:.1} s real time",
            ph.wall_s
        );
        print_capture_figures(&a, &ph);
        let writer_drops = dropped(&ph.s0, &ph.s1, "writer_queue_full");
        let (all_drops, _) = drop_diff(&ph.s0, &ph.s1);
        println!(
        "  recording: {} framesets ({:.2}/s), {:.0} MB, {durable_mb_s:.0} MB/s to stable storage \
         (stop + final flush {:.1} s included)",
        ph.framesets_written,
        ph.framesets_written as f64 / ph.wall_s,
        ph.bytes as f64 / 1e6,
        ph.stop_s
    );
        println!(
            "  backpressure: {writer_drops} frames dropped at the full writer queue, {} elsewhere",
            all_drops - writer_drops
        );
        let kept_pct = ph.framesets_written as f64 / (ph.wall_s * a.fps) * 100.0;
        let vs_dd = dd_same_mode.map_or(String::new(), |d| {
        format!(
            "; {durable_mb_s:.0} MB/s is {:.2} x dd's median in phase 2 ({mode}, one request in flight: {d:.0} MB/s)",
            durable_mb_s / d
        )
    });
        if writer_drops == 0 && kept_pct >= STORED_ALL_PCT {
            println!(
                "  every frameset stored: this disk took the offered {offered_mb_s:.0} MB/s{vs_dd}"
            );
        } else if writer_drops == 0 {
            // Nothing dropped at the queue but framesets missing: the recording itself stopped
            // (disk full or a write error; the session's events.jsonl says which).
            println!(
            "  RECORDING STOPPED EARLY: only {kept_pct:.0}% of the framesets were stored and none \
             was dropped at the writer queue; free disk now {}; these figures do not measure the disk",
            ph.s1
                .free_disk_bytes
                .map_or("unknown".to_string(), |b| format!("{:.1} GB", b as f64 / 1e9))
        );
        } else {
            let overruns = dropped(&ph.s0, &ph.s1, "trigger_overrun");
            let triggers = if overruns == 0 {
                "no trigger delayed".to_string()
            } else {
                format!("{overruns} triggers skipped by an overloaded host (not by the writer)")
            };
            println!(
                "  this disk did not take the offered {offered_mb_s:.0} MB/s: the recorder kept \
             {kept_pct:.0}% of the framesets and dropped the rest whole at the writer queue, \
             counted; {triggers}{vs_dd}"
            );
        }
        let _ = std::fs::remove_dir_all(&ph.session_dir);
    }

    // Phase 4: virtual run, resident memory per virtual minute.
    if a.virtual_minutes > 0.0 {
        virtual_run(&a, &rig, &pool)?;
    }

    // Phase 5: the codec table.
    let real_root = super::bench_codec::real_images_dir(a.real_images.as_deref());
    if a.codec_repeats > 0 {
        codec_table(&a, real_root.as_deref(), out)?;
    }

    // Phase 6: rates beyond the disk.
    if a.disk_mb_s > 0.0 {
        rates_beyond_disk(&a, real_root.as_deref())?;
    }
    println!(
        "reproduce: parallax bench capture --cameras {} --width {} --height {} --fps {} --seconds {} --compare-mb {} --repeats {} --virtual-minutes {} --virtual-speed {}{} --codec-repeats {} --disk-mb-s {} --ladder-seconds {} --ladder-images {:?} --max-cameras {} --storage {}",
        a.cameras,
        a.width,
        a.height,
        a.fps,
        a.seconds,
        a.compare_mb,
        a.repeats,
        a.virtual_minutes,
        a.virtual_speed,
        if a.buffered { " --buffered" } else { "" },
        a.codec_repeats,
        a.disk_mb_s,
        a.ladder_seconds,
        a.ladder_images,
        a.max_cameras,
        a.storage.display()
    );
    Ok(())
}

/// Phase 5: ratio and MB/s per core of every candidate on every image set.
fn codec_table(
    a: &BenchCaptureArgs,
    real_root: Option<&Path>,
    out: &mut super::bench_out::BenchResults,
) -> anyhow::Result<()> {
    use super::bench_codec as bc;
    let load0 = bc::load_average();
    let t = Instant::now();
    let mut sets = vec![bc::ImageSet {
        source: "sim board",
        format: "GREY8",
        images: bc::sim_board(a.width, a.height, 2)?,
    }];
    // The room is ray traced: half the frame size keeps it to seconds.
    sets.extend(bc::sim_room_sets(a.width / 2, a.height / 2));
    match real_root {
        Some(root) => sets.extend(bc::real_sets(root)?),
        None => {
            anyhow::ensure!(
                std::env::var("PARALLAX_REQUIRE_TOOLS").as_deref() != Ok("1"),
                "real images not found (../shared/bench/real/images or --real-images) and \
                 PARALLAX_REQUIRE_TOOLS=1"
            );
            println!("  (real images not found: ../shared/bench/real/images or --real-images)");
        }
    }
    println!(
        "phase 5: lossless codecs, single-threaded, median of {} repeats; images made in {:.1} s; \
         load average {} (2 cores shared with other jobs: CPU-time rates are the per-core figures)",
        a.codec_repeats,
        t.elapsed().as_secs_f64(),
        load0.map_or("-".into(), |l| format!("{l:.1}"))
    );
    let cells = bc::print_table(&sets, a.codec_repeats)?;
    let mut curve = super::bench_out::Curve::new(
        "codecs",
        "lossless codecs: compression ratio against encoding speed",
        "encode MB/s per core (raw pixels per CPU second)",
        "compression ratio",
        false,
    );
    curve.scatter = true;
    curve.log_x = true;
    curve.note = "One point per codec and image set; raw frames (ratio 1) are the reference line \
                  a codec must rise above at a rate the rig can sustain."
        .into();
    curve.lines.push((1.0, "raw (ratio 1)".into()));
    for c in super::bench_codec::Candidate::ALL {
        let pts = cells
            .iter()
            .filter(|x| x.2 == c.name())
            .map(|x| super::bench_out::pt(x.3.enc_mb_cpu_s, x.3.ratio, format!("{} {}", x.0, x.1)))
            .collect();
        curve.series(c.name(), false, pts);
    }
    out.curve(curve);
    println!(
        "  load average at the end {}",
        bc::load_average().map_or("-".into(), |l| format!("{l:.1}"))
    );
    Ok(())
}

/// What one phase-6 recording did.
struct Rung {
    cameras: usize,
    drops: u64,
    kept_pct: f64,
    cpu_pct: f64,
    disk_mb_s: f64,
    ratio: f64,
}

impl Rung {
    fn ok(&self) -> bool {
        self.drops == 0 && self.kept_pct >= KEPT_PACE_PCT
    }
}

fn ladder_rung(
    a: &BenchCaptureArgs,
    images: &[Vec<u8>],
    encoding: ImageEncoding,
    cameras: usize,
) -> anyhow::Result<Rung> {
    let mut ra = a.clone();
    ra.cameras = cameras;
    let rig = bench_rig(&ra)?;
    let pool = Arc::new(FramePool::with_patterns(&rig, images.to_vec()));
    let rec = Recording {
        encoding,
        direct_io: !a.buffered,
        write_limit_mb_s: Some(a.disk_mb_s),
        seconds: a.ladder_seconds,
    };
    let ph = real_time_phase(&ra, &rig, &pool, RecordSink::Disk, &rec, encoding.name())?;
    let _ = std::fs::remove_dir_all(&ph.session_dir);
    let (drops, _) = drop_diff(&ph.s0, &ph.s1);
    let written = |s: &PipelineStatus| s.recording.as_ref().map_or(0, |r| r.framesets_written);
    let bytes = |s: &PipelineStatus| s.recording.as_ref().map_or(0, |r| r.bytes_written);
    let sets = written(&ph.s1) - written(&ph.s0);
    let raw = sets as f64 * cameras as f64 * f64::from(a.width) * f64::from(a.height);
    let stored = (bytes(&ph.s1) - bytes(&ph.s0)) as f64;
    Ok(Rung {
        cameras,
        drops,
        kept_pct: sets as f64 / (ph.wall_s * a.fps) * 100.0,
        cpu_pct: ph.cpu_s / ph.wall_s * 100.0,
        disk_mb_s: stored / ph.wall_s / 1e6,
        ratio: raw / stored.max(1.0),
    })
}

fn print_rung(encoding: ImageEncoding, a: &BenchCaptureArgs, r: &Rung) {
    println!(
        "  {:<5} {:>2} x {}x{} @ {} fps = {:>5.0} MB/s raw: drops {:>5}, stored in pace {:>5.1}%, \
         disk {:>4.0} MB/s (ratio {:.2}), process CPU {:>3.0}%  {}",
        encoding.name(),
        r.cameras,
        a.width,
        a.height,
        a.fps,
        r.cameras as f64 * f64::from(a.width) * f64::from(a.height) * a.fps / 1e6,
        r.drops,
        r.kept_pct,
        r.disk_mb_s,
        r.ratio,
        r.cpu_pct,
        if r.ok() { "ok" } else { "FAILS" }
    );
}

/// Phase 6: per encoding, the largest rig a `--disk-mb-s` disk records without drops.
fn rates_beyond_disk(a: &BenchCaptureArgs, real_root: Option<&Path>) -> anyhow::Result<()> {
    let t = Instant::now();
    let images = match a.ladder_images {
        LadderImages::Sim => {
            super::bench_codec::sim_board(a.width, a.height, LADDER_DISTINCT_FRAMES)?
                .into_iter()
                .filter_map(|img| match img.pixels {
                    super::bench_codec::Pixels::U8(v) => Some(v),
                    super::bench_codec::Pixels::U16(_) => None,
                })
                .collect::<Vec<_>>()
        }
        LadderImages::Real => {
            let root = real_root.context("--ladder-images real: real images not found")?;
            let mut v = super::bench_codec::tile_real_grey8(root, a.width, a.height)?;
            v.truncate(LADDER_DISTINCT_FRAMES);
            v
        }
    };
    anyhow::ensure!(!images.is_empty(), "no frames for phase 6");
    println!(
        "phase 6: rates beyond the disk: writes capped at {} MB/s ({}), {:?} frames ({} distinct, made in {:.1} s), \
         {} s per recording, load average {}",
        a.disk_mb_s,
        if a.buffered { "buffered" } else { "direct I/O" },
        a.ladder_images,
        images.len(),
        t.elapsed().as_secs_f64(),
        a.ladder_seconds,
        super::bench_codec::load_average().map_or("-".into(), |l| format!("{l:.1}"))
    );
    let mut best = Vec::new();
    for encoding in ImageEncoding::ALL {
        let mut results = Vec::new();
        for &n in LADDER_CAMERAS.iter().filter(|&&n| n <= a.max_cameras) {
            let r = ladder_rung(a, &images, encoding, n)?;
            print_rung(encoding, a, &r);
            let ok = r.ok();
            results.push(r);
            if !ok {
                break;
            }
        }
        let largest = results
            .iter()
            .filter(|r| r.ok())
            .map(|r| r.cameras)
            .next_back();
        let goal = match results.iter().position(|r| r.cameras == a.cameras) {
            Some(i) => results.swap_remove(i),
            None => {
                // The ladder stopped below the goal rig: record it once to see what limits it.
                let r = ladder_rung(a, &images, encoding, a.cameras)?;
                print_rung(encoding, a, &r);
                r
            }
        };
        best.push((encoding, largest, goal));
    }
    println!(
        "  largest rig with zero drops at {} MB/s of disk ({}x{} @ {} fps per camera, load average now {}):",
        a.disk_mb_s,
        a.width,
        a.height,
        a.fps,
        super::bench_codec::load_average().map_or("-".into(), |l| format!("{l:.1}"))
    );
    let per_cam = f64::from(a.width) * f64::from(a.height) * a.fps / 1e6;
    for (encoding, largest, goal) in &best {
        let l = largest.map_or("none".to_string(), |n| format!("{n} cameras"));
        let need_disk = a.cameras as f64 * per_cam / goal.ratio;
        let why = if goal.ok() {
            format!("; the goal of {} cameras holds", a.cameras)
        } else {
            format!(
                "; {} cameras need {need_disk:.0} MB/s of disk at ratio {:.2} ({} the {} MB/s disk); \
                 the process had {:.0}% CPU of the {:.0}% this machine's cores offer",
                a.cameras,
                goal.ratio,
                if need_disk > a.disk_mb_s { "over" } else { "within" },
                a.disk_mb_s,
                goal.cpu_pct,
                100.0 * std::thread::available_parallelism().map_or(1, |n| n.get()) as f64
            )
        };
        println!("    {:<5}: {l}{why}", encoding.name());
    }
    Ok(())
}

fn virtual_run(a: &BenchCaptureArgs, rig: &Rig, pool: &Arc<FramePool>) -> anyhow::Result<()> {
    let reset = reset_peak_rss();
    let p = start_pipeline(a, rig, pool, RecordSink::Null, a.virtual_speed)?;
    let id = format!("bench-{}-virtual", std::process::id());
    p.start_recording(&SessionOptions {
        id: Some(id.clone()),
        encoding: ImageEncoding::Raw,
        ..Default::default()
    })?;
    let s0 = p.status();
    let t = Instant::now();
    let target_ns = (a.virtual_minutes * 60e9) as i64;
    let (mut peak_frame_q, mut peak_writer_q) = (0, 0);
    let mut samples: Vec<(f64, f64, Option<u64>)> = Vec::new();
    let mut next_minute = 1i64;
    println!(
        "phase 4: virtual run, {} minutes at {}x, recording to the null sink",
        a.virtual_minutes, a.virtual_speed
    );
    println!("  virtual min   real s   RSS        of which free pool buffers   complete framesets");
    loop {
        std::thread::sleep(Duration::from_millis(100));
        let s = p.status();
        peak_frame_q = peak_frame_q.max(s.frame_queue_depth);
        peak_writer_q = peak_writer_q.max(s.writer_queue_depth);
        let elapsed = s.clock_ns - s0.clock_ns;
        if elapsed >= next_minute * 60_000_000_000 || elapsed >= target_ns {
            let rss = proc_status_bytes("VmRSS:");
            let vmin = elapsed as f64 / 60e9;
            println!(
                "  {vmin:>11.2}   {:>6.1}   {:>9}  {:>26}   {}",
                t.elapsed().as_secs_f64(),
                mb(rss),
                mb(Some(pool.free_bytes())),
                s.framesets_complete - s0.framesets_complete
            );
            samples.push((vmin, t.elapsed().as_secs_f64(), rss));
            next_minute = elapsed / 60_000_000_000 + 1;
        }
        if elapsed >= target_ns {
            break;
        }
    }
    let s1 = p.status();
    let _ = p.stop_recording();
    p.shutdown();
    let _ = std::fs::remove_dir_all(a.storage.join(&id));
    let virt_s = (s1.clock_ns - s0.clock_ns) as f64 * 1e-9;
    let real_s = t.elapsed().as_secs_f64();
    println!(
        "  {:.1} virtual minutes in {real_s:.1} s real ({:.1}x)",
        virt_s / 60.0,
        virt_s / real_s
    );
    println!(
        "  framesets complete {} incomplete {}, drops: {}, peak frame queue {peak_frame_q}, peak writer queue {peak_writer_q}",
        s1.framesets_complete - s0.framesets_complete,
        s1.framesets_incomplete - s0.framesets_incomplete,
        drop_diff(&s0, &s1).1
    );
    let rss: Vec<u64> = samples.iter().filter_map(|s| s.2).collect();
    if let (Some(first), Some(min), Some(max)) = (rss.first(), rss.iter().min(), rss.iter().max()) {
        println!(
            "  RSS over the run: first sample {}, min {}, max {}, spread {:.1}% of the first",
            mb(Some(*first)),
            mb(Some(*min)),
            mb(Some(*max)),
            (max - min) as f64 / *first as f64 * 100.0
        );
    }
    println!(
        "  peak resident memory (VmHWM{}): {}",
        if reset {
            ", reset before this phase"
        } else {
            ", whole process: reset refused"
        },
        mb(proc_status_bytes("VmHWM:"))
    );
    let (taken, copies) = pool.counts();
    println!("  frame pool over the whole bench: {taken} frames handed out, {copies} buffers filled by copying");
    Ok(())
}
