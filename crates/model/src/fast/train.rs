//! Training kernels of the NHWC CPU backbone (x86-64 with AVX-512F or AVX2 +
//! FMA, the packed GEMM's micro-kernels): each
//! layer is a candle custom op whose backward pass is also custom ops, so
//! candle's autograd drives them and the rest of the model is unchanged.
//!
//! * Convolution (no bias) on the packed GEMM of [`super::gemm`], weights
//!   packed every call (they change every step) straight from torch's
//!   layout into the GEMM's panels, one panel per task:
//!   - forward: `Y = im2col(X) . W`, the im2col gathered on the fly; 3x3
//!     stride-1 convs as Winograd F(2x2, 3x3) where inference uses it
//!     ([`super::winograd`], its weights transformed and packed every call);
//!   - input gradient: for stride 1 a convolution of `dY` with the flipped,
//!     transposed weights (same kernel, same gather; Winograd for 3x3 as in
//!     the forward); for stride 2 `dY . Wᵀ` followed by col2im;
//!   - weight gradient: `dW = im2col(X)ᵀ . dY` (`kk x C_out`, transposed to
//!     torch's layout after), `A` gathered from `X` a block at a time
//!     ([`ImageColumns`]) and `B` = `dY` packed, so the im2col matrix is
//!     never stored (it was, as `B`, before: 75 MiB for a first-stage conv
//!     at batch 8, written and read every step).
//! * Batch norm with batch statistics over the last axis, ReLU optionally
//!   fused, in three passes forward (the mean, the variance around it, then
//!   `y = x a + b`) and two backward, each loop compiled for AVX2 where the
//!   CPU has it; the statistics leave through [`BnStatsCell`] for the
//!   running averages.
//! * Residual add + ReLU, and torch's `MaxPool2d(3, 2, padding=1)` with
//!   torch's backward (each gradient to the first maximum of its window).
//!
//! Every sum runs in a fixed order over fixed chunks, so results do not
//! depend on the number of threads. Gradients equal candle's autograd path
//! ([`super::conv2d_nhwc`] and [`crate::layers::BatchNorm`]'s
//! tensor-op form) within float summation order (tests below).

use super::gemm::{self, AlignedBuf, Epilogue, ImageColumns, ImageRows, PackedB, StridedRows, NR};
use super::winograd::{self, WinogradWeights};
use super::{col2im, f32_contiguous, pool_hw, pool_window};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;
use std::sync::{Arc, Mutex};

/// Set (to anything) to train on candle's tensor ops instead of these
/// kernels: im2col + matmul convolutions, batch norm from tensor ops. For
/// A/B measurements and as a fallback; results agree within float rounding.
pub const NO_TRAIN_KERNELS_ENV: &str = "FUSIONLOC_NO_TRAIN_KERNELS";

/// Whether this CPU runs the convolution kernels (the packed GEMM).
pub fn available() -> bool {
    gemm::available()
}

/// Whether the model uses these kernels: not turned off by
/// [`NO_TRAIN_KERNELS_ENV`] (read once). Batch norm, add + ReLU and max pool
/// need only this; the convolutions also need [`available`].
/// [`with_kernels`] on this thread overrides it. The choice is made as the
/// forward graph is built, so the backward pass follows it wherever it runs.
pub fn enabled() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    OVERRIDE
        .with(|o| o.get())
        .unwrap_or_else(|| *ON.get_or_init(|| std::env::var_os(NO_TRAIN_KERNELS_ENV).is_none()))
}

