//! Eval-only CPU fast path for the ResNet backbone.
//!
//! candle's CPU conv2d builds its im2col tile by tile with strided scalar
//! copies and runs many small GEMMs. For inference we instead keep
//! activations channel-last (NHWC), fold every batch norm into its conv
//! (`w' = w * scale`, `b' = shift`), build the whole im2col matrix with
//! contiguous channel-run copies in parallel, and do one large GEMM per conv.
//! The result equals the reference path up to float summation order
//! (checked in the tests). Training never uses this path.

use super::layers::BatchNorm;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use candle_nn::Conv2d;
use rayon::prelude::*;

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
        let row = k * k * c;
        let mut out = vec![0f32; b * ho * wo * row];
        out.par_chunks_mut(row).enumerate().for_each(|(r, dst)| {
            let bi = r / (ho * wo);
            let oy = (r / wo) % ho;
            let ox = r % wo;
            for kh in 0..k {
                let iy = (oy * st + kh) as isize - pad as isize;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                let ix0 = (ox * st) as isize - pad as isize;
                if ix0 >= 0 && ix0 as usize + k <= w {
                    // The whole kernel row is inside: one run of k*C floats.
                    let src = ((bi * h + iy as usize) * w + ix0 as usize) * c;
                    let d = kh * k * c;
                    dst[d..d + k * c].copy_from_slice(&x[src..src + k * c]);
                    continue;
                }
                for kw in 0..k {
                    let ix = ix0 + kw as isize;
                    if ix < 0 || ix >= w as isize {
                        continue;
                    }
                    let src = ((bi * h + iy as usize) * w + ix as usize) * c;
                    let d = (kh * k + kw) * c;
                    dst[d..d + c].copy_from_slice(&x[src..src + c]);
                }
            }
        });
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
        let mut out = vec![0f32; b * h * w * c];
        // One output image row (b, iy) per task: its contributions come from
        // the output rows oy with oy*st + kh - pad == iy.
        out.par_chunks_mut(w * c).enumerate().for_each(|(r, dst)| {
            let bi = r / h;
            let iy = r % h;
            for kh in 0..k {
                let t = iy + pad;
                if t < kh || (t - kh) % st != 0 {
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
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, c))))
    }
}

