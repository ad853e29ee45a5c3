//! Hardware trigger boxes: a microcontroller pulses the cameras' trigger inputs and reports each
//! pulse's sequence number and MCU timestamp over a line protocol (`PROTOCOL.md` beside this
//! file). [`TriggerBox`] speaks that protocol over any [`LineIo`] — a serial line
//! ([`SerialLine`], termios via libc, no udev), or USB reports (`parallax::trigger::usb`, the root crate's `usb-trigger`
//! feature: nusb is a device stack, so it stays with the composition root) — and
//! implements [`TriggerSource`]. [`SimulatedMcu`] is the box's firmware on a pseudo-terminal,
//! with fault injection, for tests.
//!
//! `TriggerBox::fire` behaves the same in both modes, so a capture loop is one `fire` per
//! frameset: armed with a rate it waits for the box's next periodic pulse; armed for single
//! shots (`rate_hz` `None`) it sends `FIRE` and waits for that pulse's report.

pub mod follow;
pub mod mcu_sim;
pub mod serial;

use std::collections::VecDeque;
use std::io;
use std::time::{Duration, Instant};

use parallax_core::capture::{CaptureError, TriggerId, TriggerSource};
use parallax_core::rig::{TriggerConfig, TriggerKind};
use parallax_core::time::host_mono_now_ns;

pub use follow::{FollowedPulse, PulseFeed, PulseFollower, PulseTarget};
pub use mcu_sim::{McuLog, McuOptions, SimulatedMcu};
pub use serial::{open_pty_pair, SerialLine};

/// Longest line either side sends, bytes including the newline (protocol rule).
pub const MAX_LINE_BYTES: usize = 80;
/// How long the host waits for a reply (`OK`, `PONG`, a `FIRE`'s pulse). A USB CDC round trip
/// is about 1 ms; the margin covers a loaded host.
pub const REPLY_TIMEOUT: Duration = Duration::from_millis(500);
/// Periodic mode: `fire` waits this many trigger periods (at least [`REPLY_TIMEOUT`]) for the
/// next pulse before reporting a timeout, so one lost report does not end capture.
pub const PULSE_WAIT_PERIODS: f64 = 3.0;
/// A 32-bit microsecond counter wraps at 2^32 µs (71.6 min).
const WRAP_US: u64 = 1 << 32;
/// A step backwards larger than this is a wrap, a smaller one a non-monotonic clock.
const WRAP_DETECT_US: u64 = 1 << 31;

/// A transport carrying protocol lines.
pub trait LineIo: Send {
    /// The next complete line without its terminator, waiting at most `timeout`; `Ok(None)`
    /// when none arrived. `ErrorKind::UnexpectedEof` (or EIO/ENODEV) means the device is gone.
    fn read_line(&mut self, timeout: Duration) -> io::Result<Option<Vec<u8>>>;
    /// Sends one line (the newline is added).
    fn write_line(&mut self, line: &str) -> io::Result<()>;
}

/// A parsed box → host line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BoxLine {
    /// `T <seq> <mcu_time_us>`.
    Pulse { seq: u64, mcu_time_us: u64 },
    /// `OK <rest>`.
    Ok(String),
    /// `PONG <mcu_time_us>`.
    Pong(u64),
    /// `ERR <reason>`.
    Err(String),
    /// `# <text>`.
    Comment(String),
}

/// Parses one box → host line (without its newline; a trailing `\r` is allowed).
pub fn parse_line(bytes: &[u8]) -> Result<BoxLine, String> {
    if bytes.len() >= MAX_LINE_BYTES {
        return Err(format!(
            "line of {} bytes, limit {}",
            bytes.len(),
            MAX_LINE_BYTES - 1
        ));
    }
    let text = std::str::from_utf8(bytes)
        .ok()
        .filter(|t| t.is_ascii())
        .ok_or_else(|| format!("non-ASCII bytes {bytes:02x?}"))?;
    let text = text.strip_suffix('\r').unwrap_or(text);
    if let Some(rest) = text.strip_prefix('#') {
        return Ok(BoxLine::Comment(rest.trim().to_string()));
    }
    let fields: Vec<&str> = text.split_ascii_whitespace().collect();
    let num = |s: &str, what: &str| -> Result<u64, String> {
        s.parse::<u64>()
            .map_err(|_| format!("`{text}`: {what} `{s}` is not an unsigned integer"))
    };
    match fields.as_slice() {
        ["T", seq, t] => Ok(BoxLine::Pulse {
            seq: num(seq, "seq")?,
            mcu_time_us: num(t, "mcu_time_us")?,
        }),
        ["T", ..] => Err(format!("`{text}`: want `T <seq> <mcu_time_us>`")),
        ["PONG", t] => Ok(BoxLine::Pong(num(t, "mcu_time_us")?)),
        ["OK", rest @ ..] => Ok(BoxLine::Ok(rest.join(" "))),
        ["ERR", rest @ ..] => Ok(BoxLine::Err(rest.join(" "))),
        _ => Err(format!("`{text}`: unknown line")),
    }
}

