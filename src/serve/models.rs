//! The model lifecycle of a running server, below HTTP: one [`ModelManager`]
//! owns the durable [`Registry`], the running [`Service`]'s site slots and a
//! [`ModelLoader`], and is the only code that stores, activates, rolls back
//! or deletes a model version, or loads the active ones at start-up.
//!
//! An upload is parsed and validated once by the loader; the backend that
//! came out of validation is the one installed in the site's slot (no
//! second parse, no read back from disk). Loading happens outside the
//! registry lock; one lifecycle change runs at a time, so the registry and
//! the service stay in step.
//!
//! The admin API ([`super::admin`]) sees the manager as [`Models`].
//!
//! Lazy loading and the model budget ([`LoadPolicy`]): a site can be served
//! (its keys declared) without its model in memory. Attached to the service
//! ([`ModelManager::attach`]), the manager loads a site's active version on
//! its first request ([`ModelManager::ensure_loaded`]; one load per site, the
//! requests that arrive meanwhile wait for it within their deadline), and
//! keeps at most `max_loaded_models` / `memory_budget_bytes` of registry
//! models loaded: loading one more first evicts the least recently used site
//! with no request in flight ([`super::Site::try_evict`]). Models served
//! from a file (`--model SITE=PATH`) cannot be reloaded and are never
//! evicted or counted.

use super::backend::{ActiveModel, BackendError, LoadedModel, ModelLoader, ModelVersion};
use super::config::{BatchConfig, LoadMode, LoadPolicy, PolicyError};
use super::metrics;
use super::service::{ColdStart, ColdStartError, Service, ServiceError};
use super::site::Site;
use super::stats::{SiteStats, SiteStatsSnapshot};
use crate::registry::{sha256_hex, validate_site_id, Registry, RegistryError, VersionMeta};
use futures_util::future::{BoxFuture, FutureExt, Shared};
use parking_lot::{Mutex, RwLock};
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, OnceLock, Weak};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum ModelsError {
    #[error(transparent)]
    Registry(#[from] RegistryError),
    #[error("the upload is empty")]
    EmptyUpload,
    /// The file is not a model the server can serve.
    #[error("{0}")]
    InvalidModel(BackendError),
    /// The model's metadata names another site (and the upload was not forced).
    #[error("the model was trained for site '{model_site}', not '{site}'")]
    WrongSite { model_site: String, site: String },
    /// A stored version no longer loads (nothing was changed).
    #[error("cannot load version {version}: {source}")]
    Load {
        version: ModelVersion,
        source: BackendError,
    },
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error("unknown site '{0}'")]
    UnknownSite(String),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("site '{0}' has no active model")]
    NoActiveVersion(String),
    /// The model budget is full of sites that all have requests in flight
    /// (or the model alone is larger than the memory budget: `loaded` 0).
    #[error("cannot load site '{site}' within the model budget ({loaded} busy sites loaded)")]
    BudgetFull { site: String, loaded: usize },
}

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
struct Budget {
    /// Site -> parameter bytes (for a load in progress: its file size).
    resident: BTreeMap<String, u64>,
    peak_count: usize,
    peak_bytes: u64,
    evictions: u64,
    cold_counts: Vec<u64>,
    cold_sum: Duration,
}

impl Budget {
    fn totals(&self, except: &str) -> (usize, u64) {
        self.resident
            .iter()
            .filter(|(s, _)| s.as_str() != except)
            .fold((0, 0), |(n, b), (_, x)| (n + 1, b + x))
    }

    fn set(&mut self, site: &str, bytes: u64) {
        self.resident.insert(site.to_string(), bytes);
        let (n, b) = self.totals("");
        self.peak_count = self.peak_count.max(n);
        self.peak_bytes = self.peak_bytes.max(b);
    }
}

type ColdLoad = Shared<BoxFuture<'static, Result<Duration, ColdStartError>>>;

/// A failed load is not retried for this long (unless the site changes).
const FAILED_LOAD_BACKOFF: Duration = Duration::from_secs(10);

/// A served site's uncertainty policy and what its active model makes of it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SitePolicy {
    /// Poses whose score is above this percentile of the active model's
    /// calibration set are answered LOW_CONFIDENCE; `None`: off.
    pub reject_above_percentile: Option<f64>,
    /// Whether the active model has an uncertainty head.
    pub model_has_uncertainty: bool,
    /// Whether the active model has a calibration (without one nothing is rejected).
    pub model_calibrated: bool,
    /// The score threshold the policy means for the active model.
    pub score_threshold: Option<f64>,
}

impl SitePolicy {
    fn of(site: &Site) -> Self {
        let p = site.reject_above_percentile();
        let model = site.active_model();
        let threshold = |pct: f64| model.as_ref().and_then(|m| m.backend.score_threshold(pct));
        Self {
            reject_above_percentile: p,
            model_has_uncertainty: model.as_ref().is_some_and(|m| m.backend.has_uncertainty()),
            model_calibrated: threshold(50.0).is_some(),
            score_threshold: p.and_then(threshold),
        }
    }
}

/// How an upload is handled.
#[derive(Debug, Clone, Copy, Default)]
pub struct UploadOptions {
    /// Activate the new version once stored.
    pub activate: bool,
    /// Accept a model whose metadata names a different site.
    pub force: bool,
}

/// A stored upload.
#[derive(Debug, Clone)]
pub struct Uploaded {
    pub meta: VersionMeta,
    /// The site's active version after the upload.
    pub active_version: Option<u64>,
    /// The bytes were stored already (same sha256) as `meta`: nothing new
    /// was stored, and with `activate` that version was activated. A retry
    /// of an upload whose reply was lost (or that died between storing and
    /// activating) lands here.
    pub repeated: bool,
}

/// A completed activation.
#[derive(Debug, Clone, PartialEq)]
pub struct Activation {
    pub site: String,
    pub active_version: u64,
    pub previous_version: Option<u64>,
}

