//! `parallax sim session|scene --via-capture`: the simulated session recorded through the
//! capture path ([`crate::capture::simrec`]), truth files beside it.

use std::path::Path;

use anyhow::{Context, Result};
use parallax_core::Rig;
use parallax_sim::session::scene::SimSceneOptions;
use parallax_sim::session::SimSessionOptions;

use crate::capture::simrec::{record_dance, record_scene, SimRecording};

fn load_rig(rig: &str) -> Result<Rig> {
    Rig::load(rig).with_context(|| {
        format!("loading rig {rig} (--via-capture needs a rig file, not a preset)")
    })
}

fn print_recording(r: &SimRecording) {
    println!(
        "{}: {} triggers, {} framesets written ({} complete), {} frames, state {:?}, {:.1} s",
        r.dir.display(),
        r.triggers,
        r.summary.framesets_written,
        r.summary.framesets_complete,
        r.summary.frames_written,
        r.summary.state,
        r.wall_s
    );
    if r.waits_timed_out > 0 {
        println!(
            "  {} framesets did not complete in time (dropped frames?)",
            r.waits_timed_out
        );
    }
}

/// Records the dance of `options` through the capture path into `out`.
pub fn session(rig: &str, options: SimSessionOptions, out: &Path) -> Result<()> {
    let rig = load_rig(rig)?;
    let (rec, truth) = record_dance(&rig, options, out)?;
    print_recording(&rec);
    println!(
        "  truth: {} poses, {} observations; calibrate with: parallax calibrate --session {} \
         --rig {}",
        truth.poses.len(),
        truth.observations.len(),
        rec.dir.display(),
        rec.dir.join("rig.toml").display()
    );
    Ok(())
}

/// Records the scene of `options` through the capture path into `out`.
pub fn scene(rig: &str, options: SimSceneOptions, out: &Path) -> Result<()> {
    let rig = load_rig(rig)?;
    let (rec, views) = record_scene(&rig, options, out)?;
    print_recording(&rec);
    println!(
        "  {}: {views} views",
        rec.dir.join("transforms.json").display()
    );
    Ok(())
}
