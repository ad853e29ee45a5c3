//! Fault injection of the simulated backend: drops as sequence gaps at the configured rate,
//! burst drops, corrupt frames, unplug and replug by serial, and the test-pattern source.

use std::time::Duration;

use parallax_core::capture::{Camera, CaptureBackend, CaptureError, TriggerSource};
use parallax_core::frame::{Frame, FrameFlags, Payload};
use parallax_core::rig::Rig;
use parallax_sim::rig::{SimBackend, TestPattern};

/// Statistical checks allow 5 standard errors.
const Z: f64 = 5.0;
const POLL: Duration = Duration::from_millis(500);

fn rig(n: usize, sim: &str) -> Rig {
    let mut t = String::from(
        "[rig]\nid = \"f\"\nsync_tolerance_us = 100.0\n\n[trigger]\nsource = \"software\"\nrate_hz = 30.0\n\n",
    );
    for i in 0..n {
        t += &format!(
            "[[camera]]\nid = \"c{i}\"\nbackend = \"sim\"\nserial = \"SN{i}\"\nresolution = [96, 24]\n\
             pixel_format = \"GREY8\"\nfps = 30.0\nexposure_us = 1000.0\n\n"
        );
    }
    t += &format!("[sim]\n{sim}\n");
    Rig::parse(&t, "faults.toml").unwrap_or_else(|e| panic!("{e}"))
}

fn run_one(rig: &Rig, n: u64) -> Vec<Frame> {
    let mut backend = SimBackend::from_rig(rig).expect("backend");
    let mut cam = backend.open(&rig.cameras[0]).expect("open");
    cam.start().expect("start");
    let mut trigger = backend.trigger();
    trigger.arm().expect("arm");
    let mut out = Vec::new();
    for _ in 0..n {
        trigger.fire().expect("fire");
        match cam.next_frame(POLL) {
            Ok(f) => out.push(f),
            Err(CaptureError::Timeout { .. }) => {}
            Err(e) => panic!("{e}"),
        }
    }
    out
}

/// Lengths of the runs of missing sequence numbers (frames delivered are in order).
fn gaps(frames: &[Frame], total: u64) -> Vec<u64> {
    let mut out = Vec::new();
    let mut expect = 0;
    for f in frames {
        if f.sequence > expect {
            out.push(f.sequence - expect);
        }
        expect = f.sequence + 1;
    }
    if total > expect {
        out.push(total - expect);
    }
    out
}

#[test]
fn drops_are_sequence_gaps_at_the_configured_rate() {
    const RATE: f64 = 0.05;
    const N: u64 = 4000;
    let frames = run_one(&rig(1, &format!("seed = 21\ndrop_rate = {RATE}")), N);
    for f in &frames {
        // Streaming started before trigger 0 and nothing replugged: sequence == trigger.
        assert_eq!(
            Some(f.sequence),
            f.trigger_seq,
            "sequence counts every exposure"
        );
    }
    let missing: u64 = gaps(&frames, N).iter().sum();
    assert_eq!(missing + frames.len() as u64, N);
    let p = missing as f64 / N as f64;
    let tol = Z * (RATE * (1.0 - RATE) / N as f64).sqrt();
    assert!(
        (p - RATE).abs() < tol,
        "drop rate ours={p} want={RATE} tol={tol}"
    );
}

#[test]
fn burst_drops_come_in_runs() {
    const BURST_RATE: f64 = 0.01;
    const BURST_LEN: u64 = 5;
    const N: u64 = 6000;
    let frames = run_one(
        &rig(
            1,
            &format!("seed = 22\nburst_rate = {BURST_RATE}\nburst_len = {BURST_LEN}"),
        ),
        N,
    );
    let g = gaps(&frames, N);
    assert!(!g.is_empty(), "expected bursts");
    // Bursts can follow each other back to back, so every gap is a whole number of bursts.
    for len in &g {
        assert_eq!(
            len % BURST_LEN,
            0,
            "gap of {len} is not a multiple of {BURST_LEN}"
        );
    }
    let bursts: u64 = g.iter().map(|l| l / BURST_LEN).sum();
    // A burst can start on any frame that is not already inside one.
    let chances = N - bursts * (BURST_LEN - 1);
    let want = BURST_RATE * chances as f64;
    let tol = Z * want.sqrt();
    assert!(
        (bursts as f64 - want).abs() < tol,
        "bursts ours={bursts} want={want} tol={tol}"
    );
}

