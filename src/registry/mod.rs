//! The durable per-site model registry.
//!
//! Layout on disk (`root` defaults to `./var/registry`):
//!
//! ```text
//! <root>/<site>/site.json               {"active": 3, "next_version": 5}
//! <root>/<site>/versions/000003.safetensors   the model file, byte for byte as uploaded
//! <root>/<site>/versions/000003.json          VersionMeta (sha256, size, summaries, who, when)
//! ```
//!
//! Every write goes to a temporary file in the same folder, is fsynced, renamed
//! into place and the folder fsynced, so a crash (even `kill -9`) leaves either
//! the old or the new file. A version exists once its `.json` is in place: the
//! model file is written first, the metadata last. On open, temporary files and
//! model files without metadata (interrupted uploads) are removed. A model
//! whose bytes no longer match the recorded sha256 is reported as corrupt and
//! never handed out; other sites are unaffected.
//!
//! The registry stores bytes and metadata only; checking that a file is a
//! valid model is the caller's job (the admin API validates before `put`).

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

/// Longest site id accepted.
pub const MAX_SITE_ID_LEN: usize = crate::proto::keys::MAX_ID_LEN;

/// Folder under the root where uploads are received before they are
/// validated and stored; emptied at start-up (not a site: ids cannot start
/// with a dot).
pub const INCOMING_DIR: &str = ".incoming";

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("registry I/O on {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("invalid site id '{0}': use 1-64 characters from A-Z a-z 0-9 _ -")]
    InvalidSiteId(String),
    #[error("unknown site '{0}'")]
    UnknownSite(String),
    #[error("site '{site}' has no version {version}")]
    UnknownVersion { site: String, version: u64 },
    #[error("version {version} is active for site '{site}'; activate another version first")]
    VersionActive { site: String, version: u64 },
    #[error("site '{site}' version {version} is corrupt on disk: {detail}")]
    Corrupt {
        site: String,
        version: u64,
        detail: String,
    },
    #[error("registry metadata {path} is unreadable: {detail}")]
    BadMetadata { path: PathBuf, detail: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RegistryError + '_ {
    move |source| RegistryError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Checks that a site id is safe as a folder name and a Zenoh key chunk.
pub fn validate_site_id(site: &str) -> Result<(), RegistryError> {
    crate::proto::keys::validate_id(site).map_err(|_| {
        // Echoed in replies and logs: keep an absurdly long id short.
        let mut shown: String = site.chars().take(MAX_SITE_ID_LEN + 1).collect();
        if shown.len() < site.len() {
            shown.push_str("...");
        }
        RegistryError::InvalidSiteId(shown)
    })
}

/// What the registry records about one stored model version.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VersionMeta {
    pub site: String,
    pub version: u64,
    /// Hex sha256 of the model file.
    pub sha256: String,
    pub size: u64,
    /// Seconds since the Unix epoch.
    pub uploaded_at: u64,
    /// Name of the token that uploaded it (never the token itself).
    pub uploaded_by: String,
    /// The model's config (JSON, from the file's metadata) at upload time.
    pub config: serde_json::Value,
    /// The training summary from the file's metadata, if any.
    pub training: Option<serde_json::Value>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
struct SiteState {
    active: Option<u64>,
    next_version: u64,
}

/// A version found broken while scanning the registry.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    pub site: String,
    pub version: Option<u64>,
    pub detail: String,
}

/// The registry handle. Methods take `&mut self` for writes; wrap it in a
/// mutex to share it.
#[derive(Debug)]
pub struct Registry {
    root: PathBuf,
    sites: BTreeMap<String, SiteEntry>,
    problems: Vec<Problem>,
}

#[derive(Debug, Default)]
struct SiteEntry {
    state: SiteState,
    versions: BTreeMap<u64, VersionMeta>,
}

/// Writes `bytes` to `path` atomically (see [`crate::fsutil::write_atomic`]).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), RegistryError> {
    crate::fsutil::write_atomic(path, bytes).map_err(io_err(path))
}

