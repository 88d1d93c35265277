//! Evaluating a model's uncertainty the way the follow-up paper does
//! ("Localization Meets Uncertainty"): errors when keeping the 100 / 90 / 80 /
//! 70 % most certain predictions, the sparsification curve against the
//! oracle and its area (AUSE), and the calibration (score percentiles,
//! σ scales, ±1σ / ±2σ coverage) that `fusionloc eval` stores in the model.
//!
//! All statistics here pool the samples of every sequence (the paper's
//! tables average per-sequence values instead; at 100 % the two differ only
//! by sequence weighting).

use super::metrics::{median, SampleError};
use super::TrainError;
use crate::model::PoseStats;
use crate::model::{
    combined_score, heading_ambiguity, quantile_sorted, Calibration, CalibrationCheck, Coverage,
    ScoreForm, NAMED_PERCENTILES,
};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Keep fractions of the table, percent.
pub const KEEP_PERCENTS: [u32; 4] = [100, 90, 80, 70];
/// Points of the sparsification curve: removed fractions 0, 1/20, ..., 19/20.
pub const SPARSIFICATION_STEPS: usize = 20;

/// Errors of the kept predictions at one keep fraction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KeepRow {
    pub keep_percent: u32,
    pub samples: usize,
    pub mean_position_m: f64,
    pub median_position_m: f64,
    pub mean_orientation_deg: f64,
    pub median_orientation_deg: f64,
    /// Reduction of the mean position error against keeping all, percent.
    pub mean_position_reduction_pct: f64,
    pub mean_orientation_reduction_pct: f64,
    /// The most any ranking could reduce the mean at this keep fraction:
    /// keeping the samples with the smallest errors (ranked per quantity),
    /// percent. A score's reduction can only approach this bound; when the
    /// errors are spread evenly rather than a few large ones, it is small.
    #[serde(default)]
    pub oracle_mean_position_reduction_pct: f64,
    #[serde(default)]
    pub oracle_mean_orientation_reduction_pct: f64,
}

/// Mean error of the kept samples against the removed fraction, normalised
/// by the mean error of all samples, when removing the least certain first
/// (`by_score`) and the largest errors first (`oracle`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SparsificationCurve {
    pub removed: Vec<f64>,
    pub by_score: Vec<f64>,
    pub oracle: Vec<f64>,
    /// Area between `by_score` and `oracle` over `removed` (trapezoids).
    pub ause: f64,
}

/// AUSE of position and orientation for one ranking score.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ause {
    pub position: f64,
    pub orientation: f64,
}

/// Everything `fusionloc eval` reports about the uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyReport {
    pub samples: usize,
    /// Ranked by the combined score.
    pub keep: Vec<KeepRow>,
    pub position: SparsificationCurve,
    pub orientation: SparsificationCurve,
    /// AUSE when ranking by the combined score, by the aleatoric part alone
    /// and by the epistemic part alone.
    pub ause_by_score: BTreeMap<String, Ause>,
    /// What is stored in the model file.
    pub calibration: Calibration,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Sample indices sorted by `key` ascending (stable).
fn order_by(keys: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..keys.len()).collect();
    idx.sort_by(|&a, &b| keys[a].total_cmp(&keys[b]));
    idx
}

fn kept(n: usize, keep_fraction: f64) -> usize {
    ((keep_fraction * n as f64).round() as usize).clamp(1, n)
}

/// The sparsification curve of `errors` when ranking by `scores`.
pub fn sparsification(errors: &[f64], scores: &[f64]) -> SparsificationCurve {
    let n = errors.len();
    let by_score = order_by(scores);
    let oracle = order_by(errors);
    let total = mean(errors);
    let norm = |v: f64| if total > 0.0 { v / total } else { 0.0 };
    let mut removed = Vec::with_capacity(SPARSIFICATION_STEPS);
    let (mut s, mut o) = (Vec::new(), Vec::new());
    for j in 0..SPARSIFICATION_STEPS {
        let r = j as f64 / SPARSIFICATION_STEPS as f64;
        let k = kept(n, 1.0 - r);
        let m = |ord: &[usize]| mean(&ord[..k].iter().map(|&i| errors[i]).collect::<Vec<_>>());
        removed.push(r);
        s.push(norm(m(&by_score)));
        o.push(norm(m(&oracle)));
    }
    let mut ause = 0.0;
    for j in 1..removed.len() {
        let d0 = s[j - 1] - o[j - 1];
        let d1 = s[j] - o[j];
        ause += 0.5 * (d0 + d1) * (removed[j] - removed[j - 1]);
    }
    SparsificationCurve {
        removed,
        by_score: s,
        oracle: o,
        ause,
    }
}

