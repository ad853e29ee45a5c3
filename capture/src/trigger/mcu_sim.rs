//! The trigger box's firmware, simulated on the master side of a pseudo-terminal: the host
//! opens the slave path with [`super::SerialLine`] and talks the real protocol. Faults on
//! request: lost pulse reports, injected malformed lines, a sequence reset, a 32-bit clock
//! that wraps, and disconnection (shutdown closes the master).
//!
//! Pulse timestamps are the scheduled edges (`arm + k / rate`, µs), as a hardware timer
//! capture would stamp them, so they are exact whatever the host's thread scheduling does;
//! only the time at which reports arrive depends on it.

use std::io;
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use parallax_core::time::host_mono_now_ns;

use super::serial::{open_pty_pair, poll_fd, read_some, take_line, write_all_fd, SerialLine};

/// Line speed the pty is set to (a pty ignores it; a real box's CDC-ACM does too).
const HOST_BAUD: u32 = 115_200;
/// Longest the firmware loop sleeps between checks of its stop flag.
const IDLE_POLL: Duration = Duration::from_millis(5);
/// How long the firmware waits on a full pty before dropping a line (the host is not reading).
const MCU_WRITE_TIMEOUT: Duration = Duration::from_millis(100);

/// Behaviour and faults of a [`SimulatedMcu`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct McuOptions {
    /// The MCU's microsecond counter when the firmware starts.
    pub start_time_us: u64,
    /// Wrap the counter at 2^32 µs, like `micros()` on a 32-bit MCU.
    pub wrap_32bit: bool,
    /// Pulses whose `T` report is never sent (lost on the line).
    pub drop_reports: Vec<u64>,
    /// Raw lines (without newline) sent right after the report of pulse `seq`.
    pub inject_after: Vec<(u64, Vec<u8>)>,
    /// After pulse `seq`, the sequence restarts at 0 (a reset the host did not ask for).
    pub reset_after: Option<u64>,
    /// Send a `# …` banner line at start, as firmware does on boot.
    pub banner: bool,
}

/// What the firmware did, returned by [`SimulatedMcu::shutdown`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct McuLog {
    /// Commands received, in order.
    pub commands: Vec<String>,
    /// `(seq, mcu_time_us unwrapped)` of every pulse output, reported or not.
    pub pulses: Vec<(u64, u64)>,
    /// The host's `CLOCK_MONOTONIC` when the MCU's counter read
    /// [`McuLog::start_time_us`], ns. The firmware's counter runs on that clock, so a pulse's
    /// edge on this host is exact ([`McuLog::edges_host_mono_ns`]): tests and benches score
    /// frame times against the box's own edges.
    pub t0_host_mono_ns: i64,
    /// [`McuOptions::start_time_us`].
    pub start_time_us: u64,
}

impl McuLog {
    /// Every pulse output as `(seq, edge on this host's CLOCK_MONOTONIC in ns)`, in order.
    pub fn edges_host_mono_ns(&self) -> Vec<(u64, i64)> {
        self.pulses
            .iter()
            .map(|&(seq, t_us)| {
                let since_us = t_us.saturating_sub(self.start_time_us) as i64;
                (seq, self.t0_host_mono_ns + since_us * 1000)
            })
            .collect()
    }
}

/// A running simulated trigger box.
pub struct SimulatedMcu {
    path: PathBuf,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<McuLog>>,
}

impl SimulatedMcu {
    /// Starts the firmware on a new pty pair.
    pub fn spawn(opts: McuOptions) -> io::Result<SimulatedMcu> {
        let (master, path) = open_pty_pair()?;
        // Raw mode before the firmware writes anything (a pty starts in cooked mode with echo,
        // which would bounce the banner back as a command), and an open slave so the master
        // never reads EIO while the host has not opened it yet.
        let keepalive = SerialLine::open(&path, HOST_BAUD)?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("sim-trigger-mcu".into())
            .spawn(move || Firmware::new(master, keepalive, opts).run(&flag))?;
        Ok(SimulatedMcu {
            path,
            stop,
            handle: Some(handle),
        })
    }

