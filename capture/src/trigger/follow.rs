//! Following a trigger box that is not on this host's line: a studio's one box pulses every
//! host's cameras through its wiring, and the host holding the box's serial line publishes
//! each pulse (its sequence number and time) to the others, which number their frames by it.
//! [`PulseFollower`] is that host side as a [`TriggerSource`]: `fire` returns the next pulse
//! handed in through its [`PulseFeed`] (by the studio's engine, in the root crate), so the
//! pipeline numbers this host's frames by the box's sequence. A [`PulseTarget`] does what a
//! pulse does on this host beyond numbering: nothing for cameras wired to the box (their
//! frames are matched to the pulses by time, as a local box's), the exposure itself for
//! simulated cameras.

use std::time::Duration;

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use parallax_core::capture::{CaptureError, TriggerId, TriggerSource};

/// Pulses queued between the feed and the trigger thread: 10 s at 100 Hz. A full queue
/// drops the newest (the trigger thread is stuck; counted by [`PulseFeed::send`]).
pub const FEED_QUEUE: usize = 1024;

/// What one box pulse does on this host besides being numbered.
pub trait PulseTarget: Send {
    /// The pipeline's trigger is armed (capture starts).
    fn arm(&mut self) -> Result<(), CaptureError> {
        Ok(())
    }
    /// Pulse `seq` of the box, its edge at `host_mono_ns` on the rig clock.
    fn pulse(&mut self, seq: u64, host_mono_ns: i64) -> Result<(), CaptureError>;
}

/// One pulse as handed to the follower.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FollowedPulse {
    /// The box's sequence number.
    pub seq: u64,
    /// The pulse edge on this host's rig clock, ns.
    pub host_mono_ns: i64,
}

/// The sending side: whoever hears the box's pulses hands them in here.
#[derive(Clone, Debug)]
pub struct PulseFeed(Sender<FollowedPulse>);

impl PulseFeed {
    /// Hands one pulse to the trigger thread; `false` when the queue is full or the follower
    /// is gone (the pulse is lost to this host).
    pub fn send(&self, p: FollowedPulse) -> bool {
        match self.0.try_send(p) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
        }
    }
}

/// A trigger source whose pulses come from a box elsewhere (see the module docs).
pub struct PulseFollower {
    rx: Receiver<FollowedPulse>,
    target: Option<Box<dyn PulseTarget>>,
    wait: Duration,
    name: String,
}

impl PulseFollower {
    /// A follower and its feed. `wait`: how long `fire` waits for the next pulse before it
    /// reports a timeout (the box stopped, or nobody publishes its pulses); `target`: what a
    /// pulse does here besides being numbered.
    pub fn new(
        name: impl Into<String>,
        wait: Duration,
        target: Option<Box<dyn PulseTarget>>,
    ) -> (PulseFeed, PulseFollower) {
        let (tx, rx) = bounded(FEED_QUEUE);
        (
            PulseFeed(tx),
            PulseFollower {
                rx,
                target,
                wait,
                name: name.into(),
            },
        )
    }
}

impl TriggerSource for PulseFollower {
    fn arm(&mut self) -> Result<(), CaptureError> {
        // The box's sequence is the box's: arming here resets nothing but what was queued
        // before capture started.
        while self.rx.try_recv().is_ok() {}
        match self.target.as_mut() {
            Some(t) => t.arm(),
            None => Ok(()),
        }
    }

    fn fire(&mut self) -> Result<TriggerId, CaptureError> {
        let p = match self.rx.recv_timeout(self.wait) {
            Ok(p) => p,
            Err(RecvTimeoutError::Timeout) => {
                return Err(CaptureError::Timeout {
                    camera: self.name.clone(),
                    timeout: self.wait,
                })
            }
            Err(RecvTimeoutError::Disconnected) => {
                // Nobody feeds pulses any more: wait as for a silent box, so a capture loop
                // calling back at once does not spin.
                std::thread::sleep(self.wait);
                return Err(CaptureError::Disconnected {
                    camera: self.name.clone(),
                });
            }
        };
        if let Some(t) = self.target.as_mut() {
            t.pulse(p.seq, p.host_mono_ns)?;
        }
        Ok(TriggerId {
            seq: p.seq,
            host_mono_ns: p.host_mono_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    struct Log(Arc<Mutex<Vec<(u64, i64)>>>);
    impl PulseTarget for Log {
        fn pulse(&mut self, seq: u64, t: i64) -> Result<(), CaptureError> {
            self.0.lock().unwrap().push((seq, t));
            Ok(())
        }
    }

    #[test]
    fn fires_the_fed_pulses_in_order_with_their_numbers() {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let (feed, mut f) = PulseFollower::new(
            "box",
            Duration::from_millis(50),
            Some(Box::new(Log(seen.clone()))),
        );
        // Queued before arm: stale, dropped.
        assert!(feed.send(FollowedPulse {
            seq: 1,
            host_mono_ns: 10
        }));
        f.arm().unwrap();
        for (seq, t) in [(7u64, 700i64), (9, 900)] {
            assert!(feed.send(FollowedPulse {
                seq,
                host_mono_ns: t
            }));
        }
        let ids: Vec<(u64, i64)> = (0..2)
            .map(|_| f.fire().map(|id| (id.seq, id.host_mono_ns)).unwrap())
            .collect();
        assert_eq!(ids, [(7, 700), (9, 900)]);
        assert_eq!(*seen.lock().unwrap(), ids);
        assert!(matches!(f.fire(), Err(CaptureError::Timeout { .. })));
        drop(feed);
        assert!(matches!(f.fire(), Err(CaptureError::Disconnected { .. })));
    }
}
