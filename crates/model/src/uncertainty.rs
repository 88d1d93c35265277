//! The optional uncertainty head (see docs/MODEL.md, "Uncertainty"):
//! configuration, the per-pose result, the combined score and the
//! calibration that `fusionloc eval` stores in the model file.
//!
//! - **Aleatoric**: a third head branch (`heads.scale.*`) predicts per-sample
//!   Laplace log-scales `s = (s_x, s_y, s_q)`; the loss is the matching
//!   negative log-likelihood `|r| e^-s + s` per term (the paper's beta/gamma
//!   weighting, one value per sample instead of one per model).
//! - **Epistemic**: MC dropout on the input of the last linear layer of the
//!   position and orientation branches, `samples` fixed masks (drawn once
//!   from `seed`), evaluated over one backbone + fusion pass.
//!
//! Covariances are of `(x, y, theta)` in the site's map frame: metres²,
//! metre·radians, radians².

use super::error::ModelError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Percentiles named in [`Calibration::percentiles`].
pub const NAMED_PERCENTILES: [u32; 5] = [50, 70, 80, 90, 95];

fn default_samples() -> usize {
    16
}

fn default_mc_dropout() -> f32 {
    0.2
}

/// How the aleatoric head is trained (docs/MODEL.md "Uncertainty head").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UncertaintyLoss {
    /// The per-sample Laplace NLL is the whole loss: the scales weight each
    /// sample's residual, so the pose gradient of a sample the head finds
    /// hard shrinks by `e^-s`, an adaptive robust loss. The default (and
    /// every model file written before the setting): at the comparison
    /// settings it gave the better position accuracy and ranking in 5 of 5
    /// runs (docs/RESULTS.md, "Uncertainty").
    Nll,
    /// The pose is trained by the head-free loss (the model-level beta /
    /// gamma, unchanged), and the NLL is added with the residuals
    /// detached: its gradient reaches the scale branch (and, through its
    /// input, the shared features) but never the pose outputs, so the head
    /// cannot buy a lower loss by giving up on hard samples: the pose
    /// trains as without a head. Same optimum `e^s = k E|d|`, so σ is read
    /// the same way.
    Detached,
}

impl std::str::FromStr for UncertaintyLoss {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, ModelError> {
        match s.to_ascii_lowercase().as_str() {
            "nll" => Ok(UncertaintyLoss::Nll),
            "detached" => Ok(UncertaintyLoss::Detached),
            _ => Err(ModelError::Config(format!(
                "unknown uncertainty loss `{s}` (detached|nll)"
            ))),
        }
    }
}

impl std::fmt::Display for UncertaintyLoss {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            UncertaintyLoss::Nll => "nll",
            UncertaintyLoss::Detached => "detached",
        })
    }
}

/// `loss` of a config written before the setting existed.
fn legacy_uncertainty_loss() -> UncertaintyLoss {
    UncertaintyLoss::Nll
}

/// Configuration of the uncertainty head (part of [`super::ModelConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyConfig {
    /// T: MC-dropout passes of the heads per pose (2..=64).
    #[serde(default = "default_samples")]
    pub samples: usize,
    /// Dropout probability on the input of the heads' last linear layer, in
    /// training and in the T passes.
    #[serde(default = "default_mc_dropout")]
    pub dropout: f32,
    /// Seed of the T fixed serving masks (deterministic answers).
    #[serde(default)]
    pub seed: u64,
    /// How the scale head is trained; a config without the key is `nll`.
    #[serde(default = "legacy_uncertainty_loss")]
    pub loss: UncertaintyLoss,
}

impl Default for UncertaintyConfig {
    fn default() -> Self {
        Self {
            samples: default_samples(),
            dropout: default_mc_dropout(),
            seed: 0,
            loss: UncertaintyLoss::Nll,
        }
    }
}

impl UncertaintyConfig {
    pub fn validate(&self) -> Result<(), ModelError> {
        if !(2..=64).contains(&self.samples) {
            return Err(ModelError::Config(format!(
                "uncertainty.samples = {} must be in 2..=64",
                self.samples
            )));
        }
        if !(self.dropout > 0.0 && self.dropout < 1.0) {
            return Err(ModelError::Config(format!(
                "uncertainty.dropout = {} must be in (0, 1)",
                self.dropout
            )));
        }
        Ok(())
    }
}

