//! The model configuration: everything needed to rebuild the network and to
//! prepare its inputs. Stored as JSON in every model file.

use super::error::ModelError;
use super::preprocess::PreprocessConfig;
use super::shapes::Backbone;
use super::uncertainty::{Calibration, UncertaintyConfig};
use serde::{Deserialize, Serialize};

/// Largest feature / layer width a config may ask for.
pub const MAX_WIDTH: usize = 16_384;

/// Most activation memory one sample's forward pass may need, bytes, by
/// [`ModelConfig::forward_bytes_per_sample`] (the paper's ResNet-34 config
/// needs about 40 MiB). A model file is untrusted input: its config alone
/// decides how much a forward pass allocates.
pub const MAX_FORWARD_BYTES_PER_SAMPLE: u64 = 1 << 30;

/// Largest `preprocess.image_size` (the paper uses 256).
pub const MAX_IMAGE_SIZE: usize = 1024;
/// Largest set-abstraction `nsample` (the paper uses at most 32).
pub const MAX_NSAMPLE: usize = 256;

/// Which network of the family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Image only: ResNet + AtLoc attention.
    AtLoc,
    /// Scan only: PointLoc (2D).
    PointLoc,
    /// Both branches, features concatenated, regressed directly.
    Concat,
    /// Both branches, concatenated, then `layers` pre-norm MHSA blocks.
    FusionLoc,
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Variant::AtLoc => "atloc",
            Variant::PointLoc => "pointloc",
            Variant::Concat => "concat",
            Variant::FusionLoc => "fusionloc",
        })
    }
}

impl std::str::FromStr for Variant {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "atloc" => Ok(Variant::AtLoc),
            "pointloc" => Ok(Variant::PointLoc),
            "concat" => Ok(Variant::Concat),
            "fusionloc" => Ok(Variant::FusionLoc),
            _ => Err(ModelError::Config(format!(
                "unknown variant `{s}` (atloc|pointloc|concat|fusionloc)"
            ))),
        }
    }
}

/// Normalisation in the FusionLoc MHSA blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Norm {
    /// BatchNorm1d over the d fusion features (the paper's default).
    Bn,
    /// LayerNorm over the d fusion features (the paper's ablation).
    Ln,
}

impl std::str::FromStr for Norm {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "bn" => Ok(Norm::Bn),
            "ln" => Ok(Norm::Ln),
            _ => Err(ModelError::Config(format!("unknown norm `{s}` (bn|ln)"))),
        }
    }
}

/// How the L1 terms of the pose loss reduce over a sample's coordinates
/// (`loss_reduction` in the config; docs/MODEL.md "Loss").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossReduction {
    /// The paper's `||p - p^||_1`: the sum over the 2 coordinates, averaged
    /// over the batch (the default of new models).
    Sum,
    /// torch's `nn.L1Loss` as in AtLoc's code: the mean over batch and
    /// coordinates, i.e. half the sum form for 2 coordinates. What every
    /// model file written before this setting existed was trained with, so
    /// a config without the field reads as `mean`.
    Mean,
}

impl LossReduction {
    /// The value a config without the field (an older model file) gets.
    pub fn legacy() -> Self {
        LossReduction::Mean
    }

    /// Coordinates the reduction sums over per sample, as a factor on the
    /// mean: 2 (x and y, or cos and sin) for `sum`, 1 for `mean`.
    pub fn per_sample_factor(&self) -> f64 {
        match self {
            LossReduction::Sum => 2.0,
            LossReduction::Mean => 1.0,
        }
    }
}

impl std::fmt::Display for LossReduction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            LossReduction::Sum => "sum",
            LossReduction::Mean => "mean",
        })
    }
}

impl std::str::FromStr for LossReduction {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "sum" => Ok(LossReduction::Sum),
            "mean" => Ok(LossReduction::Mean),
            _ => Err(ModelError::Config(format!(
                "unknown loss reduction `{s}` (sum|mean)"
            ))),
        }
    }
}

