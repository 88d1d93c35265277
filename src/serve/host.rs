//! The running service as the admin API's [`ModelHost`]: installs validated
//! model versions into site slots (hot swap), and exposes per-site stats and
//! Prometheus metrics.

use super::admin::{Bucket, ModelHost, SiteStats};
use super::backend::{ActiveModel, ModelLoader};
use super::config::BatchConfig;
use super::endpoint::Server;
use super::service::{Service, UNROUTED};
use super::stats::SiteStatsSnapshot;
use std::fmt::Write as _;
use std::sync::{Arc, OnceLock};

/// Connects the admin API to a [`Service`].
pub struct ServiceHost {
    service: Arc<Service>,
    loader: Arc<dyn ModelLoader>,
    batching_for: Box<dyn Fn(&str) -> BatchConfig + Send + Sync>,
    /// Set once the Zenoh server runs, so that sites first installed later
    /// get their key declarations (with `only_own_sites`).
    server: OnceLock<(Arc<Server>, tokio::runtime::Handle)>,
}

impl ServiceHost {
    pub fn new(
        service: Arc<Service>,
        loader: Arc<dyn ModelLoader>,
        batching_for: Box<dyn Fn(&str) -> BatchConfig + Send + Sync>,
    ) -> Self {
        Self {
            service,
            loader,
            batching_for,
            server: OnceLock::new(),
        }
    }

    /// Call once the server is started (sites known then are declared by
    /// the server itself).
    pub fn attach_server(&self, server: Arc<Server>, runtime: tokio::runtime::Handle) {
        let _ = self.server.set((server, runtime));
    }

    pub fn service(&self) -> &Arc<Service> {
        &self.service
    }
}

/// Upper-case status name as the admin API reports it (`OVERLOADED`).
fn upper(code: &str) -> String {
    code.to_ascii_uppercase()
}

/// The admin API's view of a site snapshot: cumulative latency buckets.
pub fn admin_stats(s: &SiteStatsSnapshot) -> SiteStats {
    let mut acc = 0;
    let latency_ms = s
        .latency_ms
        .iter()
        .map(|&(ub, c)| {
            acc += c;
            Bucket {
                le: ub.is_finite().then_some(ub),
                count: acc,
            }
        })
        .collect();
    SiteStats {
        requests: s.requests,
        ok: s.ok,
        errors: s.errors.iter().map(|(k, v)| (upper(k), *v)).collect(),
        latency_ms,
        batch_sizes: s.batch_sizes.clone(),
        loaded_version: s.active_version.as_deref().and_then(|v| v.parse().ok()),
    }
}

impl ServiceHost {
    /// The service's site `site`, added (and its keys declared) if new.
    fn ensure_site(&self, site: &str) -> Result<Arc<super::Site>, String> {
        let existed = self.service.site(site).is_some();
        let s = self
            .service
            .add_site(site, Some((self.batching_for)(site)))
            .map_err(|e| e.to_string())?;
        if !existed {
            if let Some((server, rt)) = self.server.get() {
                let (server, site) = (server.clone(), site.to_string());
                rt.spawn(async move {
                    if let Err(e) = server.serve_site(&site).await {
                        tracing::error!(site = %site, error = %e, "cannot declare the new site's keys");
                    }
                });
            }
        }
        Ok(s)
    }
}

impl ModelHost for ServiceHost {
    fn install(&self, site: &str, version: u64, bytes: &[u8]) -> Result<(), String> {
        let name = version.to_string();
        let backend = self
            .loader
            .load(site, &name, bytes)
            .map_err(|e| e.to_string())?;
        self.ensure_site(site)?
            .activate(ActiveModel::new(name, backend));
        Ok(())
    }

    fn add_site(&self, site: &str) -> Result<(), String> {
        self.ensure_site(site).map(|_| ())
    }

    fn loaded_version(&self, site: &str) -> Option<u64> {
        self.service
            .site(site)?
            .active_model()
            .and_then(|m| m.version.parse().ok())
    }

    fn site_stats(&self, site: &str) -> Option<SiteStats> {
        Some(admin_stats(&self.service.site(site)?.stats()))
    }

