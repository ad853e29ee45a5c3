//! The serial trigger box against the simulated MCU on a pty pair: the real line protocol
//! through termios, with lost reports, malformed lines, a 32-bit clock wrap, a box reset and a
//! disconnect.

use std::time::Duration;

use parallax::trigger::{McuOptions, SerialLine, SimulatedMcu, TriggerBox};
use parallax_core::capture::{CaptureError, TriggerSource};

/// Generous bound on waiting for one report (the box is a thread on this host); never a
/// timing assertion, only how long a broken test may hang.
const WAIT: Duration = Duration::from_secs(2);
/// Pulse rate of the periodic tests: fast so the tests are short; the timestamps are exact.
const RATE_HZ: f64 = 500.0;
const PERIOD_US: u64 = 2000;

fn open(mcu: &SimulatedMcu, rate: Option<f64>) -> TriggerBox<SerialLine> {
    let line = SerialLine::open(mcu.path(), 115_200).unwrap();
    TriggerBox::new(line, mcu.path().display().to_string(), rate)
}

#[test]
fn periodic_pulses_with_lost_reports_malformed_lines_and_clock_wrap() {
    // The counter starts 7 ms before its 32-bit wrap: pulses 3 and later are past it.
    let start = (1u64 << 32) - 7_000;
    let dropped = [3u64, 7, 8];
    let injected: Vec<(u64, Vec<u8>)> = vec![
        (5, b"T 6".to_vec()),
        (5, b"T x 5".to_vec()),
        (5, b"bogus line".to_vec()),
        (5, vec![0xff, 0xfe, b'T']),
        (11, b"# debug text is ignored, not malformed".to_vec()),
    ];
    let mcu = SimulatedMcu::spawn(McuOptions {
        start_time_us: start,
        wrap_32bit: true,
        drop_reports: dropped.to_vec(),
        inject_after: injected,
        banner: true,
        ..Default::default()
    })
    .unwrap();
    let mut tb = open(&mcu, Some(RATE_HZ));
    tb.arm().unwrap();
    let mut pulses = Vec::new();
    while pulses.len() < 17 {
        pulses.push(tb.next_pulse(WAIT).unwrap());
    }
    // The offset over exactly these 17 reports: fire()'s pulse (seq 20) also updates the
    // least-delay estimate, and when its report happens to be the least delayed, the
    // tightest of these 17 sits above it (a flake seen under load).
    let tb_offset = tb.offset_ns().unwrap();
    // fire() in periodic mode is the next pulse.
    let id = tb.fire().unwrap();
    let sent = tb.stop().unwrap();
    let stats = tb.stats();
    let log = mcu.shutdown();

    let seqs: Vec<u64> = pulses.iter().map(|p| p.seq).collect();
    let want: Vec<u64> = (0..20).filter(|s| !dropped.contains(s)).collect();
    assert_eq!(seqs, want);
    assert_eq!(id.seq, 20);
    assert!(sent >= 21, "box sent {sent} pulses, host saw up to seq 20");
    let lost: Vec<(u64, u64)> = pulses
        .iter()
        .filter(|p| p.lost_before > 0)
        .map(|p| (p.seq, p.lost_before))
        .collect();
    assert_eq!(lost, [(4, 1), (9, 2)]);
    assert_eq!(stats.lost, 3);
    assert_eq!(stats.malformed, 4, "{stats:?}");
    assert_eq!(stats.wraps, 1, "{stats:?}");
    assert_eq!(stats.non_monotonic, 0);
    // Unwrapped MCU times: exactly one period apart from pulse 0, across the wrap, and equal
    // to what the box output.
    let t0 = pulses[0].mcu_time_us;
    for p in &pulses {
        assert_eq!(p.mcu_time_us - t0, p.seq * PERIOD_US, "pulse {}", p.seq);
        let (_, truth) = log.pulses.iter().find(|(s, _)| *s == p.seq).unwrap();
        assert_eq!(p.mcu_time_us, *truth, "pulse {}", p.seq);
    }
    assert!(t0 < 1 << 32 && pulses.last().unwrap().mcu_time_us > 1 << 32);
    // The offset is the least-delayed report: no pulse is placed after its report arrived,
    // and the tightest one exactly at it.
    let off = tb_offset;
    let slack: Vec<i64> = pulses
        .iter()
        .map(|p| p.host_recv_ns - (p.mcu_time_us as i64 * 1000 + off))
        .collect();
    assert!(slack.iter().all(|&s| s >= 0), "{slack:?}");
    assert_eq!(slack.iter().min(), Some(&0), "{slack:?}");
    assert_eq!(log.commands.first().map(String::as_str), Some("ARM 500"));
    assert_eq!(log.commands.last().map(String::as_str), Some("STOP"));
}

