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

use super::layers::BatchNorm;
use amx::PackedBf16;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use candle_nn::Conv2d;
use gemm::{AlignedBuf, Epilogue, ImageRows, PackedB, RowSource};
pub use precision::{bf16_unavailable, ParsePrecisionError, Precision, NO_AMX_ENV};
use rayon::prelude::*;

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

/// im2col of a contiguous NHWC `(B, H, W, C)` f32 tensor: rows
/// `(b, oy, ox)`, columns `(kh, kw, c)`; zero padding. Differentiable
/// (backward = col2im, a scatter-add).
#[derive(Debug, Clone, Copy)]
struct Im2ColNhwc {
    k: usize,
    stride: usize,
    pad: usize,
}

impl Im2ColNhwc {
    fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.pad - self.k) / self.stride + 1,
            (w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }
}

fn f32_contiguous<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fast path needs a contiguous tensor"),
    }
}

impl CustomOp1 for Im2ColNhwc {
    fn name(&self) -> &'static str {
        "im2col-nhwc"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(s, l)?;
        let (b, h, w, c) = l.shape().dims4()?;
        let (ho, wo) = self.out_hw(h, w);
        let (k, st, pad) = (self.k, self.stride, self.pad);
        let rows = ImageRows {
            x,
            b,
            h,
            w,
            c,
            k,
            stride: st,
            pad,
        };
        let row = rows.depth();
        let mut out = vec![0f32; b * ho * wo * row];
        // the packed engine's gather, one whole row at a time
        out.par_chunks_mut(row)
            .enumerate()
            .for_each(|(r, dst)| rows.gather(r, 0, dst));
        Ok((CpuStorage::F32(out), Shape::from((b * ho * wo, row))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, w, c) = arg.dims4()?;
        let op = Col2ImNhwc {
            k: self.k,
            stride: self.stride,
            pad: self.pad,
            dims: (b, h, w, c),
        };
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&op)?))
    }
}

/// The adjoint of [`Im2ColNhwc`]: sums column gradients back into `(B, H, W, C)`.
struct Col2ImNhwc {
    k: usize,
    stride: usize,
    pad: usize,
    dims: (usize, usize, usize, usize),
}

impl CustomOp1 for Col2ImNhwc {
    fn name(&self) -> &'static str {
        "col2im-nhwc"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_contiguous(s, l)?;
        let (b, h, w, c) = self.dims;
        let (k, st, pad) = (self.k, self.stride, self.pad);
        let ho = (h + 2 * pad - k) / st + 1;
        let wo = (w + 2 * pad - k) / st + 1;
        let row = k * k * c;
        if g.len() != b * ho * wo * row {
            candle_core::bail!(
                "col2im: gradient has {} values, expected {}",
                g.len(),
                b * ho * wo * row
            );
        }
        let out = col2im(g, self.dims, k, st, pad);
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, c))))
    }
}

/// col2im: sums the rows of an im2col gradient `g` (`(b*ho*wo, k*k*c)`,
/// columns `(kh, kw, c)`) back into a `(b, h, w, c)` image (the adjoint of
/// [`ImageRows::gather`]). One image row per task, summed in a fixed order.
fn col2im(
    g: &[f32],
    (b, h, w, c): (usize, usize, usize, usize),
    k: usize,
    st: usize,
    pad: usize,
) -> Vec<f32> {
    let ho = (h + 2 * pad - k) / st + 1;
    let wo = (w + 2 * pad - k) / st + 1;
    let row = k * k * c;
    debug_assert_eq!(g.len(), b * ho * wo * row);
    let mut out = vec![0f32; b * h * w * c];
    // One output image row (b, iy) per task: its contributions come from
    // the output rows oy with oy*st + kh - pad == iy.
    out.par_chunks_mut(w * c).enumerate().for_each(|(r, dst)| {
        let bi = r / h;
        let iy = r % h;
        for kh in 0..k {
            let t = iy + pad;
            if t < kh || !(t - kh).is_multiple_of(st) {
                continue;
            }
            let oy = (t - kh) / st;
            if oy >= ho {
                continue;
            }
            for ox in 0..wo {
                let src_row = &g[((bi * ho + oy) * wo + ox) * row..][..row];
                for kw in 0..k {
                    let ix = (ox * st + kw) as isize - pad as isize;
                    if ix < 0 || ix >= w as isize {
                        continue;
                    }
                    let d = &mut dst[ix as usize * c..][..c];
                    let sv = &src_row[(kh * k + kw) * c..][..c];
                    for (a, v) in d.iter_mut().zip(sv) {
                        *a += *v;
                    }
                }
            }
        }
    });
    out
}

