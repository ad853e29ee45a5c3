//! NATS against Zenoh as the studio's control plane, measured side by side on loopback with
//! one harness: N hosts, each on its own connection (NATS) or client session (Zenoh), answer
//! control requests on their own subject / key; a coordinator on its own connection sends
//! them. Measured per engine and N:
//!
//! * `one`: one control request to one host and its reply (round robin over the hosts);
//! * `fan-out`: one request to every host at once, until the last reply (the studio's
//!   start / stop / fire);
//! * `host killed`: a host in its own process is killed (SIGKILL); how long until a request
//!   to it fails, and how (the others must keep answering);
//! * `server killed`: the server (`nats-server` / a Zenoh router process) is killed; what a
//!   request does meanwhile; then it is restarted on the same port, and how long until every
//!   host answers again.
//!
//! Payloads are the size of the studio's commands (`Start` with a schedule, ~170 bytes) and
//! replies (~120 bytes). The Zenoh side is a star around one router in client mode, the
//! topology of NATS's one server (Zenoh's peer mode needs no router but multicast scouting or
//! a full mesh of listeners).
//!
//! `cargo run --release -- bench --hosts 1,8,32 --rounds 400` (from this folder).

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Parser, Subcommand, ValueEnum};
use futures_util::StreamExt;

/// How long one control request may take before it counts as failed: the studio's own
/// request timeout is 2 s; 1 s keeps the fault loops short.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(1);
/// Longest wait for every host to answer (start-up, recovery after a server restart).
const READY_WAIT: Duration = Duration::from_secs(30);
/// How long the server stays dead before its restart.
const SERVER_DOWN: Duration = Duration::from_secs(2);

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Engine {
    Nats,
    Zenoh,
}

impl Engine {
    fn name(self) -> &'static str {
        match self {
            Engine::Nats => "nats",
            Engine::Zenoh => "zenoh",
        }
    }
}

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// A Zenoh router listening on `listen` (e.g. tcp/127.0.0.1:7447) until killed.
    Router {
        #[arg(long)]
        listen: String,
    },
    /// One host answering control requests until killed.
    Host {
        #[arg(long)]
        engine: Engine,
        #[arg(long)]
        url: String,
        #[arg(long)]
        id: String,
    },
    /// The side-by-side measurement.
    Bench {
        #[arg(long, value_delimiter = ',', default_value = "1,8,32")]
        hosts: Vec<usize>,
        /// Single requests per host count (fan-outs: a quarter as many).
        #[arg(long, default_value_t = 400)]
        rounds: usize,
        /// Hosts in the fault cases.
        #[arg(long, default_value_t = 8)]
        fault_hosts: usize,
        #[arg(long, value_delimiter = ',', default_value = "nats,zenoh")]
        engines: Vec<Engine>,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

/// A studio command's size: `{"start":{"session_id":…,"kind":"scene","schedule":{…}}}`.
fn command_payload() -> Vec<u8> {
    serde_json::to_vec(&serde_json::json!({"start": {
        "session_id": "bench-session-0001", "kind": "scene",
        "schedule": {"first_seq": 0, "t0_studio_ns": 1_734_771_234_567_890_123i64,
                     "period_ns": 33_333_333, "count": 300}}}))
    .unwrap_or_default()
}

fn reply_payload(host: &str) -> Vec<u8> {
    serde_json::to_vec(&serde_json::json!({"host": host, "ok": true, "error": null,
        "host_ns": 1_734_771_234_567_890_123i64, "part": null}))
    .unwrap_or_default()
}

fn nats_subject(host: &str) -> String {
    format!("px.bench.ctl.{host}")
}

fn zenoh_key(host: &str) -> String {
    format!("px/bench/ctl/{host}")
}

fn zenoh_config(mode: &str, endpoint: &str) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k}={v}: {e}"))
    };
    set(&mut c, "mode", format!("\"{mode}\""))?;
    // Loopback only: no multicast scouting, no gossip beyond the router.
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    if mode == "router" {
        set(&mut c, "listen/endpoints", format!("[\"{endpoint}\"]"))?;
    } else {
        set(&mut c, "connect/endpoints", format!("[\"{endpoint}\"]"))?;
        // A client keeps trying when the router is away instead of failing at open.
        set(&mut c, "connect/timeout_ms", "-1".into())?;
        set(&mut c, "connect/exit_on_failure", "false".into())?;
    }
    Ok(c)
}

/// One connection to an engine.
#[derive(Clone)]
enum Conn {
    Nats(async_nats::Client),
    Zenoh(zenoh::Session),
}

