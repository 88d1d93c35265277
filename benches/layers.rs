//! One benchmark per layer kind of the eval-mode CPU path, at the shapes
//! FusionLoc runs (ResNet-34, 256x256 images, d_I = d_P = 256, N_h = 2):
//!
//! * `conv/<shape>/{packed,amx_bf16,candle,conv2d_bn}`: every distinct
//!   backbone conv at batch 1 (and the last stage's 3x3 at batch 8) through
//!   the packed AVX-512 fp32 engine, the AMX bf16 engine (where the CPU has
//!   AMX), the candle-matmul engine, and candle's own conv2d plus batch norm
//!   (the training path). For the 3x3 stride-1 convs `packed` is the form
//!   this CPU gets by default and `packed_direct` / `packed_winograd` the
//!   im2col GEMM and Winograd F(2x2, 3x3) forms. Throughput is in FLOP of the
//!   direct conv (2 per MAC), so criterion's `elem/s` reads as FLOP/s (for
//!   Winograd: direct-equivalent).
//! * `backbone/{packed,amx_bf16,candle}/{1,8}`: the whole fused ResNet-34.
//! * `pool/max_3x3s2`, `fusion/block`, `heads/pose`: the rest of the network.
//! * `train_conv/<shape>/{kernels,im2col}`: one training convolution,
//!   forward and backward (both gradients; the stem's input has none), at
//!   batch 8 through the packed training kernels (`fast::train`) and through
//!   im2col + candle's matmul under candle's autograd (the path before issue
//!   16). FLOP = 3x the forward's.
//! * `train_conv_parts/<shape>/{fwd,fwd_dx,fwd_dw}`: the same kernels'
//!   forward alone and with only one gradient, so each gradient's cost is
//!   its difference to `fwd` (FLOP = the forward's).
//! * `train_bn/<rows>x<c>/{bn_relu,add_relu}`: the training batch norm
//!   (+ ReLU) and the residual add + ReLU, forward and backward, at the
//!   activation shapes of ResNet-34 at 256 x 256, batch 8 (rows = B H W).
//!   Throughput: elements.
//! * `winograd_weights/<C>x<C>/{load_time,from_torch}`: a 3x3 conv's
//!   Winograd matrices from torch-layout weights, through the serial
//!   load-time transform and the parallel one training uses.
//! * `train_backbone/resnet34_b8`: the whole backbone's training forward and
//!   backward at 256 x 256 (set `FUSIONLOC_NO_TRAIN_KERNELS=1` for the old
//!   path).
//!
//! Run: `cargo bench --bench layers` (`FUSIONLOC_BENCH_SECS` sets the
//! measurement time per point, default 3 s; results in docs/PERFORMANCE.md).

use candle_core::Var;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Module, VarBuilder, VarMap};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use fusionloc::model::fast::{self, amx, gemm, winograd, ConvEngine, FusedConv, Nhwc};
use fusionloc::model::BatchNorm;
use fusionloc::model::FusionBlock;
use fusionloc::model::PoseHeads;
use fusionloc::model::{conv_layers, ConvLayerShape, ResNet};
use fusionloc::model::{Backbone, ModelConfig, Norm, Variant};
use std::time::Duration;

fn secs() -> Duration {
    Duration::from_secs_f64(
        std::env::var("FUSIONLOC_BENCH_SECS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(3.0),
    )
}

fn engines() -> Vec<ConvEngine> {
    let mut e = Vec::new();
    if gemm::available() {
        e.push(ConvEngine::Packed);
    }
    if amx::available() {
        e.push(ConvEngine::Amx);
    }
    e.push(ConvEngine::Candle);
    e
}

fn engine_name(e: ConvEngine) -> &'static str {
    match e {
        ConvEngine::Packed => "packed",
        ConvEngine::Amx => "amx_bf16",
        ConvEngine::Candle => "candle",
    }
}

fn conv_bn(l: &ConvLayerShape, dev: &Device) -> (Conv2d, BatchNorm) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
    let w = Tensor::randn(0f32, 0.05, (l.cout, l.cin, l.k, l.k), dev).expect("weight");
    let conv = Conv2d::new(
        w,
        None,
        Conv2dConfig {
            padding: l.pad,
            stride: l.stride,
            ..Default::default()
        },
    );
    (conv, BatchNorm::new(l.cout, vb).expect("bn"))
}

