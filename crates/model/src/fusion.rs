//! FusionLoc's fusion: `N_l` pre-norm blocks `x <- x + MHSA(Norm(x))` on the
//! concatenated feature `(B, d)`, `d = d_img + d_scan`. No positional encoding.

use super::attention::SelfAttention;
use super::config::Norm;
use super::layers::{BatchNorm, LayerNorm};
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
enum NormLayer {
    Bn(BatchNorm),
    Ln(LayerNorm),
}

/// One block; tensors `norm.*` (BN: weight, bias, running stats; LN: weight,
/// bias) and `attention.*`.
#[derive(Debug, Clone)]
pub struct FusionBlock {
    norm: NormLayer,
    attention: SelfAttention,
}

impl FusionBlock {
    pub fn new(d: usize, heads: usize, norm: Norm, vb: VarBuilder) -> Result<Self> {
        let norm = match norm {
            Norm::Bn => NormLayer::Bn(BatchNorm::new(d, vb.pp("bn"))?),
            Norm::Ln => NormLayer::Ln(LayerNorm::new(d, vb.pp("ln"))?),
        };
        Ok(Self {
            norm,
            attention: SelfAttention::new(d, heads, vb.pp("attention"))?,
        })
    }

    /// `(B, d)` -> `(B, d)`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let n = match &self.norm {
            NormLayer::Bn(bn) => bn.forward_axis(x, 1, train)?,
            NormLayer::Ln(ln) => ln.forward(x, train)?,
        };
        x + self.attention.forward(&n, train)?
    }
}
