//! Renderers that see through the *true* lens models.
//!
//! Every camera gets a [`RayMap`] once (one `unproject` per pixel corner, reused for every pose
//! and frame); the target renderer intersects those rays with the board, the scene renderer casts
//! them into the room. [`imaging`] then turns linear radiance into sensor values: exposure,
//! vignetting, Gaussian optical blur, shot + read noise, 8-bit quantisation.

pub mod board;
pub mod imaging;
pub mod raymap;
pub mod scene;
pub mod texture;

pub use board::{BoardLook, BoardRenderer, BoardWarp};
pub use imaging::Imaging;
pub use raymap::RayMap;
pub use scene::{Scene, SceneFrame, SceneHit};