fn name(l: &ConvLayerShape) -> String {
    format!(
        "{k}x{k}s{s}_{ci}-{co}_{h}px",
        k = l.k,
        s = l.stride,
        ci = l.cin,
        co = l.cout,
        h = l.size_in
    )
}

fn convs(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut shapes: Vec<(ConvLayerShape, usize)> = Vec::new();
    for l in conv_layers(Backbone::Resnet34, 256) {
        if !shapes.iter().any(|(s, _)| *s == l) {
            shapes.push((l, 1));
        }
    }
    // the last stage's 3x3 has only 64 output pixels per image: batch 8 too
    if let Some(&(last, _)) = shapes.iter().rfind(|(l, _)| l.k == 3 && l.stride == 1) {
        shapes.push((last, 8));
    }
    let mut g = c.benchmark_group("conv");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    for (l, b) in shapes {
        let (conv, bn) = conv_bn(&l, &dev);
        let x = Tensor::randn(0f32, 1.0, (b, l.cin, l.size_in, l.size_in), &dev).expect("x");
        let x_nhwc = x.permute((0, 2, 3, 1)).expect("p").contiguous().expect("c");
        let id = format!("{}_b{b}", name(&l));
        g.throughput(Throughput::Elements(2 * l.macs() * b as u64));
        for e in engines() {
            let f = FusedConv::with_engine(&conv, &bn, e).expect("fuse");
            match e {
                ConvEngine::Packed | ConvEngine::Amx => {
                    let xa = Nhwc::from_nhwc(&x_nhwc).expect("nhwc");
                    g.bench_function(BenchmarkId::new(&id, engine_name(e)), |bn| {
                        bn.iter(|| f.forward_nhwc(&xa, None, true).expect("conv"))
                    });
                    if e == ConvEngine::Packed && winograd::applies(l.k, l.stride, l.pad) {
                        for (name, w) in [("packed_direct", false), ("packed_winograd", true)] {
                            let d = FusedConv::with_engine_form(&conv, &bn, e, w).expect("fuse");
                            g.bench_function(BenchmarkId::new(&id, name), |bn| {
                                bn.iter(|| d.forward_nhwc(&xa, None, true).expect("conv"))
                            });
                        }
                    }
                }
                ConvEngine::Candle => {
                    g.bench_function(BenchmarkId::new(&id, engine_name(e)), |bn| {
                        bn.iter(|| f.forward(&x_nhwc, true).expect("conv"))
                    });
                }
            }
        }
        g.bench_function(BenchmarkId::new(&id, "conv2d_bn"), |bencher| {
            bencher.iter(|| {
                bn.forward_axis(&conv.forward(&x).expect("conv"), 1, false)
                    .expect("bn")
                    .relu()
                    .expect("relu")
            })
        });
    }
    g.finish();
}

fn backbone(c: &mut Criterion) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let net = ResNet::new(
        Backbone::Resnet34,
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )
    .expect("resnet");
    let flops = 2 * fusionloc::model::backbone_macs(Backbone::Resnet34, 256);
    let mut g = c.benchmark_group("backbone_resnet34_256");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    for e in engines() {
        let f = net.fuse_with(e).expect("fuse");
        for b in [1usize, 8] {
            let x = Tensor::randn(0f32, 1.0, (b, 3, 256, 256), &dev).expect("x");
            g.throughput(Throughput::Elements(flops * b as u64));
            g.bench_function(BenchmarkId::new(engine_name(e), b), |bn| {
                bn.iter(|| f.forward(&x).expect("forward"))
            });
        }
    }
    g.finish();
}