#[test]
fn corrupt_frames_are_flagged_and_damaged() {
    const RATE: f64 = 0.1;
    const N: u64 = 2000;
    let frames = run_one(
        &rig(
            1,
            &format!("seed = 23\ncorrupt_rate = {RATE}\npixel_noise_dn = 3.0"),
        ),
        N,
    );
    assert_eq!(frames.len() as u64, N);
    let mut bad = 0;
    for f in &frames {
        let Payload::U8(img) = &f.payload else {
            panic!("GREY8 test pattern")
        };
        let tail = &img.data[img.data.len() - img.data.len() / 4..];
        if f.flags.contains(FrameFlags::CORRUPT) {
            assert!(f.flags.is_bad() && f.flags.contains(FrameFlags::ERROR));
            assert!(tail.iter().all(|&v| v == 0), "corrupt frame keeps its tail");
            bad += 1;
        } else {
            assert!(!f.flags.is_bad());
            let code = TestPattern::decode(img);
            assert_eq!(code, Some((0, f.sequence)), "good frame decodes");
        }
    }
    let p = bad as f64 / N as f64;
    let tol = Z * (RATE * (1.0 - RATE) / N as f64).sqrt();
    assert!(
        (p - RATE).abs() < tol,
        "corrupt rate ours={p} want={RATE} tol={tol}"
    );
}

#[test]
fn unplug_and_replug_by_serial() {
    const AT: u64 = 10;
    const DOWN: u64 = 5;
    let r = rig(
        2,
        &format!(
            "seed = 24\n[[sim.unplug]]\ncamera = \"c1\"\nat_frame = {AT}\ndown_frames = {DOWN}"
        ),
    );
    let mut backend = SimBackend::from_rig(&r).expect("backend");
    let before = backend.enumerate();
    assert_eq!(before.len(), 2);
    let old_index = before
        .iter()
        .find(|d| d.serial.as_deref() == Some("SN1"))
        .expect("SN1 enumerated")
        .index;
    let mut c0 = backend.open(&r.cameras[0]).expect("open c0");
    let mut c1 = backend.open(&r.cameras[1]).expect("open c1");
    assert!(
        matches!(backend.open(&r.cameras[1]), Err(CaptureError::State { .. })),
        "a second open of the same device is refused"
    );
    c0.start().expect("start");
    c1.start().expect("start");
    let mut trigger = backend.trigger();
    trigger.arm().expect("arm");

    for k in 0..AT + DOWN + 5 {
        trigger.fire().expect("fire");
        let f0 = c0.next_frame(POLL).expect("c0 is never unplugged");
        assert_eq!(f0.trigger_seq, Some(k));
        let r1 = c1.next_frame(POLL);
        let present = backend
            .enumerate()
            .iter()
            .any(|d| d.serial.as_deref() == Some("SN1"));
        if k < AT {
            assert_eq!(r1.expect("c1 before unplug").trigger_seq, Some(k));
            assert!(present);
        } else {
            // The old handle is dead for good, even after the device is back.
            assert!(
                matches!(r1, Err(CaptureError::Disconnected { .. })),
                "trigger {k}: {r1:?}"
            );
            assert_eq!(present, k >= AT + DOWN, "trigger {k}: enumerated={present}");
        }
    }
    let after = backend.enumerate();
    let back = after
        .iter()
        .find(|d| d.serial.as_deref() == Some("SN1"))
        .expect("SN1 back");
    assert_ne!(back.index, old_index, "replug gets a new enumeration index");
    assert!(
        after
            .iter()
            .all(|d| d.serial.as_deref() == Some("SN1") || d.index < back.index),
        "the new index is past every earlier one: {after:?}"
    );

    drop(c1);
    let mut c1 = backend
        .open(&r.cameras[1])
        .expect("reopen by the same serial");
    assert_eq!(c1.info().index, back.index);
    c1.start().expect("start");
    let id = trigger.fire().expect("fire");
    let f = c1.next_frame(POLL).expect("frame after replug");
    assert_eq!(f.sequence, 0, "sequence restarts after a reconnect");
    assert!(f.flags.contains(FrameFlags::RESTARTED));
    assert_eq!(f.trigger_seq, Some(id.seq));
    let f0 = c0.next_frame(POLL).expect("c0");
    assert_eq!(f0.sequence, id.seq, "c0's sequence kept counting");
}

