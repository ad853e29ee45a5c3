//! Parallax core: the types every stage shares.
//!
//! * [`image`] — owned image buffers (row-major, interleaved channels).
//! * [`pose`] — rigid transforms `a_from_b` with mrcal's `rt` (Rodrigues + translation) encoding.
//! * [`time`] — integer-nanosecond timestamps named for their clock.
//! * [`frame`] — one captured frame: ids, timestamps on every clock, flags, payload.
//! * [`capture`] — the capture seams (`CaptureBackend`, `Camera`, `TriggerSource`).
//! * [`command`] — the command line a stage records in its output.
//! * [`rig`] — the rig-file schema (`rigs/*.toml`), validated into SI units.
//! * [`limits`] — bounded reads of user-named files and the pixel budget of image decoders.
//! * [`rng`] — a small seeded PRNG so every synthetic dataset is reproducible bit for bit.
//!
//! Conventions (see the README): pixel centres at integer coordinates, camera frame x right,
//! y down, z forward, metres.

pub mod bayer;
pub mod capture;
pub mod command;
pub mod frame;
pub mod image;
pub mod limits;
pub mod pose;
pub mod rig;
pub mod rng;
pub mod time;

pub use frame::{BayerPattern, CfaColour, Frame, FrameFlags, Payload, PixelFormat};
pub use image::{Image, ImageF32, ImageU16, ImageU8};
pub use pose::Rt;
pub use rig::{CameraSpec, Rig, RigError};
pub use rng::Rng;

/// Environment variable naming the shared data folder explicitly.
pub const SHARED_DIR_ENV: &str = "PARALLAX_SHARED";

/// The shared data folder (bench data sets, scoring scripts): `$PARALLAX_SHARED` when set,
/// else `shared/` beside the checkout (`<workspace root>/../shared`), wherever the checkout is.
pub fn shared_dir() -> std::path::PathBuf {
    match std::env::var_os(SHARED_DIR_ENV) {
        Some(p) => std::path::PathBuf::from(p),
        // This crate sits at <workspace root>/core.
        None => std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"),
    }
}

/// Whether `PARALLAX_REQUIRE_TOOLS=1`: tests that skip for a missing outside tool or data set
/// must fail instead.
pub fn require_tools() -> bool {
    std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}
