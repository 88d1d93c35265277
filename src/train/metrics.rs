//! Relocalization errors in the paper's form: per evaluation sequence, the
//! median and mean position error (metres) and orientation error (degrees,
//! wrapped to [0, 180]), and their averages over the sequences (Tables II-IV).

use super::TrainError;
use crate::sensor::Pose2;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

/// One evaluated sample: ground truth, prediction and its errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleError {
    pub sequence: String,
    pub stamp: String,
    pub truth: Pose2,
    pub predicted: Pose2,
    /// Euclidean position error, metres.
    pub position_m: f64,
    /// Absolute heading error, degrees in [0, 180].
    pub orientation_deg: f64,
    /// The prediction's uncertainty (models with the uncertainty head).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<crate::model::PoseUncertainty>,
}

impl SampleError {
    pub fn new(sequence: &str, stamp: &str, truth: Pose2, predicted: Pose2) -> Self {
        Self {
            sequence: sequence.to_string(),
            stamp: stamp.to_string(),
            truth,
            predicted,
            position_m: truth.position_error(&predicted),
            orientation_deg: truth.orientation_error_deg(&predicted),
            uncertainty: None,
        }
    }

    /// The signed errors `(x^ - x, y^ - y, wrap(theta^ - theta))`, metres and radians.
    pub fn axis_errors(&self) -> [f64; 3] {
        [
            self.predicted.x - self.truth.x,
            self.predicted.y - self.truth.y,
            crate::sensor::wrap_angle(self.predicted.theta - self.truth.theta),
        ]
    }
}

/// Median and mean errors of a set of samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorStats {
    pub median_position_m: f64,
    pub mean_position_m: f64,
    pub median_orientation_deg: f64,
    pub mean_orientation_deg: f64,
}

/// The errors of one sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceReport {
    pub sequence: String,
    pub samples: usize,
    #[serde(flatten)]
    pub stats: ErrorStats,
}

/// Per-sequence errors and their averages, as the paper reports them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub sequences: Vec<SequenceReport>,
    /// Average over sequences of each sequence's median / mean (the paper's "average median
    /// and mean errors").
    pub average: ErrorStats,
    /// Median / mean over all samples pooled (for reference).
    pub pooled: ErrorStats,
    pub samples: usize,
}

/// Median as numpy computes it (mean of the two middle values for an even count).
/// `None` for an empty slice or one with NaN.
pub fn median(values: &[f64]) -> Option<f64> {
    if values.is_empty() || values.iter().any(|v| v.is_nan()) {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    })
}

fn mean(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    Some(values.iter().sum::<f64>() / values.len() as f64)
}

impl ErrorStats {
    /// Statistics of a set of samples; an error for an empty set or non-finite errors.
    pub fn of(samples: &[&SampleError]) -> Result<Self, TrainError> {
        let p: Vec<f64> = samples.iter().map(|s| s.position_m).collect();
        let o: Vec<f64> = samples.iter().map(|s| s.orientation_deg).collect();
        if samples.is_empty() {
            return Err(TrainError::Invalid("no samples to evaluate".into()));
        }
        if p.iter().chain(&o).any(|v| !v.is_finite()) {
            return Err(TrainError::Invalid(
                "non-finite error (a prediction is NaN or infinite)".into(),
            ));
        }
        let none = || TrainError::Invalid("no samples to evaluate".into());
        Ok(Self {
            median_position_m: median(&p).ok_or_else(none)?,
            mean_position_m: mean(&p).ok_or_else(none)?,
            median_orientation_deg: median(&o).ok_or_else(none)?,
            mean_orientation_deg: mean(&o).ok_or_else(none)?,
        })
    }

    fn average(all: &[ErrorStats]) -> Self {
        let n = all.len().max(1) as f64;
        let s = |f: fn(&ErrorStats) -> f64| all.iter().map(f).sum::<f64>() / n;
        Self {
            median_position_m: s(|e| e.median_position_m),
            mean_position_m: s(|e| e.mean_position_m),
            median_orientation_deg: s(|e| e.median_orientation_deg),
            mean_orientation_deg: s(|e| e.mean_orientation_deg),
        }
    }
}