fn others(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut g = c.benchmark_group("other");
    g.sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    // after the stem: (1, 128, 128, 64)
    let x = Tensor::randn(0f32, 1.0, (1, 128, 128, 64), &dev).expect("x");
    let xa = Nhwc::from_nhwc(&x).expect("nhwc");
    g.bench_function("max_pool_3x3s2_64ch_128px", |bn| {
        bn.iter(|| xa.max_pool_3x3_s2())
    });
    // one fusion block over d = d_I + d_P, and the two pose heads, batch 8, eval
    let cfg = ModelConfig::new(Variant::FusionLoc);
    let d = cfg.d_img + cfg.d_scan;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let blk = FusionBlock::new(d, cfg.heads, Norm::Bn, vb.pp("f")).expect("fusion");
    let heads = PoseHeads::new(d, &cfg.head_hidden, false, vb.pp("h")).expect("heads");
    let f = Tensor::randn(0f32, 1.0, (8, d), &dev).expect("f");
    g.bench_function(format!("fusion_block_d{d}_b8"), |bn| {
        bn.iter(|| blk.forward(&f, false).expect("fusion"))
    });
    g.bench_function(format!("pose_heads_d{d}_b8"), |bn| {
        bn.iter(|| {
            (
                heads.position.forward(&f).expect("position"),
                heads.orientation.forward(&f).expect("orientation"),
            )
        })
    });
    g.finish();
}

/// ResNet-34's conv shapes at 256 x 256, each once, in network order.
fn resnet34_shapes() -> Vec<ConvLayerShape> {
    let mut shapes: Vec<ConvLayerShape> = Vec::new();
    for l in conv_layers(Backbone::Resnet34, 256) {
        if !shapes.contains(&l) {
            shapes.push(l);
        }
    }
    shapes
}

fn train_convs(c: &mut Criterion) {
    let dev = Device::Cpu;
    let shapes = resnet34_shapes();
    let mut g = c.benchmark_group("train_conv");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    let b = 8;
    type ConvFn = fn(&Tensor, &Tensor, usize, usize) -> candle_core::Result<Tensor>;
    let mut paths: Vec<(&str, ConvFn)> = vec![("im2col", fast::conv2d_nhwc_im2col)];
    if fast::train::available() {
        paths.insert(0, ("kernels", fast::train::conv2d));
    }
    for l in shapes {
        let x = Tensor::randn(0f32, 1.0, (b, l.size_in, l.size_in, l.cin), &dev).expect("x");
        // as in training: the image needs no gradient, every activation does
        let x = if l.cin == 3 {
            x
        } else {
            Var::from_tensor(&x).expect("var").as_tensor().clone()
        };
        let w = Var::from_tensor(
            &Tensor::randn(0f32, 0.05, (l.cout, l.cin, l.k, l.k), &dev).expect("w"),
        )
        .expect("var");
        g.throughput(Throughput::Elements(3 * 2 * l.macs() * b as u64));
        let id = format!("{}_b{b}", name(&l));
        for (path, f) in &paths {
            g.bench_function(BenchmarkId::new(&id, path), |bn| {
                bn.iter(|| {
                    let y = f(&x, w.as_tensor(), l.stride, l.pad).expect("conv");
                    y.sum_all().expect("sum").backward().expect("backward")
                })
            });
        }
    }
    g.finish();
}

/// `train_conv_parts/<shape>/{fwd,fwd_dx,fwd_dw}`: the kernels' forward
/// alone, and the forward with only the input or only the weight gradient
/// (the other operand a constant), so that each gradient's cost is the
/// difference to `fwd`. Throughput: the forward's FLOP per part.
fn train_conv_parts(c: &mut Criterion) {
    if !fast::train::available() {
        return;
    }
    let dev = Device::Cpu;
    let shapes = resnet34_shapes();
    let mut g = c.benchmark_group("train_conv_parts");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    let b = 8;
    for l in shapes {
        let x = Tensor::randn(0f32, 1.0, (b, l.size_in, l.size_in, l.cin), &dev).expect("x");
        let w = Tensor::randn(0f32, 0.05, (l.cout, l.cin, l.k, l.k), &dev).expect("w");
        let xv = Var::from_tensor(&x).expect("var");
        let wv = Var::from_tensor(&w).expect("var");
        g.throughput(Throughput::Elements(2 * l.macs() * b as u64));
        let id = format!("{}_b{b}", name(&l));
        g.bench_function(BenchmarkId::new(&id, "fwd"), |bn| {
            bn.iter(|| fast::train::conv2d(&x, &w, l.stride, l.pad).expect("conv"))
        });
        let parts: [(&str, &Tensor, &Tensor); 2] = [
            ("fwd_dx", xv.as_tensor(), &w),
            ("fwd_dw", &x, wv.as_tensor()),
        ];
        for (part, xx, ww) in parts {
            if part == "fwd_dx" && l.cin == 3 {
                continue;
            }
            g.bench_function(BenchmarkId::new(&id, part), |bn| {
                bn.iter(|| {
                    let y = fast::train::conv2d(xx, ww, l.stride, l.pad).expect("conv");
                    y.sum_all().expect("sum").backward().expect("backward")
                })
            });
        }
    }
    g.finish();
}

