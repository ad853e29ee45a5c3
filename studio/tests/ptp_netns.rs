//! A two-host PTP domain on one machine: two network namespaces joined by a veth pair, a
//! `ptp4l` in each over layer-2 PTP with software timestamps (`-S -2`, no IP addresses), one
//! the grandmaster (priority 1) and one slave-only. The slave runs with `free_running 1`: it
//! measures its offset from the master and reports it, but does not steer the clock — both
//! namespaces share this machine's one kernel clock, which a test must not move.
//!
//! The studio reads each side through `pmc` on its management socket
//! (`parallax_studio::ptp::read_pmc`, what every host agent does once a second), and the offset
//! it computes (`ptp_offset`) is checked against that truth: the two "hosts" share one clock,
//! so the true offset of their monotonic clocks is 0, and it must lie within the bound the
//! studio derives from what ptp4l reports (`|master_offset|` of both sides plus the system
//! clock margin). The slave must name the grandmaster's identity and report it present.
//!
//! Skips without linuxptp (`ptp4l`, `pmc`; fails then under `PARALLAX_REQUIRE_TOOLS=1`, and CI
//! installs `linuxptp`) and without permission to create network namespaces (`ip netns add`
//! needs root or CAP_SYS_ADMIN; CI runs as root, so it runs there).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use parallax_studio::clock::OffsetEstimator;
use parallax_studio::ptp::{
    as_round_trip, ptp_offset, read_pmc, PtpSide, PtpStatus, SYSTEM_CLOCK_MARGIN_NS,
};

/// The slave elects the master after `announceReceiptTimeout` (3) announce intervals of 1 s
/// and then needs two syncs for its first offset; 40 s covers a loaded machine many times.
const SYNC_WAIT: Duration = Duration::from_secs(40);
/// The slave's offsets must settle below this before the check: software timestamps on a
/// veth pair put them at a few µs; 500 µs is well inside ptp's "locked" (1 ms) and far above
/// the scatter of a loaded 2-core machine's timestamps.
const SETTLED_NS: i64 = 500_000;
/// Answers read once settled: the check holds for every one of them.
const SAMPLES: usize = 5;

