//! AtLoc's self-attention over scalar tokens and its multi-head extension
//! (the FusionLoc MHSA).
//!
//! For `x` of shape `(B, d)` and `N_h` heads with `dh = d / (8 N_h)`:
//! `g, theta, phi = Linear(d, d/8)` (head `j` owns rows `j*dh..(j+1)*dh` of
//! each: the same as `N_h` separate `Linear(d, dh)`), every one of the `dh`
//! elements of a head is a scalar token; per head
//! `A = softmax(phi(x) theta(x)^T)` is `(dh, dh)` (row `i` = query element `i`
//! of `phi`, columns = key elements of `theta`, as AtLoc's
//! `torch.matmul(phi_x, theta_x)` with softmax over the last axis), the head
//! output is `A g(x)` (`dh`), heads are concatenated (`d/8`) and
//! `W = Linear(d/8, d)` maps back. With scalar tokens the dot-product scale
//! `1/sqrt(d_k)` is 1, as in AtLoc.
//!
//! [`SelfAttention::forward`] returns `W(att)`; the callers add the residual.

use super::layers::{linear, softmax_last};
use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

#[derive(Debug, Clone)]
pub struct SelfAttention {
    g: Linear,
    theta: Linear,
    phi: Linear,
    w: Linear,
    heads: usize,
    dh: usize,
}

impl SelfAttention {
    /// Tensors `g`, `theta`, `phi` (`(d/8, d)` + bias) and `w` (`(d, d/8)` + bias).
    pub fn new(d: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || !d.is_multiple_of(8 * heads) {
            candle_core::bail!("attention width {d} is not a positive multiple of 8 * {heads}");
        }
        let inner = d / 8;
        Ok(Self {
            g: linear(d, inner, vb.pp("g"))?,
            theta: linear(d, inner, vb.pp("theta"))?,
            phi: linear(d, inner, vb.pp("phi"))?,
            w: linear(inner, d, vb.pp("w"))?,
            heads,
            dh: inner / heads,
        })
    }

    /// `(B, d)` -> `(B, d)`, without the residual.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let b = x.dim(0)?;
        let (h, dh) = (self.heads, self.dh);
        let g = self.g.forward(x)?.reshape((b, h, dh, 1))?;
        let q = self.phi.forward(x)?.reshape((b, h, dh, 1))?;
        let k = self.theta.forward(x)?.reshape((b, h, 1, dh))?;
        let a = softmax_last(&q.matmul(&k)?, train)?;
        let y = a.matmul(&g)?.reshape((b, h * dh))?;
        self.w.forward(&y)
    }

    /// Multiply-accumulates per sample.
    pub fn macs(d: usize, heads: usize) -> u64 {
        let inner = (d / 8) as u64;
        let dh = inner / heads.max(1) as u64;
        let d = d as u64;
        3 * d * inner + inner * d + heads as u64 * 2 * dh * dh
    }
}
