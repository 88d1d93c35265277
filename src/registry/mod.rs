//! The durable per-site model registry, on an [`object_store`] store: a
//! local folder (the default) or an S3-compatible bucket shared by a fleet
//! of servers ([`Location`]).
//!
//! Layout (keys under the root folder or the bucket's prefix):
//!
//! ```text
//! <site>/site.json                    the site's manifest {"active": 3, "next_version": 5}
//! <site>/versions/000003.safetensors  the model file, byte for byte as uploaded
//! <site>/versions/000003.json         VersionMeta (sha256, size, summaries, who, when)
//! ```
//!
//! Consistency with several writers (servers sharing one store):
//! - the manifest is only changed by read-modify-write under a
//!   compare-and-swap: on S3 a `PUT` with `If-Match: <ETag>` (object_store's
//!   `PutMode::Update`), `If-None-Match: *` for a site's first manifest; on a
//!   local folder under an exclusive `flock` of `<site>/.lock`. A writer that
//!   lost the race reads again and retries, so no activation and no version
//!   number is lost;
//! - a version number is reserved in the manifest (`next_version`) before
//!   its files are written, and the files are written with `PutMode::Create`
//!   (`If-None-Match: *`), so a number is never used twice, not even after
//!   a crash;
//! - a version exists once its `.json` is in place: the model file is
//!   written first, the metadata last.
//!
//! Every object is written whole (S3 `PUT`; locally a temporary file renamed
//! into place and fsynced), so a crash, even `kill -9`, leaves the old or the
//! new object. On open of a local folder, temporary files and model files
//! without metadata (interrupted uploads) are removed and every model's
//! checksum is verified; on S3 open checks sizes only (reading every model
//! of a thousand sites at start-up is what lazy loading avoids) and model
//! files without metadata are removed once an hour old. A model whose bytes
//! no longer match the recorded sha256 is reported as corrupt and never
//! handed out ([`Registry::read_model`] re-verifies every read); other sites
//! are unaffected.
//!
//! The registry is a blocking API (like `std::fs`); its store I/O runs on a
//! small runtime of its own (see `store`). Queries about sites and versions
//! answer from an in-memory index and do no I/O; [`Registry::refresh_site`]
//! and [`Registry::refresh`] re-read the store for what other servers wrote.
//!
//! The registry stores bytes and metadata only; checking that a file is a
//! valid model is the caller's job (the admin API validates before `put`).

mod store;

pub use store::{Location, LocationError};

use bytes::Bytes;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use store::Store;

/// Longest site id accepted.
pub const MAX_SITE_ID_LEN: usize = crate::proto::keys::MAX_ID_LEN;

/// Folder under a local registry's root where uploads are received before
/// they are validated and stored; emptied at start-up (not a site: ids
/// cannot start with a dot).
pub const INCOMING_DIR: &str = ".incoming";

/// Model files without metadata on a shared store younger than this may be
/// an upload in progress on another server and are left alone.
const ORPHAN_AGE: std::time::Duration = std::time::Duration::from_secs(3600);

#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    #[error("registry I/O on {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The object store failed (network, permissions, ...).
    #[error("registry store {location}: {source}")]
    Store {
        location: String,
        source: object_store::Error,
    },
    /// The store ignores conditional writes, so versions could collide
    /// between servers.
    #[error("registry store {0} does not honour conditional writes (If-None-Match / If-Match); several servers could overwrite each other's versions")]
    NoConditionalWrites(String),
    #[error("invalid site id '{0}': use 1-64 characters from A-Z a-z 0-9 _ -")]
    InvalidSiteId(String),
    #[error("unknown site '{0}'")]
    UnknownSite(String),
    #[error("site '{site}' has no version {version}")]
    UnknownVersion { site: String, version: u64 },
    #[error("version {version} is active for site '{site}'; activate another version first")]
    VersionActive { site: String, version: u64 },
    #[error("site '{site}' version {version} is corrupt in the store: {detail}")]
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
    // Echoed in replies and logs: keep an absurdly long id short.
    crate::proto::keys::validate_id(site)
        .map_err(|_| RegistryError::InvalidSiteId(crate::proto::keys::shown_id(site)))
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

