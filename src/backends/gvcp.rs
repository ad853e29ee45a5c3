//! GigE Vision action commands (GVCP `ACTION_CMD`), sent over UDP by us: aravis has no API for
//! them. One datagram makes every camera whose device key, group key and group mask match
//! expose — now, or (scheduled, GEV 2.0 + PTP) when its clock reaches `action_time`.
//!
//! Packet layout (all fields big-endian), to the device's GVCP port 3956:
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 1 | `0x42` (GVCP command key) |
//! | 1 | 1 | flags: `0x01` acknowledge required, `0x80` scheduled (`action_time` present) |
//! | 2 | 2 | command `0x0100` (ACTION_CMD) |
//! | 4 | 2 | payload length: 12, or 20 when scheduled |
//! | 6 | 2 | request id (non-zero; the ACK echoes it) |
//! | 8 | 4 | device_key |
//! | 12 | 4 | group_key |
//! | 16 | 4 | group_mask |
//! | 20 | 8 | action_time (device clock ticks; PTP: ns) — scheduled only |
//!
//! The acknowledge is an 8-byte GVCP ack header: status (u16, 0 = success), `0x0101`
//! (ACTION_ACK), length 0, ack id = request id. Devices whose keys do not match stay silent,
//! so "no ACK" is normal for a non-addressed camera and only an error for one that should
//! have answered. Aravis' fake camera (`arv-fake-gv-camera-0.8`, 0.8.26) does not implement
//! ACTION_CMD and never answers it.

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use parallax_core::capture::{CaptureError, TriggerId, TriggerSource};
use thiserror::Error;

/// GVCP UDP port of every GigE Vision device.
pub const GVCP_PORT: u16 = 3956;
/// First byte of every GVCP command.
pub const GVCP_CMD_KEY: u8 = 0x42;
/// Flag: the device must acknowledge.
pub const FLAG_ACK_REQUIRED: u8 = 0x01;
/// ACTION_CMD flag: `action_time` is present (scheduled action).
pub const FLAG_SCHEDULED: u8 = 0x80;
pub const ACTION_CMD: u16 = 0x0100;
pub const ACTION_ACK: u16 = 0x0101;
/// GVCP header bytes.
pub const HEADER_LEN: usize = 8;
const ACTION_PAYLOAD_LEN: u16 = 12;
const SCHEDULED_PAYLOAD_LEN: u16 = 20;

/// The keys and (optional) schedule of one action command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActionCommand {
    pub device_key: u32,
    pub group_key: u32,
    pub group_mask: u32,
    /// Device time at which to act (PTP ns on GEV 2.0 cameras); `None`: act on receipt.
    pub action_time: Option<u64>,
}

impl From<parallax_core::rig::ActionCommand> for ActionCommand {
    fn from(a: parallax_core::rig::ActionCommand) -> Self {
        ActionCommand {
            device_key: a.device_key,
            group_key: a.group_key,
            group_mask: a.group_mask,
            action_time: None,
        }
    }
}

/// A decoded GVCP acknowledge header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ack {
    pub status: u16,
    pub command: u16,
    pub length: u16,
    pub ack_id: u16,
}

/// Malformed GVCP packets and action-command failures.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum GvcpError {
    #[error("GVCP packet of {0} bytes, too short")]
    Short(usize),
    #[error("not a GVCP command (first byte {0:#04x}, want 0x42)")]
    NotCommand(u8),
    #[error("GVCP command {0:#06x} is not ACTION_CMD")]
    NotAction(u16),
    #[error("ACTION_CMD payload length {len} does not match flags {flags:#04x}")]
    BadLength { len: u16, flags: u8 },
}

