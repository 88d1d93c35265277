//! The one adapter between the FusionLoc model code and the service: the
//! [`PoseBackend`] over a [`Predictor`] and the [`ModelLoader`] that parses,
//! validates and loads model files. Nothing else in `serve` imports `model`
//! beyond its preprocessing types.

use super::backend::{
    BackendError, Inferred, LoadedModel, ModelLoader, ModelSummary, PoseBackend, PoseSpread,
};
/// The backbone arithmetic a site's model runs at (`precision` in the serve
/// config).
pub use crate::model::fast::Precision;
use crate::model::preprocess::{InputSpec, PreparedSample};
use crate::model::{validate_model_bytes, Predictor};
use crate::sensor::Pose2;
use candle_core::Device;
use std::collections::BTreeMap;
use std::sync::Arc;

/// A FusionLoc [`Predictor`] serving a site.
pub struct FusionLocBackend {
    predictor: Predictor,
    inputs: InputSpec,
    /// fp32 parameters: 4 bytes each.
    parameter_bytes: Option<u64>,
}

impl FusionLocBackend {
    pub fn new(predictor: Predictor) -> Self {
        let inputs = predictor.config().inputs();
        let parameter_bytes = crate::model::parameter_count(predictor.config())
            .ok()
            .map(|n| n as u64 * 4);
        Self {
            predictor,
            inputs,
            parameter_bytes,
        }
    }
}

impl PoseBackend for FusionLocBackend {
    fn inputs(&self) -> &InputSpec {
        &self.inputs
    }

    fn parameter_bytes(&self) -> Option<u64> {
        self.parameter_bytes
    }

    fn infer(&self, batch: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError> {
        self.predictor
            .predict(batch)
            .map_err(|e| BackendError::Inference(Box::new(e)))
    }

    fn infer_with_uncertainty(
        &self,
        batch: &[PreparedSample],
    ) -> Result<Vec<Inferred>, BackendError> {
        Ok(self
            .predictor
            .predict_with_uncertainty(batch)
            .map_err(|e| BackendError::Inference(Box::new(e)))?
            .into_iter()
            .map(|p| Inferred {
                pose: p.pose,
                uncertainty: p.uncertainty.map(|u| PoseSpread {
                    covariance: u.covariance,
                    score: u.score,
                    percentile: u.percentile,
                }),
            })
            .collect())
    }

    fn score_threshold(&self, percentile: f64) -> Option<f64> {
        self.predictor
            .config()
            .calibration
            .as_ref()
            .map(|c| c.threshold(percentile))
    }

    fn has_uncertainty(&self) -> bool {
        self.predictor.has_uncertainty()
    }
}

/// The backbone precision asked for each site: its own, else `default`.
/// What is served is [`Precision::resolve`]d on the machine (bf16 only with
/// AMX, else fp32 with one warning).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PrecisionPolicy {
    pub default: Precision,
    pub sites: BTreeMap<String, Precision>,
}

impl PrecisionPolicy {
    pub fn for_site(&self, site: &str) -> Precision {
        self.sites.get(site).copied().unwrap_or(self.default)
    }
}

/// Loads model files (the model issue's safetensors format) as FusionLoc
/// backends on one device, after the model code's full validation (parse,
/// config, every tensor, a dummy forward pass with finite output), at each
/// site's precision. The file is parsed once: the validated predictor is
/// the one that serves.
#[derive(Debug, Clone)]
pub struct PredictorLoader {
    pub device: Device,
    pub precision: PrecisionPolicy,
}

impl PredictorLoader {
    /// CPU, fp32 everywhere.
    pub fn cpu() -> Self {
        Self {
            device: Device::Cpu,
            precision: PrecisionPolicy::default(),
        }
    }

    fn load_at(&self, bytes: &[u8], precision: Precision) -> Result<LoadedModel, BackendError> {
        let p = validate_model_bytes(bytes, &self.device)
            .and_then(|p| p.with_precision(precision))
            .map_err(|e| BackendError::Invalid(Box::new(e)))?;
        let cfg = p.config();
        let summary = ModelSummary {
            config: serde_json::to_value(cfg).map_err(|e| BackendError::Invalid(Box::new(e)))?,
            training: cfg.training.clone(),
            site_id: cfg.site_id.clone(),
        };
        tracing::debug!(variant = %cfg.variant, requested = %precision, precision = %p.precision(), "model file loaded");
        Ok(LoadedModel {
            backend: Arc::new(FusionLocBackend::new(p)),
            summary,
        })
    }
}

impl ModelLoader for PredictorLoader {
    /// At the default precision.
    fn load(&self, bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        self.load_at(bytes, self.precision.default)
    }

    fn load_for_site(&self, site: &str, bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        self.load_at(bytes, self.precision.for_site(site))
    }
}
