//! Loading a site's model from the store on demand (lazy loading, cold
//! starts) within the model budget, and evicting idle sites to stay in it.

use super::port::ModelsError;
use super::ModelManager;
use crate::serve::backend::{ActiveModel, ModelVersion};
use crate::serve::config::LoadPolicy;
use crate::serve::metrics;
use crate::serve::service::{ColdStart, ColdStartError};
use crate::serve::site::Site;
use futures_util::future::{BoxFuture, FutureExt, Shared};
use std::collections::BTreeMap;
use std::sync::{Arc, Weak};
use std::time::{Duration, Instant};

/// What [`ModelManager::ensure_loaded`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOutcome {
    /// The version the site serves now.
    pub version: ModelVersion,
    /// How long loading it took; `None`: it was loaded already.
    pub cold_start: Option<Duration>,
}

/// The manager's lazy-loading counters ([`ModelManager::loaded_stats`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoadedStats {
    /// Registry models in memory now (file-served ones not counted).
    pub loaded_models: usize,
    /// Their parameter bytes.
    pub loaded_bytes: u64,
    /// The most models and bytes in memory at once since start-up
    /// (reservations for loads in progress included).
    pub peak_loaded_models: usize,
    pub peak_loaded_bytes: u64,
    /// Models unloaded to make room.
    pub evictions: u64,
    /// Loads on demand (cold starts) and their total time.
    pub cold_starts: u64,
    pub cold_start_total: Duration,
}

/// Which registry models are in memory (or being loaded), and counters.
#[derive(Debug, Default)]
pub(super) struct Budget {
    /// Site -> parameter bytes (for a load in progress: its file size).
    pub(super) resident: BTreeMap<String, u64>,
    pub(super) peak_count: usize,
    pub(super) peak_bytes: u64,
    pub(super) evictions: u64,
    pub(super) cold_counts: Vec<u64>,
    pub(super) cold_sum: Duration,
}

impl Budget {
    pub(super) fn totals(&self, except: &str) -> (usize, u64) {
        self.resident
            .iter()
            .filter(|(s, _)| s.as_str() != except)
            .fold((0, 0), |(n, b), (_, x)| (n + 1, b + x))
    }

    pub(super) fn set(&mut self, site: &str, bytes: u64) {
        self.resident.insert(site.to_string(), bytes);
        let (n, b) = self.totals("");
        self.peak_count = self.peak_count.max(n);
        self.peak_bytes = self.peak_bytes.max(b);
    }
}

pub(super) type ColdLoad = Shared<BoxFuture<'static, Result<Duration, ColdStartError>>>;

/// A failed load is not retried for this long (unless the site changes).
pub(super) const FAILED_LOAD_BACKOFF: Duration = Duration::from_secs(10);

impl ModelManager {
    /// Sets when models are loaded and how many stay in memory (default:
    /// eager, no limit). Set it before [`ModelManager::load_active`]; a
    /// smaller budget takes effect at the next load. With lazy loading or
    /// a limit, also [`ModelManager::attach`] the manager: without it a
    /// site not loaded (or evicted) answers NO_ACTIVE_MODEL.
    pub fn set_load_policy(&self, policy: LoadPolicy) {
        *self.policy.write() = policy;
    }

    pub fn load_policy(&self) -> LoadPolicy {
        self.policy.read().clone()
    }

    /// Connects the service's cold starts to this manager: from now on a
    /// request that finds its site's slot empty (lazy mode, or a site
    /// evicted to stay within the budget) waits for
    /// [`ModelManager::ensure_loaded`]. Without it an empty slot is
    /// NO_ACTIVE_MODEL. The service holds the manager weakly.
    pub fn attach(self: &Arc<Self>) {
        let _ = self.self_ref.set(Arc::downgrade(self));
        let weak: Weak<dyn ColdStart> = Arc::downgrade(self) as Weak<dyn ColdStart>;
        self.service.set_cold_start(weak);
    }

