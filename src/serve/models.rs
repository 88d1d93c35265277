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

use super::backend::{ActiveModel, BackendError, LoadedModel, ModelLoader, ModelVersion};
use super::config::{BatchConfig, PolicyError};
use super::metrics;
use super::service::{Service, ServiceError};
use super::site::Site;
use super::stats::{SiteStats, SiteStatsSnapshot};
use crate::registry::{sha256_hex, validate_site_id, Registry, RegistryError, VersionMeta};
use parking_lot::Mutex;
use std::sync::{Arc, OnceLock};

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
}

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
    pub versions: usize,
    pub active_version: Option<u64>,
    /// The version the service is serving right now.
    pub loaded_version: Option<ModelVersion>,
    /// With sharding ([`ModelManager::set_placement`]): the servers that
    /// serve the site now, primary first. `None`: not sharded.
    pub served_by: Option<Vec<String>>,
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
    /// Registry problems found at start-up (corrupt files and the like).
    pub problems: Vec<String>,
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
    /// Set when the registry folder is shared with other servers.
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
            on_change: OnceLock::new(),
            placement: OnceLock::new(),
        }
    }

    /// Declares the registry folder shared with other servers (sharding):
    /// from now on the manager re-reads a site from disk before changing it
    /// and before [`Self::ensure_loaded`], lists sites other servers added,
    /// and calls `on_change` after each recorded upload, activation or
    /// deletion (the shard controller publishes it to the other servers).
    /// Set once.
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

    /// With a shared registry, re-reads `site` from disk (a no-op otherwise).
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

    /// With a shared registry, re-reads `site` from the folder (another
    /// server changed it); a no-op otherwise. Loads nothing.
    pub fn reread(&self, site: &str) -> Result<(), ModelsError> {
        self.refresh(site)
    }

    /// Every site of the registry (re-listing the folder when it is shared).
    pub fn registry_sites(&self) -> Vec<String> {
        let mut reg = self.registry.lock();
        if self.shared() {
            if let Err(e) = reg.refresh_sites() {
                tracing::warn!(error = %e, "cannot re-list the shared registry");
            }
        }
        reg.sites()
    }

    /// Makes this server serve `site`'s recorded active version (re-read
    /// from the registry): adds the site to the service if new and loads
    /// the version unless it is the one being served already (a hot swap
    /// when another is). A site without an active version is served
    /// without a model. Returns the version now served. Blocking (loads).
    pub fn ensure_loaded(&self, site: &str) -> Result<Option<u64>, ModelsError> {
        let _g = self.lifecycle.lock();
        self.refresh(site)?;
        self.add_site(site)?;
        let Some(version) = self.registry.lock().active(site).map(|m| m.version) else {
            return Ok(None);
        };
        if self.loaded_version(site) != Some(ModelVersion::Stored(version)) {
            let loaded = self.load_stored(site, version)?;
            self.install(site, ModelVersion::Stored(version), loaded)?;
            tracing::info!(site, version, "loaded model");
        }
        Ok(Some(version))
    }

    /// Drops the model this server holds for `site` (its memory is freed
    /// once running batches finish); the site stays in the service and
    /// anything still sent to this server for it is answered
    /// NO_ACTIVE_MODEL. The registry is not touched. Returns whether a
    /// model was dropped.
    pub fn unload(&self, site: &str) -> bool {
        let _g = self.lifecycle.lock();
        let dropped = self
            .service
            .site(site)
            .and_then(|s| s.deactivate())
            .is_some();
        if dropped {
            tracing::info!(site, "unloaded model");
        }
        dropped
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
    /// the others still load.
    pub fn load_active(&self) -> Vec<(String, ModelsError)> {
        let _g = self.lifecycle.lock();
        let mut failed = Vec::new();
        let sites = self.registry.lock().sites();
        for site in sites {
            if let Err(e) = self.add_site(&site) {
                failed.push((site, e));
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
        let bytes = self.registry.lock().read_model(site, version)?;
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
            reg.sites()
                .into_iter()
                .map(|site| SiteModels {
                    versions: reg.versions(&site).map(|v| v.len()).unwrap_or(0),
                    active_version: reg.active(&site).map(|m| m.version),
                    loaded_version: None,
                    served_by: None,
                    site,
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
        let reg = self.registry.lock();
        let not_ready = reg
            .sites()
            .into_iter()
            .filter(|s| {
                // The version site.json names, intact or not: a corrupt or
                // missing active version is "not ready", not "no model".
                // Sharded: only the sites this server owns.
                self.placed_here(s)
                    && reg
                        .recorded_active(s)
                        .is_some_and(|v| self.loaded_version(s) != Some(ModelVersion::Stored(v)))
            })
            .collect();
        let problems = reg
            .problems()
            .iter()
            .map(|p| format!("{} {:?}: {}", p.site, p.version, p.detail))
            .collect();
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
        metrics::render(
            &self.service.stats(),
            &registry,
            reg.problems().len(),
            self.service.reply_counters(),
        )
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
        assert_eq!(b.ensure_loaded("cafe").unwrap(), Some(1));
        assert_eq!(serving(&b, "cafe"), Some(ModelVersion::Stored(1)));
        let loads = b_loads.loads.load(Ordering::SeqCst);
        assert_eq!(b.ensure_loaded("cafe").unwrap(), Some(1));
        assert_eq!(b_loads.loads.load(Ordering::SeqCst), loads, "no reload");
        // An activation through a, then b hot-swaps on ensure_loaded.
        a.upload("cafe", b"M-two!", "ops", UploadOptions::default())
            .unwrap();
        a.activate("cafe", 2).unwrap();
        assert_eq!(b.ensure_loaded("cafe").unwrap(), Some(2));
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