/// Encodes an ACTION_CMD datagram.
pub fn encode_action_cmd(cmd: &ActionCommand, req_id: u16, ack_required: bool) -> Vec<u8> {
    let mut flags = if ack_required { FLAG_ACK_REQUIRED } else { 0 };
    let len = if cmd.action_time.is_some() {
        flags |= FLAG_SCHEDULED;
        SCHEDULED_PAYLOAD_LEN
    } else {
        ACTION_PAYLOAD_LEN
    };
    let mut p = Vec::with_capacity(HEADER_LEN + len as usize);
    p.push(GVCP_CMD_KEY);
    p.push(flags);
    p.extend_from_slice(&ACTION_CMD.to_be_bytes());
    p.extend_from_slice(&len.to_be_bytes());
    p.extend_from_slice(&req_id.to_be_bytes());
    p.extend_from_slice(&cmd.device_key.to_be_bytes());
    p.extend_from_slice(&cmd.group_key.to_be_bytes());
    p.extend_from_slice(&cmd.group_mask.to_be_bytes());
    if let Some(t) = cmd.action_time {
        p.extend_from_slice(&t.to_be_bytes());
    }
    p
}

fn be16(b: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([b[at], b[at + 1]])
}

fn be32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Decodes an ACTION_CMD datagram: `(command, request id, ack required)`.
pub fn decode_action_cmd(b: &[u8]) -> Result<(ActionCommand, u16, bool), GvcpError> {
    if b.len() < HEADER_LEN {
        return Err(GvcpError::Short(b.len()));
    }
    if b[0] != GVCP_CMD_KEY {
        return Err(GvcpError::NotCommand(b[0]));
    }
    let (flags, command, len, req_id) = (b[1], be16(b, 2), be16(b, 4), be16(b, 6));
    if command != ACTION_CMD {
        return Err(GvcpError::NotAction(command));
    }
    let scheduled = flags & FLAG_SCHEDULED != 0;
    let want = if scheduled {
        SCHEDULED_PAYLOAD_LEN
    } else {
        ACTION_PAYLOAD_LEN
    };
    if len != want || b.len() < HEADER_LEN + len as usize {
        return Err(GvcpError::BadLength { len, flags });
    }
    let action_time = scheduled.then(|| {
        let mut t = [0u8; 8];
        t.copy_from_slice(&b[20..28]);
        u64::from_be_bytes(t)
    });
    Ok((
        ActionCommand {
            device_key: be32(b, 8),
            group_key: be32(b, 12),
            group_mask: be32(b, 16),
            action_time,
        },
        req_id,
        flags & FLAG_ACK_REQUIRED != 0,
    ))
}

/// Encodes a GVCP acknowledge header (no payload).
pub fn encode_ack(status: u16, command: u16, ack_id: u16) -> Vec<u8> {
    let mut p = Vec::with_capacity(HEADER_LEN);
    p.extend_from_slice(&status.to_be_bytes());
    p.extend_from_slice(&command.to_be_bytes());
    p.extend_from_slice(&0u16.to_be_bytes());
    p.extend_from_slice(&ack_id.to_be_bytes());
    p
}

/// Decodes a GVCP acknowledge header.
pub fn decode_ack(b: &[u8]) -> Result<Ack, GvcpError> {
    if b.len() < HEADER_LEN {
        return Err(GvcpError::Short(b.len()));
    }
    Ok(Ack {
        status: be16(b, 0),
        command: be16(b, 2),
        length: be16(b, 4),
        ack_id: be16(b, 6),
    })
}

/// Whether a camera with `device_key`, `group_key`, `group_mask` acts on `cmd` (GEV rule:
/// equal device and group keys, and a non-zero AND of the masks).
pub fn addresses(cmd: &ActionCommand, device_key: u32, group_key: u32, group_mask: u32) -> bool {
    cmd.device_key == device_key && cmd.group_key == group_key && cmd.group_mask & group_mask != 0
}

/// Sends action commands from one UDP socket and collects their acknowledges.
pub struct ActionSender {
    socket: UdpSocket,
    next_req_id: u16,
}

