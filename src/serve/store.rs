//! Where the service finds each site's active model at start-up: a
//! [`ModelStore`]. The durable [`crate::registry::Registry`] is one (what
//! `fusionloc serve --registry DIR` reads); tests and tools can plug in others.

use crate::registry::{Registry, RegistryError};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(transparent)]
    Registry(#[from] RegistryError),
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

impl ModelStore for Registry {
    fn sites(&self) -> Result<Vec<String>, StoreError> {
        Ok(Registry::sites(self))
    }

    /// The active version's bytes, re-verified against their checksum; the
    /// version name is the registry's version number.
    fn active(&self, site: &str) -> Result<Option<StoredModel>, StoreError> {
        let Some(meta) = Registry::active(self, site) else {
            return Ok(None);
        };
        let bytes = self.read_model(site, meta.version)?;
        Ok(Some(StoredModel {
            version: meta.version.to_string(),
            bytes,
        }))
    }
}

impl<S: ModelStore> ModelStore for parking_lot::Mutex<S> {
    fn sites(&self) -> Result<Vec<String>, StoreError> {
        self.lock().sites()
    }

    fn active(&self, site: &str) -> Result<Option<StoredModel>, StoreError> {
        self.lock().active(site)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_store_hands_out_the_active_version() {
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        let v1 = reg
            .put("cafe", b"model one", "test", serde_json::json!({}), None)
            .unwrap();
        reg.put("cafe", b"model two", "test", serde_json::json!({}), None)
            .unwrap();
        reg.put("bar", b"unused", "test", serde_json::json!({}), None)
            .unwrap();
        let store = parking_lot::Mutex::new(reg);
        assert_eq!(ModelStore::sites(&store).unwrap(), vec!["bar", "cafe"]);
        assert!(ModelStore::active(&store, "cafe").unwrap().is_none());
        store.lock().activate("cafe", v1.version).unwrap();
        let m = ModelStore::active(&store, "cafe").unwrap().unwrap();
        assert_eq!(m.version, v1.version.to_string());
        assert_eq!(m.bytes, b"model one");
        assert!(ModelStore::active(&store, "nowhere").unwrap().is_none());
    }
}