    fn metrics(&self) -> String {
        let mut out = prometheus_text(&self.service.stats());
        if let Some((server, _)) = self.server.get() {
            use std::sync::atomic::Ordering::Relaxed;
            let c = server.reply_counters();
            let _ = writeln!(
                out,
                "# HELP fusionloc_replies_total Replies to robots by outcome: sent, dropped (the robot's reply queue was full: it does not read), slow (a send took over 100 ms)."
            );
            let _ = writeln!(out, "# TYPE fusionloc_replies_total counter");
            for (k, v) in [
                ("sent", &c.sent),
                ("dropped", &c.dropped),
                ("slow", &c.slow),
            ] {
                let _ = writeln!(
                    out,
                    "fusionloc_replies_total{{outcome=\"{k}\"}} {}",
                    v.load(Relaxed)
                );
            }
        }
        out
    }
}

/// Service metrics in the Prometheus text exposition format.
pub fn prometheus_text(stats: &[SiteStatsSnapshot]) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "# HELP fusionloc_requests_total Replies sent, by site and status."
    );
    let _ = writeln!(o, "# TYPE fusionloc_requests_total counter");
    for s in stats {
        let _ = writeln!(
            o,
            "fusionloc_requests_total{{site=\"{}\",status=\"OK\"}} {}",
            s.site, s.ok
        );
        for (code, n) in &s.errors {
            let _ = writeln!(
                o,
                "fusionloc_requests_total{{site=\"{}\",status=\"{}\"}} {n}",
                s.site,
                upper(code)
            );
        }
    }
    let _ = writeln!(
        o,
        "# HELP fusionloc_request_latency_ms Server-side receipt-to-reply latency, milliseconds."
    );
    let _ = writeln!(o, "# TYPE fusionloc_request_latency_ms histogram");
    for s in stats.iter().filter(|s| s.site != UNROUTED) {
        let mut acc = 0;
        for &(ub, c) in &s.latency_ms {
            acc += c;
            let le = if ub.is_finite() {
                format!("{ub}")
            } else {
                "+Inf".into()
            };
            let _ = writeln!(
                o,
                "fusionloc_request_latency_ms_bucket{{site=\"{}\",le=\"{le}\"}} {acc}",
                s.site
            );
        }
        let _ = writeln!(
            o,
            "fusionloc_request_latency_ms_sum{{site=\"{}\"}} {}",
            s.site,
            s.latency_mean_ms * s.requests as f64
        );
        let _ = writeln!(
            o,
            "fusionloc_request_latency_ms_count{{site=\"{}\"}} {}",
            s.site, s.requests
        );
    }
    let _ = writeln!(
        o,
        "# HELP fusionloc_batches_total Forward passes, by site and batch size."
    );
    let _ = writeln!(o, "# TYPE fusionloc_batches_total counter");
    for s in stats {
        for (size, n) in &s.batch_sizes {
            let _ = writeln!(
                o,
                "fusionloc_batches_total{{site=\"{}\",size=\"{size}\"}} {n}",
                s.site
            );
        }
    }
    let _ = writeln!(
        o,
        "# HELP fusionloc_pending_requests Requests admitted and not yet answered."
    );
    let _ = writeln!(o, "# TYPE fusionloc_pending_requests gauge");
    for s in stats.iter().filter(|s| s.site != UNROUTED) {
        let _ = writeln!(
            o,
            "fusionloc_pending_requests{{site=\"{}\"}} {}",
            s.site, s.pending
        );
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::Status;
    use crate::serve::stats::SiteStats as Live;
    use std::time::Duration;

    #[test]
    fn admin_view_and_metrics() {
        let live = Live::default();
        live.record_reply(Status::Ok, Duration::from_millis(3));
        live.record_reply(Status::Overloaded, Duration::from_millis(1));
        live.record_batch(2, Duration::from_millis(5));
        let snap = live.snapshot("cafe", Some("7".into()), 1);
        let a = admin_stats(&snap);
        assert_eq!(a.loaded_version, Some(7));
        assert_eq!(a.errors.get("OVERLOADED"), Some(&1));
        assert_eq!(a.latency_ms[0].count, 1);
        assert_eq!(a.latency_ms.last().unwrap().count, 2);
        assert_eq!(a.latency_ms.last().unwrap().le, None);
        let m = prometheus_text(&[snap]);
        assert!(m.contains("fusionloc_requests_total{site=\"cafe\",status=\"OVERLOADED\"} 1"));
        assert!(m.contains("fusionloc_request_latency_ms_bucket{site=\"cafe\",le=\"+Inf\"} 2"));
        assert!(m.contains("fusionloc_batches_total{site=\"cafe\",size=\"2\"} 1"));
    }
}
