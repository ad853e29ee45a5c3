//! Backend jobs as a JetStream work queue: `parallax worker` processes pull jobs from the
//! stream `px-<studio>-jobs` (work-queue retention: a job is removed when one worker acks it)
//! through one shared durable consumer, so N workers split the queue with no scheduler of
//! ours. Each job is an export of a frameset range of a (gathered) session; its report is
//! published on `px.<studio>.results` and written beside its output.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use async_nats::jetstream::{self, consumer, stream};
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};

/// A job is redelivered to another worker when not acked within this long: an export of a
/// frameset range takes seconds; a worker killed mid-job must not hold its range for long.
pub const ACK_WAIT: Duration = Duration::from_secs(60);
/// Jobs a worker holds at a time: the one it runs. A pull consumer's default batch (200 in
/// async-nats) lets the first worker take a whole queue of long jobs while the others idle
/// (`parallax bench studio` measures it: 20 ms jobs ran at one worker's rate with 1, 2 or 4
/// workers); one at a time costs a pull round trip per job, well under a millisecond against
/// jobs of seconds.
pub const JOB_PREFETCH: usize = 1;

/// Durable consumer all workers share.
const CONSUMER: &str = "workers";

pub fn jobs_stream(studio: &str) -> String {
    format!("px-{studio}-jobs")
}
pub fn jobs_subject(studio: &str) -> String {
    format!("px.{studio}.jobs")
}
pub fn results_subject(studio: &str) -> String {
    format!("px.{studio}.results")
}

/// One unit of backend work.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "job", rename_all = "snake_case")]
pub enum Job {
    /// `parallax export` of framesets `framesets.0..=framesets.1` of `recording`.
    Export {
        id: String,
        recording: PathBuf,
        calibration: PathBuf,
        format: String,
        out: PathBuf,
        framesets: Option<(u64, u64)>,
    },
    /// Sleeps `ms`: the queue's own cost, for `parallax bench studio`.
    Sleep { id: String, ms: u64 },
}

impl Job {
    pub fn id(&self) -> &str {
        match self {
            Job::Export { id, .. } | Job::Sleep { id, .. } => id,
        }
    }
}

/// A finished job.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobResult {
    pub id: String,
    pub worker: String,
    pub ok: bool,
    pub error: Option<String>,
    pub report: Option<serde_json::Value>,
}

/// The job stream, created on first use.
pub async fn jobs(js: &jetstream::Context, studio: &str) -> anyhow::Result<stream::Stream> {
    js.get_or_create_stream(stream::Config {
        name: jobs_stream(studio),
        subjects: vec![jobs_subject(studio)],
        retention: stream::RetentionPolicy::WorkQueue,
        storage: stream::StorageType::File,
        ..Default::default()
    })
    .await
    .context("creating the job stream")
}

/// Queues `job` (acknowledged by the server once stored). Creates the job stream if no worker
/// has yet: jobs may be queued before any worker starts.
pub async fn submit(js: &jetstream::Context, studio: &str, job: &Job) -> anyhow::Result<()> {
    jobs(js, studio).await?;
    js.publish(jobs_subject(studio), serde_json::to_vec(job)?.into())
        .await
        .context("queueing a job")?
        .await
        .context("the server did not store the job")?;
    Ok(())
}

fn run_job(job: &Job) -> anyhow::Result<serde_json::Value> {
    match job {
        Job::Sleep { ms, .. } => {
            std::thread::sleep(Duration::from_millis(*ms));
            Ok(serde_json::json!({"slept_ms": ms}))
        }
        Job::Export {
            recording,
            calibration,
            format,
            out,
            framesets,
            ..
        } => {
            use parallax_recon::export::ExportFormat;
            let f = match format.to_ascii_lowercase().as_str() {
                "nerfstudio" => ExportFormat::Nerfstudio,
                "colmap" => ExportFormat::Colmap,
                "mrcal" => ExportFormat::Mrcal,
                "opencv" => ExportFormat::Opencv,
                "kalibr" => ExportFormat::Kalibr,
                other => anyhow::bail!(
                    "job format `{other}`: want nerfstudio, colmap, mrcal, opencv or kalibr"
                ),
            };
            let cal = parallax_calib::calibration::folder::CalibrationFolder::read(calibration)?;
            let report = parallax_recon::export::export(
                recording,
                &cal.cameras,
                out,
                &parallax_recon::export::ExportOptions {
                    format: f,
                    framesets: *framesets,
                    calibration_dir: Some(calibration.to_path_buf()),
                },
            )?;
            let v = serde_json::to_value(&report)?;
            crate::record::atomic::write_atomic(
                &out.join("export.json"),
                &serde_json::to_vec_pretty(&v)?,
            )?;
            Ok(v)
        }
    }
}

/// Pulls and runs jobs until `max_jobs` are done (forever with `None`), [`JOB_PREFETCH`] at a
/// time.
pub async fn run_worker(
    client: async_nats::Client,
    studio: &str,
    worker: &str,
    max_jobs: Option<u64>,
) -> anyhow::Result<u64> {
    run_worker_prefetching(client, studio, worker, max_jobs, JOB_PREFETCH).await
}

/// [`run_worker`] holding up to `prefetch` jobs pulled ahead (the bench compares).
pub async fn run_worker_prefetching(
    client: async_nats::Client,
    studio: &str,
    worker: &str,
    max_jobs: Option<u64>,
    prefetch: usize,
) -> anyhow::Result<u64> {
    let js = jetstream::new(client.clone());
    let s = jobs(&js, studio).await?;
    let c: consumer::PullConsumer = s
        .get_or_create_consumer(
            CONSUMER,
            consumer::pull::Config {
                durable_name: Some(CONSUMER.into()),
                ack_policy: consumer::AckPolicy::Explicit,
                ack_wait: ACK_WAIT,
                ..Default::default()
            },
        )
        .await
        .context("creating the worker consumer")?;
    let mut done = 0u64;
    let mut msgs = c
        .stream()
        .max_messages_per_batch(prefetch.max(1))
        .messages()
        .await
        .context("pulling jobs")?;
    while !matches!(max_jobs, Some(m) if done >= m) {
        let Some(msg) = msgs.next().await else { break };
        let msg = match msg {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!("worker {worker}: {e}");
                continue;
            }
        };
        let result = match serde_json::from_slice::<Job>(&msg.payload) {
            Err(e) => JobResult {
                id: String::new(),
                worker: worker.into(),
                ok: false,
                error: Some(format!("bad job: {e}")),
                report: None,
            },
            Ok(job) => {
                let id = job.id().to_string();
                let r = tokio::task::spawn_blocking(move || run_job(&job)).await;
                let r = r.map_err(anyhow::Error::from).and_then(|r| r);
                JobResult {
                    id,
                    worker: worker.into(),
                    ok: r.is_ok(),
                    error: r.as_ref().err().map(|e| format!("{e:#}")),
                    report: r.ok(),
                }
            }
        };
        client
            .publish(results_subject(studio), serde_json::to_vec(&result)?.into())
            .await
            .ok();
        msg.ack()
            .await
            .map_err(|e| anyhow::anyhow!("acking job `{}`: {e}", result.id))?;
        done += 1;
    }
    Ok(done)
}
