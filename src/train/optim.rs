//! Adam with PyTorch's semantics (`torch.optim.Adam`, not AdamW).
//!
//! For every parameter `p` with gradient `g`, at its step `t` (1-based):
//! ```text
//! g  <- g + wd * p                      (L2 weight decay, before the moments)
//! m  <- b1 * m + (1 - b1) * g
//! v  <- b2 * v + (1 - b2) * g^2
//! p  <- p - (lr / (1 - b1^t)) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
//! ```
//! Parameters without a gradient in a step are skipped (their step count does
//! not advance), as torch does for `grad is None`. The state (m, v and the step
//! count per parameter) is keyed by parameter name so it survives a save / load
//! round trip exactly, whatever the order the parameters are given in.

use super::tensorfile::{read_safetensors, write_safetensors};
use super::TrainError;
use candle_core::{backprop::GradStore, CpuStorage, InplaceOp3, Layout, Tensor, Var};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Metadata key holding [`AdamState`] as JSON in a safetensors file.
pub const OPTIM_METADATA_KEY: &str = "fusionloc.optim";
const M_PREFIX: &str = "optim.m.";
const V_PREFIX: &str = "optim.v.";

/// Adam hyper-parameters; defaults are the paper's (lr = wd = 1e-4) with torch's betas/eps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// L2 penalty added to the gradient (torch's `weight_decay`).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
        }
    }
}

impl AdamConfig {
    pub fn validate(&self) -> Result<(), TrainError> {
        let ok = self.lr.is_finite()
            && self.lr >= 0.0
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.eps.is_finite()
            && self.eps >= 0.0
            && self.weight_decay.is_finite()
            && self.weight_decay >= 0.0;
        if ok {
            Ok(())
        } else {
            Err(TrainError::Invalid(format!(
                "Adam hyper-parameters out of range: {self:?}"
            )))
        }
    }
}

/// The scalar part of the optimizer state (the tensors m and v travel separately).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    pub config: AdamConfig,
    /// Steps taken per parameter name.
    pub steps: BTreeMap<String, u64>,
}

struct Param {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    step: u64,
}

/// Whether the fused in-place CPU step applies: every tensor on the CPU,
/// f32, contiguous from offset 0, and of one size.
fn fused_cpu(ts: &[&Tensor]) -> bool {
    let n = ts[0].elem_count();
    ts.iter().all(|t| {
        t.device().is_cpu()
            && t.dtype() == candle_core::DType::F32
            && t.elem_count() == n
            && t.layout().contiguous_offsets() == Some((0, n))
    })
}

fn cpu_f32<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<f32>()?[a..b]),
        None => candle_core::bail!("fused Adam needs contiguous tensors"),
    }
}

fn cpu_f32_mut<'a>(s: &'a mut CpuStorage, l: &Layout) -> candle_core::Result<&'a mut [f32]> {
    match (l.contiguous_offsets(), s) {
        (Some((a, b)), CpuStorage::F32(v)) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("fused Adam needs contiguous f32 tensors"),
    }
}

/// Elements per parallel chunk of the fused passes.
const ADAM_CHUNK: usize = 1 << 15;

/// `m <- beta * m + (1 - beta) * g'` (`square`: `g'^2`), `g' = g + wd * p`,
/// in place on `m`; sources `(g, p)`. The float operations are those of the
/// tensor-op path.
struct FusedMoment {
    beta: f64,
    weight_decay: f64,
    square: bool,
}

impl InplaceOp3 for FusedMoment {
    fn name(&self) -> &'static str {
        "adam-moment"
    }

    fn cpu_fwd(
        &self,
        sm: &mut CpuStorage,
        lm: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
        sp: &CpuStorage,
        lp: &Layout,
    ) -> candle_core::Result<()> {
        let g = cpu_f32(sg, lg)?;
        let p = cpu_f32(sp, lp)?;
        let m = cpu_f32_mut(sm, lm)?;
        let (beta, one_minus, wd) = (
            self.beta as f32,
            (1.0 - self.beta) as f32,
            self.weight_decay as f32,
        );
        let (decay, square) = (self.weight_decay != 0.0, self.square);
        m.par_chunks_mut(ADAM_CHUNK)
            .zip(g.par_chunks(ADAM_CHUNK).zip(p.par_chunks(ADAM_CHUNK)))
            .for_each(|(m, (g, p))| {
                for ((m, g), p) in m.iter_mut().zip(g).zip(p) {
                    let g = if decay { g + p * wd } else { *g };
                    let g = if square { g * g } else { g };
                    *m = *m * beta + g * one_minus;
                }
            });
        Ok(())
    }
}

