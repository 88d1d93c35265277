//! The service's Prometheus metrics, encoded by `prometheus-client` in the
//! OpenMetrics text format from the per-site statistics at scrape time.
//! Latencies are in seconds, as Prometheus expects.
//!
//! | metric | type | labels |
//! |---|---|---|
//! | `fusionloc_requests_total` | counter | `site`, `status` (`OK`, `LOW_CONFIDENCE`, `OVERLOADED`, ...) |
//! | `fusionloc_request_latency_seconds` | histogram | `site` |
//! | `fusionloc_batches_total` | counter | `site`, `size` |
//! | `fusionloc_pending_requests` | gauge | `site` |
//! | `fusionloc_registry_versions` | gauge | `site` |
//! | `fusionloc_active_version` | gauge | `site` |
//! | `fusionloc_registry_problems` | gauge | — |
//! | `fusionloc_loaded_models` | gauge | — (site models in memory now) |
//! | `fusionloc_loaded_model_bytes` | gauge | — (their parameter bytes) |
//! | `fusionloc_model_evictions` | counter | — (models unloaded to stay within the budget) |
//! | `fusionloc_cold_start_seconds` | histogram | — (loading a site's model from the registry on demand) |
//! | `fusionloc_replies` | counter | `outcome` (`sent`, `dropped`: the robot's reply queue was full, `slow`: a send took over 100 ms) |
//! | `fusionloc_transport_events` | counter | `transport` (`ros2`), `event` (`image`, `stale_pair`, `wrong_type_hash`, ... docs/ROS2.md) |

use super::outbox::OutboxCounters;
use super::service::UNROUTED;
use super::stats::SiteStatsSnapshot;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, NoLabelSet};
use prometheus_client::metrics::MetricType;

/// The content type of [`render_with_loading`]'s output.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// What the registry holds for one site.
#[derive(Debug, Clone)]
pub struct RegistrySite {
    pub site: String,
    pub versions: usize,
    pub active_version: Option<u64>,
}

#[derive(Debug)]
struct Scrape {
    stats: Vec<SiteStatsSnapshot>,
    registry: Vec<RegistrySite>,
    problems: usize,
    /// Replies sent, dropped, slow.
    replies: [u64; 3],
    /// (transport, event, count).
    events: Vec<(String, String, u64)>,
}

/// Upper-case status name as the metrics and the admin API report it.
pub fn status_label(code: &str) -> String {
    code.to_ascii_uppercase()
}

