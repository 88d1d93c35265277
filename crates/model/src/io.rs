//! The model file: one safetensors file, all tensors f32, metadata
//! `fusionloc.config` = the [`ModelConfig`] JSON and `fusionloc.format` =
//! [`FORMAT_VERSION`]. Loading checks every tensor's presence, dtype and
//! shape against the config and names the first mismatch.

use super::config::ModelConfig;
use super::error::ModelError;
use super::net::BACKBONE_PREFIX;
use super::output::{BETA0, GAMMA0};
use super::spec::expected_tensors;
use candle_core::safetensors::Load;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use safetensors::SafeTensors;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

pub const CONFIG_KEY: &str = "fusionloc.config";
pub const FORMAT_KEY: &str = "fusionloc.format";
pub const FORMAT_VERSION: &str = "1";

fn fmt_shape(s: &[usize]) -> String {
    format!("f32 {s:?}")
}

/// The expected shape of `name` in a mismatch error, with the config setting
/// that decides it where a shape depends on more than the layer widths.
fn expected_desc(cfg: &ModelConfig, name: &str, shape: &[usize]) -> String {
    if name.starts_with("scan.attention.out.") {
        let per = match cfg.scan_attention {
            crate::ScanAttention::Point => "one weight per point",
            crate::ScanAttention::Channel => "one per point and channel",
        };
        format!(
            "{} (the config's scan_attention = \"{}\": {per})",
            fmt_shape(shape),
            cfg.scan_attention
        )
    } else {
        fmt_shape(shape)
    }
}

/// Serialises named tensors with `cfg` after checking them against it.
/// `loss.beta`/`loss.gamma`, when absent, are written with their initial values.
pub fn tensors_to_bytes(
    tensors: &BTreeMap<String, Tensor>,
    cfg: &ModelConfig,
) -> Result<Vec<u8>, ModelError> {
    let expected = expected_tensors(cfg)?;
    let mut out: Vec<(String, Tensor)> = Vec::with_capacity(expected.len());
    for (name, shape) in &expected {
        let t = match tensors.get(name) {
            Some(t) => t.clone(),
            None if name == "loss.beta" => Tensor::full(BETA0 as f32, 1, &Device::Cpu)?,
            None if name == "loss.gamma" => Tensor::full(GAMMA0 as f32, 1, &Device::Cpu)?,
            None => {
                return Err(ModelError::Mismatch {
                    name: name.clone(),
                    expected: fmt_shape(shape),
                    found: "missing".into(),
                })
            }
        };
        if t.dims() != shape.as_slice() || t.dtype() != DType::F32 {
            return Err(ModelError::Mismatch {
                name: name.clone(),
                expected: expected_desc(cfg, name, shape),
                found: format!("{:?} {:?}", t.dtype(), t.dims()),
            });
        }
        out.push((name.clone(), t.to_device(&Device::Cpu)?.contiguous()?));
    }
    if let Some(extra) = tensors.keys().find(|k| !expected.contains_key(*k)) {
        return Err(ModelError::Mismatch {
            name: extra.clone(),
            expected: format!("no such tensor in a {} model", cfg.variant),
            found: "present".into(),
        });
    }
    let json = serde_json::to_string(cfg).map_err(|e| ModelError::Config(e.to_string()))?;
    let meta = HashMap::from([
        (CONFIG_KEY.to_string(), json),
        (FORMAT_KEY.to_string(), FORMAT_VERSION.to_string()),
    ]);
    safetensors::serialize(out, Some(meta)).map_err(|e| ModelError::Format(e.to_string()))
}

