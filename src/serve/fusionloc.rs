//! The one adapter between the FusionLoc model code and the service: the
//! [`PoseBackend`] over a [`Predictor`] and the [`ModelLoader`] that parses,
//! validates and loads model files. Nothing else in `serve` imports `model`
//! beyond its preprocessing types.

use super::backend::{BackendError, LoadedModel, ModelLoader, ModelSummary, PoseBackend};
use crate::model::preprocess::{InputSpec, PreparedSample};
use crate::model::{validate_model_bytes, Predictor};
use crate::sensor::Pose2;
use candle_core::Device;
use std::sync::Arc;

/// A FusionLoc [`Predictor`] serving a site.
pub struct FusionLocBackend {
    predictor: Predictor,
    inputs: InputSpec,
}

impl FusionLocBackend {
    pub fn new(predictor: Predictor) -> Self {
        let inputs = predictor.config().inputs();
        Self { predictor, inputs }
    }
}

impl PoseBackend for FusionLocBackend {
    fn inputs(&self) -> &InputSpec {
        &self.inputs
    }

    fn infer(&self, batch: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError> {
        self.predictor
            .predict(batch)
            .map_err(|e| BackendError::Inference(Box::new(e)))
    }
}

/// Loads model files (the model issue's safetensors format) as FusionLoc
/// backends on one device, after the model code's full validation (parse,
/// config, every tensor, a dummy forward pass with finite output). The file
/// is parsed once: the validated predictor is the one that serves.
#[derive(Debug, Clone)]
pub struct PredictorLoader {
    pub device: Device,
}

impl PredictorLoader {
    pub fn cpu() -> Self {
        Self {
            device: Device::Cpu,
        }
    }
}

impl ModelLoader for PredictorLoader {
    fn load(&self, bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        let p = validate_model_bytes(bytes, &self.device)
            .map_err(|e| BackendError::Invalid(Box::new(e)))?;
        let cfg = p.config();
        let summary = ModelSummary {
            config: serde_json::to_value(cfg).map_err(|e| BackendError::Invalid(Box::new(e)))?,
            training: cfg.training.clone(),
            site_id: cfg.site_id.clone(),
        };
        tracing::debug!(variant = %cfg.variant, "model file loaded");
        Ok(LoadedModel {
            backend: Arc::new(FusionLocBackend::new(p)),
            summary,
        })
    }
}