impl Collector for Scrape {
    fn encode(&self, mut enc: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let served = || self.stats.iter().filter(|s| s.site != UNROUTED);
        {
            let mut m = enc.encode_descriptor(
                "fusionloc_requests",
                "Replies sent, by site and status.",
                None,
                MetricType::Counter,
            )?;
            for s in &self.stats {
                let ok = [("site", s.site.clone()), ("status", "OK".to_string())];
                m.encode_family(&ok)?
                    .encode_counter::<NoLabelSet, _, u64>(&s.ok, None)?;
                let low = [
                    ("site", s.site.clone()),
                    ("status", "LOW_CONFIDENCE".to_string()),
                ];
                m.encode_family(&low)?
                    .encode_counter::<NoLabelSet, _, u64>(&s.low_confidence, None)?;
                for (code, n) in &s.errors {
                    let l = [("site", s.site.clone()), ("status", status_label(code))];
                    m.encode_family(&l)?
                        .encode_counter::<NoLabelSet, _, u64>(n, None)?;
                }
            }
        }
        {
            let mut m = enc.encode_descriptor(
                "fusionloc_request_latency_seconds",
                "Server-side receipt-to-reply latency.",
                None,
                MetricType::Histogram,
            )?;
            for s in served() {
                // Per-bucket counts (the encoder accumulates them); the
                // encoder's +Inf bucket is the one bounded by f64::MAX.
                let buckets: Vec<(f64, u64)> = s
                    .latency_ms
                    .iter()
                    .map(|&(ub_ms, c)| {
                        let ub = if ub_ms.is_finite() {
                            ub_ms / 1e3
                        } else {
                            f64::MAX
                        };
                        (ub, c)
                    })
                    .collect();
                let sum = s.latency_mean_ms * s.requests as f64 / 1e3;
                let l = [("site", s.site.clone())];
                m.encode_family(&l)?
                    .encode_histogram::<NoLabelSet>(sum, s.requests, &buckets, None)?;
            }
        }
        {
            let mut m = enc.encode_descriptor(
                "fusionloc_batches",
                "Forward passes, by site and batch size.",
                None,
                MetricType::Counter,
            )?;
            for s in &self.stats {
                for (size, n) in &s.batch_sizes {
                    let l = [("site", s.site.clone()), ("size", size.to_string())];
                    m.encode_family(&l)?
                        .encode_counter::<NoLabelSet, _, u64>(n, None)?;
                }
            }
        }
        {
            let mut m = enc.encode_descriptor(
                "fusionloc_pending_requests",
                "Requests admitted and not yet answered.",
                None,
                MetricType::Gauge,
            )?;
            for s in served() {
                let l = [("site", s.site.clone())];
                m.encode_family(&l)?.encode_gauge(&(s.pending as i64))?;
            }
        }
        {
            let mut m = enc.encode_descriptor(
                "fusionloc_registry_versions",
                "Model versions stored per site.",
                None,
                MetricType::Gauge,
            )?;
            for r in &self.registry {
                let l = [("site", r.site.clone())];
                m.encode_family(&l)?.encode_gauge(&(r.versions as i64))?;
            }
        }
        {
            let mut m = enc.encode_descriptor(
                "fusionloc_active_version",
                "Active model version per site.",
                None,
                MetricType::Gauge,
            )?;
            for r in &self.registry {
                if let Some(v) = r.active_version {
                    let l = [("site", r.site.clone())];
                    m.encode_family(&l)?
                        .encode_gauge(&(i64::try_from(v).unwrap_or(i64::MAX)))?;
                }
            }
        }
        {
            let mut m = enc.encode_descriptor(
                "fusionloc_registry_problems",
                "Registry problems found at start-up.",
                None,
                MetricType::Gauge,
            )?;
            m.encode_gauge(&(self.problems as i64))?;
        }
        let mut m = enc.encode_descriptor(
            "fusionloc_replies",
            "Replies to robots by outcome: sent, dropped (the robot's reply queue was full: it does not read), slow (a send took over 100 ms).",
            None,
            MetricType::Counter,
        )?;
        for (outcome, n) in ["sent", "dropped", "slow"].iter().zip(&self.replies) {
            let l = [("outcome", outcome.to_string())];
            m.encode_family(&l)?
                .encode_counter::<NoLabelSet, _, u64>(n, None)?;
        }
        let mut m = enc.encode_descriptor(
            "fusionloc_transport_events",
            "Transport-level outcomes that are not requests of their own (ROS 2: messages received, malformed, of a wrong type or hash, pairs missing, too far apart or stale, poses published), by transport and event.",
            None,
            MetricType::Counter,
        )?;
        for (transport, event, n) in &self.events {
            let l = [("transport", transport.clone()), ("event", event.clone())];
            m.encode_family(&l)?
                .encode_counter::<NoLabelSet, _, u64>(n, None)?;
        }
        Ok(())
    }
}