/// A site as the registry and the service see it.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteModels {
    pub site: String,
    /// Intact stored versions (corrupt ones are in `stored` only).
    pub versions: usize,
    /// Every version in the store, intact or not, with its state, oldest first.
    pub stored: Vec<StoredVersion>,
    pub active_version: Option<u64>,
    /// The version the service is serving right now.
    pub loaded_version: Option<ModelVersion>,
    /// With sharding ([`ModelManager::set_placement`]): the servers that
    /// serve the site now, primary first. `None`: not sharded.
    pub served_by: Option<Vec<String>>,
}

/// The state of one stored version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum VersionState {
    /// The site's active version, intact.
    Active,
    /// Intact, not active.
    Inactive,
    /// Unreadable, incomplete or failing its checks (a corrupt active
    /// version leaves the site without a model).
    Corrupt,
}

/// One version in the store, as an operator sees it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct StoredVersion {
    pub version: u64,
    pub state: VersionState,
    /// Whether site.json names it active (also when it is corrupt).
    pub recorded_active: bool,
    /// Why it is corrupt.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// What a [`StoreProblem`] is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ProblemState {
    /// A version: unreadable, incomplete or failing its checks.
    Corrupt,
    /// The site's own state (site.json): no active version is known.
    SiteStateUnreadable,
}

/// A problem found in the store, for `/readyz`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct StoreProblem {
    pub site: String,
    /// The version concerned; none for the site's own state (site.json).
    pub version: Option<u64>,
    pub state: ProblemState,
    /// Whether site.json names the version active (the site has no model then).
    pub recorded_active: bool,
    pub reason: String,
}

/// A change a manager made to the (shared) registry, as told to the hook of
/// [`ModelManager::share_registry`] once it is recorded.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SiteChange {
    pub site: String,
    pub kind: SiteChangeKind,
    pub version: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SiteChangeKind {
    /// A new version was stored (not activated).
    Stored,
    /// `version` is now the site's active version (also a roll-back).
    Activated,
    Deleted,
}

/// Whether every site serves its active version.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Readiness {
    /// Sites whose recorded active version is not (yet) the one being served
    /// (not loaded yet, failed to load, missing or corrupt on disk).
    pub not_ready: Vec<String>,
    /// Registry problems found at start-up (corrupt files and the like),
    /// one per site and version.
    pub problems: Vec<StoreProblem>,
}

/// The registry's problems, one per (site, version), reasons joined.
fn store_problems(reg: &Registry) -> Vec<StoreProblem> {
    let mut out: Vec<StoreProblem> = Vec::new();
    for p in reg.problems() {
        if let Some(q) = out
            .iter_mut()
            .find(|q| q.site == p.site && q.version == p.version)
        {
            q.reason = format!("{}; {}", q.reason, p.detail);
            continue;
        }
        out.push(StoreProblem {
            site: p.site.clone(),
            version: p.version,
            state: if p.version.is_some() {
                ProblemState::Corrupt
            } else {
                ProblemState::SiteStateUnreadable
            },
            recorded_active: p.version.is_some() && p.version == reg.recorded_active(&p.site),
            reason: p.detail.clone(),
        });
    }
    out
}

/// Every version of `site` in the store: the intact ones and those with a
/// problem, oldest first.
fn stored_versions(reg: &Registry, site: &str, problems: &[StoreProblem]) -> Vec<StoredVersion> {
    let recorded = reg.recorded_active(site);
    let mut out: Vec<StoredVersion> = reg
        .versions(site)
        .unwrap_or_default()
        .into_iter()
        .map(|m| StoredVersion {
            version: m.version,
            state: if Some(m.version) == recorded {
                VersionState::Active
            } else {
                VersionState::Inactive
            },
            recorded_active: Some(m.version) == recorded,
            reason: None,
        })
        .collect();
    for p in problems.iter().filter(|p| p.site == site) {
        let Some(v) = p.version else { continue };
        if out.iter().any(|s| s.version == v) {
            continue;
        }
        out.push(StoredVersion {
            version: v,
            state: VersionState::Corrupt,
            recorded_active: Some(v) == recorded,
            reason: Some(p.reason.clone()),
        });
    }
    out.sort_by_key(|s| s.version);
    out
}

/// The model lifecycle as the admin API uses it. Methods that load a model
/// block (they parse and test-run it): call them off the async runtime.
pub trait Models: Send + Sync + 'static {
    /// Every known site (stored or served), sorted.
    fn sites(&self) -> Vec<SiteModels>;
    /// A site's stored versions, oldest first.
    fn versions(&self, site: &str) -> Result<Vec<VersionMeta>, ModelsError>;
    fn version(&self, site: &str, version: u64) -> Result<VersionMeta, ModelsError>;
    /// The site's active version as recorded in the registry.
    fn active_version(&self, site: &str) -> Option<u64>;
    /// Validates `bytes` (once), stores them as a new version and, with
    /// `options.activate`, serves them. Bytes identical to a stored version
    /// of the site are not stored again (see [`Uploaded::repeated`]). Blocking.
    fn upload(
        &self,
        site: &str,
        bytes: &[u8],
        uploaded_by: &str,
        options: UploadOptions,
    ) -> Result<Uploaded, ModelsError>;
    /// Serves a stored version and records it as active; if recording fails
    /// the previous model is put back. Blocking.
    fn activate(&self, site: &str, version: u64) -> Result<Activation, ModelsError>;
    /// Deletes a stored version (refused for the active one).
    fn delete(&self, site: &str, version: u64) -> Result<(), ModelsError>;
    /// A site's serving statistics (empty for a stored site not served yet).
    fn site_stats(&self, site: &str) -> Result<SiteStatsSnapshot, ModelsError>;
    fn readiness(&self) -> Readiness;
    /// Where uploads are received before [`Models::upload`] (on the
    /// registry's file system; emptied at start-up).
    fn incoming_dir(&self) -> std::path::PathBuf;
    /// Service and registry metrics in the Prometheus text format.
    fn metrics(&self) -> String;
    /// A served site's uncertainty policy.
    fn policy(&self, site: &str) -> Result<SitePolicy, ModelsError>;
    /// Sets a served site's `reject_above_percentile` (`None`: off); batches
    /// that start afterwards use it. Not persisted.
    fn set_policy(
        &self,
        site: &str,
        reject_above_percentile: Option<f64>,
    ) -> Result<SitePolicy, ModelsError>;
}