impl ActionSender {
    /// A sender bound to `bind` (`0.0.0.0:0` for any interface, an interface address to pick
    /// the camera network). Broadcast is enabled so subnet-broadcast destinations work.
    pub fn bind(bind: SocketAddr) -> io::Result<ActionSender> {
        let socket = UdpSocket::bind(bind)?;
        socket.set_broadcast(true)?;
        Ok(ActionSender {
            socket,
            next_req_id: 1,
        })
    }

    fn req_id(&mut self) -> u16 {
        let id = self.next_req_id;
        // GVCP request ids are non-zero.
        self.next_req_id = self.next_req_id.checked_add(1).unwrap_or(1);
        id
    }

    /// Sends `cmd` to `dest`. With `ack_wait` `Some(t)`, requests acknowledges and returns
    /// those that arrive within `t` (from every camera that acted; possibly none).
    pub fn send(
        &mut self,
        dest: SocketAddr,
        cmd: &ActionCommand,
        ack_wait: Option<Duration>,
    ) -> io::Result<(u16, Vec<(SocketAddr, Ack)>)> {
        let id = self.req_id();
        let pkt = encode_action_cmd(cmd, id, ack_wait.is_some());
        self.socket.send_to(&pkt, dest)?;
        let mut acks = Vec::new();
        let Some(wait) = ack_wait else {
            return Ok((id, acks));
        };
        let deadline = Instant::now() + wait;
        let mut buf = [0u8; 576];
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            self.socket.set_read_timeout(Some(left))?;
            match self.socket.recv_from(&mut buf) {
                Ok((n, from)) => {
                    if let Ok(a) = decode_ack(&buf[..n]) {
                        if a.command == ACTION_ACK && a.ack_id == id {
                            acks.push((from, a));
                        }
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                    ) =>
                {
                    break
                }
                Err(e) => return Err(e),
            }
        }
        Ok((id, acks))
    }
}

/// A [`TriggerSource`] firing GigE cameras by action command. `fire` sends one command; with
/// `expect_acks > 0` it waits for that many successful acknowledges and reports a timeout
/// otherwise (a camera that did not act).
pub struct ActionTrigger {
    sender: ActionSender,
    dest: SocketAddr,
    cmd: ActionCommand,
    expect_acks: usize,
    ack_wait: Duration,
    /// `(device clock now, lead)` for scheduled actions: act at `now() + lead`.
    schedule: Option<(fn() -> u64, u64)>,
    seq: u64,
    armed: bool,
}

/// Wait for acknowledges: GVCP devices answer within a few ms on a direct link.
pub const DEFAULT_ACK_WAIT: Duration = Duration::from_millis(50);

impl ActionTrigger {
    pub fn new(sender: ActionSender, dest: SocketAddr, cmd: ActionCommand) -> ActionTrigger {
        ActionTrigger {
            sender,
            dest,
            cmd,
            expect_acks: 0,
            ack_wait: DEFAULT_ACK_WAIT,
            schedule: None,
            seq: 0,
            armed: false,
        }
    }

    /// Waits for `n` acknowledges per `fire`.
    pub fn expect_acks(mut self, n: usize) -> ActionTrigger {
        self.expect_acks = n;
        self
    }

    /// Schedules each action `lead` ticks after `now()` on the cameras' clock (PTP: ns; with
    /// `phc2sys` disciplining the host, [`tai_ns`] is that clock).
    pub fn scheduled(mut self, now: fn() -> u64, lead: u64) -> ActionTrigger {
        self.schedule = Some((now, lead));
        self
    }
}

/// Host `CLOCK_TAI`, ns: the PTP timescale when the host clock is PTP-disciplined.
// `time_t` / `c_long` are i64 here but i32 on 32-bit targets: the casts are for those.
#[allow(clippy::unnecessary_cast)]
pub fn tai_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid timespec; CLOCK_TAI exists on Linux ≥ 3.10.
    unsafe { libc::clock_gettime(libc::CLOCK_TAI, &mut ts) };
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