/// Upper bounds of the cold-start histogram, seconds.
pub const COLD_START_BUCKETS_S: [f64; 10] =
    [0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

/// What the model manager's lazy loading reports.
#[derive(Debug, Clone, Default)]
pub struct LoadingMetrics {
    pub loaded_models: usize,
    pub loaded_bytes: u64,
    pub evictions: u64,
    /// Per bucket of [`COLD_START_BUCKETS_S`] plus one for +Inf: loads that
    /// took at most that long (not cumulative).
    pub cold_start_counts: Vec<u64>,
    pub cold_start_sum_s: f64,
}

impl Collector for LoadingMetrics {
    fn encode(&self, mut enc: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        enc.encode_descriptor(
            "fusionloc_loaded_models",
            "Site models in memory.",
            None,
            MetricType::Gauge,
        )?
        .encode_gauge(&(self.loaded_models as i64))?;
        enc.encode_descriptor(
            "fusionloc_loaded_model_bytes",
            "Parameter bytes of the site models in memory.",
            None,
            MetricType::Gauge,
        )?
        .encode_gauge(&(i64::try_from(self.loaded_bytes).unwrap_or(i64::MAX)))?;
        enc.encode_descriptor(
            "fusionloc_model_evictions",
            "Site models unloaded to stay within the model budget.",
            None,
            MetricType::Counter,
        )?
        .encode_counter::<NoLabelSet, _, u64>(&self.evictions, None)?;
        let buckets: Vec<(f64, u64)> = COLD_START_BUCKETS_S
            .iter()
            .copied()
            .chain(std::iter::once(f64::MAX))
            .zip(
                self.cold_start_counts
                    .iter()
                    .copied()
                    .chain(std::iter::repeat(0)),
            )
            .collect();
        let count = self.cold_start_counts.iter().sum();
        enc.encode_descriptor(
            "fusionloc_cold_start_seconds",
            "Time to load a site's model from the registry on demand (lazy loading).",
            None,
            MetricType::Histogram,
        )?
        .encode_histogram::<NoLabelSet>(self.cold_start_sum_s, count, &buckets, None)?;
        Ok(())
    }
}

/// Every metric of the service, its registry and (when given) its lazy
/// loading, OpenMetrics text.
pub fn render_with_loading(
    stats: &[SiteStatsSnapshot],
    registry: &[RegistrySite],
    problems: usize,
    replies: &OutboxCounters,
    events: &[(String, String, u64)],
    loading: Option<LoadingMetrics>,
) -> String {
    use std::sync::atomic::Ordering::Relaxed;
    let mut reg = prometheus_client::registry::Registry::default();
    if let Some(l) = loading {
        reg.register_collector(Box::new(l));
    }
    reg.register_collector(Box::new(Scrape {
        stats: stats.to_vec(),
        registry: registry.to_vec(),
        problems,
        replies: [
            replies.sent.load(Relaxed),
            replies.dropped.load(Relaxed),
            replies.slow.load(Relaxed),
        ],
        events: events.to_vec(),
    }));
    let mut out = String::new();
    if let Err(e) = prometheus_client::encoding::text::encode(&mut out, &reg) {
        tracing::error!(error = %e, "cannot encode metrics");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::backend::ModelVersion;
    use crate::serve::stats::SiteStats;
    use crate::serve::ReplyStatus as Status;
    use std::time::Duration;

    #[test]
    fn renders_counters_histograms_in_seconds_and_gauges() {
        let live = SiteStats::default();
        live.record_reply(Status::Ok, Duration::from_millis(3));
        live.record_reply(Status::Overloaded, Duration::from_millis(1));
        live.record_batch(2, Duration::from_millis(5));
        let snap = live.snapshot("cafe", Some(ModelVersion::Stored(7)), 1);
        let reg = [RegistrySite {
            site: "cafe".into(),
            versions: 2,
            active_version: Some(7),
        }];
        let replies = OutboxCounters::default();
        replies
            .dropped
            .fetch_add(3, std::sync::atomic::Ordering::Relaxed);
        let events = vec![("ros2".to_string(), "stale_pair".to_string(), 3)];
        let loading = LoadingMetrics {
            loaded_models: 2,
            loaded_bytes: 800,
            evictions: 1,
            cold_start_counts: vec![0, 0, 0, 1],
            cold_start_sum_s: 0.07,
        };
        let m = render_with_loading(&[snap], &reg, 0, &replies, &events, Some(loading));
        assert!(m.contains("fusionloc_loaded_models 2"), "{m}");
        assert!(m.contains("fusionloc_model_evictions_total 1"), "{m}");
        assert!(
            m.contains("fusionloc_cold_start_seconds_bucket{le=\"0.05\"} 0"),
            "{m}"
        );
        assert!(
            m.contains("fusionloc_cold_start_seconds_bucket{le=\"0.1\"} 1"),
            "{m}"
        );
        assert!(m.contains("fusionloc_cold_start_seconds_count 1"), "{m}");
        for line in [
            "# TYPE fusionloc_requests counter",
            "fusionloc_requests_total{site=\"cafe\",status=\"OK\"} 1",
            "fusionloc_requests_total{site=\"cafe\",status=\"OVERLOADED\"} 1",
            "# TYPE fusionloc_request_latency_seconds histogram",
            "fusionloc_request_latency_seconds_bucket{le=\"0.001\",site=\"cafe\"} 1",
            "fusionloc_request_latency_seconds_bucket{le=\"0.005\",site=\"cafe\"} 2",
            "fusionloc_request_latency_seconds_bucket{le=\"+Inf\",site=\"cafe\"} 2",
            "fusionloc_request_latency_seconds_count{site=\"cafe\"} 2",
            "fusionloc_batches_total{site=\"cafe\",size=\"2\"} 1",
            "fusionloc_pending_requests{site=\"cafe\"} 1",
            "fusionloc_registry_versions{site=\"cafe\"} 2",
            "fusionloc_active_version{site=\"cafe\"} 7",
            "fusionloc_registry_problems 0",
            "fusionloc_replies_total{outcome=\"dropped\"} 3",
            "fusionloc_transport_events_total{transport=\"ros2\",event=\"stale_pair\"} 3",
            "# EOF",
        ] {
            assert!(m.lines().any(|l| l == line), "{line:?} missing from\n{m}");
        }
    }
}
