//! The FusionLoc model as a service backend.

use super::backend::{BackendError, ModelLoader, PoseBackend};
use crate::model::fast::Precision;
use crate::model::preprocess::{PreparedSample, PreprocessConfig};
use crate::model::Predictor;
use crate::sensor::Pose2;
use candle_core::Device;
use std::collections::BTreeMap;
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
}

/// The backbone precision asked for each site: its own, else `default`.
/// What is served is [`Precision::resolve`]d on the machine (bf16 only with
/// AMX, else fp32).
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

/// Loads model files (the model issue's safetensors format) as [`Predictor`]s
/// on one device, at each site's precision.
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
}

impl ModelLoader for PredictorLoader {
    fn load(
        &self,
        site: &str,
        version: &str,
        bytes: &[u8],
    ) -> Result<Arc<dyn PoseBackend>, BackendError> {
        let p = Predictor::from_bytes(bytes, &self.device)
            .and_then(|p| p.with_precision(self.precision.for_site(site)))
            .map_err(|e| BackendError::Load(e.to_string()))?;
        if let Some(trained_for) = &p.config().site_id {
            if trained_for != site {
                tracing::warn!(site, version, trained_for = %trained_for, "model was trained for another site");
            }
        }
        tracing::info!(site, version, variant = %p.config().variant, precision = %p.precision(), "model loaded");
        Ok(Arc::new(p))
    }
}