#[test]
fn single_shots_number_from_zero_after_each_arm() {
    let mcu = SimulatedMcu::spawn(McuOptions::default()).unwrap();
    let mut tb = open(&mcu, None);
    assert!(matches!(tb.fire(), Err(CaptureError::State { .. })));
    tb.arm().unwrap();
    let seqs: Vec<u64> = (0..5).map(|_| tb.fire().unwrap().seq).collect();
    assert_eq!(seqs, [0, 1, 2, 3, 4]);
    tb.arm().unwrap();
    assert_eq!(tb.fire().unwrap().seq, 0);
    let t1 = tb.ping().unwrap();
    let t2 = tb.ping().unwrap();
    assert!(t2 >= t1, "MCU clock went back: {t1} then {t2}");
    assert_eq!(tb.stop().unwrap(), 1);
    assert_eq!(tb.stats().lost, 0);
    let log = mcu.shutdown();
    assert_eq!(log.pulses.len(), 6);
}

#[test]
fn box_reset_is_counted_and_sequence_follows_the_box() {
    let mcu = SimulatedMcu::spawn(McuOptions {
        reset_after: Some(4),
        ..Default::default()
    })
    .unwrap();
    let mut tb = open(&mcu, Some(RATE_HZ));
    tb.arm().unwrap();
    let seqs: Vec<u64> = (0..8).map(|_| tb.next_pulse(WAIT).unwrap().seq).collect();
    assert_eq!(seqs, [0, 1, 2, 3, 4, 0, 1, 2]);
    assert_eq!(tb.stats().resets, 1);
    assert_eq!(tb.stats().lost, 0);
}

#[test]
fn disconnect_is_reported() {
    let mcu = SimulatedMcu::spawn(McuOptions::default()).unwrap();
    let mut tb = open(&mcu, Some(RATE_HZ));
    tb.arm().unwrap();
    tb.next_pulse(WAIT).unwrap();
    drop(mcu);
    // Reports already queued may still be read; then the line is gone.
    let err = loop {
        match tb.next_pulse(WAIT) {
            Ok(_) => continue,
            Err(e) => break e,
        }
    };
    assert!(matches!(err, CaptureError::Disconnected { .. }), "{err}");
}

#[test]
fn opens_from_a_rig_trigger_section() {
    use parallax_core::capture::DeviceMatch;
    use parallax_core::rig::{TriggerConfig, TriggerKind};
    let mcu = SimulatedMcu::spawn(McuOptions::default()).unwrap();
    let mut cfg = TriggerConfig {
        kind: TriggerKind::Serial,
        rate_hz: Some(RATE_HZ),
        device: Some(DeviceMatch::ById(mcu.path().display().to_string())),
        baud: Some(115_200),
        usb_vid_pid: None,
        action: None,
    };
    let mut tb = TriggerBox::open_serial(&cfg).unwrap();
    tb.arm().unwrap();
    assert_eq!(tb.fire().unwrap().seq, 0);
    assert_eq!(tb.fire().unwrap().seq, 1);
    cfg.device = Some(DeviceMatch::ById("/dev/serial/by-id/no-such-box".into()));
    assert!(matches!(
        TriggerBox::open_serial(&cfg),
        Err(CaptureError::NotFound { .. })
    ));
    cfg.kind = TriggerKind::Software;
    assert!(matches!(
        TriggerBox::open_serial(&cfg),
        Err(CaptureError::Unsupported { .. })
    ));
}
