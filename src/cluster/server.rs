//! A `nats-server` child process with JetStream on a free loopback port, for the studio tests
//! and `parallax bench studio` (a studio in production runs its own server, e.g. Debian's
//! `nats-server` service).

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};

/// How long a fresh server may take to accept connections (JetStream recovers its store
/// first; a few ms when empty, longer on a loaded machine).
const READY_TIMEOUT: Duration = Duration::from_secs(20);

/// The `nats-server` binary: `PARALLAX_NATS_SERVER`, else `nats-server` on `PATH` (Debian
/// puts it in /usr/sbin, which a user's PATH may lack). `None` when absent.
pub fn find_nats_server() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("PARALLAX_NATS_SERVER") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain([PathBuf::from("/usr/sbin"), PathBuf::from("/usr/local/sbin")])
        .map(|d| d.join("nats-server"))
        .find(|p| p.is_file())
}

/// A running server; killed on drop.
pub struct NatsServer {
    bin: PathBuf,
    store: PathBuf,
    pub port: u16,
    child: Option<Child>,
}

fn free_port() -> anyhow::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(l.local_addr()?.port())
}

impl NatsServer {
    /// Starts `bin` with JetStream storing under `store`.
    pub fn start(bin: &Path, store: &Path) -> anyhow::Result<NatsServer> {
        let mut s = NatsServer {
            bin: bin.to_path_buf(),
            store: store.to_path_buf(),
            port: free_port()?,
            child: None,
        };
        s.spawn()?;
        Ok(s)
    }

    fn spawn(&mut self) -> anyhow::Result<()> {
        std::fs::create_dir_all(&self.store).with_context(|| self.store.display().to_string())?;
        let child = Command::new(&self.bin)
            .args([
                "-a",
                "127.0.0.1",
                "-p",
                &self.port.to_string(),
                "-js",
                "-sd",
            ])
            .arg(&self.store)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", self.bin.display()))?;
        self.child = Some(child);
        let t0 = Instant::now();
        while TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            if t0.elapsed() > READY_TIMEOUT {
                bail!(
                    "nats-server on port {} not accepting after {READY_TIMEOUT:?}",
                    self.port
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(())
    }

    pub fn url(&self) -> String {
        format!("nats://127.0.0.1:{}", self.port)
    }

    /// Kills the server (SIGKILL: a crash, not a shutdown).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts it again on the same port and store.
    pub fn restart(&mut self) -> anyhow::Result<()> {
        self.kill();
        self.spawn()
    }
}

impl Drop for NatsServer {
    fn drop(&mut self) {
        self.kill();
    }
}
