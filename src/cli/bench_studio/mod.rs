//! `parallax bench studio`: a studio on loopback over a `nats-server` this command starts —
//! N simulated hosts in this process (one small sim camera each, each host clock offset by a
//! seeded random amount), the coordinator beside them. Measures, per host count:
//! * control latency: a ping request to every host at once, round trip per host, beside the
//!   engine's own request/reply round trip to a bare responder (the floor; ratio);
//! * trigger skew: a schedule of software triggers; per trigger, the spread of the hosts'
//!   true firing times (all hosts share this machine's clock, so the truth is known), beside
//!   the spread their offset estimates claim and the rig's sync tolerance;
//! * trigger-box mode ([`trigger_box`]): one simulated box read by the box agent, the hosts
//!   following its pulses; per pulse, the spread of the hosts' frame timestamps and each
//!   frame's distance from the pulse's edge in the box's own log, beside the software rows;
//! * job-queue throughput: jobs through the work-queue stream with 1..W workers, beside the
//!   rate of publishing them alone: empty jobs (the queue's own cost) and jobs that take a
//!   fixed time (sleeps: whether N workers split the queue, against N × 1/duration).
//!
//! Reproduce: `cargo run --release --features cluster -- bench studio`.

mod trigger_box;

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use futures_util::StreamExt;
use parallax_core::{Rig, Rng};
use parallax_studio::manifest::{read_triggers, TRIGGERS_FILE};
use parallax_studio::{quantile, StudioFile};

use crate::cluster::proto::Command;
use crate::cluster::server::{find_nats_server, NatsServer};
use crate::cluster::simhost::{SimHost, SimHostOptions};
use crate::cluster::studio::Studio;
use crate::cluster::worker::{self, Job};
use crate::record::SessionKind;

#[derive(Args, Debug)]
pub struct BenchStudioArgs {
    /// Host counts, comma-separated.
    #[arg(long, default_value = "1,4,16", value_delimiter = ',')]
    pub hosts: Vec<usize>,
    /// Ping rounds per host count (each round pings every host at once).
    #[arg(long, default_value_t = 100)]
    pub pings: usize,
    /// Software triggers per host count.
    #[arg(long, default_value_t = 60)]
    pub triggers: u64,
    /// Trigger period, ms.
    #[arg(long, default_value_t = 33.333)]
    pub period_ms: f64,
    /// Trigger-box mode: the box's rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    pub box_rate_hz: f64,
    /// Trigger-box mode: pulses every host must see whole before the session stops.
    #[arg(long, default_value_t = 60)]
    pub pulses: u64,
    /// Worker counts for the job queue, comma-separated.
    #[arg(long, default_value = "1,2,4", value_delimiter = ',')]
    pub workers: Vec<usize>,
    /// Empty jobs per worker count.
    #[arg(long, default_value_t = 500)]
    pub jobs: usize,
    /// Durations of the timed jobs, ms, comma-separated (0: empty jobs only).
    #[arg(long, default_value = "20", value_delimiter = ',')]
    pub job_ms: Vec<u64>,
    /// Timed jobs per worker count and duration.
    #[arg(long, default_value_t = 100)]
    pub timed_jobs: usize,
    /// Jobs each worker pulls ahead, comma-separated: the worker's own
    /// (`worker::JOB_PREFETCH`), and others to compare (200: async-nats's default batch).
    #[arg(long, default_value = "1,200", value_delimiter = ',')]
    pub prefetch: Vec<usize>,
    /// Spread of the simulated host clock offsets, ms (uniform ±).
    #[arg(long, default_value_t = 50.0)]
    pub offset_spread_ms: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scratch folder (default: a temp folder, removed after).
    #[arg(long)]
    pub dir: Option<std::path::PathBuf>,
}

