//! `PoseNet`: the whole family behind one type, chosen by [`ModelConfig`].
//!
//! Tensor name prefixes: `image.backbone.` (torchvision ResNet names),
//! `image.fc.`, `image.attention.`, `scan.`, `fusion.{i}.`, `heads.`.

use super::attention::SelfAttention;
use super::backbone::ResNet;
use super::config::{ModelConfig, Variant};
use super::fast::{ConvEngine, FusedResNet, Precision};
use super::fusion::FusionBlock;
use super::heads::{Branch, PoseHeads, LOG_SCALE_OFFSETS};
use super::layers::{dropout, linear};
use super::output::PoseOutput;
use super::scan::ScanBranch;
use super::shapes::backbone_macs;
use candle_core::{DType, Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};

/// Prefix of the image backbone's tensors in a model file.
pub const BACKBONE_PREFIX: &str = "image.backbone.";

/// [`PoseNet::forward_uncertain`]: the deterministic output (with
/// `log_scale`) and the T MC-dropout passes of the heads.
#[derive(Debug, Clone)]
pub struct UncertainOutput {
    pub output: PoseOutput,
    /// `(T, B, 2)` normalised positions of the T passes.
    pub mc_position: Tensor,
    /// `(T, B, 2)` `(cos, sin)` of the T passes.
    pub mc_orientation: Tensor,
}

/// A head branch's last `Linear(H, 2)` and the T fixed masks on its input,
/// on the host (see [`PoseNet::mc_host`]).
#[derive(Debug, Clone)]
pub struct HostLastLayer {
    /// `(2, H)` row-major.
    pub weight: Vec<f32>,
    pub bias: [f32; 2],
    /// `(T, H)` row-major, already scaled by `1 / (1 - p)`.
    pub masks: Vec<f32>,
    pub passes: usize,
    pub width: usize,
}

impl HostLastLayer {
    /// The T passes for one sample's last-layer input `h` (`H` values):
    /// `y_t = W (h * m_t) + b`.
    pub fn passes(&self, h: &[f32]) -> Vec<[f32; 2]> {
        let w = self.width;
        (0..self.passes)
            .map(|t| {
                let m = &self.masks[t * w..(t + 1) * w];
                let mut y = self.bias;
                for (o, yo) in y.iter_mut().enumerate() {
                    let row = &self.weight[o * w..(o + 1) * w];
                    let mut acc = 0f32;
                    for k in 0..w.min(h.len()) {
                        acc += (h[k] * m[k]) * row[k];
                    }
                    *yo += acc;
                }
                y
            })
            .collect()
    }
}

/// The T fixed serving masks (already scaled by `1 / (1 - p)`), `(T, H)`
/// for the last-layer input of the position and orientation branches.
#[derive(Debug, Clone)]
struct McMasks {
    position: Tensor,
    orientation: Tensor,
}

/// How the heads' last-layer inputs are dropped out.
enum HiddenDrop<'a> {
    Off,
    Candle(f32),
    Rng(f32, &'a mut dyn rand::RngCore),
}

fn rng_mask(
    rng: &mut dyn rand::RngCore,
    p: f32,
    shape: (usize, usize),
    dev: &candle_core::Device,
) -> Result<Tensor> {
    use rand::Rng;
    let keep = 1.0 / (1.0 - p);
    let mask: Vec<f32> = (0..shape.0 * shape.1)
        .map(|_| if rng.random::<f32>() < p { 0.0 } else { keep })
        .collect();
    Tensor::from_vec(mask, shape, dev)
}

/// AtLoc's image feature extractor: ResNet -> GAP -> Linear(C, d_img) ->
/// ReLU -> `x + attention(x)`.
#[derive(Debug, Clone)]
pub struct ImageBranch {
    /// The reference (differentiable) backbone; dropped by
    /// [`PoseNet::freeze_for_inference`] to halve the memory of served models.
    backbone: Option<ResNet>,
    /// Eval-only CPU fast path (frozen weights), see [`PoseNet::freeze_for_inference`].
    fused: Option<FusedResNet>,
    fc: Linear,
    attention: SelfAttention,
}