#[test]
fn test_pattern_survives_sensor_noise_and_vignetting() {
    let r = rig(3, "seed = 25\npixel_noise_dn = 6.0\nvignetting = 0.4");
    let mut backend = SimBackend::from_rig(&r).expect("backend");
    let mut cams: Vec<Box<dyn Camera>> = r
        .cameras
        .iter()
        .map(|s| backend.open(s).expect("open"))
        .collect();
    for c in &mut cams {
        c.start().expect("start");
    }
    let mut trigger = backend.trigger();
    trigger.arm().expect("arm");
    for k in 0..50u64 {
        trigger.fire().expect("fire");
        for (ci, c) in cams.iter_mut().enumerate() {
            let f = c.next_frame(POLL).expect("frame");
            let Payload::U8(img) = &f.payload else {
                panic!("GREY8")
            };
            assert_eq!((img.width, img.height, img.channels), (96, 24, 1));
            assert_eq!(
                TestPattern::decode(img),
                Some((ci, k)),
                "camera {ci} frame {k}"
            );
        }
    }
}

#[test]
fn unsupported_format_is_refused() {
    let text = "[rig]\nid = \"m\"\nsync_tolerance_us = 100.0\n[trigger]\nsource = \"software\"\nrate_hz = 30.0\n\
        [[camera]]\nid = \"m\"\nbackend = \"sim\"\nserial = \"M\"\nresolution = [64, 48]\n\
        pixel_format = \"MJPEG\"\nfps = 30.0\nexposure_us = 1000.0\n[sim]\nseed = 1\n";
    let r = Rig::parse(text, "mjpeg.toml").expect("rig");
    let mut backend = SimBackend::from_rig(&r).expect("backend");
    let err = backend.open(&r.cameras[0]).err();
    assert!(
        matches!(err, Some(CaptureError::Unsupported { .. })),
        "the test pattern cannot encode JPEG: {err:?}"
    );
}

#[test]
fn shipped_sim_rigs_run() {
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../rigs");
    for name in [
        "sim-planar-4x2.toml",
        "sim-dome-12.toml",
        "sim-fisheye.toml",
        "sim-phone-rgbd.toml",
    ] {
        let r = Rig::load(dir.join(name)).unwrap_or_else(|e| panic!("{e}"));
        let mut backend = SimBackend::from_rig(&r).expect("backend");
        let devices = backend.enumerate();
        assert_eq!(devices.len(), r.cameras.len(), "{name}");
        let mut cams: Vec<Box<dyn Camera>> = Vec::new();
        for spec in &r.cameras {
            let mut c = backend.open(spec).unwrap_or_else(|e| panic!("{name}: {e}"));
            // Small frames keep the test fast; timing does not depend on resolution.
            let mut s = spec.settings.clone();
            s.width = 128;
            s.height = 32;
            c.configure(&s).expect("configure");
            c.start().expect("start");
            cams.push(c);
        }
        let mut trigger = backend.trigger();
        trigger.arm().expect("arm");
        let mut got = 0;
        for _ in 0..20 {
            trigger.fire().expect("fire");
            for c in &mut cams {
                if let Ok(f) = c.next_frame(Duration::from_millis(100)) {
                    assert_eq!((f.width, f.height), (128, 32), "{name}");
                    got += 1;
                }
            }
        }
        // Drop rates in the shipped rigs are <= 1 %: most of the 20 x N exposures arrive.
        let want = 20 * cams.len();
        assert!(got * 10 >= want * 8, "{name}: got {got} of {want} frames");
    }
}