/// The tensors of a `VarMap` by name.
pub fn varmap_tensors(varmap: &VarMap) -> BTreeMap<String, Tensor> {
    let data = match varmap.data().lock() {
        Ok(d) => d,
        Err(p) => p.into_inner(),
    };
    data.iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

/// The model file's bytes for a `VarMap` (network + loss) and its config.
pub fn model_to_bytes(varmap: &VarMap, cfg: &ModelConfig) -> Result<Vec<u8>, ModelError> {
    tensors_to_bytes(&varmap_tensors(varmap), cfg)
}

/// Writes bytes atomically (see [`crate::fsutil::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    Ok(crate::fsutil::write_atomic(path, bytes)?)
}

/// Saves the model (atomic write).
pub fn save_model(path: &Path, varmap: &VarMap, cfg: &ModelConfig) -> Result<(), ModelError> {
    write_atomic(path, &model_to_bytes(varmap, cfg)?)
}

/// Reads only the config of a model file's bytes.
pub fn read_config(bytes: &[u8]) -> Result<ModelConfig, ModelError> {
    let (_, meta) = SafeTensors::read_metadata(bytes)
        .map_err(|e| ModelError::Format(format!("not a safetensors file: {e}")))?;
    let md = meta
        .metadata()
        .as_ref()
        .ok_or_else(|| ModelError::Format("no metadata (not a FusionLoc model file)".into()))?;
    match md.get(FORMAT_KEY) {
        Some(v) if v == FORMAT_VERSION => {}
        Some(v) => {
            return Err(ModelError::Format(format!(
                "model format version {v}, this build reads {FORMAT_VERSION}"
            )))
        }
        None => {
            return Err(ModelError::Format(format!(
                "metadata lacks `{FORMAT_KEY}` (not a FusionLoc model file)"
            )))
        }
    }
    let json = md
        .get(CONFIG_KEY)
        .ok_or_else(|| ModelError::Format(format!("metadata lacks `{CONFIG_KEY}`")))?;
    let cfg: ModelConfig = serde_json::from_str(json)
        .map_err(|e| ModelError::Format(format!("bad `{CONFIG_KEY}` JSON: {e}")))?;
    cfg.validate()?;
    Ok(cfg)
}

/// Parses and checks a model file's bytes: the config, then every tensor's
/// name, dtype and shape against it (first mismatch named).
pub fn load_model_bytes(
    bytes: &[u8],
    device: &Device,
) -> Result<(ModelConfig, HashMap<String, Tensor>), ModelError> {
    let cfg = read_config(bytes)?;
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| ModelError::Format(format!("corrupt tensor data: {e}")))?;
    let expected = expected_tensors(&cfg)?;
    let mut out = HashMap::with_capacity(expected.len());
    for (name, shape) in &expected {
        let view = st.tensor(name).map_err(|_| ModelError::Mismatch {
            name: name.clone(),
            expected: fmt_shape(shape),
            found: "missing".into(),
        })?;
        if view.dtype() != safetensors::Dtype::F32 || view.shape() != shape.as_slice() {
            return Err(ModelError::Mismatch {
                name: name.clone(),
                expected: expected_desc(&cfg, name, shape),
                found: format!("{:?} {:?}", view.dtype(), view.shape()),
            });
        }
        out.insert(name.clone(), view.load(device)?);
    }
    let mut names = st.names();
    names.sort();
    if let Some(extra) = names.into_iter().find(|n| !expected.contains_key(*n)) {
        return Err(ModelError::Mismatch {
            name: extra.to_string(),
            expected: format!("no such tensor in a {} model", cfg.variant),
            found: "present".into(),
        });
    }
    Ok((cfg, out))
}

/// A model file's bytes with its config's `calibration` replaced (tensors
/// unchanged, checked as on load). What `fusionloc eval` writes.
pub fn with_calibration(
    bytes: &[u8],
    calibration: Option<super::uncertainty::Calibration>,
) -> Result<Vec<u8>, ModelError> {
    let (mut cfg, tensors) = load_model_bytes(bytes, &Device::Cpu)?;
    cfg.calibration = calibration;
    cfg.validate()?;
    tensors_to_bytes(&tensors.into_iter().collect(), &cfg)
}