type NewSiteHook = Box<dyn Fn(&str) + Send + Sync>;
type ChangeHook = Box<dyn Fn(&SiteChange) + Send + Sync>;
type PlacementHook = Box<dyn Fn(&str) -> Vec<String> + Send + Sync>;

/// The one owner of the model lifecycle (see the module docs).
pub struct ModelManager {
    registry: Mutex<Registry>,
    /// Held for a whole upload-activation, activation or deletion.
    lifecycle: Mutex<()>,
    service: Arc<Service>,
    loader: Arc<dyn ModelLoader>,
    batching_for: Box<dyn Fn(&str) -> BatchConfig + Send + Sync>,
    on_new_site: OnceLock<NewSiteHook>,
    policy: RwLock<LoadPolicy>,
    budget: Mutex<Budget>,
    /// Per site: held while its model is loaded on demand.
    site_locks: Mutex<HashMap<String, Arc<Mutex<()>>>>,
    /// Loads on demand in progress, shared by the requests waiting for them.
    cold_loads: Mutex<HashMap<String, ColdLoad>>,
    /// Site -> (version, when) of the last failed load on demand.
    failed_loads: Mutex<HashMap<String, (u64, Instant)>>,
    self_ref: OnceLock<Weak<ModelManager>>,
    /// Set when the registry is shared with other servers.
    on_change: OnceLock<ChangeHook>,
    placement: OnceLock<(String, PlacementHook)>,
}

impl ModelManager {
    pub fn new(
        registry: Registry,
        service: Arc<Service>,
        loader: Arc<dyn ModelLoader>,
        batching_for: Box<dyn Fn(&str) -> BatchConfig + Send + Sync>,
    ) -> Self {
        Self {
            registry: Mutex::new(registry),
            lifecycle: Mutex::new(()),
            service,
            loader,
            batching_for,
            on_new_site: OnceLock::new(),
            policy: RwLock::new(LoadPolicy::default()),
            budget: Mutex::new(Budget::default()),
            site_locks: Mutex::new(HashMap::new()),
            cold_loads: Mutex::new(HashMap::new()),
            failed_loads: Mutex::new(HashMap::new()),
            self_ref: OnceLock::new(),
            on_change: OnceLock::new(),
            placement: OnceLock::new(),
        }
    }

    /// Declares the registry shared with other servers (sharding): from now
    /// on the manager re-reads a site from the store before changing it,
    /// lists sites other servers added, and calls `on_change` after each
    /// recorded upload, activation or deletion (the shard controller
    /// publishes it to the other servers). Set once.
    pub fn share_registry(&self, on_change: impl Fn(&SiteChange) + Send + Sync + 'static) {
        let _ = self.on_change.set(Box::new(on_change));
    }

    /// Sharding: `placement` names the servers serving a site (for
    /// [`Models::sites`]); this server is `server_id`, and
    /// [`Models::readiness`] then only counts the sites placed on it. Set once.
    pub fn set_placement(
        &self,
        server_id: &str,
        placement: impl Fn(&str) -> Vec<String> + Send + Sync + 'static,
    ) {
        let _ = self
            .placement
            .set((server_id.to_string(), Box::new(placement)));
    }

    /// Whether this server should serve `site` (always, unless sharded).
    fn placed_here(&self, site: &str) -> bool {
        match self.placement.get() {
            Some((me, p)) => p(site).iter().any(|s| s == me),
            None => true,
        }
    }

    fn shared(&self) -> bool {
        self.on_change.get().is_some()
    }

    /// With a shared registry, re-reads `site` from the store (a no-op otherwise).
    fn refresh(&self, site: &str) -> Result<(), ModelsError> {
        if self.shared() {
            self.registry.lock().refresh_site(site)?;
        }
        Ok(())
    }

    fn changed(&self, site: &str, kind: SiteChangeKind, version: u64) {
        if let Some(hook) = self.on_change.get() {
            hook(&SiteChange {
                site: site.to_string(),
                kind,
                version,
            });
        }
    }

    /// With a shared registry, re-reads `site` from the store (another
    /// server changed it); a no-op otherwise. Loads nothing.
    pub fn reread(&self, site: &str) -> Result<(), ModelsError> {
        self.refresh(site)
    }

    /// Every site of the registry (re-listing the store when it is shared).
    pub fn registry_sites(&self) -> Vec<String> {
        let mut reg = self.registry.lock();
        if self.shared() {
            if let Err(e) = reg.refresh_sites() {
                tracing::warn!(error = %e, "cannot re-list the shared registry");
            }
        }
        reg.sites()
    }