/// Keep-fraction rows for samples ranked by `scores`.
pub fn keep_table(samples: &[SampleError], scores: &[f64]) -> Vec<KeepRow> {
    let ord = order_by(scores);
    let n = samples.len();
    let pos: Vec<f64> = samples.iter().map(|s| s.position_m).collect();
    let ori: Vec<f64> = samples.iter().map(|s| s.orientation_deg).collect();
    let (all_p, all_o) = (mean(&pos), mean(&ori));
    let (best_p, best_o) = (order_by(&pos), order_by(&ori));
    let kept_mean = |ord: &[usize], errors: &[f64], k: usize| {
        mean(&ord[..k].iter().map(|&i| errors[i]).collect::<Vec<_>>())
    };
    let red = |all: f64, v: f64| {
        if all > 0.0 {
            100.0 * (1.0 - v / all)
        } else {
            0.0
        }
    };
    KEEP_PERCENTS
        .iter()
        .map(|&pct| {
            let k = kept(n, pct as f64 / 100.0);
            let p: Vec<f64> = ord[..k].iter().map(|&i| samples[i].position_m).collect();
            let o: Vec<f64> = ord[..k]
                .iter()
                .map(|&i| samples[i].orientation_deg)
                .collect();
            let (mp, mo) = (mean(&p), mean(&o));
            // Keeping every sample removes nothing: 0, not the rounding
            // of the same mean summed in another order (printed "-0.0 %").
            let red = |all: f64, v: f64| if k == n { 0.0 } else { red(all, v) };
            KeepRow {
                keep_percent: pct,
                samples: k,
                mean_position_m: mp,
                median_position_m: median(&p).unwrap_or(0.0),
                mean_orientation_deg: mo,
                median_orientation_deg: median(&o).unwrap_or(0.0),
                mean_position_reduction_pct: red(all_p, mp),
                mean_orientation_reduction_pct: red(all_o, mo),
                oracle_mean_position_reduction_pct: red(all_p, kept_mean(&best_p, &pos, k)),
                oracle_mean_orientation_reduction_pct: red(all_o, kept_mean(&best_o, &ori, k)),
            }
        })
        .collect()
}

/// Per-axis factor on σ (Laplace maximum likelihood: `k = mean(√2 |e| / σ)`).
fn fit_sigma_scale(errors: &[[f64; 3]], sigmas: &[[f64; 3]], idx: &[usize]) -> [f64; 3] {
    let mut k = [1.0; 3];
    for (a, ka) in k.iter_mut().enumerate() {
        let r: Vec<f64> = idx
            .iter()
            .filter(|&&i| sigmas[i][a] > 0.0)
            .map(|&i| std::f64::consts::SQRT_2 * errors[i][a].abs() / sigmas[i][a])
            .collect();
        let m = mean(&r);
        if m.is_finite() && m > 0.0 {
            *ka = m;
        }
    }
    k
}

fn coverage_counts(
    errors: &[[f64; 3]],
    sigmas: &[[f64; 3]],
    k: [f64; 3],
    idx: &[usize],
    counts: &mut [[usize; 3]; 2],
) {
    for &i in idx {
        for a in 0..3 {
            let e = errors[i][a].abs();
            let s = k[a] * sigmas[i][a];
            counts[0][a] += (e <= s) as usize;
            counts[1][a] += (e <= 2.0 * s) as usize;
        }
    }
}

fn coverage(errors: &[[f64; 3]], sigmas: &[[f64; 3]]) -> Coverage {
    let all: Vec<usize> = (0..errors.len()).collect();
    let mut c = [[0usize; 3]; 2];
    coverage_counts(errors, sigmas, [1.0; 3], &all, &mut c);
    to_coverage(c, errors.len())
}

fn to_coverage(c: [[usize; 3]; 2], n: usize) -> Coverage {
    let f = |v: usize| v as f64 / n.max(1) as f64;
    Coverage {
        within_1sigma: c[0].map(f),
        within_2sigma: c[1].map(f),
    }
}

