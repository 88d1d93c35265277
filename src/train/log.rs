//! The training metrics CSV written beside the model (`<model>.metrics.csv`).
//!
//! One row per epoch, appended as training goes:
//! ```text
//! epoch,loss,loss_position,loss_orientation,beta,gamma,lr,samples_per_s,eval_median_position_m,eval_mean_position_m,eval_median_orientation_deg,eval_mean_orientation_deg
//! ```
//! `loss*` are means over the epoch's batches of the training loss (the paper's
//! loss with learnable beta/gamma; the two parts are the L1 terms before
//! weighting). The four `eval_*` columns (averages over the eval sequences, as
//! in [`super::metrics::EvalReport::average`]) are empty on epochs without an
//! evaluation.

use super::metrics::ErrorStats;
use super::TrainError;
use std::io::Write;
use std::path::{Path, PathBuf};

pub const CSV_HEADER: &str = "epoch,loss,loss_position,loss_orientation,beta,gamma,lr,samples_per_s,eval_median_position_m,eval_mean_position_m,eval_median_orientation_deg,eval_mean_orientation_deg";

/// One epoch's row.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochRecord {
    /// 1-based epoch number.
    pub epoch: usize,
    pub loss: f64,
    pub loss_position: f64,
    pub loss_orientation: f64,
    pub beta: f64,
    pub gamma: f64,
    pub lr: f64,
    pub samples_per_s: f64,
    pub eval: Option<ErrorStats>,
}

/// `<model>.metrics.csv` for a model path (the full file name gets the suffix).
pub fn metrics_csv_path(model: &Path) -> PathBuf {
    suffixed(model, ".metrics.csv")
}

/// `<model>.ckpt.safetensors` for a model path.
pub fn checkpoint_path(model: &Path) -> PathBuf {
    suffixed(model, ".ckpt.safetensors")
}

fn suffixed(model: &Path, suffix: &str) -> PathBuf {
    let name = model
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into());
    model.with_file_name(format!("{name}{suffix}"))
}

impl EpochRecord {
    pub fn to_csv_line(&self) -> String {
        let e = |f: fn(&ErrorStats) -> f64| {
            self.eval
                .as_ref()
                .map(|s| format!("{}", f(s)))
                .unwrap_or_default()
        };
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            self.epoch,
            self.loss,
            self.loss_position,
            self.loss_orientation,
            self.beta,
            self.gamma,
            self.lr,
            self.samples_per_s,
            e(|s| s.median_position_m),
            e(|s| s.mean_position_m),
            e(|s| s.median_orientation_deg),
            e(|s| s.mean_orientation_deg),
        )
    }

    pub fn parse_csv_line(line: &str) -> Result<Self, String> {
        let f: Vec<&str> = line.trim_end().split(',').collect();
        if f.len() != 12 {
            return Err(format!("expected 12 fields, found {}", f.len()));
        }
        let num = |i: usize| -> Result<f64, String> {
            f[i].trim()
                .parse::<f64>()
                .map_err(|e| format!("field {} ({:?}): {e}", i + 1, f[i]))
        };
        let epoch = f[0]
            .trim()
            .parse::<usize>()
            .map_err(|e| format!("epoch {:?}: {e}", f[0]))?;
        let eval = if f[8..].iter().all(|s| s.trim().is_empty()) {
            None
        } else {
            Some(ErrorStats {
                median_position_m: num(8)?,
                mean_position_m: num(9)?,
                median_orientation_deg: num(10)?,
                mean_orientation_deg: num(11)?,
            })
        };
        Ok(Self {
            epoch,
            loss: num(1)?,
            loss_position: num(2)?,
            loss_orientation: num(3)?,
            beta: num(4)?,
            gamma: num(5)?,
            lr: num(6)?,
            samples_per_s: num(7)?,
            eval,
        })
    }
}

/// Appends a row, writing the header first when the file is new or empty.
pub fn append_record(path: &Path, rec: &EpochRecord) -> Result<(), TrainError> {
    let new = std::fs::metadata(path)
        .map(|m| m.len() == 0)
        .unwrap_or(true);
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))?;
    let mut text = String::new();
    if new {
        text.push_str(CSV_HEADER);
        text.push('\n');
    }
    text.push_str(&rec.to_csv_line());
    text.push('\n');
    f.write_all(text.as_bytes())
        .and_then(|_| f.flush())
        .map_err(|e| TrainError::io(path, e))
}

/// Reads every row of a metrics CSV.
pub fn read_records(path: &Path) -> Result<Vec<EpochRecord>, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    let mut lines = text.lines();
    match lines.next() {
        Some(h) if h.trim_end() == CSV_HEADER => {}
        _ => return Err(TrainError::format(path, "missing or unexpected CSV header")),
    }
    lines
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            EpochRecord::parse_csv_line(l)
                .map_err(|e| TrainError::format(path, format!("line {}: {e}", i + 2)))
        })
        .collect()
}

/// Drops rows with `epoch > keep_through` (used on resume, so a row written
/// after the checkpoint a run resumes from is not duplicated).
pub fn truncate_after(path: &Path, keep_through: usize) -> Result<(), TrainError> {
    if !path.exists() {
        return Ok(());
    }
    let recs = read_records(path)?;
    let mut text = String::from(CSV_HEADER);
    text.push('\n');
    for r in recs.iter().filter(|r| r.epoch <= keep_through) {
        text.push_str(&r.to_csv_line());
        text.push('\n');
    }
    super::tensorfile::write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(epoch: usize, eval: bool) -> EpochRecord {
        EpochRecord {
            epoch,
            loss: 1.5 / epoch as f64,
            loss_position: 0.75,
            loss_orientation: 0.25,
            beta: -0.01 * epoch as f64,
            gamma: -3.0,
            lr: 1e-4,
            samples_per_s: 12.5,
            eval: eval.then_some(ErrorStats {
                median_position_m: 0.95,
                mean_position_m: 1.37,
                median_orientation_deg: 8.19,
                mean_orientation_deg: 34.7,
            }),
        }
    }

    #[test]
    fn paths_beside_the_model() {
        let p = Path::new("/tmp/x/m.safetensors");
        assert_eq!(
            metrics_csv_path(p),
            Path::new("/tmp/x/m.safetensors.metrics.csv")
        );
        assert_eq!(
            checkpoint_path(p),
            Path::new("/tmp/x/m.safetensors.ckpt.safetensors")
        );
    }

    #[test]
    fn append_read_truncate() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.metrics.csv");
        for e in 1..=4 {
            append_record(&p, &rec(e, e % 2 == 0)).unwrap();
        }
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(text.lines().count(), 5);
        assert_eq!(text.lines().next().unwrap(), CSV_HEADER);
        assert!(text.lines().nth(1).unwrap().ends_with(",,,,"));
        let back = read_records(&p).unwrap();
        assert_eq!(
            back,
            (1..=4).map(|e| rec(e, e % 2 == 0)).collect::<Vec<_>>()
        );
        truncate_after(&p, 2).unwrap();
        assert_eq!(read_records(&p).unwrap().len(), 2);
        append_record(&p, &rec(3, false)).unwrap();
        assert_eq!(read_records(&p).unwrap().last().unwrap().epoch, 3);
    }

    #[test]
    fn bad_rows_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.metrics.csv");
        std::fs::write(&p, format!("{CSV_HEADER}\n1,2,3\n")).unwrap();
        assert!(read_records(&p).is_err());
        std::fs::write(&p, "a,b\n").unwrap();
        assert!(read_records(&p).is_err());
    }
}