/// Fraction of errors inside the predicted ±1σ and ±2σ bounds, per axis
/// `(x, y, theta)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Coverage {
    pub within_1sigma: [f64; 3],
    pub within_2sigma: [f64; 3],
}

/// The calibration check stored with a [`Calibration`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationCheck {
    /// Aleatoric σ alone, as the network predicts it (no scaling).
    pub aleatoric_raw: Coverage,
    /// Aleatoric + epistemic σ, no scaling.
    pub total_raw: Coverage,
    /// Aleatoric + epistemic σ scaled by [`Calibration::sigma_scale`], where
    /// each half of the set is checked with the scale fitted on the other
    /// half (2-fold cross-fitting, so the number is not fitted to itself).
    pub total_calibrated: Coverage,
}

/// What `fusionloc eval` learns about a model's uncertainty on a split, and
/// what a server needs to turn a score into a percentile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Dataset split (and site) the calibration set came from.
    pub split: String,
    pub site: String,
    pub samples: usize,
    /// The 0th, 1st, ..., 100th percentile of the combined score over the
    /// calibration set (101 non-decreasing values).
    pub score_quantiles: Vec<f64>,
    /// The 50/70/80/90/95th percentiles, for reading (from `score_quantiles`).
    pub percentiles: BTreeMap<String, f64>,
    /// Per-axis factor on σ (x, y, theta) that makes the predicted total σ
    /// match the calibration errors (Laplace maximum likelihood); served
    /// covariances are `D Σ D` with `D = diag(sigma_scale)`.
    pub sigma_scale: [f64; 3],
    pub check: CalibrationCheck,
    /// The score form whose values `score_quantiles` hold; calibrations
    /// written before the form existed are [`ScoreForm::Sigma`].
    #[serde(default)]
    pub score_form: ScoreForm,
}

/// How the combined score is formed. A calibration holds the percentiles
/// of one form, so the form is stored with it and a server scores with
/// that form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScoreForm {
    /// [`combined_score`] of the covariance only (calibrations before the
    /// heading term).
    #[default]
    Sigma,
    /// [`combined_score`] plus [`heading_ambiguity`] of the raw orientation
    /// output: the form every new calibration uses.
    SigmaHeading,
}

impl ScoreForm {
    /// The form `fusionloc eval` calibrates with, and uncalibrated models use.
    pub const LATEST: ScoreForm = ScoreForm::SigmaHeading;

    /// The score of an unscaled covariance and the raw orientation output's
    /// length `heading_norm` (`|(cos, sin)|` before normalisation).
    pub fn score(self, cov: &[[f64; 3]; 3], pose_std: [f32; 2], heading_norm: f64) -> f64 {
        let heading = match self {
            ScoreForm::Sigma => 0.0,
            ScoreForm::SigmaHeading => heading_ambiguity(heading_norm),
        };
        combined_score(cov, pose_std) + heading
    }
}

/// `1 - |q̂|` clamped to `[0, 1]`, `q̂` the raw `(cos θ, sin θ)` output. The
/// orientation head is not normalised; where the network is torn between
/// two headings (a flip in a symmetric room) the L1 optimum lies between
/// them and the vector is short, so this flags heading flips that the
/// aleatoric σθ (fitted to typical residuals) does not. Weight 1 in the
/// score (the term is in [0, 1], as a heading σ in radians mostly is),
/// picked from a probe of weights 0.5..4 on docs/RESULTS.md's eval sets,
/// not tuned on held-out data.
pub fn heading_ambiguity(heading_norm: f64) -> f64 {
    if heading_norm.is_finite() {
        (1.0 - heading_norm).clamp(0.0, 1.0)
    } else {
        1.0
    }
}

