//! The pose loss with learnable weights (AtLoc/PointLoc, paper Sec. IV-B):
//! `L = ||p - p^||_1 e^-beta + beta + ||q - q^||_1 e^-gamma + gamma`, batch
//! mean of per-sample terms. How `||.||_1` reduces over a sample's two
//! coordinates is the config's [`LossReduction`]:
//! - `sum` (the paper's norm, default of new models): `|dx| + |dy|`,
//!   `|dcos| + |dsin|`;
//! - `mean` (torch's `L1Loss` as in AtLoc's `criterion`; every model file
//!   written before the setting existed): half of that.
//!
//! Writing `k` = 2 (sum) or 1 (mean), `L = k M_p e^-beta + beta + k M_q
//! e^-gamma + gamma` with `M` the mean absolute errors over batch and
//! coordinates. Since `k e^-beta = e^-(beta - ln k)`, the sum form is the
//! mean form with beta and gamma shifted by `ln 2` (plus a constant): the
//! same optimum, but a start from `beta0 = 0`, `gamma0 = -3` weights both
//! terms 2x as much as the mean form does.
//!
//! With the uncertainty head (`PoseOutput::log_scale` present) beta and gamma
//! become per-sample log-scales `s = (s_x, s_y, s_q)` and the loss is the
//! matching Laplace negative log-likelihood (constants dropped), averaged over
//! the batch:
//! `mean_i [ (sum_a k |p_ia - p^_ia| e^-s_ia + s_ia) / 2 + k r_i e^-s_iq + s_iq ]`
//! with `r_i = mean_c |q_ic - q^_ic|`. With every
//! `s_x = s_y = beta`, `s_q = gamma` it is the loss above, in either form.
//! Its optimum is `e^s = k E|d|`, so a Laplace scale is `b = e^s / k`
//! ([`LossReduction::per_sample_factor`]; the `Predictor` divides by it).
//! That is `uncertainty.loss = nll`, where `loss.beta` and `loss.gamma` are
//! unused (kept so every file has the same tensors); the default. With
//! `detached` the loss is the head-free one above plus that
//! NLL on detached residuals: the pose learns exactly as without a head,
//! the scale branch learns the same optimum.

use super::config::LossReduction;
use super::output::PoseOutput;
use super::uncertainty::UncertaintyLoss;
use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

pub use super::output::{BETA0, GAMMA0};

/// The loss terms (scalar tensors); `total` is what is minimised.
#[derive(Debug, Clone)]
pub struct LossParts {
    pub total: Tensor,
    /// Mean |p - p^| on normalised positions over batch and coordinates
    /// (whatever the reduction of the loss: comparable across models).
    pub position: Tensor,
    /// Mean |q - q^| over batch and coordinates.
    pub orientation: Tensor,
}

/// Holds `loss.beta` and `loss.gamma` (shape `(1,)`), living in the model's
/// `VarMap` so they are trained, saved and resumed with it.
#[derive(Debug, Clone)]
pub struct PoseLoss {
    beta: Tensor,
    gamma: Tensor,
    reduction: LossReduction,
    uncertainty: UncertaintyLoss,
}

impl PoseLoss {
    /// `vb` is the model's root builder; tensors go under `loss.` (the same
    /// two in either reduction). `reduction`: the config's `loss_reduction`.
    pub fn new(vb: VarBuilder, reduction: LossReduction) -> Result<Self> {
        let vb = vb.pp("loss");
        Ok(Self {
            beta: vb.get_with_hints(1, "beta", Init::Const(BETA0))?,
            gamma: vb.get_with_hints(1, "gamma", Init::Const(GAMMA0))?,
            reduction,
            uncertainty: UncertaintyLoss::Nll,
        })
    }

    /// How an output's `log_scale` (the uncertainty head) is trained: the
    /// config's `uncertainty.loss` (`Nll` when not set). Without a head
    /// the loss is the same either way.
    pub fn with_uncertainty_loss(mut self, form: UncertaintyLoss) -> Self {
        self.uncertainty = form;
        self
    }

    /// The loss a model config asks for (reduction and uncertainty form).
    pub fn for_config(vb: VarBuilder, cfg: &super::ModelConfig) -> Result<Self> {
        let form = cfg
            .uncertainty
            .as_ref()
            .map_or(UncertaintyLoss::Nll, |u| u.loss);
        Ok(Self::new(vb, cfg.loss_reduction)?.with_uncertainty_loss(form))
    }

    pub fn reduction(&self) -> LossReduction {
        self.reduction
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
        let k = self.reduction.per_sample_factor();
        let nll = |s: &Tensor, dp: &Tensor, dq: &Tensor| -> Result<Tensor> {
            // (B, 2) position log-scales, (B,) orientation log-scale.
            let sp = s.narrow(1, 0, 2)?;
            let sq = s.narrow(1, 2, 1)?.squeeze(1)?;
            let rq = dq.mean(1)?;
            // `k = 1` (mean) multiplies by nothing, so the pre-existing
            // computation and its rounding are unchanged.
            let scaled = |t: Tensor| if k == 1.0 { Ok(t) } else { t.affine(k, 0.0) };
            let pos = (scaled((dp * sp.neg()?.exp()?)?)? + &sp)?.mean(1)?;
            let ori = (scaled((rq * sq.neg()?.exp()?)?)? + &sq)?;
            (pos + ori)?.mean_all()
        };
        if let (Some(s), UncertaintyLoss::Nll) = (&out.log_scale, self.uncertainty) {
            return Ok(LossParts {
                total: nll(s, &dp, &dq)?,
                position: lp,
                orientation: lq,
            });
        }
        let beta = self.beta.reshape(())?;
        let gamma = self.gamma.reshape(())?;
        // The per-sample sum over the 2 coordinates, averaged over the
        // batch, is k times the mean over both (`k = 1`: left untouched).
        let (tp, tq) = if k == 1.0 {
            (lp.clone(), lq.clone())
        } else {
            (lp.affine(k, 0.0)?, lq.affine(k, 0.0)?)
        };
        let mut total =
            ((((&tp * beta.neg()?.exp()?)? + &beta)? + (&tq * gamma.neg()?.exp()?)?)? + &gamma)?;
        if let Some(s) = &out.log_scale {
            // Detached: the residuals are constants to the NLL, so only the
            // scale branch (and the features it reads) learns from it.
            total = (total + nll(s, &dp.detach(), &dq.detach())?)?;
        }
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
