//! CPU fast paths for the ResNet backbone: eval (below) and training
//! ([`train`], the same packed GEMM without BN folding).
//!
//! candle's CPU conv2d builds its im2col tile by tile with strided scalar
//! copies and runs many small GEMMs. For inference we instead keep
//! activations channel-last (NHWC), fold every batch norm into its conv
//! (`w' = w * scale`, `b' = shift`), build the whole im2col matrix with
//! contiguous channel-run copies in parallel, and do one large GEMM per conv.
//! The result equals the reference path up to float summation order
//! (checked in the tests). Training uses the kernels of [`train`] instead.

pub mod amx;
pub mod gemm;
mod precision;
#[cfg(test)]
mod test_support;
pub mod train;
pub mod winograd;

mod ops;
mod resnet;

pub use ops::{conv2d_nhwc, conv2d_nhwc_im2col};
// The ops the training kernels ([`train`]) build on.
use ops::{col2im, f32_contiguous, pool_hw, pool_window, MaxPool3x3s2Nhwc};
pub use precision::{bf16_unavailable, ParsePrecisionError, Precision, NO_AMX_ENV};
pub use resnet::{ConvEngine, FusedBlock, FusedConv, FusedResNet, Nhwc, BATCH_MAX_PIXELS};

/// A per-thread override of an on/off switch (`None`: the switch's own
/// rule decides).
type SwitchOverride = std::thread::LocalKey<std::cell::Cell<Option<bool>>>;