    /// The pty slave the host opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Stops the firmware and closes the master side (the host then sees a disconnect).
    pub fn shutdown(mut self) -> McuLog {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> McuLog {
        self.stop.store(true, Ordering::SeqCst);
        self.handle
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for SimulatedMcu {
    fn drop(&mut self) {
        let _ = self.stop_and_join();
    }
}

struct Firmware {
    master: OwnedFd,
    _keepalive: SerialLine,
    opts: McuOptions,
    /// The firmware's clock origin on the host's `CLOCK_MONOTONIC` (the counter runs on it).
    t0_mono_ns: i64,
    inbuf: Vec<u8>,
    armed: bool,
    rate_hz: f64,
    arm_us: u64,
    /// Periodic pulses output since `ARM`.
    k: u64,
    seq: u64,
    pulses_since_arm: u64,
    reset_done: bool,
    log: McuLog,
}

impl Firmware {
    fn new(master: OwnedFd, keepalive: SerialLine, opts: McuOptions) -> Firmware {
        let t0_mono_ns = host_mono_now_ns();
        let start_time_us = opts.start_time_us;
        Firmware {
            master,
            _keepalive: keepalive,
            opts,
            t0_mono_ns,
            inbuf: Vec::new(),
            armed: false,
            rate_hz: 0.0,
            arm_us: 0,
            k: 0,
            seq: 0,
            pulses_since_arm: 0,
            reset_done: false,
            log: McuLog {
                t0_host_mono_ns: t0_mono_ns,
                start_time_us,
                ..Default::default()
            },
        }
    }

    fn now_us(&self) -> u64 {
        let since_ns = (host_mono_now_ns() - self.t0_mono_ns).max(0);
        self.opts.start_time_us + (since_ns / 1000) as u64
    }

    fn raw(&self, us: u64) -> u64 {
        if self.opts.wrap_32bit {
            us & 0xffff_ffff
        } else {
            us
        }
    }

    fn send(&mut self, line: &[u8]) {
        let mut b = line.to_vec();
        b.push(b'\n');
        // A host that is not reading loses lines, as on a real UART.
        let _ = write_all_fd(self.master.as_raw_fd(), &b, MCU_WRITE_TIMEOUT);
    }

    fn due_us(&self) -> Option<u64> {
        (self.armed && self.rate_hz > 0.0)
            .then(|| self.arm_us + ((self.k + 1) as f64 * 1e6 / self.rate_hz).round() as u64)
    }

    fn pulse(&mut self, t_us: u64) {
        let seq = self.seq;
        self.log.pulses.push((seq, t_us));
        if !self.opts.drop_reports.contains(&seq) {
            let line = format!("T {seq} {}", self.raw(t_us));
            self.send(line.as_bytes());
        }
        let injected: Vec<Vec<u8>> = self
            .opts
            .inject_after
            .iter()
            .filter(|(s, _)| *s == seq)
            .map(|(_, l)| l.clone())
            .collect();
        for l in injected {
            self.send(&l);
        }
        self.pulses_since_arm += 1;
        if self.opts.reset_after == Some(seq) && !self.reset_done {
            self.reset_done = true;
            self.seq = 0;
        } else {
            self.seq += 1;
        }
    }

    fn command(&mut self, line: &[u8]) {
        let text = String::from_utf8_lossy(line).trim().to_string();
        self.log.commands.push(text.clone());
        let fields: Vec<&str> = text.split_ascii_whitespace().collect();
        match fields.as_slice() {
            ["ARM", rate] => match rate.parse::<f64>() {
                Ok(r) if r.is_finite() && r >= 0.0 => {
                    self.armed = true;
                    self.rate_hz = r;
                    self.arm_us = self.now_us();
                    self.k = 0;
                    self.seq = 0;
                    self.pulses_since_arm = 0;
                    self.send(format!("OK ARM {rate}").as_bytes());
                }
                _ => self.send(b"ERR bad rate"),
            },
            ["FIRE"] if !self.armed => self.send(b"ERR not armed"),
            ["FIRE"] if self.rate_hz > 0.0 => self.send(b"ERR busy"),
            ["FIRE"] => {
                let t = self.now_us();
                self.pulse(t);
            }
            ["STOP"] => {
                self.armed = false;
                let n = self.pulses_since_arm;
                self.send(format!("OK STOP {n}").as_bytes());
            }
            ["PING"] => {
                let t = self.raw(self.now_us());
                self.send(format!("PONG {t}").as_bytes());
            }
            _ => self.send(b"ERR unknown command"),
        }
    }

    fn run(mut self, stop: &AtomicBool) -> McuLog {
        if self.opts.banner {
            self.send(b"# parallax sim trigger box, protocol 1");
        }
        let fd = self.master.as_raw_fd();
        while !stop.load(Ordering::SeqCst) {
            let now = self.now_us();
            let wait = match self.due_us() {
                Some(due) if due <= now => Duration::ZERO,
                Some(due) => Duration::from_micros(due - now).min(IDLE_POLL),
                None => IDLE_POLL,
            };
            match poll_fd(fd, libc::POLLIN, wait) {
                Ok(true) => match read_some(fd, &mut self.inbuf) {
                    Ok(n) if n > 0 => {}
                    // EIO / EOF: no slave open (yet, or any more). Idle rather than spin.
                    _ => std::thread::sleep(IDLE_POLL),
                },
                Ok(false) => {}
                Err(_) => std::thread::sleep(IDLE_POLL),
            }
            while let Some(l) = take_line(&mut self.inbuf) {
                self.command(&l);
            }
            while let Some(due) = self.due_us() {
                if due > self.now_us() {
                    break;
                }
                self.k += 1;
                self.pulse(due);
            }
        }
        self.log
    }
}
