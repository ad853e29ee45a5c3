//! Hardware capture backends, each behind a cargo feature that defaults off, plus the pure
//! parts they share (always built, unit-tested without hardware):
//!
//! * [`timing`] — timestamp source → mid-exposure, sequence-gap (drop) accounting;
//! * [`gvcp`] — GigE Vision ACTION_CMD encoding and a UDP sender / [`gvcp::ActionTrigger`];
//! * `v4l` (feature `v4l`) — V4L2 via the v4l crate: mmap streaming, MJPEG/YUYV/GREY,
//!   exposure/gain/fps controls, sequence gaps as drops, ERROR-flagged frames;
//! * `genicam` (feature `genicam`) — GigE Vision / USB3 Vision cameras via aravis;
//! * `nokhwa` (feature `nokhwa`) — cross-platform preview capture.
//!
//! Construction (for the registry in `src/capture/`): `V4lBackend::new()`,
//! `GenicamBackend::new()`, `NokhwaBackend::new()`; each is a `CaptureBackend` whose `open`
//! takes the rig's `CameraSpec`. `V4lBackend::open_camera` / `GenicamBackend::open_camera`
//! return the concrete camera for backend-specific calls (drop statistics, readout time,
//! action-command keys, software trigger).

#[cfg(feature = "genicam")]
pub mod genicam;
pub mod gvcp;
#[cfg(feature = "nokhwa")]
pub mod nokhwa;
pub mod timing;
#[cfg(feature = "v4l")]
pub mod v4l;
