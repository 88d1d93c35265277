//! Where the registry's bytes live: an [`object_store`] store, either a local
//! folder ([`object_store::local::LocalFileSystem`]) or any S3-compatible
//! bucket ([`object_store::aws::AmazonS3`]), plus the one compare-and-swap
//! the registry needs (its per-site manifest).
//!
//! object_store is async; the registry is a blocking API like `std::fs`.
//! The boundary is here: every store call runs on the registry's own small
//! I/O runtime ([`block_on`]), never on the caller's, so a blocking registry
//! call from a `spawn_blocking` thread (where the server makes them) cannot
//! stall the service's runtime, and a call from anywhere else at worst blocks
//! its own thread.

use bytes::Bytes;
use futures_util::StreamExt;
use object_store::path::Path as ObjPath;
use object_store::{ObjectStore, PutMode, PutOptions, PutPayload, UpdateVersion};
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

/// Where a registry is: `file://DIR`, `s3://BUCKET/PREFIX` or a plain folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// A local folder (today's layout: `<dir>/<site>/site.json`, ...).
    Local(PathBuf),
    /// An S3-compatible bucket; objects are under `prefix` (may be empty).
    /// Credentials, region and endpoint come from the usual `AWS_*`
    /// environment variables (docs/OPERATIONS.md).
    S3 { bucket: String, prefix: String },
}

/// Why a registry location was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid registry location {0:?}: use file://DIR, s3://BUCKET/PREFIX or a folder")]
pub struct LocationError(pub String);

impl std::str::FromStr for Location {
    type Err = LocationError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || LocationError(s.to_string());
        if let Some(rest) = s.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            let bucket_ok = (3..=63).contains(&bucket.len())
                && bucket
                    .chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '.');
            if !bucket_ok {
                return Err(bad());
            }
            let prefix = prefix.trim_matches('/').to_string();
            if ObjPath::parse(&prefix).is_err() {
                return Err(bad());
            }
            return Ok(Location::S3 {
                bucket: bucket.to_string(),
                prefix,
            });
        }
        if let Some(rest) = s.strip_prefix("file://") {
            if rest.is_empty() {
                return Err(bad());
            }
            return Ok(Location::Local(PathBuf::from(rest)));
        }
        if s.is_empty() || s.contains("://") {
            return Err(bad());
        }
        Ok(Location::Local(PathBuf::from(s)))
    }
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Location::Local(p) => write!(f, "file://{}", p.display()),
            Location::S3 { bucket, prefix } if prefix.is_empty() => write!(f, "s3://{bucket}"),
            Location::S3 { bucket, prefix } => write!(f, "s3://{bucket}/{prefix}"),
        }
    }
}

impl<'de> serde::Deserialize<'de> for Location {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl serde::Serialize for Location {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl From<PathBuf> for Location {
    fn from(p: PathBuf) -> Self {
        Location::Local(p)
    }
}

impl From<&Path> for Location {
    fn from(p: &Path) -> Self {
        Location::Local(p.to_path_buf())
    }
}

/// The registry's I/O runtime: two worker threads, started on first use and
/// kept for the life of the process.
fn io_runtime() -> Result<&'static tokio::runtime::Runtime, std::io::Error> {
    // Built inside the once-cell: a runtime built by a racing first call
    // and dropped would panic inside an async context. A failure to start
    // stays (it is the OS refusing threads).
    static RT: OnceLock<Result<tokio::runtime::Runtime, String>> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("registry-io")
            .enable_all()
            .build()
            .map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(|e| std::io::Error::other(format!("cannot start the registry's I/O runtime: {e}")))
}

/// Runs `fut` on the registry's I/O runtime and waits for it (blocking the
/// calling thread only). Errors when the runtime cannot start or the task
/// panicked.
pub(crate) fn block_on<F, T>(fut: F) -> Result<T, std::io::Error>
where
    F: std::future::Future<Output = T> + Send + 'static,
    T: Send + 'static,
{
    let rt = io_runtime()?;
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    rt.spawn(async move {
        let _ = tx.send(fut.await);
    });
    rx.recv()
        .map_err(|_| std::io::Error::other("registry I/O task failed"))
}

/// An object store with the registry's key prefix and, for a local folder,
/// its path (for fsync, advisory locks and housekeeping).
#[derive(Debug, Clone)]
pub(crate) struct Store {
    pub inner: Arc<dyn ObjectStore>,
    prefix: String,
    pub local_root: Option<PathBuf>,
    pub location: String,
}

/// A stored object's bytes and the version to compare-and-swap against.
pub(crate) struct Versioned {
    pub bytes: Bytes,
    pub version: UpdateVersion,
}

impl Store {
    pub fn local(root: &Path) -> Result<Self, object_store::Error> {
        let fs = object_store::local::LocalFileSystem::new_with_prefix(root)?;
        Ok(Self {
            inner: Arc::new(fs),
            prefix: String::new(),
            local_root: Some(root.to_path_buf()),
            location: Location::Local(root.to_path_buf()).to_string(),
        })
    }