/// The form of PointLoc's attention in the scan branch (`scan_attention` in
/// the config; docs/MODEL.md "Scan branch").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanAttention {
    /// The paper's form: the last 1x1 conv has one output, `sigmoid` gives
    /// one weight per point, broadcast over the C channels
    /// (`scan.attention.out.weight` `(1, C)`). The default of new models.
    Point,
    /// A per-channel gate: the last 1x1 conv has C outputs, one weight per
    /// point and channel (`scan.attention.out.weight` `(C, C)`). What every
    /// model file written before this setting existed has, so a config
    /// without the field reads as `channel`.
    Channel,
}

impl ScanAttention {
    /// The value a config without the field (an older model file) gets.
    pub fn legacy() -> Self {
        ScanAttention::Channel
    }

    /// Output channels of `scan.attention.out` for `c` input channels.
    pub fn out_channels(&self, c: usize) -> usize {
        match self {
            ScanAttention::Point => 1,
            ScanAttention::Channel => c,
        }
    }
}

impl std::fmt::Display for ScanAttention {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ScanAttention::Point => "point",
            ScanAttention::Channel => "channel",
        })
    }
}

impl std::str::FromStr for ScanAttention {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "point" => Ok(ScanAttention::Point),
            "channel" => Ok(ScanAttention::Channel),
            _ => Err(ModelError::Config(format!(
                "unknown scan attention `{s}` (point|channel)"
            ))),
        }
    }
}

/// Position normalisation (AtLoc's pose_stats): the network regresses
/// `(p - mean) / std`, p in metres in the map frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseStats {
    pub mean: [f32; 2],
    pub std: [f32; 2],
}

impl Default for PoseStats {
    fn default() -> Self {
        Self {
            mean: [0.0, 0.0],
            std: [1.0, 1.0],
        }
    }
}

/// One PointNet++ set-abstraction layer (2D).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SaConfig {
    /// Centroids picked by farthest point sampling.
    pub npoint: usize,
    /// Ball-query radius in metres.
    pub radius: f32,
    /// Neighbours per centroid.
    pub nsample: usize,
    /// Output widths of the shared MLP layers.
    pub mlp: Vec<usize>,
}

/// The paper's Table II.
pub fn default_sa() -> Vec<SaConfig> {
    vec![
        SaConfig {
            npoint: 256,
            radius: 0.2,
            nsample: 32,
            mlp: vec![16, 16, 32],
        },
        SaConfig {
            npoint: 128,
            radius: 0.4,
            nsample: 16,
            mlp: vec![32, 32, 64],
        },
        SaConfig {
            npoint: 64,
            radius: 0.8,
            nsample: 8,
            mlp: vec![64, 64, 64],
        },
    ]
}

fn default_group_all() -> Vec<usize> {
    vec![128, 256]
}

fn default_head_hidden() -> Vec<usize> {
    vec![128]
}

fn default_dropout() -> f32 {
    0.5
}

/// The full model configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub variant: Variant,
    /// Norm of the FusionLoc MHSA blocks (ignored by other variants).
    pub norm: Norm,
    pub backbone: Backbone,
    /// d_I: image feature width.
    pub d_img: usize,
    /// d_P: scan feature width.
    pub d_scan: usize,
    /// N_h: heads per MHSA block.
    pub heads: usize,
    /// N_l: MHSA blocks (FusionLoc only).
    pub layers: usize,
    /// Dropout probability before the heads; applied only when the fusion
    /// does not use batch norm (see [`ModelConfig::effective_dropout`]).
    #[serde(default = "default_dropout")]
    pub dropout: f32,
    /// Hidden widths of each regression branch (Linear + ReLU each), then Linear to 2.
    #[serde(default = "default_head_hidden")]
    pub head_hidden: Vec<usize>,
    /// Set-abstraction layers of the scan branch.
    #[serde(default = "default_sa")]
    pub sa: Vec<SaConfig>,
    /// Hidden widths of the group-all MLP; a last layer to `d_scan` follows.
    #[serde(default = "default_group_all")]
    pub group_all: Vec<usize>,
    /// Form of PointLoc's attention (scan branch). Absent in files written
    /// before it existed: those read as the per-channel gate they have.
    #[serde(default = "ScanAttention::legacy")]
    pub scan_attention: ScanAttention,
    /// Reduction of the loss's L1 terms. Absent in files written before it
    /// existed: those read as the mean they were trained with.
    #[serde(default = "LossReduction::legacy")]
    pub loss_reduction: LossReduction,
    pub preprocess: PreprocessConfig,
    #[serde(default)]
    pub pose_stats: PoseStats,
    #[serde(default)]
    pub site_id: Option<String>,
    /// Training summary written by the trainer.
    #[serde(default)]
    pub training: Option<serde_json::Value>,
    /// The optional uncertainty head (absent: no head, the file and the
    /// network are exactly those of a model without one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<UncertaintyConfig>,
    /// Written by `fusionloc eval` on a model with the uncertainty head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<Calibration>,
}