impl UncertaintyReport {
    /// The report for evaluated samples that all carry an uncertainty;
    /// `pose_stats` are the model's (they normalise the score's parts);
    /// `score_form` is the form the samples' scores were computed with
    /// (`Predictor::score_form`), stored with the calibration.
    pub fn from_samples(
        samples: &[SampleError],
        pose_stats: &PoseStats,
        split: &str,
        site: &str,
        score_form: ScoreForm,
    ) -> Result<Self, TrainError> {
        if samples.len() < 2 {
            return Err(TrainError::Invalid(
                "at least 2 samples are needed to evaluate the uncertainty".into(),
            ));
        }
        let mut u = Vec::with_capacity(samples.len());
        for s in samples {
            match &s.uncertainty {
                Some(x) => u.push(x),
                None => {
                    return Err(TrainError::Invalid(
                        "the model has no uncertainty head (train it with --uncertainty)".into(),
                    ))
                }
            }
        }
        let scores: Vec<f64> = u.iter().map(|x| x.score).collect();
        let diag = |c: [f64; 3]| [[c[0], 0.0, 0.0], [0.0, c[1], 0.0], [0.0, 0.0, c[2]]];
        let ale: Vec<f64> = u
            .iter()
            .map(|x| combined_score(&diag(x.aleatoric_std.map(|s| s * s)), pose_stats.std))
            .collect();
        let epi: Vec<f64> = u
            .iter()
            .map(|x| combined_score(&x.epistemic_cov, pose_stats.std))
            .collect();
        let heading: Vec<f64> = u
            .iter()
            .map(|x| heading_ambiguity(x.heading_norm))
            .collect();
        let pos: Vec<f64> = samples.iter().map(|s| s.position_m).collect();
        let ori: Vec<f64> = samples.iter().map(|s| s.orientation_deg).collect();
        let mut ause_by_score = BTreeMap::new();
        for (name, sc) in [
            ("combined", &scores),
            ("aleatoric", &ale),
            ("epistemic", &epi),
            ("heading", &heading),
        ] {
            ause_by_score.insert(
                name.to_string(),
                Ause {
                    position: sparsification(&pos, sc).ause,
                    orientation: sparsification(&ori, sc).ause,
                },
            );
        }

        // Calibration: σ scales, coverage (raw and 2-fold cross-fitted).
        let errors: Vec<[f64; 3]> = samples.iter().map(|s| s.axis_errors()).collect();
        let total: Vec<[f64; 3]> = u
            .iter()
            .map(|x| [0, 1, 2].map(|a| x.raw_cov[a][a].max(0.0).sqrt()))
            .collect();
        let aleatoric: Vec<[f64; 3]> = u.iter().map(|x| x.aleatoric_std).collect();
        let all: Vec<usize> = (0..samples.len()).collect();
        let sigma_scale = fit_sigma_scale(&errors, &total, &all);
        let even: Vec<usize> = all.iter().copied().filter(|i| i % 2 == 0).collect();
        let odd: Vec<usize> = all.iter().copied().filter(|i| i % 2 == 1).collect();
        let mut c = [[0usize; 3]; 2];
        coverage_counts(
            &errors,
            &total,
            fit_sigma_scale(&errors, &total, &odd),
            &even,
            &mut c,
        );
        coverage_counts(
            &errors,
            &total,
            fit_sigma_scale(&errors, &total, &even),
            &odd,
            &mut c,
        );
        let score_quantiles = Calibration::quantiles_of(&scores);
        let mut sorted = scores.clone();
        sorted.sort_by(f64::total_cmp);
        let percentiles = NAMED_PERCENTILES
            .iter()
            .map(|p| (p.to_string(), quantile_sorted(&sorted, *p as f64 / 100.0)))
            .collect();
        let calibration = Calibration {
            split: split.to_string(),
            site: site.to_string(),
            samples: samples.len(),
            score_quantiles,
            percentiles,
            sigma_scale,
            check: CalibrationCheck {
                aleatoric_raw: coverage(&errors, &aleatoric),
                total_raw: coverage(&errors, &total),
                total_calibrated: to_coverage(c, samples.len()),
            },
            score_form,
        };
        calibration.validate()?;
        Ok(Self {
            samples: samples.len(),
            keep: keep_table(samples, &scores),
            position: sparsification(&pos, &scores),
            orientation: sparsification(&ori, &scores),
            ause_by_score,
            calibration,
        })
    }

