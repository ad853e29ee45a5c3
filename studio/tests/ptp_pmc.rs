//! The PTP reader against linuxptp itself: a `ptp4l` on the loopback interface (software
//! timestamps; alone, it is its own grandmaster) answers `pmc`, and
//! `parallax_studio::ptp::read_local` must parse that answer. Skips without ptp4l/pmc (Debian
//! `linuxptp`), fails under `PARALLAX_REQUIRE_TOOLS=1`.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use parallax_studio::ptp::{ptp_offset, read_local, PtpSide};

/// ptp4l opens its management socket within a second; 15 s is a loaded machine.
const PTP4L_WAIT: Duration = Duration::from_secs(15);

fn required() -> bool {
    std::env::var("PARALLAX_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

fn find(exe: &str) -> Option<String> {
    [exe.to_string(), format!("/usr/sbin/{exe}")]
        .into_iter()
        .find(|p| Command::new(p).arg("-v").output().is_ok())
}

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn reads_a_running_ptp4l_through_pmc() {
    let (Some(ptp4l), Some(_pmc)) = (find("ptp4l"), find("pmc")) else {
        assert!(
            !required(),
            "PARALLAX_REQUIRE_TOOLS=1 but ptp4l/pmc (linuxptp) are not installed"
        );
        eprintln!("skipping: linuxptp's ptp4l and pmc are not installed");
        return;
    };
    let child = Command::new(&ptp4l)
        .args(["-i", "lo", "-S", "-q"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("ptp4l starts");
    let mut child = Kill(child);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = read_local() {
            break s;
        }
        if let Ok(Some(exit)) = child.0.try_wait() {
            let mut err = String::new();
            use std::io::Read;
            let _ = child
                .0
                .stderr
                .take()
                .map(|mut e| e.read_to_string(&mut err));
            panic!("ptp4l -i lo -S exited ({exit}): {err}");
        }
        assert!(t0.elapsed() < PTP4L_WAIT, "pmc got no answer from ptp4l");
        std::thread::sleep(Duration::from_millis(100));
    };
    eprintln!("ptp4l on lo: {status:?}");
    // Alone on loopback it follows no master: no offset, its own identity as grandmaster.
    assert!(!status.gm_present, "{status:?}");
    assert_eq!(status.master_offset_ns, 0, "{status:?}");
    assert_eq!(status.gm_identity.split('.').count(), 3, "{status:?}");
    // Two lone clocks are not one domain, even with equal identities: no PTP offset.
    let side = PtpSide {
        real_minus_clock_ns: 0,
        ptp: status,
    };
    assert!(ptp_offset(&side, &side).is_none());
}
