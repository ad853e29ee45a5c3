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
    let resp = match a.command {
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
