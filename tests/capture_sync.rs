//! Frameset grouping and clock tracking on the simulated rig (single-threaded, virtual clock):
//! the sim knows which trigger exposed every frame and each camera's true clock, so grouping
//! and drift estimates are checked against ground truth.

use std::time::Duration;

use parallax::capture::{FrameTiming, Frameset, Grouper, GrouperConfig};
use parallax_core::capture::{Camera, CaptureBackend, TriggerSource};
use parallax_core::{Frame, FrameFlags, Rig};
use parallax_sim::rig::SimBackend;

const POLL: Duration = Duration::from_millis(500);

/// `n` 64x48 GREY8 cameras, software trigger at `rate_hz`, `[sim]` body `sim`, per-camera
/// `[camera.sim]` bodies.
fn rig(n: usize, rate_hz: f64, sim: &str, cam_sim: &[&str]) -> Rig {
    let mut t = format!(
        "[rig]\nid = \"t\"\nsync_tolerance_us = 100.0\n\n[trigger]\nsource = \"software\"\nrate_hz = {rate_hz}\n\n"
    );
    for i in 0..n {
        t += &format!(
            "[[camera]]\nid = \"c{i}\"\nbackend = \"sim\"\nserial = \"SN{i}\"\nresolution = [64, 48]\n\
             pixel_format = \"GREY8\"\nfps = {rate_hz}\nexposure_us = 1000.0\n"
        );
        if let Some(s) = cam_sim.get(i).filter(|s| !s.is_empty()) {
            t += &format!("[camera.sim]\n{s}\n");
        }
        t += "\n";
    }
    t += &format!("[sim]\n{sim}\n");
    Rig::parse(&t, "test-rig.toml").unwrap_or_else(|e| panic!("{e}"))
}

fn timing(f: &Frame) -> FrameTiming {
    FrameTiming {
        sequence: f.sequence,
        trigger_seq: f.trigger_seq,
        device_ns: f.device_ns,
        host_mono_ns: f.host_mono_ns,
        bad: f.flags.is_bad(),
        restarted: f.flags.contains(FrameFlags::RESTARTED),
    }
}

/// Framesets (items = true trigger), the grouper after flush, frames delivered.
type Run = (Vec<Frameset<Option<u64>>>, Grouper<Option<u64>>, u64);

/// Fires `n` triggers; after each, drains every camera into the grouper. Returns the
/// framesets (with the true trigger of each member as the item) and how many frames arrived.
fn run(rig: &Rig, cfg: GrouperConfig, n: u64, note_triggers: bool) -> Run {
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
    let mut g = Grouper::new(cfg);
    let mut sets = Vec::new();
    let mut frames = 0;
    for _ in 0..n {
        let id = trigger.fire().expect("fire");
        if note_triggers {
            g.note_trigger(id.seq, id.host_mono_ns);
        }
        for (c, cam) in cams.iter_mut().enumerate() {
            while let Ok(f) = cam.next_frame(Duration::ZERO) {
                frames += 1;
                let truth = f.trigger_seq;
                let mut t = timing(&f);
                if !note_triggers {
                    t.trigger_seq = None; // timestamp grouping must not peek
                }
                g.push(c, t, truth);
            }
        }
        g.advance(backend.now_ns());
        sets.extend(g.drain_ready());
    }
    let _ = POLL;
    g.flush();
    sets.extend(g.drain_ready());
    (sets, g, frames)
}

/// Every member of every frameset was exposed by the same trigger, and no trigger's frames
/// are split over two framesets.
fn assert_grouped_by_truth(sets: &[Frameset<Option<u64>>], label: &str) {
    let mut seen = std::collections::HashSet::new();
    for s in sets {
        let truths: Vec<u64> = s.members.iter().flatten().filter_map(|m| m.item).collect();
        let first = truths[0];
        assert!(
            truths.iter().all(|&t| t == first),
            "{label}: frameset {} mixes triggers {truths:?} (skew {} ns)",
            s.index,
            s.skew_ns
        );
        assert!(
            seen.insert(first),
            "{label}: trigger {first} split over two framesets"
        );
    }
}

#[test]
fn timestamp_grouping_with_jitter_below_half_period_puts_every_frame_right() {
    // 30 Hz: period 33.3 ms, tolerance 16.7 ms. Trigger jitter σ 1.5 ms (peak-to-peak over
    // 6 cameras x 1500 triggers ≈ 8σ = 12 ms < 16.7 ms), host jitter σ 1 ms, clock offsets
    // spread 50 ms and drift spread 30 ppm: the mapping has to be learnt.
    let sim = "seed = 11\nclock_offset_spread_us = 50000.0\ndrift_spread_ppm = 30.0\n\
               trigger_latency_us = 500.0\ntrigger_jitter_us = 1500.0\n\
               host_latency_us = 4000.0\nhost_jitter_us = 1000.0\n";
    let r = rig(6, 30.0, sim, &[]);
    let (sets, g, frames) = run(&r, GrouperConfig::timestamp(6, 30.0), 1500, false);
    assert_grouped_by_truth(&sets, "timestamp");
    let complete = sets.iter().filter(|s| s.is_complete()).count();
    assert_eq!(
        complete,
        1500,
        "all framesets complete: {complete} of {}",
        sets.len()
    );
    assert_eq!(frames, 6 * 1500);
    assert_eq!(g.stats().late, 0);
    // Skew reflects the trigger jitter (σ 1.5 ms): p99 below 3.5σ·√2·2 ≈ 15 ms bucket edge.
    let p99 = g.stats().skew.quantile_upper_ns(0.99).unwrap();
    const SKEW_P99_MAX_NS: i64 = 16_700_000;
    assert!(
        p99 <= SKEW_P99_MAX_NS,
        "skew p99 {p99} ns > {SKEW_P99_MAX_NS}"
    );
}

