//! Full validation of a model file before it is stored or served.

use super::error::ModelError;
use super::predictor::{synthetic_sample, Predictor};
use candle_core::Device;

/// Parses a model file, checks its config and every tensor against it (see
/// [`Predictor::from_bytes`]), runs a dummy forward pass at batch 2 and checks
/// every output is finite. Returns the loaded predictor.
pub fn validate_model_bytes(bytes: &[u8], device: &Device) -> Result<Predictor, ModelError> {
    let predictor = Predictor::from_bytes(bytes, device)?;
    let cfg = predictor.config();
    let batch = [synthetic_sample(cfg, 0), synthetic_sample(cfg, 1)];
    let poses = predictor.predict(&batch)?;
    if poses.len() != batch.len() {
        return Err(ModelError::Format(format!(
            "dummy forward pass returned {} poses for {} samples",
            poses.len(),
            batch.len()
        )));
    }
    for p in &poses {
        if !(p.x.is_finite() && p.y.is_finite() && p.theta.is_finite()) {
            return Err(ModelError::Format(format!(
                "dummy forward pass gives non-finite output ({}, {}, {}): the weights contain NaN or inf",
                p.x, p.y, p.theta
            )));
        }
    }
    if predictor.has_uncertainty() {
        predictor.predict_with_uncertainty(&batch).map_err(|e| {
            ModelError::Format(format!(
                "dummy forward pass of the uncertainty head fails: {e}"
            ))
        })?;
    }
    Ok(predictor)
}