/// The simulated studio rig: `n` 96x8 GREY8 cameras (the smallest image holding the test
/// pattern's code), software trigger at 30 Hz, exact sim (no drops, no jitter).
fn bench_rig(n: usize) -> Result<Rig> {
    let mut t = String::from(
        "[rig]\nid = \"bench-studio\"\nsync_tolerance_us = 100.0\nrig_frame = \"free\"\n\
         [storage]\nroot = \"sessions\"\nmin_free_mb = 64\n[trigger]\nsource = \"software\"\nrate_hz = 30.0\n\
         [sim]\nseed = 1\ndrop_rate = 0.0\ncorrupt_rate = 0.0\n",
    );
    for i in 0..n {
        t.push_str(&format!(
            "[[camera]]\nid = \"c{i:02}\"\nbackend = \"sim\"\nserial = \"SIM-BENCH-{i:02}\"\nresolution = [96, 8]\npixel_format = \"GREY8\"\n\
             fps = 30.0\nexposure_us = 1000.0\ncam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}.0, 0.0, 0.0] }}\n",
            i * 100
        ));
    }
    Ok(Rig::parse(&t, "bench-studio.toml")?)
}

fn studio_text(n: usize) -> String {
    let mut t = String::from("[studio]\nid = \"bench\"\nrig = \"bench-studio.toml\"\n");
    for i in 0..n {
        t.push_str(&format!(
            "[[host]]\nid = \"h{i:02}\"\ncameras = [\"c{i:02}\"]\n"
        ));
    }
    t
}

fn us(ns: Option<i64>) -> String {
    ns.map_or("-".into(), |v| format!("{:.1}", v as f64 / 1e3))
}