/// `p <- p - step_size * m / (sqrt(v) / bias2_sqrt + eps)` in place on `p`;
/// sources `(m, v)`.
struct FusedParam {
    step_size: f64,
    bias2_sqrt: f64,
    eps: f64,
}

impl InplaceOp3 for FusedParam {
    fn name(&self) -> &'static str {
        "adam-param"
    }

    fn cpu_fwd(
        &self,
        sp: &mut CpuStorage,
        lp: &Layout,
        sm: &CpuStorage,
        lm: &Layout,
        sv: &CpuStorage,
        lv: &Layout,
    ) -> candle_core::Result<()> {
        let m = cpu_f32(sm, lm)?;
        let v = cpu_f32(sv, lv)?;
        let p = cpu_f32_mut(sp, lp)?;
        let (step, inv_b2, eps) = (
            self.step_size as f32,
            (1.0 / self.bias2_sqrt) as f32,
            self.eps as f32,
        );
        p.par_chunks_mut(ADAM_CHUNK)
            .zip(m.par_chunks(ADAM_CHUNK).zip(v.par_chunks(ADAM_CHUNK)))
            .for_each(|(p, (m, v))| {
                for ((p, m), v) in p.iter_mut().zip(m).zip(v) {
                    let denom = v.sqrt() * inv_b2 + eps;
                    *p -= (m / denom) * step;
                }
            });
        Ok(())
    }
}

/// Adam over named candle variables.
pub struct Adam {
    config: AdamConfig,
    params: Vec<Param>,
}

impl Adam {
    /// `params`: (unique name, variable). Moments start at zero.
    pub fn new(params: Vec<(String, Var)>, config: AdamConfig) -> Result<Self, TrainError> {
        config.validate()?;
        let mut seen = std::collections::HashSet::new();
        let mut out = Vec::with_capacity(params.len());
        for (name, var) in params {
            if !seen.insert(name.clone()) {
                return Err(TrainError::Invalid(format!(
                    "duplicate parameter name {name}"
                )));
            }
            let m = var.zeros_like()?;
            let v = var.zeros_like()?;
            out.push(Param {
                name,
                var,
                m,
                v,
                step: 0,
            });
        }
        Ok(Self {
            config,
            params: out,
        })
    }

    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// Number of parameters (tensors) optimised.
    pub fn len(&self) -> usize {
        self.params.len()
    }

    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// The largest per-parameter step count (= optimizer steps taken when every
    /// parameter gets a gradient each step).
    pub fn steps(&self) -> u64 {
        self.params.iter().map(|p| p.step).max().unwrap_or(0)
    }