/// A differentiable conv (no bias) on NHWC activations with a torch-layout
/// weight `(C_out, C_in, k, k)`: im2col + one GEMM. `(B, H, W, C_in)` ->
/// `(B, H', W', C_out)`. Used for training and un-frozen eval on the CPU.
pub fn conv2d_nhwc(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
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

/// torch `MaxPool2d(3, 2, padding=1)` on contiguous NHWC (padding ignored, as -inf).
struct MaxPool3x3s2Nhwc;

impl CustomOp1 for MaxPool3x3s2Nhwc {
    fn name(&self) -> &'static str {
        "maxpool3x3s2-nhwc"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(s, l)?;
        let (b, h, w, c) = l.shape().dims4()?;
        let ho = (h + 2 - 3) / 2 + 1;
        let wo = (w + 2 - 3) / 2 + 1;
        let mut out = vec![f32::NEG_INFINITY; b * ho * wo * c];
        out.par_chunks_mut(c).enumerate().for_each(|(r, dst)| {
            let bi = r / (ho * wo);
            let oy = (r / wo) % ho;
            let ox = r % wo;
            for kh in 0..3 {
                let iy = (oy * 2 + kh) as isize - 1;
                if iy < 0 || iy >= h as isize {
                    continue;
                }
                for kw in 0..3 {
                    let ix = (ox * 2 + kw) as isize - 1;
                    if ix < 0 || ix >= w as isize {
                        continue;
                    }
                    let src = ((bi * h + iy as usize) * w + ix as usize) * c;
                    for (d, v) in dst.iter_mut().zip(&x[src..src + c]) {
                        if *v > *d {
                            *d = *v;
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, ho, wo, c))))
    }
}

/// A conv with its batch norm folded in, on NHWC activations.
#[derive(Debug, Clone)]
pub struct FusedConv {
    /// `(k*k*C_in, C_out)` (rows ordered `(kh, kw, c)`), or its transpose
    /// `(C_out, k*k*C_in)` when `out_major`.
    w: Tensor,
    /// Wide convs (C_out >= 512: ResNet's last stage) keep the weight
    /// output-major and compute `(W cols^T)^T` when there are fewer rows than
    /// output channels: measured ~1.5x faster for those GEMM shapes.
    out_major: bool,
    /// `(C_out,)`.
    b: Tensor,
    k: usize,
    stride: usize,
    pad: usize,
    cout: usize,
}

impl FusedConv {
    pub fn new(conv: &Conv2d, bn: &BatchNorm) -> Result<Self> {
        let w = conv.weight();
        let (cout, cin, k, k2) = w.dims4()?;
        if k != k2 {
            candle_core::bail!("fast path needs square kernels");
        }
        let (scale, shift) = bn.eval_scale_shift()?;
        let w = w
            .permute((0, 2, 3, 1))?
            .reshape((cout, k * k * cin))?
            .broadcast_mul(&scale.reshape((cout, 1))?)?;
        let out_major = cout >= 512;
        let w = if out_major {
            w.contiguous()?
        } else {
            w.t()?.contiguous()?
        };
        let cfg = conv.config();
        Ok(Self {
            w,
            out_major,
            b: shift.contiguous()?,
            k,
            stride: cfg.stride,
            pad: cfg.padding,
            cout,
        })
    }

    /// `(B, H, W, C_in)` -> `(B, H', W', C_out)`.
    pub fn forward(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let op = Im2ColNhwc {
            k: self.k,
            stride: self.stride,
            pad: self.pad,
        };
        let (ho, wo) = op.out_hw(h, w);
        let cols = if self.k == 1 && self.stride == 1 && self.pad == 0 {
            x.reshape((b * h * w, c))?
        } else {
            x.contiguous()?.apply_op1_no_bwd(&op)?
        };
        let rows = cols.dim(0)?;
        let y = match (self.out_major, rows < self.cout) {
            (false, _) => cols.matmul(&self.w)?,
            (true, true) => self.w.matmul(&cols.t()?)?.t()?,
            (true, false) => cols.matmul(&self.w.t()?)?,
        };
        let y = y.broadcast_add(&self.b)?;
        let y = if relu { y.relu()? } else { y };
        y.reshape((b, ho, wo, self.cout))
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
}

/// The whole backbone, eval mode, NHWC inside.
#[derive(Debug, Clone)]
pub struct FusedResNet {
    pub stem: FusedConv,
    pub blocks: Vec<FusedBlock>,
}

impl FusedResNet {
    /// `(B, 3, S, S)` NCHW -> `(B, C)` global average pool.
    ///
    /// Samples go through one at a time: every GEMM then has the same shape
    /// whatever the batch size, so a batch gives bit-identical features to
    /// single calls (the server's batching relies on it), and the per-sample
    /// im2col buffers stay cache-sized (measured faster than batching here).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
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
    use candle_core::{DType, Device};
    use candle_nn::{Conv2dConfig, Module, VarBuilder, VarMap};

    #[test]
    fn fused_conv_matches_conv_then_bn_on_odd_sizes() {
        let dev = Device::Cpu;
        for (k, stride, pad, cin, cout) in [
            (7, 2, 3, 3, 8),
            (3, 1, 1, 5, 4),
            (3, 2, 1, 4, 6),
            (1, 2, 0, 4, 6),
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
            let fused = FusedConv::new(&conv, &bn).unwrap();
            let got = fused
                .forward(
                    &x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap(),
                    false,
                )
                .unwrap()
                .permute((0, 3, 1, 2))
                .unwrap();
            assert_eq!(got.dims(), want.dims(), "k{k} s{stride}");
            let d = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-4, "k{k} s{stride}: {d}");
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
