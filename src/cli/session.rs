//! `parallax session record|check`: record the rig to disk without the daemon, and verify or
//! repair a session directory after a crash.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::capture::pipeline::{Pipeline, PipelineConfig};
use crate::capture::registry::open_rig;
use crate::record::{check_session, ImageEncoding, SessionKind, SessionOptions, SessionState};
use anyhow::Context;
use clap::{Args, Subcommand};
use parallax_core::Rig;

/// `parallax session …`.
#[derive(Args, Debug)]
pub struct SessionArgs {
    #[command(subcommand)]
    pub command: SessionCommand,
}

#[derive(Subcommand, Debug)]
pub enum SessionCommand {
    /// Record a session from the rig in the foreground until the time is up or Ctrl-C.
    Record(RecordArgs),
    /// Verify a session directory and repair it (torn rows, unreadable frames, manifest).
    Check(CheckArgs),
    /// Check a recording of a calibrated planar array for cameras that moved since the
    /// calibration (the daemon's live drift check, offline).
    Drift(DriftArgs),
}

#[derive(Args, Debug)]
pub struct DriftArgs {
    /// Recording directory (`sessions/<id>`).
    pub dir: PathBuf,
    /// Calibration folder (`parallax calibrate --out`).
    #[arg(long)]
    pub calibration: PathBuf,
    /// Check every Nth frameset.
    #[arg(long, default_value_t = parallax_calib::drift::DEFAULT_SUBSAMPLE)]
    pub every: u64,
    /// Rotation (deg) beyond which a camera is flagged (default: the angle that shifts rows by
    /// half a pixel in the full-resolution rectified images).
    #[arg(long)]
    pub tolerance_deg: Option<f64>,
    /// Print the report as JSON (every checked frameset).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct RecordArgs {
    /// Rig file.
    #[arg(long)]
    pub rig: PathBuf,
    /// Storage root (default: the rig's `[storage] root`).
    #[arg(long)]
    pub storage: Option<PathBuf>,
    /// Session id (default: UTC time).
    #[arg(long)]
    pub id: Option<String>,
    /// Seconds of rig-clock time to record (default: until interrupted).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Simulated rigs only: run the virtual clock this many times faster than real time.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Store uncompressed frames as raw bytes instead of PNG (same as `--encoding raw`).
    #[arg(long, conflicts_with = "encoding")]
    pub raw: bool,
    /// How uncompressed frames are stored: png, raw, rice (prediction + Rice codes, `.pxc`),
    /// lz4 (`.pxc`). Every reader reads all of them.
    #[arg(long, value_enum)]
    pub encoding: Option<EncodingArg>,
    /// Write frame files through the page cache instead of with direct I/O (O_DIRECT, the
    /// default).
    #[arg(long)]
    pub buffered: bool,
    /// Record as a calibration session.
    #[arg(long)]
    pub calibration: bool,
    /// Only the stop summary (JSON) on stdout; the session folder is logged on stderr.
    #[arg(long)]
    pub json: bool,
}

/// `--encoding` spellings of [`ImageEncoding`].
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum EncodingArg {
    Png,
    Raw,
    Rice,
    Lz4,
}

impl From<EncodingArg> for ImageEncoding {
    fn from(e: EncodingArg) -> Self {
        match e {
            EncodingArg::Png => ImageEncoding::Png,
            EncodingArg::Raw => ImageEncoding::Raw,
            EncodingArg::Rice => ImageEncoding::Rice,
            EncodingArg::Lz4 => ImageEncoding::Lz4,
        }
    }
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// Session directory (`sessions/<id>`).
    pub dir: PathBuf,
    /// Only report; change nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: SessionArgs) -> anyhow::Result<()> {
    match args.command {
        SessionCommand::Record(a) => record(a),
        SessionCommand::Check(a) => check(a),
        SessionCommand::Drift(a) => drift(a),
    }
}

