//! `parallax ctl`: talks to a running daemon over its HTTP API.

use std::path::PathBuf;

use crate::daemon::client::Client;
use crate::daemon::{read_token, DEFAULT_LISTEN};
use clap::{Args, Subcommand};
use serde_json::json;

#[derive(Args, Debug)]
pub struct CtlArgs {
    /// Daemon address.
    #[arg(long, default_value = DEFAULT_LISTEN, env = "PARALLAX_DAEMON")]
    pub addr: String,
    /// File holding the daemon's bearer token.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    #[command(subcommand)]
    pub command: CtlCommand,
}

#[derive(Subcommand, Debug)]
pub enum CtlCommand {
    /// Pipeline status (JSON).
    Status,
    /// Start or stop a recording.
    Record {
        #[command(subcommand)]
        action: RecordAction,
    },
    /// Sessions under the daemon's storage root.
    Sessions,
    /// Fire the trigger.
    Trigger {
        #[arg(long, default_value_t = 1)]
        count: u32,
    },
    /// Live calibration guidance of the calibration session being recorded (the daemon needs
    /// `--target`): coverage, uncertainty and the next board pose, refreshed until done.
    Guide {
        /// Seconds between refreshes.
        #[arg(long, default_value_t = 1.0)]
        interval: f64,
        /// Print once and exit.
        #[arg(long)]
        once: bool,
    },
}

#[derive(Subcommand, Debug)]
pub enum RecordAction {
    Start {
        /// Session id (default: UTC time).
        #[arg(long)]
        id: Option<String>,
        /// Record as a calibration session (coverage shows in status).
        #[arg(long)]
        calibration: bool,
        /// Calibration the recording uses.
        #[arg(long)]
        calibration_id: Option<String>,
        /// Store uncompressed frames raw instead of PNG.
        #[arg(long)]
        raw: bool,
    },
    Stop,
}

pub fn run(a: CtlArgs) -> anyhow::Result<()> {
    let token = a.token_file.as_deref().map(read_token).transpose()?;
    let client = Client::new(a.addr, token);
    if let CtlCommand::Guide { interval, once } = a.command {
        return guide(&client, interval, once);
    }
    let resp = match a.command {
        CtlCommand::Guide { .. } => unreachable!("handled above"),
        CtlCommand::Status => client.get("/status")?,
        CtlCommand::Sessions => client.get("/sessions")?,
        CtlCommand::Trigger { count } => client.post("/trigger", Some(&json!({"count": count})))?,
        CtlCommand::Record { action } => match action {
            RecordAction::Start {
                id,
                calibration,
                calibration_id,
                raw,
            } => client.post(
                "/record/start",
                Some(&json!({
                    "id": id,
                    "kind": if calibration { "calibration" } else { "scene" },
                    "calibration_id": calibration_id,
                    "encoding": if raw { "raw" } else { "png" },
                })),
            )?,
            RecordAction::Stop => client.post("/record/stop", None)?,
        },
    };
    let body = resp
        .json()
        .map(|v| serde_json::to_string_pretty(&v).unwrap_or_default())
        .unwrap_or_else(|_| resp.text());
    write_stdout(&body)?;
    if resp.status >= 400 {
        anyhow::bail!("daemon answered HTTP {}", resp.status);
    }
    Ok(())
}

/// Prints `text` and a newline. A reader that went away (`parallax ctl status | head -1`) is
/// not an error: the output was not wanted any more.
fn write_stdout(text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

/// Polls `/status` and prints the guidance until it says done (or once).
fn guide(client: &Client, interval: f64, once: bool) -> anyhow::Result<()> {
    if !(interval > 0.0 && interval.is_finite()) {
        anyhow::bail!("--interval {interval}: want a positive number of seconds");
    }
    loop {
        let resp = client.get("/status")?;
        if resp.status >= 400 {
            anyhow::bail!("daemon answered HTTP {}: {}", resp.status, resp.text());
        }
        let v = resp.json()?;
        let text = guide_text(&v);
        write_stdout(&text)?;
        let done = v["calibration_guide"]["done"].as_bool() == Some(true);
        if once || done {
            return Ok(());
        }
        std::thread::sleep(std::time::Duration::from_secs_f64(interval));
    }
}

/// The guidance of a `/status` answer in words, one camera a line.
pub fn guide_text(v: &serde_json::Value) -> String {
    let g = &v["calibration_guide"];
    if g.is_null() {
        return if v.get("calibration_guide").is_none() {
            "the daemon runs no guidance: start it with --target calib/targets/T.toml".into()
        } else {
            "no guidance yet: start a calibration recording (`parallax ctl record start \
             --calibration`) and show the board"
                .into()
        };
    }
    let f = |x: &serde_json::Value| x.as_f64().map_or("-".to_string(), |s| format!("{s:.3}"));
    let mut s = format!(
        "{} poses, {}: worst σ {} px (target {} px){}\n",
        g["poses"],
        g["lens_model"].as_str().unwrap_or("?"),
        f(&g["worst_sigma_px"]),
        f(&g["target_uncertainty_px"]),
        if g["done"].as_bool() == Some(true) {
            " — DONE"
        } else {
            ""
        }
    );
    for c in g["cameras"].as_array().into_iter().flatten() {
        s += &format!(
            "  camera {}: {} views, covered {:.0}% ({:.0}% tilted), σ worst {} centre {} px\n",
            c["camera"],
            c["views"],
            c["coverage"]["fraction"].as_f64().unwrap_or(0.0) * 100.0,
            c["coverage"]["fraction_tilted"].as_f64().unwrap_or(0.0) * 100.0,
            f(&c["sigma_worst_px"]),
            f(&c["sigma_center_px"]),
        );
    }
    let n = &g["next_pose"];
    if !n.is_null() {
        s += &format!(
            "  next: camera {} — board centre at ({:.0}%, {:.0}%) of its image, {:.1} m away, tilted {:.0}° about {}; predicted worst σ {} px\n",
            n["camera"],
            n["centre_frac"][0].as_f64().unwrap_or(0.0) * 100.0,
            n["centre_frac"][1].as_f64().unwrap_or(0.0) * 100.0,
            n["distance_m"].as_f64().unwrap_or(0.0),
            n["tilt_deg"].as_f64().unwrap_or(0.0),
            n["tilt_axis"].as_str().unwrap_or("?"),
            f(&n["predicted_worst_sigma_px"]),
        );
    }
    s += &format!("  {}", g["status"].as_str().unwrap_or(""));
    s
}