fn train_bn(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut g = c.benchmark_group("train_bn");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    // (H = W, C) after the stem and in each stage, batch 8
    for (hw, ch) in [(128, 64), (64, 64), (32, 128), (16, 256), (8, 512)] {
        let rows = 8 * hw * hw;
        let v = |seed: f32| {
            let t = Tensor::randn(seed, 1.0, (8, hw, hw, ch), &dev).expect("x");
            Var::from_tensor(&t).expect("var")
        };
        let (x, r) = (v(0.1), v(-0.1));
        let gamma = Var::from_tensor(&Tensor::ones(ch, DType::F32, &dev).expect("g")).expect("v");
        let beta = Var::from_tensor(&Tensor::zeros(ch, DType::F32, &dev).expect("b")).expect("v");
        let cell = fast::train::BnStatsCell::default();
        g.throughput(Throughput::Elements((rows * ch) as u64));
        let id = format!("{rows}x{ch}");
        g.bench_function(BenchmarkId::new(&id, "bn_relu"), |bn| {
            bn.iter(|| {
                let y = fast::train::batch_norm(&x, &gamma, &beta, 1e-5, true, &cell).expect("bn");
                y.sum_all().expect("sum").backward().expect("backward")
            })
        });
        g.bench_function(BenchmarkId::new(&id, "add_relu"), |bn| {
            bn.iter(|| {
                let y = fast::train::add_relu(&x, &r).expect("add");
                y.sum_all().expect("sum").backward().expect("backward")
            })
        });
    }
    g.finish();
}

fn train_backbone(c: &mut Criterion) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let net = ResNet::new(Backbone::Resnet34, vb).expect("resnet");
    let b = 8;
    let x = Tensor::randn(0f32, 1.0, (b, 3, 256, 256), &dev).expect("x");
    let macs: u64 = conv_layers(Backbone::Resnet34, 256)
        .iter()
        .map(|l| l.macs())
        .sum();
    let mut g = c.benchmark_group("train_backbone");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    g.throughput(Throughput::Elements(3 * 2 * macs * b as u64));
    let path = if fast::train::enabled() {
        "kernels"
    } else {
        "candle_ops"
    };
    g.bench_function(BenchmarkId::new(format!("resnet34_b{b}"), path), |bn| {
        bn.iter(|| {
            let y = net.forward(&x, true).expect("forward");
            y.sum_all().expect("sum").backward().expect("backward")
        })
    });
    g.finish();
}

/// `winograd_weights/<C_in>x<C_out>/{load_time,from_torch}`: building a
/// 3x3 conv's 16 Winograd matrices from torch-layout weights, as training
/// does twice a step per conv: through the load-time transform (the weights
/// re-laid out as `(9 C_in, C_out)`, then `WinogradWeights::new`: serial),
/// and `WinogradWeights::from_torch` (parallel over the output panels).
fn winograd_weights(c: &mut Criterion) {
    let mut g = c.benchmark_group("winograd_weights");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(secs());
    for ch in [64, 128, 256, 512] {
        let w: Vec<f32> = (0..ch * ch * 9).map(|i| (i % 97) as f32 * 0.01).collect();
        let id = format!("{ch}x{ch}");
        g.bench_function(BenchmarkId::new(&id, "load_time"), |bn| {
            bn.iter(|| {
                let mut kn = vec![0f32; 9 * ch * ch];
                for o in 0..ch {
                    for ci in 0..ch {
                        for t in 0..9 {
                            kn[(t * ch + ci) * ch + o] = w[(o * ch + ci) * 9 + t];
                        }
                    }
                }
                winograd::WinogradWeights::new(&kn, ch, ch)
            })
        });
        g.bench_function(BenchmarkId::new(&id, "from_torch"), |bn| {
            bn.iter(|| winograd::WinogradWeights::from_torch(&w, ch, ch, false))
        });
    }
    g.finish();
}

criterion_group!(
    benches,
    convs,
    backbone,
    others,
    train_convs,
    train_conv_parts,
    train_bn,
    train_backbone,
    winograd_weights
);
criterion_main!(benches);