    /// Makes this server serve `site`'s active version now (a new owner
    /// under sharding): [`Self::invalidate`] (a hot swap when another
    /// stored version is being served), then [`Self::ensure_loaded`] (a load
    /// when the slot is empty). A site without an active version is added
    /// to the service and served without a model (`Ok(None)`). Blocking.
    pub fn serve_active(&self, site: &str) -> Result<Option<ModelVersion>, ModelsError> {
        self.invalidate(site)?;
        match self.ensure_loaded(site) {
            Ok(o) => Ok(Some(o.version)),
            Err(ModelsError::NoActiveVersion(_)) => {
                self.add_site(site)?;
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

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
        validate_site_id(site)?;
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

    /// After `site` changed in the shared store (e.g. another server
    /// activated a version): re-reads it, and if this server serves a
    /// registry version of it that is no longer the active one, loads the
    /// active one and hot-swaps it in (requests in flight finish on the old
    /// model), or empties the slot when the site has no active version any
    /// more. A site whose model is not loaded stays unloaded: its next
    /// request loads the active version. Returns the version served
    /// afterwards. Blocking.
    pub fn invalidate(&self, site: &str) -> Result<Option<ModelVersion>, ModelsError> {
        let _g = self.lifecycle.lock();
        self.registry.lock().refresh_site(site)?;
        self.failed_loads.lock().remove(site);
        let loaded = self.loaded_version(site);
        let Some(ModelVersion::Stored(v)) = loaded else {
            return Ok(loaded);
        };
        let active = self.registry.lock().active(site).map(|m| m.version);
        match active {
            Some(a) if a == v => {}
            Some(a) => {
                let m = self.load_stored(site, a)?;
                self.install(site, ModelVersion::Stored(a), m)?;
            }
            None => {
                if let Some(s) = self.service.site(site) {
                    s.deactivate();
                }
                self.budget.lock().resident.remove(site);
            }
        }
        Ok(self.loaded_version(site))
    }

    /// Re-reads every site from the store (sites, versions and activations
    /// other servers wrote) and returns the sites it did not know before,
    /// sorted. Serves nothing by itself: [`ModelManager::ensure_loaded`]
    /// adds a site to the service and loads it. Blocking (store I/O).
    pub fn refresh_sites(&self) -> Result<Vec<String>, ModelsError> {
        Ok(self.registry.lock().refresh_sites()?)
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
    fn reserve(&self, site: &str, bytes: u64, deadline: Instant) -> Result<(), ModelsError> {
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
    fn evict_one(&self, b: &mut Budget, keep: &str) -> bool {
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
    fn trim_to_budget(&self, keep: &str) {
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
    fn release_if_unloaded(&self, s: &Site) {
        if s.active_model().is_none() {
            self.budget.lock().resident.remove(s.name());
        }
    }

    /// Called with a site's name the first time the manager adds it to the
    /// service (the server uses it to declare the new site's keys). Set once.
    pub fn on_new_site(&self, hook: impl Fn(&str) + Send + Sync + 'static) {
        let _ = self.on_new_site.set(Box::new(hook));
    }

    pub fn service(&self) -> &Arc<Service> {
        &self.service
    }

    /// Start-up: serves every site of the registry, each with its active
    /// version when it has one. A site whose model cannot be read or loaded
    /// is served without a model (NO_ACTIVE_MODEL) and returned with why;
    /// the others still load. In lazy mode only the sites are added (their
    /// models load on their first request), and with a budget the sites
    /// loaded last stay in memory.
    pub fn load_active(&self) -> Vec<(String, ModelsError)> {
        let _g = self.lifecycle.lock();
        let mut failed = Vec::new();
        let sites = self.registry.lock().sites();
        let lazy = self.load_policy().mode == LoadMode::Lazy;
        for site in sites {
            if let Err(e) = self.add_site(&site) {
                failed.push((site, e));
                continue;
            }
            if lazy {
                continue;
            }
            let active = self.registry.lock().active(&site).map(|m| m.version);
            let Some(version) = active else {
                let recorded = self.registry.lock().recorded_active(&site);
                match recorded {
                    Some(v) => {
                        tracing::error!(site = %site, version = v, "the active version is missing or corrupt; serving the site without a model");
                        failed.push((
                            site.clone(),
                            ModelsError::Registry(RegistryError::Corrupt {
                                site,
                                version: v,
                                detail: "the active version is missing or corrupt on disk".into(),
                            }),
                        ));
                    }
                    None => tracing::warn!(site = %site, "site has no active model"),
                }
                continue;
            };
            let res = self
                .load_stored(&site, version)
                .and_then(|m| self.install(&site, ModelVersion::Stored(version), m));
            match res {
                Ok(_) => tracing::info!(site = %site, version, "serving active model"),
                Err(e) => {
                    tracing::error!(site = %site, version, error = %e, "cannot load active model");
                    failed.push((site, e));
                }
            }
        }
        failed
    }

    /// Serves a model file directly for `site` (not stored in the registry),
    /// named by its checksum; returns that version.
    pub fn serve_file(&self, site: &str, bytes: &[u8]) -> Result<ModelVersion, ModelsError> {
        let version = ModelVersion::of_file(&sha256_hex(bytes));
        let loaded =
            self.loader
                .load_for_site(site, bytes)
                .map_err(|source| ModelsError::Load {
                    version: version.clone(),
                    source,
                })?;
        let _g = self.lifecycle.lock();
        self.install(site, version.clone(), loaded)?;
        Ok(version)
    }

    fn add_site(&self, site: &str) -> Result<Arc<Site>, ModelsError> {
        let existed = self.service.site(site).is_some();
        let s = self
            .service
            .add_site(site, Some((self.batching_for)(site)))?;
        if !existed {
            if let Some(hook) = self.on_new_site.get() {
                hook(site);
            }
        }
        Ok(s)
    }

    fn load_stored(&self, site: &str, version: u64) -> Result<LoadedModel, ModelsError> {
        let reader = self.registry.lock().model_reader(site, version)?;
        let bytes = reader.read()?;
        self.loader
            .load_for_site(site, &bytes)
            .map_err(|source| ModelsError::Load {
                version: ModelVersion::Stored(version),
                source,
            })
    }

    /// Puts a loaded model in the site's slot (adding the site if new);
    /// returns the site and what its slot held before.
    fn install(
        &self,
        site: &str,
        version: ModelVersion,
        loaded: LoadedModel,
    ) -> Result<(Arc<Site>, Option<Arc<ActiveModel>>), ModelsError> {
        if let Some(trained_for) = &loaded.summary.site_id {
            if trained_for != site {
                tracing::warn!(site, version = %version, trained_for = %trained_for, "model was trained for another site");
            }
        }
        let s = self.add_site(site)?;
        if let Some(v) = version.stored() {
            // Parameter bytes, else the stored file's size (as lazy loads count).
            let file_size = || self.registry.lock().version(site, v).map_or(0, |m| m.size);
            let bytes = loaded.backend.parameter_bytes().unwrap_or_else(file_size);
            let deadline = Instant::now() + self.load_policy().evict_wait();
            self.reserve(site, bytes, deadline)?;
        } else {
            // File-served: never evicted, not counted.
            self.budget.lock().resident.remove(site);
        }
        let previous = s.activate(ActiveModel::new(version, loaded.backend));
        Ok((s, previous))
    }

    /// Installs an already loaded stored version and records it as active,
    /// restoring the slot when recording fails. Caller holds `lifecycle`.
    fn activate_loaded(
        &self,
        site: &str,
        version: u64,
        loaded: LoadedModel,
    ) -> Result<Activation, ModelsError> {
        let previous_version = self.registry.lock().active(site).map(|m| m.version);
        let (s, previous) = self.install(site, ModelVersion::Stored(version), loaded)?;
        if let Err(e) = self.registry.lock().activate(site, version) {
            s.restore(previous);
            tracing::error!(site, version, error = %e, "activation not recorded; previous model restored");
            return Err(e.into());
        }
        Ok(Activation {
            site: site.to_string(),
            active_version: version,
            previous_version,
        })
    }
}

impl Models for ModelManager {
    fn sites(&self) -> Vec<SiteModels> {
        self.registry_sites();
        let mut out: Vec<SiteModels> = {
            let reg = self.registry.lock();
            let problems = store_problems(&reg);
            reg.sites()
                .into_iter()
                .map(|site| {
                    let stored = stored_versions(&reg, &site, &problems);
                    SiteModels {
                        versions: stored
                            .iter()
                            .filter(|v| v.state != VersionState::Corrupt)
                            .count(),
                        stored,
                        active_version: reg.active(&site).map(|m| m.version),
                        loaded_version: None,
                        served_by: None,
                        site,
                    }
                })
                .collect()
        };
        for s in &mut out {
            s.loaded_version = self.loaded_version(&s.site);
            s.served_by = self.placement.get().map(|(_, p)| p(&s.site));
        }
        out
    }

    fn versions(&self, site: &str) -> Result<Vec<VersionMeta>, ModelsError> {
        Ok(self.registry.lock().versions(site)?)
    }

    fn version(&self, site: &str, version: u64) -> Result<VersionMeta, ModelsError> {
        Ok(self.registry.lock().version(site, version)?)
    }

    fn active_version(&self, site: &str) -> Option<u64> {
        self.registry.lock().active(site).map(|m| m.version)
    }

    fn upload(
        &self,
        site: &str,
        bytes: &[u8],
        uploaded_by: &str,
        options: UploadOptions,
    ) -> Result<Uploaded, ModelsError> {
        validate_site_id(site)?;
        if bytes.is_empty() {
            return Err(ModelsError::EmptyUpload);
        }
        let sha = sha256_hex(bytes);
        self.refresh(site)?;
        let stored = self.registry.lock().find_by_sha256(site, &sha);
        if let Some(meta) = stored {
            tracing::info!(
                site,
                version = meta.version,
                "upload repeats a stored version"
            );
            if options.activate && self.active_version(site) != Some(meta.version) {
                self.activate(site, meta.version)?;
            }
            return Ok(Uploaded {
                active_version: self.active_version(site),
                meta,
                repeated: true,
            });
        }
        let loaded = self
            .loader
            .load_for_site(site, bytes)
            .map_err(ModelsError::InvalidModel)?;
        if let Some(model_site) = &loaded.summary.site_id {
            if model_site != site && !options.force {
                return Err(ModelsError::WrongSite {
                    model_site: model_site.clone(),
                    site: site.to_string(),
                });
            }
        }
        let _g = self.lifecycle.lock();
        self.refresh(site)?;
        let meta = self.registry.lock().put(
            site,
            bytes,
            uploaded_by,
            loaded.summary.config.clone(),
            loaded.summary.training.clone(),
        )?;
        if options.activate {
            let stored = self.activate_loaded(site, meta.version, loaded);
            if stored.is_err() {
                self.changed(site, SiteChangeKind::Stored, meta.version);
            }
            stored?;
            self.changed(site, SiteChangeKind::Activated, meta.version);
        } else {
            // Served from now on, without a model (NO_ACTIVE_MODEL), as it
            // is after a restart (load_active serves every stored site);
            // sharded, its owners add it.
            if self.placement.get().is_none() {
                self.add_site(site)?;
            }
            self.changed(site, SiteChangeKind::Stored, meta.version);
        }
        Ok(Uploaded {
            active_version: self.active_version(site),
            meta,
            repeated: false,
        })
    }

    fn activate(&self, site: &str, version: u64) -> Result<Activation, ModelsError> {
        let _g = self.lifecycle.lock();
        self.refresh(site)?;
        let loaded = self.load_stored(site, version)?;
        let a = self.activate_loaded(site, version, loaded)?;
        self.changed(site, SiteChangeKind::Activated, version);
        Ok(a)
    }

    fn delete(&self, site: &str, version: u64) -> Result<(), ModelsError> {
        let _g = self.lifecycle.lock();
        self.refresh(site)?;
        self.registry.lock().delete(site, version)?;
        self.changed(site, SiteChangeKind::Deleted, version);
        Ok(())
    }

    fn policy(&self, site: &str) -> Result<SitePolicy, ModelsError> {
        let s = self
            .service
            .site(site)
            .ok_or_else(|| ModelsError::UnknownSite(site.to_string()))?;
        Ok(SitePolicy::of(&s))
    }

    fn set_policy(
        &self,
        site: &str,
        reject_above_percentile: Option<f64>,
    ) -> Result<SitePolicy, ModelsError> {
        let s = self
            .service
            .site(site)
            .ok_or_else(|| ModelsError::UnknownSite(site.to_string()))?;
        s.set_reject_above_percentile(reject_above_percentile)?;
        tracing::info!(site, ?reject_above_percentile, "uncertainty policy set");
        Ok(SitePolicy::of(&s))
    }

    fn site_stats(&self, site: &str) -> Result<SiteStatsSnapshot, ModelsError> {
        if let Some(s) = self.service.site(site) {
            return Ok(s.stats());
        }
        if self.registry.lock().sites().iter().any(|s| s == site) {
            return Ok(SiteStats::default().snapshot(site, None, 0));
        }
        Err(ModelsError::UnknownSite(site.to_string()))
    }

    fn readiness(&self) -> Readiness {
        let lazy = self.self_ref.get().is_some();
        let reg = self.registry.lock();
        let not_ready = reg
            .sites()
            .into_iter()
            .filter(|s| {
                // The version site.json names, intact or not: a corrupt or
                // missing active version is "not ready", not "no model".
                // With lazy loading an intact active version not in memory
                // is ready: its first request loads it.
                // Sharded: only the sites this server owns.
                self.placed_here(s)
                    && reg
                        .recorded_active(s)
                        .is_some_and(|v| match self.loaded_version(s) {
                            Some(ModelVersion::Stored(x)) => x != v,
                            None => !(lazy && reg.active(s).is_some()),
                            Some(_) => false,
                        })
            })
            .collect();
        let problems = store_problems(&reg);
        Readiness {
            not_ready,
            problems,
        }
    }

    fn incoming_dir(&self) -> std::path::PathBuf {
        self.registry.lock().incoming_dir()
    }

    fn metrics(&self) -> String {
        let reg = self.registry.lock();
        let registry: Vec<metrics::RegistrySite> = reg
            .sites()
            .into_iter()
            .map(|site| metrics::RegistrySite {
                versions: reg.versions(&site).map(|v| v.len()).unwrap_or(0),
                active_version: reg.active(&site).map(|m| m.version),
                site,
            })
            .collect();
        let loading = {
            let b = self.budget.lock();
            let (n, bytes) = b.totals("");
            metrics::LoadingMetrics {
                loaded_models: n,
                loaded_bytes: bytes,
                evictions: b.evictions,
                cold_start_counts: b.cold_counts.clone(),
                cold_start_sum_s: b.cold_sum.as_secs_f64(),
            }
        };
        metrics::render_with_loading(
            &self.service.stats(),
            &registry,
            reg.problems().len(),
            self.service.reply_counters(),
            &self.service.transport_events(),
            Some(loading),
        )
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

impl ModelManager {
    fn loaded_version(&self, site: &str) -> Option<ModelVersion> {
        Some(self.service.site(site)?.active_model()?.version.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::preprocess::{InputSpec, PreparedSample, PreprocessConfig};
    use crate::sensor::Pose2;
    use crate::serve::backend::{ModelSummary, PoseBackend};
    use crate::serve::config::Limits;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Answers `x = first byte of the file` for every sample.
    struct ByteBackend(InputSpec, f64);

    impl PoseBackend for ByteBackend {
        fn inputs(&self) -> &InputSpec {
            &self.0
        }
        fn infer(&self, b: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError> {
            Ok(vec![Pose2::new(self.1, 0.0, 0.0); b.len()])
        }
    }

    /// Loads any file starting with `M`; the second byte names the trained-for
    /// site (`-`: none). Counts loads.
    #[derive(Default)]
    struct TestLoader {
        loads: AtomicUsize,
    }

    impl ModelLoader for TestLoader {
        fn load(&self, bytes: &[u8]) -> Result<LoadedModel, BackendError> {
            self.loads.fetch_add(1, Ordering::SeqCst);
            if bytes.first() != Some(&b'M') {
                return Err(BackendError::Invalid("not a test model".into()));
            }
            let site_id = match bytes.get(1) {
                Some(b'-') | None => None,
                Some(&c) => Some((c as char).to_string()),
            };
            Ok(LoadedModel {
                backend: Arc::new(ByteBackend(
                    InputSpec::both(PreprocessConfig::default()),
                    bytes.len() as f64,
                )),
                summary: ModelSummary {
                    config: serde_json::json!({"len": bytes.len()}),
                    training: None,
                    site_id,
                },
            })
        }
    }

    fn manager(dir: &std::path::Path) -> (ModelManager, Arc<TestLoader>) {
        let reg = Registry::open(dir).unwrap();
        let service = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
        let loader = Arc::new(TestLoader::default());
        let m = ModelManager::new(
            reg,
            service,
            loader.clone(),
            Box::new(|_: &str| BatchConfig::default()),
        );
        (m, loader)
    }

    fn serving(m: &ModelManager, site: &str) -> Option<ModelVersion> {
        m.loaded_version(site)
    }

    /// Store and activate, refusing a model trained for another site.
    const ACTIVATE: UploadOptions = UploadOptions {
        activate: true,
        force: false,
    };

    #[test]
    fn upload_parses_once_stores_and_activates() {
        let dir = tempfile::tempdir().unwrap();
        let (m, loader) = manager(dir.path());
        let opts = ACTIVATE;
        let up = m.upload("cafe", b"M-one", "ops", opts).unwrap();
        assert_eq!(up.meta.version, 1);
        assert_eq!(up.active_version, Some(1));
        assert_eq!(up.meta.config["len"], 5);
        assert_eq!(loader.loads.load(Ordering::SeqCst), 1, "parsed once");
        assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
        // Stored only: the service keeps serving version 1.
        let up = m
            .upload("cafe", b"M-two!", "ops", UploadOptions::default())
            .unwrap();
        assert_eq!((up.meta.version, up.active_version), (2, Some(1)));
        assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
        let a = m.activate("cafe", 2).unwrap();
        assert_eq!((a.active_version, a.previous_version), (2, Some(1)));
        assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(2)));
        assert!(m.readiness().not_ready.is_empty());
        // The active one cannot be deleted; the other can.
        assert!(matches!(
            m.delete("cafe", 2),
            Err(ModelsError::Registry(RegistryError::VersionActive { .. }))
        ));
        m.delete("cafe", 1).unwrap();
        assert_eq!(m.sites()[0].versions, 1);
    }

    /// A site whose versions are all inactive answers the same before and
    /// after a restart: served without a model (NO_ACTIVE_MODEL), not
    /// unknown.
    #[test]
    fn a_site_with_only_inactive_versions_is_served_without_a_model_before_and_after_a_restart() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = manager(dir.path());
        let up = m
            .upload("cafe", b"M-one", "ops", UploadOptions::default())
            .unwrap();
        assert_eq!(up.active_version, None);
        let served = |m: &ModelManager| m.service.site("cafe").map(|s| s.active_model().is_none());
        assert_eq!(served(&m), Some(true), "served, without a model");
        drop(m);
        let (m, _) = manager(dir.path());
        assert!(m.load_active().is_empty());
        assert_eq!(served(&m), Some(true), "the same after a restart");
    }

    #[test]
    fn bad_uploads_store_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = manager(dir.path());
        let o = UploadOptions::default();
        assert!(matches!(
            m.upload("cafe", b"", "ops", o),
            Err(ModelsError::EmptyUpload)
        ));
        assert!(matches!(
            m.upload("cafe", b"junk", "ops", o),
            Err(ModelsError::InvalidModel(_))
        ));
        assert!(matches!(
            m.upload("a/b", b"M-", "ops", o),
            Err(ModelsError::Registry(RegistryError::InvalidSiteId(_)))
        ));
        // Trained for site "x": refused unless forced.
        assert!(matches!(
            m.upload("cafe", b"Mx", "ops", o),
            Err(ModelsError::WrongSite { .. })
        ));
        assert!(m.sites().is_empty());
        let forced = UploadOptions { force: true, ..o };
        assert_eq!(
            m.upload("cafe", b"Mx", "ops", forced).unwrap().meta.version,
            1
        );
    }

    #[test]
    fn a_version_that_fails_to_load_leaves_the_previous_one_serving() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = manager(dir.path());
        let act = ACTIVATE;
        m.upload("cafe", b"M-good", "ops", act).unwrap();
        // Store a version the loader rejects, behind the manager's back.
        m.registry
            .lock()
            .put("cafe", b"broken", "ops", serde_json::json!({}), None)
            .unwrap();
        let e = m.activate("cafe", 2).unwrap_err();
        assert!(matches!(e, ModelsError::Load { .. }), "{e}");
        assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
        assert_eq!(m.active_version("cafe"), Some(1));
    }

    #[test]
    fn a_failed_record_rolls_the_slot_back() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = manager(dir.path());
        let act = ACTIVATE;
        m.upload("cafe", b"M-good", "ops", act).unwrap();
        m.upload("cafe", b"M-next", "ops", UploadOptions::default())
            .unwrap();
        // Make the registry's state write fail: its target is now a folder.
        let state = dir.path().join("cafe").join("site.json");
        assert!(state.is_file());
        std::fs::remove_file(&state).unwrap();
        std::fs::create_dir_all(state.join("blocker")).unwrap();
        let e = m.activate("cafe", 2).unwrap_err();
        assert!(matches!(e, ModelsError::Registry(_)), "{e}");
        assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
    }

    #[test]
    fn load_active_serves_every_stored_site_and_reports_failures() {
        let dir = tempfile::tempdir().unwrap();
        {
            let mut reg = Registry::open(dir.path()).unwrap();
            let a = reg
                .put("cafe", b"M-cafe", "t", serde_json::json!({}), None)
                .unwrap();
            reg.activate("cafe", a.version).unwrap();
            let b = reg
                .put("bar", b"broken", "t", serde_json::json!({}), None)
                .unwrap();
            reg.activate("bar", b.version).unwrap();
            reg.put("idle", b"M-idle", "t", serde_json::json!({}), None)
                .unwrap();
        }
        let (m, _) = manager(dir.path());
        let added = Arc::new(Mutex::new(Vec::new()));
        let a = added.clone();
        m.on_new_site(move |s| a.lock().push(s.to_string()));
        let failed = m.load_active();
        assert_eq!(failed.len(), 1);
        assert_eq!(failed[0].0, "bar");
        assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
        assert_eq!(serving(&m, "bar"), None);
        assert!(m.service().site("idle").is_some());
        assert_eq!(*added.lock(), vec!["bar", "cafe", "idle"]);
        assert_eq!(m.readiness().not_ready, vec!["bar"]);
        let v = m.serve_file("dock", b"M-file").unwrap();
        assert!(v.to_string().starts_with("file-"));
        assert_eq!(serving(&m, "dock"), Some(v));
        assert!(m
            .metrics()
            .contains("fusionloc_registry_versions{site=\"cafe\"} 1"));
    }

    #[test]
    fn another_servers_activation_is_picked_up_by_invalidate_and_lazy_loads() {
        let dir = tempfile::tempdir().unwrap();
        let (m, loader) = manager(dir.path());
        let m = Arc::new(m);
        m.attach();
        m.upload("cafe", b"M-one", "ops", ACTIVATE).unwrap();
        // Another server on the same store stores and activates version 2.
        {
            let mut other = Registry::open(dir.path()).unwrap();
            let v = other
                .put("cafe", b"M-two", "ops", serde_json::json!({}), None)
                .unwrap();
            assert_eq!(v.version, 2, "numbers stay unique across servers");
            other.activate("cafe", 2).unwrap();
            other
                .put("deli", b"M-deli", "ops", serde_json::json!({}), None)
                .unwrap();
        }
        assert_eq!(m.refresh_sites().unwrap(), vec!["deli".to_string()]);
        assert!(m.refresh_sites().unwrap().is_empty());
        assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
        assert_eq!(
            m.invalidate("cafe").unwrap(),
            Some(ModelVersion::Stored(2)),
            "hot-swapped to the store's active version"
        );
        assert_eq!(m.active_version("cafe"), Some(2));
        // Unloaded, a site stays unloaded on invalidate, and its next load
        // takes the active version; a second call finds it loaded.
        assert!(m.unload("cafe"));
        assert!(!m.unload("cafe"), "nothing left to unload");
        assert_eq!(m.invalidate("cafe").unwrap(), None);
        let loads = loader.loads.load(Ordering::SeqCst);
        let o = m.ensure_loaded("cafe").unwrap();
        assert_eq!(o.version, ModelVersion::Stored(2));
        assert!(o.cold_start.is_some());
        assert!(m.ensure_loaded("cafe").unwrap().cold_start.is_none());
        assert_eq!(loader.loads.load(Ordering::SeqCst), loads + 1);
        assert_eq!(m.loaded_sites(), vec!["cafe".to_string()]);
        assert!(m.readiness().not_ready.is_empty());
        // A site with no active version: a typed error, nothing loaded.
        m.registry
            .lock()
            .put("bare", b"M-b", "ops", serde_json::json!({}), None)
            .unwrap();
        assert!(matches!(
            m.ensure_loaded("bare"),
            Err(ModelsError::NoActiveVersion(_))
        ));
        assert!(matches!(
            m.ensure_loaded("nowhere"),
            Err(ModelsError::UnknownSite(_))
        ));
    }

    #[test]
    fn a_budget_evicts_the_least_recently_used_idle_site() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = manager(dir.path());
        m.set_load_policy(LoadPolicy {
            max_loaded_models: Some(2),
            ..Default::default()
        });
        for site in ["a", "b", "c"] {
            m.upload(site, b"M-model", "ops", ACTIVATE).unwrap();
        }
        // Eager activations count too: "a" (used least recently) went.
        assert_eq!(m.loaded_sites(), vec!["b", "c"]);
        assert_eq!(serving(&m, "a"), None);
        let st = m.loaded_stats();
        assert_eq!(
            (st.loaded_models, st.peak_loaded_models, st.evictions),
            (2, 2, 1)
        );
        // A site with a request in flight is never evicted.
        let b = m.service().site("b").unwrap();
        let _in_flight = b.try_admit().unwrap();
        m.ensure_loaded("a").unwrap();
        assert_eq!(m.loaded_sites(), vec!["a", "b"]);
        assert!(m.metrics().contains("fusionloc_model_evictions_total 2"));
    }

    #[test]
    fn a_memory_budget_counts_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = manager(dir.path());
        // The test backend reports no parameter bytes: file sizes count.
        m.set_load_policy(LoadPolicy {
            memory_budget_bytes: Some(10),
            ..Default::default()
        });
        m.upload("a", b"M-aaaa", "ops", ACTIVATE).unwrap(); // 6 bytes
        m.upload("b", b"M-bb", "ops", ACTIVATE).unwrap(); // 4: 10 in all
        assert_eq!(m.loaded_sites(), vec!["a", "b"]);
        m.upload("c", b"M-c", "ops", ACTIVATE).unwrap(); // 3: "a" goes
        assert_eq!(m.loaded_sites(), vec!["b", "c"]);
        assert_eq!(m.loaded_stats().loaded_bytes, 7);
        assert!(m.loaded_stats().peak_loaded_bytes <= 10);
        // Larger than the whole budget: refused at once, nothing evicted.
        let e = m
            .upload("d", b"M-ddddddddddd", "ops", ACTIVATE)
            .unwrap_err();
        assert!(matches!(e, ModelsError::BudgetFull { .. }), "{e}");
        assert_eq!(m.loaded_sites(), vec!["b", "c"]);
    }

    #[test]
    fn two_managers_sharing_a_registry_see_each_others_changes() {
        let dir = tempfile::tempdir().unwrap();
        let (a, _) = manager(dir.path());
        let (b, b_loads) = manager(dir.path());
        let told = Arc::new(Mutex::new(Vec::new()));
        let t = told.clone();
        a.share_registry(move |c| t.lock().push(c.clone()));
        b.share_registry(|_| {});
        b.set_placement("owner-of-cafe", |site| vec![format!("owner-of-{site}")]);
        a.upload("cafe", b"M-one", "ops", ACTIVATE).unwrap();
        assert_eq!(
            *told.lock(),
            vec![SiteChange {
                site: "cafe".into(),
                kind: SiteChangeKind::Activated,
                version: 1
            }]
        );
        // b learns of the site from the folder and loads it on demand.
        let sites = b.sites();
        assert_eq!(sites.len(), 1);
        assert_eq!(sites[0].served_by, Some(vec!["owner-of-cafe".to_string()]));
        assert_eq!(
            b.serve_active("cafe").unwrap(),
            Some(ModelVersion::Stored(1))
        );
        assert_eq!(serving(&b, "cafe"), Some(ModelVersion::Stored(1)));
        let loads = b_loads.loads.load(Ordering::SeqCst);
        assert_eq!(
            b.serve_active("cafe").unwrap(),
            Some(ModelVersion::Stored(1))
        );
        assert_eq!(b_loads.loads.load(Ordering::SeqCst), loads, "no reload");
        // An activation through a, then b hot-swaps on serve_active.
        a.upload("cafe", b"M-two!", "ops", UploadOptions::default())
            .unwrap();
        a.activate("cafe", 2).unwrap();
        assert_eq!(
            b.serve_active("cafe").unwrap(),
            Some(ModelVersion::Stored(2))
        );
        assert_eq!(serving(&b, "cafe"), Some(ModelVersion::Stored(2)));
        // b's version numbers follow a's (it re-reads before storing).
        let up = b
            .upload("cafe", b"M-three", "ops", UploadOptions::default())
            .unwrap();
        assert_eq!(up.meta.version, 3);
        assert!(b.unload("cafe"));
        assert!(!b.unload("cafe"));
        assert_eq!(serving(&b, "cafe"), None);
        assert_eq!(b.readiness().not_ready, vec!["cafe"], "b owns cafe");
        a.upload("deli", b"M-deli", "ops", ACTIVATE).unwrap();
        b.reread("deli").unwrap();
        assert!(
            !b.readiness().not_ready.contains(&"deli".to_string()),
            "not b's site"
        );
        let kinds: Vec<_> = told.lock().iter().map(|c| (c.kind, c.version)).collect();
        assert_eq!(
            kinds,
            vec![
                (SiteChangeKind::Activated, 1),
                (SiteChangeKind::Stored, 2),
                (SiteChangeKind::Activated, 2),
                (SiteChangeKind::Activated, 1)
            ]
        );
    }
}
