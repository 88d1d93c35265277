//! Where the manager meets other servers: a shared registry (re-reading a
//! site before changing it, announcing changes), shard placement, and
//! taking over or giving up a site.

use super::port::ModelsError;
use super::ModelManager;
use crate::serve::backend::ModelVersion;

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

impl ModelManager {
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
    pub(super) fn placed_here(&self, site: &str) -> bool {
        match self.placement.get() {
            Some((me, p)) => p(site).iter().any(|s| s == me),
            None => true,
        }
    }

    pub(super) fn shared(&self) -> bool {
        self.on_change.get().is_some()
    }

    /// With a shared registry, re-reads `site` from the store (a no-op otherwise).
    pub(super) fn refresh(&self, site: &str) -> Result<(), ModelsError> {
        if self.shared() {
            self.registry.lock().refresh_site(site)?;
        }
        Ok(())
    }

    pub(super) fn changed(&self, site: &str, kind: SiteChangeKind, version: u64) {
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
}