    /// The keep-fraction table, AUSE and calibration check as text.
    pub fn table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "keep   samples  mean              median            mean reduction (pos / ori)  oracle bound (pos / ori)"
        );
        for r in &self.keep {
            let _ = writeln!(
                out,
                "{:>3} %  {:>7}  {:<16}  {:<16}  {:<26}  {:.1} % / {:.1} %",
                r.keep_percent,
                r.samples,
                format!("{:.2} m, {:.2}°", r.mean_position_m, r.mean_orientation_deg),
                format!(
                    "{:.2} m, {:.2}°",
                    r.median_position_m, r.median_orientation_deg
                ),
                format!(
                    "{:.1} % / {:.1} %",
                    r.mean_position_reduction_pct, r.mean_orientation_reduction_pct
                ),
                r.oracle_mean_position_reduction_pct,
                r.oracle_mean_orientation_reduction_pct
            );
        }
        let _ = writeln!(out, "\nAUSE (position / orientation; 0 = oracle ranking):");
        for (name, a) in &self.ause_by_score {
            let _ = writeln!(out, "  {name:<10} {:.3} / {:.3}", a.position, a.orientation);
        }
        let c = &self.calibration;
        let pct = |v: [f64; 3]| {
            format!(
                "x {:.0} %, y {:.0} %, θ {:.0} %",
                100.0 * v[0],
                100.0 * v[1],
                100.0 * v[2]
            )
        };
        let _ = writeln!(out, "\nerrors inside ±1σ / ±2σ:");
        for (name, cov) in [
            ("aleatoric, raw", &c.check.aleatoric_raw),
            ("total, raw", &c.check.total_raw),
            ("total, calibrated (2-fold)", &c.check.total_calibrated),
        ] {
            let _ = writeln!(
                out,
                "  {name:<27} {}  /  {}",
                pct(cov.within_1sigma),
                pct(cov.within_2sigma)
            );
        }
        let _ = writeln!(
            out,
            "σ scales x {:.3}, y {:.3}, θ {:.3}; score percentiles {}",
            c.sigma_scale[0],
            c.sigma_scale[1],
            c.sigma_scale[2],
            NAMED_PERCENTILES
                .iter()
                .map(|p| format!("p{p} {:.4}", c.threshold(*p as f64)))
                .collect::<Vec<_>>()
                .join(", ")
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oracle_ranking_has_zero_ause_and_reverse_is_worse() {
        let e: Vec<f64> = (0..100).map(|i| i as f64).collect();
        let perfect = sparsification(&e, &e);
        assert!(perfect.ause.abs() < 1e-12);
        assert_eq!(perfect.by_score[0], 1.0);
        let rev: Vec<f64> = e.iter().map(|v| -v).collect();
        let bad = sparsification(&e, &rev);
        assert!(bad.ause > 0.5, "{}", bad.ause);
        // Oracle curve decreases.
        assert!(perfect.oracle.windows(2).all(|w| w[1] <= w[0]));
    }

    fn sample(position_m: f64, orientation_deg: f64) -> SampleError {
        SampleError {
            sequence: "seq-00".into(),
            stamp: String::new(),
            truth: Default::default(),
            predicted: Default::default(),
            position_m,
            orientation_deg,
            uncertainty: None,
        }
    }

    #[test]
    fn keep_table_oracle_bounds_every_ranking() {
        // Errors spread evenly: even the oracle removes little of the mean.
        let even: Vec<SampleError> = (0..100)
            .map(|i| sample(1.0 + 0.01 * i as f64, 10.0 + 0.1 * ((i * 37) % 100) as f64))
            .collect();
        let scores: Vec<f64> = (0..100).map(|i| ((i * 61) % 100) as f64).collect();
        for r in keep_table(&even, &scores) {
            assert!(r.mean_position_reduction_pct <= r.oracle_mean_position_reduction_pct + 1e-9);
            assert!(
                r.mean_orientation_reduction_pct <= r.oracle_mean_orientation_reduction_pct + 1e-9
            );
        }
        let r80 = keep_table(&even, &scores)[2];
        assert_eq!(r80.keep_percent, 80);
        // Keeping 1.00..=1.79 of a 1.00..=1.99 spread: mean 1.395 of 1.495.
        assert!(
            (r80.oracle_mean_position_reduction_pct - 100.0 * (1.0 - 1.395 / 1.495)).abs() < 1e-9
        );
        // A few gross errors: ranking by the position error itself reaches the bound.
        let heavy: Vec<SampleError> = (0..100)
            .map(|i| sample(if i % 10 == 0 { 20.0 } else { 0.5 }, 5.0))
            .collect();
        let by_error: Vec<f64> = heavy.iter().map(|s| s.position_m).collect();
        let r80 = keep_table(&heavy, &by_error)[2];
        assert!(
            (r80.mean_position_reduction_pct - r80.oracle_mean_position_reduction_pct).abs() < 1e-9
        );
        assert!(r80.oracle_mean_position_reduction_pct > 70.0);
    }

    #[test]
    fn sigma_scale_is_laplace_mle() {
        let errors = vec![[1.0, 2.0, 0.5], [-3.0, 2.0, -0.5]];
        let sig = vec![[std::f64::consts::SQRT_2; 3]; 2];
        let k = fit_sigma_scale(&errors, &sig, &[0, 1]);
        assert!((k[0] - 2.0).abs() < 1e-12);
        assert!((k[1] - 2.0).abs() < 1e-12);
        assert!((k[2] - 0.5).abs() < 1e-12);
    }
}
