//! Rate-limited warnings: a flood of the same bad input must not flood the log.

use parking_lot::Mutex;
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// At most one warning per kind per `every`; the next one allowed reports
/// how many were suppressed in between.
#[derive(Debug)]
pub struct WarnLimiter {
    every: Duration,
    kinds: Mutex<HashMap<&'static str, (Instant, u64)>>,
}

impl WarnLimiter {
    pub fn new(every: Duration) -> Self {
        Self {
            every,
            kinds: Mutex::new(HashMap::new()),
        }
    }

    /// `Some(suppressed)` when a warning of `kind` may be logged now.
    pub fn allow(&self, kind: &'static str) -> Option<u64> {
        let now = Instant::now();
        let mut k = self.kinds.lock();
        match k.get_mut(kind) {
            Some((last, n)) if now.duration_since(*last) < self.every => {
                *n += 1;
                None
            }
            Some((last, n)) => {
                let s = *n;
                *last = now;
                *n = 0;
                Some(s)
            }
            None => {
                k.insert(kind, (now, 0));
                Some(0)
            }
        }
    }
}

/// At most `max` characters of untrusted text for a log line, with the full
/// length when cut (a 10 KB key is logged as its first 64 characters).
pub fn truncate_for_log(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        return s.to_string();
    }
    let head: String = s.chars().take(max).collect();
    format!("{head}... ({} bytes)", s.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_and_truncates() {
        let w = WarnLimiter::new(Duration::from_secs(3600));
        assert_eq!(w.allow("a"), Some(0));
        assert_eq!(w.allow("a"), None);
        assert_eq!(w.allow("a"), None);
        assert_eq!(w.allow("b"), Some(0));
        let w = WarnLimiter::new(Duration::ZERO);
        assert_eq!(w.allow("a"), Some(0));
        assert_eq!(w.allow("a"), Some(0));
        let long = "x".repeat(10_000);
        let t = truncate_for_log(&long, 64);
        assert!(t.len() < 100 && t.ends_with("(10000 bytes)"), "{t}");
        assert_eq!(truncate_for_log("short", 64), "short");
    }
}