impl ModelConfig {
    /// A config with the paper's defaults for the given variant
    /// (ResNet-34, 256x256 images, 1024 points, d = 256, N_h = 2, N_l = 6, BN,
    /// one attention weight per point, the L1 terms summed over coordinates).
    pub fn new(variant: Variant) -> Self {
        Self {
            variant,
            norm: Norm::Bn,
            backbone: Backbone::Resnet34,
            d_img: 256,
            d_scan: 256,
            heads: 2,
            layers: 6,
            dropout: default_dropout(),
            head_hidden: default_head_hidden(),
            sa: default_sa(),
            group_all: default_group_all(),
            scan_attention: ScanAttention::Point,
            loss_reduction: LossReduction::Sum,
            preprocess: PreprocessConfig::default(),
            pose_stats: PoseStats::default(),
            site_id: None,
            training: None,
            uncertainty: None,
            calibration: None,
        }
    }

    /// A small config for tests and CPU experiments: small backbone,
    /// `image_size` images, `num_points` points and SA centroids scaled down
    /// to 1/2, 1/4, 1/8 of `num_points` (radii and sample counts of Table II).
    pub fn tiny(variant: Variant, image_size: usize, num_points: usize) -> Self {
        let mut c = Self::new(variant);
        c.backbone = Backbone::Small;
        c.d_img = 64;
        c.d_scan = 64;
        c.heads = 2;
        c.layers = 2;
        c.group_all = vec![64];
        c.head_hidden = vec![32];
        c.preprocess.image_size = image_size;
        c.preprocess.num_points = num_points;
        c.preprocess.min_valid_points = 4.min(num_points);
        for (i, sa) in c.sa.iter_mut().enumerate() {
            sa.npoint = (num_points >> (i + 1)).max(1);
            sa.nsample = sa.nsample.min(8);
        }
        c
    }

    /// Sets the points per scan and fits the scan branch to it: the
    /// set-abstraction centroid counts of Table II (256/128/64, meant for
    /// 1024 points) are capped at N/2, N/4 and N/8, and the fewest valid
    /// returns a scan needs at N.
    pub fn set_num_points(&mut self, n: usize) {
        self.preprocess.num_points = n;
        self.preprocess.min_valid_points = self.preprocess.min_valid_points.min(n);
        for (i, sa) in self.sa.iter_mut().enumerate() {
            sa.npoint = sa.npoint.min((n >> (i + 1)).max(1));
        }
    }

    /// Which inputs this model reads and how it prepares them: the one
    /// answer to "does this model use the image / the scan" (everything
    /// outside this file asks it; `uses_image` / `uses_scan` are private).
    pub fn inputs(&self) -> super::preprocess::InputSpec {
        super::preprocess::InputSpec {
            preprocess: self.preprocess.clone(),
            image: self.uses_image(),
            scan: self.uses_scan(),
        }
    }

    fn uses_image(&self) -> bool {
        !matches!(self.variant, Variant::PointLoc)
    }

    fn uses_scan(&self) -> bool {
        !matches!(self.variant, Variant::AtLoc)
    }

    /// Width of the feature entering the heads.
    pub fn feature_dim(&self) -> usize {
        match self.variant {
            Variant::AtLoc => self.d_img,
            Variant::PointLoc => self.d_scan,
            Variant::Concat | Variant::FusionLoc => self.d_img + self.d_scan,
        }
    }

    /// The paper's rule (Sec. IV-B): dropout before the heads unless the
    /// fusion uses batch norm (FusionLoc + BN has none).
    pub fn effective_dropout(&self) -> f32 {
        if self.variant == Variant::FusionLoc && self.norm == Norm::Bn {
            0.0
        } else {
            self.dropout
        }
    }