pub fn run(a: BenchStudioArgs) -> Result<()> {
    let Some(bin) = find_nats_server() else {
        bail!("nats-server not found (apt-get install nats-server, or PARALLAX_NATS_SERVER)");
    };
    let scratch = match &a.dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("parallax-bench-studio-{}", std::process::id())),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(4)
        .enable_all()
        .build()?;
    println!(
        "# parallax bench studio (nats-server {}, loopback)",
        bin.display()
    );
    let mut software = Vec::new();
    let mut boxed = Vec::new();
    for &n in &a.hosts {
        let dir = scratch.join(format!("hosts-{n}"));
        let _ = std::fs::remove_dir_all(&dir);
        software.push(rt.block_on(bench_hosts(&a, &bin, n, &dir))?);
        let dir = scratch.join(format!("box-{n}"));
        let _ = std::fs::remove_dir_all(&dir);
        boxed.push(rt.block_on(trigger_box::bench_box(&a, &bin, n, &dir))?);
    }
    println!(
        "\ncontrol round trips and software triggers (skew: spread of the hosts' true firing \
         times per trigger; claimed: the spread their offset estimates give)"
    );
    println!(
        "{:>5} | {:>12} {:>12} {:>12} {:>6} | {:>11} {:>11} {:>11} {:>11} {:>6}",
        "hosts",
        "ctl p50 µs",
        "ctl p99 µs",
        "floor p50",
        "ratio",
        "skew p50 µs",
        "skew p99 µs",
        "skew max",
        "claimed p99",
        "tol µs"
    );
    for (&n, r) in a.hosts.iter().zip(&software) {
        println!(
            "{:>5} | {:>12} {:>12} {:>12} {:>6.2} | {:>11} {:>11} {:>11} {:>11} {:>6.0}",
            n,
            us(r.ctl_p50),
            us(r.ctl_p99),
            us(r.floor_p50),
            r.ctl_p50.unwrap_or(0) as f64 / r.floor_p50.unwrap_or(1).max(1) as f64,
            us(r.skew_p50),
            us(r.skew_p99),
            us(r.skew_max),
            us(r.claimed_p99),
            r.tolerance_ns as f64 / 1e3
        );
        if r.triggers_short > 0 {
            println!(
                "      ({} scheduled triggers not fired by every host)",
                r.triggers_short
            );
        }
    }
    println!(
        "\ntrigger box at {} Hz (frame timestamps against the box firmware's pulse log; skew: \
         spread of the hosts' frames per pulse; frame − edge: ideal {} µs, mid-exposure; age: \
         pulse heard by a subscriber after its edge)",
        a.box_rate_hz,
        boxed.first().map_or(0, |b| b.ideal_edge_ns / 1000)
    );
    println!(
        "{:>5} | {:>6} {:>8} | {:>11} {:>11} {:>11} | {:>10} {:>10} {:>10} | {:>11} {:>11}",
        "hosts",
        "pulses",
        "complete",
        "skew p50 µs",
        "skew p99 µs",
        "skew max",
        "edge min",
        "edge p50",
        "edge p99",
        "age p50 µs",
        "age p99 µs"
    );
    for (&n, b) in a.hosts.iter().zip(&boxed) {
        println!(
            "{:>5} | {:>6} {:>8} | {:>11} {:>11} {:>11} | {:>10} {:>10} {:>10} | {:>11} {:>11}",
            n,
            b.pulses,
            b.complete,
            us(b.skew_p50),
            us(b.skew_p99),
            us(b.skew_max),
            us(b.edge_min),
            us(b.edge_p50),
            us(b.edge_p99),
            us(b.age_p50),
            us(b.age_p99)
        );
    }
    println!("\ntrigger skew side by side, µs (software: firing times; trigger box: frame stamps)");
    println!(
        "{:>5} | {:>12} {:>12} | {:>12} {:>12} | {:>13}",
        "hosts", "sw p50", "sw p99", "box p50", "box p99", "p99 sw / box"
    );
    for ((&n, r), b) in a.hosts.iter().zip(&software).zip(&boxed) {
        let ratio = match (r.skew_p99, b.skew_p99) {
            (Some(s), Some(x)) if x > 0 => format!("{:.1}", s as f64 / x as f64),
            _ => "-".into(),
        };
        println!(
            "{:>5} | {:>12} {:>12} | {:>12} {:>12} | {:>13}",
            n,
            us(r.skew_p50),
            us(r.skew_p99),
            us(b.skew_p50),
            us(b.skew_p99),
            ratio
        );
    }
    let dir = scratch.join("jobs");
    let _ = std::fs::remove_dir_all(&dir);
    println!("\njob queue (jobs/s through the work-queue stream; ideal: workers / job duration)");
    println!(
        "{:>8} {:>7} {:>7} {:>6} | {:>10} {:>14} {:>6} | {:>8} {:>8}",
        "prefetch",
        "workers",
        "job ms",
        "jobs",
        "jobs/s",
        "publish-only/s",
        "ratio",
        "ideal/s",
        "of ideal"
    );
    let mut durations = vec![0u64];
    durations.extend(a.job_ms.iter().copied().filter(|&m| m > 0));
    for (&prefetch, &ms) in a
        .prefetch
        .iter()
        .flat_map(|p| durations.iter().map(move |m| (p, m)))
    {
        let count = if ms == 0 { a.jobs } else { a.timed_jobs };
        for &w in &a.workers {
            let (rate, floor) = rt.block_on(bench_jobs(
                &bin,
                &dir.join(format!("p{prefetch}-w{w}-{ms}ms")),
                JobRun {
                    workers: w,
                    jobs: count,
                    job_ms: ms,
                    prefetch,
                },
            ))?;
            let (ideal, of_ideal) = if ms > 0 {
                let ideal = w as f64 * 1000.0 / ms as f64;
                (format!("{ideal:.0}"), format!("{:.2}", rate / ideal))
            } else {
                ("-".into(), "-".into())
            };
            println!(
                "{:>8} {:>7} {:>7} {:>6} | {:>10.0} {:>14.0} {:>6.2} | {:>8} {:>8}",
                prefetch,
                w,
                ms,
                count,
                rate,
                floor,
                rate / floor,
                ideal,
                of_ideal
            );
        }
    }
    let list = |v: &[usize]| {
        v.iter()
            .map(|h| h.to_string())
            .collect::<Vec<_>>()
            .join(",")
    };
    println!(
        "\nreproduce: parallax bench studio --hosts {} --pulses {} --box-rate-hz {} --workers {} \
         --jobs {} --job-ms {} --timed-jobs {} --prefetch {}",
        list(&a.hosts),
        a.pulses,
        a.box_rate_hz,
        list(&a.workers),
        a.jobs,
        a.job_ms
            .iter()
            .map(|m| m.to_string())
            .collect::<Vec<_>>()
            .join(","),
        a.timed_jobs,
        list(&a.prefetch)
    );
    if a.dir.is_none() {
        let _ = std::fs::remove_dir_all(&scratch);
    }
    Ok(())
}