impl Calibration {
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: &str| Err(ModelError::Config(format!("calibration: {m}")));
        if self.score_quantiles.len() != 101 {
            return bad("score_quantiles must hold 101 values (percentiles 0..=100)");
        }
        if self
            .score_quantiles
            .iter()
            .any(|v| !v.is_finite() || *v < 0.0)
            || self.score_quantiles.windows(2).any(|w| w[1] < w[0])
        {
            return bad("score_quantiles must be finite, non-negative and non-decreasing");
        }
        if self
            .sigma_scale
            .iter()
            .any(|k| !(k.is_finite() && *k > 0.0))
        {
            return bad("sigma_scale must be positive");
        }
        Ok(())
    }

    /// The score at percentile `p` (0..=100) of the calibration set, linear
    /// between the stored whole percentiles.
    pub fn threshold(&self, p: f64) -> f64 {
        let q = &self.score_quantiles;
        let p = p.clamp(0.0, 100.0);
        let i = (p.floor() as usize).min(99);
        let f = p - i as f64;
        q[i] + f * (q[i + 1] - q[i])
    }

    /// Where `score` falls among the calibration set, 0..=100 (the inverse
    /// of [`Calibration::threshold`]; the largest percentile on ties).
    pub fn percentile_of(&self, score: f64) -> f64 {
        let q = &self.score_quantiles;
        if !score.is_finite() || score >= q[100] {
            return 100.0;
        }
        if score < q[0] {
            return 0.0;
        }
        // Last i with q[i] <= score (< q[100]), so i <= 99 and q[i+1] > score.
        let i = q.partition_point(|v| *v <= score) - 1;
        let (lo, hi) = (q[i], q[i + 1]);
        let f = if hi > lo {
            (score - lo) / (hi - lo)
        } else {
            0.0
        };
        (i as f64 + f).min(100.0)
    }

    /// Builds the quantile table from calibration-set scores.
    pub fn quantiles_of(scores: &[f64]) -> Vec<f64> {
        let mut v: Vec<f64> = scores.iter().copied().filter(|s| s.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        (0..=100)
            .map(|p| quantile_sorted(&v, p as f64 / 100.0))
            .collect()
    }
}

/// Linear-interpolated quantile (numpy's default) of sorted values; 0 when empty.
pub fn quantile_sorted(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let i = pos.floor() as usize;
    let j = (i + 1).min(v.len() - 1);
    v[i] + (pos - i as f64) * (v[j] - v[i])
}

/// The uncertainty of one predicted pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseUncertainty {
    /// Aleatoric standard deviations (σx m, σy m, σθ rad) of the Laplace
    /// scales the head predicts (σ = √2 b), unscaled.
    pub aleatoric_std: [f64; 3],
    /// Epistemic covariance: sample covariance of the T MC-dropout poses
    /// around their mean (θ unwrapped around the deterministic pose).
    pub epistemic_cov: [[f64; 3]; 3],
    /// `diag(aleatoric²) + epistemic_cov`, unscaled.
    pub raw_cov: [[f64; 3]; 3],
    /// What a robot gets: `raw_cov` with the calibration's σ scales applied
    /// (equal to `raw_cov` for an uncalibrated model). Symmetric PSD.
    pub covariance: [[f64; 3]; 3],
    /// Combined score (dimensionless, larger = less certain), see
    /// [`ScoreForm::score`].
    pub score: f64,
    /// Length of the raw orientation output `(cos θ, sin θ)` before
    /// normalisation (about 1 when the heading is clear; see
    /// [`heading_ambiguity`]).
    #[serde(default)]
    pub heading_norm: f64,
    /// The score's percentile among the calibration set (None: uncalibrated).
    pub percentile: Option<f64>,
}

/// The combined score of an (unscaled) covariance: position σ relative to
/// the site's extent (`pose_std`, the training set's per-axis position
/// std) plus the heading σ in radians,
/// `sqrt(Σxx/sx² + Σyy/sy²) + sqrt(Σθθ)`.
pub fn combined_score(cov: &[[f64; 3]; 3], pose_std: [f32; 2]) -> f64 {
    let sx = pose_std[0] as f64;
    let sy = pose_std[1] as f64;
    (cov[0][0].max(0.0) / (sx * sx) + cov[1][1].max(0.0) / (sy * sy)).sqrt()
        + cov[2][2].max(0.0).sqrt()
}

