//! The tensors a config implies: names and shapes, found by building the
//! network against a recording `VarBuilder` backend (no weights allocated).
//! The single source of truth for model-file checks and backbone import.

use super::config::ModelConfig;
use super::error::ModelError;
use super::layers::RUNNING_STAT_SUFFIXES;
use super::loss::PoseLoss;
use super::net::PoseNet;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use parking_lot::Mutex;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::sync::Arc;

type Recorded = Arc<Mutex<BTreeMap<String, (Vec<usize>, Init)>>>;

struct Recorder(Recorded);

impl candle_nn::var_builder::SimpleBackend for Recorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.0
            .lock()
            .insert(name.to_string(), (s.dims().to_vec(), h));
        // A broadcast scalar: the right shape without allocating it.
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("unexpected unchecked tensor lookup `{name}`")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Every tensor of the model file of `cfg` (network + `loss.beta`,
/// `loss.gamma`), name -> shape, sorted by name. All are f32.
pub fn expected_tensors(cfg: &ModelConfig) -> Result<BTreeMap<String, Vec<usize>>, ModelError> {
    Ok(recorded(cfg)?
        .into_iter()
        .map(|(k, (s, _))| (k, s))
        .collect())
}

fn recorded(cfg: &ModelConfig) -> Result<BTreeMap<String, (Vec<usize>, Init)>, ModelError> {
    cfg.validate()?;
    let map: Recorded = Arc::new(Mutex::new(BTreeMap::new()));
    let vb = VarBuilder::from_backend(Box::new(Recorder(map.clone())), DType::F32, Device::Cpu);
    PoseNet::new(vb.clone(), cfg)?;
    PoseLoss::new(vb, cfg.loss_reduction)?;
    let out = map.lock().clone();
    Ok(out)
}

fn init_values(shape: &[usize], init: Init, rng: &mut ChaCha8Rng) -> Vec<f32> {
    use candle_nn::init::NormalOrUniform;
    let n: usize = shape.iter().product();
    let uniform = |lo: f64, up: f64, rng: &mut ChaCha8Rng| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..=up) as f32).collect()
    };
    let normal = |mean: f64, std: f64, rng: &mut ChaCha8Rng| -> Vec<f32> {
        match rand_distr::Normal::new(mean, std) {
            Ok(d) => (0..n).map(|_| rng.sample(d) as f32).collect(),
            Err(_) => vec![mean as f32; n],
        }
    };
    match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => uniform(lo, up, rng),
        Init::Randn { mean, stdev } => normal(mean, stdev, rng),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = fan.for_shape(&Shape::from(shape.to_vec())).max(1);
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => uniform(-(3f64.sqrt()) * std, 3f64.sqrt() * std, rng),
                NormalOrUniform::Normal => normal(0.0, std, rng),
            }
        }
    }
}

/// A fresh `VarMap` holding every variable of `cfg` (network and loss),
/// initialised reproducibly from `seed` (each tensor from its own stream,
/// seeded by `seed` and its name) with the layers' init rules.
/// Build the network on it with `VarBuilder::from_varmap`.
pub fn init_varmap(cfg: &ModelConfig, seed: u64, device: &Device) -> Result<VarMap, ModelError> {
    let rec = recorded(cfg)?;
    let varmap = VarMap::new();
    {
        let mut data = match varmap.data().lock() {
            Ok(d) => d,
            Err(p) => p.into_inner(),
        };
        for (name, (shape, init)) in rec {
            let mut h: u64 = 0xcbf29ce484222325;
            for b in name.bytes() {
                h = (h ^ b as u64).wrapping_mul(0x100000001b3);
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ h);
            let v = init_values(&shape, init, &mut rng);
            let t = Tensor::from_vec(v, shape, device)?;
            data.insert(name, candle_core::Var::from_tensor(&t)?);
        }
    }
    Ok(varmap)
}

/// Seeded variables plus the network and the loss built on them: what the
/// trainer and `model init` start from.
pub fn build_model(
    cfg: &ModelConfig,
    seed: u64,
    device: &Device,
) -> Result<(VarMap, PoseNet, PoseLoss), ModelError> {
    let varmap = init_varmap(cfg, seed, device)?;
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let net = PoseNet::new(vb.clone(), cfg)?;
    let loss = PoseLoss::for_config(vb, cfg)?;
    Ok((varmap, net, loss))
}

/// Whether a tensor name is a batch-norm running statistic (saved, not trained).
pub fn is_running_stat(name: &str) -> bool {
    RUNNING_STAT_SUFFIXES.iter().any(|s| name.ends_with(s))
}

/// Every variable of `varmap` except batch-norm running statistics, sorted
/// by name (a stable order for optimiser state).
pub fn trainable_vars(varmap: &VarMap) -> Vec<candle_core::Var> {
    named_trainable_vars(varmap)
        .into_iter()
        .map(|(_, v)| v)
        .collect()
}

/// [`trainable_vars`] with their names.
pub fn named_trainable_vars(varmap: &VarMap) -> Vec<(String, candle_core::Var)> {
    let data = match varmap.data().lock() {
        Ok(d) => d,
        Err(p) => p.into_inner(),
    };
    let mut v: Vec<(String, candle_core::Var)> = data
        .iter()
        .filter(|(k, _)| !is_running_stat(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Parameter count (running statistics excluded), from the config alone.
pub fn parameter_count(cfg: &ModelConfig) -> Result<usize, ModelError> {
    Ok(expected_tensors(cfg)?
        .iter()
        .filter(|(k, _)| !is_running_stat(k))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum())
}