impl ImageBranch {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let backbone = ResNet::new(cfg.backbone, vb.pp("backbone"))?;
        Ok(Self {
            fc: linear(backbone.out_channels(), cfg.d_img, vb.pp("fc"))?,
            attention: SelfAttention::new(cfg.d_img, 1, vb.pp("attention"))?,
            backbone: Some(backbone),
            fused: None,
        })
    }

    /// `(B, 3, S, S)` -> `(B, d_img)`.
    pub fn forward(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let g = match (&self.fused, &self.backbone, train) {
            (Some(f), _, false) => f.forward(images)?,
            (_, Some(b), _) => b.forward(images, train)?,
            _ => candle_core::bail!("this network was frozen for inference and cannot train"),
        };
        self.head(&g, train)
    }

    /// What follows the backbone: pooled `(B, C)` -> `(B, d_img)`.
    fn head(&self, g: &Tensor, train: bool) -> Result<Tensor> {
        let x = self.fc.forward(g)?.relu()?;
        &x + self.attention.forward(&x, train)?
    }
}

#[derive(Debug, Clone)]
pub struct PoseNet {
    cfg: ModelConfig,
    image: Option<ImageBranch>,
    scan: Option<ScanBranch>,
    fusion: Vec<FusionBlock>,
    heads: PoseHeads,
    mc: Option<McMasks>,
    /// `(1, 3)` [`LOG_SCALE_OFFSETS`] on the network's device (with the head).
    log_scale_offsets: Option<Tensor>,
}