impl EvalReport {
    /// Groups samples by sequence (in order of first appearance) and computes the report.
    pub fn from_samples(samples: &[SampleError]) -> Result<Self, TrainError> {
        let mut order: Vec<&str> = Vec::new();
        for s in samples {
            if !order.contains(&s.sequence.as_str()) {
                order.push(&s.sequence);
            }
        }
        let mut sequences = Vec::with_capacity(order.len());
        for name in order {
            let of: Vec<&SampleError> = samples.iter().filter(|s| s.sequence == name).collect();
            sequences.push(SequenceReport {
                sequence: name.to_string(),
                samples: of.len(),
                stats: ErrorStats::of(&of)?,
            });
        }
        let all: Vec<&SampleError> = samples.iter().collect();
        let pooled = ErrorStats::of(&all)?;
        let per: Vec<ErrorStats> = sequences.iter().map(|s| s.stats).collect();
        Ok(Self {
            average: ErrorStats::average(&per),
            pooled,
            samples: samples.len(),
            sequences,
        })
    }

    /// The table in the paper's form:
    /// ```text
    /// sequence   samples  median            mean
    /// seq-03     400      0.95 m, 8.19°     1.37 m, 34.70°
    /// average             ...
    /// ```
    pub fn table(&self) -> String {
        let cell = |p: f64, o: f64| format!("{p:.2} m, {o:.2}°");
        let rows: Vec<[String; 4]> = self
            .sequences
            .iter()
            .map(|s| {
                [
                    s.sequence.clone(),
                    s.samples.to_string(),
                    cell(s.stats.median_position_m, s.stats.median_orientation_deg),
                    cell(s.stats.mean_position_m, s.stats.mean_orientation_deg),
                ]
            })
            .chain(std::iter::once([
                "average".to_string(),
                self.samples.to_string(),
                cell(
                    self.average.median_position_m,
                    self.average.median_orientation_deg,
                ),
                cell(
                    self.average.mean_position_m,
                    self.average.mean_orientation_deg,
                ),
            ]))
            .collect();
        let header = ["sequence", "samples", "median", "mean"];
        let mut w = header.map(|h| h.chars().count());
        for r in &rows {
            for (i, c) in r.iter().enumerate() {
                w[i] = w[i].max(c.chars().count());
            }
        }
        let mut out = String::new();
        let line = |out: &mut String, cells: [&str; 4]| {
            let mut l = String::new();
            for (i, c) in cells.iter().enumerate() {
                let pad = w[i] - c.chars().count();
                let _ = write!(l, "{c}{}", " ".repeat(pad));
                if i < 3 {
                    l.push_str("  ");
                }
            }
            out.push_str(l.trim_end());
            out.push('\n');
        };
        line(&mut out, header);
        let sep: String = "-".repeat(w.iter().sum::<usize>() + 6);
        out.push_str(&sep);
        out.push('\n');
        let last = rows.len() - 1;
        for (i, r) in rows.iter().enumerate() {
            if i == last {
                out.push_str(&sep);
                out.push('\n');
            }
            line(&mut out, [&r[0], &r[1], &r[2], &r[3]]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(seq: &str, truth: Pose2, pred: Pose2) -> SampleError {
        SampleError::new(seq, "0", truth, pred)
    }

    #[test]
    fn median_as_numpy() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[1.0, f64::NAN]), None);
    }

