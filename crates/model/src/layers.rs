//! Small building blocks with torch semantics: batch norm (batch statistics
//! and running-stat update in train mode), layer norm, dropout, linear.
//!
//! candle-nn's `BatchNorm` is close to torch's but its running statistics are
//! updated from a non-detached graph and it cannot normalise a channel-last
//! layout; candle-nn's fused `layer_norm` op has no backward pass. Both are
//! therefore written here from differentiable primitives.

use super::fast::train::{self as train_kernels, BnStatsCell};
use candle_core::{DType, Result, Tensor, Var, D};
use candle_nn::{Init, VarBuilder};

/// Tensor names of batch-norm running statistics: kept in the model file and
/// the `VarMap`, but never optimised.
pub const RUNNING_STAT_SUFFIXES: [&str; 2] = ["running_mean", "running_var"];

/// torch's `BatchNorm{1,2}d`: eps 1e-5, momentum 0.1, affine.
/// Tensors: `weight`, `bias`, `running_mean`, `running_var`, all `(C,)`.
#[derive(Debug, Clone)]
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    channels: usize,
    eps: f64,
    momentum: f64,
}

impl BatchNorm {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        let rm = vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?;
        let rv = vb.get_with_hints(channels, "running_var", Init::Const(1.0))?;
        Ok(Self {
            weight,
            bias,
            // Shares storage with the VarMap's variables when built from one,
            // so updates land in what is saved.
            running_mean: Var::from_tensor(&rm)?,
            running_var: Var::from_tensor(&rv)?,
            channels,
            eps: 1e-5,
            momentum: 0.1,
        })
    }

    /// Normalises along `axis` (the channel axis: 1 for `(B,C)`/`(B,C,H,W)`,
    /// `rank-1` for channel-last tensors).
    ///
    /// Train: batch mean and biased variance over every other axis; running
    /// stats become `(1-m)*old + m*batch` with the unbiased variance (torch).
    /// Eval: running statistics, as one scale and shift.
    pub fn forward_axis(&self, x: &Tensor, axis: usize, train: bool) -> Result<Tensor> {
        self.forward_axis_act(x, axis, train, false)
    }

    /// [`BatchNorm::forward_axis`] followed by ReLU; one fused op in train
    /// mode on a channel-last CPU tensor.
    pub fn forward_axis_relu(&self, x: &Tensor, axis: usize, train: bool) -> Result<Tensor> {
        self.forward_axis_act(x, axis, train, true)
    }

    /// Whether train mode over `axis` of `x` runs as one op of the CPU
    /// training kernels (channel-last f32 on the CPU, kernels on), where
    /// [`BatchNorm::forward_axis_relu`] costs no more than
    /// [`BatchNorm::forward_axis`]; elsewhere its ReLU is candle's.
    pub fn fuses_relu(&self, x: &Tensor, axis: usize) -> bool {
        axis + 1 == x.rank()
            && x.device().is_cpu()
            && x.dtype() == DType::F32
            && train_kernels::enabled()
    }

    fn forward_axis_act(&self, x: &Tensor, axis: usize, train: bool, relu: bool) -> Result<Tensor> {
        let rank = x.rank();
        if axis >= rank || x.dim(axis)? != self.channels {
            candle_core::bail!(
                "batch norm over {} channels got shape {:?} (axis {axis})",
                self.channels,
                x.dims()
            );
        }
        let mut target = vec![1usize; rank];
        target[axis] = self.channels;
        let y = if train {
            let dims: Vec<usize> = (0..rank).filter(|d| *d != axis).collect();
            let n = x.elem_count() / self.channels;
            if n < 2 {
                candle_core::bail!(
                    "batch norm in train mode needs more than one value per channel, got {n} \
                     (use a batch of at least 2)"
                );
            }
            if self.fuses_relu(x, axis) {
                // Channel-last on the CPU: the fused kernels of fast::train.
                let cell = BnStatsCell::default();
                let y =
                    train_kernels::batch_norm(x, &self.weight, &self.bias, self.eps, relu, &cell)?;
                let stats = cell
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .take()
                    .ok_or_else(|| {
                        candle_core::Error::Msg("batch norm left no statistics".into())
                    })?;
                self.update_running_cpu(&stats.mean, &stats.var, n)?;
                return Ok(y);
            }
            let (mean, xc, var) = if axis + 1 == rank {
                // Channel-last: statistics as `ones(1, R) @ X`, a GEMV that is
                // several times faster than candle's strided reductions, in
                // both directions.
                let x2 = x.reshape((n, self.channels))?;
                let ones = Tensor::ones((1, n), x.dtype(), x.device())?;
                let mean = (ones.matmul(&x2)? / n as f64)?;
                let xc = x2.broadcast_sub(&mean)?;
                let var = (ones.matmul(&xc.sqr()?)? / n as f64)?;
                (
                    mean.reshape(target.as_slice())?,
                    xc.reshape(x.dims())?,
                    var.reshape(target.as_slice())?,
                )
            } else {
                let mean = (x.sum_keepdim(dims.clone())? / n as f64)?;
                let xc = x.broadcast_sub(&mean)?;
                let var = (xc.sqr()?.sum_keepdim(dims)? / n as f64)?;
                (mean, xc, var)
            };
            self.update_running(&mean, &var, n)?;
            let y = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
            y.broadcast_mul(&self.weight.reshape(target.as_slice())?)?
                .broadcast_add(&self.bias.reshape(target.as_slice())?)?
        } else {
            let (scale, shift) = self.eval_scale_shift()?;
            x.broadcast_mul(&scale.reshape(target.as_slice())?)?
                .broadcast_add(&shift.reshape(target.as_slice())?)?
        };
        if relu {
            y.relu()
        } else {
            Ok(y)
        }
    }

    /// Running stats `(1-m)*old + m*batch`, with the batch's biased variance
    /// `var` over `n` values made unbiased (torch).
    fn update_running(&self, mean: &Tensor, var: &Tensor, n: usize) -> Result<()> {
        let m = self.momentum;
        let new_mean = ((self.running_mean.as_detached_tensor() * (1.0 - m))?
            + (mean.detach().flatten_all()? * m)?)?;
        let new_var = ((self.running_var.as_detached_tensor() * (1.0 - m))?
            + (var.detach().flatten_all()? * (m * n as f64 / (n as f64 - 1.0)))?)?;
        self.running_mean.set(&new_mean)?;
        self.running_var.set(&new_var)
    }

    /// [`Self::update_running`] from CPU vectors, computed in place of
    /// candle's element-wise ops: for `C` values those cost more in dispatch
    /// (candle's thread pool) than in arithmetic, dozens of times a step.
    fn update_running_cpu(&self, mean: &[f32], var: &[f32], n: usize) -> Result<()> {
        let m = self.momentum;
        let (keep, wm, wv) = (
            (1.0 - m) as f32,
            m as f32,
            (m * n as f64 / (n as f64 - 1.0)) as f32,
        );
        for (running, batch, w) in [(&self.running_mean, mean, wm), (&self.running_var, var, wv)] {
            let old: Vec<f32> = running
                .as_detached_tensor()
                .to_dtype(DType::F32)?
                .to_vec1()?;
            if old.len() != batch.len() {
                candle_core::bail!(
                    "batch norm: {} running values for {} channels",
                    old.len(),
                    batch.len()
                );
            }
            let new: Vec<f32> = old
                .iter()
                .zip(batch)
                .map(|(r, b)| r * keep + b * w)
                .collect();
            let t =
                Tensor::from_vec(new, old.len(), running.device())?.to_dtype(running.dtype())?;
            running.set(&t)?;
        }
        Ok(())
    }

    /// Eval-mode affine form: `y = x * scale + shift`, both `(C,)`.
    pub fn eval_scale_shift(&self) -> Result<(Tensor, Tensor)> {
        let rv = self.running_var.as_detached_tensor();
        let rm = self.running_mean.as_detached_tensor();
        let scale = self.weight.div(&(rv + self.eps)?.sqrt()?)?;
        let shift = self.bias.sub(&rm.mul(&scale)?)?;
        Ok((scale, shift))
    }

    pub fn running_mean(&self) -> Tensor {
        self.running_mean.as_detached_tensor()
    }

    pub fn running_var(&self) -> Tensor {
        self.running_var.as_detached_tensor()
    }
}