thread_local! {
    static OVERRIDE: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Runs `f` with the kernels on or off for the models built and run on this
/// thread (A/B comparisons in one process: tests, benchmarks).
pub fn with_kernels<T>(on: bool, f: impl FnOnce() -> T) -> T {
    super::with_override(&OVERRIDE, on, f)
}

thread_local! {
    /// Grow-only scratch for the weight gradient's packed `dY` (8 MiB for
    /// ResNet's first stage at batch 8; fresh pages would fault every step).
    static COLS: RefCell<Option<AlignedBuf>> = const { RefCell::new(None) };
}

fn dims4(l: &Layout) -> Result<(usize, usize, usize, usize)> {
    l.shape().dims4()
}

/// torch `(C_out, C_in, k, k)` packed as `B = (k*k*C_in, C_out)`, rows
/// `(kh, kw, ci)`: the forward's weights.
fn pack_kn(w: &[f32], (cout, cin, k): (usize, usize, usize)) -> PackedB {
    let kk = k * k;
    PackedB::from_fn(kk * cin, cout, |j, cols, panel| {
        for ci in 0..cin {
            for q in 0..cols {
                let src = &w[((j * NR + q) * cin + ci) * kk..][..kk];
                for (t, v) in src.iter().enumerate() {
                    panel[(t * cin + ci) * NR + q] = *v;
                }
            }
        }
    })
}

/// The stride-1 input-gradient weights packed as `B = (k*k*C_out, C_in)`,
/// rows `(kh, kw, co)`, holding `w[co, ci, k-1-kh, k-1-kw]`.
fn pack_flipped(w: &[f32], (cout, cin, k): (usize, usize, usize)) -> PackedB {
    let kk = k * k;
    PackedB::from_fn(kk * cout, cin, |j, cols, panel| {
        for co in 0..cout {
            let src = &w[(co * cin + j * NR) * kk..][..cols * kk];
            for (q, taps) in src.chunks_exact(kk).enumerate() {
                for (t, v) in taps.iter().enumerate() {
                    panel[((kk - 1 - t) * cout + co) * NR + q] = *v;
                }
            }
        }
    })
}

/// torch `(C_out, C_in, k, k)` packed as `B = (C_out, k*k*C_in)`, columns
/// `(kh, kw, ci)`: the strided input gradient's `dY . Wᵀ`.
fn pack_nk(w: &[f32], (cout, cin, k): (usize, usize, usize)) -> PackedB {
    let kk = k * k;
    PackedB::from_fn(cout, kk * cin, |j, cols, panel| {
        for co in 0..cout {
            for q in 0..cols {
                let c = j * NR + q;
                let (t, ci) = (c / cin, c % cin);
                panel[co * NR + q] = w[(co * cin + ci) * kk + t];
            }
        }
    })
}

fn no_bias(n: usize) -> Vec<f32> {
    vec![0f32; n]
}

/// Convolution without bias: `x` NHWC `(B, H, W, C_in)`, `w` torch layout
/// `(C_out, C_in, k, k)` -> `(B, H', W', C_out)`, zero padding.
#[derive(Debug, Clone, Copy)]
struct Conv {
    k: usize,
    stride: usize,
    pad: usize,
}

impl Conv {
    fn out_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        if h + 2 * self.pad < self.k || w + 2 * self.pad < self.k {
            candle_core::bail!(
                "conv: a {h}x{w} input is smaller than the {0}x{0} kernel",
                self.k
            );
        }
        Ok((
            (h + 2 * self.pad - self.k) / self.stride + 1,
            (w + 2 * self.pad - self.k) / self.stride + 1,
        ))
    }

    /// Whether this conv's forward and stride-1 input gradient run as
    /// Winograd F(2x2, 3x3): the inference engine's rule, a 3x3 stride-1
    /// pad-1 conv where [`winograd::enabled`] (`FUSIONLOC_WINOGRAD`, read
    /// per call). The weight gradient is always the direct GEMM.
    fn winograd(&self) -> bool {
        winograd::applies(self.k, self.stride, self.pad) && winograd::enabled()
    }

    fn check_weight(&self, lw: &Layout, cin: usize) -> Result<usize> {
        let (cout, wcin, k, k2) = dims4(lw)?;
        if k != self.k || k2 != self.k || wcin != cin {
            candle_core::bail!(
                "conv: weight {:?} does not fit a {k}x{k} kernel over {cin} channels",
                lw.dims(),
                k = self.k
            );
        }
        Ok(cout)
    }
}

impl CustomOp2 for Conv {
    fn name(&self) -> &'static str {
        "conv-nhwc-train"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(sx, lx)?;
        let w = f32_contiguous(sw, lw)?;
        let (b, h, wd, c) = dims4(lx)?;
        let cout = self.check_weight(lw, c)?;
        let (ho, wo) = self.out_hw(h, wd)?;
        let (k, stride, pad) = (self.k, self.stride, self.pad);
        let mut out = vec![0f32; b * ho * wo * cout];
        let bias = no_bias(cout);
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            relu: false,
        };
        if self.winograd() {
            let wts = WinogradWeights::from_torch(w, cout, c, false);
            winograd::conv3x3(x, (b, h, wd), &wts, &epi, &mut out);
        } else {
            let packed = pack_kn(w, (cout, c, k));
            let rows = ImageRows {
                x,
                b,
                h,
                w: wd,
                c,
                k,
                stride,
                pad,
            };
            gemm::gemm(&rows, &packed, &epi, &mut out, cout);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, ho, wo, cout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (_, h, wd, _) = x.dims4()?;
        let dx = if x.track_op() {
            Some(dy.apply_op2_no_bwd(
                w,
                &ConvInputGrad {
                    conv: *self,
                    in_hw: (h, wd),
                },
            )?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&dy, &ConvWeightGrad { conv: *self })?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

/// `(dY, W)` -> `dX` `(B, H, W, C_in)` of [`Conv`].
struct ConvInputGrad {
    conv: Conv,
    in_hw: (usize, usize),
}

impl CustomOp2 for ConvInputGrad {
    fn name(&self) -> &'static str {
        "conv-nhwc-input-grad"
    }

    fn cpu_fwd(
        &self,
        sg: &CpuStorage,
        lg: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_contiguous(sg, lg)?;
        let w = f32_contiguous(sw, lw)?;
        let (b, ho, wo, cout) = dims4(lg)?;
        let (cout_w, cin, _, _) = dims4(lw)?;
        let Conv { k, stride, pad } = self.conv;
        let (h, wd) = self.in_hw;
        if cout_w != cout || self.conv.out_hw(h, wd)? != (ho, wo) {
            candle_core::bail!(
                "conv input gradient: dY {:?} does not fit W {:?}",
                lg.dims(),
                lw.dims()
            );
        }
        let bias = no_bias(cin);
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            relu: false,
        };
        let out = if self.conv.winograd() {
            // the same 3x3 pad-1 correlation of dY with the flipped kernel
            // (below), as Winograd F(2x2, 3x3)
            let wts = WinogradWeights::from_torch(w, cout, cin, true);
            let mut out = vec![0f32; b * h * wd * cin];
            winograd::conv3x3(g, (b, ho, wo), &wts, &epi, &mut out);
            out
        } else if stride == 1 && pad < k {
            // a full correlation of dY with the flipped kernel
            let packed = pack_flipped(w, (cout, cin, k));
            let rows = ImageRows {
                x: g,
                b,
                h: ho,
                w: wo,
                c: cout,
                k,
                stride: 1,
                pad: k - 1 - pad,
            };
            debug_assert_eq!(rows.out_hw(), (h, wd));
            let mut out = vec![0f32; b * h * wd * cin];
            gemm::gemm(&rows, &packed, &epi, &mut out, cin);
            out
        } else {
            let kk = k * k * cin;
            let packed = pack_nk(w, (cout, cin, k));
            let m = b * ho * wo;
            let rows = StridedRows {
                x: g,
                rows: m,
                depth: cout,
                ld: cout,
                off: 0,
            };
            let bias = no_bias(kk);
            let epi = Epilogue { bias: &bias, ..epi };
            let mut cols = AlignedBuf::recycled(m * kk);
            gemm::gemm(&rows, &packed, &epi, cols.as_mut_slice(), kk);
            col2im(cols.as_slice(), (b, h, wd, cin), k, stride, pad)
        };
        Ok((CpuStorage::F32(out), Shape::from((b, h, wd, cin))))
    }
}