/// Runs `f` with `key` set to `Some(on)` on this thread, restoring its
/// previous value afterwards (also on panic): the `with_*` A/B switches of
/// [`train`] and [`winograd`].
fn with_override<T>(key: &'static SwitchOverride, on: bool, f: impl FnOnce() -> T) -> T {
    struct Restore(&'static SwitchOverride, Option<bool>);
    impl Drop for Restore {
        fn drop(&mut self) {
            self.0.with(|o| o.set(self.1));
        }
    }
    let _restore = Restore(key, key.with(|o| o.replace(Some(on))));
    f()
}

#[cfg(test)]
mod tests {
    use super::gemm::AlignedBuf;
    use super::*;
    use crate::layers::BatchNorm;
    use crate::shapes::{conv_layers, Backbone, ConvLayerShape};
    use candle_core::Tensor;
    use candle_core::{DType, Device};
    use candle_nn::Conv2d;
    use candle_nn::{Conv2dConfig, Module, VarBuilder, VarMap};

    /// Deterministic values in `[lo, hi)`.
    fn uniform(len: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                lo + (hi - lo) * ((s >> 40) as f32 / (1u64 << 24) as f32)
            })
            .collect()
    }

    /// A conv with He-scaled weights and a batch norm with random affine
    /// parameters and running statistics.
    fn random_conv_bn(l: &ConvLayerShape, seed: u64) -> (Conv2d, BatchNorm) {
        let dev = Device::Cpu;
        let fan_in = (l.cin * l.k * l.k) as f32;
        let a = (6.0 / fan_in).sqrt();
        let w = uniform(l.cout * l.cin * l.k * l.k, seed, -a, a);
        let w = Tensor::from_vec(w, (l.cout, l.cin, l.k, l.k), &dev).unwrap();
        let conv = Conv2d::new(
            w,
            None,
            Conv2dConfig {
                padding: l.pad,
                stride: l.stride,
                ..Default::default()
            },
        );
        let c = l.cout;
        let t = |v: Vec<f32>| Tensor::from_vec(v, c, &dev).unwrap();
        let map = std::collections::HashMap::from([
            ("weight".to_string(), t(uniform(c, seed + 1, 0.5, 1.5))),
            ("bias".to_string(), t(uniform(c, seed + 2, -0.3, 0.3))),
            (
                "running_mean".to_string(),
                t(uniform(c, seed + 3, -0.3, 0.3)),
            ),
            ("running_var".to_string(), t(uniform(c, seed + 4, 0.5, 1.5))),
        ]);
        let bn = BatchNorm::new(c, VarBuilder::from_tensors(map, DType::F32, &dev)).unwrap();
        (conv, bn)
    }

    fn engines() -> Vec<ConvEngine> {
        let mut e = vec![ConvEngine::Candle];
        if gemm::available() {
            e.push(ConvEngine::Packed);
        } else {
            eprintln!("no AVX-512F or AVX2 on this CPU: the packed engine is not tested");
        }
        e
    }

    /// Every engine's conv, and the packed engine's also in both forms of
    /// the 3x3 stride-1 convs (direct and Winograd).
    fn fused_convs(conv: &Conv2d, bn: &BatchNorm) -> Vec<(String, FusedConv)> {
        let mut v = Vec::new();
        for engine in engines() {
            v.push((
                format!("{engine:?}"),
                FusedConv::with_engine(conv, bn, engine).unwrap(),
            ));
            if engine == ConvEngine::Packed {
                for (name, w) in [("direct", false), ("Winograd", true)] {
                    v.push((
                        format!("Packed ({name})"),
                        FusedConv::with_engine_form(conv, bn, engine, w).unwrap(),
                    ));
                }
            }
        }
        v
    }

    /// Issue 8: every engine agrees with candle's NCHW conv2d + batch norm
    /// (the training/reference path) within 1e-4 of the output's scale, for
    /// every convolution shape of ResNet-18 and ResNet-34 at 256x256
    /// (batch 2, so the im2col also crosses images).
    #[test]
    fn fast_convs_match_reference_for_every_resnet18_and_34_conv_shape() {
        let dev = Device::Cpu;
        let mut shapes: Vec<ConvLayerShape> = Vec::new();
        for kind in [Backbone::Resnet18, Backbone::Resnet34] {
            for l in conv_layers(kind, 256) {
                if !shapes.contains(&l) {
                    shapes.push(l);
                }
            }
        }
        assert_eq!(shapes.len(), 11, "{shapes:?}");
        for (i, l) in shapes.iter().enumerate() {
            let (conv, bn) = random_conv_bn(l, 10 * i as u64);
            let n = 2 * l.cin * l.size_in * l.size_in;
            let x = Tensor::from_vec(
                uniform(n, 7 + i as u64, -1.0, 1.0),
                (2, l.cin, l.size_in, l.size_in),
                &dev,
            )
            .unwrap();
            let want = bn
                .forward_axis(&conv.forward(&x).unwrap(), 1, false)
                .unwrap();
            let scale = want
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let x_nhwc = x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
            for (engine, fused) in fused_convs(&conv, &bn) {
                for relu in [false, true] {
                    let got = fused
                        .forward(&x_nhwc, relu)
                        .unwrap()
                        .permute((0, 3, 1, 2))
                        .unwrap();
                    let want = if relu {
                        want.relu().unwrap()
                    } else {
                        want.clone()
                    };
                    assert_eq!(got.dims(), want.dims(), "{l:?}");
                    let d = (got - want)
                        .unwrap()
                        .abs()
                        .unwrap()
                        .max_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                    assert!(
                        d <= 1e-4 * scale.max(1.0),
                        "{engine} {l:?}: max deviation {d} (output scale {scale})"
                    );
                }
            }
        }
    }

    /// Max |a - b| over max |b|, and RMS(a - b) over RMS(b).
    fn rel_dev(a: &[f32], b: &[f32]) -> (f32, f32) {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
        let max = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        let (mut e2, mut b2) = (0f64, 0f64);
        for (x, y) in a.iter().zip(b) {
            e2 += ((x - y) as f64).powi(2);
            b2 += (*y as f64).powi(2);
        }
        (max / scale, (e2 / b2.max(1e-30)).sqrt() as f32)
    }

    /// Issue 17: the bf16 AMX engine against the fp32 packed engine for
    /// every conv shape of ResNet-18/34 at 256x256, random weights and BN
    /// statistics, with and without residual + ReLU. bf16 keeps 8 bits of
    /// mantissa (relative rounding <= 2^-9 per factor), so over these sums
    /// the RMS error is ~2e-3 of the output's RMS: allowed 5e-3, and 2e-2 of
    /// the output's largest value for any single output.
    #[test]
    fn bf16_convs_match_fp32_for_every_resnet18_and_34_conv_shape() {
        if let Err(e) = amx::hw_support() {
            eprintln!("no AMX here ({e}): the bf16 engine is not tested");
            return;
        }
        let mut shapes: Vec<ConvLayerShape> = Vec::new();
        for kind in [Backbone::Resnet18, Backbone::Resnet34] {
            for l in conv_layers(kind, 256) {
                if !shapes.contains(&l) {
                    shapes.push(l);
                }
            }
        }
        assert_eq!(shapes.len(), 11);
        for (i, l) in shapes.iter().enumerate() {
            let (conv, bn) = random_conv_bn(l, 40 + 10 * i as u64);
            let x = uniform(l.cin * l.size_in * l.size_in, 3 + i as u64, -1.0, 1.0);
            let x = Nhwc {
                data: AlignedBuf::from_slice(&x),
                b: 1,
                h: l.size_in,
                w: l.size_in,
                c: l.cin,
            };
            let fp32 = FusedConv::with_engine(&conv, &bn, ConvEngine::Packed).unwrap();
            let bf16 = FusedConv::with_engine(&conv, &bn, ConvEngine::Amx).unwrap();
            assert_eq!(bf16.engine(), ConvEngine::Amx);
            // converting a loaded fp32 conv gives the same weights
            let converted = fp32.to_bf16().unwrap();
            let want = fp32.forward_nhwc(&x, None, false).unwrap();
            let got = bf16.forward_nhwc(&x, None, false).unwrap();
            let got2 = converted.forward_nhwc(&x, None, false).unwrap();
            assert_eq!(got.data.as_slice(), got2.data.as_slice(), "{l:?}");
            let (max, rms) = rel_dev(got.data.as_slice(), want.data.as_slice());
            assert!(max <= 2e-2 && rms <= 5e-3, "{l:?}: max {max}, rms {rms}");
            // residual + ReLU in the store
            let res = Nhwc {
                data: AlignedBuf::from_slice(&uniform(want.data.len(), 99, -1.0, 1.0)),
                ..want.clone()
            };
            let want = fp32.forward_nhwc(&x, Some(&res), true).unwrap();
            let got = bf16.forward_nhwc(&x, Some(&res), true).unwrap();
            let (max, rms) = rel_dev(got.data.as_slice(), want.data.as_slice());
            assert!(
                max <= 2e-2 && rms <= 5e-3,
                "{l:?} +res relu: max {max}, rms {rms}"
            );
        }
    }

    /// The whole bf16 backbone (ResNet-18, random weights, trained-like BN
    /// statistics) against fp32, and a bf16 batch against single images bit
    /// for bit.
    #[test]
    fn bf16_backbone_matches_fp32_and_batches_like_single_images() {
        if amx::hw_support().is_err() {
            return;
        }
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let net = crate::backbone::ResNet::new(
            Backbone::Resnet18,
            VarBuilder::from_varmap(&vm, DType::F32, &dev),
        )
        .unwrap();
        let x = Tensor::from_vec(
            uniform(3 * 3 * 64 * 64, 11, -2.0, 2.0),
            (3, 3, 64, 64),
            &dev,
        )
        .unwrap();
        // move the running statistics off (0, 1)
        net.forward(&x, true).unwrap();
        let fp32 = net.fuse_with(ConvEngine::Packed).unwrap();
        let bf16 = fp32.clone().into_precision(Precision::Bf16).unwrap();
        assert_eq!(bf16.engine(), ConvEngine::Amx);
        assert!(bf16.clone().into_precision(Precision::Fp32).is_err());
        let want = fp32
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let got = bf16.forward(&x).unwrap();
        let all = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (max, rms) = rel_dev(&all, &want);
        assert!(max <= 3e-2 && rms <= 2e-2, "backbone: max {max}, rms {rms}");
        for i in 0..3 {
            let one = bf16.forward(&x.narrow(0, i, 1).unwrap()).unwrap();
            assert_eq!(
                one.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                got.get(i).unwrap().to_vec1::<f32>().unwrap(),
                "image {i}"
            );
        }
    }

    #[test]
    fn fused_conv_matches_conv_then_bn_on_odd_sizes() {
        let dev = Device::Cpu;
        for (k, stride, pad, cin, cout) in [
            (7, 2, 3, 3, 8),
            (3, 1, 1, 5, 4),
            (3, 2, 1, 4, 6),
            (1, 2, 0, 4, 6),
            (3, 1, 1, 16, 32),
        ] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let w = Tensor::randn(0f32, 0.5, (cout, cin, k, k), &dev).unwrap();
            let conv = Conv2d::new(
                w,
                None,
                Conv2dConfig {
                    padding: pad,
                    stride,
                    ..Default::default()
                },
            );
            let bn = BatchNorm::new(cout, vb).unwrap();
            let x = Tensor::randn(0f32, 1.0, (2, cin, 13, 10), &dev).unwrap();
            // move the running stats off (0, 1)
            bn.forward_axis(&conv.forward(&x).unwrap(), 1, true)
                .unwrap();
            let want = bn
                .forward_axis(&conv.forward(&x).unwrap(), 1, false)
                .unwrap();
            for (engine, fused) in fused_convs(&conv, &bn) {
                let got = fused
                    .forward(
                        &x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap(),
                        false,
                    )
                    .unwrap()
                    .permute((0, 3, 1, 2))
                    .unwrap();
                assert_eq!(got.dims(), want.dims(), "k{k} s{stride}");
                let d = (got - &want)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(d < 1e-4, "{engine} k{k} s{stride}: {d}");
            }
        }
    }

    #[test]
    fn nhwc_max_pool_matches_torch_padding() {
        let dev = Device::Cpu;
        // negative inputs: zero padding would be wrong here, -inf is right
        let x = (Tensor::randn(0f32, 1.0, (2, 4, 9, 8), &dev).unwrap() - 5.0).unwrap();
        let got = x
            .permute((0, 2, 3, 1))
            .unwrap()
            .contiguous()
            .unwrap()
            .apply_op1_no_bwd(&MaxPool3x3s2Nhwc)
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap();
        let big = 100f64;
        let padded = (x + big)
            .unwrap()
            .pad_with_zeros(2, 1, 1)
            .unwrap()
            .pad_with_zeros(3, 1, 1)
            .unwrap();
        let want = (padded.max_pool2d_with_stride(3, 2).unwrap() - big).unwrap();
        assert_eq!(got.dims(), want.dims());
        let d = (got - want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-4, "{d}");
    }
}
