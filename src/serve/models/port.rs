//! The lifecycle's port: the [`Models`] trait the admin API uses and the
//! types it speaks, the manager's own (nothing here is the registry's).

use crate::serve::backend::{BackendError, ModelVersion};
use crate::serve::config::PolicyError;
use crate::serve::service::ServiceError;
use crate::serve::site::Site;
use crate::serve::stats::SiteStatsSnapshot;

/// Why a lifecycle operation failed. The store's own errors arrive as
/// the kinds an operator can act on (unknown, conflict, invalid id, store).
#[derive(Debug, thiserror::Error)]
pub enum ModelsError {
    #[error("invalid site id '{0}': use 1-64 characters from A-Z a-z 0-9 _ -")]
    InvalidSiteId(String),
    #[error("site '{site}' has no version {version}")]
    UnknownVersion { site: String, version: u64 },
    #[error("version {version} is active for site '{site}'; activate another version first")]
    VersionActive { site: String, version: u64 },
    /// The model store failed or holds something unreadable (the detail
    /// names which and where).
    #[error("{0}")]
    Store(String),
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

/// Checks a site id before anything is read for it (the one id rule,
/// `proto::keys`); an absurdly long id is shown shortened.
pub fn check_site_id(site: &str) -> Result<(), ModelsError> {
    crate::proto::keys::validate_id(site)
        .map_err(|_| ModelsError::InvalidSiteId(crate::proto::keys::shown_id(site)))
}

/// One stored model version, as the lifecycle reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct VersionInfo {
    pub site: String,
    pub version: u64,
    /// Hex sha256 of the model file.
    pub sha256: String,
    /// File size, bytes.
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

/// A model file as received for an upload: its bytes, read once, and
/// their sha256, computed once (while it was received).
#[derive(Debug, Clone)]
pub struct ReceivedModel {
    bytes: bytes::Bytes,
    sha256: String,
}

impl ReceivedModel {
    /// Bytes whose hex sha256 the receiver computed while they arrived.
    pub fn hashed(bytes: bytes::Bytes, sha256: String) -> Self {
        Self { bytes, sha256 }
    }

    /// Bytes in memory (hashed here).
    pub fn from_bytes(bytes: impl Into<bytes::Bytes>) -> Self {
        use sha2::Digest;
        let bytes = bytes.into();
        #[cfg(test)]
        crate::passes::record("hash", bytes.len());
        let sha256 = hex::encode(sha2::Sha256::digest(&bytes));
        Self { bytes, sha256 }
    }

    pub fn bytes(&self) -> &bytes::Bytes {
        &self.bytes
    }

    /// Hex sha256 of the bytes.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }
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
    pub(crate) fn of(site: &Site) -> Self {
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
    pub meta: VersionInfo,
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

/// The model lifecycle as the admin API uses it. Methods that load a model
/// block (they parse and test-run it): call them off the async runtime.
pub trait Models: Send + Sync + 'static {
    /// Every known site (stored or served), sorted.
    fn sites(&self) -> Vec<SiteModels>;
    /// A site's stored versions, oldest first.
    fn versions(&self, site: &str) -> Result<Vec<VersionInfo>, ModelsError>;
    fn version(&self, site: &str, version: u64) -> Result<VersionInfo, ModelsError>;
    /// The site's active version as recorded in the registry.
    fn active_version(&self, site: &str) -> Option<u64>;
    /// Validates the file (once), stores it as a new version and, with
    /// `options.activate`, serves it. A file identical to a stored version
    /// of the site (same sha256) is not stored again (see
    /// [`Uploaded::repeated`]). The bytes are neither hashed again nor
    /// copied. Blocking.
    fn upload(
        &self,
        site: &str,
        model: ReceivedModel,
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

/// What the admin API reads of the server beside the lifecycle: readiness,
/// metrics, and where upload bodies are received. Non-blocking.
pub trait ServerState: Send + Sync + 'static {
    /// Whether every site serves its active version, and the store's problems.
    fn readiness(&self) -> Readiness;
    /// Service and registry metrics in the Prometheus text format.
    fn metrics(&self) -> String;
    /// Where uploads are received before [`Models::upload`] (on the
    /// registry's file system, so that start-up removes what a crash left).
    fn incoming_dir(&self) -> std::path::PathBuf;
}