/// `(X, dY)` -> `dW` `(C_out, C_in, k, k)` of [`Conv`].
struct ConvWeightGrad {
    conv: Conv,
}

impl CustomOp2 for ConvWeightGrad {
    fn name(&self) -> &'static str {
        "conv-nhwc-weight-grad"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(sx, lx)?;
        let g = f32_contiguous(sg, lg)?;
        let (b, h, wd, cin) = dims4(lx)?;
        let (bg, ho, wo, cout) = dims4(lg)?;
        let Conv { k, stride, pad } = self.conv;
        if bg != b || self.conv.out_hw(h, wd)? != (ho, wo) {
            candle_core::bail!(
                "conv weight gradient: dY {:?} does not fit X {:?}",
                lg.dims(),
                lx.dims()
            );
        }
        let kk = k * k * cin;
        let m = b * ho * wo;
        // dW (as kk x cout, rows (kh, kw, ci)) = im2col(X)^T . dY: A is
        // gathered from X a block at a time, B is dY packed (no bigger than dY)
        let cols = ImageColumns(ImageRows {
            x,
            b,
            h,
            w: wd,
            c: cin,
            k,
            stride,
            pad,
        });
        let scratch = COLS
            .with(|c| c.borrow_mut().take())
            .unwrap_or_else(|| AlignedBuf::zeros(0));
        let dy = StridedRows {
            x: g,
            rows: m,
            depth: cout,
            ld: cout,
            off: 0,
        };
        let packed = PackedB::from_rows(&dy, scratch);
        let bias = no_bias(cout);
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            relu: false,
        };
        let mut dwk = vec![0f32; kk * cout];
        gemm::gemm(&cols, &packed, &epi, &mut dwk, cout);
        COLS.with(|c| *c.borrow_mut() = Some(packed.into_buf()));
        // ((kh, kw, ci), co) -> torch (co, ci, kh, kw), 16 output channels
        // per task (one cache line of each dwk row). Per input channel the
        // k² taps' rows are read into `tap`, then each output channel's k²
        // weights are written as one contiguous run.
        const CO: usize = 16;
        let k2 = k * k;
        let mut dw = vec![0f32; cout * kk];
        dw.par_chunks_mut(CO * kk)
            .enumerate()
            .for_each(|(blk, dst)| {
                let co0 = blk * CO;
                let n = dst.len() / kk;
                let mut tap = vec![0f32; k2 * CO];
                for ci in 0..cin {
                    for (t, row) in tap.chunks_exact_mut(CO).enumerate() {
                        row[..n].copy_from_slice(&dwk[(t * cin + ci) * cout + co0..][..n]);
                    }
                    for q in 0..n {
                        let out = &mut dst[(q * cin + ci) * k2..][..k2];
                        for (t, o) in out.iter_mut().enumerate() {
                            *o = tap[t * CO + q];
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(dw), Shape::from((cout, cin, k, k))))
    }
}

/// Differentiable convolution without bias on contiguous NHWC activations,
/// `(B, H, W, C_in)` and a torch-layout `(C_out, C_in, k, k)` weight ->
/// `(B, H', W', C_out)`. CPU with the packed GEMM only ([`available`]).
pub fn conv2d(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    if !available() {
        candle_core::bail!("the training convolution kernels need AVX-512F or AVX2 + FMA");
    }
    let (_, _, k, _) = weight.dims4()?;
    if stride == 0 {
        candle_core::bail!("conv: stride 0");
    }
    x.contiguous()?
        .apply_op2(&weight.contiguous()?, Conv { k, stride, pad })
}

/// Rows per reduction chunk of the batch-norm passes: sums run in f32 within
/// a chunk and in f64 across chunks, in chunk order.
const BN_ROWS: usize = 256;

/// Defines a function whose body is compiled twice, for AVX2 + FMA (run
/// where the CPU has them, so that the loops the compiler vectorises use 8
/// lanes) and for the baseline target. Both compile the same float
/// operations in the same order (Rust does not contract `a * b + c` into an
/// FMA), so both give the same bits.
macro_rules! lanes_fn {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        fn $name($($a: $t),*) {
            #[inline(always)]
            fn body($($a: $t),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn wide($($a: $t),*) {
                    body($($a),*)
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: this CPU has the features `wide` is compiled for
                    return unsafe { wide($($a),*) };
                }
            }
            body($($a),*)
        }
    };
}

/// Batch statistics of one forward pass, per channel.
#[derive(Debug, Clone, Default)]
pub struct BnStats {
    pub mean: Vec<f32>,
    /// Biased variance (divided by the number of rows), as torch normalises with.
    pub var: Vec<f32>,
    /// Rows the statistics are over.
    pub rows: usize,
}

/// Where [`batch_norm`] leaves the statistics of its forward pass.
pub type BnStatsCell = Arc<Mutex<Option<BnStats>>>;

/// What the backward pass needs, per channel: the forward's affine map
/// `y = x a + b` (`a = γ σ⁻¹`, `b = β - μ a`; the backward recomputes it for
/// the ReLU mask, so the mask is the forward's), `mean` and `invstd = σ⁻¹`.
#[derive(Debug, Clone)]
struct BnSaved {
    a: Vec<f32>,
    b: Vec<f32>,
    mean: Vec<f32>,
    invstd: Vec<f32>,
    relu: bool,
}

