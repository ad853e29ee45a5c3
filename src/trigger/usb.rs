//! USB trigger boxes (HID or vendor class) through nusb — pure Rust, usbfs directly, no libusb
//! and no global context. The box carries the same protocol lines as the serial one in its
//! IN/OUT endpoint pair (bulk or interrupt); HID-style fixed-size reports are NUL-padded, and
//! the padding is stripped on receipt.

use std::io;
use std::time::{Duration, Instant};

use nusb::descriptors::TransferType;
use nusb::transfer::{Buffer, Bulk, In, Interrupt, Out, TransferError};
use nusb::{Endpoint, MaybeFuture};

use parallax_capture::trigger::serial::take_line;
use parallax_capture::trigger::LineIo;

/// How long a write may wait for the box to accept a report.
const WRITE_TIMEOUT: Duration = Duration::from_millis(500);

enum InEp {
    Bulk(Endpoint<Bulk, In>),
    Int(Endpoint<Interrupt, In>),
}

enum OutEp {
    Bulk(Endpoint<Bulk, Out>),
    Int(Endpoint<Interrupt, Out>),
}

/// Whether a transfer error means the device is gone.
fn gone(e: TransferError) -> io::Error {
    match e {
        TransferError::Disconnected => {
            io::Error::new(io::ErrorKind::UnexpectedEof, "USB trigger box disconnected")
        }
        other => io::Error::from(other),
    }
}

/// One claimed interface of a USB trigger box, read line by line.
pub struct UsbLine {
    _interface: nusb::Interface,
    ep_in: InEp,
    ep_out: OutEp,
    in_packet: usize,
    out_packet: usize,
    buf: Vec<u8>,
}

impl UsbLine {
    /// Opens the first device with `vid:pid` (and `serial`, when given) and claims its first
    /// interface that has an IN and an OUT endpoint of bulk or interrupt type, detaching a
    /// kernel driver (usbhid) if one is bound. Fails cleanly (`NotFound`) where there is no USB
    /// (no `/sys/bus/usb`).
    pub fn open(vid: u16, pid: u16, serial: Option<&str>) -> io::Result<UsbLine> {
        let info = nusb::list_devices()
            .wait()?
            .find(|d| {
                d.vendor_id() == vid
                    && d.product_id() == pid
                    && serial.is_none_or(|s| d.serial_number() == Some(s))
            })
            .ok_or_else(|| {
                io::Error::new(
                    io::ErrorKind::NotFound,
                    format!("no USB device {vid:04x}:{pid:04x} (serial {serial:?})"),
                )
            })?;
        let dev = info.open().wait()?;
        let cfg = dev
            .active_configuration()
            .map_err(|e| io::Error::other(e.to_string()))?;
        let usable = |t: TransferType| matches!(t, TransferType::Bulk | TransferType::Interrupt);
        let mut chosen = None;
        for alt in cfg
            .interface_alt_settings()
            .filter(|a| a.alternate_setting() == 0)
        {
            let ep_in = alt
                .endpoints()
                .find(|e| e.address() & 0x80 != 0 && usable(e.transfer_type()));
            let ep_out = alt
                .endpoints()
                .find(|e| e.address() & 0x80 == 0 && usable(e.transfer_type()));
            if let (Some(i), Some(o)) = (ep_in, ep_out) {
                chosen = Some((
                    alt.interface_number(),
                    (i.address(), i.transfer_type(), i.max_packet_size()),
                    (o.address(), o.transfer_type(), o.max_packet_size()),
                ));
                break;
            }
        }
        let (ifn, (ia, it, ip), (oa, ot, op)) = chosen.ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::NotFound,
                format!(
                    "{vid:04x}:{pid:04x} has no interface with IN and OUT bulk/interrupt endpoints"
                ),
            )
        })?;
        let interface = dev.detach_and_claim_interface(ifn).wait()?;
        let ep_in = if it == TransferType::Bulk {
            InEp::Bulk(interface.endpoint::<Bulk, In>(ia)?)
        } else {
            InEp::Int(interface.endpoint::<Interrupt, In>(ia)?)
        };
        let ep_out = if ot == TransferType::Bulk {
            OutEp::Bulk(interface.endpoint::<Bulk, Out>(oa)?)
        } else {
            OutEp::Int(interface.endpoint::<Interrupt, Out>(oa)?)
        };
        Ok(UsbLine {
            _interface: interface,
            ep_in,
            ep_out,
            in_packet: ip.max(1),
            out_packet: op.max(1),
            buf: Vec::new(),
        })
    }
}

impl LineIo for UsbLine {
    fn read_line(&mut self, timeout: Duration) -> io::Result<Option<Vec<u8>>> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(l) = take_line(&mut self.buf) {
                return Ok(Some(l));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let c = match &mut self.ep_in {
                InEp::Bulk(ep) => ep.transfer_blocking(Buffer::new(self.in_packet), left),
                InEp::Int(ep) => ep.transfer_blocking(Buffer::new(self.in_packet), left),
            };
            match c.status {
                Ok(()) => {}
                Err(TransferError::Cancelled) => return Ok(None),
                Err(e) => return Err(gone(e)),
            }
            let data = &c.buffer[..c.actual_len.min(c.buffer.len())];
            // HID reports are NUL-padded to their fixed size.
            self.buf.extend(data.iter().copied().filter(|&b| b != 0));
        }
    }

    fn write_line(&mut self, line: &str) -> io::Result<()> {
        let mut bytes = line.as_bytes().to_vec();
        bytes.push(b'\n');
        if matches!(self.ep_out, OutEp::Int(_)) {
            // Interrupt OUT carries whole reports.
            let n = bytes.len().div_ceil(self.out_packet) * self.out_packet;
            bytes.resize(n, 0);
        }
        let c = match &mut self.ep_out {
            OutEp::Bulk(ep) => ep.transfer_blocking(Buffer::from(bytes), WRITE_TIMEOUT),
            OutEp::Int(ep) => ep.transfer_blocking(Buffer::from(bytes), WRITE_TIMEOUT),
        };
        c.status.map_err(gone)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// No hardware in CI: opening a device that is not there must fail with an error, never
    /// panic (rusb's global context panics without udev; nusb must not).
    #[test]
    fn absent_device_is_an_error_not_a_panic() {
        let r = UsbLine::open(0xdead, 0xbeef, None);
        assert!(r.is_err());
    }

    /// A real box: `PARALLAX_USB_TRIGGER=vid:pid` (hex), answering `PING`.
    #[test]
    #[ignore]
    fn ping_a_real_box() {
        let Ok(spec) = std::env::var("PARALLAX_USB_TRIGGER") else {
            panic!("set PARALLAX_USB_TRIGGER=vid:pid");
        };
        let (v, p) = spec.split_once(':').expect("vid:pid");
        let vid = u16::from_str_radix(v, 16).unwrap();
        let pid = u16::from_str_radix(p, 16).unwrap();
        let line = UsbLine::open(vid, pid, None).unwrap();
        let mut tb = super::super::TriggerBox::new(line, spec, None);
        tb.ping().unwrap();
    }
}
