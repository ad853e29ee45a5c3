//! Hardware trigger boxes. The line protocol, [`TriggerBox`], the serial transport and the
//! simulated box live in `parallax_capture::trigger` (re-exported here); the USB transport
//! (`usb-trigger` feature, nusb) stays in the composition root with the other device stacks.

pub use parallax_capture::trigger::*;

#[cfg(feature = "usb-trigger")]
pub mod usb;
