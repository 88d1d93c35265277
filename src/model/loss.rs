//! The pose loss with learnable weights (AtLoc/PointLoc, paper Sec. IV-B):
//! `L = |p - p^|_1 e^-beta + beta + |q - q^|_1 e^-gamma + gamma`, where
//! `|.|_1` is torch's `L1Loss` (mean absolute error over batch and both
//! coordinates), as in AtLoc's `criterion`.
//!
//! With the uncertainty head (`PoseOutput::log_scale` present) beta and gamma
//! become per-sample log-scales `s = (s_x, s_y, s_q)` and the loss is the
//! matching Laplace negative log-likelihood (constants dropped), averaged over
//! the batch: `mean_i [ (sum_a |p_ia - p^_ia| e^-s_ia + s_ia) / 2
//! + r_i e^-s_iq + s_iq ]` with `r_i = mean_c |q_ic - q^_ic|`. With every
//! `s_x = s_y = beta`, `s_q = gamma` it is the loss above. `loss.beta` and
//! `loss.gamma` are then unused (kept so every file has the same tensors).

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
        let dp = (&out.position - target_p_norm)?.abs()?;
        let dq = (&out.orientation - target_q)?.abs()?;
        let lp = dp.mean_all()?;
        let lq = dq.mean_all()?;
        if let Some(s) = &out.log_scale {
            // (B, 2) position log-scales, (B,) orientation log-scale.
            let sp = s.narrow(1, 0, 2)?;
            let sq = s.narrow(1, 2, 1)?.squeeze(1)?;
            let rq = dq.mean(1)?;
            let pos = ((dp * sp.neg()?.exp()?)? + &sp)?.mean(1)?;
            let ori = ((rq * sq.neg()?.exp()?)? + &sq)?;
            let total = (pos + ori)?.mean_all()?;
            return Ok(LossParts {
                total,
                position: lp,
                orientation: lq,
            });
        }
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