/// [`load_model_bytes`] on a file.
pub fn load_model_file(
    path: &Path,
    device: &Device,
) -> Result<(ModelConfig, HashMap<String, Tensor>), ModelError> {
    let bytes = std::fs::read(path)?;
    load_model_bytes(&bytes, device)
}

/// Copies loaded tensors into a `VarMap` whose variables were created by
/// `PoseNet::new` + `PoseLoss::new` (resuming training).
pub fn fill_varmap(
    varmap: &mut VarMap,
    tensors: &HashMap<String, Tensor>,
) -> Result<(), ModelError> {
    for (k, t) in tensors {
        varmap.set_one(k, t)?;
    }
    Ok(())
}

/// What an import changed.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportReport {
    pub imported: usize,
    pub skipped: Vec<String>,
}

/// Replaces the image backbone of a model (`model_bytes`) with a torchvision
/// ResNet `state_dict` saved as safetensors (`tv_bytes`): tensor `X` becomes
/// `image.backbone.X`; `fc.*` and `*.num_batches_tracked` are skipped;
/// f16/bf16/f64 are converted to f32. Every backbone tensor must be present
/// with the right shape. Returns the new model bytes.
pub fn import_torchvision(
    model_bytes: &[u8],
    tv_bytes: &[u8],
) -> Result<(Vec<u8>, ImportReport), ModelError> {
    let (cfg, tensors) = load_model_bytes(model_bytes, &Device::Cpu)?;
    if !cfg.inputs().image {
        return Err(ModelError::Config(format!(
            "variant {} has no image backbone",
            cfg.variant
        )));
    }
    let st = SafeTensors::deserialize(tv_bytes)
        .map_err(|e| ModelError::Format(format!("torchvision file is not safetensors: {e}")))?;
    let expected = expected_tensors(&cfg)?;
    let mut tensors: BTreeMap<String, Tensor> = tensors.into_iter().collect();
    let mut skipped = Vec::new();
    let mut imported = 0;
    let mut names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
    names.sort();
    for name in &names {
        if name.starts_with("fc.") || name.ends_with("num_batches_tracked") {
            skipped.push(name.clone());
            continue;
        }
        let target = format!("{BACKBONE_PREFIX}{name}");
        let shape = expected.get(&target).ok_or_else(|| ModelError::Mismatch {
            name: name.clone(),
            expected: format!("no such tensor in a {:?} backbone", cfg.backbone),
            found: "present".into(),
        })?;
        let view = st
            .tensor(name)
            .map_err(|e| ModelError::Format(e.to_string()))?;
        if view.shape() != shape.as_slice() {
            return Err(ModelError::Mismatch {
                name: name.clone(),
                expected: fmt_shape(shape),
                found: format!("{:?} {:?}", view.dtype(), view.shape()),
            });
        }
        let t = match view.dtype() {
            safetensors::Dtype::F32
            | safetensors::Dtype::F16
            | safetensors::Dtype::BF16
            | safetensors::Dtype::F64 => view.load(&Device::Cpu)?.to_dtype(DType::F32)?,
            d => {
                return Err(ModelError::Mismatch {
                    name: name.clone(),
                    expected: fmt_shape(shape),
                    found: format!("{d:?} {:?}", view.shape()),
                })
            }
        };
        tensors.insert(target, t);
        imported += 1;
    }
    if let Some(missing) = expected
        .keys()
        .filter_map(|k| k.strip_prefix(BACKBONE_PREFIX))
        .find(|k| !names.iter().any(|n| n == k))
    {
        return Err(ModelError::Mismatch {
            name: missing.to_string(),
            expected: fmt_shape(&expected[&format!("{BACKBONE_PREFIX}{missing}")]),
            found: "missing from the torchvision file".into(),
        });
    }
    let bytes = tensors_to_bytes(&tensors, &cfg)?;
    Ok((bytes, ImportReport { imported, skipped }))
}