/// One trigger pulse as the host saw it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pulse {
    /// Sequence number since `ARM`.
    pub seq: u64,
    /// MCU clock at the pulse edge, µs, unwrapped to 64 bits.
    pub mcu_time_us: u64,
    /// Host monotonic clock when the report was read, ns.
    pub host_recv_ns: i64,
    /// Pulse time on the host monotonic clock, `mcu_time + offset` (see [`PulseTracker`]), ns.
    pub host_est_ns: i64,
    /// Reports lost just before this one (sequence gap).
    pub lost_before: u64,
}

/// Counters over the life of a trigger box.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TriggerStats {
    /// Pulse reports received.
    pub pulses: u64,
    /// Pulses whose reports never arrived (sequence gaps).
    pub lost: u64,
    /// Lines that did not parse.
    pub malformed: u64,
    /// MCU timestamps that went backwards by less than a wrap.
    pub non_monotonic: u64,
    /// Sequence numbers that went backwards (box reset without `ARM`).
    pub resets: u64,
    /// 32-bit counter wraps unwrapped.
    pub wraps: u64,
}

/// Sequence-gap accounting, MCU clock unwrapping and MCU → host offset estimation: the pure
/// part of the host side.
#[derive(Clone, Debug, Default)]
pub struct PulseTracker {
    expected_seq: u64,
    last_raw_us: Option<u64>,
    wrap_base_us: u64,
    /// min over pulses of `host_recv_ns − mcu_ns`.
    offset_ns: Option<i64>,
    pub stats: TriggerStats,
}

impl PulseTracker {
    /// Forgets the sequence and clock history (after `ARM`); counters are kept.
    pub fn reset_sequence(&mut self) {
        self.expected_seq = 0;
        self.last_raw_us = None;
        self.wrap_base_us = 0;
        self.offset_ns = None;
    }

    /// Current MCU → host offset estimate, ns (`host_ns ≈ mcu_ns + offset`).
    pub fn offset_ns(&self) -> Option<i64> {
        self.offset_ns
    }

    /// Unwraps a raw MCU timestamp.
    pub fn unwrap_us(&mut self, raw_us: u64) -> u64 {
        if let Some(last) = self.last_raw_us {
            if raw_us < last {
                if last - raw_us > WRAP_DETECT_US {
                    self.wrap_base_us += WRAP_US;
                    self.stats.wraps += 1;
                } else {
                    self.stats.non_monotonic += 1;
                }
            }
        }
        self.last_raw_us = Some(raw_us);
        self.wrap_base_us + raw_us
    }

    /// Accounts one `T <seq> <raw_us>` report received at `host_recv_ns`.
    pub fn observe(&mut self, seq: u64, raw_us: u64, host_recv_ns: i64) -> Pulse {
        let mut lost_before = 0;
        if seq > self.expected_seq {
            lost_before = seq - self.expected_seq;
            self.stats.lost += lost_before;
        } else if seq < self.expected_seq {
            self.stats.resets += 1;
            self.last_raw_us = None;
            self.wrap_base_us = 0;
            self.offset_ns = None;
        }
        self.expected_seq = seq + 1;
        self.stats.pulses += 1;
        let mcu_time_us = self.unwrap_us(raw_us);
        let mcu_ns = i64::try_from(mcu_time_us.saturating_mul(1000)).unwrap_or(i64::MAX);
        let off = host_recv_ns.saturating_sub(mcu_ns);
        let offset = self.offset_ns.map_or(off, |o| o.min(off));
        self.offset_ns = Some(offset);
        Pulse {
            seq,
            mcu_time_us,
            host_recv_ns,
            host_est_ns: mcu_ns.saturating_add(offset),
            lost_before,
        }
    }
}

/// A trigger box speaking the line protocol over `L`.
pub struct TriggerBox<L: LineIo> {
    line: L,
    name: String,
    /// `None`: single shots on `fire`.
    rate_hz: Option<f64>,
    armed: bool,
    tracker: PulseTracker,
    pending: VecDeque<Pulse>,
}

fn is_disconnect(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::UnexpectedEof
        || matches!(
            e.raw_os_error(),
            Some(libc::EIO | libc::ENODEV | libc::ENXIO)
        )
}