struct HostsResult {
    ctl_p50: Option<i64>,
    ctl_p99: Option<i64>,
    floor_p50: Option<i64>,
    skew_p50: Option<i64>,
    skew_p99: Option<i64>,
    skew_max: Option<i64>,
    claimed_p99: Option<i64>,
    tolerance_ns: i64,
    triggers_short: usize,
}

async fn bench_hosts(
    a: &BenchStudioArgs,
    bin: &std::path::Path,
    n: usize,
    dir: &std::path::Path,
) -> Result<HostsResult> {
    let server = NatsServer::start(bin, &dir.join("nats"))?;
    let url = server.url();
    let rig = bench_rig(n)?;
    let studio = StudioFile::parse(&studio_text(n), &dir.join("studio.toml"), rig)?;
    let coordinator = Studio::start(&url, studio.clone()).await?;
    let mut rng = Rng::new(a.seed);
    let mut hosts = Vec::new();
    for h in &studio.hosts {
        let text = studio.host_rig_toml(&h.id)?;
        let host_rig = Rig::parse(&text, format!("{}.toml", h.id))?;
        let offset = ((rng.uniform() * 2.0 - 1.0) * a.offset_spread_ms * 1e6) as i64;
        hosts.push(
            SimHost::start(SimHostOptions {
                url: url.clone(),
                studio: studio.id.clone(),
                host: h.id.clone(),
                rig: host_rig,
                source: None,
                storage: dir.join("storage").join(&h.id),
                clock_offset_ns: offset,
                follow: None,
            })
            .await?,
        );
    }
    coordinator.wait_settled(Duration::from_secs(20)).await?;

    // Engine floor: request/reply to a bare responder.
    let client = crate::cluster::connect(&url, "bench-floor").await?;
    let mut sub = client.subscribe("bench.echo").await?;
    let c2 = client.clone();
    let echo = tokio::spawn(async move {
        while let Some(m) = sub.next().await {
            if let Some(r) = m.reply {
                let _ = c2.publish(r, Vec::<u8>::new().into()).await;
            }
        }
    });
    let mut floor = Vec::new();
    for _ in 0..a.pings {
        let t0 = Instant::now();
        client
            .request("bench.echo", Vec::<u8>::new().into())
            .await?;
        floor.push(t0.elapsed().as_nanos() as i64);
    }
    echo.abort();
    let mut ctl = Vec::new();
    for _ in 0..a.pings {
        for ans in coordinator.broadcast(&Command::Ping).await {
            if ans.reply.is_err() {
                bail!("host {} did not answer a ping", ans.host);
            }
            ctl.push(ans.latency_ns);
        }
    }

    let period_ns = (a.period_ms * 1e6).round() as i64;
    coordinator
        .start_session("bench", SessionKind::Scene, a.triggers, period_ns)
        .await?;
    let wait = Duration::from_nanos(
        (crate::cluster::studio::START_LEAD_NS + period_ns * a.triggers as i64) as u64,
    );
    tokio::time::sleep(wait + Duration::from_millis(300)).await;
    let (manifest, _) = coordinator.stop_session().await?;
    let mut per_seq: std::collections::BTreeMap<u64, Vec<(i64, i64)>> = Default::default();
    for p in &manifest.parts {
        let host = hosts
            .iter()
            .zip(&studio.hosts)
            .find(|(_, s)| s.id == p.host)
            .map(|(h, _)| h)
            .context("part of an unknown host")?;
        let truth_offset = host.clock.offset_ns();
        for t in read_triggers(&std::path::Path::new(&p.dir).join(TRIGGERS_FILE))? {
            per_seq
                .entry(t.studio_seq)
                .or_default()
                .push((t.fired_local_ns - truth_offset, t.fired_studio_ns()));
        }
    }
    let mut skew = Vec::new();
    let mut claimed = Vec::new();
    let mut short = 0;
    for v in per_seq.values() {
        if v.len() < n {
            short += 1;
            continue;
        }
        let spread = |f: fn(&(i64, i64)) -> i64| {
            v.iter().map(f).max().unwrap_or(0) - v.iter().map(f).min().unwrap_or(0)
        };
        skew.push(spread(|x| x.0));
        claimed.push(spread(|x| x.1));
    }
    short += (a.triggers as usize).saturating_sub(per_seq.len());
    for h in hosts {
        h.shutdown().await;
    }
    drop(server);
    Ok(HostsResult {
        ctl_p50: quantile(&mut ctl, 0.5),
        ctl_p99: quantile(&mut ctl, 0.99),
        floor_p50: quantile(&mut floor, 0.5),
        skew_p50: quantile(&mut skew, 0.5),
        skew_p99: quantile(&mut skew, 0.99),
        skew_max: quantile(&mut skew, 1.0),
        claimed_p99: quantile(&mut claimed, 0.99),
        tolerance_ns: studio.rig.sync_tolerance_ns,
        triggers_short: short,
    })
}

