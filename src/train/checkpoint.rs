//! Training checkpoints: model weights + optimizer state + epoch + RNG state
//! (+ the model and training configs) in one safetensors file.
//!
//! Layout: model tensors under `model.<name>`, Adam moments under
//! `optim.m.<name>` / `optim.v.<name>`; metadata key
//! [`CHECKPOINT_METADATA_KEY`] holds [`CheckpointMeta`] as JSON (epoch, RNG,
//! configs, optimizer scalars). Written atomically (temporary file, fsync, rename),
//! so a crash while saving leaves the previous checkpoint intact.

use super::optim::{Adam, AdamState};
use super::tensorfile::{read_safetensors, write_safetensors};
use super::TrainError;
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

pub const CHECKPOINT_METADATA_KEY: &str = "fusionloc.checkpoint";
pub const CHECKPOINT_FORMAT_VERSION: u32 = 1;
const MODEL_PREFIX: &str = "model.";

/// The exact position of a `ChaCha8Rng` stream, so resuming draws the same numbers.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// 32-byte seed, hex.
    pub seed: String,
    pub stream: u64,
    /// Word position in the stream (u128, as a decimal string for JSON).
    pub word_pos: String,
}

impl RngState {
    pub fn capture(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: hex::encode(rng.get_seed()),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    pub fn restore(&self) -> Result<ChaCha8Rng, TrainError> {
        let bytes = hex::decode(&self.seed)
            .map_err(|e| TrainError::Invalid(format!("RNG seed is not hex: {e}")))?;
        let seed: [u8; 32] = bytes
            .try_into()
            .map_err(|_| TrainError::Invalid("RNG seed must be 32 bytes".into()))?;
        let word_pos: u128 = self
            .word_pos
            .parse()
            .map_err(|e| TrainError::Invalid(format!("RNG word position: {e}")))?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(word_pos);
        Ok(rng)
    }
}

/// Everything in a checkpoint besides the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format_version: u32,
    /// Epochs completed; training resumes with epoch `epoch + 1` (1-based epochs).
    pub epoch: usize,
    /// Optimizer steps (batches) taken so far.
    pub global_step: u64,
    pub rng: RngState,
    /// The model config (JSON of `model::ModelConfig`).
    pub model_config: serde_json::Value,
    /// The trainer's settings, so `--resume` can check it continues the same run.
    pub train_config: serde_json::Value,
    pub optim: AdamState,
}

/// A loaded checkpoint: metadata, model tensors (prefix stripped) and optimizer tensors.
pub struct Checkpoint {
    pub meta: CheckpointMeta,
    pub model: HashMap<String, Tensor>,
    pub optim: HashMap<String, Tensor>,
}

/// Writes a checkpoint. `model` is every tensor of the model's VarMap (trainable
/// and batch-norm running statistics alike).
pub fn save_checkpoint(
    path: &Path,
    model: &[(String, Tensor)],
    optim: &Adam,
    meta: &CheckpointMeta,
) -> Result<(), TrainError> {
    let mut tensors: Vec<(String, Tensor)> = model
        .iter()
        .map(|(n, t)| (format!("{MODEL_PREFIX}{n}"), t.clone()))
        .collect();
    tensors.extend(optim.state_tensors());
    let mut meta = meta.clone();
    meta.optim = optim.state();
    let json = serde_json::to_string(&meta)
        .map_err(|e| TrainError::Invalid(format!("serialising checkpoint metadata: {e}")))?;
    write_safetensors(
        path,
        &tensors,
        HashMap::from([(CHECKPOINT_METADATA_KEY.to_string(), json)]),
    )
}

/// The model config stored in a checkpoint, from its header alone (no
/// tensors are read into memory beyond the file itself). Settings missing
/// from an older checkpoint take their serde defaults (the old forms).
pub fn checkpoint_model_config(path: &Path) -> Result<crate::model::ModelConfig, TrainError> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| TrainError::format(path, format!("not a safetensors file: {e}")))?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(CHECKPOINT_METADATA_KEY))
        .ok_or_else(|| {
            TrainError::format(
                path,
                format!("not a checkpoint: no {CHECKPOINT_METADATA_KEY} metadata"),
            )
        })?;
    let meta: CheckpointMeta = serde_json::from_str(json)
        .map_err(|e| TrainError::format(path, format!("bad checkpoint metadata: {e}")))?;
    serde_json::from_value(meta.model_config)
        .map_err(|e| TrainError::format(path, format!("checkpoint model config: {e}")))
}