impl Conn {
    async fn open(engine: Engine, url: &str, name: &str) -> anyhow::Result<Conn> {
        Ok(match engine {
            Engine::Nats => Conn::Nats(
                async_nats::ConnectOptions::new()
                    .name(name)
                    .retry_on_initial_connect()
                    .request_timeout(Some(REQUEST_TIMEOUT))
                    .reconnect_delay_callback(|n| Duration::from_millis((50 * n as u64).min(500)))
                    .connect(url)
                    .await
                    .with_context(|| format!("connecting to {url}"))?,
            ),
            Engine::Zenoh => Conn::Zenoh(
                zenoh::open(zenoh_config("client", url)?)
                    .await
                    .map_err(|e| anyhow::anyhow!("zenoh client to {url}: {e}"))?,
            ),
        })
    }

    /// Answers `host`'s control requests until the task is dropped.
    async fn serve(&self, host: &str) -> anyhow::Result<tokio::task::JoinHandle<()>> {
        let reply = reply_payload(host);
        Ok(match self {
            Conn::Nats(c) => {
                let mut sub = c.subscribe(nats_subject(host)).await?;
                let c = c.clone();
                tokio::spawn(async move {
                    while let Some(m) = sub.next().await {
                        if let Some(to) = m.reply {
                            let _ = c.publish(to, reply.clone().into()).await;
                        }
                    }
                })
            }
            Conn::Zenoh(s) => {
                let q = s
                    .declare_queryable(zenoh_key(host))
                    .await
                    .map_err(|e| anyhow::anyhow!("queryable: {e}"))?;
                tokio::spawn(async move {
                    while let Ok(query) = q.recv_async().await {
                        let _ = query.reply(query.key_expr().clone(), reply.clone()).await;
                    }
                })
            }
        })
    }

    /// One control request to `host`: its reply, or why there is none.
    async fn request(&self, host: &str, payload: &[u8]) -> anyhow::Result<Vec<u8>> {
        match self {
            Conn::Nats(c) => {
                let m = tokio::time::timeout(
                    REQUEST_TIMEOUT,
                    c.request(nats_subject(host), payload.to_vec().into()),
                )
                .await
                .map_err(|_| anyhow::anyhow!("timeout"))?
                .map_err(|e| anyhow::anyhow!("{:?}", e.kind()))?;
                Ok(m.payload.to_vec())
            }
            Conn::Zenoh(s) => {
                let replies = s
                    .get(zenoh_key(host))
                    .payload(payload.to_vec())
                    .timeout(REQUEST_TIMEOUT)
                    .await
                    .map_err(|e| anyhow::anyhow!("get: {e}"))?;
                match replies.recv_async().await {
                    Ok(r) => match r.result() {
                        Ok(sample) => Ok(sample.payload().to_bytes().to_vec()),
                        Err(e) => bail!("error reply: {:?}", e.payload().to_bytes()),
                    },
                    Err(_) => bail!("no reply (no queryable)"),
                }
            }
        }
    }
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// A server process: `nats-server` or a Zenoh router (this binary's `router`).
struct Server {
    engine: Engine,
    port: u16,
    child: Option<Child>,
}

impl Server {
    fn url(&self) -> String {
        match self.engine {
            Engine::Nats => format!("nats://127.0.0.1:{}", self.port),
            Engine::Zenoh => format!("tcp/127.0.0.1:{}", self.port),
        }
    }

