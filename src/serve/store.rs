//! Where the service finds each site's active model at start-up. The admin
//! API's durable registry will implement [`ModelStore`] too; until then
//! [`FolderStore`] reads a plain folder.

use sha2::Digest;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("registry I/O at {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("registry entry {path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

/// A model file as stored, with the version name responses will carry.
#[derive(Debug, Clone)]
pub struct StoredModel {
    pub version: String,
    pub bytes: Vec<u8>,
}

pub trait ModelStore: Send + Sync {
    /// Every site the store knows, sorted.
    fn sites(&self) -> Result<Vec<String>, StoreError>;
    /// The site's active model, `None` when it has none.
    fn active(&self, site: &str) -> Result<Option<StoredModel>, StoreError>;
}

/// A registry folder: one sub-folder per site (named by its id), holding
/// either `<version>.safetensors` files plus an `active` text file naming the
/// active version, or a single `active.safetensors` (its version is then
/// `sha256-` and the first 12 hex digits of the file's SHA-256).
#[derive(Debug, Clone)]
pub struct FolderStore {
    root: PathBuf,
}

impl FolderStore {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl ModelStore for FolderStore {
    fn sites(&self) -> Result<Vec<String>, StoreError> {
        if !self.root.exists() {
            return Ok(vec![]);
        }
        let mut out = Vec::new();
        for e in std::fs::read_dir(&self.root).map_err(io(&self.root))? {
            let e = e.map_err(io(&self.root))?;
            if !e.file_type().map_err(io(&e.path()))?.is_dir() {
                continue;
            }
            let name = e.file_name().to_string_lossy().into_owned();
            match super::keys::validate_id(&name) {
                Ok(()) => out.push(name),
                Err(err) => {
                    tracing::warn!(folder = %e.path().display(), error = %err, "not a site id, skipped")
                }
            }
        }
        out.sort();
        Ok(out)
    }

    fn active(&self, site: &str) -> Result<Option<StoredModel>, StoreError> {
        if super::keys::validate_id(site).is_err() {
            return Ok(None);
        }
        let dir = self.root.join(site);
        let marker = dir.join("active");
        if marker.is_file() {
            let text = std::fs::read_to_string(&marker).map_err(io(&marker))?;
            let version = text.trim().to_string();
            if super::keys::validate_id(&version).is_err() {
                return Err(StoreError::Invalid {
                    path: marker,
                    reason: format!("{version:?} is not a version name"),
                });
            }
            let file = dir.join(format!("{version}.safetensors"));
            let bytes = std::fs::read(&file).map_err(io(&file))?;
            return Ok(Some(StoredModel { version, bytes }));
        }
        let file = dir.join("active.safetensors");
        if file.is_file() {
            let bytes = std::fs::read(&file).map_err(io(&file))?;
            let digest = sha2::Sha256::digest(&bytes);
            let version = format!("sha256-{}", &hex::encode(digest)[..12]);
            return Ok(Some(StoredModel { version, bytes }));
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folder_layouts() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir_all(root.join("a")).unwrap();
        std::fs::create_dir_all(root.join("b")).unwrap();
        std::fs::create_dir_all(root.join("c")).unwrap();
        std::fs::create_dir_all(root.join("not a site")).unwrap();
        std::fs::write(root.join("a/v1.safetensors"), b"one").unwrap();
        std::fs::write(root.join("a/v2.safetensors"), b"two").unwrap();
        std::fs::write(root.join("a/active"), "v2\n").unwrap();
        std::fs::write(root.join("b/active.safetensors"), b"bee").unwrap();
        let s = FolderStore::new(root);
        assert_eq!(s.sites().unwrap(), vec!["a", "b", "c"]);
        let a = s.active("a").unwrap().unwrap();
        assert_eq!(
            (a.version.as_str(), a.bytes.as_slice()),
            ("v2", &b"two"[..])
        );
        let b = s.active("b").unwrap().unwrap();
        assert!(b.version.starts_with("sha256-") && b.version.len() == 19);
        assert!(s.active("c").unwrap().is_none());
        std::fs::write(root.join("c/active"), "missing").unwrap();
        assert!(s.active("c").is_err());
        assert!(FolderStore::new(root.join("nope"))
            .sites()
            .unwrap()
            .is_empty());
    }
}