/// Per-channel sums over `(rows, c)` data in chunks of [`BN_ROWS`] rows, in
/// parallel: `chunk(rows_of_the_chunk, sums)` adds one chunk into `N` f32
/// vectors of `c`; the chunks' sums are added in f64, in chunk order.
fn channel_sums<const N: usize>(
    data_rows: usize,
    c: usize,
    chunk: impl Fn(std::ops::Range<usize>, &mut [Vec<f32>; N]) + Sync,
) -> [Vec<f64>; N] {
    let chunks: Vec<[Vec<f32>; N]> = (0..data_rows.div_ceil(BN_ROWS))
        .into_par_iter()
        .map(|t| {
            let mut acc: [Vec<f32>; N] = std::array::from_fn(|_| vec![0f32; c]);
            chunk(t * BN_ROWS..data_rows.min((t + 1) * BN_ROWS), &mut acc);
            acc
        })
        .collect();
    let mut out: [Vec<f64>; N] = std::array::from_fn(|_| vec![0f64; c]);
    for part in chunks {
        for (o, p) in out.iter_mut().zip(part) {
            for (a, x) in o.iter_mut().zip(p) {
                *a += x as f64;
            }
        }
    }
    out
}

lanes_fn! {
    /// Adds `Σ (x - x0)` into `s` and `Σ (x - x0)²` into `q` per channel, over
    /// rows of `c = x0.len()` values, around the shift `x0`: the first row
    /// for the mean, then that mean, so the variance `q/n - (s/n)²` is the
    /// corrected two-pass one (a one-pass variance around the first row lost
    /// enough precision, where that row was far from the mean, to move the
    /// scan branch's gradients by 1e-3 in `tests/model_core.rs`).
    fn shifted_sums(x: &[f32], x0: &[f32], s: &mut [f32], q: &mut [f32]) {
        for row in x.chunks_exact(x0.len()) {
            for (((v, o), s), q) in row.iter().zip(x0).zip(s.iter_mut()).zip(q.iter_mut()) {
                let d = v - o;
                *s += d;
                *q += d * d;
            }
        }
    }
}

lanes_fn! {
    /// `y = x a + b` per channel, then ReLU when `relu`, over rows of `c = a.len()`.
    fn bn_apply(x: &[f32], a: &[f32], b: &[f32], relu: bool, y: &mut [f32]) {
        let c = a.len();
        for (yr, xr) in y.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            let lanes = yr.iter_mut().zip(xr).zip(a).zip(b);
            if relu {
                for (((y, x), a), b) in lanes {
                    *y = (x * a + b).max(0.0);
                }
            } else {
                for (((y, x), a), b) in lanes {
                    *y = x * a + b;
                }
            }
        }
    }
}

lanes_fn! {
    /// Adds `Σ g` into `sg` and `Σ g (x - mean)` into `sgx` per channel over
    /// rows, `g` = dY through the forward's ReLU mask.
    fn bn_grad_sums(x: &[f32], dy: &[f32], s: &BnSaved, sg: &mut [f32], sgx: &mut [f32]) {
        let c = s.a.len();
        let (a, b, mean) = (&s.a[..c], &s.b[..c], &s.mean[..c]);
        for (xr, gr) in x.chunks_exact(c).zip(dy.chunks_exact(c)) {
            let lanes = xr.iter().zip(gr).zip(a).zip(b).zip(mean);
            if s.relu {
                for ((((((x, g), a), b), m), sg), sgx) in lanes.zip(sg.iter_mut()).zip(sgx.iter_mut()) {
                    let g = if x * a + b <= 0.0 { 0.0 } else { *g };
                    *sg += g;
                    *sgx += g * (x - m);
                }
            } else {
                for ((((((x, g), _), _), m), sg), sgx) in lanes.zip(sg.iter_mut()).zip(sgx.iter_mut()) {
                    *sg += g;
                    *sgx += g * (x - m);
                }
            }
        }
    }
}

lanes_fn! {
    /// `dx = g a + (x - mean) k2 + k3` per channel over rows (`a = γσ⁻¹`),
    /// `g` = dY through the forward's ReLU mask.
    fn bn_input_grad(x: &[f32], dy: &[f32], s: &BnSaved, k: &[Vec<f32>; 2], dx: &mut [f32]) {
        let c = s.a.len();
        let (a, b, mean) = (&s.a[..c], &s.b[..c], &s.mean[..c]);
        let (k2, k3) = (&k[0][..c], &k[1][..c]);
        for ((dr, xr), gr) in dx.chunks_exact_mut(c).zip(x.chunks_exact(c)).zip(dy.chunks_exact(c)) {
            let lanes = dr.iter_mut().zip(xr).zip(gr).zip(mean).zip(a).zip(k2).zip(k3);
            if s.relu {
                for (((((((d, x), g), m), a), k2), k3), b) in lanes.zip(b) {
                    let g = if x * a + b <= 0.0 { 0.0 } else { *g };
                    *d = g * a + (x - m) * k2 + k3;
                }
            } else {
                for ((((((d, x), g), m), a), k2), k3) in lanes {
                    *d = g * a + (x - m) * k2 + k3;
                }
            }
        }
    }
}

/// Batch norm with batch statistics over the last axis (+ ReLU), `(…, C)`
/// contiguous with `gamma`, `beta` `(C,)`.
#[derive(Debug, Clone)]
struct BatchNormTrain {
    eps: f64,
    relu: bool,
    stats: BnStatsCell,
    saved: Arc<Mutex<Option<BnSaved>>>,
}

