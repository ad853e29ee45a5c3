//! Scale-out over NATS/JetStream (`cluster` feature): each capture host's agent
//! ([`host`]), the studio coordinator ([`studio`]) and the job-queue worker ([`worker`]).
//! Every decision (clock offsets, the merge, gathering) is in `parallax-studio`; this module
//! only moves its values over the engine.
//!
//! Engine use:
//! * request/reply `px.<studio>.clock` — the studio clock (and its PTP side, where ptp4l
//!   runs), for each host's offset estimate;
//! * request/reply `px.<studio>.host.<host>.ctl` — start / fire / stop / ping, one host each,
//!   sent to all hosts at once;
//! * publish `px.<studio>.status.<host>` — each host's heartbeat (status, clock estimate);
//! * JetStream key-value bucket `px-<studio>` — `active` (the running session and its trigger
//!   schedule, so a host that restarts rejoins it) and `part.<session>.<host>.<n>` (each host's
//!   part, the studio manifest's rows);
//! * publish `px.<studio>.pulse` — the studio trigger box's pulses (sequence, studio time),
//!   from the host its serial line is on ([`trigger_box`]), to every host following it;
//! * JetStream work-queue stream `px-<studio>-jobs` — export/recon jobs per frameset range.

pub mod host;
pub mod proto;
pub mod server;
pub mod simhost;
pub mod studio;
pub mod trigger_box;
pub mod worker;

use std::time::Duration;

use anyhow::Context;

/// How long one request may wait for its reply before the host counts as not answering. A
/// host answers in < 1 ms on a LAN; starting a recording creates files (tens of ms on a slow
/// disk), so 2 s is a dead host, not a busy one.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(2);

/// How often the local ptp4l is asked for its state (`pmc`), where it runs.
pub const PTP_POLL: Duration = Duration::from_secs(1);

/// The local PTP state, refreshed every [`PTP_POLL`] by a background task that asks linuxptp
/// (`parallax_studio::ptp::read_local`); `None` where no ptp4l answers.
pub type PtpState = std::sync::Arc<std::sync::Mutex<Option<parallax_studio::ptp::PtpStatus>>>;

/// Starts the [`PtpState`] reader (stops when the returned state is the last reference).
pub fn spawn_ptp_reader() -> PtpState {
    let state: PtpState = Default::default();
    let weak = std::sync::Arc::downgrade(&state);
    tokio::spawn(async move {
        let mut logged = None;
        loop {
            let Some(state) = weak.upgrade() else { return };
            let read = tokio::task::spawn_blocking(parallax_studio::ptp::read_local)
                .await
                .ok()
                .flatten();
            let found = read.is_some();
            if logged != Some(found) {
                match &read {
                    Some(p) => tracing::info!(
                        "PTP: ptp4l answers (grandmaster {}, master offset {} ns)",
                        p.gm_identity,
                        p.master_offset_ns
                    ),
                    None => tracing::info!(
                        "PTP: no ptp4l answers through pmc; clock offsets from round trips"
                    ),
                }
                logged = Some(found);
            }
            *state.lock().unwrap_or_else(|e| e.into_inner()) = read;
            drop(state);
            tokio::time::sleep(PTP_POLL).await;
        }
    });
    state
}

/// This side of a PTP comparison for `clock_ns` (the clock the studio times triggers by),
/// when the local ptp4l answered.
pub fn ptp_side(state: &PtpState, clock_ns: i64) -> Option<parallax_studio::ptp::PtpSide> {
    let ptp = state.lock().unwrap_or_else(|e| e.into_inner()).clone()?;
    Some(parallax_studio::ptp::PtpSide {
        real_minus_clock_ns: parallax_core::time::realtime_now_ns() - clock_ns,
        ptp,
    })
}

/// Connects to the engine, retrying in the background forever when the server goes away (a
/// restarted server must not end a recording).
pub async fn connect(url: &str, name: &str) -> anyhow::Result<async_nats::Client> {
    async_nats::ConnectOptions::new()
        .name(name)
        .retry_on_initial_connect()
        .request_timeout(Some(REQUEST_TIMEOUT))
        // Reconnect quickly: a studio notices a missing heartbeat within a second.
        .reconnect_delay_callback(|attempts| Duration::from_millis((50 * attempts as u64).min(500)))
        .connect(url)
        .await
        .with_context(|| format!("connecting to the engine at {url}"))
}

/// The studio's key-value bucket, created on first use.
pub async fn bucket(
    js: &async_nats::jetstream::Context,
    studio: &str,
) -> anyhow::Result<async_nats::jetstream::kv::Store> {
    let name = proto::kv_bucket(studio);
    if let Ok(kv) = js.get_key_value(&name).await {
        return Ok(kv);
    }
    js.create_key_value(async_nats::jetstream::kv::Config {
        bucket: name.clone(),
        history: 1,
        storage: async_nats::jetstream::stream::StorageType::File,
        ..Default::default()
    })
    .await
    .with_context(|| format!("creating key-value bucket {name}"))
}