    /// Makes `site` serve its active version, loading it from the registry
    /// if its slot is empty: re-reads the site from the store first (so a
    /// version another server activated is the one loaded), adds the site to
    /// the service if the store has it and the service does not, makes room
    /// within the budget (evicting least recently used idle sites, waiting
    /// up to `evict_wait_ms` for one to become idle), loads and installs.
    /// Returns at once when the slot holds a model. Calls for one site run
    /// one at a time; the second finds the model loaded. Blocking (store
    /// I/O, parsing and a test forward pass): call it off the async runtime.
    pub fn ensure_loaded(&self, site: &str) -> Result<LoadOutcome, ModelsError> {
        let lock = self
            .site_locks
            .lock()
            .entry(site.to_string())
            .or_default()
            .clone();
        let _g = lock.lock();
        if let Some(m) = self.service.site(site).and_then(|s| s.active_model()) {
            return Ok(LoadOutcome {
                version: m.version.clone(),
                cold_start: None,
            });
        }
        super::port::check_site_id(site)?;
        if let Err(e) = self.registry.lock().refresh_site(site) {
            tracing::warn!(site, error = %e, "cannot re-read the site from the registry; using what is known");
        }
        let reader = {
            let reg = self.registry.lock();
            let Some(meta) = reg.active(site) else {
                if reg.sites().iter().any(|s| s == site) || self.service.site(site).is_some() {
                    return Err(ModelsError::NoActiveVersion(site.to_string()));
                }
                return Err(ModelsError::UnknownSite(site.to_string()));
            };
            reg.model_reader(site, meta.version)?
        };
        let version = reader.meta().version;
        if let Some((v, at)) = self.failed_loads.lock().get(site) {
            if *v == version && at.elapsed() < FAILED_LOAD_BACKOFF {
                return Err(ModelsError::NoActiveVersion(format!(
                    "{site} (version {version} failed to load {} s ago)",
                    at.elapsed().as_secs()
                )));
            }
        }
        let s = self.add_site(site)?;
        let t0 = Instant::now();
        let estimate = reader.meta().size;
        self.reserve(site, estimate, t0 + self.load_policy().evict_wait())?;
        let loaded = reader.read().map_err(ModelsError::from).and_then(|bytes| {
            self.loader
                .load_for_site(site, &bytes)
                .map_err(|source| ModelsError::Load {
                    version: ModelVersion::Stored(version),
                    source,
                })
        });
        let loaded = match loaded {
            Ok(l) => l,
            Err(e) => {
                self.release_if_unloaded(&s);
                self.failed_loads
                    .lock()
                    .insert(site.to_string(), (version, Instant::now()));
                tracing::error!(site, version, error = %e, "cannot load the site's active model");
                return Err(e);
            }
        };
        self.failed_loads.lock().remove(site);
        let bytes = loaded.backend.parameter_bytes().unwrap_or(estimate);
        let model = ActiveModel::new(ModelVersion::Stored(version), loaded.backend);
        if !s.fill_if_empty(model) {
            // An activation filled the slot meanwhile: its model stays.
            tracing::debug!(site, "slot filled while loading; keeping the newer model");
        }
        let took = t0.elapsed();
        {
            let mut b = self.budget.lock();
            b.set(site, bytes);
            let i = metrics::COLD_START_BUCKETS_S
                .iter()
                .position(|&ub| took.as_secs_f64() <= ub)
                .unwrap_or(metrics::COLD_START_BUCKETS_S.len());
            if b.cold_counts.len() <= metrics::COLD_START_BUCKETS_S.len() {
                b.cold_counts
                    .resize(metrics::COLD_START_BUCKETS_S.len() + 1, 0);
            }
            b.cold_counts[i] += 1;
            b.cold_sum += took;
        }
        self.trim_to_budget(site);
        tracing::info!(
            site,
            version,
            bytes,
            ms = took.as_millis() as u64,
            "cold start: model loaded"
        );
        Ok(LoadOutcome {
            version: s
                .active_model()
                .map_or(ModelVersion::Stored(version), |m| m.version.clone()),
            cold_start: Some(took),
        })
    }

    /// Unloads `site`'s model if no request of the site is in flight (its
    /// keys stay declared; with [`ModelManager::attach`] its next request
    /// loads it again). Returns whether a model was unloaded. For a server
    /// that no longer owns a site, or to free memory. Non-blocking.
    pub fn unload(&self, site: &str) -> bool {
        let Some(s) = self.service.site(site) else {
            return false;
        };
        let done = s.try_evict().is_some();
        if done {
            self.budget.lock().resident.remove(site);
        }
        done
    }

    /// The lazy-loading counters (also in `/metrics`).
    pub fn loaded_stats(&self) -> LoadedStats {
        let b = self.budget.lock();
        let (n, bytes) = b.totals("");
        LoadedStats {
            loaded_models: n,
            loaded_bytes: bytes,
            peak_loaded_models: b.peak_count,
            peak_loaded_bytes: b.peak_bytes,
            evictions: b.evictions,
            cold_starts: b.cold_counts.iter().sum(),
            cold_start_total: b.cold_sum,
        }
    }

