//! Per-site counters and histograms, kept where the admin API can read them.

use super::backend::ModelVersion;
use super::request::ReplyStatus as Status;
use parking_lot::Mutex;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Duration;

/// Upper bounds (inclusive) of the latency histogram buckets, milliseconds;
/// one more bucket counts everything slower.
pub const LATENCY_BUCKETS_MS: [f64; 14] = [
    1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0, 30000.0,
];

#[derive(Debug, Default)]
struct Inner {
    requests: u64,
    ok: u64,
    low_confidence: u64,
    errors: BTreeMap<&'static str, u64>,
    /// `LATENCY_BUCKETS_MS.len() + 1` counts (last: slower than every bound).
    latency: Vec<u64>,
    latency_sum_ms: f64,
    batches: u64,
    /// batch size -> number of batches of that size.
    batch_sizes: BTreeMap<usize, u64>,
    inference_sum_ms: f64,
}

/// Live statistics of one site. Cheap to update from any thread.
#[derive(Debug, Default)]
pub struct SiteStats {
    inner: Mutex<Inner>,
}

/// A copy of a site's statistics at one moment (what the admin API serves).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SiteStatsSnapshot {
    pub site: String,
    pub active_version: Option<ModelVersion>,
    /// Requests answered (every reply counts once, success or error).
    pub requests: u64,
    pub ok: u64,
    /// Poses answered with LOW_CONFIDENCE (above the site's
    /// `reject_above_percentile`); not counted in `ok` nor in `errors`.
    pub low_confidence: u64,
    /// Error replies by status code name (`overloaded`, `invalid_scan`, ...).
    pub errors: BTreeMap<String, u64>,
    /// End-to-end server latency (receipt to reply) of answered requests:
    /// `(upper bound ms, count)`; the last bound is `f64::INFINITY`.
    pub latency_ms: Vec<(f64, u64)>,
    pub latency_mean_ms: f64,
    pub batches: u64,
    /// `batch size -> number of forward passes of that size`.
    pub batch_sizes: BTreeMap<usize, u64>,
    pub inference_mean_ms: f64,
    /// Requests admitted and not yet answered (preprocessing or queued).
    pub pending: usize,
}

impl SiteStats {
    /// Counts one reply with its status and end-to-end server latency.
    pub fn record_reply(&self, status: Status, latency: Duration) {
        let ms = latency.as_secs_f64() * 1e3;
        let mut g = self.inner.lock();
        if g.latency.is_empty() {
            g.latency = vec![0; LATENCY_BUCKETS_MS.len() + 1];
        }
        g.requests += 1;
        if status == Status::Ok {
            g.ok += 1;
        } else if status == Status::LowConfidence {
            g.low_confidence += 1;
        } else {
            *g.errors.entry(status.code_name()).or_default() += 1;
        }
        let b = LATENCY_BUCKETS_MS
            .iter()
            .position(|&ub| ms <= ub)
            .unwrap_or(LATENCY_BUCKETS_MS.len());
        g.latency[b] += 1;
        g.latency_sum_ms += ms;
    }

    /// Counts one forward pass of `size` samples.
    pub fn record_batch(&self, size: usize, inference: Duration) {
        let mut g = self.inner.lock();
        g.batches += 1;
        *g.batch_sizes.entry(size).or_default() += 1;
        g.inference_sum_ms += inference.as_secs_f64() * 1e3;
    }

    pub fn snapshot(
        &self,
        site: &str,
        active_version: Option<ModelVersion>,
        pending: usize,
    ) -> SiteStatsSnapshot {
        let g = self.inner.lock();
        let mut latency_ms: Vec<(f64, u64)> = LATENCY_BUCKETS_MS
            .iter()
            .copied()
            .chain(std::iter::once(f64::INFINITY))
            .map(|ub| (ub, 0))
            .collect();
        for (slot, &c) in latency_ms.iter_mut().zip(g.latency.iter()) {
            slot.1 = c;
        }
        SiteStatsSnapshot {
            site: site.to_string(),
            active_version,
            requests: g.requests,
            ok: g.ok,
            low_confidence: g.low_confidence,
            errors: g.errors.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            latency_ms,
            latency_mean_ms: if g.requests > 0 {
                g.latency_sum_ms / g.requests as f64
            } else {
                0.0
            },
            batches: g.batches,
            batch_sizes: g.batch_sizes.clone(),
            inference_mean_ms: if g.batches > 0 {
                g.inference_sum_ms / g.batches as f64
            } else {
                0.0
            },
            pending,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_buckets() {
        let s = SiteStats::default();
        s.record_reply(Status::Ok, Duration::from_micros(1500));
        s.record_reply(Status::Overloaded, Duration::from_secs(100));
        s.record_batch(3, Duration::from_millis(4));
        s.record_batch(3, Duration::from_millis(6));
        let snap = s.snapshot("a", Some(ModelVersion::Stored(1)), 0);
        assert_eq!(snap.requests, 2);
        assert_eq!(snap.ok, 1);
        assert_eq!(snap.errors.get("overloaded"), Some(&1));
        assert_eq!(snap.latency_ms[1], (2.0, 1));
        assert_eq!(snap.latency_ms.last().unwrap().1, 1);
        assert_eq!(snap.batch_sizes.get(&3), Some(&2));
        assert!((snap.inference_mean_ms - 5.0).abs() < 1e-9);
    }
}