fn drift(a: DriftArgs) -> anyhow::Result<()> {
    use parallax_calib::calibration::folder::CalibrationFolder;
    use parallax_calib::drift::{check_recording, DriftOptions};
    let cal = CalibrationFolder::read(&a.calibration)?;
    let opts = DriftOptions {
        subsample: a.every,
        tolerance_deg: a.tolerance_deg,
        ..Default::default()
    };
    let r = check_recording(&a.dir, &cal.cameras, opts)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{}: {} framesets, {} checked (every {}), tolerance {:.3}°",
            r.session_id, r.framesets, r.framesets_checked, r.subsample, r.tolerance_deg
        );
        if r.alerts.is_empty() {
            println!("no camera moved beyond its tolerance");
        }
        for al in &r.alerts {
            println!(
                "camera {} moved: {:.3}° (rig-frame rotation {:.3?}°), confirmed at frameset {}",
                al.camera, al.angle_deg, al.rotation_deg, al.frameset
            );
        }
    }
    if !r.alerts.is_empty() {
        anyhow::bail!("{} camera(s) moved since the calibration", r.alerts.len());
    }
    Ok(())
}

fn record(a: RecordArgs) -> anyhow::Result<()> {
    let rig = Rig::load(&a.rig)?;
    let storage = a.storage.unwrap_or_else(|| rig.storage.root.clone());
    let capture = open_rig(&rig, None)?;
    let mut cfg = PipelineConfig::new(&rig, storage);
    cfg.speed = a.speed;
    let pipeline = Pipeline::start(rig, capture, cfg)?;
    let opts = SessionOptions {
        id: a.id,
        kind: if a.calibration {
            SessionKind::Calibration
        } else {
            SessionKind::Scene
        },
        calibration_id: None,
        encoding: match (a.raw, a.encoding) {
            (true, _) => ImageEncoding::Raw,
            (false, Some(e)) => e.into(),
            (false, None) => ImageEncoding::default(),
        },
        direct_io: !a.buffered,
        write_limit_mb_s: None,
        command: parallax_core::command::current(),
    };
    let rec = pipeline.start_recording(&opts)?;
    if a.json {
        eprintln!("recording {}", rec.dir);
    } else {
        println!("recording {}", rec.dir);
    }
    let stop = super::daemon::shutdown_flag()?;
    let t0 = pipeline.status().clock_ns;
    let start = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(20));
        let st = pipeline.status();
        if st.recording.is_none() {
            break; // stopped by itself (disk full, I/O error)
        }
        let elapsed_s = (st.clock_ns - t0) as f64 * 1e-9;
        if a.seconds.is_some_and(|s| elapsed_s >= s)
            || stop.load(std::sync::atomic::Ordering::SeqCst)
        {
            break;
        }
        if start.elapsed() > Duration::from_secs(24 * 3600) {
            break;
        }
    }
    let summary = pipeline.stop_recording()?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    pipeline.shutdown();
    // A script must be able to tell a recording that ended on a fault from one it stopped.
    if summary.state != SessionState::Stopped {
        anyhow::bail!(
            "session {} ended {:?}: {}",
            summary.session_id,
            summary.state,
            summary
                .stop_reason
                .as_deref()
                .unwrap_or("no reason recorded")
        );
    }
    Ok(())
}

fn check(a: CheckArgs) -> anyhow::Result<()> {
    let report = check_session(&a.dir, !a.dry_run)
        .with_context(|| format!("checking {}", a.dir.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("session {}", report.session);
        println!(
            "  state: {:?} -> {:?}",
            report.state_before, report.state_after
        );
        println!(
            "  rows readable: {}, unreadable: {}",
            report.rows_ok,
            report.rows_unreadable.len()
        );
        for (f, why) in &report.rows_unreadable {
            println!("    {f}: {why}");
        }
        println!(
            "  torn bytes: frames.csv {}, events.jsonl {}",
            report.torn_csv_bytes, report.torn_events_bytes
        );
        println!(
            "  orphan files: {}, temporaries: {}",
            report.orphan_files.len(),
            report.tmp_files.len()
        );
        println!(
            "  framesets complete: {}, incomplete: {} (out of sync: {})",
            report.framesets_complete, report.framesets_incomplete, report.framesets_out_of_sync
        );
        println!(
            "  {}",
            if report.is_clean() {
                "clean"
            } else if report.repaired {
                "repaired"
            } else {
                "needs repair"
            }
        );
    }
    if a.dry_run && !report.is_clean() {
        std::process::exit(1);
    }
    Ok(())
}