/// A differentiable conv (no bias) on NHWC activations with a torch-layout
/// weight `(C_out, C_in, k, k)`: im2col + one GEMM. `(B, H, W, C_in)` ->
/// `(B, H', W', C_out)`. Used for training and un-frozen eval on the CPU:
/// the packed kernels of [`train`] where the CPU has AVX-512F or AVX2 + FMA,
/// else im2col and candle's matmul.
pub fn conv2d_nhwc(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    if train::available() && train::enabled() {
        train::conv2d(x, weight, stride, pad)
    } else {
        conv2d_nhwc_im2col(x, weight, stride, pad)
    }
}

/// [`conv2d_nhwc`] as im2col + candle's matmul, differentiable through
/// candle's autograd (any CPU; the reference of the training kernels' tests
/// and benchmarks).
pub fn conv2d_nhwc_im2col(
    x: &Tensor,
    weight: &Tensor,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    let (cout, cin, k, k2) = weight.dims4()?;
    if k != k2 {
        candle_core::bail!("conv2d_nhwc needs square kernels");
    }
    let (b, h, w, c) = x.dims4()?;
    if c != cin {
        candle_core::bail!("conv2d_nhwc: input has {c} channels, weight expects {cin}");
    }
    let op = Im2ColNhwc { k, stride, pad };
    let (ho, wo) = op.out_hw(h, w);
    let cols = if k == 1 && stride == 1 && pad == 0 {
        x.reshape((b * h * w, c))?
    } else {
        x.contiguous()?.apply_op1(op)?
    };
    let wk = weight.permute((0, 2, 3, 1))?.reshape((cout, k * k * cin))?;
    cols.matmul(&wk.t()?)?.reshape((b, ho, wo, cout))
}

/// torch `MaxPool2d(3, 2, padding=1)` over a contiguous NHWC `(b, h, w, c)`
/// slice (padding ignored, as -inf) into `out`, `(b, ho, wo, c)`.
fn max_pool_3x3_s2(x: &[f32], (b, h, w, c): (usize, usize, usize, usize), out: &mut [f32]) {
    let (ho, wo) = pool_hw(h, w);
    debug_assert_eq!(out.len(), b * ho * wo * c);
    // one output row per task (a task per pixel was measured 3.4 ms for the
    // 64-channel 128x128 map: scheduling, not work)
    out.par_chunks_mut(wo * c)
        .enumerate()
        .for_each(|(row, dst_row)| {
            let bi = row / ho;
            let oy = row % ho;
            let mut taps = [0usize; 9];
            for (ox, dst) in dst_row.chunks_mut(c).enumerate() {
                dst.fill(f32::NEG_INFINITY);
                let n = pool_window(oy, ox, h, w, &mut taps);
                for &p in &taps[..n] {
                    let src = (bi * h * w + p) * c;
                    for (d, v) in dst.iter_mut().zip(&x[src..src + c]) {
                        *d = d.max(*v);
                    }
                }
            }
        });
}

/// The pixels (`iy * w + ix`) of output `(oy, ox)`'s 3x3 stride-2 window
/// (padding 1) that lie inside the `h x w` image, in `(kh, kw)` order,
/// written to the front of `taps`; returns how many.
fn pool_window(oy: usize, ox: usize, h: usize, w: usize, taps: &mut [usize; 9]) -> usize {
    let mut n = 0;
    for kh in 0..3 {
        let iy = (oy * 2 + kh) as isize - 1;
        if iy < 0 || iy >= h as isize {
            continue;
        }
        for kw in 0..3 {
            let ix = (ox * 2 + kw) as isize - 1;
            if ix >= 0 && ix < w as isize {
                taps[n] = iy as usize * w + ix as usize;
                n += 1;
            }
        }
    }
    n
}

