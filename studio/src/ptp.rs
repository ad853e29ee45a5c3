//! PTP time as linuxptp reports it, read and not reimplemented: where `ptp4l` disciplines a
//! host's PTP hardware clock and `phc2sys` its system clock, every host's `CLOCK_REALTIME`
//! follows one grandmaster, and the offset between two hosts' monotonic clocks follows from
//! each host's `CLOCK_REALTIME − CLOCK_MONOTONIC`, far tighter than an engine round trip.
//!
//! * [`parse_time_status`] reads `pmc -u -b 0 'GET TIME_STATUS_NP'` (ptp4l's management
//!   answer: `master_offset` ns, `gmPresent`, `gmIdentity`, …); [`read_local`] runs it, with
//!   a timeout, when `pmc` is installed and a local ptp4l answers.
//! * [`ptp_offset`]: two sides in one PTP domain (the same grandmaster identity; the
//!   grandmaster itself reports `gmPresent false` with its own identity) give
//!   `local − studio = (real − mono)_studio − (real − mono)_local`, bounded by both
//!   `|master_offset|` plus [`SYSTEM_CLOCK_MARGIN_NS`]. Not locked (no common grandmaster,
//!   or a master offset above [`LOCKED_MAX_NS`]) gives `None`: the round-trip estimator of
//!   [`crate::clock`] stays the source.
//! * [`as_round_trip`] hands such an offset to that estimator as an exchange whose half round
//!   trip is the PTP bound, so one minimum filter and one step detector serve both sources.

use serde::{Deserialize, Serialize};

use crate::clock::RoundTrip;

/// What `phc2sys` leaves between the system clock and the PTP hardware clock, plus the
/// jitter of reading `CLOCK_REALTIME` and `CLOCK_MONOTONIC` back to back, ns. phc2sys does
/// not answer pmc, so its residual cannot be read: linuxptp's documentation shows tens of ns
/// with hardware timestamping and a few µs with software timestamping; 20 µs covers a
/// software-timestamped LAN with margin and stays far below a trigger's skew budget.
pub const SYSTEM_CLOCK_MARGIN_NS: i64 = 20_000;
/// A `master_offset` above this means ptp4l is still converging (or lost its master): not
/// used. 1 ms is where the round-trip estimator on a LAN is as good.
pub const LOCKED_MAX_NS: i64 = 1_000_000;
/// `pmc` gets this long to answer.
pub const PMC_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// One `TIME_STATUS_NP` answer.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PtpStatus {
    /// The PTP clock's last measured offset from its master, ns (0 on the grandmaster).
    pub master_offset_ns: i64,
    /// Synchronised to a master (false on the grandmaster itself and on a lone clock).
    pub gm_present: bool,
    /// The grandmaster's clock identity (the clock's own on the grandmaster).
    pub gm_identity: String,
}

/// Parses pmc's `TIME_STATUS_NP` answer (the first one, when several ports answered). Errors
/// name the missing or malformed field.
pub fn parse_time_status(text: &str) -> Result<PtpStatus, String> {
    // The answer's header line holds RESPONSE and the id (older linuxptp spells it
    // "MANAGMENT"); its fields follow, up to the next answer's header.
    let mut lines = text.lines();
    lines
        .by_ref()
        .find(|l| l.contains("RESPONSE") && l.contains("TIME_STATUS_NP"))
        .ok_or("no TIME_STATUS_NP answer (is ptp4l running?)")?;
    let body: Vec<&str> = lines.take_while(|l| !l.contains("RESPONSE")).collect();
    let field = |name: &str| -> Result<&str, String> {
        body.iter()
            .map(|l| l.trim())
            .find_map(|l| {
                let (k, v) = l.split_once(char::is_whitespace)?;
                (k == name).then(|| v.trim())
            })
            .ok_or(format!("TIME_STATUS_NP: no `{name}`"))
    };
    let offset = field("master_offset")?;
    let master_offset_ns = offset
        .parse::<i64>()
        .map_err(|_| format!("TIME_STATUS_NP: master_offset `{offset}` is not an integer"))?;
    let gm_present = match field("gmPresent")? {
        "true" => true,
        "false" => false,
        other => return Err(format!("TIME_STATUS_NP: gmPresent `{other}`")),
    };
    let gm_identity = field("gmIdentity")?.to_string();
    if gm_identity.is_empty()
        || !gm_identity
            .chars()
            .all(|c| c.is_ascii_hexdigit() || c == '.')
    {
        return Err(format!("TIME_STATUS_NP: gmIdentity `{gm_identity}`"));
    }
    Ok(PtpStatus {
        master_offset_ns,
        gm_present,
        gm_identity,
    })
}