impl TriggerSource for ActionTrigger {
    fn arm(&mut self) -> Result<(), CaptureError> {
        self.seq = 0;
        self.armed = true;
        Ok(())
    }

    fn fire(&mut self) -> Result<TriggerId, CaptureError> {
        let name = format!("action:{}", self.dest);
        if !self.armed {
            return Err(CaptureError::State {
                camera: name,
                what: "fire before arm".into(),
            });
        }
        let mut cmd = self.cmd;
        cmd.action_time = self.schedule.map(|(now, lead)| now().saturating_add(lead));
        let host_mono_ns = crate::capture::host_mono_now_ns();
        let wait = (self.expect_acks > 0).then_some(self.ack_wait);
        let (_, acks) =
            self.sender
                .send(self.dest, &cmd, wait)
                .map_err(|source| CaptureError::Io {
                    camera: name.clone(),
                    source,
                })?;
        let ok = acks.iter().filter(|(_, a)| a.status == 0).count();
        if ok < self.expect_acks {
            return Err(CaptureError::Timeout {
                camera: format!("{name} ({ok} of {} cameras acknowledged)", self.expect_acks),
                timeout: self.ack_wait,
            });
        }
        let seq = self.seq;
        self.seq += 1;
        Ok(TriggerId { seq, host_mono_ns })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_cmd_layout() {
        let cmd = ActionCommand {
            device_key: 0x1122_3344,
            group_key: 0x0000_0001,
            group_mask: 0xffff_ffff,
            action_time: None,
        };
        let p = encode_action_cmd(&cmd, 0x0102, true);
        assert_eq!(
            p,
            [
                0x42, 0x01, 0x01, 0x00, 0x00, 0x0c, 0x01, 0x02, 0x11, 0x22, 0x33, 0x44, 0, 0, 0, 1,
                0xff, 0xff, 0xff, 0xff
            ]
        );
        assert_eq!(decode_action_cmd(&p), Ok((cmd, 0x0102, true)));

        let sched = ActionCommand {
            action_time: Some(0x0102_0304_0506_0708),
            ..cmd
        };
        let p = encode_action_cmd(&sched, 7, false);
        assert_eq!(p.len(), 28);
        assert_eq!(p[1], FLAG_SCHEDULED);
        assert_eq!(&p[4..6], &[0, 20]);
        assert_eq!(&p[20..], &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(decode_action_cmd(&p), Ok((sched, 7, false)));
    }

    #[test]
    fn malformed_packets_are_rejected() {
        let cmd = ActionCommand {
            device_key: 1,
            group_key: 2,
            group_mask: 3,
            action_time: None,
        };
        let mut p = encode_action_cmd(&cmd, 1, true);
        assert_eq!(decode_action_cmd(&p[..5]), Err(GvcpError::Short(5)));
        assert!(matches!(
            decode_action_cmd(&p[..HEADER_LEN + 4]),
            Err(GvcpError::BadLength { .. })
        ));
        p[1] |= FLAG_SCHEDULED; // claims a time it does not carry
        assert!(matches!(
            decode_action_cmd(&p),
            Err(GvcpError::BadLength { .. })
        ));
        p[0] = 0x43;
        assert_eq!(decode_action_cmd(&p), Err(GvcpError::NotCommand(0x43)));
        let a = encode_ack(0, ACTION_ACK, 9);
        assert_eq!(
            decode_ack(&a),
            Ok(Ack {
                status: 0,
                command: ACTION_ACK,
                length: 0,
                ack_id: 9
            })
        );
    }

    #[test]
    fn addressing_rule() {
        let cmd = ActionCommand {
            device_key: 5,
            group_key: 1,
            group_mask: 0b0110,
            action_time: None,
        };
        assert!(addresses(&cmd, 5, 1, 0b0010));
        assert!(!addresses(&cmd, 5, 1, 0b1001));
        assert!(!addresses(&cmd, 6, 1, 0b0010));
        assert!(!addresses(&cmd, 5, 2, 0b0010));
    }
}