    /// Sites whose registry model is in memory now, sorted.
    pub fn loaded_sites(&self) -> Vec<String> {
        self.budget.lock().resident.keys().cloned().collect()
    }

    /// Makes room for `site`'s model of about `bytes` within the budget and
    /// reserves it: evicts least recently used idle sites; waits (polling
    /// every 5 ms) until `deadline` when every loaded site is busy.
    pub(super) fn reserve(
        &self,
        site: &str,
        bytes: u64,
        deadline: Instant,
    ) -> Result<(), ModelsError> {
        if !self.load_policy().fits(1, bytes) {
            // Not even alone: waiting would not help.
            return Err(ModelsError::BudgetFull {
                site: site.to_string(),
                loaded: 0,
            });
        }
        loop {
            let policy = self.load_policy();
            let mut b = self.budget.lock();
            loop {
                let (n, total) = b.totals(site);
                if policy.fits(n + 1, total + bytes) {
                    b.set(site, bytes);
                    return Ok(());
                }
                if !self.evict_one(&mut b, site) {
                    break;
                }
            }
            let loaded = b.resident.len();
            drop(b);
            if Instant::now() >= deadline {
                return Err(ModelsError::BudgetFull {
                    site: site.to_string(),
                    loaded,
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Evicts the least recently used idle site other than `keep`; false
    /// when there is none.
    pub(super) fn evict_one(&self, b: &mut Budget, keep: &str) -> bool {
        let mut candidates: Vec<(u64, Arc<Site>)> = b
            .resident
            .keys()
            .filter(|s| s.as_str() != keep)
            .filter_map(|s| self.service.site(s))
            .filter(|s| s.active_model().is_some() && s.in_flight() == 0)
            .map(|s| (s.last_used_ms(), s))
            .collect();
        candidates.sort_by_key(|(t, _)| *t);
        for (_, s) in candidates {
            if s.try_evict().is_some() {
                b.resident.remove(s.name());
                b.evictions += 1;
                return true;
            }
        }
        false
    }

    /// Evicts idle sites (not `keep`) while over the budget, without waiting.
    pub(super) fn trim_to_budget(&self, keep: &str) {
        let policy = self.load_policy();
        let mut b = self.budget.lock();
        loop {
            let (n, total) = b.totals("");
            if policy.fits(n, total) || !self.evict_one(&mut b, keep) {
                return;
            }
        }
    }

    /// Drops `site`'s reservation when its slot stayed empty.
    pub(super) fn release_if_unloaded(&self, s: &Site) {
        if s.active_model().is_none() {
            self.budget.lock().resident.remove(s.name());
        }
    }
}

impl ColdStart for ModelManager {
    fn load(&self, site: &str) -> BoxFuture<'static, Result<Duration, ColdStartError>> {
        if self
            .service
            .site(site)
            .is_some_and(|s| s.active_model().is_some())
        {
            return futures_util::future::ready(Ok(Duration::ZERO)).boxed();
        }
        let mut loads = self.cold_loads.lock();
        if let Some(f) = loads.get(site) {
            return f.clone().boxed();
        }
        let Some(me) = self.self_ref.get().and_then(Weak::upgrade) else {
            return futures_util::future::ready(Err(ColdStartError::NoModel(
                "the model manager is gone".into(),
            )))
            .boxed();
        };
        let name = site.to_string();
        let fut = async move {
            let n = name.clone();
            let r = tokio::task::spawn_blocking(move || {
                let r = me.ensure_loaded(&n);
                // Removed here, not by the waiters: this runs even when they
                // have all given up (their deadline passed).
                me.cold_loads.lock().remove(&n);
                r
            })
            .await;
            match r {
                Ok(Ok(o)) => Ok(o.cold_start.unwrap_or_default()),
                Ok(Err(e @ ModelsError::BudgetFull { .. })) => {
                    Err(ColdStartError::Busy(e.to_string()))
                }
                Ok(Err(e)) => Err(ColdStartError::NoModel(format!(
                    "site {name:?} has no loadable model: {e}"
                ))),
                Err(_) => Err(ColdStartError::NoModel(format!(
                    "loading site {name:?}'s model failed"
                ))),
            }
        }
        .boxed()
        .shared();
        loads.insert(site.to_string(), fut.clone());
        fut.boxed()
    }
}