/// The local ptp4l's status through `pmc` (`None`: no pmc, no ptp4l answering, or an answer
/// that does not parse — logged by the caller as "no PTP").
pub fn read_local() -> Option<PtpStatus> {
    read_pmc(None)
}

/// [`read_local`] for the ptp4l whose management socket is `uds` (ptp4l's `uds_address`;
/// `None`: its default, `/var/run/ptp4l`).
pub fn read_pmc(uds: Option<&std::path::Path>) -> Option<PtpStatus> {
    use std::io::Read;
    let mut args: Vec<std::ffi::OsString> = vec!["-u".into(), "-b".into(), "0".into()];
    if let Some(p) = uds {
        args.push("-s".into());
        args.push(p.into());
    }
    args.push("GET TIME_STATUS_NP".into());
    // Debian installs pmc in /usr/sbin, which a non-root PATH may lack.
    let spawn = |exe: &str| {
        std::process::Command::new(exe)
            .args(&args)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
    };
    let mut child = spawn("pmc").or_else(|_| spawn("/usr/sbin/pmc")).ok()?;
    let t0 = std::time::Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if t0.elapsed() < PMC_TIMEOUT => {
                std::thread::sleep(std::time::Duration::from_millis(10))
            }
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
    let mut out = String::new();
    // An answer is a few hundred bytes; more is not pmc.
    child
        .stdout
        .take()?
        .take(64 * 1024)
        .read_to_string(&mut out)
        .ok()?;
    parse_time_status(&out).ok()
}

/// One side's clocks for [`ptp_offset`].
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PtpSide {
    /// `CLOCK_REALTIME − clock`, ns, for the clock the studio times triggers by.
    pub real_minus_clock_ns: i64,
    pub ptp: PtpStatus,
}

impl PtpSide {
    fn locked(&self) -> bool {
        self.ptp.master_offset_ns.abs() <= LOCKED_MAX_NS
    }
}

/// `local − studio` of the two sides' clocks and its error bound, ns, when both follow one
/// grandmaster closely enough; `None` otherwise.
pub fn ptp_offset(local: &PtpSide, studio: &PtpSide) -> Option<(i64, i64)> {
    if local.ptp.gm_identity != studio.ptp.gm_identity || !local.locked() || !studio.locked() {
        return None;
    }
    // Two lone clocks never share an identity; the grandmaster is the one side allowed to
    // have no master.
    if !local.ptp.gm_present && !studio.ptp.gm_present {
        return None;
    }
    let offset = studio.real_minus_clock_ns - local.real_minus_clock_ns;
    let bound = local.ptp.master_offset_ns.abs()
        + studio.ptp.master_offset_ns.abs()
        + SYSTEM_CLOCK_MARGIN_NS;
    Some((offset, bound))
}

