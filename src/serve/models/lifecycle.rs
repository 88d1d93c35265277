//! Upload, activation (also roll-back), deletion, start-up loading and the
//! queries of the store: the one owner of lifecycle changes (one at a time,
//! under `lifecycle`), and the only part of the manager that converts the
//! registry's types into the port's.

use super::placement::SiteChangeKind;
use super::port::*;
use super::ModelManager;
use crate::registry::{Registry, RegistryError, VersionMeta};
use crate::serve::backend::{ActiveModel, LoadedModel, ModelVersion};
use crate::serve::config::LoadMode;
use crate::serve::metrics;
use crate::serve::site::Site;
use crate::serve::stats::{SiteStats, SiteStatsSnapshot};
use std::sync::Arc;
use std::time::Instant;

impl From<RegistryError> for ModelsError {
    fn from(e: RegistryError) -> Self {
        match e {
            RegistryError::InvalidSiteId(s) => ModelsError::InvalidSiteId(s),
            RegistryError::UnknownSite(s) => ModelsError::UnknownSite(s),
            RegistryError::UnknownVersion { site, version } => {
                ModelsError::UnknownVersion { site, version }
            }
            RegistryError::VersionActive { site, version } => {
                ModelsError::VersionActive { site, version }
            }
            e @ (RegistryError::Corrupt { .. }
            | RegistryError::Io { .. }
            | RegistryError::Store { .. }
            | RegistryError::NoConditionalWrites(_)
            | RegistryError::BadMetadata { .. }) => ModelsError::Store(e.to_string()),
        }
    }
}

impl From<VersionMeta> for VersionInfo {
    fn from(m: VersionMeta) -> Self {
        Self {
            site: m.site,
            version: m.version,
            sha256: m.sha256,
            size: m.size,
            uploaded_at: m.uploaded_at,
            uploaded_by: m.uploaded_by,
            config: m.config,
            training: m.training,
        }
    }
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

impl ModelManager {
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
                            RegistryError::Corrupt {
                                site,
                                version: v,
                                detail: "the active version is missing or corrupt on disk".into(),
                            }
                            .into(),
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
        let version = ModelVersion::of_file(&crate::registry::sha256_hex(bytes));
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

    pub(super) fn load_stored(&self, site: &str, version: u64) -> Result<LoadedModel, ModelsError> {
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
    pub(super) fn install(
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
    pub(super) fn activate_loaded(
        &self,
        site: &str,
        version: u64,
        loaded: LoadedModel,
    ) -> Result<Activation, ModelsError> {
        let previous_version = self.registry.lock().active(site).map(|m| m.version);
        let (s, previous) = self.install(site, ModelVersion::Stored(version), loaded)?;
        // Both callers verified the bytes (an upload hashed them as they
        // arrived; a stored version was read through its checked reader).
        if let Err(e) = self.registry.lock().activate_verified(site, version) {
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

    fn versions(&self, site: &str) -> Result<Vec<VersionInfo>, ModelsError> {
        let versions = self.registry.lock().versions(site)?;
        Ok(versions.into_iter().map(Into::into).collect())
    }

    fn version(&self, site: &str, version: u64) -> Result<VersionInfo, ModelsError> {
        Ok(self.registry.lock().version(site, version)?.into())
    }

    fn active_version(&self, site: &str) -> Option<u64> {
        self.registry.lock().active(site).map(|m| m.version)
    }

    fn upload(
        &self,
        site: &str,
        model: ReceivedModel,
        uploaded_by: &str,
        options: UploadOptions,
    ) -> Result<Uploaded, ModelsError> {
        check_site_id(site)?;
        if model.bytes().is_empty() {
            return Err(ModelsError::EmptyUpload);
        }
        self.refresh(site)?;
        let stored = self.registry.lock().find_by_sha256(site, model.sha256());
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
                meta: meta.into(),
                repeated: true,
            });
        }
        let loaded = self
            .loader
            .load_for_site(site, model.bytes())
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
        let (sha256, bytes) = (model.sha256().to_string(), model.bytes().clone());
        let meta = self.registry.lock().put_hashed(
            site,
            bytes,
            sha256,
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
            meta: meta.into(),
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
}

impl ServerState for ModelManager {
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
