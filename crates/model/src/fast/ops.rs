//! The NHWC building blocks of the fast paths as candle custom ops:
//! im2col / col2im (differentiable), the convolution through them, and the
//! 3x3 stride-2 max pool.

use super::gemm::{ImageRows, RowSource};
use super::train;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// im2col of a contiguous NHWC `(B, H, W, C)` f32 tensor: rows
/// `(b, oy, ox)`, columns `(kh, kw, c)`; zero padding. Differentiable
/// (backward = col2im, a scatter-add).
#[derive(Debug, Clone, Copy)]
pub(super) struct Im2ColNhwc {
    pub(super) k: usize,
    pub(super) stride: usize,
    pub(super) pad: usize,
}

impl Im2ColNhwc {
    pub(super) fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.pad - self.k) / self.stride + 1,
            (w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }
}

pub(super) fn f32_contiguous<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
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
pub(super) struct Col2ImNhwc {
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
pub(super) fn col2im(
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
pub(super) fn max_pool_3x3_s2(
    x: &[f32],
    (b, h, w, c): (usize, usize, usize, usize),
    out: &mut [f32],
) {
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
pub(super) fn pool_window(
    oy: usize,
    ox: usize,
    h: usize,
    w: usize,
    taps: &mut [usize; 9],
) -> usize {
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

pub(super) fn pool_hw(h: usize, w: usize) -> (usize, usize) {
    ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1)
}

/// torch `MaxPool2d(3, 2, padding=1)` on contiguous NHWC tensors; its
/// backward (training) sends each gradient to the first maximum of its
/// window, as torch's CPU kernel does (`train::MaxPoolGrad`).
pub(super) struct MaxPool3x3s2Nhwc;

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
