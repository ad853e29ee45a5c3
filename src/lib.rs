//! The `parallax` binary's library half: CLI commands, the daemon, the backend registry (the
//! only place that names concrete capture backends) and the pipeline that chains the stages.

pub mod backends;
pub mod capture;
pub mod cli;
#[cfg(feature = "cluster")]
pub mod cluster;
pub mod daemon;
pub mod ingest;
pub mod trigger;

/// Session recording lives in the `parallax-capture` library; re-exported so `parallax::record::…`
/// paths keep working.
pub use parallax_capture::record;