    /// Checks every constraint; the message names the offending field.
    pub fn validate(&self) -> Result<(), ModelError> {
        let err = |m: String| Err(ModelError::Config(m));
        if self.heads == 0 {
            return err("heads must be >= 1".into());
        }
        // Upper bounds: a model file is untrusted input (uploads), and these
        // sizes drive allocations at inference.
        let limits = [
            ("d_img", self.d_img, MAX_WIDTH),
            ("d_scan", self.d_scan, MAX_WIDTH),
            ("heads", self.heads, 64),
            ("layers", self.layers, 64),
            (
                "preprocess.image_size",
                self.preprocess.image_size,
                MAX_IMAGE_SIZE,
            ),
            // A scan has at most MAX_BEAMS returns; more points only repeat them.
            (
                "preprocess.num_points",
                self.preprocess.num_points,
                crate::sensor::MAX_BEAMS,
            ),
            (
                "preprocess.min_valid_points",
                self.preprocess.min_valid_points,
                crate::sensor::MAX_BEAMS,
            ),
        ];
        for (name, v, max) in limits {
            if v > max {
                return err(format!("{name} = {v} is larger than the supported {max}"));
            }
        }
        let widths = self
            .head_hidden
            .iter()
            .chain(&self.group_all)
            .chain(self.sa.iter().flat_map(|s| &s.mlp));
        if let Some(w) = widths.copied().find(|w| *w > MAX_WIDTH) {
            return err(format!(
                "layer width {w} is larger than the supported {MAX_WIDTH}"
            ));
        }
        if self.head_hidden.len() > 16 || self.group_all.len() > 16 || self.sa.len() > 16 {
            return err("at most 16 head, group-all and set-abstraction layers".into());
        }
        if let Some(sa) = self
            .sa
            .iter()
            .find(|s| s.nsample > MAX_NSAMPLE || s.mlp.len() > 16)
        {
            return err(format!(
                "set abstraction with nsample {} / {} MLP layers is too large",
                sa.nsample,
                sa.mlp.len()
            ));
        }
        let unit = 8 * self.heads;
        if self.uses_image() && (self.d_img == 0 || !self.d_img.is_multiple_of(8)) {
            return err(format!(
                "d_img = {} must be a positive multiple of 8",
                self.d_img
            ));
        }
        if self.uses_scan() && self.d_scan == 0 {
            return err("d_scan must be positive".into());
        }
        if self.variant == Variant::PointLoc && !self.d_scan.is_multiple_of(8) {
            return err(format!(
                "d_scan = {} must be a positive multiple of 8",
                self.d_scan
            ));
        }
        if self.variant == Variant::FusionLoc {
            if self.layers == 0 {
                return err("layers must be >= 1 for fusionloc".into());
            }
            for (name, d) in [("d_img", self.d_img), ("d_scan", self.d_scan)] {
                if d % unit != 0 {
                    return err(format!(
                        "{name} = {d} must be a positive multiple of 8 * heads = {unit}"
                    ));
                }
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return err(format!("dropout = {} must be in [0, 1)", self.dropout));
        }
        if self.head_hidden.contains(&0) {
            return err("head_hidden widths must be positive".into());
        }
        if let Some(u) = &self.uncertainty {
            u.validate()?;
        }
        match (&self.calibration, &self.uncertainty) {
            (Some(_), None) => {
                return err("calibration is only meaningful with an uncertainty head".into())
            }
            (Some(c), Some(_)) => c.validate()?,
            _ => {}
        }
        let pp = &self.preprocess;
        if self.uses_image() && pp.image_size < 32 {
            return err(format!(
                "image_size = {} must be at least 32 (the backbone downsamples 32x)",
                pp.image_size
            ));
        }
        if pp.std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return err("preprocess.std must be positive".into());
        }
        if self
            .pose_stats
            .std
            .iter()
            .any(|s| !(s.is_finite() && *s > 0.0))
            || self.pose_stats.mean.iter().any(|m| !m.is_finite())
        {
            return err("pose_stats.std must be positive and mean finite".into());
        }
        if self.uses_scan() {
            if self.sa.is_empty() {
                return err("sa must have at least one set-abstraction layer".into());
            }
            let mut prev = pp.num_points;
            for (i, sa) in self.sa.iter().enumerate() {
                if sa.npoint == 0 || sa.npoint > prev {
                    return err(format!(
                        "sa[{i}].npoint = {} must be in 1..={prev} (points available)",
                        sa.npoint
                    ));
                }
                if sa.nsample == 0 || !(sa.radius.is_finite() && sa.radius > 0.0) {
                    return err(format!("sa[{i}]: nsample and radius must be positive"));
                }
                if sa.mlp.is_empty() || sa.mlp.contains(&0) {
                    return err(format!("sa[{i}].mlp must be non-empty positive widths"));
                }
                prev = sa.npoint;
            }
            if self.group_all.contains(&0) {
                return err("group_all widths must be positive".into());
            }
        }
        let need = self.forward_bytes_per_sample();
        if need > MAX_FORWARD_BYTES_PER_SAMPLE {
            return err(format!(
                "one sample's forward pass would need about {} MiB of activations, more than the {} MiB allowed (image_size, sa npoint x nsample x mlp widths, group_all)",
                need >> 20,
                MAX_FORWARD_BYTES_PER_SAMPLE >> 20
            ));
        }
        Ok(())
    }