/// A PTP offset as an exchange for [`crate::clock::OffsetEstimator`]: centred on `local_ns`,
/// its half round trip the bound.
pub fn as_round_trip(local_ns: i64, offset_ns: i64, bound_ns: i64) -> RoundTrip {
    RoundTrip {
        local_send_ns: local_ns - bound_ns,
        remote_ns: local_ns - offset_ns,
        local_recv_ns: local_ns + bound_ns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::OffsetEstimator;

    /// pmc's answer in the layout linuxptp 3.x prints (written here from its documented
    /// fields; values arbitrary).
    fn answer(offset: i64, present: bool, gm: &str) -> String {
        format!(
            "sending: GET TIME_STATUS_NP\n\
             \t0a1b2c.fffe.3d4e5f-1 seq 0 RESPONSE MANAGEMENT TIME_STATUS_NP\n\
             \t\tmaster_offset              {offset}\n\
             \t\tingress_time               1734771234567890123\n\
             \t\tcumulativeScaledRateOffset +0.000000000\n\
             \t\tscaledLastGmPhaseChange    0\n\
             \t\tgmTimeBaseIndicator        0\n\
             \t\tlastGmPhaseChange          0x0000'0000000000000000.0000\n\
             \t\tgmPresent                  {present}\n\
             \t\tgmIdentity                 {gm}\n"
        )
    }

    #[test]
    fn parses_the_time_status_answer() {
        let s = parse_time_status(&answer(-412, true, "00a0c9.fffe.012345")).unwrap();
        assert_eq!(
            s,
            PtpStatus {
                master_offset_ns: -412,
                gm_present: true,
                gm_identity: "00a0c9.fffe.012345".into()
            }
        );
    }

    #[test]
    fn refuses_what_is_not_an_answer() {
        assert!(parse_time_status("sending: GET TIME_STATUS_NP\n").is_err());
        assert!(parse_time_status("").is_err());
        let e = parse_time_status(&answer(0, true, "x").replace("x\n", "zz;rm\n")).unwrap_err();
        assert!(e.contains("gmIdentity"), "{e}");
        let e = parse_time_status(&answer(0, true, "00a0c9.fffe.012345").replace(
            "master_offset              0",
            "master_offset              1e3",
        ))
        .unwrap_err();
        assert!(e.contains("master_offset"), "{e}");
    }

    fn side(real_minus: i64, offset: i64, present: bool, gm: &str) -> PtpSide {
        PtpSide {
            real_minus_clock_ns: real_minus,
            ptp: PtpStatus {
                master_offset_ns: offset,
                gm_present: present,
                gm_identity: gm.into(),
            },
        }
    }

    #[test]
    fn one_domain_gives_the_offset_of_the_monotonic_clocks() {
        // Both realtime clocks agree (PTP); monotonic clocks started 3.2 s apart: local mono =
        // studio mono + 3.2 s ⇒ (real − mono)_local is 3.2 s smaller.
        let gm = "00a0c9.fffe.012345";
        let studio = side(1_000_000_000_000, 0, false, gm); // the grandmaster
        let local = side(1_000_000_000_000 - 3_200_000_000, -800, true, gm);
        let (off, bound) = ptp_offset(&local, &studio).unwrap();
        assert_eq!(off, 3_200_000_000);
        assert_eq!(bound, 800 + SYSTEM_CLOCK_MARGIN_NS);
        // Through the estimator: its estimate is the PTP offset with the PTP bound.
        let mut e = OffsetEstimator::new();
        assert!(e.add(as_round_trip(5_000_000_000, off, bound)).is_none());
        let est = e.estimate().unwrap();
        assert_eq!((est.offset_ns, est.bound_ns), (off, bound));
    }

    #[test]
    fn other_domains_unlocked_or_lone_clocks_give_none() {
        let a = "00a0c9.fffe.012345";
        let b = "00a0c9.fffe.999999";
        assert!(ptp_offset(&side(0, 10, true, a), &side(0, 10, true, b)).is_none());
        assert!(ptp_offset(&side(0, 2 * LOCKED_MAX_NS, true, a), &side(0, 0, false, a)).is_none());
        assert!(ptp_offset(&side(0, 0, false, a), &side(0, 0, false, a)).is_none());
        assert!(ptp_offset(&side(0, 10, true, a), &side(0, 20, true, a)).is_some());
    }
}