fn pool_hw(h: usize, w: usize) -> (usize, usize) {
    ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1)
}

/// torch `MaxPool2d(3, 2, padding=1)` on contiguous NHWC tensors; its
/// backward (training) sends each gradient to the first maximum of its
/// window, as torch's CPU kernel does (`train::MaxPoolGrad`).
struct MaxPool3x3s2Nhwc;

impl CustomOp1 for MaxPool3x3s2Nhwc {
    fn name(&self) -> &'static str {
        "maxpool3x3s2-nhwc"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(s, l)?;
        let (b, h, w, c) = l.shape().dims4()?;
        let (ho, wo) = pool_hw(h, w);
        let mut out = vec![0f32; b * ho * wo * c];
        max_pool_3x3_s2(x, (b, h, w, c), &mut out);
        Ok((CpuStorage::F32(out), Shape::from((b, ho, wo, c))))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &dy.contiguous()?,
            &train::MaxPoolGrad,
        )?))
    }
}

/// Which implementation the fused convolutions use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvEngine {
    /// Pre-packed weights and our packed GEMM with im2col fused into the
    /// packing and bias/residual/ReLU fused into the store (`gemm.rs`).
    /// x86-64 with AVX-512F or AVX2 + FMA only.
    Packed,
    /// One im2col pass and candle's matmul (the `gemm` crate); any CPU.
    Candle,
    /// bf16 weights packed for the AMX tile unit, activations rounded to
    /// bf16 as they are gathered, fp32 sums, the same fused epilogue
    /// (`amx.rs`). x86-64 Linux with AMX-BF16 only.
    Amx,
}

impl ConvEngine {
    /// The fastest fp32 engine this CPU runs.
    pub fn best() -> Self {
        if gemm::available() {
            Self::Packed
        } else {
            Self::Candle
        }
    }

    /// The engine for an already resolved precision
    /// ([`Precision::resolve`]).
    pub fn for_precision(p: Precision) -> Self {
        match p {
            Precision::Fp32 => Self::best(),
            Precision::Bf16 => Self::Amx,
        }
    }

    /// The arithmetic this engine does.
    pub fn precision(self) -> Precision {
        match self {
            Self::Packed | Self::Candle => Precision::Fp32,
            Self::Amx => Precision::Bf16,
        }
    }

    /// Whether it works on [`Nhwc`] buffers (`forward_nhwc`).
    pub fn is_nhwc(self) -> bool {
        matches!(self, Self::Packed | Self::Amx)
    }
}

#[derive(Debug, Clone)]
enum ConvWeights {
    Packed {
        w: PackedB,
        /// `(C_out,)`.
        b: Vec<f32>,
    },
    Candle {
        /// `(k*k*C_in, C_out)` (rows ordered `(kh, kw, c)`), or its transpose
        /// `(C_out, k*k*C_in)` when `out_major`.
        w: Tensor,
        /// Wide convs (C_out >= 512: ResNet's last stage) keep the weight
        /// output-major and compute `(W cols^T)^T` when there are fewer rows
        /// than output channels: measured ~1.5x faster for those GEMM shapes.
        out_major: bool,
        /// `(C_out,)`.
        b: Tensor,
    },
    Amx {
        w: PackedBf16,
        /// `(C_out,)`.
        b: Vec<f32>,
    },
    /// The packed engine's form of 3x3 stride-1 pad-1 convs
    /// ([`winograd::applies`]): Winograd F(2x2, 3x3) on the same kernel.
    Winograd {
        w: winograd::WinogradWeights,
        /// `(C_out,)`.
        b: Vec<f32>,
    },
}

/// NHWC activations of the packed engine: `(b, h, w, c)`, contiguous.
#[derive(Debug, Clone)]
pub struct Nhwc {
    pub data: AlignedBuf,
    pub b: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
}

impl Nhwc {
    /// From an NCHW `(B, C, H, W)` f32 tensor.
    pub fn from_nchw(x: &Tensor) -> Result<Self> {
        let (b, c, h, w) = x.dims4()?;
        let v = x
            .permute((0, 2, 3, 1))?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        Ok(Self {
            data: AlignedBuf::from_slice(&v),
            b,
            h,
            w,
            c,
        })
    }

