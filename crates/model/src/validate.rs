//! Full validation of a model file before it is stored or served.

use super::config::{ModelConfig, MAX_FORWARD_BYTES_PER_SAMPLE};
use super::error::ModelError;
use super::predictor::{synthetic_sample, Predictor};
use candle_core::Device;
use safetensors::SafeTensors;

/// Samples in the dummy forward pass of [`validate_model_bytes`].
pub const VALIDATION_BATCH: usize = 2;

/// Refuses a config whose forward pass at `batch` would need more than
/// `batch x` [`MAX_FORWARD_BYTES_PER_SAMPLE`] (see
/// [`ModelConfig::forward_bytes_per_sample`]), before anything is allocated.
pub fn check_forward_memory(cfg: &ModelConfig, batch: usize) -> Result<(), ModelError> {
    let per = cfg.forward_bytes_per_sample();
    let need = per.saturating_mul(batch as u64);
    let limit = MAX_FORWARD_BYTES_PER_SAMPLE.saturating_mul(batch as u64);
    if need > limit {
        return Err(ModelError::Config(format!(
            "a forward pass at batch {batch} would need about {} MiB of activations, more than the {} MiB allowed",
            need >> 20,
            limit >> 20
        )));
    }
    Ok(())
}

/// Every f32 value of every tensor in the file must be finite: one NaN
/// weight can hide from a dummy forward pass (a ReLU or max drops it) and
/// still poison real inputs.
pub fn check_finite_weights(bytes: &[u8]) -> Result<(), ModelError> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| ModelError::Format(format!("corrupt tensor data: {e}")))?;
    let mut names = st.names();
    names.sort();
    for name in names {
        let view = st
            .tensor(name)
            .map_err(|e| ModelError::Format(format!("tensor `{name}`: {e}")))?;
        if view.dtype() != safetensors::Dtype::F32 {
            continue; // refused later with the expected dtype named
        }
        let bad = view
            .data()
            .chunks_exact(4)
            .position(|c| !f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite());
        if let Some(i) = bad {
            return Err(ModelError::Format(format!(
                "tensor `{name}` holds a non-finite value (NaN or inf) at element {i}"
            )));
        }
    }
    Ok(())
}

/// Parses a model file, checks its config and every tensor against it (see
/// [`Predictor::from_bytes`]), runs a dummy forward pass at batch 2 and checks
/// every output is finite. Returns the loaded predictor.
pub fn validate_model_bytes(bytes: &[u8], device: &Device) -> Result<Predictor, ModelError> {
    let cfg = super::io::read_config(bytes)?;
    check_forward_memory(&cfg, VALIDATION_BATCH)?;
    check_finite_weights(bytes)?;
    let predictor = Predictor::from_bytes(bytes, device)?;
    let cfg = predictor.config();
    let batch: Vec<_> = (0..VALIDATION_BATCH)
        .map(|k| synthetic_sample(cfg, k))
        .collect();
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