fn required() -> bool {
    std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

fn find(exe: &str) -> Option<String> {
    [exe.to_string(), format!("/usr/sbin/{exe}")]
        .into_iter()
        .find(|p| Command::new(p).arg("-v").output().is_ok())
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Two namespaces and the veth pair between them; removed on drop (with them the veth).
struct Domain {
    names: [String; 2],
    ifaces: [String; 2],
}

impl Domain {
    fn create() -> Result<Domain, String> {
        let id = std::process::id();
        let d = Domain {
            names: [format!("pxptp-gm-{id}"), format!("pxptp-sl-{id}")],
            // Interface names: at most 15 bytes.
            ifaces: [
                format!("pxg{}", id % 100_000),
                format!("pxs{}", id % 100_000),
            ],
        };
        ip(&["netns", "add", &d.names[0]])?;
        ip(&["netns", "add", &d.names[1]])?;
        ip(&[
            "link",
            "add",
            &d.ifaces[0],
            "type",
            "veth",
            "peer",
            "name",
            &d.ifaces[1],
        ])?;
        for i in 0..2 {
            ip(&["link", "set", &d.ifaces[i], "netns", &d.names[i]])?;
            ip(&["-n", &d.names[i], "link", "set", "lo", "up"])?;
            ip(&["-n", &d.names[i], "link", "set", &d.ifaces[i], "up"])?;
        }
        Ok(d)
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        for n in &self.names {
            let _ = ip(&["netns", "del", n]);
        }
    }
}

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn ptp4l(ptp4l: &str, netns: &str, iface: &str, uds: &Path, extra: &[&str]) -> Kill {
    let mut args = vec![
        "netns".to_string(),
        "exec".into(),
        netns.into(),
        ptp4l.into(),
        "-i".into(),
        iface.into(),
        "-S".into(),
        "-2".into(),
        "-q".into(),
        "--uds_address".into(),
        uds.display().to_string(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    Kill(
        Command::new("ip")
            .args(&args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("ip netns exec ptp4l starts"),
    )
}

fn side(status: PtpStatus) -> PtpSide {
    // What a host agent pairs with its answer: CLOCK_REALTIME − the clock it times triggers
    // by (CLOCK_MONOTONIC), read now.
    PtpSide {
        real_minus_clock_ns: parallax_core::time::realtime_now_ns()
            - parallax_core::time::host_mono_now_ns(),
        ptp: status,
    }
}

#[test]
fn two_namespaces_one_ptp_domain_offset_within_what_ptp4l_reports() {
    let (Some(ptp4l_exe), Some(_)) = (find("ptp4l"), find("pmc")) else {
        assert!(
            !required(),
            "PARALLAX_REQUIRE_TOOLS=1 but ptp4l/pmc (Debian package linuxptp) are not installed"
        );
        eprintln!("skipping: linuxptp's ptp4l and pmc are not installed");
        return;
    };
    let domain = match Domain::create() {
        Ok(d) => d,
        Err(e) => {
            // Not root (or no CAP_SYS_ADMIN, or a kernel without veth): not a missing tool.
            eprintln!("skipping: cannot create network namespaces / veth here: {e}");
            return;
        }
    };
    let dir: PathBuf = std::env::temp_dir().join(format!("pxptp-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (gm_uds, sl_uds) = (dir.join("gm.sock"), dir.join("sl.sock"));
    let mut gm = ptp4l(
        &ptp4l_exe,
        &domain.names[0],
        &domain.ifaces[0],
        &gm_uds,
        &["--priority1", "1"],
    );
    let mut sl = ptp4l(
        &ptp4l_exe,
        &domain.names[1],
        &domain.ifaces[1],
        &sl_uds,
        &["--slaveOnly", "1", "--free_running", "1"],
    );

    let t0 = Instant::now();
    let (gm_status, sl_status) = loop {
        for (name, child) in [("grandmaster", &mut gm), ("slave", &mut sl)] {
            if let Ok(Some(exit)) = child.0.try_wait() {
                panic!("ptp4l ({name}) exited: {exit}");
            }
        }
        let g = read_pmc(Some(&gm_uds));
        let s = read_pmc(Some(&sl_uds));
        if let (Some(g), Some(s)) = (&g, &s) {
            // ptp4l reports exactly 0 until its first measurement: wait for a measured one.
            if s.gm_present && s.master_offset_ns != 0 && s.master_offset_ns.abs() <= SETTLED_NS {
                break (g.clone(), s.clone());
            }
        }
        assert!(
            t0.elapsed() < SYNC_WAIT,
            "the slave did not follow the grandmaster within {SYNC_WAIT:?}: last answers \
             grandmaster {g:?}, slave {s:?}"
        );
        std::thread::sleep(Duration::from_millis(250));
    };
    eprintln!(
        "after {:.1} s: grandmaster {gm_status:?}, slave {sl_status:?}",
        t0.elapsed().as_secs_f64()
    );
    // One domain: the slave follows the grandmaster's identity; the grandmaster, itself.
    assert!(!gm_status.gm_present, "{gm_status:?}");
    assert_eq!(sl_status.gm_identity, gm_status.gm_identity);

    let mut est = OffsetEstimator::new();
    for k in 0..SAMPLES {
        let studio = side(read_pmc(Some(&gm_uds)).expect("grandmaster answers"));
        let host = side(read_pmc(Some(&sl_uds)).expect("slave answers"));
        let (offset_ns, bound_ns) = ptp_offset(&host, &studio).unwrap_or_else(|| {
            panic!("one domain, locked, gives an offset: host {host:?} studio {studio:?}")
        });
        let reported = host.ptp.master_offset_ns.abs() + studio.ptp.master_offset_ns.abs();
        assert_eq!(
            bound_ns,
            reported + SYSTEM_CLOCK_MARGIN_NS,
            "the bound is what ptp4l reports plus the system-clock margin"
        );
        // The truth: one kernel clock, so the monotonic clocks' offset is 0.
        assert!(
            offset_ns.abs() <= bound_ns,
            "sample {k}: studio offset {offset_ns} ns, truth 0, |d|={} bound {bound_ns} ns \
             (slave master_offset {} ns)",
            offset_ns.abs(),
            host.ptp.master_offset_ns
        );
        eprintln!(
            "sample {k}: slave master_offset {} ns; studio offset {offset_ns} ns, bound {bound_ns} ns",
            host.ptp.master_offset_ns
        );
        let now = parallax_core::time::host_mono_now_ns();
        est.add(as_round_trip(now, offset_ns, bound_ns));
        std::thread::sleep(Duration::from_millis(300));
    }
    let e = est.estimate().expect("an estimate from the PTP samples");
    assert!(
        e.offset_ns.abs() <= e.bound_ns && e.steps == 0,
        "estimator: {e:?}, truth 0"
    );
    drop(sl);
    drop(gm);
    let _ = std::fs::remove_dir_all(&dir);
}