/// One job-queue measurement.
struct JobRun {
    workers: usize,
    jobs: usize,
    /// Each job sleeps this long (0: empty jobs).
    job_ms: u64,
    /// Jobs each worker pulls ahead.
    prefetch: usize,
}

/// (jobs/s through the workers, publish-only jobs/s).
async fn bench_jobs(
    bin: &std::path::Path,
    dir: &std::path::Path,
    run: JobRun,
) -> Result<(f64, f64)> {
    let JobRun {
        workers,
        jobs,
        job_ms,
        prefetch,
    } = run;
    let server = NatsServer::start(bin, &dir.join("nats"))?;
    let url = server.url();
    let client = crate::cluster::connect(&url, "bench-jobs").await?;
    let js = async_nats::jetstream::new(client.clone());
    let s = worker::jobs(&js, "bench").await?;
    let t0 = Instant::now();
    for i in 0..jobs {
        worker::submit(
            &js,
            "bench",
            &Job::Sleep {
                id: format!("j{i}"),
                ms: job_ms,
            },
        )
        .await?;
    }
    let publish_rate = jobs as f64 / t0.elapsed().as_secs_f64();
    let mut results = client.subscribe(worker::results_subject("bench")).await?;
    client.flush().await?;
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..workers {
        let c = crate::cluster::connect(&url, &format!("bench-worker-{w}")).await?;
        tasks.push(tokio::spawn(async move {
            let _ =
                worker::run_worker_prefetching(c, "bench", &format!("w{w}"), None, prefetch).await;
        }));
    }
    let mut done = 0;
    while done < jobs {
        match tokio::time::timeout(Duration::from_secs(30), results.next()).await {
            Ok(Some(_)) => done += 1,
            _ => bail!("job queue: {done}/{jobs} results after a 30 s silence"),
        }
    }
    let rate = jobs as f64 / t0.elapsed().as_secs_f64();
    for t in tasks {
        t.abort();
    }
    drop(s);
    drop(server);
    Ok((rate, publish_rate))
}
