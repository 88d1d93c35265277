//! Per-robot request rate limit: a token bucket per `(site, robot)`.

use parking_lot::Mutex;
use std::collections::HashMap;
use std::time::Instant;

/// Most robots tracked at once; beyond it idle (full) buckets are forgotten.
const MAX_TRACKED: usize = 100_000;

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    last: Instant,
}

/// `rate` requests per second per robot on average, bursts of up to `burst`.
/// A rate of 0 turns the limit off.
#[derive(Debug)]
pub struct RobotRateLimiter {
    rate: f64,
    burst: f64,
    buckets: Mutex<Buckets>,
}

#[derive(Debug, Default)]
struct Buckets {
    map: HashMap<(String, String), Bucket>,
    /// When full buckets were last swept out (at most once a second, so a
    /// flood of made-up ids does not scan the map on every request).
    last_sweep: Option<Instant>,
}

impl RobotRateLimiter {
    pub fn new(rate: f64, burst: u32) -> Self {
        Self {
            rate: if rate.is_finite() { rate.max(0.0) } else { 0.0 },
            burst: f64::from(burst.max(1)),
            buckets: Mutex::new(Buckets::default()),
        }
    }

    pub fn is_enabled(&self) -> bool {
        self.rate > 0.0
    }

    /// Takes one token of the robot's bucket; false when it is empty.
    pub fn allow(&self, site: &str, robot: &str) -> bool {
        self.allow_at(site, robot, Instant::now())
    }

    fn allow_at(&self, site: &str, robot: &str, now: Instant) -> bool {
        if !self.is_enabled() {
            return true;
        }
        let mut g = self.buckets.lock();
        let key = (site.to_string(), robot.to_string());
        if g.map.len() >= MAX_TRACKED && !g.map.contains_key(&key) {
            let due = g
                .last_sweep
                .is_none_or(|t| now.duration_since(t).as_secs_f64() >= 1.0);
            if due {
                g.last_sweep = Some(now);
                let (rate, burst) = (self.rate, self.burst);
                g.map.retain(|_, k| {
                    k.tokens + now.duration_since(k.last).as_secs_f64() * rate < burst
                });
            }
            if g.map.len() >= MAX_TRACKED {
                // Memory stays bounded: a new robot waits until some
                // tracked one has been idle long enough to be forgotten.
                return false;
            }
        }
        let k = g.map.entry(key).or_insert(Bucket {
            tokens: self.burst,
            last: now,
        });
        k.tokens =
            (k.tokens + now.duration_since(k.last).as_secs_f64() * self.rate).min(self.burst);
        k.last = now;
        if k.tokens >= 1.0 {
            k.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn bursts_then_refills_per_robot() {
        let l = RobotRateLimiter::new(10.0, 5);
        let t = Instant::now();
        let n = (0..20).filter(|_| l.allow_at("s", "a", t)).count();
        assert_eq!(n, 5);
        assert!(l.allow_at("s", "b", t), "another robot has its own bucket");
        assert!(!l.allow_at("s", "a", t + Duration::from_millis(50)));
        assert!(l.allow_at("s", "a", t + Duration::from_millis(150)));
        let off = RobotRateLimiter::new(0.0, 1);
        assert!((0..100).all(|_| off.allow("s", "a")));
    }

    #[test]
    fn made_up_robot_ids_cannot_grow_the_table_past_its_bound() {
        let l = RobotRateLimiter::new(1.0, 2);
        let t = Instant::now();
        for i in 0..MAX_TRACKED {
            // Every bucket is left below full, so none can be forgotten yet.
            assert!(l.allow_at("s", &format!("r{i}"), t));
        }
        assert!(!l.allow_at("s", "one-too-many", t));
        assert_eq!(l.buckets.lock().map.len(), MAX_TRACKED);
        assert!(
            l.allow_at("s", "r0", t),
            "a tracked robot still has its bucket"
        );
        // Two seconds later the buckets are full again and are swept out.
        assert!(l.allow_at("s", "newcomer", t + Duration::from_secs(2)));
        assert!(l.buckets.lock().map.len() < 10);
    }
}