/// A site's manifest (`site.json`).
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
/// mutex to share it within a process (other processes are covered by the
/// store's compare-and-swap, see the module docs).
#[derive(Debug)]
pub struct Registry {
    store: Arc<Store>,
    sites: BTreeMap<String, SiteEntry>,
    problems: Vec<Problem>,
    incoming: PathBuf,
}

#[derive(Debug, Default, Clone)]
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
    #[cfg(test)]
    crate::passes::record("hash", bytes.len());
    hex::encode(Sha256::digest(bytes))
}

/// Whether a file name is what an interrupted write left: our own
/// temporary files (`.tmp-<pid>-<n>-site.json`) and the local object
/// store's staging files (`000003.safetensors#1`).
fn is_leftover(name: &str) -> bool {
    name.starts_with(crate::fsutil::TMP_PREFIX) || name.contains('#')
}

/// Removes what an interrupted write left in `dir` (a `kill -9` between
/// create and rename).
fn remove_tmp_files(dir: &Path) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    for e in entries.filter_map(|e| e.ok()) {
        let leftover = e.file_name().to_str().is_some_and(is_leftover);
        if leftover && e.path().is_file() {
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

fn model_rel(site: &str, version: u64) -> String {
    format!("{site}/versions/{version:06}.safetensors")
}

fn meta_rel(site: &str, version: u64) -> String {
    format!("{site}/versions/{version:06}.json")
}

fn state_rel(site: &str) -> String {
    format!("{site}/site.json")
}

/// How a site scan treats what it finds.
#[derive(Debug, Clone, Copy)]
struct ScanMode {
    /// Read every model and check its sha256 (else sizes only).
    verify_checksums: bool,
    /// Remove model files without metadata (older than this; zero: all).
    remove_orphans: Option<std::time::Duration>,
}

/// One site as found in the store, with its problems.
async fn scan_site(
    store: &Store,
    site: &str,
    mode: ScanMode,
) -> Result<(SiteEntry, Vec<Problem>), RegistryError> {
    let se = |source| RegistryError::Store {
        location: store.location.clone(),
        source,
    };
    let mut entry = SiteEntry::default();
    let mut problems = Vec::new();
    let problem = |version: Option<u64>, detail: String| Problem {
        site: site.to_string(),
        version,
        detail,
    };
    if let Some(m) = store.get(&store.key(&state_rel(site))).await.map_err(se)? {
        match serde_json::from_slice::<SiteState>(&m.bytes) {
            Ok(s) => entry.state = s,
            Err(e) => problems.push(problem(
                None,
                format!("site.json unreadable ({e}); no active version"),
            )),
        }
    }
    let objects = store.list(&format!("{site}/versions")).await.map_err(se)?;
    let mut models: BTreeMap<u64, object_store::ObjectMeta> = BTreeMap::new();
    let mut metas: BTreeMap<u64, object_store::ObjectMeta> = BTreeMap::new();
    for o in objects {
        let Some(name) = o.location.filename() else {
            continue;
        };
        if is_leftover(name) {
            continue;
        }
        let (stem, is_model) = match name.strip_suffix(".safetensors") {
            Some(stem) => (stem, true),
            None => match name.strip_suffix(".json") {
                Some(stem) => (stem, false),
                None => continue,
            },
        };
        let Ok(version) = stem.parse::<u64>() else {
            continue;
        };
        if is_model {
            models.insert(version, o);
        } else {
            metas.insert(version, o);
        }
    }
    let max_seen = models
        .keys()
        .chain(metas.keys())
        .max()
        .copied()
        .unwrap_or(0);
    for (version, obj) in &models {
        let version = *version;
        if !metas.contains_key(&version) {
            let age = (now_secs() as i64).saturating_sub(obj.last_modified.timestamp());
            if mode
                .remove_orphans
                .is_some_and(|min| age >= min.as_secs() as i64)
            {
                tracing::info!(
                    site,
                    version,
                    "removing model file of an interrupted upload"
                );
                store.delete(&obj.location).await.map_err(se)?;
            }
            continue;
        }
        match check_version(store, site, version, obj.size, mode.verify_checksums).await {
            Ok(meta) => {
                entry.versions.insert(version, meta);
            }
            Err(e) => problems.push(problem(Some(version), e.to_string())),
        }
    }
    for version in metas.keys() {
        if !models.contains_key(version) {
            problems.push(problem(
                Some(*version),
                "metadata without a model file".into(),
            ));
        }
    }
    entry.state.next_version = entry.state.next_version.max(max_seen + 1).max(1);
    if let Some(a) = entry.state.active {
        if !entry.versions.contains_key(&a) {
            problems.push(problem(
                Some(a),
                "the active version is missing or corrupt; the site has no model".into(),
            ));
        }
    }
    Ok((entry, problems))
}

/// Reads a version's metadata and checks the model's size (and, with
/// `verify`, its checksum).
async fn check_version(
    store: &Store,
    site: &str,
    version: u64,
    size: u64,
    verify: bool,
) -> Result<VersionMeta, RegistryError> {
    let rel = meta_rel(site, version);
    let bad = |detail: String| RegistryError::BadMetadata {
        path: PathBuf::from(&rel),
        detail,
    };
    let text = store
        .get(&store.key(&rel))
        .await
        .map_err(|source| RegistryError::Store {
            location: store.location.clone(),
            source,
        })?
        .ok_or_else(|| bad("vanished".into()))?;
    let meta: VersionMeta = serde_json::from_slice(&text.bytes).map_err(|e| bad(e.to_string()))?;
    if size != meta.size {
        return Err(RegistryError::Corrupt {
            site: site.to_string(),
            version,
            detail: format!("size {size} bytes, recorded {}", meta.size),
        });
    }
    if verify {
        read_verified(store, site, version, &meta).await?;
    }
    Ok(meta)
}

/// A model file, checked against its metadata.
async fn read_verified(
    store: &Store,
    site: &str,
    version: u64,
    meta: &VersionMeta,
) -> Result<Bytes, RegistryError> {
    let corrupt = |detail: String| RegistryError::Corrupt {
        site: site.to_string(),
        version,
        detail,
    };
    let bytes = store
        .get(&store.key(&model_rel(site, version)))
        .await
        .map_err(|source| RegistryError::Store {
            location: store.location.clone(),
            source,
        })?
        .ok_or_else(|| corrupt("the model file is missing".into()))?
        .bytes;
    if bytes.len() as u64 != meta.size {
        return Err(corrupt(format!(
            "size {} bytes, recorded {}",
            bytes.len(),
            meta.size
        )));
    }
    #[cfg(test)]
    crate::passes::record("read", bytes.len());
    let sum = sha256_hex(&bytes);
    if sum != meta.sha256 {
        return Err(corrupt(format!("sha256 {sum}, recorded {}", meta.sha256)));
    }
    Ok(bytes)
}

/// Checks that the store refuses to overwrite with `If-None-Match: *` (a
/// store that ignores it would let two servers write the same version).
async fn probe_conditional_writes(store: &Store) -> Result<(), RegistryError> {
    let se = |source| RegistryError::Store {
        location: store.location.clone(),
        source,
    };
    let key = store.key(&format!(
        "_probe/{}-{:016x}",
        std::process::id(),
        rand::random::<u64>()
    ));
    let first = store
        .put_new(&key, Bytes::from_static(b"1"))
        .await
        .map_err(se)?;
    let second = store
        .put_new(&key, Bytes::from_static(b"2"))
        .await
        .map_err(se)?;
    store.delete(&key).await.map_err(se)?;
    if first && !second {
        Ok(())
    } else {
        Err(RegistryError::NoConditionalWrites(store.location.clone()))
    }
}

/// Runs registry I/O on the store's runtime.
fn run<T: Send + 'static>(
    store: &Store,
    fut: impl std::future::Future<Output = Result<T, RegistryError>> + Send + 'static,
) -> Result<T, RegistryError> {
    store::block_on(fut).map_err(|source| RegistryError::Io {
        path: PathBuf::from(&store.location),
        source,
    })?
}

impl Registry {
    /// Opens (creating if needed) the local registry folder `root`, cleaning
    /// up interrupted writes and verifying every stored model's checksum.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self, RegistryError> {
        Self::open_at(&Location::Local(root.into()))
    }

    /// Opens the registry at `location`: a local folder as
    /// [`Registry::open`]; an S3 bucket configured from the `AWS_*`
    /// environment variables (after checking that it honours conditional
    /// writes).
    pub fn open_at(location: &Location) -> Result<Self, RegistryError> {
        match location {
            Location::Local(root) => {
                fs::create_dir_all(root).map_err(io_err(root))?;
                let incoming = root.join(INCOMING_DIR);
                remove_tmp_files(&incoming);
                let store = Store::local(root).map_err(|source| RegistryError::Store {
                    location: location.to_string(),
                    source,
                })?;
                Self::open_with(
                    store,
                    incoming,
                    ScanMode {
                        verify_checksums: true,
                        remove_orphans: Some(std::time::Duration::ZERO),
                    },
                )
            }
            Location::S3 { bucket, prefix } => {
                let store =
                    Store::s3_from_env(bucket, prefix).map_err(|source| RegistryError::Store {
                        location: location.to_string(),
                        source,
                    })?;
                Self::open_remote(store)
            }
        }
    }

    /// Opens a registry on any object store (under `prefix`), e.g. an S3
    /// client built in code; `name` is how errors and logs call it. The
    /// store must honour conditional writes (checked).
    pub fn open_store(
        store: Arc<dyn object_store::ObjectStore>,
        prefix: &str,
        name: &str,
    ) -> Result<Self, RegistryError> {
        Self::open_remote(Store::from_object_store(store, prefix, name.to_string()))
    }

    fn open_remote(store: Store) -> Result<Self, RegistryError> {
        let s = Arc::new(store.clone());
        run(&store, async move { probe_conditional_writes(&s).await })?;
        let incoming = std::env::temp_dir().join("fusionloc-incoming");
        fs::create_dir_all(&incoming).map_err(io_err(&incoming))?;
        Self::open_with(
            store,
            incoming,
            ScanMode {
                verify_checksums: false,
                remove_orphans: Some(ORPHAN_AGE),
            },
        )
    }

    fn open_with(store: Store, incoming: PathBuf, mode: ScanMode) -> Result<Self, RegistryError> {
        if let Some(root) = &store.local_root {
            // Local housekeeping the object store does not see: temporary
            // files of interrupted writes beside the manifests and models.
            if let Ok(entries) = fs::read_dir(root) {
                for e in entries.filter_map(|e| e.ok()) {
                    if e.path().is_dir() {
                        remove_tmp_files(&e.path());
                        remove_tmp_files(&e.path().join("versions"));
                    }
                }
            }
        }
        let mut reg = Registry {
            store: Arc::new(store),
            sites: BTreeMap::new(),
            problems: Vec::new(),
            incoming,
        };
        reg.rescan(mode)?;
        for p in &reg.problems {
            tracing::error!(site = %p.site, version = ?p.version, detail = %p.detail, "registry problem");
        }
        Ok(reg)
    }

    fn rescan(&mut self, mode: ScanMode) -> Result<(), RegistryError> {
        let store = self.store.clone();
        let found = run(&self.store, async move {
            let se = |source| RegistryError::Store {
                location: store.location.clone(),
                source,
            };
            let mut names = store.top_dirs().await.map_err(se)?;
            names.sort();
            let mut out = Vec::new();
            for site in names {
                if site.starts_with('.') || site == "_probe" {
                    continue;
                }
                if validate_site_id(&site).is_err() {
                    tracing::warn!(folder = %site, "ignoring registry folder that is not a valid site id");
                    continue;
                }
                let scanned = scan_site(&store, &site, mode).await?;
                out.push((site, scanned));
            }
            Ok(out)
        })?;
        self.sites.clear();
        self.problems.clear();
        for (site, (entry, problems)) in found {
            self.problems.extend(problems);
            self.sites.insert(site, entry);
        }
        Ok(())
    }

    /// Re-reads every site from the store (sites and versions other servers
    /// added, activations they made). Checks sizes, not checksums.
    pub fn refresh(&mut self) -> Result<(), RegistryError> {
        self.rescan(ScanMode {
            verify_checksums: false,
            remove_orphans: None,
        })
    }

    /// Re-lists the store's sites (read-only, like [`Registry::refresh`],
    /// which it calls): picks up sites other servers created and forgets
    /// vanished ones. Returns the sites that were not known before.
    pub fn refresh_sites(&mut self) -> Result<Vec<String>, RegistryError> {
        let before: std::collections::BTreeSet<String> = self.sites.keys().cloned().collect();
        self.refresh()?;
        Ok(self
            .sites
            .keys()
            .filter(|s| !before.contains(*s))
            .cloned()
            .collect())
    }

    /// Re-reads one site from the store (its manifest and versions); a site
    /// the store does not have is dropped from the index. Read-only: safe
    /// while other servers write. Returns whether the store has the site.
    pub fn refresh_site(&mut self, site: &str) -> Result<bool, RegistryError> {
        validate_site_id(site)?;
        let store = self.store.clone();
        let name = site.to_string();
        let (entry, problems) = run(&self.store, async move {
            let mode = ScanMode {
                verify_checksums: false,
                remove_orphans: None,
            };
            scan_site(&store, &name, mode).await
        })?;
        self.problems.retain(|p| p.site != site);
        self.problems.extend(problems);
        if entry.versions.is_empty() && entry.state == SiteState::default().with_next(1) {
            self.sites.remove(site);
            Ok(false)
        } else {
            self.sites.insert(site.to_string(), entry);
            Ok(true)
        }
    }

    /// Where the registry is (`file://...`, `s3://...`).
    pub fn location(&self) -> &str {
        &self.store.location
    }

    /// The local folder, for a local registry.
    pub fn root(&self) -> Option<&Path> {
        self.store.local_root.as_deref()
    }

    /// Where uploads are received (see [`INCOMING_DIR`]): beside a local
    /// registry, in the system's temporary folder for a remote one.
    pub fn incoming_dir(&self) -> PathBuf {
        self.incoming.clone()
    }

    /// Problems found when the registry was opened or last refreshed
    /// (corrupt files, dangling active versions).
    pub fn problems(&self) -> &[Problem] {
        &self.problems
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

    /// The model file of a version, read from the store and re-verified
    /// against its checksum. Blocking.
    pub fn read_model(&self, site: &str, version: u64) -> Result<Vec<u8>, RegistryError> {
        self.model_reader(site, version)?.read()
    }

    /// What [`Registry::read_model`] reads, to read later without holding
    /// the registry (e.g. its mutex) during the transfer.
    pub fn model_reader(&self, site: &str, version: u64) -> Result<ModelReader, RegistryError> {
        Ok(ModelReader {
            meta: self.version(site, version)?,
            store: self.store.clone(),
        })
    }

    /// Changes the site's manifest atomically against every other writer
    /// (see the module docs); returns the manifest as stored.
    fn update_state<F>(&self, site: &str, f: F) -> Result<SiteState, RegistryError>
    where
        F: Fn(&mut SiteState) -> Result<(), RegistryError> + Send + Sync + 'static,
    {
        let store = self.store.clone();
        let key = store.key(&state_rel(site));
        let rel = state_rel(site);
        let stored = run(&self.store, async move {
            let r = store
                .update(&key, |current| {
                    // An unreadable manifest counts as none (its problem was
                    // reported at open); the numbers seen stay reserved
                    // through `f`'s floor.
                    let mut st = current
                        .and_then(|b| serde_json::from_slice::<SiteState>(b).ok())
                        .unwrap_or_default();
                    f(&mut st)?;
                    serde_json::to_vec_pretty(&st)
                        .map(Bytes::from)
                        .map_err(|e| RegistryError::BadMetadata {
                            path: PathBuf::from(&rel),
                            detail: e.to_string(),
                        })
                })
                .await
                .map_err(|source| RegistryError::Store {
                    location: store.location.clone(),
                    source,
                })?;
            r
        })?;
        serde_json::from_slice(&stored).map_err(|e| RegistryError::BadMetadata {
            path: PathBuf::from(state_rel(site)),
            detail: e.to_string(),
        })
    }

    /// Stores a new version of a site's model (already validated by the caller)
    /// and returns its metadata. Does not change the active version. Safe
    /// with other servers storing versions of the same site at once: each
    /// gets its own number. Blocking.
    pub fn put(
        &mut self,
        site: &str,
        bytes: &[u8],
        uploaded_by: &str,
        config: serde_json::Value,
        training: Option<serde_json::Value>,
    ) -> Result<VersionMeta, RegistryError> {
        self.put_hashed(
            site,
            Bytes::copy_from_slice(bytes),
            sha256_hex(bytes),
            uploaded_by,
            config,
            training,
        )
    }

    /// [`Self::put`] of bytes the caller owns and has hashed already
    /// (`sha256`: their hex sha256, recorded as it is): no copy, no second
    /// pass over them.
    pub fn put_hashed(
        &mut self,
        site: &str,
        payload: Bytes,
        sha256: String,
        uploaded_by: &str,
        config: serde_json::Value,
        training: Option<serde_json::Value>,
    ) -> Result<VersionMeta, RegistryError> {
        validate_site_id(site)?;
        let floor = self
            .sites
            .get(site)
            .map_or(1, |e| e.state.next_version.max(1));
        let mut meta = VersionMeta {
            site: site.to_string(),
            version: 0,
            sha256,
            size: payload.len() as u64,
            uploaded_at: now_secs(),
            uploaded_by: uploaded_by.to_string(),
            config,
            training,
        };
        let mut state;
        let mut tries = 0;
        loop {
            // Reserve the number first so a crash never reuses it for other bytes.
            state = self.update_state(site, move |st| {
                let v = st.next_version.max(floor).max(1);
                st.next_version = v + 1;
                Ok(())
            })?;
            let version = state.next_version - 1;
            let store = self.store.clone();
            let key = store.key(&model_rel(site, version));
            let p = payload.clone();
            let created = run(&self.store, async move {
                store
                    .put_new(&key, p)
                    .await
                    .map_err(|source| RegistryError::Store {
                        location: store.location.clone(),
                        source,
                    })
            })?;
            if created {
                meta.version = version;
                break;
            }
            // A model file at a reserved number: what a crashed upload left
            // (the manifest was written elsewhere without it). Take the next.
            tries += 1;
            if tries > 8 {
                return Err(RegistryError::Store {
                    location: self.store.location.clone(),
                    source: object_store::Error::Generic {
                        store: "registry",
                        source: format!("site {site}: no free version number").into(),
                    },
                });
            }
        }
        let version = meta.version;
        let meta_json =
            serde_json::to_vec_pretty(&meta).map_err(|e| RegistryError::BadMetadata {
                path: PathBuf::from(meta_rel(site, version)),
                detail: e.to_string(),
            })?;
        let store = self.store.clone();
        let key = store.key(&meta_rel(site, version));
        let created = run(&self.store, async move {
            store
                .put_new(&key, Bytes::from(meta_json))
                .await
                .map_err(|source| RegistryError::Store {
                    location: store.location.clone(),
                    source,
                })
        })?;
        if !created {
            return Err(RegistryError::Corrupt {
                site: site.to_string(),
                version,
                detail: "metadata for a version this server reserved is already there".into(),
            });
        }
        let entry = self.sites.entry(site.to_string()).or_default();
        entry.state.next_version = entry.state.next_version.max(state.next_version);
        entry.state.active = state.active;
        entry.versions.insert(version, meta.clone());
        tracing::info!(site, version, sha256 = %meta.sha256, size = meta.size, "stored model version");
        Ok(meta)
    }

    /// Makes `version` the site's active model (also how to roll back). The
    /// version's bytes are verified first. Blocking.
    pub fn activate(&mut self, site: &str, version: u64) -> Result<VersionMeta, RegistryError> {
        self.activate_checked(site, version, true)
    }

    /// [`Self::activate`] without reading the version's bytes back, for a
    /// caller that has just verified them: it stored them with the sha256
    /// it computed as they arrived ([`Self::put_hashed`]), or read them
    /// through a [`ModelReader`] (which checks size and sha256). Blocking.
    pub fn activate_verified(
        &mut self,
        site: &str,
        version: u64,
    ) -> Result<VersionMeta, RegistryError> {
        self.activate_checked(site, version, false)
    }

    fn activate_checked(
        &mut self,
        site: &str,
        version: u64,
        read_back: bool,
    ) -> Result<VersionMeta, RegistryError> {
        if self.version(site, version).is_err() && validate_site_id(site).is_ok() {
            // Perhaps another server stored it.
            self.refresh_site(site)?;
        }
        let meta = self.version(site, version)?;
        if read_back {
            self.read_model(site, version)?;
        }
        let state = self.update_state(site, move |st| {
            st.active = Some(version);
            st.next_version = st.next_version.max(version + 1);
            Ok(())
        })?;
        if let Some(e) = self.sites.get_mut(site) {
            e.state = state;
        }
        tracing::info!(site, version, "activated model version");
        Ok(meta)
    }

    /// Deletes a stored version; refused for the active one (as the store
    /// records it now, whoever activated it). Blocking.
    pub fn delete(&mut self, site: &str, version: u64) -> Result<(), RegistryError> {
        self.version(site, version)?;
        let name = site.to_string();
        let state = self.update_state(site, move |st| {
            if st.active == Some(version) {
                return Err(RegistryError::VersionActive {
                    site: name.clone(),
                    version,
                });
            }
            Ok(())
        })?;
        let store = self.store.clone();
        let (meta_key, model_key) = (
            store.key(&meta_rel(site, version)),
            store.key(&model_rel(site, version)),
        );
        run(&self.store, async move {
            let se = |source| RegistryError::Store {
                location: store.location.clone(),
                source,
            };
            // Metadata first: without it the version no longer exists, even if
            // the model file's removal is interrupted (open() then cleans it up).
            store.delete(&meta_key).await.map_err(se)?;
            store.delete(&model_key).await.map_err(se)
        })?;
        if let Some(e) = self.sites.get_mut(site) {
            e.state = state;
            e.versions.remove(&version);
        }
        tracing::info!(site, version, "deleted model version");
        Ok(())
    }
}

/// A stored model version to read ([`Registry::model_reader`]).
#[derive(Debug)]
pub struct ModelReader {
    store: Arc<Store>,
    meta: VersionMeta,
}

impl ModelReader {
    pub fn meta(&self) -> &VersionMeta {
        &self.meta
    }

    /// The model file, re-verified against its checksum. Blocking.
    pub fn read(self) -> Result<Vec<u8>, RegistryError> {
        let ModelReader { store, meta } = self;
        let s = store.clone();
        let bytes = run(&store, async move {
            let (site, version) = (meta.site.clone(), meta.version);
            read_verified(&s, &site, version, &meta).await
        })?;
        Ok(bytes.to_vec())
    }
}

impl SiteState {
    fn with_next(mut self, n: u64) -> Self {
        self.next_version = n;
        self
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
        std::fs::remove_dir_all(dir.path().join("cafe")).unwrap();
        assert!(!b.refresh_site("cafe").unwrap());
        assert!(b.sites().is_empty());
    }
}