impl PoseNet {
    /// Builds (or, with a loaded `VarBuilder`, restores) the network of `cfg`.
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        if let Err(e) = cfg.validate() {
            candle_core::bail!("{e}");
        }
        let inputs = cfg.inputs();
        let image = if inputs.image {
            Some(ImageBranch::new(cfg, vb.pp("image"))?)
        } else {
            None
        };
        let scan = if inputs.scan {
            Some(ScanBranch::new(
                &cfg.sa,
                &cfg.group_all,
                cfg.d_scan,
                cfg.scan_attention,
                vb.pp("scan"),
            )?)
        } else {
            None
        };
        let d = cfg.feature_dim();
        let mut fusion = Vec::new();
        if cfg.variant == Variant::FusionLoc {
            for i in 0..cfg.layers {
                fusion.push(FusionBlock::new(
                    d,
                    cfg.heads,
                    cfg.norm,
                    vb.pp(format!("fusion.{i}")),
                )?);
            }
        }
        let heads = PoseHeads::new(
            d,
            &cfg.head_hidden,
            cfg.uncertainty.is_some(),
            vb.pp("heads"),
        )?;
        let mc = match &cfg.uncertainty {
            Some(u) => {
                use rand::SeedableRng;
                let h = cfg.head_hidden.last().copied().unwrap_or(d);
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(u.seed);
                Some(McMasks {
                    position: rng_mask(&mut rng, u.dropout, (u.samples, h), vb.device())?,
                    orientation: rng_mask(&mut rng, u.dropout, (u.samples, h), vb.device())?,
                })
            }
            None => None,
        };
        let log_scale_offsets = match &heads.scale {
            Some(_) => Some(Tensor::new(&LOG_SCALE_OFFSETS, vb.device())?.unsqueeze(0)?),
            None => None,
        };
        Ok(Self {
            cfg: cfg.clone(),
            image,
            scan,
            fusion,
            heads,
            mc,
            log_scale_offsets,
        })
    }

    /// Whether the network has the uncertainty head.
    pub fn has_uncertainty(&self) -> bool {
        self.heads.scale.is_some()
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Makes the network inference-only: on CPU the image backbone is
    /// replaced by its fast path (batch norm folded into the convs, NHWC, one
    /// GEMM per conv) built from the current weights, and the reference
    /// backbone is dropped, so train-mode forwards then fail. The `Predictor`
    /// calls it; the trainer must not. No-op on other devices or without an
    /// image branch.
    pub fn freeze_for_inference(&mut self, device: &candle_core::Device) -> Result<()> {
        if let (Some(b), true) = (self.image.as_mut(), device.is_cpu()) {
            if let Some(r) = b.backbone.take() {
                b.fused = Some(r.fuse()?);
            }
        }
        Ok(())
    }

    /// Switches the frozen CPU backbone to an already resolved precision
    /// ([`Precision::resolve`]); see [`FusedResNet::into_precision`]. No-op
    /// without a frozen backbone (other devices, scan-only variants).
    pub fn set_backbone_precision(&mut self, p: Precision) -> Result<()> {
        if let Some(b) = self.image.as_mut() {
            if let Some(f) = b.fused.take() {
                b.fused = Some(f.into_precision(p)?);
            }
        }
        Ok(())
    }

    /// Eval-mode forward, one [`PoseOutput`] (`(1, 2)` each) per sample:
    /// a frozen AMX (bf16) backbone runs the whole batch in one pass, as its
    /// convs sum every output row in the same order wherever the row lies
    /// (so this equals per-sample passes bit for bit); everything else runs
    /// one sample at a time, because candle's matmuls round differently
    /// with the row count.
    pub fn forward_eval_rows(
        &self,
        images: Option<&Tensor>,
        points: Option<&Tensor>,
    ) -> Result<Vec<PoseOutput>> {
        let n = match (images, points) {
            (Some(x), _) => x.dim(0)?,
            (None, Some(p)) => p.dim(0)?,
            (None, None) => candle_core::bail!("no input"),
        };
        let pooled = match (&self.image, images) {
            (Some(b), Some(x)) => match &b.fused {
                // (fp32 keeps one sample per pass: batching its backbone was
                // measured no faster, docs/PERFORMANCE.md)
                Some(f) if f.engine() == ConvEngine::Amx => {
                    let s = self.cfg.preprocess.image_size;
                    let (_, c, h, w) = x.dims4()?;
                    if (c, h, w) != (3, s, s) {
                        candle_core::bail!("images must be (B, 3, {s}, {s}), got {:?}", x.dims());
                    }
                    Some(f.forward(x)?)
                }
                _ => None,
            },
            _ => None,
        };
        (0..n)
            .map(|i| {
                let fi = match (&self.image, images, &pooled) {
                    (Some(b), Some(_), Some(g)) => Some(b.head(&g.narrow(0, i, 1)?, false)?),
                    (Some(b), Some(x), None) => {
                        Some(self.image_features_of(b, &x.narrow(0, i, 1)?, false)?)
                    }
                    (Some(_), None, _) => {
                        candle_core::bail!("variant {} needs images", self.cfg.variant)
                    }
                    (None, _, _) => None,
                };
                let pts = points.map(|p| p.narrow(0, i, 1)).transpose()?;
                let f = self.features_with(fi, pts.as_ref(), false)?;
                self.heads_of(&f, HiddenDrop::Off, false)
            })
            .collect()
    }

    /// The CPU conv engine of the frozen image backbone, if there is one.
    pub fn conv_engine(&self) -> Option<super::fast::ConvEngine> {
        self.image
            .as_ref()
            .and_then(|b| b.fused.as_ref())
            .map(|f| f.engine())
    }

    /// Whether [`PoseNet::freeze_for_inference`] is in effect.
    pub fn is_frozen(&self) -> bool {
        self.image.as_ref().is_some_and(|b| b.fused.is_some())
    }

    /// images: `(B, 3, S, S)` normalised; points: `(B, N, 2)` metres, robot
    /// frame. Each may be absent when the variant does not use it. `train`:
    /// batch-norm batch statistics (+ running-stat update) and dropout.
    pub fn forward(
        &self,
        images: Option<&Tensor>,
        points: Option<&Tensor>,
        train: bool,
    ) -> Result<PoseOutput> {
        let f = self.features(images, points, train)?;
        let f = dropout(&f, self.cfg.effective_dropout(), train)?;
        let drop = match (&self.cfg.uncertainty, train) {
            (Some(u), true) => HiddenDrop::Candle(u.dropout),
            _ => HiddenDrop::Off,
        };
        self.heads_of(&f, drop, true)
    }

    /// Eval mode, pose only: like [`PoseNet::forward`] with `train = false`
    /// but without the uncertainty head's branch (`log_scale` is `None`).
    pub fn forward_pose(
        &self,
        images: Option<&Tensor>,
        points: Option<&Tensor>,
    ) -> Result<PoseOutput> {
        let f = self.features(images, points, false)?;
        self.heads_of(&f, HiddenDrop::Off, false)
    }

    /// Like [`PoseNet::forward_uncertain`] without the T passes: the
    /// deterministic output (with `log_scale`) and the last-layer inputs
    /// `(B, H)` of the position and orientation branches, for a caller that
    /// runs the T passes itself (with [`PoseNet::mc_host`]).
    pub fn forward_uncertain_hidden(
        &self,
        images: Option<&Tensor>,
        points: Option<&Tensor>,
    ) -> Result<(PoseOutput, Tensor, Tensor)> {
        if self.mc.is_none() {
            candle_core::bail!("this model has no uncertainty head");
        }
        let f = self.features(images, points, false)?;
        let hp = self.heads.position.hidden(&f)?;
        let hq = self.heads.orientation.hidden(&f)?;
        let out = PoseOutput {
            position: self.heads.position.last(&hp)?,
            orientation: self.heads.orientation.last(&hq)?,
            log_scale: self.log_scale_of(&f)?,
        };
        Ok((out, hp, hq))
    }

    /// Host copies of what the T passes need, `[position, orientation]`:
    /// the last layer's weights and bias and the fixed masks. `None`
    /// without the head. A snapshot: later weight updates are not seen.
    pub fn mc_host(&self) -> Result<Option<[HostLastLayer; 2]>> {
        let Some(mc) = &self.mc else {
            return Ok(None);
        };
        let one = |b: &Branch, masks: &Tensor| -> Result<HostLastLayer> {
            let Some(l) = b.last_linear() else {
                candle_core::bail!("head branch without layers");
            };
            let (out, h) = l.weight().dims2()?;
            if out != 2 {
                candle_core::bail!("last layer has {out} outputs, expected 2");
            }
            let bias = match l.bias() {
                Some(b) => b.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                None => vec![0.0; 2],
            };
            let (t, mh) = masks.dims2()?;
            if mh != h {
                candle_core::bail!("masks of width {mh} for a layer of width {h}");
            }
            Ok(HostLastLayer {
                weight: l.weight().to_dtype(DType::F32)?.flatten_all()?.to_vec1()?,
                bias: [bias[0], bias[1]],
                masks: masks.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?,
                passes: t,
                width: h,
            })
        };
        Ok(Some([
            one(&self.heads.position, &mc.position)?,
            one(&self.heads.orientation, &mc.orientation)?,
        ]))
    }

    /// Eval mode with the uncertainty head: one backbone + fusion pass, the
    /// deterministic heads (no dropout, with `log_scale`), and the T passes
    /// of the position and orientation branches' last layer under the fixed
    /// MC-dropout masks. An error for a network without the head.
    pub fn forward_uncertain(
        &self,
        images: Option<&Tensor>,
        points: Option<&Tensor>,
    ) -> Result<UncertainOutput> {
        let Some(mc) = &self.mc else {
            candle_core::bail!("this model has no uncertainty head");
        };
        let f = self.features(images, points, false)?;
        let b = f.dim(0)?;
        let passes = |branch: &Branch, masks: &Tensor| -> Result<(Tensor, Tensor)> {
            let h = branch.hidden(&f)?;
            let (t, hd) = masks.dims2()?;
            // (T, B, H): every pass's mask on every sample, as one matmul.
            let hm = h
                .unsqueeze(0)?
                .broadcast_mul(&masks.unsqueeze(1)?)?
                .reshape((t * b, hd))?;
            let mc = branch.last(&hm)?.reshape((t, b, 2))?;
            Ok((branch.last(&h)?, mc))
        };
        let (position, mc_position) = passes(&self.heads.position, &mc.position)?;
        let (orientation, mc_orientation) = passes(&self.heads.orientation, &mc.orientation)?;
        Ok(UncertainOutput {
            output: PoseOutput {
                position,
                orientation,
                log_scale: self.log_scale_of(&f)?,
            },
            mc_position,
            mc_orientation,
        })
    }

    /// Train-mode forward whose dropout mask is drawn from `rng` (on the
    /// CPU), so a training run is reproducible and resumable exactly;
    /// [`PoseNet::forward`] with `train = true` uses candle's unseeded RNG.
    /// Inverted dropout as torch: kept features are scaled by `1 / (1 - p)`.
    pub fn forward_train_with_rng(
        &self,
        images: Option<&Tensor>,
        points: Option<&Tensor>,
        rng: &mut dyn rand::RngCore,
    ) -> Result<PoseOutput> {
        let f = self.features(images, points, true)?;
        let p = self.cfg.effective_dropout();
        let f = if p > 0.0 {
            let (b, d) = f.dims2()?;
            f.mul(&rng_mask(rng, p, (b, d), f.device())?)?
        } else {
            f
        };
        let drop = match &self.cfg.uncertainty {
            Some(u) => HiddenDrop::Rng(u.dropout, rng),
            None => HiddenDrop::Off,
        };
        self.heads_of(&f, drop, true)
    }

    fn heads_of(&self, f: &Tensor, mut drop: HiddenDrop, with_scale: bool) -> Result<PoseOutput> {
        let mut branch = |b: &Branch| -> Result<Tensor> {
            let h = b.hidden(f)?;
            let h = match &mut drop {
                HiddenDrop::Off => h,
                HiddenDrop::Candle(p) => dropout(&h, *p, true)?,
                HiddenDrop::Rng(p, rng) => {
                    let m = rng_mask(&mut **rng, *p, h.dims2()?, h.device())?;
                    h.mul(&m)?
                }
            };
            b.last(&h)
        };
        let position = branch(&self.heads.position)?;
        let orientation = branch(&self.heads.orientation)?;
        Ok(PoseOutput {
            position,
            orientation,
            log_scale: if with_scale {
                self.log_scale_of(f)?
            } else {
                None
            },
        })
    }

    /// `(B, 3)` log-scales from the scale branch plus [`LOG_SCALE_OFFSETS`].
    fn log_scale_of(&self, f: &Tensor) -> Result<Option<Tensor>> {
        match (&self.heads.scale, &self.log_scale_offsets) {
            (Some(b), Some(off)) => Ok(Some(b.forward(f)?.broadcast_add(off)?)),
            _ => Ok(None),
        }
    }

    /// The feature entering the heads, `(B, feature_dim)`.
    pub fn features(
        &self,
        images: Option<&Tensor>,
        points: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let fi = match (&self.image, images) {
            (Some(b), Some(x)) => Some(self.image_features_of(b, x, train)?),
            (Some(_), None) => candle_core::bail!("variant {} needs images", self.cfg.variant),
            (None, _) => None,
        };
        self.features_with(fi, points, train)
    }

    /// [`PoseNet::features`] from the image branch's output.
    fn features_with(
        &self,
        fi: Option<Tensor>,
        points: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let fp = match (&self.scan, points) {
            (Some(b), Some(p)) => Some(self.scan_features_of(b, p, train)?),
            (Some(_), None) => candle_core::bail!("variant {} needs scan points", self.cfg.variant),
            (None, _) => None,
        };
        let mut x = match (fi, fp) {
            (Some(a), Some(b)) => {
                if a.dim(0)? != b.dim(0)? {
                    candle_core::bail!(
                        "batch sizes differ: {} images, {} scans",
                        a.dim(0)?,
                        b.dim(0)?
                    );
                }
                Tensor::cat(&[&a, &b], D::Minus1)?
            }
            (Some(a), None) => a,
            (None, Some(b)) => b,
            (None, None) => candle_core::bail!("no input"),
        };
        for blk in &self.fusion {
            x = blk.forward(&x, train)?;
        }
        Ok(x)
    }

    fn image_features_of(&self, b: &ImageBranch, x: &Tensor, train: bool) -> Result<Tensor> {
        let s = self.cfg.preprocess.image_size;
        let (_, c, h, w) = x.dims4()?;
        if (c, h, w) != (3, s, s) {
            candle_core::bail!("images must be (B, 3, {s}, {s}), got {:?}", x.dims());
        }
        b.forward(x, train)
    }

    fn scan_features_of(&self, b: &ScanBranch, p: &Tensor, train: bool) -> Result<Tensor> {
        let n = self.cfg.preprocess.num_points;
        let (_, pn, two) = p.dims3()?;
        if (pn, two) != (n, 2) {
            candle_core::bail!("points must be (B, {n}, 2), got {:?}", p.dims());
        }
        b.forward(p, train)
    }

    /// The image branch alone, `(B, d_img)` (benchmarks, analysis).
    pub fn image_features(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        match &self.image {
            Some(b) => self.image_features_of(b, images, train),
            None => candle_core::bail!("variant {} has no image branch", self.cfg.variant),
        }
    }

    /// The scan branch alone, `(B, d_scan)`.
    pub fn scan_features(&self, points: &Tensor, train: bool) -> Result<Tensor> {
        match &self.scan {
            Some(b) => self.scan_features_of(b, points, train),
            None => candle_core::bail!("variant {} has no scan branch", self.cfg.variant),
        }
    }
}