#[test]
fn trigger_grouping_every_frame_in_its_trigger_set() {
    let sim = "seed = 3\nclock_offset_spread_us = 5000.0\ndrift_spread_ppm = 20.0\n\
               trigger_latency_us = 150.0\ntrigger_jitter_us = 40.0\n\
               host_latency_us = 6000.0\nhost_jitter_us = 800.0\n";
    let r = rig(4, 30.0, sim, &[]);
    let (sets, g, _) = run(&r, GrouperConfig::trigger(4), 600, true);
    assert_grouped_by_truth(&sets, "trigger");
    assert_eq!(sets.len(), 600);
    assert!(sets
        .iter()
        .all(|s| s.is_complete() && s.trigger_seq == s.members[0].as_ref().unwrap().item));
    // With trigger times known the skew is trigger-to-exposure jitter: σ 40 µs per camera.
    let p99 = g.stats().skew.quantile_upper_ns(0.99).unwrap();
    const SKEW_P99_MAX_NS: i64 = 500_000;
    assert!(
        p99 <= SKEW_P99_MAX_NS,
        "trigger skew p99 {p99} ns > {SKEW_P99_MAX_NS}"
    );
}

#[test]
fn drops_give_flagged_incomplete_framesets_never_merged() {
    let sim = "seed = 5\ndrop_rate = 0.03\nburst_rate = 0.01\nburst_len = 5\n\
               trigger_latency_us = 150.0\ntrigger_jitter_us = 40.0\n\
               host_latency_us = 3000.0\nhost_jitter_us = 500.0\n";
    let r = rig(4, 30.0, sim, &[]);
    for (label, cfg, note) in [
        ("trigger", GrouperConfig::trigger(4), true),
        ("timestamp", GrouperConfig::timestamp(4, 30.0), false),
    ] {
        let (sets, g, frames) = run(&r, cfg, 900, note);
        assert_grouped_by_truth(&sets, label);
        let grouped: u64 = sets.iter().map(|s| s.present() as u64).sum();
        assert_eq!(
            grouped, frames,
            "{label}: every delivered frame is in exactly one frameset"
        );
        let incomplete: Vec<_> = sets.iter().filter(|s| !s.is_complete()).collect();
        assert!(!incomplete.is_empty(), "{label}: drops must show");
        // Frames delivered = 3600 - dropped; sequence gaps account for every drop except
        // trailing ones at the end of the run.
        let gaps: u64 = g.stats().sequence_gaps.iter().sum();
        let lost = 4 * 900 - frames;
        assert!(
            gaps <= lost && lost - gaps <= 4 * 5,
            "{label}: gaps {gaps} vs lost {lost}"
        );
        // Triggers that lost every camera leave no frameset; all others have exactly one.
        let triggers_seen: std::collections::HashSet<u64> = sets
            .iter()
            .map(|s| s.members.iter().flatten().next().unwrap().item.unwrap())
            .collect();
        assert_eq!(triggers_seen.len(), sets.len(), "{label}");
        for s in &incomplete {
            assert!(
                !s.missing().is_empty(),
                "{label}: incomplete set {} lists its missing cameras",
                s.index
            );
        }
    }
}

#[test]
fn tracks_50_ppm_drift_over_ten_minutes_of_virtual_time() {
    // Camera 1 runs 50 ppm fast with a 2 s offset: over 10 minutes its clock gains 30 ms,
    // nearly a whole frame period, so grouping only stays right if the drift is tracked.
    let sim = "seed = 21\ntrigger_latency_us = 150.0\ntrigger_jitter_us = 40.0\n\
               host_latency_us = 5000.0\nhost_jitter_us = 1000.0\n";
    let r = rig(
        3,
        30.0,
        sim,
        &[
            "",
            "drift_ppm = 50.0\nclock_offset_us = 2000000.0",
            "drift_ppm = -20.0",
        ],
    );
    let minutes = 10.0;
    let n = (minutes * 60.0 * 30.0) as u64;
    for (label, cfg, note, tol_ppm) in [
        // Against trigger times (σ 40 µs): tight.
        ("trigger", GrouperConfig::trigger(3), true, 0.05),
        // Against dequeue times (σ 1 ms): looser.
        ("timestamp", GrouperConfig::timestamp(3, 30.0), false, 0.5),
    ] {
        let (sets, g, _) = run(&r, cfg, n, note);
        assert_grouped_by_truth(&sets, label);
        assert_eq!(
            sets.iter().filter(|s| s.is_complete()).count() as u64,
            n,
            "{label}"
        );
        for (c, truth_ppm) in [(0, 0.0), (1, 50.0), (2, -20.0)] {
            let est = g.clock(c).unwrap();
            let d = (est.device_fast_ppm - truth_ppm).abs();
            assert!(
                d <= tol_ppm,
                "{label} camera {c}: drift ours={} ref={truth_ppm} |d|={d} tol={tol_ppm}",
                est.device_fast_ppm
            );
        }
        // Skew stays at jitter level at the end of the run, where an untracked 50 ppm would
        // have pulled camera 1 30 ms away.
        let last = sets.last().unwrap();
        const END_SKEW_MAX_NS: i64 = 8_000_000;
        assert!(
            last.skew_ns <= END_SKEW_MAX_NS,
            "{label}: end skew {} ns",
            last.skew_ns
        );
    }
}