/// `D Σ D` with `D = diag(k)`.
pub fn scale_cov(cov: &[[f64; 3]; 3], k: [f64; 3]) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = cov[i][j] * k[i] * k[j];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cal(q: Vec<f64>) -> Calibration {
        Calibration {
            split: "eval".into(),
            site: "s".into(),
            samples: 10,
            score_quantiles: q,
            percentiles: BTreeMap::new(),
            sigma_scale: [1.0; 3],
            check: CalibrationCheck {
                aleatoric_raw: Coverage {
                    within_1sigma: [0.0; 3],
                    within_2sigma: [0.0; 3],
                },
                total_raw: Coverage {
                    within_1sigma: [0.0; 3],
                    within_2sigma: [0.0; 3],
                },
                total_calibrated: Coverage {
                    within_1sigma: [0.0; 3],
                    within_2sigma: [0.0; 3],
                },
            },
            score_form: ScoreForm::LATEST,
        }
    }

    #[test]
    fn score_forms_and_old_calibrations() {
        // A calibration written before the form existed reads as `Sigma`.
        let mut v = serde_json::to_value(cal(vec![0.0; 101])).unwrap();
        v.as_object_mut().unwrap().remove("score_form");
        let old: Calibration = serde_json::from_value(v).unwrap();
        assert_eq!(old.score_form, ScoreForm::Sigma);
        let cov = [[0.04, 0.0, 0.0], [0.0, 0.09, 0.0], [0.0, 0.0, 0.01]];
        let base = combined_score(&cov, [2.0, 3.0]);
        assert!((base - (0.01f64 + 0.01).sqrt() - 0.1).abs() < 1e-12);
        assert_eq!(ScoreForm::Sigma.score(&cov, [2.0, 3.0], 0.3), base);
        // A clear heading (|q| >= 1) adds nothing; a short one up to 1.
        assert_eq!(ScoreForm::SigmaHeading.score(&cov, [2.0, 3.0], 1.2), base);
        let s = ScoreForm::SigmaHeading.score(&cov, [2.0, 3.0], 0.25);
        assert!((s - base - 0.75).abs() < 1e-12);
        assert_eq!(heading_ambiguity(f64::NAN), 1.0);
        assert_eq!(heading_ambiguity(0.0), 1.0);
    }

    #[test]
    fn percentile_inverts_threshold() {
        let scores: Vec<f64> = (0..200)
            .map(|i| (i as f64 * 0.37).sin().abs() + 0.1)
            .collect();
        let c = cal(Calibration::quantiles_of(&scores));
        c.validate().unwrap();
        for p in [0.5, 10.0, 50.0, 80.0, 95.0, 99.5] {
            let t = c.threshold(p);
            assert!((c.percentile_of(t) - p).abs() < 1e-6, "{p}");
            assert!(c.percentile_of(t + 1e-9) >= p);
            assert!(c.percentile_of(t - 1e-3) < p);
        }
        assert_eq!(c.percentile_of(-1.0), 0.0);
        assert_eq!(c.percentile_of(1e9), 100.0);
        assert_eq!(c.percentile_of(f64::NAN), 100.0);
    }

    #[test]
    fn validate_rejects_bad_tables() {
        assert!(cal(vec![0.0; 100]).validate().is_err());
        let mut q: Vec<f64> = (0..=100).map(|i| i as f64).collect();
        q[50] = 0.0;
        assert!(cal(q).validate().is_err());
        let mut c = cal((0..=100).map(|i| i as f64).collect());
        c.sigma_scale[2] = 0.0;
        assert!(c.validate().is_err());
    }

    #[test]
    fn quantiles_match_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile_sorted(&v, 0.5), 2.5);
        assert_eq!(quantile_sorted(&v, 1.0), 4.0);
        assert_eq!(quantile_sorted(&v, 0.0), 1.0);
        assert!((quantile_sorted(&v, 0.9) - 3.7).abs() < 1e-12);
    }
}
