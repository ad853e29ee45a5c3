//! GVCP action commands over real UDP on loopback: against an in-test device that decodes our
//! packets with the same layout and acknowledges when addressed, and against aravis' fake
//! GigE camera (`arv-fake-gv-camera-0.8`, skipped when absent).

use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

use parallax::backends::gvcp::{
    addresses, decode_action_cmd, encode_ack, ActionCommand, ActionSender, ActionTrigger,
    ACTION_ACK, GVCP_PORT,
};
use parallax_core::capture::{CaptureError, TriggerSource};

const LOOPBACK: &str = "127.0.0.1:0";
/// Bound on how long the test waits for a loopback reply (not a timing assertion).
const ACK_WAIT: Duration = Duration::from_millis(500);

/// A device on loopback with the given keys: acknowledges matching commands, records all.
fn spawn_device(
    keys: (u32, u32, u32),
    n: usize,
) -> (SocketAddr, std::thread::JoinHandle<Vec<ActionCommand>>) {
    let sock = UdpSocket::bind(LOOPBACK).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let addr = sock.local_addr().unwrap();
    let h = std::thread::spawn(move || {
        let mut seen = Vec::new();
        let mut buf = [0u8; 576];
        for _ in 0..n {
            let Ok((len, from)) = sock.recv_from(&mut buf) else {
                break;
            };
            let (cmd, id, ack) = decode_action_cmd(&buf[..len]).unwrap();
            seen.push(cmd);
            if ack && addresses(&cmd, keys.0, keys.1, keys.2) {
                sock.send_to(&encode_ack(0, ACTION_ACK, id), from).unwrap();
            }
        }
        seen
    });
    (addr, h)
}

#[test]
fn action_commands_reach_a_loopback_device_and_are_acknowledged() {
    let keys = (0x1234, 1, 0b01);
    let (dev, h) = spawn_device(keys, 3);
    let mut s = ActionSender::bind(LOOPBACK.parse().unwrap()).unwrap();
    let cmd = ActionCommand {
        device_key: 0x1234,
        group_key: 1,
        group_mask: 0b11,
        action_time: Some(5_000_000_000),
    };
    let (id, acks) = s.send(dev, &cmd, Some(ACK_WAIT)).unwrap();
    assert_eq!(acks.len(), 1);
    assert_eq!(
        (acks[0].0, acks[0].1.ack_id, acks[0].1.status),
        (dev, id, 0)
    );
    // Wrong group mask: the device acts on nothing and stays silent.
    let other = ActionCommand {
        group_mask: 0b10,
        action_time: None,
        ..cmd
    };
    let (_, acks) = s
        .send(dev, &other, Some(Duration::from_millis(100)))
        .unwrap();
    assert!(acks.is_empty());
    // Without ack request: fire and forget.
    let (_, acks) = s.send(dev, &cmd, None).unwrap();
    assert!(acks.is_empty());
    let seen = h.join().unwrap();
    assert_eq!(seen, [cmd, other, cmd]);
}

#[test]
fn action_trigger_counts_and_requires_acks() {
    let keys = (7, 7, 1);
    let (dev, h) = spawn_device(keys, 2);
    let cmd = ActionCommand {
        device_key: 7,
        group_key: 7,
        group_mask: 1,
        action_time: None,
    };
    let sender = ActionSender::bind(LOOPBACK.parse().unwrap()).unwrap();
    let mut t = ActionTrigger::new(sender, dev, cmd)
        .expect_acks(1)
        .scheduled(|| 1_000, 500);
    assert!(matches!(t.fire(), Err(CaptureError::State { .. })));
    t.arm().unwrap();
    assert_eq!(t.fire().unwrap().seq, 0);
    assert_eq!(t.fire().unwrap().seq, 1);
    let seen = h.join().unwrap();
    assert_eq!(seen.len(), 2);
    assert!(
        seen.iter().all(|c| c.action_time == Some(1_500)),
        "{seen:?}"
    );
    // Nobody answers now: a camera that should have acted did not.
    assert!(matches!(t.fire(), Err(CaptureError::Timeout { .. })));
}

/// Aravis' fake GigE camera on 127.0.0.1: discovery and register reads answer; our
/// ACTION_CMD is well-formed GVCP (it does not break the device's session) — aravis 0.8.26
/// does not implement ACTION_CMD, so no ACK is expected from it.
#[test]
fn against_aravis_fake_gige_camera() {
    let bin = "arv-fake-gv-camera-0.8";
    let found = std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join(bin).is_file()))
        .unwrap_or(false);
    if !found {
        eprintln!("skipped: {bin} not installed (apt install aravis-tools)");
        return;
    }
    let mut child = std::process::Command::new(bin)
        .args(["-i", "127.0.0.1", "-s", "PARALLAX-TEST"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let dev: SocketAddr = format!("127.0.0.1:{GVCP_PORT}").parse().unwrap();
    let sock = UdpSocket::bind(LOOPBACK).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let readreg = |id: u16| -> Option<[u8; 12]> {
        let mut p = vec![0x42, 0x01, 0x00, 0x80, 0x00, 0x04];
        p.extend_from_slice(&id.to_be_bytes());
        p.extend_from_slice(&0u32.to_be_bytes()); // bootstrap register 0: GEV version
        sock.send_to(&p, dev).ok()?;
        let mut b = [0u8; 12];
        let (n, _) = sock.recv_from(&mut b).ok()?;
        (n == 12).then_some(b)
    };
    // The fake camera needs a moment to bind.
    let ready = (0..50).any(|i| {
        std::thread::sleep(Duration::from_millis(50));
        readreg(100 + i).is_some()
    });
    if !ready {
        let _ = child.kill();
        let _ = child.wait();
        panic!("{bin} did not answer READREG on {dev}");
    }
    let mut s = ActionSender::bind(LOOPBACK.parse().unwrap()).unwrap();
    let cmd = ActionCommand {
        device_key: 0,
        group_key: 0,
        group_mask: 1,
        action_time: None,
    };
    let acked = s
        .send(dev, &cmd, Some(Duration::from_millis(200)))
        .unwrap()
        .1;
    let after = readreg(999);
    let _ = child.kill();
    let _ = child.wait();
    let after = after.expect("fake camera stopped answering after ACTION_CMD");
    assert_eq!(&after[2..4], &[0x00, 0x81], "READREG_ACK");
    assert_eq!(
        &after[6..8],
        &999u16.to_be_bytes(),
        "ack id echoes request id"
    );
    eprintln!("fake camera acknowledged ACTION_CMD: {}", !acked.is_empty());
}
