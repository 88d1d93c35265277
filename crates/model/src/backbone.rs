//! ResNet-18/34 (and a small ResNet-shaped CNN) with torchvision's module
//! layout and tensor names, so a torchvision `state_dict` saved as
//! safetensors loads unchanged (minus `fc.*` and `*.num_batches_tracked`).
//!
//! Input `(B, 3, S, S)`, output the global-average-pooled `(B, C)` with
//! `C = widths[3]` (512 for ResNet-18/34, 64 for `small`).

use super::fast::train as fast_train;
use super::fast::{conv2d_nhwc, ConvEngine, FusedBlock, FusedConv, FusedResNet};
use super::layers::BatchNorm;
use super::shapes::Backbone;
use candle_core::{Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Module, VarBuilder};

fn conv_nhwc(c: &Conv2d, x: &Tensor) -> Result<Tensor> {
    let cfg = c.config();
    conv2d_nhwc(x, c.weight(), cfg.stride, cfg.padding)
}

fn conv(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    vb: VarBuilder,
) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        padding: pad,
        stride,
        ..Default::default()
    };
    // torchvision's ResNet init: kaiming_normal_(mode="fan_out", relu).
    let init = candle_nn::Init::Kaiming {
        dist: candle_nn::init::NormalOrUniform::Normal,
        fan: candle_nn::init::FanInOut::FanOut,
        non_linearity: candle_nn::init::NonLinearity::ReLU,
    };
    let w = vb.get_with_hints((cout, cin, k, k), "weight", init)?;
    Ok(Conv2d::new(w, None, cfg))
}

/// torchvision `BasicBlock`: conv3x3(s) - bn - relu - conv3x3 - bn, + identity
/// or `downsample` (= `0`: conv1x1(s), `1`: bn), relu.
#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    downsample: Option<(Conv2d, BatchNorm)>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let downsample = if stride != 1 || cin != cout {
            let d = vb.pp("downsample");
            Some((
                conv(cin, cout, 1, stride, 0, d.pp("0"))?,
                BatchNorm::new(cout, d.pp("1"))?,
            ))
        } else {
            None
        };
        Ok(Self {
            conv1: conv(cin, cout, 3, stride, 1, vb.pp("conv1"))?,
            bn1: BatchNorm::new(cout, vb.pp("bn1"))?,
            conv2: conv(cout, cout, 3, 1, 1, vb.pp("conv2"))?,
            bn2: BatchNorm::new(cout, vb.pp("bn2"))?,
            downsample,
        })
    }

    fn fuse(&self, engine: ConvEngine) -> Result<FusedBlock> {
        Ok(FusedBlock {
            conv1: FusedConv::with_engine(&self.conv1, &self.bn1, engine)?,
            conv2: FusedConv::with_engine(&self.conv2, &self.bn2, engine)?,
            downsample: match &self.downsample {
                Some((c, bn)) => Some(FusedConv::with_engine(c, bn, engine)?),
                None => None,
            },
        })
    }

    /// NHWC version (CPU): same maths, channel-last, on the fused kernels
    /// of `fast::train` (BN + ReLU, add + ReLU).
    fn forward_nhwc(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self
            .bn1
            .forward_axis_relu(&conv_nhwc(&self.conv1, x)?, 3, train)?;
        let y = self
            .bn2
            .forward_axis(&conv_nhwc(&self.conv2, &y)?, 3, train)?;
        let id = match &self.downsample {
            Some((c, bn)) => bn.forward_axis(&conv_nhwc(c, x)?, 3, train)?,
            None => x.clone(),
        };
        if fast_train::enabled() {
            fast_train::add_relu(&y, &id)
        } else {
            (y + id)?.relu()
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self
            .bn1
            .forward_axis(&self.conv1.forward(x)?, 1, train)?
            .relu()?;
        let y = self.bn2.forward_axis(&self.conv2.forward(&y)?, 1, train)?;
        let id = match &self.downsample {
            Some((c, bn)) => bn.forward_axis(&c.forward(x)?, 1, train)?,
            None => x.clone(),
        };
        (y + id)?.relu()
    }
}

/// The image CNN, fc dropped.
#[derive(Debug, Clone)]
pub struct ResNet {
    conv1: Conv2d,
    bn1: BatchNorm,
    layers: Vec<Vec<BasicBlock>>,
    out_channels: usize,
}