    #[test]
    fn orientation_wraps_around() {
        let a = Pose2::new(0.0, 0.0, 359f64.to_radians());
        let b = Pose2::new(0.0, 0.0, 1f64.to_radians());
        let e = s("a", a, b);
        assert!(
            (e.orientation_deg - 2.0).abs() < 1e-9,
            "{}",
            e.orientation_deg
        );
        let c = Pose2::new(0.0, 0.0, 179f64.to_radians());
        let d = Pose2::new(0.0, 0.0, -179f64.to_radians());
        assert!((s("a", c, d).orientation_deg - 2.0).abs() < 1e-9);
        let f = Pose2::new(0.0, 0.0, 0.0);
        let g = Pose2::new(0.0, 0.0, std::f64::consts::PI);
        assert!((s("a", f, g).orientation_deg - 180.0).abs() < 1e-9);
    }

    #[test]
    fn per_sequence_and_average_on_handcrafted_predictions() {
        let gt = Pose2::new(1.0, 2.0, 0.0);
        let deg = |d: f64| d.to_radians();
        let samples = vec![
            // seq-03: position errors 0, 1, 3 (median 1, mean 4/3); orientation 0, 10, 90.
            s("seq-03", gt, Pose2::new(1.0, 2.0, 0.0)),
            s("seq-03", gt, Pose2::new(2.0, 2.0, deg(10.0))),
            s("seq-03", gt, Pose2::new(1.0, 5.0, deg(-90.0))),
            // seq-06: position errors 5 (3-4-5) and 1 (median 3, mean 3); orientation 2 (359 vs 1) and 4.
            s(
                "seq-06",
                Pose2::new(0.0, 0.0, deg(359.0)),
                Pose2::new(3.0, 4.0, deg(1.0)),
            ),
            s(
                "seq-06",
                Pose2::new(0.0, 0.0, deg(2.0)),
                Pose2::new(0.0, -1.0, deg(-2.0)),
            ),
        ];
        let r = EvalReport::from_samples(&samples).unwrap();
        assert_eq!(r.sequences.len(), 2);
        assert_eq!(r.samples, 5);
        let a = &r.sequences[0];
        assert_eq!((a.sequence.as_str(), a.samples), ("seq-03", 3));
        assert!((a.stats.median_position_m - 1.0).abs() < 1e-9);
        assert!((a.stats.mean_position_m - 4.0 / 3.0).abs() < 1e-9);
        assert!((a.stats.median_orientation_deg - 10.0).abs() < 1e-9);
        assert!((a.stats.mean_orientation_deg - 100.0 / 3.0).abs() < 1e-9);
        let b = &r.sequences[1];
        assert!((b.stats.median_position_m - 3.0).abs() < 1e-9);
        assert!((b.stats.mean_position_m - 3.0).abs() < 1e-9);
        assert!((b.stats.median_orientation_deg - 3.0).abs() < 1e-9);
        assert!((b.stats.mean_orientation_deg - 3.0).abs() < 1e-9);
        // Average of the per-sequence figures, not of the pooled samples.
        assert!((r.average.median_position_m - 2.0).abs() < 1e-9);
        assert!((r.average.mean_orientation_deg - (100.0 / 3.0 + 3.0) / 2.0).abs() < 1e-9);
        assert!((r.pooled.median_position_m - 1.0).abs() < 1e-9);
        let table = r.table();
        assert!(table.contains("seq-03"), "{table}");
        assert!(table.contains("1.00 m, 10.00°"), "{table}");
        assert!(table.contains("3.00 m, 3.00°"), "{table}");
        assert!(
            table.lines().last().unwrap().starts_with("average"),
            "{table}"
        );
        // JSON round trip.
        let json = serde_json::to_string(&r).unwrap();
        let back: EvalReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back.table(), r.table());
        assert!((back.average.mean_orientation_deg - r.average.mean_orientation_deg).abs() < 1e-9);
        assert!(json.contains("\"median_position_m\""));
    }

    #[test]
    fn empty_or_nan_is_an_error() {
        assert!(EvalReport::from_samples(&[]).is_err());
        let gt = Pose2::new(0.0, 0.0, 0.0);
        let bad = s("a", gt, Pose2::new(f64::NAN, 0.0, 0.0));
        assert!(EvalReport::from_samples(&[bad]).is_err());
    }
}
