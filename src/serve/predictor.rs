//! The FusionLoc model as a service backend.

use super::backend::{BackendError, ModelLoader, PoseBackend};
use crate::model::preprocess::{PreparedSample, PreprocessConfig};
use crate::model::{Prediction, Predictor};
use crate::sensor::Pose2;
use candle_core::Device;
use std::sync::Arc;

impl PoseBackend for Predictor {
    fn preprocess(&self) -> &PreprocessConfig {
        &self.config().preprocess
    }

    fn uses_image(&self) -> bool {
        self.config().uses_image()
    }

    fn uses_scan(&self) -> bool {
        self.config().uses_scan()
    }

    fn infer(&self, batch: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError> {
        self.predict(batch)
            .map_err(|e| BackendError::Inference(e.to_string()))
    }

    fn infer_with_uncertainty(
        &self,
        batch: &[PreparedSample],
    ) -> Result<Vec<Prediction>, BackendError> {
        self.predict_with_uncertainty(batch)
            .map_err(|e| BackendError::Inference(e.to_string()))
    }

    fn has_uncertainty(&self) -> bool {
        Predictor::has_uncertainty(self)
    }

    fn score_threshold(&self, percentile: f64) -> Option<f64> {
        self.config()
            .calibration
            .as_ref()
            .map(|c| c.threshold(percentile))
    }
}

/// Loads model files (the model issue's safetensors format) as [`Predictor`]s
/// on one device.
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
    fn load(
        &self,
        site: &str,
        version: &str,
        bytes: &[u8],
    ) -> Result<Arc<dyn PoseBackend>, BackendError> {
        let p = Predictor::from_bytes(bytes, &self.device)
            .map_err(|e| BackendError::Load(e.to_string()))?;
        if let Some(trained_for) = &p.config().site_id {
            if trained_for != site {
                tracing::warn!(site, version, trained_for = %trained_for, "model was trained for another site");
            }
        }
        tracing::info!(site, version, variant = %p.config().variant, "model loaded");
        Ok(Arc::new(p))
    }
}