/// Multiply-accumulates per sample by part, counted from the config.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct MacCount {
    pub image: u64,
    pub scan: u64,
    pub fusion: u64,
    pub heads: u64,
}

impl MacCount {
    pub fn total(&self) -> u64 {
        self.image + self.scan + self.fusion + self.heads
    }
}

/// MACs per sample (FLOPs ~ 2 x MACs); elementwise ops, norms and pooling
/// are not counted.
pub fn count_macs(cfg: &ModelConfig) -> MacCount {
    let mut m = MacCount::default();
    let inputs = cfg.inputs();
    if inputs.image {
        let c = cfg.backbone.out_channels() as u64;
        m.image = backbone_macs(cfg.backbone, cfg.preprocess.image_size)
            + c * cfg.d_img as u64
            + SelfAttention::macs(cfg.d_img, 1);
    }
    if inputs.scan {
        m.scan = ScanBranch::macs(&cfg.sa, &cfg.group_all, cfg.d_scan, cfg.scan_attention);
    }
    let d = cfg.feature_dim();
    if cfg.variant == Variant::FusionLoc {
        m.fusion = cfg.layers as u64 * SelfAttention::macs(d, cfg.heads);
    }
    m.heads = 2 * Branch::macs(d, &cfg.head_hidden);
    if let Some(u) = &cfg.uncertainty {
        // The scale branch, plus T extra passes of the two last layers.
        let h = cfg.head_hidden.last().copied().unwrap_or(d) as u64;
        m.heads += Branch::macs_out(d, &cfg.head_hidden, 3) + 2 * u.samples as u64 * h * 2;
    }
    m
}