    /// From an NHWC `(B, H, W, C)` f32 tensor.
    pub fn from_nhwc(x: &Tensor) -> Result<Self> {
        let (b, h, w, c) = x.dims4()?;
        let v = x.flatten_all()?.to_vec1::<f32>()?;
        Ok(Self {
            data: AlignedBuf::from_slice(&v),
            b,
            h,
            w,
            c,
        })
    }

    /// As an NHWC `(B, H, W, C)` tensor.
    pub fn to_tensor(&self, device: &candle_core::Device) -> Result<Tensor> {
        Tensor::from_slice(
            self.data.as_slice(),
            (self.b, self.h, self.w, self.c),
            device,
        )
    }

    /// Global average pool: `(B, C)` on `device`.
    pub fn mean_hw(&self, device: &candle_core::Device) -> Result<Tensor> {
        let (hw, c) = (self.h * self.w, self.c);
        let x = self.data.as_slice();
        let mut out = vec![0f32; self.b * c];
        for (bi, o) in out.chunks_mut(c).enumerate() {
            for px in x[bi * hw * c..(bi + 1) * hw * c].chunks(c) {
                for (a, v) in o.iter_mut().zip(px) {
                    *a += *v;
                }
            }
            for a in o.iter_mut() {
                *a /= hw as f32;
            }
        }
        Tensor::from_vec(out, (self.b, c), device)
    }

    /// Stacks same-shaped `(b_i, h, w, c)` maps along the batch.
    pub fn concat(parts: Vec<Self>) -> Result<Self> {
        let mut it = parts.into_iter();
        let Some(first) = it.next() else {
            candle_core::bail!("concat of no feature maps");
        };
        let rest: Vec<Self> = it.collect();
        if rest.is_empty() {
            return Ok(first);
        }
        let (h, w, c) = (first.h, first.w, first.c);
        if rest.iter().any(|p| (p.h, p.w, p.c) != (h, w, c)) {
            candle_core::bail!("concat: feature maps differ in shape");
        }
        let b = first.b + rest.iter().map(|p| p.b).sum::<usize>();
        let mut data = AlignedBuf::recycled(b * h * w * c);
        let mut off = 0;
        for p in std::iter::once(&first).chain(&rest) {
            let v = p.data.as_slice();
            data.as_mut_slice()[off..off + v.len()].copy_from_slice(v);
            off += v.len();
        }
        Ok(Self { data, b, h, w, c })
    }

    /// torch `MaxPool2d(3, 2, padding=1)`.
    pub fn max_pool_3x3_s2(&self) -> Self {
        let (ho, wo) = pool_hw(self.h, self.w);
        let mut data = AlignedBuf::recycled(self.b * ho * wo * self.c);
        max_pool_3x3_s2(
            self.data.as_slice(),
            (self.b, self.h, self.w, self.c),
            data.as_mut_slice(),
        );
        Self {
            data,
            b: self.b,
            h: ho,
            w: wo,
            c: self.c,
        }
    }
}

/// Feature maps of at most this many pixels per image go through the packed
/// engines as one batch (see [`FusedResNet::forward`]).
pub const BATCH_MAX_PIXELS: usize = 32 * 32;

/// A conv with its batch norm folded in, on NHWC activations.
#[derive(Debug, Clone)]
pub struct FusedConv {
    weights: ConvWeights,
    k: usize,
    stride: usize,
    pad: usize,
    cin: usize,
    cout: usize,
}

impl FusedConv {
    /// With [`ConvEngine::best`].
    pub fn new(conv: &Conv2d, bn: &BatchNorm) -> Result<Self> {
        Self::with_engine(conv, bn, ConvEngine::best())
    }

    /// `Packed` on a CPU without AVX-512F or AVX2 + FMA is an error. The
    /// packed engine runs 3x3 stride-1 convs as Winograd F(2x2, 3x3) where
    /// [`winograd::enabled`].
    pub fn with_engine(conv: &Conv2d, bn: &BatchNorm, engine: ConvEngine) -> Result<Self> {
        Self::with_engine_form(conv, bn, engine, winograd::enabled())
    }