    /// Backpropagates `loss` and applies one step.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<(), TrainError> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// One Adam step with the given gradients.
    pub fn step(&mut self, grads: &GradStore) -> Result<(), TrainError> {
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.config;
        for p in self.params.iter_mut() {
            let Some(g) = grads.get(p.var.as_tensor()) else {
                continue;
            };
            p.step += 1;
            let t = p.step as i32;
            let bias1 = 1.0 - beta1.powi(t);
            let bias2_sqrt = (1.0 - beta2.powi(t)).sqrt();
            let step_size = lr / bias1;
            if crate::model::fast::train::enabled()
                && fused_cpu(&[p.var.as_tensor(), g, &p.m, &p.v])
            {
                // three in-place passes, no temporaries (same arithmetic as below)
                let theta = p.var.as_tensor();
                p.m.inplace_op3(
                    g,
                    theta,
                    &FusedMoment {
                        beta: beta1,
                        weight_decay,
                        square: false,
                    },
                )?;
                p.v.inplace_op3(
                    g,
                    theta,
                    &FusedMoment {
                        beta: beta2,
                        weight_decay,
                        square: true,
                    },
                )?;
                theta.inplace_op3(
                    &p.m,
                    &p.v,
                    &FusedParam {
                        step_size,
                        bias2_sqrt,
                        eps,
                    },
                )?;
                continue;
            }
            let theta = p.var.as_tensor().detach();
            let g = if weight_decay != 0.0 {
                (g + theta.affine(weight_decay, 0.0)?)?
            } else {
                g.clone()
            };
            let m = ((&p.m * beta1)? + (&g * (1.0 - beta1))?)?;
            let v = ((&p.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let denom = ((v.sqrt()? / bias2_sqrt)? + eps)?;
            let update = ((&m / &denom)? * step_size)?;
            p.var.set(&(theta - update)?)?;
            p.m = m;
            p.v = v;
        }
        Ok(())
    }

    /// The scalar state (hyper-parameters and step counts).
    pub fn state(&self) -> AdamState {
        AdamState {
            config: self.config,
            steps: self
                .params
                .iter()
                .map(|p| (p.name.clone(), p.step))
                .collect(),
        }
    }

    /// The moment tensors, named `optim.m.<param>` and `optim.v.<param>`.
    /// They share storage with the optimizer's, which the next CPU step
    /// updates in place: write them out before stepping again.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(self.params.len() * 2);
        for p in &self.params {
            out.push((format!("{M_PREFIX}{}", p.name), p.m.clone()));
            out.push((format!("{V_PREFIX}{}", p.name), p.v.clone()));
        }
        out
    }

    /// Restores a state saved by [`Adam::state`] + [`Adam::state_tensors`].
    /// Every parameter must be present with the same shape; hyper-parameters
    /// are taken from the saved state.
    pub fn load_state(
        &mut self,
        state: &AdamState,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<(), TrainError> {
        state.config.validate()?;
        if state.steps.len() != self.params.len() {
            return Err(TrainError::StateMismatch(format!(
                "saved state has {} parameters, the model has {}",
                state.steps.len(),
                self.params.len()
            )));
        }
        let mut restored = Vec::with_capacity(self.params.len());
        for p in &self.params {
            let step = *state.steps.get(&p.name).ok_or_else(|| {
                TrainError::StateMismatch(format!("no saved state for parameter {}", p.name))
            })?;
            let get = |prefix: &str| -> Result<Tensor, TrainError> {
                let key = format!("{prefix}{}", p.name);
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| TrainError::StateMismatch(format!("missing tensor {key}")))?;
                if t.dims() != p.var.dims() {
                    return Err(TrainError::StateMismatch(format!(
                        "{key}: shape {:?}, parameter has {:?}",
                        t.dims(),
                        p.var.dims()
                    )));
                }
                Ok(t.to_dtype(p.var.dtype())?.to_device(p.var.device())?)
            };
            restored.push((get(M_PREFIX)?, get(V_PREFIX)?, step));
        }
        for (p, (m, v, step)) in self.params.iter_mut().zip(restored) {
            p.m = m;
            p.v = v;
            p.step = step;
        }
        self.config = state.config;
        Ok(())
    }

    /// Saves the optimizer state alone as a safetensors file.
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let json = serde_json::to_string(&self.state())
            .map_err(|e| TrainError::Invalid(format!("serialising optimizer state: {e}")))?;
        let meta = HashMap::from([(OPTIM_METADATA_KEY.to_string(), json)]);
        write_safetensors(path, &self.state_tensors(), meta)
    }