    fn start(engine: Engine, port: u16) -> anyhow::Result<Server> {
        let child = match engine {
            Engine::Nats => {
                let exe =
                    std::env::var("PARALLAX_NATS_SERVER").unwrap_or_else(|_| "nats-server".into());
                Command::new(&exe)
                    .args(["-a", "127.0.0.1", "-p", &port.to_string()])
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .spawn()
                    .with_context(|| format!("starting {exe}"))?
            }
            Engine::Zenoh => Command::new(std::env::current_exe()?)
                .args(["router", "--listen", &format!("tcp/127.0.0.1:{port}")])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .context("starting the zenoh router")?,
        };
        let s = Server {
            engine,
            port,
            child: Some(child),
        };
        let t0 = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            if t0.elapsed() > READY_WAIT {
                bail!("{} server on port {port} did not listen", engine.name());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(s)
    }

    fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill();
    }
}

fn pct(xs: &mut [f64], q: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(|a, b| a.total_cmp(b));
    xs[((xs.len() - 1) as f64 * q).round() as usize]
}

/// Waits until every host answers; the time it took.
async fn all_answer(coord: &Conn, hosts: &[String]) -> anyhow::Result<Duration> {
    let t0 = Instant::now();
    let payload = command_payload();
    loop {
        let answers =
            futures_util::future::join_all(hosts.iter().map(|h| coord.request(h, &payload))).await;
        if answers.iter().all(Result::is_ok) {
            return Ok(t0.elapsed());
        }
        if t0.elapsed() > READY_WAIT {
            bail!(
                "{} of {} hosts still not answering after {READY_WAIT:?}",
                answers.iter().filter(|a| a.is_err()).count(),
                hosts.len()
            );
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

struct Latency {
    engine: Engine,
    hosts: usize,
    one_p50_us: f64,
    one_p99_us: f64,
    fan_p50_us: f64,
    fan_p99_us: f64,
}

async fn latency(engine: Engine, n: usize, rounds: usize) -> anyhow::Result<Latency> {
    let server = Server::start(engine, free_port()?)?;
    let url = server.url();
    let hosts: Vec<String> = (0..n).map(|i| format!("h{i}")).collect();
    let mut tasks = Vec::new();
    let mut conns = Vec::new();
    for h in &hosts {
        let c = Conn::open(engine, &url, h).await?;
        tasks.push(c.serve(h).await?);
        conns.push(c);
    }
    let coord = Conn::open(engine, &url, "coordinator").await?;
    all_answer(&coord, &hosts).await?;
    let payload = command_payload();
    // Warm-up: connections, routes, allocator.
    for i in 0..rounds.min(50) {
        coord.request(&hosts[i % n], &payload).await?;
    }
    let mut one = Vec::with_capacity(rounds);
    for i in 0..rounds {
        let t = Instant::now();
        coord.request(&hosts[i % n], &payload).await?;
        one.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let mut fan = Vec::new();
    for _ in 0..(rounds / 4).max(10) {
        let t = Instant::now();
        let r =
            futures_util::future::join_all(hosts.iter().map(|h| coord.request(h, &payload))).await;
        if let Some(e) = r.into_iter().find_map(Result::err) {
            bail!("fan-out: {e}");
        }
        fan.push(t.elapsed().as_secs_f64() * 1e6);
    }
    for t in tasks {
        t.abort();
    }
    drop(conns);
    drop(server);
    Ok(Latency {
        engine,
        hosts: n,
        one_p50_us: pct(&mut one, 0.5),
        one_p99_us: pct(&mut one, 0.99),
        fan_p50_us: pct(&mut fan, 0.5),
        fan_p99_us: pct(&mut fan, 0.99),
    })
}

struct Faults {
    engine: Engine,
    hosts: usize,
    /// Kill → first failed request to the killed host, ms; and how it failed.
    host_dead_detect_ms: f64,
    host_dead_error: String,
    /// The others answered every request meanwhile.
    others_ok: bool,
    /// What a request did while the server was down, and how long it took, ms.
    server_down_error: String,
    server_down_request_ms: f64,
    /// Server restarted → every host answers again, ms.
    recover_ms: Option<f64>,
}

async fn faults(engine: Engine, n: usize) -> anyhow::Result<Faults> {
    let port = free_port()?;
    let mut server = Server::start(engine, port)?;
    let url = server.url();
    let hosts: Vec<String> = (0..n).map(|i| format!("h{i}")).collect();
    // Host 0 in its own process, the others here.
    let mut victim = Command::new(std::env::current_exe()?)
        .args(["host", "--engine", engine.name(), "--url", &url, "--id"])
        .arg(&hosts[0])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()?;
    let mut tasks = Vec::new();
    let mut conns = Vec::new();
    for h in &hosts[1..] {
        let c = Conn::open(engine, &url, h).await?;
        tasks.push(c.serve(h).await?);
        conns.push(c);
    }
    let coord = Conn::open(engine, &url, "coordinator").await?;
    all_answer(&coord, &hosts).await?;
    let payload = command_payload();

    // A host killed.
    let _ = victim.kill();
    let killed = Instant::now();
    let _ = victim.wait();
    let host_dead_error = loop {
        match coord.request(&hosts[0], &payload).await {
            Err(e) => break e.to_string(),
            Ok(_) if killed.elapsed() > READY_WAIT => break "never failed".into(),
            Ok(_) => tokio::time::sleep(Duration::from_millis(1)).await,
        }
    };
    let host_dead_detect_ms = killed.elapsed().as_secs_f64() * 1e3;
    let others =
        futures_util::future::join_all(hosts[1..].iter().map(|h| coord.request(h, &payload))).await;
    let others_ok = others.iter().all(Result::is_ok);

    // The server killed, then restarted on its port.
    server.kill();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let t = Instant::now();
    let server_down_error = match coord.request(&hosts[1], &payload).await {
        Ok(_) => "answered".to_string(),
        Err(e) => e.to_string(),
    };
    let server_down_request_ms = t.elapsed().as_secs_f64() * 1e3;
    tokio::time::sleep(SERVER_DOWN.saturating_sub(t.elapsed())).await;
    let restarted = Server::start(engine, port)?;
    let recover_ms = all_answer(&coord, &hosts[1..])
        .await
        .ok()
        .map(|d| d.as_secs_f64() * 1e3);
    for t in tasks {
        t.abort();
    }
    drop(conns);
    drop(restarted);
    Ok(Faults {
        engine,
        hosts: n,
        host_dead_detect_ms,
        host_dead_error,
        others_ok,
        server_down_error,
        server_down_request_ms,
        recover_ms,
    })
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

async fn bench(
    hosts: &[usize],
    rounds: usize,
    fault_hosts: usize,
    engines: &[Engine],
    json: Option<PathBuf>,
) -> anyhow::Result<()> {
    println!("load average before: {}", load_average());
    let mut lat = Vec::new();
    for &n in hosts {
        for &e in engines {
            let l = latency(e, n, rounds).await?;
            println!(
                "{:>5} {:>3} hosts  one p50 {:>8.0} µs p99 {:>8.0} µs   fan-out p50 {:>8.0} µs p99 {:>8.0} µs",
                e.name(), n, l.one_p50_us, l.one_p99_us, l.fan_p50_us, l.fan_p99_us
            );
            lat.push(l);
        }
    }
    for &n in hosts {
        if let [a, b] = engines {
            let get = |e: Engine| lat.iter().find(|l| l.engine == e && l.hosts == n);
            if let (Some(x), Some(y)) = (get(*a), get(*b)) {
                println!(
                    "{n:>3} hosts: {}/{} one p50 ratio {:.2}, fan-out p50 ratio {:.2}",
                    b.name(),
                    a.name(),
                    y.one_p50_us / x.one_p50_us,
                    y.fan_p50_us / x.fan_p50_us
                );
            }
        }
    }
    let mut fl = Vec::new();
    for &e in engines {
        let f = faults(e, fault_hosts).await?;
        println!(
            "{:>5} {} hosts  host killed: request failed after {:.1} ms ({}), others answered: {}; \
             server killed: request {} after {:.0} ms; restarted: all answer again after {}",
            e.name(),
            f.hosts,
            f.host_dead_detect_ms,
            f.host_dead_error,
            f.others_ok,
            f.server_down_error,
            f.server_down_request_ms,
            f.recover_ms
                .map_or("— (not within 30 s)".into(), |m| format!("{m:.0} ms"))
        );
        fl.push(f);
    }
    println!("load average after: {}", load_average());
    if let Some(path) = json {
        let v = serde_json::json!({
            "latency": lat.iter().map(|l| serde_json::json!({
                "engine": l.engine.name(), "hosts": l.hosts,
                "one_p50_us": l.one_p50_us, "one_p99_us": l.one_p99_us,
                "fan_out_p50_us": l.fan_p50_us, "fan_out_p99_us": l.fan_p99_us})).collect::<Vec<_>>(),
            "faults": fl.iter().map(|f| serde_json::json!({
                "engine": f.engine.name(), "hosts": f.hosts,
                "host_dead_detect_ms": f.host_dead_detect_ms, "host_dead_error": f.host_dead_error,
                "others_ok": f.others_ok, "server_down_error": f.server_down_error,
                "server_down_request_ms": f.server_down_request_ms, "recover_ms": f.recover_ms})).collect::<Vec<_>>(),
        });
        std::fs::write(&path, serde_json::to_vec_pretty(&v)?)?;
    }
    Ok(())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    match Cli::parse().cmd {
        Cmd::Router { listen } => {
            let _s = zenoh::open(zenoh_config("router", &listen)?)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh router on {listen}: {e}"))?;
            std::future::pending::<()>().await;
            Ok(())
        }
        Cmd::Host { engine, url, id } => {
            let c = Conn::open(engine, &url, &id).await?;
            let t = c.serve(&id).await?;
            t.await?;
            Ok(())
        }
        Cmd::Bench {
            hosts,
            rounds,
            fault_hosts,
            engines,
            json,
        } => bench(&hosts, rounds, fault_hosts, &engines, json).await,
    }
}
