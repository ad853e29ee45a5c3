//! Timing of the simulated backend: determinism, trigger jitter, clock offset and drift,
//! free-run periods — each against the rig file's configured truth with tolerances derived
//! from the sampling error.

use std::time::Duration;

use parallax_core::capture::{Camera, CaptureBackend, TriggerSource};
use parallax_core::frame::Frame;
use parallax_core::rig::Rig;
use parallax_sim::rig::SimBackend;

/// Statistical checks allow 5 standard errors: a false failure about once in 1.7 million runs.
const Z: f64 = 5.0;
const POLL: Duration = Duration::from_millis(500);

/// A small rig: `n` 64x48 GREY8 cameras, software trigger at `rate_hz`, `[sim]` body `sim`,
/// per-camera `[camera.sim]` bodies `cam_sim[i]` (empty = none).
fn rig(n: usize, rate_hz: f64, sim: &str, cam_sim: &[&str]) -> Rig {
    let mut t = format!(
        "[rig]\nid = \"t\"\nsync_tolerance_us = 100.0\n\n[trigger]\nsource = \"software\"\nrate_hz = {rate_hz}\n\n"
    );
    for i in 0..n {
        t += &format!(
            "[[camera]]\nid = \"c{i}\"\nbackend = \"sim\"\nserial = \"SN{i}\"\nresolution = [64, 48]\n\
             pixel_format = \"GREY8\"\nfps = 30.0\nexposure_us = 1000.0\n"
        );
        if let Some(s) = cam_sim.get(i).filter(|s| !s.is_empty()) {
            t += &format!("[camera.sim]\n{s}\n");
        }
        t += "\n";
    }
    t += &format!("[sim]\n{sim}\n");
    Rig::parse(&t, "test-rig.toml").unwrap_or_else(|e| panic!("{e}"))
}

