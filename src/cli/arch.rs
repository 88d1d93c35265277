//! The architecture options shared by `model init` and `train`.

use clap::Args;
use fusionloc::model::{
    Backbone, LossReduction, ModelConfig, Norm, ScanAttention, UncertaintyConfig, UncertaintyLoss,
    Variant,
};

#[derive(Debug, Args)]
pub struct ArchArgs {
    /// bn | ln: the norm of the FusionLoc MHSA blocks.
    #[arg(long, default_value = "bn")]
    pub norm: Norm,
    /// d_I: image feature width (fusionloc: a multiple of 8 * heads).
    #[arg(long, default_value_t = 256)]
    pub d_img: usize,
    /// d_P: scan feature width (fusionloc: a multiple of 8 * heads).
    #[arg(long, default_value_t = 256)]
    pub d_scan: usize,
    /// N_h: attention heads per MHSA block.
    #[arg(long, default_value_t = 2)]
    pub heads: usize,
    /// N_l: MHSA blocks (fusionloc).
    #[arg(long, default_value_t = 6)]
    pub layers: usize,
    /// resnet34 | resnet18 | small
    #[arg(long, default_value = "resnet34")]
    pub backbone: Backbone,
    /// S: short side resized to S, then an S x S crop.
    #[arg(long, default_value_t = 256)]
    pub image_size: usize,
    /// Points per scan fed to the scan branch. Below 1024 the set-abstraction
    /// centroid counts of Table II (256/128/64) are capped at N/2, N/4, N/8.
    #[arg(long, default_value_t = 1024)]
    pub points: usize,
    /// point | channel: PointLoc's attention in the scan branch, one weight
    /// per point broadcast over the channels (the paper; default of a new
    /// model) or a gate per point and channel (models before this option).
    /// With `train --resume`: the checkpoint's when not given.
    #[arg(long)]
    pub scan_attention: Option<ScanAttention>,
    /// sum | mean: how the loss's L1 terms reduce over the 2 coordinates,
    /// the paper's sum (default of a new model) or torch's L1Loss mean as in
    /// AtLoc (models before this option). With `train --resume`: the
    /// checkpoint's when not given.
    #[arg(long)]
    pub loss_reduction: Option<LossReduction>,
    /// Add the uncertainty head (per-sample aleatoric scales + MC-dropout
    /// epistemic estimate; docs/MODEL.md "Uncertainty").
    #[arg(long)]
    pub uncertainty: bool,
    /// T: MC-dropout passes of the heads per pose (with --uncertainty).
    #[arg(long, default_value_t = 16)]
    pub uncertainty_samples: usize,
    /// Dropout on the heads' last-layer input, in training and the T passes
    /// (with --uncertainty).
    #[arg(long, default_value_t = 0.2)]
    pub uncertainty_dropout: f32,
    /// nll | detached: how the scale head is trained (with --uncertainty;
    /// docs/MODEL.md "Uncertainty head"). `nll` (default): the per-sample
    /// NLL is the whole loss; `detached`: the pose keeps the head-free loss
    /// and the NLL sees detached residuals. With `train --resume`: the
    /// checkpoint's when not given.
    #[arg(long)]
    pub uncertainty_loss: Option<UncertaintyLoss>,
}

impl ArchArgs {
    /// The model config these options describe (not yet validated); options
    /// not given take [`ModelConfig::new`]'s values (the paper's).
    pub fn config(&self, variant: Variant) -> ModelConfig {
        let mut cfg = ModelConfig::new(variant);
        cfg.norm = self.norm;
        cfg.backbone = self.backbone;
        cfg.d_img = self.d_img;
        cfg.d_scan = self.d_scan;
        cfg.heads = self.heads;
        cfg.layers = self.layers;
        cfg.preprocess.image_size = self.image_size;
        cfg.set_num_points(self.points);
        if let Some(a) = self.scan_attention {
            cfg.scan_attention = a;
        }
        if let Some(r) = self.loss_reduction {
            cfg.loss_reduction = r;
        }
        if self.uncertainty {
            cfg.uncertainty = Some(UncertaintyConfig {
                samples: self.uncertainty_samples,
                dropout: self.uncertainty_dropout,
                seed: 0,
                loss: self.uncertainty_loss.unwrap_or(UncertaintyLoss::Nll),
            });
        }
        cfg
    }
}