fn vec_of(s: &CpuStorage, l: &Layout, c: usize, what: &str) -> Result<Vec<f32>> {
    let v = f32_contiguous(s, l)?;
    if v.len() != c {
        candle_core::bail!("batch norm: {what} has {} values for {c} channels", v.len());
    }
    Ok(v.to_vec())
}

impl CustomOp3 for BatchNormTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train-last-axis"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(sx, lx)?;
        let c = *lx.dims().last().unwrap_or(&0);
        if c == 0 {
            candle_core::bail!("batch norm of an empty tensor");
        }
        let rows = x.len() / c;
        if rows < 2 {
            candle_core::bail!(
                "batch norm in train mode needs more than one value per channel, got {rows}"
            );
        }
        let gamma = vec_of(sg, lg, c, "weight")?;
        let beta = vec_of(sb, lb, c, "bias")?;
        let n = rows as f64;
        // two passes: the mean from sums around the first row, then the
        // sums around that mean (the corrected two-pass variance)
        let first = &x[..c];
        let [s0, _] = channel_sums(rows, c, |r, [s, q]| {
            shifted_sums(&x[r.start * c..r.end * c], first, s, q)
        });
        let x0: Vec<f32> = (0..c)
            .map(|ch| (first[ch] as f64 + s0[ch] / n) as f32)
            .collect();
        let [s, q] = channel_sums(rows, c, |r, [s, q]| {
            shifted_sums(&x[r.start * c..r.end * c], &x0, s, q)
        });
        let mut mean = vec![0f32; c];
        let mut var = vec![0f32; c];
        let mut invstd = vec![0f32; c];
        let mut a = vec![0f32; c];
        let mut b = vec![0f32; c];
        for ch in 0..c {
            let d = s[ch] / n;
            let m = x0[ch] as f64 + d;
            let v = (q[ch] / n - d * d).max(0.0);
            let is = 1.0 / (v + self.eps).sqrt();
            mean[ch] = m as f32;
            var[ch] = v as f32;
            invstd[ch] = is as f32;
            a[ch] = (gamma[ch] as f64 * is) as f32;
            b[ch] = (beta[ch] as f64 - m * gamma[ch] as f64 * is) as f32;
        }
        let saved = BnSaved {
            a,
            b,
            mean: mean.clone(),
            invstd,
            relu: self.relu,
        };
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(BN_ROWS * c)
            .zip(x.par_chunks(BN_ROWS * c))
            .for_each(|(o, xs)| bn_apply(xs, &saved.a, &saved.b, saved.relu, o));
        *lock(&self.stats) = Some(BnStats { mean, var, rows });
        *lock(&self.saved) = Some(saved);
        Ok((CpuStorage::F32(out), lx.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Some(saved) = lock(&self.saved).clone() else {
            candle_core::bail!("batch norm backward before its forward pass");
        };
        let dy = dy.contiguous()?;
        let c = saved.mean.len();
        // (2, C): sum of g, sum of g * x̂ (g = dY through the ReLU mask)
        let sums = x.apply_op2_no_bwd(
            &dy,
            &BnGradSums {
                saved: saved.clone(),
            },
        )?;
        let dx = if x.track_op() {
            let s = sums.flatten_all()?.to_vec1::<f32>()?;
            Some(x.apply_op2_no_bwd(
                &dy,
                &BnInputGrad {
                    saved,
                    sum_g: s[..c].to_vec(),
                    sum_gx: s[c..].to_vec(),
                },
            )?)
        } else {
            None
        };
        let dgamma = gamma.track_op().then(|| sums.get(1)).transpose()?;
        let dbeta = beta.track_op().then(|| sums.get(0)).transpose()?;
        Ok((dx, dgamma, dbeta))
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // a poisoned lock only means another thread panicked mid-write of plain data
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// `(X, dY)` -> `(2, C)`: per channel `Σ g`, `Σ g x̂`.
struct BnGradSums {
    saved: BnSaved,
}

impl CustomOp2 for BnGradSums {
    fn name(&self) -> &'static str {
        "batch-norm-grad-sums"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(sx, lx)?;
        let dy = f32_contiguous(sg, lg)?;
        let s = &self.saved;
        let c = s.mean.len();
        if x.len() != dy.len() || x.len() % c != 0 {
            candle_core::bail!("batch norm backward: X and dY differ in size");
        }
        let [sg, sgx] = channel_sums(x.len() / c, c, |r, [sg, sgx]| {
            let (a, b) = (r.start * c, r.end * c);
            bn_grad_sums(&x[a..b], &dy[a..b], s, sg, sgx)
        });
        // Σ g x̂ = σ⁻¹ Σ g (x - μ)
        let out = sg
            .iter()
            .map(|v| *v as f32)
            .chain(
                sgx.iter()
                    .zip(&s.invstd)
                    .map(|(v, is)| (v * *is as f64) as f32),
            )
            .collect();
        Ok((CpuStorage::F32(out), Shape::from((2, c))))
    }
}

/// `(X, dY)` -> `dX = γ σ⁻¹ (g - Σg/N - x̂ Σ(g x̂)/N)`.
struct BnInputGrad {
    saved: BnSaved,
    sum_g: Vec<f32>,
    sum_gx: Vec<f32>,
}

impl CustomOp2 for BnInputGrad {
    fn name(&self) -> &'static str {
        "batch-norm-input-grad"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(sx, lx)?;
        let dy = f32_contiguous(sg, lg)?;
        let s = &self.saved;
        let c = s.mean.len();
        if x.len() != dy.len() || x.len() % c != 0 {
            candle_core::bail!("batch norm backward: X and dY differ in size");
        }
        let n = (x.len() / c) as f32;
        // γσ⁻¹ (g - Σg/N - (x - μ) σ⁻¹ Σ(g x̂)/N) = g a + (x - μ) k2 + k3
        let k: [Vec<f32>; 2] = [
            (0..c)
                .map(|ch| -s.a[ch] * s.invstd[ch] * (self.sum_gx[ch] / n))
                .collect(),
            (0..c).map(|ch| -s.a[ch] * (self.sum_g[ch] / n)).collect(),
        ];
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(BN_ROWS * c)
            .zip(x.par_chunks(BN_ROWS * c).zip(dy.par_chunks(BN_ROWS * c)))
            .for_each(|(o, (xs, gs))| bn_input_grad(xs, gs, s, &k, o));
        Ok((CpuStorage::F32(out), lx.shape().clone()))
    }
}

