//! The pose loss with learnable weights (AtLoc/PointLoc, paper Sec. IV-B):
//! `L = |p - p^|_1 e^-beta + beta + |q - q^|_1 e^-gamma + gamma`, where
//! `|.|_1` is torch's `L1Loss` (mean absolute error over batch and both
//! coordinates), as in AtLoc's `criterion`.

use super::net::PoseOutput;
use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Initial values (beta0, gamma0) of the paper.
pub const BETA0: f64 = 0.0;
pub const GAMMA0: f64 = -3.0;

/// The loss terms (scalar tensors); `total` is what is minimised.
#[derive(Debug, Clone)]
pub struct LossParts {
    pub total: Tensor,
    /// Mean |p - p^| on normalised positions.
    pub position: Tensor,
    /// Mean |q - q^|.
    pub orientation: Tensor,
}

/// Holds `loss.beta` and `loss.gamma` (shape `(1,)`), living in the model's
/// `VarMap` so they are trained, saved and resumed with it.
#[derive(Debug, Clone)]
pub struct PoseLoss {
    beta: Tensor,
    gamma: Tensor,
}

impl PoseLoss {
    /// `vb` is the model's root builder; tensors go under `loss.`.
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("loss");
        Ok(Self {
            beta: vb.get_with_hints(1, "beta", Init::Const(BETA0))?,
            gamma: vb.get_with_hints(1, "gamma", Init::Const(GAMMA0))?,
        })
    }

    /// `target_p_norm`: `(B, 2)` normalised positions; `target_q`: `(B, 2)` `(cos, sin)`.
    pub fn forward(
        &self,
        out: &PoseOutput,
        target_p_norm: &Tensor,
        target_q: &Tensor,
    ) -> Result<LossParts> {
        let lp = (&out.position - target_p_norm)?.abs()?.mean_all()?;
        let lq = (&out.orientation - target_q)?.abs()?.mean_all()?;
        let beta = self.beta.reshape(())?;
        let gamma = self.gamma.reshape(())?;
        let total =
            ((((&lp * beta.neg()?.exp()?)? + &beta)? + (&lq * gamma.neg()?.exp()?)?)? + &gamma)?;
        Ok(LossParts {
            total,
            position: lp,
            orientation: lq,
        })
    }

    pub fn beta(&self) -> f32 {
        self.beta
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map(|v| v[0])
            .unwrap_or(f32::NAN)
    }

    pub fn gamma(&self) -> f32 {
        self.gamma
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map(|v| v[0])
            .unwrap_or(f32::NAN)
    }
}