impl<L: LineIo> TriggerBox<L> {
    /// A box on `line`, named `name` in errors (the device path). `rate_hz` `Some(r)`: `arm`
    /// starts periodic pulses at `r` Hz; `None`: each `fire` is one `FIRE` command.
    pub fn new(line: L, name: impl Into<String>, rate_hz: Option<f64>) -> TriggerBox<L> {
        TriggerBox {
            line,
            name: name.into(),
            rate_hz,
            armed: false,
            tracker: PulseTracker::default(),
            pending: VecDeque::new(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> TriggerStats {
        self.tracker.stats
    }

    /// MCU → host clock offset estimate, ns.
    pub fn offset_ns(&self) -> Option<i64> {
        self.tracker.offset_ns()
    }

    fn io_error(&self, e: io::Error) -> CaptureError {
        if is_disconnect(&e) {
            CaptureError::Disconnected {
                camera: self.name.clone(),
            }
        } else {
            CaptureError::Io {
                camera: self.name.clone(),
                source: e,
            }
        }
    }

    fn send(&mut self, cmd: &str) -> Result<(), CaptureError> {
        self.line.write_line(cmd).map_err(|e| self.io_error(e))
    }

    /// Reads lines until `want` accepts one or `timeout` passes. Pulse reports are accounted
    /// and queued before `want` sees them (dropped instead when `drop_pulses`); malformed lines
    /// are counted and skipped.
    fn wait_for<T>(
        &mut self,
        timeout: Duration,
        drop_pulses: bool,
        mut want: impl FnMut(&BoxLine) -> Option<Result<T, String>>,
    ) -> Result<T, CaptureError> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = match self.line.read_line(left) {
                Ok(Some(l)) => l,
                Ok(None) => {
                    return Err(CaptureError::Timeout {
                        camera: self.name.clone(),
                        timeout,
                    })
                }
                Err(e) => return Err(self.io_error(e)),
            };
            let recv = host_mono_now_ns();
            match parse_line(&line) {
                Ok(parsed) => {
                    if let BoxLine::Pulse { seq, mcu_time_us } = parsed {
                        if drop_pulses {
                            continue;
                        }
                        let p = self.tracker.observe(seq, mcu_time_us, recv);
                        self.pending.push_back(p);
                    }
                    if let Some(r) = want(&parsed) {
                        return r.map_err(|what| CaptureError::State {
                            camera: self.name.clone(),
                            what,
                        });
                    }
                    if let BoxLine::Comment(c) = &parsed {
                        tracing::debug!("{}: # {c}", self.name);
                    }
                }
                Err(why) => {
                    self.tracker.stats.malformed += 1;
                    tracing::warn!("{}: malformed line skipped: {why}", self.name);
                }
            }
        }
    }

    /// The next pulse report, waiting at most `timeout`.
    pub fn next_pulse(&mut self, timeout: Duration) -> Result<Pulse, CaptureError> {
        if self.pending.is_empty() {
            self.wait_for(timeout, false, |l| {
                matches!(l, BoxLine::Pulse { .. }).then_some(Ok(()))
            })?;
        }
        self.pending
            .pop_front()
            .ok_or_else(|| CaptureError::Timeout {
                camera: self.name.clone(),
                timeout,
            })
    }

    /// Stops pulsing; returns the number of pulses the box says it sent since `ARM`.
    pub fn stop(&mut self) -> Result<u64, CaptureError> {
        self.send("STOP")?;
        self.armed = false;
        self.wait_for(REPLY_TIMEOUT, false, |l| match l {
            BoxLine::Ok(rest) if rest.starts_with("STOP") => Some(
                rest.split_ascii_whitespace()
                    .nth(1)
                    .and_then(|n| n.parse().ok())
                    .ok_or_else(|| format!("bad STOP reply `OK {rest}`")),
            ),
            BoxLine::Err(e) => Some(Err(format!("STOP refused: {e}"))),
            _ => None,
        })
    }

    /// `PING`: the MCU clock now, µs (raw, as the box sent it).
    pub fn ping(&mut self) -> Result<u64, CaptureError> {
        self.send("PING")?;
        self.wait_for(REPLY_TIMEOUT, false, |l| match l {
            BoxLine::Pong(t) => Some(Ok(*t)),
            BoxLine::Err(e) => Some(Err(format!("PING refused: {e}"))),
            _ => None,
        })
    }

    fn pulse_wait(&self) -> Duration {
        match self.rate_hz {
            Some(r) if r > 0.0 => {
                REPLY_TIMEOUT.max(Duration::from_secs_f64(PULSE_WAIT_PERIODS / r))
            }
            _ => REPLY_TIMEOUT,
        }
    }
}

/// Line speed when the rig file gives no `baud` (CDC-ACM ignores it; a UART box uses it).
pub const DEFAULT_BAUD: u32 = 115_200;

impl TriggerBox<SerialLine> {
    /// Opens the serial trigger box a rig file's `[trigger]` describes (`source = "serial"`,
    /// `device` a by-id path or serial number, optional `baud`, `rate_hz`).
    pub fn open_serial(cfg: &TriggerConfig) -> Result<TriggerBox<SerialLine>, CaptureError> {
        let name = "trigger".to_string();
        if cfg.kind != TriggerKind::Serial {
            return Err(CaptureError::Unsupported {
                camera: name,
                what: format!("trigger source `{}` is not a serial box", cfg.kind.name()),
            });
        }
        let m = cfg
            .device
            .as_ref()
            .ok_or_else(|| CaptureError::Unsupported {
                camera: name.clone(),
                what: "serial trigger without `device`".into(),
            })?;
        let path = SerialLine::resolve(m).map_err(|_| CaptureError::NotFound {
            camera: name.clone(),
            matcher: m.clone(),
        })?;
        let line = SerialLine::open(&path, cfg.baud.unwrap_or(DEFAULT_BAUD)).map_err(|e| {
            if e.kind() == io::ErrorKind::NotFound {
                CaptureError::NotFound {
                    camera: name.clone(),
                    matcher: m.clone(),
                }
            } else {
                CaptureError::Io {
                    camera: name.clone(),
                    source: e,
                }
            }
        })?;
        Ok(TriggerBox::new(
            line,
            format!("trigger:{}", path.display()),
            cfg.rate_hz.filter(|r| *r > 0.0),
        ))
    }
}

impl<L: LineIo> TriggerSource for TriggerBox<L> {
    fn arm(&mut self) -> Result<(), CaptureError> {
        let rate = self.rate_hz.unwrap_or(0.0);
        if !(rate.is_finite() && rate >= 0.0) {
            return Err(CaptureError::Unsupported {
                camera: self.name.clone(),
                what: format!("trigger rate {rate} Hz"),
            });
        }
        self.send(&format!("ARM {rate}"))?;
        // Reports still in flight from before belong to the old sequence: drop them.
        self.pending.clear();
        self.wait_for(REPLY_TIMEOUT, true, |l| match l {
            BoxLine::Ok(rest) if rest.starts_with("ARM") => Some(Ok(())),
            BoxLine::Err(e) => Some(Err(format!("ARM {rate} refused: {e}"))),
            _ => None,
        })?;
        self.tracker.reset_sequence();
        self.armed = true;
        Ok(())
    }

