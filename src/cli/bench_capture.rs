//! `parallax bench capture`: the live pipeline on N simulated cameras (default 16 x 1920x1080
//! GREY8 at 30 fps, software trigger), in four phases:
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
}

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
        FramePool {
            patterns: (0..rig.cameras.len())
                .map(|c| (0..n).map(|i| ((i + c * 17) % 251) as u8).collect())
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

fn real_time_phase(
    a: &BenchCaptureArgs,
    rig: &Rig,
    pool: &Arc<FramePool>,
    sink: RecordSink,
    direct_io: bool,
    name: &str,
) -> anyhow::Result<Phase> {
    let p = start_pipeline(a, rig, pool, sink, 1.0)?;
    std::thread::sleep(Duration::from_secs(1)); // clocks, queues and the pool settle
    let id = format!("bench-{}-{name}", std::process::id());
    p.start_recording(&SessionOptions {
        id: Some(id.clone()),
        encoding: ImageEncoding::Raw,
        direct_io,
        ..Default::default()
    })?;
    let (s0, c0, t0) = (p.status(), cpu_secs(), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(a.seconds));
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

pub fn run(a: BenchCaptureArgs) -> anyhow::Result<()> {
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

    // Phase 1: the capture path without storage.
    let ph = real_time_phase(&a, &rig, &pool, RecordSink::Null, false, "null")?;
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

    // Phase 3: recording at the offered rate.
    let mode = if direct { "direct I/O" } else { "buffered" };
    let ph = real_time_phase(&a, &rig, &pool, RecordSink::Disk, direct, "disk")?;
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

    // Phase 4: virtual run, resident memory per virtual minute.
    if a.virtual_minutes > 0.0 {
        virtual_run(&a, &rig, &pool)?;
    }
    println!(
        "reproduce: parallax bench capture --cameras {} --width {} --height {} --fps {} --seconds {} --compare-mb {} --repeats {} --virtual-minutes {} --virtual-speed {}{} --storage {}",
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
        a.storage.display()
    );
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
