//! `parallax worker --cluster URL --studio ID`: runs jobs from the studio's work queue.

use clap::Args;

#[derive(Args, Debug)]
pub struct WorkerArgs {
    /// The engine (NATS) URL.
    #[arg(long)]
    pub cluster: String,
    /// Studio id (`[studio] id` of the studio file).
    #[arg(long)]
    pub studio: String,
    /// This worker's name in results (default: worker-<pid>).
    #[arg(long)]
    pub id: Option<String>,
    /// Exit after this many jobs (default: run until killed).
    #[arg(long)]
    pub jobs: Option<u64>,
}

pub fn run(a: WorkerArgs) -> anyhow::Result<()> {
    if !parallax_studio::valid_id(&a.studio) {
        anyhow::bail!("--studio `{}`: want 1-64 of [A-Za-z0-9_-]", a.studio);
    }
    let id =
        a.id.unwrap_or_else(|| format!("worker-{}", std::process::id()));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let done = rt.block_on(async {
        let client = crate::cluster::connect(&a.cluster, &id).await?;
        crate::cluster::worker::run_worker(client, &a.studio, &id, a.jobs).await
    })?;
    eprintln!("{id}: {done} jobs done");
    Ok(())
}