    /// An upper estimate of the activation memory of one sample's forward
    /// pass, bytes (f32): every conv output of the backbone plus its largest
    /// im2col buffer; per set-abstraction layer the grouped `(M, K, C)`
    /// input and every shared-MLP output, twice (the group max); the
    /// group-all MLP; the fusion blocks. Weights are not counted (they are
    /// in the file, which the upload limit bounds). Saturates instead of
    /// overflowing, so absurd configs give `u64::MAX`-ish values.
    pub fn forward_bytes_per_sample(&self) -> u64 {
        let mul = |a: usize, b: usize| (a as u64).saturating_mul(b as u64);
        let mut floats: u64 = 0;
        if self.uses_image() {
            // (At least the smallest valid size, so the layer arithmetic holds.)
            let s = self.preprocess.image_size.max(32);
            floats = floats.saturating_add(mul(3, s).saturating_mul(s as u64));
            let mut max_cols = 0u64;
            for l in super::shapes::conv_layers(self.backbone, s) {
                let o = l.size_out();
                let oo = mul(o, o);
                floats = floats.saturating_add(oo.saturating_mul(l.cout as u64));
                max_cols = max_cols.max(oo.saturating_mul(mul(l.cin, l.k * l.k)));
            }
            floats = floats.saturating_add(max_cols);
        }
        if self.uses_scan() {
            let mut scan: u64 = mul(self.preprocess.num_points, 2);
            let mut c = 0usize;
            let mut last_n = self.preprocess.num_points;
            for sa in &self.sa {
                let rows = mul(sa.npoint, sa.nsample);
                let widths: u64 = sa
                    .mlp
                    .iter()
                    .fold((c + 2) as u64, |a, &w| a.saturating_add(w as u64));
                scan = scan.saturating_add(rows.saturating_mul(widths).saturating_mul(2));
                c = sa.mlp.last().copied().unwrap_or(0);
                last_n = sa.npoint;
            }
            let ga: u64 = self
                .group_all
                .iter()
                .chain(std::iter::once(&self.d_scan))
                .fold((c as u64).saturating_mul(4).saturating_add(2), |a, &w| {
                    a.saturating_add(w as u64)
                });
            scan = scan.saturating_add((last_n as u64).saturating_mul(ga).saturating_mul(2));
            floats = floats.saturating_add(scan);
        }
        let d = self.feature_dim() as u64;
        let blocks = (self.layers as u64).saturating_add(1);
        floats = floats.saturating_add(d.saturating_mul(16).saturating_mul(blocks));
        floats.saturating_mul(4)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serde_names_are_lowercase() {
        let c = ModelConfig::new(Variant::FusionLoc);
        let j = serde_json::to_value(&c).unwrap();
        assert_eq!(j["variant"], "fusionloc");
        assert_eq!(j["norm"], "bn");
        assert_eq!(j["backbone"], "resnet34");
        let back: ModelConfig = serde_json::from_value(j).unwrap();
        assert_eq!(back, c);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn validate_rejects_bad_dims() {
        let mut c = ModelConfig::new(Variant::FusionLoc);
        c.heads = 8;
        c.d_img = 96; // multiple of 8, not of 64
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("d_img") && e.contains("64"), "{e}");
        c.d_img = 128;
        c.d_scan = 2048;
        assert!(c.validate().is_ok());
        c.layers = 0;
        assert!(c.validate().is_err());
        c.layers = 6;
        c.preprocess.num_points = 1 << 30;
        assert!(c.validate().unwrap_err().to_string().contains("num_points"));
        let mut p = ModelConfig::new(Variant::PointLoc);
        p.preprocess.num_points = 100;
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("sa[0].npoint"));
    }