impl ResNet {
    /// Tensors under `vb` use torchvision names (`conv1.weight`,
    /// `layer2.0.downsample.0.weight`, ...).
    pub fn new(kind: Backbone, vb: VarBuilder) -> Result<Self> {
        let widths = kind.widths();
        let blocks = kind.blocks();
        let stem = widths[0];
        let conv1 = conv(3, stem, 7, 2, 3, vb.pp("conv1"))?;
        let bn1 = BatchNorm::new(stem, vb.pp("bn1"))?;
        let mut layers = Vec::new();
        let mut cin = stem;
        for (i, (&w, &n)) in widths.iter().zip(blocks.iter()).enumerate() {
            let lvb = vb.pp(format!("layer{}", i + 1));
            let mut stage = Vec::new();
            for j in 0..n {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                stage.push(BasicBlock::new(cin, w, stride, lvb.pp(j.to_string()))?);
                cin = w;
            }
            layers.push(stage);
        }
        Ok(Self {
            conv1,
            bn1,
            layers,
            out_channels: cin,
        })
    }

    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// The eval-mode CPU fast path with the current weights and running
    /// statistics folded in (see `fast.rs`); rebuild it after weights change.
    pub fn fuse(&self) -> Result<FusedResNet> {
        self.fuse_with(ConvEngine::best())
    }

    /// [`ResNet::fuse`] with a chosen conv engine (benchmarks, tests).
    pub fn fuse_with(&self, engine: ConvEngine) -> Result<FusedResNet> {
        Ok(FusedResNet {
            stem: FusedConv::with_engine(&self.conv1, &self.bn1, engine)?,
            blocks: self
                .layers
                .iter()
                .flatten()
                .map(|b| b.fuse(engine))
                .collect::<Result<_>>()?,
        })
    }

    /// `(B, 3, S, S)` -> `(B, C)` (global average pool of the last stage).
    /// On the CPU the activations are kept channel-last and every conv is
    /// im2col + one GEMM (differentiable, several times faster than candle's
    /// CPU conv2d); elsewhere candle's NCHW conv2d (cuDNN) is used.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if x.device().is_cpu() {
            self.forward_nhwc(x, train)
        } else {
            self.forward_nchw(x, train)
        }
    }

    /// The NHWC CPU path of [`ResNet::forward`].
    pub fn forward_nhwc(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = x.permute((0, 2, 3, 1))?.contiguous()?;
        let x = self
            .bn1
            .forward_axis_relu(&conv_nhwc(&self.conv1, &x)?, 3, train)?;
        let mut x = if fast_train::enabled() {
            fast_train::max_pool_3x3_s2_train(&x)?
        } else {
            // MaxPool2d(3, 2, padding=1) on post-ReLU values: zero padding == -inf padding.
            let x = x.pad_with_zeros(1, 1, 1)?.pad_with_zeros(2, 1, 1)?;
            max_pool_3x3_s2_dims(&x, 1, 2)?
        };
        for stage in &self.layers {
            for b in stage {
                x = b.forward_nhwc(&x, train)?;
            }
        }
        x.mean((1, 2))
    }

    /// candle's NCHW conv2d path of [`ResNet::forward`] (any device).
    pub fn forward_nchw(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = self
            .bn1
            .forward_axis(&self.conv1.forward(x)?, 1, train)?
            .relu()?;
        // torch MaxPool2d(3, 2, padding=1): inputs are >= 0 after the ReLU, so
        // zero padding is equivalent to torch's -inf padding.
        let x = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
        let mut x = if train {
            max_pool_3x3_s2_diff(&x)?
        } else {
            x.max_pool2d_with_stride(3, 2)?
        };
        for stage in &self.layers {
            for b in stage {
                x = b.forward(&x, train)?;
            }
        }
        x.mean((2, 3))
    }
}

/// 3x3 / stride-2 max pool of an already padded `(B, C, H, W)` from
/// differentiable ops (candle's `max_pool2d` has no backward pass when the
/// kernel and stride differ): rows then columns, each the elementwise max of
/// three strided index selections. Same values as `max_pool2d_with_stride(3, 2)`.
fn max_pool_3x3_s2_diff(x: &Tensor) -> Result<Tensor> {
    max_pool_3x3_s2_dims(x, 2, 3)
}

