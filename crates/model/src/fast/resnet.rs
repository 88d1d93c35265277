//! The eval-time ResNet: convolutions with their batch norms folded in
//! ([`FusedConv`]), blocks and the whole backbone ([`FusedResNet`]) on
//! NHWC activations, each conv one packed GEMM (or Winograd, or AMX bf16)
//! chosen by its [`ConvEngine`].

use super::amx::PackedBf16;
use super::gemm::{AlignedBuf, Epilogue, ImageRows, PackedB};
use super::ops::*;
use super::{amx, gemm, winograd, Precision};
use crate::layers::BatchNorm;
use candle_core::{Result, Tensor};
use candle_nn::Conv2d;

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
pub(super) enum ConvWeights {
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