    /// As [`Self::with_engine`], with the packed engine's form of the 3x3
    /// stride-1 convs chosen here (`winograd`, else one im2col GEMM like
    /// every other conv) whatever the CPU and the environment.
    pub fn with_engine_form(
        conv: &Conv2d,
        bn: &BatchNorm,
        engine: ConvEngine,
        winograd: bool,
    ) -> Result<Self> {
        let w = conv.weight();
        let (cout, cin, k, k2) = w.dims4()?;
        if k != k2 {
            candle_core::bail!("fast path needs square kernels");
        }
        let (scale, shift) = bn.eval_scale_shift()?;
        // (C_out, k*k*C_in), columns ordered (kh, kw, c), BN scale folded in
        let w = w
            .permute((0, 2, 3, 1))?
            .reshape((cout, k * k * cin))?
            .broadcast_mul(&scale.reshape((cout, 1))?)?;
        let weights = match engine {
            ConvEngine::Packed | ConvEngine::Amx => {
                let kn = w.t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
                let b = shift.to_vec1::<f32>()?;
                let cfg = conv.config();
                if engine == ConvEngine::Packed
                    && winograd
                    && gemm::available()
                    && winograd::applies(k, cfg.stride, cfg.padding)
                {
                    ConvWeights::Winograd {
                        w: winograd::WinogradWeights::new(&kn, cin, cout),
                        b,
                    }
                } else {
                    Self::pack(engine, &kn, k * k * cin, cout, b)?
                }
            }
            ConvEngine::Candle => {
                let out_major = cout >= 512;
                let w = if out_major {
                    w.contiguous()?
                } else {
                    w.t()?.contiguous()?
                };
                ConvWeights::Candle {
                    w,
                    out_major,
                    b: shift.contiguous()?,
                }
            }
        };
        let cfg = conv.config();
        Ok(Self {
            weights,
            k,
            stride: cfg.stride,
            pad: cfg.padding,
            cin,
            cout,
        })
    }

    /// Packed weights of an NHWC engine from the folded `(k, n)` row-major
    /// weight and the bias.
    fn pack(
        engine: ConvEngine,
        kn: &[f32],
        k: usize,
        n: usize,
        b: Vec<f32>,
    ) -> Result<ConvWeights> {
        Ok(match engine {
            ConvEngine::Packed => {
                if !gemm::available() {
                    candle_core::bail!("the packed conv engine needs AVX-512F or AVX2 + FMA");
                }
                ConvWeights::Packed {
                    w: PackedB::new(kn, k, n),
                    b,
                }
            }
            ConvEngine::Amx => {
                if let Err(e) = amx::hw_support() {
                    candle_core::bail!("the AMX conv engine is not available: {e}");
                }
                ConvWeights::Amx {
                    w: PackedBf16::new(kn, k, n),
                    b,
                }
            }
            ConvEngine::Candle => candle_core::bail!("pack: the candle engine is not packed"),
        })
    }

    /// The same conv on the bf16 AMX engine (weights rounded from this
    /// conv's folded fp32 weights). Errors where AMX is unavailable.
    pub fn to_bf16(&self) -> Result<Self> {
        let (k, n) = (self.k * self.k * self.cin, self.cout);
        let (kn, b) = match &self.weights {
            ConvWeights::Amx { .. } => return Ok(self.clone()),
            ConvWeights::Packed { w, b } => (w.unpack(), b.clone()),
            ConvWeights::Winograd { w, b } => (w.direct(), b.clone()),
            ConvWeights::Candle { w, out_major, b } => {
                let w = if *out_major { w.t()? } else { w.clone() };
                (
                    w.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
                    b.to_vec1::<f32>()?,
                )
            }
        };
        Ok(Self {
            weights: Self::pack(ConvEngine::Amx, &kn, k, n, b)?,
            ..*self
        })
    }

    pub fn engine(&self) -> ConvEngine {
        match self.weights {
            ConvWeights::Packed { .. } | ConvWeights::Winograd { .. } => ConvEngine::Packed,
            ConvWeights::Candle { .. } => ConvEngine::Candle,
            ConvWeights::Amx { .. } => ConvEngine::Amx,
        }
    }