    #[test]
    fn forward_memory_is_bounded_by_what_the_architecture_needs() {
        let paper = ModelConfig::new(Variant::FusionLoc);
        let mib = paper.forward_bytes_per_sample() >> 20;
        assert!((10..200).contains(&mib), "paper config: {mib} MiB");
        assert!(ModelConfig::tiny(Variant::FusionLoc, 32, 64).forward_bytes_per_sample() < 1 << 20);
        // The attack: huge set abstractions over many points (each field
        // alone used to pass).
        let mut c = ModelConfig::new(Variant::PointLoc);
        c.preprocess.num_points = 65_536;
        c.sa[0].npoint = 16_384;
        c.sa[0].nsample = 1024;
        assert!(c.validate().is_err());
        // Every value within its own bound, the product far too large.
        let mut c = ModelConfig::new(Variant::PointLoc);
        c.preprocess.num_points = 8192;
        c.sa[0].npoint = 8192;
        c.sa[0].nsample = MAX_NSAMPLE;
        c.sa[0].mlp = vec![4096, 4096];
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("MiB"), "{e}");
        c.sa[0].mlp = vec![usize::MAX / 2];
        assert!(c.forward_bytes_per_sample() > MAX_FORWARD_BYTES_PER_SAMPLE);
        let mut big = ModelConfig::new(Variant::AtLoc);
        big.preprocess.image_size = MAX_IMAGE_SIZE + 1;
        assert!(big
            .validate()
            .unwrap_err()
            .to_string()
            .contains("image_size"));
        big.preprocess.image_size = MAX_IMAGE_SIZE;
        big.validate().unwrap();
    }

    #[test]
    fn new_configs_are_the_paper_forms_and_old_json_reads_as_the_old_forms() {
        // New models: the paper's forms, written explicitly into the JSON.
        let c = ModelConfig::new(Variant::FusionLoc);
        assert_eq!(c.scan_attention, ScanAttention::Point);
        assert_eq!(c.loss_reduction, LossReduction::Sum);
        let t = ModelConfig::tiny(Variant::PointLoc, 32, 64);
        assert_eq!(
            (t.scan_attention, t.loss_reduction),
            (ScanAttention::Point, LossReduction::Sum)
        );
        let mut j = serde_json::to_value(&c).unwrap();
        assert_eq!(j["scan_attention"], "point");
        assert_eq!(j["loss_reduction"], "sum");
        // A config written before the fields existed has neither key: it
        // must read as what such a model was built and trained with.
        let o = j.as_object_mut().unwrap();
        o.remove("scan_attention");
        o.remove("loss_reduction");
        let old: ModelConfig = serde_json::from_value(j).unwrap();
        assert_eq!(old.scan_attention, ScanAttention::Channel);
        assert_eq!(old.loss_reduction, LossReduction::Mean);
        // And round-trips with them now explicit.
        let again = serde_json::to_value(&old).unwrap();
        assert_eq!(again["scan_attention"], "channel");
        assert_eq!(again["loss_reduction"], "mean");
        assert_eq!(
            "Channel".parse::<ScanAttention>().unwrap(),
            ScanAttention::Channel
        );
        assert_eq!(
            "mean".parse::<LossReduction>().unwrap(),
            LossReduction::Mean
        );
        assert!("gate".parse::<ScanAttention>().is_err());
        assert!("max".parse::<LossReduction>().is_err());
    }

    #[test]
    fn dropout_rule() {
        let mut c = ModelConfig::new(Variant::FusionLoc);
        assert_eq!(c.effective_dropout(), 0.0);
        c.norm = Norm::Ln;
        assert_eq!(c.effective_dropout(), 0.5);
        assert_eq!(ModelConfig::new(Variant::Concat).effective_dropout(), 0.5);
    }
}