    fn fire(&mut self) -> Result<TriggerId, CaptureError> {
        if !self.armed {
            return Err(CaptureError::State {
                camera: self.name.clone(),
                what: "fire before arm".into(),
            });
        }
        let periodic = matches!(self.rate_hz, Some(r) if r > 0.0);
        if !periodic {
            let sent_ns = host_mono_now_ns();
            self.send("FIRE")?;
            self.wait_for(REPLY_TIMEOUT, false, |l| match l {
                BoxLine::Pulse { .. } => Some(Ok(())),
                BoxLine::Err(e) => Some(Err(format!("FIRE refused: {e}"))),
                _ => None,
            })?;
            // `wait_for` queued the accepted pulse last.
            let p = self.pending.pop_back().ok_or_else(|| CaptureError::State {
                camera: self.name.clone(),
                what: "FIRE reply lost".into(),
            })?;
            return Ok(TriggerId {
                seq: p.seq,
                host_mono_ns: sent_ns,
            });
        }
        let p = self.next_pulse(self.pulse_wait())?;
        Ok(TriggerId {
            seq: p.seq,
            host_mono_ns: p.host_est_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_protocol_lines() {
        assert_eq!(
            parse_line(b"T 12 4000000123\r"),
            Ok(BoxLine::Pulse {
                seq: 12,
                mcu_time_us: 4_000_000_123
            })
        );
        assert_eq!(parse_line(b"PONG 77"), Ok(BoxLine::Pong(77)));
        assert_eq!(parse_line(b"OK ARM 30"), Ok(BoxLine::Ok("ARM 30".into())));
        assert_eq!(
            parse_line(b"ERR not armed"),
            Ok(BoxLine::Err("not armed".into()))
        );
        assert_eq!(parse_line(b"# hello"), Ok(BoxLine::Comment("hello".into())));
        for bad in [
            &b"T 5"[..],
            b"T 1 2 3",
            b"T -1 5",
            b"T x 5",
            b"T 1 5.5",
            b"bogus",
            b"\xff\xfe",
            b"",
        ] {
            assert!(parse_line(bad).is_err(), "{bad:?} should not parse");
        }
        assert!(
            parse_line(&[b'#'; MAX_LINE_BYTES]).is_err(),
            "over-long line"
        );
    }

    #[test]
    fn gaps_count_as_lost_and_restarts_as_resets() {
        let mut t = PulseTracker::default();
        let seqs = [0u64, 1, 2, 4, 5, 9, 10];
        let lost: Vec<u64> = seqs
            .iter()
            .map(|&s| t.observe(s, 1000 * s, 0).lost_before)
            .collect();
        assert_eq!(lost, [0, 0, 0, 1, 0, 3, 0]);
        assert_eq!(t.stats.lost, 4);
        assert_eq!(t.stats.pulses, 7);
        let p = t.observe(0, 50, 0);
        assert_eq!((p.lost_before, t.stats.resets), (0, 1));
        assert_eq!(t.observe(1, 60, 0).lost_before, 0);
    }

    #[test]
    fn unwraps_a_32_bit_clock_and_flags_backward_steps() {
        let mut t = PulseTracker::default();
        let near = (1u64 << 32) - 1500;
        assert_eq!(t.unwrap_us(near), near);
        // 1000 µs later, across the wrap.
        assert_eq!(t.unwrap_us(near + 1000), near + 1000);
        assert_eq!(t.unwrap_us((near + 2000) & 0xffff_ffff), near + 2000);
        assert_eq!(t.stats.wraps, 1);
        // A small step back is not a wrap.
        assert_eq!(t.unwrap_us((near + 1900) & 0xffff_ffff), near + 1900);
        assert_eq!((t.stats.wraps, t.stats.non_monotonic), (1, 1));
    }

    #[test]
    fn offset_is_the_least_delayed_report() {
        let mut t = PulseTracker::default();
        // True offset 5 ms; report delays 3, 1, 2 ms.
        let true_off_ns = 5_000_000i64;
        for (seq, delay_ns) in [(0u64, 3_000_000i64), (1, 1_000_000), (2, 2_000_000)] {
            let mcu_us = 10_000 * seq;
            t.observe(seq, mcu_us, mcu_us as i64 * 1000 + true_off_ns + delay_ns);
        }
        let est = t.offset_ns().unwrap();
        assert_eq!(
            est,
            true_off_ns + 1_000_000,
            "ours={est} want true+min delay"
        );
        // A later, more delayed report is placed at its MCU time plus the estimate.
        let p = t.observe(3, 30_000, 30_000_000 + true_off_ns + 4_000_000);
        assert_eq!(p.host_est_ns, 30_000_000 + est);
    }

    /// The simulated box's log places every pulse on this host's monotonic clock exactly, so
    /// benches and tests score frame times against it. Causality bounds the host's view of
    /// it from both sides whatever the scheduler does: a report is read after its edge, and
    /// the least-delayed-report offset places no pulse before its edge.
    #[test]
    fn the_simulated_box_log_gives_its_edges_on_this_clock() {
        let mcu = SimulatedMcu::spawn(McuOptions::default()).unwrap();
        let line = SerialLine::open(mcu.path(), DEFAULT_BAUD).unwrap();
        let mut b = TriggerBox::new(line, "sim", Some(200.0));
        b.arm().unwrap();
        let pulses: Vec<Pulse> = (0..20)
            .map(|_| b.next_pulse(Duration::from_secs(10)).unwrap())
            .collect();
        drop(b);
        let log = mcu.shutdown();
        let edges: std::collections::BTreeMap<u64, i64> =
            log.edges_host_mono_ns().into_iter().collect();
        assert!(log.t0_host_mono_ns > 0);
        for p in &pulses {
            let edge = edges[&p.seq];
            assert!(
                p.host_recv_ns >= edge,
                "pulse {}: report read {} ns before its edge",
                p.seq,
                edge - p.host_recv_ns
            );
            assert!(
                p.host_est_ns >= edge,
                "pulse {}: placed {} ns before its edge",
                p.seq,
                edge - p.host_est_ns
            );
        }
        // Consecutive edges one period (5 ms at 200 Hz) apart, to the MCU's microsecond.
        let e: Vec<i64> = pulses.iter().map(|p| edges[&p.seq]).collect();
        for w in e.windows(2) {
            assert!((w[1] - w[0] - 5_000_000).abs() <= 1000, "edges {w:?}");
        }
    }
}