    /// `(B, H, W, C_in)` -> `(B, H', W', C_out)` with any engine.
    pub fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let ConvWeights::Candle { w, out_major, b } = &self.weights else {
            // the packed engines work on `Nhwc` buffers
            return self
                .forward_nhwc(&Nhwc::from_nhwc(x)?, None, relu)?
                .to_tensor(x.device());
        };
        let (bsz, h, wd, c) = x.dims4()?;
        let op = Im2ColNhwc {
            k: self.k,
            stride: self.stride,
            pad: self.pad,
        };
        let (ho, wo) = op.out_hw(h, wd);
        let cols = if self.k == 1 && self.stride == 1 && self.pad == 0 {
            x.reshape((bsz * h * wd, c))?
        } else {
            x.contiguous()?.apply_op1_no_bwd(&op)?
        };
        let rows = cols.dim(0)?;
        let y = match (*out_major, rows < self.cout) {
            (false, _) => cols.matmul(w)?,
            (true, true) => w.matmul(&cols.t()?)?.t()?,
            (true, false) => cols.matmul(&w.t()?)?,
        };
        let y = y.broadcast_add(b)?;
        let y = if relu { y.relu()? } else { y };
        y.reshape((bsz, ho, wo, self.cout))
    }

    /// Packed or AMX engine: `x (B, H, W, C_in)` -> `(B, H', W', C_out)`,
    /// with `residual (B, H', W', C_out)` added before the optional ReLU.
    pub fn forward_nhwc(&self, x: &Nhwc, residual: Option<&Nhwc>, relu: bool) -> Result<Nhwc> {
        let b = match &self.weights {
            ConvWeights::Packed { b, .. }
            | ConvWeights::Amx { b, .. }
            | ConvWeights::Winograd { b, .. } => b,
            ConvWeights::Candle { .. } => {
                candle_core::bail!("forward_nhwc needs the packed or AMX conv engine")
            }
        };
        if x.c != self.cin {
            candle_core::bail!("conv: input has {} channels, expected {}", x.c, self.cin);
        }
        let rows = ImageRows {
            x: x.data.as_slice(),
            b: x.b,
            h: x.h,
            w: x.w,
            c: x.c,
            k: self.k,
            stride: self.stride,
            pad: self.pad,
        };
        if x.h + 2 * self.pad < self.k || x.w + 2 * self.pad < self.k {
            candle_core::bail!("conv: {}x{} input is smaller than the kernel", x.h, x.w);
        }
        let (ho, wo) = rows.out_hw();
        if let Some(r) = residual {
            if (r.b, r.h, r.w, r.c) != (x.b, ho, wo, self.cout) {
                candle_core::bail!("conv: residual shape does not match the output");
            }
        }
        let mut data = AlignedBuf::recycled(x.b * ho * wo * self.cout);
        let epi = Epilogue {
            bias: b,
            residual: residual.map(|r| r.data.as_slice()),
            relu,
        };
        match &self.weights {
            ConvWeights::Packed { w, .. } => {
                gemm::gemm(&rows, w, &epi, data.as_mut_slice(), self.cout)
            }
            ConvWeights::Amx { w, .. } => amx::gemm(&rows, w, &epi, data.as_mut_slice(), self.cout),
            ConvWeights::Winograd { w, .. } => winograd::conv3x3(
                x.data.as_slice(),
                (x.b, x.h, x.w),
                w,
                &epi,
                data.as_mut_slice(),
            ),
            ConvWeights::Candle { .. } => unreachable!("checked above"),
        }
        Ok(Nhwc {
            data,
            b: x.b,
            h: ho,
            w: wo,
            c: self.cout,
        })
    }
}

#[derive(Debug, Clone)]
pub struct FusedBlock {
    pub conv1: FusedConv,
    pub conv2: FusedConv,
    pub downsample: Option<FusedConv>,
}