/// The same pool over spatial axes `dh`, `dw` of any layout.
pub(crate) fn max_pool_3x3_s2_dims(x: &Tensor, dh: usize, dw: usize) -> Result<Tensor> {
    let pool = |x: &Tensor, dim: usize| -> Result<Tensor> {
        let n = x.dim(dim)?;
        let out = (n - 3) / 2 + 1;
        let pick = |d: u32| -> Result<Tensor> {
            let idx: Vec<u32> = (0..out as u32).map(|i| 2 * i + d).collect();
            x.index_select(&Tensor::new(idx.as_slice(), x.device())?, dim)
        };
        pick(0)?.maximum(&pick(1)?)?.maximum(&pick(2)?)
    };
    pool(&pool(x, dh)?, dw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::backbone_macs;

    #[test]
    fn nhwc_path_matches_candle_conv_values_and_gradients() {
        use candle_core::{DType, Device};
        use candle_nn::{VarBuilder, VarMap};
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let net = ResNet::new(
            Backbone::Small,
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .unwrap();
        // Sizes that stay even: candle's conv2d backward mis-sizes odd inputs
        // with stride 2 (it has no output padding); the NHWC path does not
        // (checked at the end).
        let x = Tensor::randn(0f32, 1.0, (3, 3, 64, 64), &dev).unwrap();
        let stats = |vm: &VarMap| -> Vec<f32> {
            let d = vm.data().lock().unwrap();
            let mut k: Vec<_> = d
                .keys()
                .filter(|k| k.contains("running"))
                .cloned()
                .collect();
            k.sort();
            k.iter()
                .flat_map(|k| d[k].as_tensor().to_vec1::<f32>().unwrap())
                .collect()
        };
        let s0 = stats(&vm);
        let a = net.forward_nchw(&x, true).unwrap();
        let s1 = stats(&vm);
        // undo the running-stat update so both paths start from the same state
        {
            let d = vm.data().lock().unwrap();
            let mut k: Vec<_> = d
                .keys()
                .filter(|k| k.contains("running"))
                .cloned()
                .collect();
            k.sort();
            for name in k {
                let v = if name.ends_with("running_mean") {
                    0.0
                } else {
                    1.0
                };
                let t = d[&name]
                    .as_tensor()
                    .ones_like()
                    .unwrap()
                    .affine(0.0, v)
                    .unwrap();
                d[&name].set(&t).unwrap();
            }
        }
        assert_eq!(stats(&vm), s0);
        let b = net.forward_nhwc(&x, true).unwrap();
        let s2 = stats(&vm);
        let close = |p: &[f32], q: &[f32], what: &str| {
            assert_eq!(p.len(), q.len());
            let scale = p.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-3);
            let d = p.iter().zip(q).fold(0f32, |m, (u, v)| m.max((u - v).abs()));
            assert!(d <= 1e-3 * scale, "{what}: {d} vs scale {scale}");
        };
        let fa: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let fb: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        close(&fa, &fb, "features");
        close(&s1, &s2, "running stats");
        // gradients of a non-trivial loss w.r.t. every backbone tensor
        let w = Tensor::randn(0f32, 1.0, a.dims(), &dev).unwrap();
        let ga = (&a * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (&b * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let d = vm.data().lock().unwrap();
        for (name, var) in d.iter().filter(|(k, _)| !k.contains("running")) {
            let p: Vec<f32> = ga
                .get(var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let q: Vec<f32> = gb
                .get(var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            close(&p, &q, name);
        }
        drop(d);
        let odd = Tensor::randn(0f32, 1.0, (2, 3, 45, 38), &dev).unwrap();
        let f = net.forward_nhwc(&odd, true).unwrap();
        let g = f.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let d = vm.data().lock().unwrap();
        assert!(g.get(&d["conv1.weight"]).is_some());
    }

    #[test]
    fn differentiable_max_pool_matches_candle() {
        let x = Tensor::arange(0f32, 2.0 * 3.0 * 11.0 * 9.0, &candle_core::Device::Cpu)
            .unwrap()
            .reshape((2, 3, 11, 9))
            .unwrap()
            .sin()
            .unwrap();
        let a = x.max_pool2d_with_stride(3, 2).unwrap();
        let b = max_pool_3x3_s2_diff(&x).unwrap();
        assert_eq!(a.dims(), b.dims());
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
    }

    #[test]
    fn resnet34_macs_match_the_known_figure() {
        // torchvision ResNet-34 at 224x224: 3.6 GMACs (fc excluded).
        let g = backbone_macs(Backbone::Resnet34, 224) as f64 / 1e9;
        assert!((g - 3.67).abs() < 0.05, "{g}");
        let g18 = backbone_macs(Backbone::Resnet18, 224) as f64 / 1e9;
        assert!((g18 - 1.82).abs() < 0.05, "{g18}");
    }
}
