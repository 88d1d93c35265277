//! Sending replies without letting one robot hold up the others.
//!
//! A Zenoh send can block: a put or a query reply waits for room in the
//! transport's queue, and a robot that subscribes to its pose key but does
//! not read (a stuck callback) fills that queue. So replies never go out on
//! the async runtime: each robot has a queue drained by one blocking worker
//! at a time (a stuck robot ties up at most that one worker), pose puts use
//! `CongestionControl::Drop`, and a robot that does not read loses its own
//! replies: one that finds the robot's queue at `max_pending` while the
//! robot's current send has been blocked for [`STALLED_SEND`] or longer is
//! dropped and counted. A robot that reads but asks in a burst (2,000 calls
//! at once) is not dropped: its queue takes up to [`BURST_FACTOR`] x
//! `max_pending` replies while they keep going out. Every other robot keeps
//! being served.

use parking_lot::Mutex;
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::warn_limit::{truncate_for_log, WarnLimiter};

/// One reply on its way: the send itself (blocking), run once.
pub type SendFn = Box<dyn FnOnce() + Send + 'static>;

/// Counters of the outbox.
#[derive(Debug, Default)]
pub struct OutboxCounters {
    /// Replies queued (accepted by [`Outbox::submit`]).
    pub queued: AtomicU64,
    /// Replies sent (or handed to Zenoh, which may still drop a pose put).
    pub sent: AtomicU64,
    /// Replies dropped because their robot's queue was full.
    pub dropped: AtomicU64,
    /// Sends that took longer than [`SLOW_SEND`] (a robot not reading).
    pub slow: AtomicU64,
}

impl OutboxCounters {
    /// Replies queued and not sent yet, every outbox these counters serve.
    pub fn pending(&self) -> u64 {
        let sent = self.sent.load(Ordering::Acquire);
        self.queued.load(Ordering::Acquire).saturating_sub(sent)
    }

