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

mod lifecycle;
mod loading;
mod placement;
mod port;
#[cfg(test)]
mod tests;

pub use loading::{LoadOutcome, LoadedStats};
pub use placement::{SiteChange, SiteChangeKind};
pub use port::{
    check_site_id, Activation, Models, ModelsError, ProblemState, Readiness, ReceivedModel,
    ServerState, SiteModels, SitePolicy, StoreProblem, StoredVersion, UploadOptions, Uploaded,
    VersionInfo, VersionState,
};

use super::backend::{ModelLoader, ModelVersion};
use super::config::{BatchConfig, LoadPolicy};
use super::service::Service;
use super::site::Site;
use crate::registry::Registry;
use loading::{Budget, ColdLoad};
use parking_lot::{Mutex, RwLock};
use std::collections::HashMap;
use std::sync::{Arc, OnceLock, Weak};
use std::time::Instant;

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

    /// Called with a site's name the first time the manager adds it to the
    /// service (the server uses it to declare the new site's keys). Set once.
    pub fn on_new_site(&self, hook: impl Fn(&str) + Send + Sync + 'static) {
        let _ = self.on_new_site.set(Box::new(hook));
    }

    pub fn service(&self) -> &Arc<Service> {
        &self.service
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

    fn loaded_version(&self, site: &str) -> Option<ModelVersion> {
        Some(self.service.site(site)?.active_model()?.version.clone())
    }
}
