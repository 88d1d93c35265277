//! Safetensors files of the trainer (checkpoints, optimiser state): tensors
//! plus string metadata, written atomically. Used by `checkpoint` and `optim`.

use super::TrainError;
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// Serialises tensors + string metadata to `path` atomically.
pub(crate) fn write_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> Result<(), TrainError> {
    // Tensors on an accelerator are copied to the CPU first so serialisation cannot fail later.
    let cpu: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.to_device(&Device::Cpu)?)))
        .collect::<Result<_, candle_core::Error>>()?;
    let bytes = safetensors::serialize(cpu.iter().map(|(n, t)| (n.as_str(), t)), Some(metadata))
        .map_err(|e| TrainError::format(path, format!("serialising: {e}")))?;
    write_atomic(path, &bytes)
}

/// Tensors by name and the string metadata of a safetensors file.
pub(crate) type TensorsAndMetadata = (HashMap<String, Tensor>, HashMap<String, String>);

/// Reads all tensors and the string metadata of a safetensors file.
pub(crate) fn read_safetensors(
    path: &Path,
    device: &Device,
) -> Result<TensorsAndMetadata, TrainError> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| TrainError::format(path, format!("not a safetensors file: {e}")))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| TrainError::format(path, format!("not a safetensors file: {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let t = Tensor::from_raw_buffer(
            view.data(),
            view.dtype()
                .try_into()
                .map_err(|e| TrainError::format(path, format!("tensor {name}: {e}")))?,
            view.shape(),
            device,
        )?;
        out.insert(name, t);
    }
    Ok((out, meta))
}

/// Writes `bytes` atomically (see [`crate::fsutil::write_atomic`]).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    crate::fsutil::write_atomic(path, bytes).map_err(|e| TrainError::io(path, e))
}