/// Reads a checkpoint written by [`save_checkpoint`].
pub fn load_checkpoint(path: &Path, device: &Device) -> Result<Checkpoint, TrainError> {
    let (tensors, meta) = read_safetensors(path, device)?;
    let json = meta.get(CHECKPOINT_METADATA_KEY).ok_or_else(|| {
        TrainError::format(
            path,
            format!("not a checkpoint: no {CHECKPOINT_METADATA_KEY} metadata"),
        )
    })?;
    let meta: CheckpointMeta = serde_json::from_str(json)
        .map_err(|e| TrainError::format(path, format!("bad checkpoint metadata: {e}")))?;
    if meta.format_version != CHECKPOINT_FORMAT_VERSION {
        return Err(TrainError::format(
            path,
            format!(
                "checkpoint format version {} (this build reads {CHECKPOINT_FORMAT_VERSION})",
                meta.format_version
            ),
        ));
    }
    let mut model = HashMap::new();
    let mut optim = HashMap::new();
    for (name, t) in tensors {
        if let Some(n) = name.strip_prefix(MODEL_PREFIX) {
            model.insert(n.to_string(), t);
        } else if name.starts_with("optim.") {
            optim.insert(name, t);
        } else {
            return Err(TrainError::format(
                path,
                format!("unexpected tensor {name}"),
            ));
        }
    }
    Ok(Checkpoint { meta, model, optim })
}

/// A fresh seeded RNG for the trainer (stream 0).
pub fn rng_from_seed(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::optim::AdamConfig;
    use candle_core::Var;
    use rand::Rng;

    #[test]
    fn rng_state_round_trip_continues_the_stream() {
        let mut rng = rng_from_seed(42);
        for _ in 0..37 {
            let _: u32 = rng.random();
        }
        let st = RngState::capture(&rng);
        let mut back = st.restore().unwrap();
        let a: Vec<u64> = (0..10).map(|_| rng.random()).collect();
        let b: Vec<u64> = (0..10).map(|_| back.random()).collect();
        assert_eq!(a, b);
        let json = serde_json::to_string(&st).unwrap();
        let st2: RngState = serde_json::from_str(&json).unwrap();
        assert_eq!(st, st2);
        let mut bad = st.clone();
        bad.seed = "zz".into();
        assert!(bad.restore().is_err());
    }

    #[test]
    fn checkpoint_round_trip() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.ckpt.safetensors");
        let w = Var::from_tensor(&Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &dev).unwrap()).unwrap();
        let rm = Tensor::new(&[0.5f32, 0.25], &dev).unwrap();
        let mut opt = Adam::new(vec![("w".into(), w.clone())], AdamConfig::default()).unwrap();
        opt.backward_step(&w.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap();
        let rng = rng_from_seed(7);
        let meta = CheckpointMeta {
            format_version: CHECKPOINT_FORMAT_VERSION,
            epoch: 3,
            global_step: 12,
            rng: RngState::capture(&rng),
            model_config: serde_json::json!({"variant": "fusionloc"}),
            train_config: serde_json::json!({"batch": 4}),
            optim: opt.state(),
        };
        let model = vec![
            ("w".to_string(), w.as_tensor().clone()),
            ("bn.running_mean".to_string(), rm.clone()),
        ];
        save_checkpoint(&path, &model, &opt, &meta).unwrap();
        let ck = load_checkpoint(&path, &dev).unwrap();
        assert_eq!(ck.meta, meta);
        assert_eq!(ck.model.len(), 2);
        assert_eq!(
            ck.model["w"].to_vec2::<f32>().unwrap(),
            w.as_tensor().to_vec2::<f32>().unwrap()
        );
        assert_eq!(
            ck.model["bn.running_mean"].to_vec1::<f32>().unwrap(),
            vec![0.5, 0.25]
        );
        let w2 = Var::from_tensor(&ck.model["w"]).unwrap();
        let mut opt2 = Adam::new(vec![("w".into(), w2)], AdamConfig::default()).unwrap();
        opt2.load_state(&ck.meta.optim, &ck.optim).unwrap();
        assert_eq!(opt2.steps(), 1);
        // No temporary file is left behind.
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
    }

    #[test]
    fn rejects_non_checkpoints() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.safetensors");
        std::fs::write(&path, [1u8, 2, 3]).unwrap();
        assert!(matches!(
            load_checkpoint(&path, &dev),
            Err(TrainError::Format { .. })
        ));
        let t = Tensor::new(&[1f32], &dev).unwrap();
        write_safetensors(&path, &[("a".into(), t)], HashMap::new()).unwrap();
        assert!(matches!(
            load_checkpoint(&path, &dev),
            Err(TrainError::Format { .. })
        ));
        assert!(matches!(
            load_checkpoint(&dir.path().join("missing"), &dev),
            Err(TrainError::Io { .. })
        ));
    }
}