    /// Waits (polling every 5 ms, at most `timeout`) until no reply is
    /// pending; returns whether none is.
    pub async fn wait_sent(&self, timeout: Duration) -> bool {
        let end = Instant::now() + timeout;
        while self.pending() > 0 {
            if Instant::now() >= end {
                return false;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        true
    }
}

/// A send taking longer than this counts as slow.
pub const SLOW_SEND: Duration = Duration::from_millis(100);

/// A robot whose current send has taken this long is not reading: its
/// replies past `max_pending` are dropped. (Well above a busy machine's
/// scheduling delays, so a burst to a robot that reads is never cut.)
pub const STALLED_SEND: Duration = Duration::from_millis(500);

/// How many times `max_pending` a robot's queue holds while its replies go
/// out (a burst); past it replies are dropped even so.
pub const BURST_FACTOR: usize = 256;

#[derive(Default)]
struct RobotQueue {
    queue: VecDeque<SendFn>,
    sending: bool,
    /// When the send in progress started (None between sends).
    send_started: Option<Instant>,
}

impl RobotQueue {
    /// Whether one more reply is dropped (see the module doc).
    fn full(&self, max_pending: usize) -> bool {
        let n = self.queue.len();
        let stalled = self
            .send_started
            .is_some_and(|t| t.elapsed() >= STALLED_SEND);
        (n >= max_pending && stalled) || n >= max_pending.saturating_mul(BURST_FACTOR)
    }
}

/// Per-robot reply queues; see the module doc.
pub struct Outbox {
    robots: Mutex<HashMap<(String, String), RobotQueue>>,
    max_pending: usize,
    counters: Arc<OutboxCounters>,
    warn: WarnLimiter,
    runtime: tokio::runtime::Handle,
}

impl Outbox {
    /// `max_pending`: replies a robot that is not reading may have queued
    /// (not yet sent) before new ones are dropped, counted in `counters`
    /// (one that reads may queue [`BURST_FACTOR`] times as many). Workers
    /// run on `runtime`'s blocking pool.
    pub fn new(
        max_pending: usize,
        counters: Arc<OutboxCounters>,
        runtime: tokio::runtime::Handle,
    ) -> Arc<Self> {
        Arc::new(Self {
            robots: Mutex::new(HashMap::new()),
            max_pending: max_pending.max(1),
            counters,
            warn: WarnLimiter::new(Duration::from_secs(10)),
            runtime,
        })
    }

    pub fn counters(&self) -> &OutboxCounters {
        &self.counters
    }

    /// Queues `send` for `(site, robot)`; returns false (and drops it) when
    /// the robot's queue is full (see the module doc).
    pub fn submit(self: &Arc<Self>, site: &str, robot: &str, send: SendFn) -> bool {
        let key = (site.to_string(), robot.to_string());
        let start = {
            let mut robots = self.robots.lock();
            let q = robots.entry(key.clone()).or_default();
            if q.full(self.max_pending) {
                drop(robots);
                let n = self.counters.dropped.fetch_add(1, Ordering::Relaxed) + 1;
                if let Some(suppressed) = self.warn.allow("dropped") {
                    tracing::warn!(
                        site = %truncate_for_log(site, 64),
                        robot = %truncate_for_log(robot, 64),
                        dropped_total = n,
                        suppressed,
                        "robot is not reading its replies; reply dropped"
                    );
                }
                return false;
            }
            q.queue.push_back(send);
            self.counters.queued.fetch_add(1, Ordering::AcqRel);
            !std::mem::replace(&mut q.sending, true)
        };
        if start {
            let me = self.clone();
            self.runtime.spawn_blocking(move || me.drain(key));
        }
        true
    }

    /// Sends the robot's queued replies in order until its queue is empty.
    fn drain(&self, key: (String, String)) {
        loop {
            let next = {
                let mut robots = self.robots.lock();
                let Some(q) = robots.get_mut(&key) else {
                    return;
                };
                match q.queue.pop_front() {
                    Some(s) => {
                        q.send_started = Some(Instant::now());
                        s
                    }
                    None => {
                        robots.remove(&key);
                        return;
                    }
                }
            };
            let t0 = Instant::now();
            next();
            self.counters.sent.fetch_add(1, Ordering::AcqRel);
            if t0.elapsed() >= SLOW_SEND {
                self.counters.slow.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Replies queued and not yet sent, all robots.
    #[cfg(test)]
    pub fn queued(&self) -> usize {
        self.robots.lock().values().map(|q| q.queue.len()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_stuck_robot_fills_only_its_own_queue() {
        let ob = Outbox::new(2, Arc::default(), tokio::runtime::Handle::current());
        let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
        let release_rx = Arc::new(std::sync::Mutex::new(release_rx));
        // The stuck robot's first send blocks until released.
        let r = release_rx.clone();
        assert!(ob.submit(
            "s",
            "stuck",
            Box::new(move || {
                let _ = r.lock().unwrap().recv_timeout(Duration::from_secs(10));
            })
        ));
        // Before the send counts as stuck, a burst is queued.
        assert!(ob.submit("s", "stuck", Box::new(|| {})));
        assert!(ob.submit("s", "stuck", Box::new(|| {})));
        assert!(
            ob.submit("s", "stuck", Box::new(|| {})),
            "3 > 2 queued: not yet stalled"
        );
        tokio::time::sleep(STALLED_SEND + Duration::from_millis(50)).await;
        let mut accepted = 3;
        for _ in 0..7 {
            if ob.submit("s", "stuck", Box::new(|| {})) {
                accepted += 1;
            }
        }
        assert_eq!(accepted, 3, "nothing more behind the stalled send");
        assert_eq!(ob.counters().dropped.load(Ordering::Relaxed), 7);
        // Another robot is served at once.
        let (tx, rx) = tokio::sync::oneshot::channel();
        assert!(ob.submit(
            "s",
            "good",
            Box::new(move || {
                let _ = tx.send(());
            })
        ));
        tokio::time::timeout(Duration::from_secs(5), rx)
            .await
            .expect("the good robot's reply waited for the stuck one")
            .unwrap();
        release_tx.send(()).unwrap();
        for _ in 0..100 {
            if ob.queued() == 0 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(ob.queued(), 0);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_burst_is_queued_up_to_its_cap_and_answered() {
        let ob = Outbox::new(2, Arc::default(), tokio::runtime::Handle::current());
        let sent = Arc::new(AtomicU64::new(0));
        let mut accepted = 0;
        // Far more than max_pending at once, from a robot whose sends go out.
        for _ in 0..2 * BURST_FACTOR {
            let sent = sent.clone();
            if ob.submit(
                "s",
                "bursty",
                Box::new(move || {
                    sent.fetch_add(1, Ordering::Relaxed);
                }),
            ) {
                accepted += 1;
            }
        }
        assert_eq!(
            accepted,
            2 * BURST_FACTOR,
            "a reading robot's burst is not dropped"
        );
        for _ in 0..200 {
            if sent.load(Ordering::Relaxed) == accepted as u64 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        assert_eq!(sent.load(Ordering::Relaxed), accepted as u64);
        // The cap holds even for a robot whose sends have not stalled yet.
        let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
        assert!(ob.submit(
            "s",
            "capped",
            Box::new(move || {
                let _ = release_rx.recv_timeout(Duration::from_secs(10));
            })
        ));
        let n = (0..3 * BURST_FACTOR)
            .filter(|_| ob.submit("s", "capped", Box::new(|| {})))
            .count();
        assert!(
            (2..=2 * BURST_FACTOR).contains(&n),
            "{n} queued behind one send"
        );
        release_tx.send(()).unwrap();
    }
}
