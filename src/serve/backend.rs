//! What the service needs from a model: its preprocessing and a batched forward pass.

use crate::model::preprocess::{PreparedSample, PreprocessConfig};
use crate::model::Prediction;
use crate::sensor::Pose2;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("cannot load model: {0}")]
    Load(String),
    #[error("inference failed: {0}")]
    Inference(String),
    #[error("backend returned {got} poses for a batch of {expected}")]
    WrongCount { expected: usize, got: usize },
}

/// A model the service can run. Implementations must be deterministic per
/// sample: a batch of N gives the same poses as N single calls, which is what
/// makes dynamic batching invisible to robots.
pub trait PoseBackend: Send + Sync + 'static {
    /// The preprocessing this model was trained with; the service prepares
    /// every request with it before batching.
    fn preprocess(&self) -> &PreprocessConfig;
    /// Whether the model looks at the image (false for scan-only models: the
    /// image is then neither required nor decoded, and `sample.image` is empty).
    fn uses_image(&self) -> bool {
        true
    }
    /// Whether the model looks at the scan (false for image-only models:
    /// `sample.points` is then empty).
    fn uses_scan(&self) -> bool {
        true
    }
    /// One pose per sample, in order, in the site's map frame. Blocking: the
    /// service calls it on its dedicated inference threads only.
    fn infer(&self, batch: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError>;
    /// Like [`PoseBackend::infer`], plus each pose's uncertainty when the
    /// model has one (same poses). Default: `infer` without uncertainty.
    fn infer_with_uncertainty(
        &self,
        batch: &[PreparedSample],
    ) -> Result<Vec<Prediction>, BackendError> {
        Ok(self
            .infer(batch)?
            .into_iter()
            .map(|pose| Prediction {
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
}

/// A loaded model version, as held in a site's model slot.
pub struct ActiveModel {
    /// The version name reported in every response (e.g. `3` or `2026-12-14a`).
    pub version: String,
    pub backend: Arc<dyn PoseBackend>,
}

impl ActiveModel {
    pub fn new(version: impl Into<String>, backend: Arc<dyn PoseBackend>) -> Arc<Self> {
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
            .field("preprocess", self.backend.preprocess())
            .finish()
    }
}

/// Turns stored model bytes into a backend. The CLI uses the FusionLoc
/// predictor; tests plug in small deterministic backends.
pub trait ModelLoader: Send + Sync + 'static {
    fn load(
        &self,
        site: &str,
        version: &str,
        bytes: &[u8],
    ) -> Result<Arc<dyn PoseBackend>, BackendError>;
}
