//! The pipeline's live event sink. Every event the pipeline emits is offered to each
//! subscriber's bounded crossbeam queue with `try_send`: a subscriber that falls behind loses
//! events, counted ([`EventSubscription::take_missed`]), and never slows a camera or the
//! grouping thread. Consumers adapt the queue to what they serve (the daemon: a websocket).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use crossbeam_channel::{bounded, Receiver, RecvTimeoutError, Sender, TrySendError};
use serde::Serialize;

use crate::record::EventRecord;

/// Events a subscriber's queue holds: a second of drop events from every camera of a large
/// rig, at a few hundred bytes each.
pub const SUBSCRIBER_QUEUE: usize = 1024;

/// One live event, serialised as one JSON object with an `event` tag.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum LiveEvent {
    /// An event as the session log records it (also logged into the recording, if one runs).
    Logged(EventRecord),
    /// A notice that no session log holds.
    Notice(Notice),
}

/// Live-only notices.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Notice {
    /// Writing to `path` found the disk full: the recording `session` stopped by itself.
    DiskFull { path: String, session: String },
}

struct Subscriber {
    tx: Sender<LiveEvent>,
    missed: Arc<AtomicU64>,
}

/// The sending side, held by the pipeline.
#[derive(Default)]
pub(crate) struct EventSink {
    subscribers: Mutex<Vec<Subscriber>>,
}

impl EventSink {
    fn subscribers(&self) -> MutexGuard<'_, Vec<Subscriber>> {
        self.subscribers.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A new subscriber whose queue holds `capacity` events.
    pub(crate) fn subscribe(&self, capacity: usize) -> EventSubscription {
        let (tx, rx) = bounded(capacity.max(1));
        let missed = Arc::new(AtomicU64::new(0));
        self.subscribers().push(Subscriber {
            tx,
            missed: missed.clone(),
        });
        EventSubscription { rx, missed }
    }

    /// Offers `event` to every subscriber; subscribers that went away are forgotten.
    pub(crate) fn send(&self, event: LiveEvent) {
        let mut subs = self.subscribers();
        subs.retain(|s| match s.tx.try_send(event.clone()) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                s.missed.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        });
    }
}

/// A subscriber's end: every event from the moment of subscribing, in emission order, minus
/// those lost while the queue was full. Dropping it unsubscribes.
pub struct EventSubscription {
    rx: Receiver<LiveEvent>,
    missed: Arc<AtomicU64>,
}

impl EventSubscription {
    /// The next event, waiting at most `timeout`; `Disconnected` once the pipeline is gone
    /// and the queue is empty.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<LiveEvent, RecvTimeoutError> {
        self.rx.recv_timeout(timeout)
    }

    /// The queue itself, for `select!` over several sources.
    pub fn receiver(&self) -> &Receiver<LiveEvent> {
        &self.rx
    }

    /// Events lost to a full queue since the last call.
    pub fn take_missed(&self) -> u64 {
        self.missed.swap(0, Ordering::Relaxed)
    }
}