/// Training-mode batch norm over the last axis of a CPU f32 tensor `(…, C)`,
/// ReLU fused when `relu`; the batch statistics of this call are left in
/// `stats` (for the running averages). Differentiable in `x`, `gamma`, `beta`.
pub fn batch_norm(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
    stats: &BnStatsCell,
) -> Result<Tensor> {
    let op = BatchNormTrain {
        eps,
        relu,
        stats: stats.clone(),
        saved: Arc::new(Mutex::new(None)),
    };
    x.contiguous()?
        .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)
}

/// `relu(a + b)` for same-shaped contiguous f32 tensors (a residual join).
struct AddRelu;

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(
        &self,
        sa: &CpuStorage,
        la: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let a = f32_contiguous(sa, la)?;
        let b = f32_contiguous(sb, lb)?;
        if la.dims() != lb.dims() {
            candle_core::bail!(
                "add-relu: shapes {:?} and {:?} differ",
                la.dims(),
                lb.dims()
            );
        }
        let mut out = vec![0f32; a.len()];
        out.par_chunks_mut(1 << 14)
            .zip(a.par_chunks(1 << 14).zip(b.par_chunks(1 << 14)))
            .for_each(|(o, (a, b))| add_relu_lanes(a, b, o));
        Ok((CpuStorage::F32(out), la.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = y.apply_op2_no_bwd(&dy.contiguous()?, &ReluGrad)?;
        Ok((Some(g.clone()), Some(g)))
    }
}

lanes_fn! {
    /// `o = max(a + b, 0)`.
    fn add_relu_lanes(a: &[f32], b: &[f32], o: &mut [f32]) {
        for ((o, a), b) in o.iter_mut().zip(a).zip(b) {
            *o = (a + b).max(0.0);
        }
    }
}

lanes_fn! {
    /// `o = g` where `y > 0`, else 0.
    fn relu_grad_lanes(y: &[f32], g: &[f32], o: &mut [f32]) {
        for ((o, y), g) in o.iter_mut().zip(y).zip(g) {
            *o = if *y > 0.0 { *g } else { 0.0 };
        }
    }
}

/// `(Y, dY)` -> `dY` where `Y > 0`, else 0.
struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "relu-grad"
    }

    fn cpu_fwd(
        &self,
        sy: &CpuStorage,
        ly: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = f32_contiguous(sy, ly)?;
        let g = f32_contiguous(sg, lg)?;
        if y.len() != g.len() {
            candle_core::bail!("relu backward: Y and dY differ in size");
        }
        let mut out = vec![0f32; y.len()];
        out.par_chunks_mut(1 << 14)
            .zip(y.par_chunks(1 << 14).zip(g.par_chunks(1 << 14)))
            .for_each(|(o, (y, g))| relu_grad_lanes(y, g, o));
        Ok((CpuStorage::F32(out), ly.shape().clone()))
    }
}

/// `relu(a + b)`, differentiable in both (the residual join of a BasicBlock).
pub fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
}

/// `(X, dY)` -> `dX` of the 3x3/2 max pool (`super::MaxPool3x3s2Nhwc`): each output's gradient goes to the first
/// maximum of its window in (kh, kw) order, as torch's CPU kernel does.
pub(super) struct MaxPoolGrad;

impl CustomOp2 for MaxPoolGrad {
    fn name(&self) -> &'static str {
        "maxpool3x3s2-nhwc-grad"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(sx, lx)?;
        let g = f32_contiguous(sg, lg)?;
        let (b, h, w, c) = dims4(lx)?;
        let (ho, wo) = pool_hw(h, w);
        if g.len() != b * ho * wo * c {
            candle_core::bail!(
                "max pool backward: dY {:?} does not fit X {:?}",
                lg.dims(),
                lx.dims()
            );
        }
        let mut out = vec![0f32; x.len()];
        let gsize = ho * wo * c;
        // one image per task: windows overlap, images do not
        out.par_chunks_mut(h * w * c)
            .zip(x.par_chunks(h * w * c).zip(g.par_chunks(gsize)))
            .for_each(|(dst, (xi, gi))| max_pool_grad_image(xi, gi, (h, w, c), dst));
        Ok((CpuStorage::F32(out), lx.shape().clone()))
    }
}