    /// An S3 bucket configured from the `AWS_*` environment variables.
    pub fn s3_from_env(bucket: &str, prefix: &str) -> Result<Self, object_store::Error> {
        let s3 = object_store::aws::AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .build()?;
        Ok(Self::from_object_store(
            Arc::new(s3),
            prefix,
            format!("s3://{bucket}/{prefix}"),
        ))
    }

    /// Any store (its compare-and-swap must be [`PutMode::Update`] and
    /// [`PutMode::Create`] honouring; [`super::Registry::open_store`] checks).
    pub fn from_object_store(inner: Arc<dyn ObjectStore>, prefix: &str, location: String) -> Self {
        Self {
            inner,
            prefix: prefix.trim_matches('/').to_string(),
            local_root: None,
            location,
        }
    }

    /// The object key of `rel` (`site/site.json`) under the prefix.
    pub fn key(&self, rel: &str) -> ObjPath {
        if self.prefix.is_empty() {
            ObjPath::from(rel)
        } else {
            ObjPath::from(format!("{}/{rel}", self.prefix))
        }
    }

    /// `key` relative to the prefix.
    pub fn rel<'a>(&self, key: &'a ObjPath) -> &'a str {
        let k = key.as_ref();
        if self.prefix.is_empty() {
            k
        } else {
            k.strip_prefix(&self.prefix)
                .map_or(k, |r| r.trim_start_matches('/'))
        }
    }

    pub async fn get(&self, key: &ObjPath) -> Result<Option<Versioned>, object_store::Error> {
        match self.inner.get(key).await {
            Ok(r) => {
                let version = UpdateVersion {
                    e_tag: r.meta.e_tag.clone(),
                    version: r.meta.version.clone(),
                };
                Ok(Some(Versioned {
                    bytes: r.bytes().await?,
                    version,
                }))
            }
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// Stores `bytes` under `key` unless something is there: `Ok(false)`
    /// when it was.
    pub async fn put_new(&self, key: &ObjPath, bytes: Bytes) -> Result<bool, object_store::Error> {
        let opts = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        match self
            .inner
            .put_opts(key, PutPayload::from(bytes), opts)
            .await
        {
            Ok(_) => {
                self.sync_local(key).await;
                Ok(true)
            }
            Err(object_store::Error::AlreadyExists { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// Replaces the object at `key` if it is still at `expected` (`None`:
    /// if there is none). `Ok(false)`: someone else wrote first.
    async fn put_if(
        &self,
        key: &ObjPath,
        bytes: Bytes,
        expected: Option<UpdateVersion>,
    ) -> Result<bool, object_store::Error> {
        let mode = match expected {
            None => PutMode::Create,
            Some(v) => PutMode::Update(v),
        };
        let opts = PutOptions {
            mode,
            ..Default::default()
        };
        match self
            .inner
            .put_opts(key, PutPayload::from(bytes), opts)
            .await
        {
            Ok(_) => Ok(true),
            Err(object_store::Error::AlreadyExists { .. })
            | Err(object_store::Error::Precondition { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// Read-modify-write of one object, atomic against every other writer:
    /// on S3 a compare-and-swap loop (`If-Match` on the ETag, `If-None-Match:
    /// *` for a new object); on a local folder (whose object store has no
    /// conditional update) under an exclusive advisory lock (`flock`) on
    /// `<folder>/.lock`, which also covers several processes sharing the
    /// folder. `f` sees the current bytes (`None`: no object) and returns
    /// the new ones, or an error that aborts the update.
    pub async fn update<E, F>(
        &self,
        key: &ObjPath,
        mut f: F,
    ) -> Result<Result<Bytes, E>, object_store::Error>
    where
        F: FnMut(Option<&[u8]>) -> Result<Bytes, E> + Send,
        E: Send,
    {
        if let Some(root) = &self.local_root {
            let lock_dir = root.join(self.rel(key).rsplit_once('/').map_or("", |(dir, _)| dir));
            let _lock = lock_folder(lock_dir).await?;
            let current = self.get(key).await?;
            let new = match f(current.as_ref().map(|c| c.bytes.as_ref())) {
                Ok(b) => b,
                Err(e) => return Ok(Err(e)),
            };
            self.inner.put(key, PutPayload::from(new.clone())).await?;
            self.sync_local(key).await;
            return Ok(Ok(new));
        }
        for attempt in 0.. {
            let current = self.get(key).await?;
            let new = match f(current.as_ref().map(|c| c.bytes.as_ref())) {
                Ok(b) => b,
                Err(e) => return Ok(Err(e)),
            };
            if self
                .put_if(key, new.clone(), current.map(|c| c.version))
                .await?
            {
                return Ok(Ok(new));
            }
            tracing::debug!(key = %key, attempt, "manifest changed under us; retrying");
            if attempt >= 64 {
                break;
            }
            // Spread the retries of writers that collided.
            let jitter = rand::random::<u64>() % (5 + 5 * attempt.min(20));
            tokio::time::sleep(std::time::Duration::from_millis(jitter)).await;
        }
        Err(object_store::Error::Generic {
            store: "registry",
            source: format!("{key}: too many concurrent writers").into(),
        })
    }

    pub async fn delete(&self, key: &ObjPath) -> Result<(), object_store::Error> {
        match self.inner.delete(key).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e),
        }
    }

    /// Every object under `rel_dir` (recursive).
    pub async fn list(
        &self,
        rel_dir: &str,
    ) -> Result<Vec<object_store::ObjectMeta>, object_store::Error> {
        let prefix = self.key(rel_dir);
        let mut out = Vec::new();
        let mut s = self.inner.list(Some(&prefix));
        while let Some(m) = s.next().await {
            match m {
                Ok(m) => out.push(m),
                // A local file whose name is no valid key (a stray file).
                Err(object_store::Error::InvalidPath { .. }) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(out)
    }

    /// The names of the "folders" right under the prefix.
    pub async fn top_dirs(&self) -> Result<Vec<String>, object_store::Error> {
        let prefix = (!self.prefix.is_empty()).then(|| ObjPath::from(self.prefix.as_str()));
        let l = self.inner.list_with_delimiter(prefix.as_ref()).await?;
        let mut dirs: std::collections::BTreeSet<String> = l
            .common_prefixes
            .iter()
            .filter_map(|p| p.filename().map(str::to_string))
            .collect();
        // A server that ignores the delimiter lists every object instead:
        // their first key segment is the folder.
        for o in &l.objects {
            if let Some((dir, _)) = self.rel(&o.location).split_once('/') {
                dirs.insert(dir.to_string());
            }
        }
        Ok(dirs.into_iter().collect())
    }

    /// Local folder: fsync the file just written and its folder, so a
    /// power cut after the call keeps it (a `kill -9` never loses it: the
    /// local store renames a complete file into place).
    async fn sync_local(&self, key: &ObjPath) {
        let Some(root) = &self.local_root else {
            return;
        };
        let path = root.join(self.rel(key));
        let _ = tokio::task::spawn_blocking(move || {
            if let Ok(f) = std::fs::File::open(&path) {
                let _ = f.sync_all();
            }
            if let Some(d) = path.parent().and_then(|d| std::fs::File::open(d).ok()) {
                let _ = d.sync_all();
            }
        })
        .await;
    }
}

/// Holds `flock(LOCK_EX)` on `<dir>/.lock` until dropped.
struct FolderLock(#[allow(dead_code)] std::fs::File);

async fn lock_folder(dir: PathBuf) -> Result<FolderLock, object_store::Error> {
    let io = |e: std::io::Error| object_store::Error::Generic {
        store: "registry",
        source: Box::new(e),
    };
    tokio::task::spawn_blocking(move || {
        std::fs::create_dir_all(&dir)?;
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(dir.join(".lock"))?;
        lock_exclusive(&f)?;
        Ok(FolderLock(f))
    })
    .await
    .map_err(|e| io(std::io::Error::other(e)))?
    .map_err(io)
}

#[cfg(unix)]
fn lock_exclusive(f: &std::fs::File) -> std::io::Result<()> {
    use std::os::unix::io::AsRawFd;
    loop {
        // SAFETY: flock on a file descriptor we own; no memory is shared.
        let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) };
        if r == 0 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

#[cfg(not(unix))]
fn lock_exclusive(_f: &std::fs::File) -> std::io::Result<()> {
    // Single-process use only on other platforms (the registry's mutex).
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_parse() {
        assert_eq!(
            "s3://fleet-models/eu/prod".parse(),
            Ok(Location::S3 {
                bucket: "fleet-models".into(),
                prefix: "eu/prod".into()
            })
        );
        assert_eq!(
            "s3://bucket".parse(),
            Ok(Location::S3 {
                bucket: "bucket".into(),
                prefix: String::new()
            })
        );
        assert_eq!(
            "file:///var/reg".parse(),
            Ok(Location::Local("/var/reg".into()))
        );
        assert_eq!(
            "var/registry".parse(),
            Ok(Location::Local("var/registry".into()))
        );
        for bad in [
            "",
            "s3://",
            "s3://A_B/x",
            "file://",
            "gs://b/p",
            "s3://ok-bucket/a//../b",
        ] {
            assert!(bad.parse::<Location>().is_err(), "{bad}");
        }
        let l: Location = "s3://b-1/p".parse().unwrap();
        assert_eq!(l.to_string(), "s3://b-1/p");
    }
}