/// Hex sha256 of a byte string.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Removes what an interrupted [`atomic_write`] left in `dir` (a `kill -9`
/// between create and rename), e.g. `.tmp-<pid>-<n>-site.json`.
fn remove_tmp_files(dir: &Path) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    for e in entries.filter_map(|e| e.ok()) {
        let is_tmp = e
            .file_name()
            .to_str()
            .is_some_and(|n| n.starts_with(crate::fsutil::TMP_PREFIX));
        if is_tmp && e.path().is_file() {
            tracing::info!(file = %e.path().display(), "removing interrupted registry write");
            let _ = fs::remove_file(e.path());
        }
    }
}

fn now_secs() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

impl Registry {
    /// Opens (creating if needed) the registry at `root`, cleaning up interrupted
    /// writes and verifying every stored model's checksum.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, RegistryError> {
        let root = root.into();
        fs::create_dir_all(&root).map_err(io_err(&root))?;
        let mut reg = Registry {
            root,
            sites: BTreeMap::new(),
            problems: Vec::new(),
        };
        let entries = fs::read_dir(&reg.root).map_err(io_err(&reg.root))?;
        let mut names: Vec<String> = entries
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .filter_map(|e| e.file_name().to_str().map(str::to_string))
            .collect();
        names.sort();
        for site in names {
            if site == INCOMING_DIR {
                remove_tmp_files(&reg.root.join(INCOMING_DIR));
                continue;
            }
            if validate_site_id(&site).is_err() {
                tracing::warn!(folder = %site, "ignoring registry folder that is not a valid site id");
                continue;
            }
            let entry = reg.scan_site(&site, true)?;
            reg.sites.insert(site, entry);
        }
        for p in &reg.problems {
            tracing::error!(site = %p.site, version = ?p.version, detail = %p.detail, "registry problem");
        }
        Ok(reg)
    }

    fn site_dir(&self, site: &str) -> PathBuf {
        self.root.join(site)
    }

    fn model_path(&self, site: &str, version: u64) -> PathBuf {
        self.site_dir(site)
            .join("versions")
            .join(format!("{version:06}.safetensors"))
    }

    fn meta_path(&self, site: &str, version: u64) -> PathBuf {
        self.site_dir(site)
            .join("versions")
            .join(format!("{version:06}.json"))
    }

    /// Reads a site's state and versions from disk. With `cleanup` (at
    /// open) it also removes what interrupted writes left; without it (a
    /// refresh while other processes may be writing) it only reads.
    fn scan_site(&mut self, site: &str, cleanup: bool) -> Result<SiteEntry, RegistryError> {
        let dir = self.site_dir(site);
        let vdir = dir.join("versions");
        let mut entry = SiteEntry::default();
        if cleanup {
            remove_tmp_files(&dir);
        }
        let state_path = dir.join("site.json");
        if state_path.exists() {
            let text = fs::read_to_string(&state_path).map_err(io_err(&state_path))?;
            match serde_json::from_str::<SiteState>(&text) {
                Ok(s) => entry.state = s,
                Err(e) => self.problems.push(Problem {
                    site: site.to_string(),
                    version: None,
                    detail: format!("site.json unreadable ({e}); no active version"),
                }),
            }
        }
        let mut max_seen = 0u64;
        if vdir.is_dir() {
            let mut files: Vec<PathBuf> = fs::read_dir(&vdir)
                .map_err(io_err(&vdir))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .collect();
            files.sort();
            for path in &files {
                let name = path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                if name.starts_with(crate::fsutil::TMP_PREFIX) {
                    if cleanup {
                        tracing::info!(file = %path.display(), "removing interrupted registry write");
                        let _ = fs::remove_file(path);
                    }
                    continue;
                }
                let Some(stem) = name.strip_suffix(".safetensors") else {
                    continue;
                };
                let Ok(version) = stem.parse::<u64>() else {
                    continue;
                };
                max_seen = max_seen.max(version);
                let meta_path = self.meta_path(site, version);
                if !meta_path.exists() {
                    // Without cleanup this may be another process's upload
                    // in progress (model file first, metadata last).
                    if cleanup {
                        tracing::info!(file = %path.display(), "removing model file of an interrupted upload");
                        let _ = fs::remove_file(path);
                    }
                    continue;
                }
                match self.check_version(site, version) {
                    Ok(meta) => {
                        entry.versions.insert(version, meta);
                    }
                    Err(e) => self.problems.push(Problem {
                        site: site.to_string(),
                        version: Some(version),
                        detail: e.to_string(),
                    }),
                }
            }
        }
        entry.state.next_version = entry.state.next_version.max(max_seen + 1).max(1);
        if let Some(a) = entry.state.active {
            if !entry.versions.contains_key(&a) {
                self.problems.push(Problem {
                    site: site.to_string(),
                    version: Some(a),
                    detail: "the active version is missing or corrupt; the site has no model"
                        .into(),
                });
            }
        }
        Ok(entry)
    }

    /// Reads a version's metadata and verifies the model bytes against its checksum.
    fn check_version(&self, site: &str, version: u64) -> Result<VersionMeta, RegistryError> {
        let meta_path = self.meta_path(site, version);
        let text = fs::read_to_string(&meta_path).map_err(io_err(&meta_path))?;
        let meta: VersionMeta =
            serde_json::from_str(&text).map_err(|e| RegistryError::BadMetadata {
                path: meta_path.clone(),
                detail: e.to_string(),
            })?;
        self.verify_bytes(site, version, &meta)?;
        Ok(meta)
    }

    fn verify_bytes(
        &self,
        site: &str,
        version: u64,
        meta: &VersionMeta,
    ) -> Result<Vec<u8>, RegistryError> {
        let path = self.model_path(site, version);
        let bytes = fs::read(&path).map_err(io_err(&path))?;
        let corrupt = |detail: String| RegistryError::Corrupt {
            site: site.to_string(),
            version,
            detail,
        };
        if bytes.len() as u64 != meta.size {
            return Err(corrupt(format!(
                "size {} bytes, recorded {}",
                bytes.len(),
                meta.size
            )));
        }
        let sum = sha256_hex(&bytes);
        if sum != meta.sha256 {
            return Err(corrupt(format!("sha256 {sum}, recorded {}", meta.sha256)));
        }
        Ok(bytes)
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Where uploads are received (see [`INCOMING_DIR`]); on the registry's
    /// file system.
    pub fn incoming_dir(&self) -> PathBuf {
        self.root.join(INCOMING_DIR)
    }

    /// Problems found when the registry was opened (corrupt files, dangling active versions).
    pub fn problems(&self) -> &[Problem] {
        &self.problems
    }

    /// Re-reads one site from disk (another process sharing the folder may
    /// have stored, activated or deleted a version), without the clean-up
    /// [`Registry::open`] does: read-only, safe while other processes write.
    /// A site whose folder is gone is forgotten. Returns whether the site exists.
    pub fn refresh_site(&mut self, site: &str) -> Result<bool, RegistryError> {
        validate_site_id(site)?;
        self.problems.retain(|p| p.site != site);
        if !self.site_dir(site).is_dir() {
            self.sites.remove(site);
            return Ok(false);
        }
        let entry = self.scan_site(site, false)?;
        self.sites.insert(site.to_string(), entry);
        Ok(true)
    }

    /// Re-lists the root's site folders (read-only, see
    /// [`Registry::refresh_site`]): new sites are scanned, vanished ones
    /// forgotten, known ones kept as they are. Returns the sites added.
    pub fn refresh_sites(&mut self) -> Result<Vec<String>, RegistryError> {
        let entries = fs::read_dir(&self.root).map_err(io_err(&self.root))?;
        let on_disk: std::collections::BTreeSet<String> = entries
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .filter_map(|e| e.file_name().to_str().map(str::to_string))
            .filter(|n| n != INCOMING_DIR && validate_site_id(n).is_ok())
            .collect();
        self.sites.retain(|s, _| on_disk.contains(s));
        let mut added = Vec::new();
        for site in on_disk {
            if !self.sites.contains_key(&site) {
                let entry = self.scan_site(&site, false)?;
                self.sites.insert(site.clone(), entry);
                added.push(site);
            }
        }
        Ok(added)
    }

    /// Known site ids, sorted.
    pub fn sites(&self) -> Vec<String> {
        self.sites.keys().cloned().collect()
    }

    /// A site's stored versions, oldest first.
    pub fn versions(&self, site: &str) -> Result<Vec<VersionMeta>, RegistryError> {
        let e = self
            .sites
            .get(site)
            .ok_or_else(|| RegistryError::UnknownSite(site.to_string()))?;
        Ok(e.versions.values().cloned().collect())
    }

    pub fn version(&self, site: &str, version: u64) -> Result<VersionMeta, RegistryError> {
        let e = self
            .sites
            .get(site)
            .ok_or_else(|| RegistryError::UnknownSite(site.to_string()))?;
        e.versions
            .get(&version)
            .cloned()
            .ok_or_else(|| RegistryError::UnknownVersion {
                site: site.to_string(),
                version,
            })
    }

    /// The active version of a site, if it has one that is intact.
    pub fn active(&self, site: &str) -> Option<VersionMeta> {
        let e = self.sites.get(site)?;
        e.state.active.and_then(|v| e.versions.get(&v).cloned())
    }

    /// The version `site.json` names as active, whether or not it is intact
    /// (compare [`Registry::active`], which is `None` for a corrupt one).
    pub fn recorded_active(&self, site: &str) -> Option<u64> {
        self.sites.get(site)?.state.active
    }

    /// The stored version of `site` whose file has this sha256, if any (the
    /// newest when several have).
    pub fn find_by_sha256(&self, site: &str, sha256: &str) -> Option<VersionMeta> {
        let e = self.sites.get(site)?;
        e.versions
            .values()
            .rev()
            .find(|m| m.sha256.eq_ignore_ascii_case(sha256))
            .cloned()
    }

    /// The model file of a version, re-verified against its checksum.
    pub fn read_model(&self, site: &str, version: u64) -> Result<Vec<u8>, RegistryError> {
        let meta = self.version(site, version)?;
        self.verify_bytes(site, version, &meta)
    }

    fn write_state(&self, site: &str, state: &SiteState) -> Result<(), RegistryError> {
        let path = self.site_dir(site).join("site.json");
        let text = serde_json::to_vec_pretty(state).map_err(|e| RegistryError::BadMetadata {
            path: path.clone(),
            detail: e.to_string(),
        })?;
        atomic_write(&path, &text)
    }

    /// Stores a new version of a site's model (already validated by the caller)
    /// and returns its metadata. Does not change the active version.
    pub fn put(
        &mut self,
        site: &str,
        bytes: &[u8],
        uploaded_by: &str,
        config: serde_json::Value,
        training: Option<serde_json::Value>,
    ) -> Result<VersionMeta, RegistryError> {
        validate_site_id(site)?;
        let mut state = self.sites.get(site).map(|e| e.state).unwrap_or(SiteState {
            active: None,
            next_version: 1,
        });
        let version = state.next_version.max(1);
        state.next_version = version + 1;
        // Reserve the number first so a crash never reuses it for other bytes.
        self.write_state(site, &state)?;
        let meta = VersionMeta {
            site: site.to_string(),
            version,
            sha256: sha256_hex(bytes),
            size: bytes.len() as u64,
            uploaded_at: now_secs(),
            uploaded_by: uploaded_by.to_string(),
            config,
            training,
        };
        atomic_write(&self.model_path(site, version), bytes)?;
        let meta_json =
            serde_json::to_vec_pretty(&meta).map_err(|e| RegistryError::BadMetadata {
                path: self.meta_path(site, version),
                detail: e.to_string(),
            })?;
        atomic_write(&self.meta_path(site, version), &meta_json)?;
        let entry = self.sites.entry(site.to_string()).or_default();
        entry.state = state;
        entry.versions.insert(version, meta.clone());
        tracing::info!(site, version, sha256 = %meta.sha256, size = meta.size, "stored model version");
        Ok(meta)
    }

    /// Makes `version` the site's active model (also how to roll back).
    pub fn activate(&mut self, site: &str, version: u64) -> Result<VersionMeta, RegistryError> {
        let meta = self.version(site, version)?;
        self.verify_bytes(site, version, &meta)?;
        let mut state = self.sites.get(site).map(|e| e.state).unwrap_or_default();
        state.active = Some(version);
        self.write_state(site, &state)?;
        if let Some(e) = self.sites.get_mut(site) {
            e.state = state;
        }
        tracing::info!(site, version, "activated model version");
        Ok(meta)
    }

    /// Deletes a stored version; refused for the active one.
    pub fn delete(&mut self, site: &str, version: u64) -> Result<(), RegistryError> {
        self.version(site, version)?;
        if self.sites.get(site).and_then(|e| e.state.active) == Some(version) {
            return Err(RegistryError::VersionActive {
                site: site.to_string(),
                version,
            });
        }
        // Metadata first: without it the version no longer exists, even if the
        // model file's removal is interrupted (open() then cleans it up).
        let meta = self.meta_path(site, version);
        fs::remove_file(&meta).map_err(io_err(&meta))?;
        let model = self.model_path(site, version);
        fs::remove_file(&model).map_err(io_err(&model))?;
        if let Some(e) = self.sites.get_mut(site) {
            e.versions.remove(&version);
        }
        tracing::info!(site, version, "deleted model version");
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn put(reg: &mut Registry, site: &str, bytes: &[u8]) -> VersionMeta {
        reg.put(
            site,
            bytes,
            "ops",
            serde_json::json!({"variant": "fusionloc"}),
            None,
        )
        .unwrap()
    }

    #[test]
    fn versions_activate_delete_and_persist() {
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        assert_eq!(put(&mut reg, "cafe-1", b"model one").version, 1);
        assert_eq!(put(&mut reg, "cafe-1", b"model two").version, 2);
        assert!(reg.active("cafe-1").is_none());
        reg.activate("cafe-1", 2).unwrap();
        assert!(matches!(
            reg.delete("cafe-1", 2),
            Err(RegistryError::VersionActive { .. })
        ));
        reg.delete("cafe-1", 1).unwrap();
        assert_eq!(put(&mut reg, "cafe-1", b"model three").version, 3);
        drop(reg);

        let reg = Registry::open(dir.path()).unwrap();
        assert!(reg.problems().is_empty());
        assert_eq!(reg.sites(), vec!["cafe-1".to_string()]);
        let vs: Vec<u64> = reg
            .versions("cafe-1")
            .unwrap()
            .iter()
            .map(|v| v.version)
            .collect();
        assert_eq!(vs, vec![2, 3]);
        assert_eq!(reg.active("cafe-1").unwrap().version, 2);
        assert_eq!(reg.read_model("cafe-1", 3).unwrap(), b"model three");
    }

    #[test]
    fn corrupt_file_is_reported_and_other_sites_still_load() {
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        put(&mut reg, "a", b"aaaa");
        put(&mut reg, "b", b"bbbb");
        reg.activate("a", 1).unwrap();
        reg.activate("b", 1).unwrap();
        drop(reg);
        fs::write(dir.path().join("a/versions/000001.safetensors"), b"aaab").unwrap();
        let reg = Registry::open(dir.path()).unwrap();
        assert!(reg.active("a").is_none());
        assert_eq!(reg.active("b").unwrap().version, 1);
        assert!(reg.problems().iter().any(|p| p.site == "a"));
    }

    #[test]
    fn interrupted_upload_leaves_no_version() {
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        put(&mut reg, "s", b"one");
        reg.activate("s", 1).unwrap();
        drop(reg);
        // A crash after the model file but before its metadata, plus a stray temp file.
        let v = dir.path().join("s/versions");
        fs::write(v.join("000002.safetensors"), b"half").unwrap();
        fs::write(v.join(".tmp-1-000003.safetensors"), b"partial").unwrap();
        // A streamed upload cut off by kill -9.
        let incoming = dir.path().join(INCOMING_DIR);
        fs::create_dir_all(&incoming).unwrap();
        fs::write(incoming.join(".tmp-abc.upload"), b"half a model").unwrap();
        // kill -9 while site.json was being replaced.
        let stale_state = dir.path().join("s/.tmp-77-0-site.json");
        fs::write(&stale_state, b"{\"act").unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        assert_eq!(reg.versions("s").unwrap().len(), 1);
        assert_eq!(reg.active("s").unwrap().version, 1);
        assert!(!v.join("000002.safetensors").exists());
        assert!(!v.join(".tmp-1-000003.safetensors").exists());
        assert!(
            !stale_state.exists(),
            "stale site.json temp file left behind"
        );
        assert_eq!(fs::read_dir(&incoming).unwrap().count(), 0);
        assert_eq!(reg.sites(), vec!["s".to_string()]);
        // The interrupted number is not reused for different bytes.
        assert_eq!(put(&mut reg, "s", b"new").version, 3);
    }

    #[test]
    fn site_ids_are_checked() {
        for bad in ["", "a/b", "..", "a b", &"x".repeat(65)] {
            assert!(validate_site_id(bad).is_err(), "{bad:?}");
        }
        validate_site_id("set01_cafe-2").unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        assert!(reg
            .put("../x", b"m", "ops", serde_json::Value::Null, None)
            .is_err());
        assert!(matches!(
            reg.versions("nope"),
            Err(RegistryError::UnknownSite(_))
        ));
        assert!(matches!(
            reg.activate("nope", 1),
            Err(RegistryError::UnknownSite(_))
        ));
    }

    #[test]
    fn a_second_handle_sees_the_first_ones_writes_after_a_refresh() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = Registry::open(dir.path()).unwrap();
        let mut b = Registry::open(dir.path()).unwrap();
        put(&mut a, "cafe", b"one");
        assert!(b.sites().is_empty());
        assert_eq!(b.refresh_sites().unwrap(), vec!["cafe".to_string()]);
        assert_eq!(b.versions("cafe").unwrap().len(), 1);
        put(&mut a, "cafe", b"two");
        a.activate("cafe", 2).unwrap();
        assert_eq!(b.active("cafe"), None, "b has not looked yet");
        assert!(b.refresh_site("cafe").unwrap());
        assert_eq!(b.active("cafe").map(|m| m.version), Some(2));
        // A model file without metadata may be another writer's upload in
        // progress: a refresh leaves it alone, only open() cleans it up.
        let pending = dir.path().join("cafe/versions/000009.safetensors");
        std::fs::write(&pending, b"half").unwrap();
        b.refresh_site("cafe").unwrap();
        assert!(pending.exists());
        assert_eq!(b.versions("cafe").unwrap().len(), 2);
        std::fs::remove_dir_all(dir.path().join("cafe")).unwrap();
        assert!(!b.refresh_site("cafe").unwrap());
        assert!(b.sites().is_empty());
    }
}