/// LayerNorm over the last axis, eps 1e-5, tensors `weight`, `bias` `(C,)`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?,
            eps: 1e-5,
        })
    }

    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train && x.is_contiguous() && x.dtype() == DType::F32 {
            // Fused op (no backward pass): eval only.
            return candle_nn::ops::layer_norm(x, &self.weight, &self.bias, self.eps as f32);
        }
        let c = x.dim(D::Minus1)? as f64;
        let mean = (x.sum_keepdim(D::Minus1)? / c)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = (xc.sqr()?.sum_keepdim(D::Minus1)? / c)?;
        xc.broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// Inverted dropout (torch semantics), identity outside training or at p = 0.
pub fn dropout(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        candle_nn::ops::dropout(x, p)
    } else {
        Ok(x.clone())
    }
}

/// Softmax over the last axis; the fused kernel in eval, the differentiable
/// composition in training.
pub fn softmax_last(x: &Tensor, train: bool) -> Result<Tensor> {
    if train {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// `torch.nn.Linear` (weight `(out, in)`, bias `(out,)`) with torch's
/// default init: both U(-1/sqrt(in), 1/sqrt(in)).
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<candle_nn::Linear> {
    let bound = 1.0 / (in_dim.max(1) as f64).sqrt();
    let init = Init::Uniform {
        lo: -bound,
        up: bound,
    };
    let w = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
    let b = vb.get_with_hints(out_dim, "bias", init)?;
    Ok(candle_nn::Linear::new(w, Some(b)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    #[test]
    fn batch_norm_matches_torch_semantics() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let bn = BatchNorm::new(2, vb).unwrap();
        // (B=2, C=2, L=2): channel 0 values 1,2,3,4; channel 1 values 0,0,4,4.
        let x = Tensor::new(
            &[[[1f32, 2.], [0., 0.]], [[3., 4.], [4., 4.]]],
            &Device::Cpu,
        )
        .unwrap();
        let y = bn.forward_axis(&x, 1, true).unwrap();
        let y: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        // channel 0: mean 2.5, biased var 1.25
        let s = (1.25f32 + 1e-5).sqrt();
        assert!((y[0] - (1.0 - 2.5) / s).abs() < 1e-5);
        let rm: Vec<f32> = bn.running_mean().to_vec1().unwrap();
        let rv: Vec<f32> = bn.running_var().to_vec1().unwrap();
        assert!((rm[0] - 0.25).abs() < 1e-6 && (rm[1] - 0.2).abs() < 1e-6);
        // unbiased var of ch0 = 5/3; running = 0.9 + 0.1 * 5/3
        assert!((rv[0] - (0.9 + 0.1 * 5.0 / 3.0)).abs() < 1e-6, "{rv:?}");
        // the update is visible through the VarMap (so it is saved)
        let data = vm.data().lock().unwrap();
        let saved: Vec<f32> = data["running_mean"].as_tensor().to_vec1().unwrap();
        assert_eq!(saved, rm);
        drop(data);
        // eval uses running stats
        let ye: Vec<f32> = bn
            .forward_axis(&x, 1, false)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((ye[0] - (1.0 - 0.25) / (rv[0] + 1e-5).sqrt()).abs() < 1e-5);
        // a single value per channel cannot be batch-normalised
        let one = Tensor::zeros((1, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(bn.forward_axis(&one, 1, true).is_err());
    }

    #[test]
    fn channel_last_batch_norm_equals_channel_first() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 2.0, (4, 5, 3), &dev).unwrap();
        let mk = || {
            let vm = VarMap::new();
            let bn = BatchNorm::new(3, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
            (vm, bn)
        };
        let (_a, bn_a) = mk();
        let (_b, bn_b) = mk();
        let last = bn_a.forward_axis(&x, 2, true).unwrap();
        let first = bn_b
            .forward_axis(
                &x.permute((0, 2, 1)).unwrap().contiguous().unwrap(),
                1,
                true,
            )
            .unwrap()
            .permute((0, 2, 1))
            .unwrap();
        let d = (last - first).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
        let (ra, rb) = (bn_a.running_var(), bn_b.running_var());
        let d = (ra - rb).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
    }

    #[test]
    fn layer_norm_paths_agree() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let ln = LayerNorm::new(4, vb).unwrap();
        let x = Tensor::new(&[[1f32, 2., 3., 10.], [0., -1., 5., 2.]], &Device::Cpu).unwrap();
        let a = ln.forward(&x, true).unwrap();
        let b = ln.forward(&x, false).unwrap();
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
    }
}
