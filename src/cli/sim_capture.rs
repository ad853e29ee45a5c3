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

/// Records the scene of `options` through the capture path into `out`; with `json` what
/// was written is printed as JSON instead.
pub fn scene(rig: &str, options: SimSceneOptions, out: &Path, json: bool) -> Result<()> {
    let rig = load_rig(rig)?;
    let framesets = options.framesets;
    let (rec, views) = record_scene(&rig, options, out)?;
    if json {
        let v = serde_json::json!({
            "dataset": rec.dir, "transforms": rec.dir.join("transforms.json"), "views": views,
            "framesets": framesets,
            "recording": {
                "triggers": rec.triggers,
                "framesets_written": rec.summary.framesets_written,
                "framesets_complete": rec.summary.framesets_complete,
                "frames_written": rec.summary.frames_written,
                "state": rec.summary.state,
                "waits_timed_out": rec.waits_timed_out,
            },
            "seconds": rec.wall_s,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    print_recording(&rec);
    println!(
        "  {}: {views} views",
        rec.dir.join("transforms.json").display()
    );
    Ok(())
}
