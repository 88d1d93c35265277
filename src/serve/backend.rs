//! What the service needs from a model: the inputs it reads, a batched
//! forward pass, and a loader that turns a model file into one.

use crate::model::preprocess::{InputSpec, PreparedSample};
use crate::sensor::Pose2;
use std::sync::Arc;

/// An error from a model's own code, kept with its source chain.
pub type ModelCodeError = Box<dyn std::error::Error + Send + Sync>;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// The file is not a model this backend can serve (parse, config,
    /// tensors or the dummy forward pass failed); names the problem.
    #[error("{0}")]
    Invalid(ModelCodeError),
    #[error("inference failed: {0}")]
    Inference(ModelCodeError),
    #[error("backend returned {got} poses for a batch of {expected}")]
    WrongCount { expected: usize, got: usize },
}

/// A model the service can run. Implementations must be deterministic per
/// sample: a batch of N gives the same poses as N single calls, which is what
/// makes dynamic batching invisible to robots.
pub trait PoseBackend: Send + Sync + 'static {
    /// The inputs this model reads and the preprocessing it was trained with;
    /// the service prepares every request with it before batching. Inputs
    /// the model does not read are neither required nor decoded, and are
    /// empty in the [`PreparedSample`]s given to [`PoseBackend::infer`].
    fn inputs(&self) -> &InputSpec;
    /// One pose per sample, in order, in the site's map frame. Blocking: the
    /// service calls it on its dedicated inference threads only.
    fn infer(&self, batch: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError>;
    /// Like [`PoseBackend::infer`], plus each pose's uncertainty when the
    /// model has one (same poses). Default: `infer` without uncertainty.
    fn infer_with_uncertainty(
        &self,
        batch: &[PreparedSample],
    ) -> Result<Vec<Inferred>, BackendError> {
        Ok(self
            .infer(batch)?
            .into_iter()
            .map(|pose| Inferred {
                pose,
                uncertainty: None,
            })
            .collect())
    }
    /// The uncertainty score at `percentile` (0..=100) of the model's
    /// calibration set; `None` when the model has no calibration (a site's
    /// `reject_above_percentile` then rejects nothing).
    fn score_threshold(&self, _percentile: f64) -> Option<f64> {
        None
    }
    /// Whether [`PoseBackend::infer_with_uncertainty`] gives uncertainties.
    fn has_uncertainty(&self) -> bool {
        false
    }
    /// Bytes of the model's parameters in memory, what a server's model
    /// memory budget counts; `None`: unknown (the model file's size is
    /// counted instead).
    fn parameter_bytes(&self) -> Option<u64> {
        None
    }
}

/// A pose and, for a model with an uncertainty head, its uncertainty.
#[derive(Debug, Clone, PartialEq)]
pub struct Inferred {
    pub pose: Pose2,
    pub uncertainty: Option<PoseSpread>,
}

/// The uncertainty of a served pose (what goes on the wire).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSpread {
    /// Covariance of (x, y, theta) in the map frame (m², m·rad, rad²),
    /// symmetric PSD, calibrated when the model has a calibration.
    pub covariance: [[f64; 3]; 3],
    /// Combined score, larger = less certain.
    pub score: f64,
    /// The score's percentile among the calibration set.
    pub percentile: Option<f64>,
}

/// Which model version a site serves: one type from the registry to the wire
/// (`model_version` in responses is its [`Display`](std::fmt::Display)).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum ModelVersion {
    /// A version number of the durable registry (`3`).
    Stored(u64),
    /// Any other name: a model file given on the command line
    /// ([`ModelVersion::of_file`]) or a name a library user chose.
    Named(String),
}

impl ModelVersion {
    /// A model file served directly, named by the first 12 hex digits of its
    /// sha256: `file-0123456789ab`.
    pub fn of_file(sha256_hex: &str) -> Self {
        let short: String = sha256_hex.chars().take(12).collect();
        ModelVersion::Named(format!("file-{short}"))
    }

    /// The registry version number, if it is one.
    pub fn stored(&self) -> Option<u64> {
        match self {
            ModelVersion::Stored(v) => Some(*v),
            ModelVersion::Named(_) => None,
        }
    }
}

impl std::fmt::Display for ModelVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelVersion::Stored(v) => write!(f, "{v}"),
            ModelVersion::Named(n) => f.write_str(n),
        }
    }
}

impl From<u64> for ModelVersion {
    fn from(v: u64) -> Self {
        ModelVersion::Stored(v)
    }
}

impl From<&str> for ModelVersion {
    fn from(n: &str) -> Self {
        ModelVersion::Named(n.to_string())
    }
}

impl From<String> for ModelVersion {
    fn from(n: String) -> Self {
        ModelVersion::Named(n)
    }
}

impl serde::Serialize for ModelVersion {
    /// A number for registry versions, a string for named ones.
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            ModelVersion::Stored(v) => s.serialize_u64(*v),
            ModelVersion::Named(n) => s.serialize_str(n),
        }
    }
}

/// A loaded model version, as held in a site's model slot.
pub struct ActiveModel {
    /// The version reported in every response.
    pub version: ModelVersion,
    pub backend: Arc<dyn PoseBackend>,
}

impl ActiveModel {
    pub fn new(version: impl Into<ModelVersion>, backend: Arc<dyn PoseBackend>) -> Arc<Self> {
        Arc::new(Self {
            version: version.into(),
            backend,
        })
    }
}

impl std::fmt::Debug for ActiveModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActiveModel")
            .field("version", &self.version)
            .field("inputs", self.backend.inputs())
            .finish()
    }
}

/// What loading learnt about a model file (recorded in the registry).
#[derive(Debug, Clone)]
pub struct ModelSummary {
    /// The model config from the file's metadata.
    pub config: serde_json::Value,
    /// The training summary from the file's metadata.
    pub training: Option<serde_json::Value>,
    /// The site the model was trained for, from its metadata.
    pub site_id: Option<String>,
}

/// A model file parsed, validated and ready to serve.
pub struct LoadedModel {
    pub backend: Arc<dyn PoseBackend>,
    pub summary: ModelSummary,
}

/// Turns model file bytes into a backend, once: the loader parses the file,
/// checks it fully (config, every tensor, a dummy forward pass with finite
/// output) and hands back the backend that then serves. The server uses the
/// FusionLoc loader ([`super::fusionloc::PredictorLoader`]); tests plug in
/// small deterministic ones.
pub trait ModelLoader: Send + Sync + 'static {
    fn load(&self, bytes: &[u8]) -> Result<LoadedModel, BackendError>;

    /// [`ModelLoader::load`] for a model that is to serve `site` (what the
    /// model manager calls): loaders with per-site settings, such as the
    /// FusionLoc loader's precision, override it.
    fn load_for_site(&self, site: &str, bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        let _ = site;
        self.load(bytes)
    }
}