    /// Loads a state written by [`Adam::save`] into this optimizer.
    pub fn load(&mut self, path: &Path) -> Result<(), TrainError> {
        let device = self
            .params
            .first()
            .map(|p| p.var.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        let (tensors, meta) = read_safetensors(path, &device)?;
        let json = meta
            .get(OPTIM_METADATA_KEY)
            .ok_or_else(|| TrainError::format(path, format!("no {OPTIM_METADATA_KEY} metadata")))?;
        let state: AdamState = serde_json::from_str(json)
            .map_err(|e| TrainError::format(path, format!("bad optimizer metadata: {e}")))?;
        self.load_state(&state, &tensors)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// torch.optim.Adam in plain f64, for one parameter vector and the loss
    /// `sum(c_i * p_i^2 + p_i)` (gradient `2 c_i p_i + 1`). `decoupled` = AdamW's
    /// decay instead, to show the two differ.
    fn reference(
        p0: &[f64],
        c: &[f64],
        cfg: &AdamConfig,
        steps: usize,
        decoupled: bool,
    ) -> Vec<Vec<f64>> {
        let mut p = p0.to_vec();
        let mut m = vec![0.0; p.len()];
        let mut v = vec![0.0; p.len()];
        let mut out = Vec::new();
        for t in 1..=steps {
            for i in 0..p.len() {
                let mut g = 2.0 * c[i] * p[i] + 1.0;
                if decoupled {
                    p[i] -= cfg.lr * cfg.weight_decay * p[i];
                } else {
                    g += cfg.weight_decay * p[i];
                }
                m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * g;
                v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * g * g;
                let b1 = 1.0 - cfg.beta1.powi(t as i32);
                let b2 = 1.0 - cfg.beta2.powi(t as i32);
                let denom = v[i].sqrt() / b2.sqrt() + cfg.eps;
                p[i] -= cfg.lr / b1 * m[i] / denom;
            }
            out.push(p.clone());
        }
        out
    }

    fn quad_loss(var: &Var, c: &Tensor) -> Tensor {
        let t = var.as_tensor();
        ((t.sqr().unwrap() * c).unwrap() + t)
            .unwrap()
            .sum_all()
            .unwrap()
    }

    #[test]
    fn matches_hand_computed_torch_adam_with_l2() {
        let dev = Device::Cpu;
        let p0 = [0.5f64, -1.25, 2.0, 0.0, -0.03];
        let c = [1.0f64, 0.5, -0.25, 3.0, 10.0];
        let cfg = AdamConfig {
            lr: 0.05,
            weight_decay: 0.1,
            ..Default::default()
        };
        let var = Var::from_tensor(&Tensor::new(&p0.map(|x| x as f32), &dev).unwrap()).unwrap();
        let ct = Tensor::new(&c.map(|x| x as f32), &dev).unwrap();
        let mut opt = Adam::new(vec![("p".into(), var.clone())], cfg).unwrap();
        let expect = reference(&p0, &c, &cfg, 5, false);
        for exp in expect.iter() {
            opt.backward_step(&quad_loss(&var, &ct)).unwrap();
            let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
            for (g, e) in got.iter().zip(exp) {
                assert!((*g as f64 - e).abs() < 1e-5, "got {got:?} expected {exp:?}");
            }
        }
        assert_eq!(opt.steps(), 5);
        // The reference is sensitive to the decay form: AdamW or no decay would
        // fail the comparison above.
        let adamw = reference(&p0, &c, &cfg, 5, true);
        let cfg0 = AdamConfig {
            weight_decay: 0.0,
            ..cfg
        };
        let none = reference(&p0, &c, &cfg0, 5, false);
        let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        for other in [&adamw[4], &none[4]] {
            let max = got
                .iter()
                .zip(other.iter())
                .map(|(g, o)| (*g as f64 - o).abs())
                .fold(0.0, f64::max);
            assert!(max > 1e-4, "{max}");
        }
    }

    #[test]
    fn first_step_moves_each_param_by_about_lr() {
        // Adam's first step is lr * sign(g) (up to eps) whatever the gradient scale.
        let dev = Device::Cpu;
        let var = Var::from_tensor(&Tensor::new(&[1000f32, -0.001], &dev).unwrap()).unwrap();
        let ct = Tensor::new(&[1f32, 100.0], &dev).unwrap();
        let cfg = AdamConfig {
            lr: 0.01,
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt = Adam::new(vec![("p".into(), var.clone())], cfg).unwrap();
        opt.backward_step(&quad_loss(&var, &ct)).unwrap();
        let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        assert!((got[0] - 999.99).abs() < 1e-3, "{got:?}");
        // Gradient 2 * 100 * -0.001 + 1 = 0.8 > 0: one lr down.
        assert!((got[1] - (-0.001 - 0.01)).abs() < 1e-5, "{got:?}");
    }

    #[test]
    fn save_load_resumes_exactly() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adam.safetensors");
        let init = [0.3f32, -0.7, 1.1];
        let ct = Tensor::new(&[1f32, 2.0, 0.5], &dev).unwrap();
        let cfg = AdamConfig {
            lr: 0.02,
            weight_decay: 0.01,
            ..Default::default()
        };
        // Straight through: 6 steps.
        let a = Var::from_tensor(&Tensor::new(&init, &dev).unwrap()).unwrap();
        let mut oa = Adam::new(vec![("w".into(), a.clone())], cfg).unwrap();
        for _ in 0..6 {
            oa.backward_step(&quad_loss(&a, &ct)).unwrap();
        }
        // 3 steps, save, new optimizer on a copy of the weights, load, 3 steps.
        let b = Var::from_tensor(&Tensor::new(&init, &dev).unwrap()).unwrap();
        let mut ob = Adam::new(vec![("w".into(), b.clone())], cfg).unwrap();
        for _ in 0..3 {
            ob.backward_step(&quad_loss(&b, &ct)).unwrap();
        }
        ob.save(&path).unwrap();
        let c = Var::from_tensor(&b.as_tensor().copy().unwrap()).unwrap();
        let mut oc = Adam::new(
            vec![("w".into(), c.clone())],
            AdamConfig { lr: 123.0, ..cfg },
        )
        .unwrap();
        oc.load(&path).unwrap();
        assert_eq!(oc.config().lr, cfg.lr);
        assert_eq!(oc.steps(), 3);
        for _ in 0..3 {
            oc.backward_step(&quad_loss(&c, &ct)).unwrap();
        }
        let va: Vec<f32> = a.as_tensor().to_vec1().unwrap();
        let vc: Vec<f32> = c.as_tensor().to_vec1().unwrap();
        assert_eq!(va, vc);
        // A fresh optimizer (no load) diverges: the test can fail.
        let d = Var::from_tensor(&b.as_tensor().copy().unwrap()).unwrap();
        let mut od = Adam::new(vec![("w".into(), d.clone())], cfg).unwrap();
        for _ in 0..3 {
            od.backward_step(&quad_loss(&d, &ct)).unwrap();
        }
        let vd: Vec<f32> = d.as_tensor().to_vec1().unwrap();
        assert_ne!(va, vd);
    }

    #[test]
    fn load_rejects_mismatched_state() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adam.safetensors");
        let a = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &dev).unwrap()).unwrap();
        let oa = Adam::new(vec![("w".into(), a)], AdamConfig::default()).unwrap();
        oa.save(&path).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[1f32, 2.0, 3.0], &dev).unwrap()).unwrap();
        let mut ob = Adam::new(vec![("w".into(), b)], AdamConfig::default()).unwrap();
        assert!(matches!(ob.load(&path), Err(TrainError::StateMismatch(_))));
        let c = Var::from_tensor(&Tensor::new(&[1f32, 2.0], &dev).unwrap()).unwrap();
        let mut oc = Adam::new(vec![("other".into(), c)], AdamConfig::default()).unwrap();
        assert!(matches!(oc.load(&path), Err(TrainError::StateMismatch(_))));
        std::fs::write(&path, b"not a safetensors file").unwrap();
        assert!(matches!(oc.load(&path), Err(TrainError::Format { .. })));
    }

    #[test]
    fn skips_parameters_without_gradient() {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::new(&[1f32], &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[2f32], &dev).unwrap()).unwrap();
        let mut opt = Adam::new(
            vec![("a".into(), a.clone()), ("b".into(), b.clone())],
            AdamConfig::default(),
        )
        .unwrap();
        opt.backward_step(&a.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap();
        assert_eq!(opt.state().steps["a"], 1);
        assert_eq!(opt.state().steps["b"], 0);
        assert_eq!(b.as_tensor().to_vec1::<f32>().unwrap(), vec![2.0]);
    }
}
