//! Shared helpers for recording and daemon tests: temporary directories, small sim rigs, and
//! waiting on the pipeline's virtual clock with a real-time bound.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use parallax::capture::pipeline::{Pipeline, PipelineConfig};
use parallax::capture::registry::open_rig;
use parallax_core::Rig;

/// No test waits longer than this for the simulated rig (real time).
pub const WAIT_LIMIT: Duration = Duration::from_secs(60);

/// A fresh directory under the system temp dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(label: &str) -> TempDir {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let p = std::env::temp_dir().join(format!("parallax-{label}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Rig text: `n` GREY8 cameras of `w`x`h`, software trigger at `rate_hz`, `[sim]` body and
/// extra trailing text (e.g. `[[sim.unplug]]`).
pub fn rig_text(n: usize, w: u32, h: u32, rate_hz: f64, sim: &str, extra: &str) -> String {
    let mut t = format!(
        "[rig]\nid = \"rec\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\nrate_hz = {rate_hz}\n\n"
    );
    for i in 0..n {
        t += &format!(
            "[[camera]]\nid = \"c{i}\"\nbackend = \"sim\"\nserial = \"SN{i}\"\nresolution = [{w}, {h}]\n\
             pixel_format = \"GREY8\"\nfps = {rate_hz}\nexposure_us = 1000.0\n\n"
        );
    }
    t += &format!("[sim]\n{sim}\n{extra}\n");
    t
}

/// Writes `text` as `dir/rig.toml` and loads it.
pub fn write_rig(dir: &Path, text: &str) -> (PathBuf, Rig) {
    let p = dir.join("rig.toml");
    std::fs::write(&p, text).unwrap();
    let rig = Rig::load(&p).unwrap_or_else(|e| panic!("{e}"));
    (p, rig)
}

/// Starts a pipeline on the sim rig, storing under `storage`, `speed` x real time.
pub fn start(rig: &Rig, storage: &Path, speed: f64) -> Pipeline {
    let capture = open_rig(rig, None).unwrap();
    let mut cfg = PipelineConfig::new(rig, storage.to_path_buf());
    cfg.speed = speed;
    Pipeline::start(rig.clone(), capture, cfg).unwrap()
}

/// Waits until the rig clock has moved `virtual_s` past its value at the call.
pub fn run_for(p: &Pipeline, virtual_s: f64) {
    let t0 = p.status().clock_ns;
    let start = Instant::now();
    while (p.status().clock_ns - t0) as f64 * 1e-9 < virtual_s {
        assert!(start.elapsed() < WAIT_LIMIT, "rig clock stalled");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Waits until `cond` holds, panicking after [`WAIT_LIMIT`].
pub fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < WAIT_LIMIT, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Parsed `events.jsonl`.
pub fn events(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("events.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad event line {l}: {e}")))
        .collect()
}