lanes_fn! {
    /// One image's max-pool gradient: `xi` `(h, w, c)`, `gi` its `(ho, wo,
    /// c)` output gradient, added into `dst` `(h, w, c)`. Per output pixel the
    /// window's first maximum per channel is found over all channels at once
    /// (a strict `>` keeps the first), then its gradient is added there.
    fn max_pool_grad_image(xi: &[f32], gi: &[f32], hwc: (usize, usize, usize), dst: &mut [f32]) {
        let (h, w, c) = hwc;
        let (ho, wo) = pool_hw(h, w);
        let mut best = vec![0f32; c];
        let mut idx = vec![0u32; c];
        let mut offs = [0usize; 9];
        for oy in 0..ho {
            for ox in 0..wo {
                // the window's taps inside the image, in (kh, kw) order
                let n = pool_window(oy, ox, h, w, &mut offs);
                if n == 0 {
                    continue;
                }
                for o in &mut offs[..n] {
                    *o *= c;
                }
                best.copy_from_slice(&xi[offs[0]..][..c]);
                idx.fill(0);
                for (p, &o) in offs[..n].iter().enumerate().skip(1) {
                    for ((b, i), v) in best.iter_mut().zip(idx.iter_mut()).zip(&xi[o..][..c]) {
                        if *v > *b {
                            *b = *v;
                            *i = p as u32;
                        }
                    }
                }
                let g = &gi[(oy * wo + ox) * c..][..c];
                for (ch, (i, gv)) in idx.iter().zip(g).enumerate() {
                    dst[offs[*i as usize] + ch] += gv;
                }
            }
        }
    }
}