/// Opens and starts every camera, fires `n` triggers, collects frames per camera and the
/// trigger times.
fn run(rig: &Rig, n: u64) -> (Vec<Vec<Frame>>, Vec<i64>) {
    let mut backend = SimBackend::from_rig(rig).expect("sim backend");
    let mut cams: Vec<Box<dyn Camera>> = rig
        .cameras
        .iter()
        .map(|s| backend.open(s).expect("open"))
        .collect();
    for c in &mut cams {
        c.start().expect("start");
    }
    let mut trigger = backend.trigger();
    trigger.arm().expect("arm");
    let mut frames = vec![Vec::new(); cams.len()];
    let mut fired = Vec::new();
    for _ in 0..n {
        let id = trigger.fire().expect("fire");
        fired.push(id.host_mono_ns);
        for (c, out) in cams.iter_mut().zip(frames.iter_mut()) {
            if let Ok(f) = c.next_frame(POLL) {
                out.push(f);
            }
        }
    }
    (frames, fired)
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// Least-squares line y = a + b x.
fn fit_line(x: &[f64], y: &[f64]) -> (f64, f64) {
    let (mx, _) = mean_std(x);
    let my = y.iter().sum::<f64>() / y.len() as f64;
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let b = sxy / sxx;
    (my - b * mx, b)
}

const FAULTY: &str = "seed = 11\nclock_offset_spread_us = 3000.0\ndrift_spread_ppm = 20.0\n\
    trigger_latency_us = 100.0\ntrigger_jitter_us = 30.0\nhost_latency_us = 4000.0\n\
    host_jitter_us = 500.0\ndrop_rate = 0.02\nburst_rate = 0.005\nburst_len = 3\n\
    corrupt_rate = 0.02\npixel_noise_dn = 2.0\nvignetting = 0.2\n";

#[test]
fn same_seed_same_frames() {
    let r = rig(3, 30.0, FAULTY, &[]);
    let (a, ta) = run(&r, 300);
    let (b, tb) = run(&r, 300);
    assert_eq!(ta, tb);
    assert_eq!(
        a, b,
        "same rig + seed must give identical frames, timestamps and pixels"
    );
    let other = rig(3, 30.0, &FAULTY.replace("seed = 11", "seed = 12"), &[]);
    let (c, _) = run(&other, 300);
    assert_ne!(a, c, "a different seed must change something");
}

#[test]
fn trigger_latency_and_jitter_statistics() {
    const LATENCY_US: f64 = 200.0;
    const JITTER_US: f64 = 50.0;
    const N: u64 = 4000;
    let r = rig(
        2,
        50.0,
        &format!("seed = 3\ntrigger_latency_us = {LATENCY_US}\ntrigger_jitter_us = {JITTER_US}\n"),
        &[],
    );
    let (frames, fired) = run(&r, N);
    let half_exposure_ns = 500_000.0;
    for (ci, fs) in frames.iter().enumerate() {
        assert_eq!(fs.len() as u64, N, "camera {ci}: no drops configured");
        // Zero offset and drift: device_ns - trigger - exposure/2 is the trigger delay.
        let delay_us: Vec<f64> = fs
            .iter()
            .map(|f| {
                let t = fired[f.trigger_seq.expect("triggered") as usize];
                ((f.device_ns - t) as f64 - half_exposure_ns) * 1e-3
            })
            .collect();
        let (m, s) = mean_std(&delay_us);
        let tol_mean = Z * JITTER_US / (N as f64).sqrt();
        let tol_std = Z * JITTER_US / (2.0 * N as f64).sqrt();
        assert!(
            (m - LATENCY_US).abs() < tol_mean,
            "cam {ci}: latency ours={m} want={LATENCY_US} tol={tol_mean}"
        );
        assert!(
            (s - JITTER_US).abs() < tol_std,
            "cam {ci}: jitter ours={s} want={JITTER_US} tol={tol_std}"
        );
    }
    // Cameras jitter independently: the skew between them has σ = √2 · jitter.
    let skew: Vec<f64> = frames[0]
        .iter()
        .zip(&frames[1])
        .map(|(a, b)| (a.device_ns - b.device_ns) as f64 * 1e-3)
        .collect();
    let (_, s) = mean_std(&skew);
    let want = JITTER_US * 2f64.sqrt();
    let tol = Z * want / (2.0 * N as f64).sqrt();
    assert!(
        (s - want).abs() < tol,
        "skew σ ours={s} want={want} tol={tol}"
    );
}

#[test]
fn clock_offset_and_drift_match_truth() {
    /// Latency well above the jitter, so the "no exposure before the trigger" clamp never acts.
    const LATENCY_US: f64 = 300.0;
    const JITTER_US: f64 = 20.0;
    const N: u64 = 3000;
    const RATE_HZ: f64 = 10.0;
    let r = rig(
        4,
        RATE_HZ,
        &format!(
            "seed = 5\ntrigger_latency_us = {LATENCY_US}\ntrigger_jitter_us = {JITTER_US}\n\
             clock_offset_spread_us = 50000.0\n\
             drift_spread_ppm = 40.0\n"
        ),
        &[
            "drift_ppm = 50.0\nclock_offset_us = 1500.0",
            "drift_ppm = -20.0\nclock_offset_us = -700000.0",
            "",
            "",
        ],
    );
    let (frames, fired) = run(&r, N);
    let span_s = N as f64 / RATE_HZ;
    for (ci, fs) in frames.iter().enumerate() {
        let truth = r.sim_camera(ci).expect("truth");
        let x: Vec<f64> = fs
            .iter()
            .map(|f| fired[f.trigger_seq.expect("seq") as usize] as f64 * 1e-9)
            .collect();
        let y: Vec<f64> = fs.iter().map(|f| f.device_ns as f64 * 1e-9).collect();
        let (a, b) = fit_line(&x, &y);
        let drift_ppm = (b - 1.0) * 1e6;
        // Slope standard error: σ / (std(x) √N), std(x) = span / √12.
        let se_slope = JITTER_US * 1e-6 / (span_s / 12f64.sqrt() * (N as f64).sqrt());
        let tol_ppm = Z * se_slope * 1e6;
        assert!(
            (drift_ppm - truth.drift_ppm).abs() < tol_ppm,
            "cam {ci}: drift ours={drift_ppm} truth={} tol={tol_ppm}",
            truth.drift_ppm
        );
        // Intercept: offset + (latency + exposure/2)(1 + drift); its standard error is 2σ/√N
        // for x spread uniformly over [0, span].
        let want_s = truth.clock_offset_ns as f64 * 1e-9
            + (LATENCY_US * 1e-6 + 500e-6) * (1.0 + truth.drift_ppm * 1e-6);
        let tol_s = Z * 2.0 * JITTER_US * 1e-6 / (N as f64).sqrt();
        assert!(
            (a - want_s).abs() < tol_s,
            "cam {ci}: offset ours={a} want={want_s} tol={tol_s}"
        );
    }
    assert_eq!(r.sim_camera(0).map(|s| s.drift_ppm), Some(50.0));
    assert_ne!(
        r.sim_camera(2).map(|s| s.drift_ppm),
        r.sim_camera(3).map(|s| s.drift_ppm),
        "spread draws differ per camera"
    );
}

#[test]
fn fifty_ppm_over_ten_minutes_is_visible() {
    const DRIFT_PPM: f64 = 50.0;
    const RATE_HZ: f64 = 10.0;
    /// 6001 triggers: 600 s of virtual time between the first and the last.
    const N: u64 = 6001;
    /// Only rounding to integer ns separates device and host spans: 2 ns covers two roundings.
    const ROUND_TOL_NS: f64 = 2.0;
    let r = rig(
        2,
        RATE_HZ,
        "seed = 9\n",
        &[&format!("drift_ppm = {DRIFT_PPM}"), ""],
    );
    let (frames, fired) = run(&r, N);
    let host_span_ns = (fired[N as usize - 1] - fired[0]) as f64;
    assert!(
        (host_span_ns - 600e9).abs() < 1.0,
        "virtual span {host_span_ns} ns"
    );
    let dev_span = |fs: &[Frame]| (fs[fs.len() - 1].device_ns - fs[0].device_ns) as f64;
    let gained_ns = dev_span(&frames[0]) - host_span_ns;
    let want_ns = DRIFT_PPM * 1e-6 * host_span_ns; // 30 ms
    assert!(
        (gained_ns - want_ns).abs() <= ROUND_TOL_NS,
        "drifting camera gained {gained_ns} ns, want {want_ns} ± {ROUND_TOL_NS}"
    );
    let still_ns = dev_span(&frames[1]) - host_span_ns;
    assert!(
        still_ns.abs() <= ROUND_TOL_NS,
        "undrifting camera gained {still_ns} ns"
    );
    // Seen as skew between the two cameras: ~0 at the start, 30 ms after 10 minutes.
    let skew_ms = |k: usize| (frames[0][k].device_ns - frames[1][k].device_ns) as f64 * 1e-6;
    assert!(skew_ms(0).abs() < 0.01, "skew at start = {} ms", skew_ms(0));
    let end = skew_ms(N as usize - 1);
    assert!(
        (end - 30.0).abs() < 0.01,
        "skew after 10 min = {end} ms, want 30 ms"
    );
}

#[test]
fn free_run_period_is_on_the_device_clock() {
    const DRIFT_PPM: f64 = 100.0;
    const FPS: f64 = 30.0;
    /// Integer-ns rounding of slot starts and of the drift scaling: periods agree to ±2 ns.
    const ROUND_TOL_NS: i64 = 2;
    let text = format!(
        "[rig]\nid = \"fr\"\nsync_tolerance_us = 100.0\n[trigger]\nsource = \"free-run\"\n\
         [[camera]]\nid = \"f\"\nbackend = \"sim\"\nserial = \"F\"\nresolution = [64, 48]\n\
         pixel_format = \"GREY8\"\nfps = {FPS}\nexposure_us = 1000.0\n\
         [sim]\nseed = 1\ndrift_ppm = {DRIFT_PPM}\n"
    );
    let r = Rig::parse(&text, "free-run.toml").expect("rig");
    let mut backend = SimBackend::from_rig(&r).expect("backend");
    let mut cam = backend.open(&r.cameras[0]).expect("open");
    cam.start().expect("start");
    let frames: Vec<Frame> = (0..300)
        .map(|_| cam.next_frame(Duration::from_secs(1)).expect("frame"))
        .collect();
    let period_ns = (1e9 / FPS).round() as i64;
    for w in frames.windows(2) {
        assert_eq!(w[1].sequence, w[0].sequence + 1);
        assert!(w[1].trigger_seq.is_none());
        let d = w[1].device_ns - w[0].device_ns;
        assert!(
            (d - period_ns).abs() <= ROUND_TOL_NS,
            "device period {d} want {period_ns} ± {ROUND_TOL_NS}"
        );
    }
    // On the host clock the fast device clock makes frames come 100 ppm early.
    let host_period = (frames[299].host_mono_ns - frames[0].host_mono_ns) as f64 / 299.0;
    let want = 1e9 / FPS / (1.0 + DRIFT_PPM * 1e-6);
    assert!(
        (host_period - want).abs() < 1.0,
        "host period {host_period} want {want}"
    );
    assert!(
        backend.now_ns() >= frames[299].host_mono_ns,
        "clock moved to the last arrival"
    );
}

/// A trigger box outside the simulator (`SimTrigger::fire_pulse`): each camera's frame carries
/// the box's sequence number, including after pulses no camera saw, and is exposed at the
/// pulse's edge even when the pulse is handed in after it (the virtual clock already past it).
#[test]
fn box_pulses_keep_their_numbers_and_edges() {
    const LATENCY_NS: i64 = 2_000_000;
    // Exposure (1 ms) plus delivery latency, no jitter: exact.
    let rig = rig(2, 30.0, "seed = 3\nhost_latency_us = 2000.0", &[]);
    let backend = SimBackend::from_rig(&rig).expect("sim backend");
    let mut b = backend.clone();
    let mut cams: Vec<Box<dyn Camera>> = rig
        .cameras
        .iter()
        .map(|s| b.open(s).expect("open"))
        .collect();
    for c in &mut cams {
        c.start().expect("start");
    }
    let mut trigger = backend.trigger();
    trigger.arm().expect("arm");
    // Pulses 40, 41, 45 (42-44 reached no camera); each handed in 5 ms after its edge.
    let t0 = 7_000_000_000i64;
    for seq in [40u64, 41, 45] {
        let edge = t0 + (seq as i64 - 40) * 33_000_000;
        backend.advance_to(edge + 5_000_000);
        let id = trigger.fire_pulse(seq, edge).expect("pulse");
        assert_eq!((id.seq, id.host_mono_ns), (seq, edge));
        backend.advance_to(edge + 40_000_000);
        for (i, c) in cams.iter_mut().enumerate() {
            let f = c.next_frame(Duration::ZERO).expect("frame");
            assert_eq!(f.trigger_seq, Some(seq), "camera {i}");
            let want = edge + 1_000_000 + LATENCY_NS;
            assert_eq!(f.host_mono_ns, want, "camera {i} pulse {seq}: frame time");
        }
    }
    // The rig's own trigger goes on after the box's last pulse.
    assert_eq!(trigger.fire().expect("fire").seq, 46);
}
