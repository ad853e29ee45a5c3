//! Parallax core: the types every stage shares.
//!
//! * [`image`] — owned image buffers (row-major, interleaved channels).
//! * [`pose`] — rigid transforms `a_from_b` with mrcal's `rt` (Rodrigues + translation) encoding.
//! * [`time`] — integer-nanosecond timestamps named for their clock.
//! * [`frame`] — one captured frame: ids, timestamps on every clock, flags, payload.
//! * [`capture`] — the capture seams (`CaptureBackend`, `Camera`, `TriggerSource`).
//! * [`rig`] — the rig-file schema (`rigs/*.toml`), validated into SI units.
//! * [`rng`] — a small seeded PRNG so every synthetic dataset is reproducible bit for bit.
//!
//! Conventions (see the README): pixel centres at integer coordinates, camera frame x right,
//! y down, z forward, metres.

pub mod capture;
pub mod frame;
pub mod image;
pub mod pose;
pub mod rig;
pub mod rng;
pub mod time;

pub use image::{Image, ImageF32, ImageU16, ImageU8};
pub use pose::Rt;
pub use rng::Rng;
pub use frame::{Frame, FrameFlags, Payload, PixelFormat};
pub use rig::{CameraSpec, Rig, RigError};