impl FusedBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv2.forward(&self.conv1.forward(x, true)?, false)?;
        let id = match &self.downsample {
            Some(d) => d.forward(x, false)?,
            None => x.clone(),
        };
        (y + id)?.relu()
    }

    /// Packed engine; the residual add and the last ReLU happen in conv2's store.
    fn forward_nhwc(&self, x: &Nhwc) -> Result<Nhwc> {
        let y = self.conv1.forward_nhwc(x, None, true)?;
        match &self.downsample {
            Some(d) => {
                let id = d.forward_nhwc(x, None, false)?;
                self.conv2.forward_nhwc(&y, Some(&id), true)
            }
            None => self.conv2.forward_nhwc(&y, Some(x), true),
        }
    }
}

/// The whole backbone, eval mode, NHWC inside.
#[derive(Debug, Clone)]
pub struct FusedResNet {
    pub stem: FusedConv,
    pub blocks: Vec<FusedBlock>,
}

impl FusedResNet {
    pub fn engine(&self) -> ConvEngine {
        self.stem.engine()
    }

    /// This backbone at an already resolved precision ([`Precision::resolve`]):
    /// bf16 re-packs every conv for the AMX engine from the folded fp32
    /// weights. A bf16 backbone cannot go back to fp32 (its weights were
    /// rounded): that is an error; load the model again instead.
    pub fn into_precision(self, p: Precision) -> Result<Self> {
        match (p, self.engine().precision()) {
            (a, b) if a == b => Ok(self),
            (Precision::Fp32, _) => {
                candle_core::bail!("a bf16 backbone cannot be made fp32 again: reload the model")
            }
            (Precision::Bf16, _) => Ok(Self {
                stem: self.stem.to_bf16()?,
                blocks: self
                    .blocks
                    .iter()
                    .map(|b| {
                        Ok(FusedBlock {
                            conv1: b.conv1.to_bf16()?,
                            conv2: b.conv2.to_bf16()?,
                            downsample: b
                                .downsample
                                .as_ref()
                                .map(FusedConv::to_bf16)
                                .transpose()?,
                        })
                    })
                    .collect::<Result<_>>()?,
            }),
        }
    }

    /// `(B, 3, S, S)` NCHW -> `(B, C)` global average pool.
    ///
    /// Either way a batch gives bit-identical features to single calls (the
    /// server's batching relies on it). The packed and AMX engines sum every
    /// output in the same order wherever its row lies, so they may run
    /// several images in one GEMM: they run the large early feature maps
    /// image by image (one image's activations stay in the cache) and the
    /// whole batch in one GEMM per conv from the first block whose input has
    /// at most [`BATCH_MAX_PIXELS`] pixels (there a batch amortises the
    /// weights, which are larger than the activations). The candle engine
    /// runs the samples one at a time, so that every GEMM has the same shape
    /// whatever the batch size.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.engine().is_nhwc() {
            let n = x.dim(0)?;
            let mut parts = Vec::with_capacity(n);
            let mut next = 0;
            for i in 0..n {
                let xi = if n == 1 {
                    x.clone()
                } else {
                    x.narrow(0, i, 1)?
                };
                let mut h = Nhwc::from_nchw(&xi)?;
                h = self.stem.forward_nhwc(&h, None, true)?.max_pool_3x3_s2();
                next = 0;
                while next < self.blocks.len() && (n == 1 || h.h * h.w > BATCH_MAX_PIXELS) {
                    h = self.blocks[next].forward_nhwc(&h)?;
                    next += 1;
                }
                parts.push(h);
            }
            let mut h = Nhwc::concat(parts)?;
            for b in &self.blocks[next..] {
                h = b.forward_nhwc(&h)?;
            }
            return h.mean_hw(x.device());
        }
        let b = x.dim(0)?;
        if b == 1 {
            return self.forward_one(x);
        }
        let outs = (0..b)
            .map(|i| self.forward_one(&x.narrow(0, i, 1)?))
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&outs, 0)
    }

    fn forward_one(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.permute((0, 2, 3, 1))?.contiguous()?;
        let x = self.stem.forward(&x, true)?;
        let mut x = x.apply_op1_no_bwd(&MaxPool3x3s2Nhwc)?;
        for b in &self.blocks {
            x = b.forward(&x)?;
        }
        x.mean((1, 2))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{conv_layers, Backbone, ConvLayerShape};
    use candle_core::{DType, Device};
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