/// torch `MaxPool2d(3, 2, padding=1)` on a contiguous NHWC `(B, H, W, C)`
/// tensor, differentiable (torch's tie rule).
pub fn max_pool_3x3_s2_train(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(super::MaxPool3x3s2Nhwc)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::Backbone;
    use crate::shapes::{conv_layers, ConvLayerShape};
    use candle_core::{Device, Var};

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let v: Vec<f32> = (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    /// max |a - b| / max(max |b|, 1e-6)
    fn rel(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let m = b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        d / m.max(1e-6)
    }

    /// The reference: candle's autograd over im2col + matmul.
    fn reference_conv(x: &Tensor, w: &Tensor, stride: usize, pad: usize) -> Tensor {
        super::super::conv2d_nhwc_im2col(x, w, stride, pad).unwrap()
    }

    /// [`check_conv_form`] with the 3x3 stride-1 convs direct and as Winograd.
    fn check_conv(shape: ConvLayerShape, size: usize, batch: usize, seed: u64) {
        for on in [false, true] {
            winograd::with_enabled(on, || check_conv_form(shape, size, batch, seed));
        }
    }

    fn check_conv_form(shape: ConvLayerShape, size: usize, batch: usize, seed: u64) {
        let form = if winograd::enabled() && winograd::applies(shape.k, shape.stride, shape.pad) {
            "winograd"
        } else {
            "direct"
        };
        let ConvLayerShape {
            cin,
            cout,
            k,
            stride,
            pad,
            ..
        } = shape;
        let x = Var::from_tensor(&rand(&[batch, size, size, cin], seed)).unwrap();
        let w = Var::from_tensor(&(rand(&[cout, cin, k, k], seed + 1) * 0.1).unwrap()).unwrap();
        let y = conv2d(&x, &w, stride, pad).unwrap();
        let y_ref = reference_conv(&x, &w, stride, pad);
        assert_eq!(y.dims(), y_ref.dims(), "{shape:?}");
        let e = rel(&y, &y_ref);
        assert!(e < 1e-5, "{shape:?} {form} forward: {e}");
        // a loss that weights every output differently
        let r = rand(y.dims(), seed + 2);
        let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_ref = (&y_ref * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (name, v) in [("dx", &x), ("dw", &w)] {
            let (a, b) = (g.get(v).unwrap(), g_ref.get(v).unwrap());
            let e = rel(a, b);
            assert!(e < 1e-4, "{shape:?} {form} {name}: {e}");
        }
    }

    /// Issue 16: every conv shape of ResNet-18/34 (channels, kernel, stride,
    /// padding; a smaller map than at 256 x 256 to keep the test short),
    /// values and both gradients against candle's autograd.
    #[test]
    fn conv_gradients_match_autograd_for_every_resnet_shape() {
        if !available() {
            eprintln!("skipped: no packed GEMM on this CPU");
            return;
        }
        let mut shapes: Vec<ConvLayerShape> = conv_layers(Backbone::Resnet18, 256)
            .into_iter()
            .chain(conv_layers(Backbone::Resnet34, 256))
            .collect();
        shapes.sort_by_key(|s| (s.cin, s.cout, s.k, s.stride, s.size_in));
        shapes.dedup_by_key(|s| (s.cin, s.cout, s.k, s.stride, s.pad));
        assert!(shapes.len() >= 8, "{shapes:?}");
        for (i, s) in shapes.into_iter().enumerate() {
            // at least 9x9 maps, odd sizes included; 2 images
            let size = (s.size_in / 16).clamp(9, 16) + (i % 2);
            check_conv(s, size, 2, 10 + i as u64);
        }
    }

    #[test]
    fn conv_gradients_match_on_ragged_shapes() {
        if !available() {
            return;
        }
        let cases = [
            (3, 5, 3, 1, 1, 7),
            (5, 3, 3, 2, 1, 8),
            (7, 33, 1, 2, 0, 5),
            (2, 17, 5, 1, 2, 6),
            (4, 9, 3, 1, 0, 6),
        ];
        for (i, (cin, cout, k, stride, pad, size)) in cases.into_iter().enumerate() {
            let s = ConvLayerShape {
                cin,
                cout,
                k,
                stride,
                pad,
                size_in: size,
            };
            check_conv(s, size, 3, 100 + i as u64);
        }
    }

    fn reference_bn(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64, relu: bool) -> Tensor {
        let c = gamma.dim(0).unwrap();
        let x2 = x.reshape(((), c)).unwrap();
        let mean = x2.mean_keepdim(0).unwrap();
        let xc = x2.broadcast_sub(&mean).unwrap();
        let var = xc.sqr().unwrap().mean_keepdim(0).unwrap();
        let y = xc
            .broadcast_div(&(var + eps).unwrap().sqrt().unwrap())
            .unwrap()
            .broadcast_mul(&gamma.reshape((1, c)).unwrap())
            .unwrap()
            .broadcast_add(&beta.reshape((1, c)).unwrap())
            .unwrap();
        let y = if relu { y.relu().unwrap() } else { y };
        y.reshape(x.dims()).unwrap()
    }

    #[test]
    fn batch_norm_matches_autograd_with_and_without_relu() {
        for (i, relu) in [false, true].into_iter().enumerate() {
            // 2 * 13 * 11 rows: several chunks, the last one partial
            let x = Var::from_tensor(
                &((rand(&[2, 13, 11, 40], 7 + i as u64) * 3.0).unwrap() + 0.5).unwrap(),
            )
            .unwrap();
            let gamma = Var::from_tensor(&(rand(&[40], 8).abs().unwrap() + 0.5).unwrap()).unwrap();
            let beta = Var::from_tensor(&rand(&[40], 9)).unwrap();
            let cell: BnStatsCell = Arc::default();
            let y = batch_norm(&x, &gamma, &beta, 1e-5, relu, &cell).unwrap();
            let y_ref = reference_bn(&x, &gamma, &beta, 1e-5, relu);
            assert!(rel(&y, &y_ref) < 1e-5, "forward");
            let stats = cell.lock().unwrap().clone().unwrap();
            assert_eq!(stats.rows, 2 * 13 * 11);
            let mean_ref = x.reshape(((), 40)).unwrap().mean(0).unwrap();
            let m = Tensor::new(stats.mean.as_slice(), &Device::Cpu).unwrap();
            assert!(rel(&m, &mean_ref) < 1e-5, "mean");
            let r = rand(y.dims(), 11);
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let g_ref = (&y_ref * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, v) in [("dx", &x), ("dgamma", &gamma), ("dbeta", &beta)] {
                let e = rel(g.get(v).unwrap(), g_ref.get(v).unwrap());
                assert!(e < 1e-4, "relu {relu} {name}: {e}");
            }
        }
    }

    /// The statistics sum around a shift (the first row, then the mean): a
    /// mean 10^4 standard deviations from zero still gives the variance to
    /// f32 precision (unshifted sums of squares would lose it all).
    #[test]
    fn batch_norm_variance_survives_a_large_mean() {
        let c = 8;
        let x = ((rand(&[3, 17, 11, c], 21) * 0.01).unwrap() + 100.0).unwrap();
        let gamma = Tensor::ones(c, candle_core::DType::F32, &Device::Cpu).unwrap();
        let beta = Tensor::zeros(c, candle_core::DType::F32, &Device::Cpu).unwrap();
        let cell: BnStatsCell = Arc::default();
        batch_norm(&x, &gamma, &beta, 1e-5, false, &cell).unwrap();
        let stats = cell.lock().unwrap().clone().unwrap();
        let v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let n = (v.len() / c) as f64;
        for ch in 0..c {
            let col = v.iter().skip(ch).step_by(c).map(|x| *x as f64);
            let mean = col.clone().sum::<f64>() / n;
            let var = col.map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
            let e = (stats.var[ch] as f64 - var).abs() / var;
            assert!(e < 1e-3, "channel {ch}: var {} vs {var}", stats.var[ch]);
            assert!((stats.mean[ch] as f64 - mean).abs() < 1e-5 * mean, "mean");
        }
    }

    #[test]
    fn add_relu_and_max_pool_match_autograd() {
        let a = Var::from_tensor(&rand(&[2, 9, 7, 5], 1)).unwrap();
        let b = Var::from_tensor(&rand(&[2, 9, 7, 5], 2)).unwrap();
        let y = add_relu(&a, &b).unwrap();
        let y_ref = (a.as_tensor() + b.as_tensor()).unwrap().relu().unwrap();
        assert!(rel(&y, &y_ref) < 1e-7);
        let r = rand(y.dims(), 3);
        let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_ref = (&y_ref * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&a, &b] {
            assert!(rel(g.get(v).unwrap(), g_ref.get(v).unwrap()) < 1e-6);
        }
        // distinct values (no ties), odd and even sizes
        for (h, w) in [(9, 8), (8, 8), (7, 11)] {
            let x = Var::from_tensor(&(rand(&[2, h, w, 6], 4 + h as u64) + 2.0).unwrap()).unwrap();
            let y = max_pool_3x3_s2_train(&x).unwrap();
            let padded = x
                .pad_with_zeros(1, 1, 1)
                .unwrap()
                .pad_with_zeros(2, 1, 1)
                .unwrap();
            let y_ref = crate::backbone::max_pool_3x3_s2_dims(&padded, 1, 2).unwrap();
            assert_eq!(y.dims(), y_ref.dims());
            assert!(rel(&y, &y_ref) < 1e-7);
            let r = rand(y.dims(), 5);
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let g_ref = (&y_ref * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            assert!(
                rel(g.get(&x).unwrap(), g_ref.get(&x).unwrap()) < 1e-6,
                "{h}x{w}"
            );
        }
    }

    /// Ties go to the first maximum of the window, not to every tied value.
    #[test]
    fn max_pool_gradient_goes_to_the_first_maximum() {
        let x = Var::from_tensor(
            &Tensor::zeros((1, 4, 4, 1), candle_core::DType::F32, &Device::Cpu).unwrap(),
        )
        .unwrap();
        let y = max_pool_3x3_s2_train(&x).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let dx = g
            .get(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // 2x2 outputs; windows start at (-1,-1), (-1,1), (1,-1), (1,1)
        let mut want = vec![0f32; 16];
        for at in [0, 1, 4, 5] {
            want[at] = 1.0;
        }
        assert_eq!(dx, want);
    }
}
