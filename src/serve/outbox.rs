//! Sending replies without letting one robot hold up the others.
//!
//! A Zenoh send can block: a put or a query reply waits for room in the
//! transport's queue, and a robot that subscribes to its pose key but does
//! not read (a stuck callback) fills that queue. So replies never go out on
//! the async runtime: each robot has a small queue drained by one blocking
//! worker at a time (a stuck robot ties up at most that one worker), pose
//! puts use `CongestionControl::Drop`, and a reply that finds its robot's
//! queue full is dropped and counted. Every other robot keeps being served.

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
    /// Replies sent (or handed to Zenoh, which may still drop a pose put).
    pub sent: AtomicU64,
    /// Replies dropped because their robot's queue was full.
    pub dropped: AtomicU64,
    /// Sends that took longer than [`SLOW_SEND`] (a robot not reading).
    pub slow: AtomicU64,
}

/// A send taking longer than this counts as slow.
pub const SLOW_SEND: Duration = Duration::from_millis(100);

#[derive(Default)]
struct RobotQueue {
    queue: VecDeque<SendFn>,
    sending: bool,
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
    /// `max_pending`: replies a robot may have queued (not yet sent) before
    /// new ones are dropped; counted in `counters`. Workers run on
    /// `runtime`'s blocking pool.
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
    /// the robot already has `max_pending` replies waiting.
    pub fn submit(self: &Arc<Self>, site: &str, robot: &str, send: SendFn) -> bool {
        let key = (site.to_string(), robot.to_string());
        let start = {
            let mut robots = self.robots.lock();
            let q = robots.entry(key.clone()).or_default();
            if q.queue.len() >= self.max_pending {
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
                    Some(s) => s,
                    None => {
                        robots.remove(&key);
                        return;
                    }
                }
            };
            let t0 = Instant::now();
            next();
            self.counters.sent.fetch_add(1, Ordering::Relaxed);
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
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut accepted = 0;
        for _ in 0..10 {
            if ob.submit("s", "stuck", Box::new(|| {})) {
                accepted += 1;
            }
        }
        assert_eq!(accepted, 2, "queue of 2 behind the blocked send");
        assert_eq!(ob.counters().dropped.load(Ordering::Relaxed), 8);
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
}
