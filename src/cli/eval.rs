//! `fusionloc eval`: a model's errors on a dataset split, in the paper's table form.

use anyhow::Context;
use clap::Args;
use fusionloc::data::Dataset;
use fusionloc::model::with_calibration;
use fusionloc::model::Predictor;
use fusionloc::train::baselines::{evaluate_baseline, Baseline};
use fusionloc::train::log::{metrics_csv_path, read_records};
use fusionloc::train::metrics::{EvalReport, SampleError};
use fusionloc::train::uncertainty::UncertaintyReport;
use fusionloc::train::{evaluate_split, plots};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset folder.
    #[arg(long)]
    pub data: PathBuf,
    /// Model file. May be left out with `--baselines` (baselines only).
    #[arg(long, required_unless_present = "baselines")]
    pub model: Option<PathBuf>,
    /// Split to evaluate: eval (= same-day) | same-day | next-day | anywhere
    /// | train. next-day and anywhere exist in datasets made with
    /// `sim generate --days 2+` (and `--anywhere N`).
    #[arg(long, default_value = "eval")]
    pub split: String,
    /// Write error maps per sequence (and the training curves when
    /// `<model>.metrics.csv` exists) into this folder.
    #[arg(long)]
    pub plots: Option<PathBuf>,
    /// Print the report as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to this file.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
    /// Inference batch size.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// cpu | cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// With the uncertainty head: do not store the calibration (score
    /// percentiles, σ scales, coverage) in the model file.
    #[arg(long)]
    pub no_calibrate: bool,
    /// Backbone precision on the CPU: fp32 | bf16 (AMX; else fp32 with a warning).
    #[arg(long, default_value = "fp32")]
    pub precision: fusionloc::model::fast::Precision,
    /// Also evaluate at fp32 and report how far this precision's poses are
    /// from the fp32 ones (max and 99th percentile over the split).
    #[arg(long)]
    pub compare_fp32: bool,
    /// Also evaluate the training-free baselines on the split (the mean
    /// training pose, the nearest training scan, the nearest training image;
    /// see docs/RESULTS.md): what a learned model adds over remembering
    /// the training split.
    #[arg(long)]
    pub baselines: bool,
}

/// The baselines' reports, as JSON (name → report) and as printed tables.
fn run_baselines(dataset: &Dataset, split: &str) -> anyhow::Result<(serde_json::Value, String)> {
    if split == "train" {
        anyhow::bail!("the baselines remember the train split; evaluate them on 'eval', 'next-day' or 'anywhere'");
    }
    let mut json = serde_json::Map::new();
    let mut text = String::new();
    for b in Baseline::ALL {
        let errors = evaluate_baseline(b, dataset, "train", split)
            .with_context(|| format!("baseline {b}"))?;
        let report = EvalReport::from_samples(&errors)?;
        text.push_str(&format!("\nbaseline {b}:\n{}", report.table()));
        json.insert(b.name().to_string(), serde_json::to_value(&report)?);
    }
    Ok((serde_json::Value::Object(json), text))
}

fn write_json(a: &EvalArgs, json: &serde_json::Value) -> anyhow::Result<()> {
    if let Some(p) = &a.json_out {
        std::fs::write(p, serde_json::to_string_pretty(json)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Max and 99th percentile (nearest rank) of `v`; `v` is not empty.
fn max_p99(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let i = ((0.99 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    (v[v.len() - 1], v[i])
}

/// Per-sample deviation of `errors` from `base` (the same samples, in
/// order): position in centimetres, heading in degrees.
fn deviation(errors: &[SampleError], base: &[SampleError]) -> serde_json::Value {
    let mut dp: Vec<f64> = Vec::with_capacity(errors.len());
    let mut dq: Vec<f64> = Vec::with_capacity(errors.len());
    for (a, b) in errors.iter().zip(base) {
        let (p, q) = (&a.predicted, &b.predicted);
        dp.push(p.position_error(q) * 100.0);
        dq.push(p.orientation_error_deg(q));
    }
    let (pmax, p99) = max_p99(&mut dp);
    let (qmax, q99) = max_p99(&mut dq);
    serde_json::json!({
        "samples": errors.len(),
        "position_cm_max": pmax, "position_cm_p99": p99,
        "heading_deg_max": qmax, "heading_deg_p99": q99,
    })
}

fn file_stem(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let dataset =
        Dataset::open(&a.data).with_context(|| format!("opening dataset {}", a.data.display()))?;
    let Some(model) = a.model.clone() else {
        // Baselines only (`--model` is required without `--baselines`).
        let (json, text) = run_baselines(&dataset, &a.split)?;
        let json = serde_json::json!({
            "data": a.data.display().to_string(),
            "split": a.split,
            "baselines": json,
        });
        write_json(&a, &json)?;
        if a.json {
            outln!("{}", serde_json::to_string_pretty(&json)?);
        } else {
            outln!("baselines on {} split '{}':", dataset.meta.name, a.split);
            out!("{text}");
        }
        return Ok(());
    };
    run_model(&a, &model, &dataset)
}

fn run_model(a: &EvalArgs, model: &std::path::Path, dataset: &Dataset) -> anyhow::Result<()> {
    let device = super::parse_device(&a.device)?;
    let predictor = Predictor::load(model, &device)
        .and_then(|p| p.with_precision(a.precision))
        .with_context(|| format!("loading model {}", model.display()))?;
    // A new calibration is of the latest score form; without one, score as
    // the stored calibration does (what a server answers with this file).
    let predictor = if a.no_calibrate {
        predictor
    } else {
        predictor.with_score_form(fusionloc::model::ScoreForm::LATEST)
    };
    // After the model loaded: a bad model file fails before any baseline runs.
    let baselines = if a.baselines {
        Some(run_baselines(dataset, &a.split)?)
    } else {
        None
    };
    let cfg = predictor.config();
    if let Some(site) = &cfg.site_id {
        if site != &dataset.meta.name {
            tracing::warn!(model_site = %site, dataset_site = %dataset.meta.name, "model was trained on another site");
        }
    }
    let errors = evaluate_split(&predictor, dataset, &a.split, a.batch)?;
    let report = EvalReport::from_samples(&errors)?;
    let uncertainty = if predictor.has_uncertainty() {
        Some(UncertaintyReport::from_samples(
            &errors,
            &cfg.pose_stats,
            &a.split,
            &dataset.meta.name,
            predictor.score_form(),
        )?)
    } else {
        None
    };
    let mut json = serde_json::json!({
        "model": model.display().to_string(),
        "data": a.data.display().to_string(),
        "split": a.split,
        "variant": cfg.variant,
        "norm": cfg.norm,
        "site_id": cfg.site_id,
        "precision": predictor.precision(),
        "report": report,
    });
    if let Some(u) = &uncertainty {
        json["uncertainty"] = serde_json::to_value(u)?;
    }
    if let Some((b, _)) = &baselines {
        json["baselines"] = b.clone();
    }
    let mut fp32_table = None;
    if a.compare_fp32 {
        let base = Predictor::load(model, &device)
            .with_context(|| format!("loading model {}", model.display()))?;
        let base_errors = evaluate_split(&base, dataset, &a.split, a.batch)?;
        let base_report = EvalReport::from_samples(&base_errors)?;
        json["vs_fp32"] = deviation(&errors, &base_errors);
        fp32_table = Some(base_report.table());
        json["fp32_report"] = serde_json::to_value(&base_report)?;
    }
    write_json(a, &json)?;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        outln!(
            "{} ({}{}) on {} split '{}':\n",
            model.display(),
            cfg.variant,
            if cfg.variant == fusionloc::model::Variant::FusionLoc {
                format!("-{:?}", cfg.norm).to_lowercase()
            } else {
                String::new()
            },
            dataset.meta.name,
            a.split
        );
        outln!("precision {}", predictor.precision());
        out!("{}", report.table());
        if let Some(u) = &uncertainty {
            outln!(
                "\nkeeping the most certain predictions (combined score, all samples pooled):\n"
            );
            out!("{}", u.table());
        }
        if let Some((_, text)) = &baselines {
            out!("{text}");
        }
        if let Some(t) = &fp32_table {
            outln!("\nprecision fp32");
            out!("{t}");
            let d = &json["vs_fp32"];
            outln!(
                "\n{} vs fp32 over {} samples: position max {:.4} cm, p99 {:.4} cm; heading max {:.4} deg, p99 {:.4} deg",
                predictor.precision(),
                d["samples"],
                d["position_cm_max"].as_f64().unwrap_or(f64::NAN),
                d["position_cm_p99"].as_f64().unwrap_or(f64::NAN),
                d["heading_deg_max"].as_f64().unwrap_or(f64::NAN),
                d["heading_deg_p99"].as_f64().unwrap_or(f64::NAN),
            );
        }
    }
    if let (Some(u), false) = (&uncertainty, a.no_calibrate) {
        if a.split == "train" {
            tracing::warn!(
                "calibrating on the train split: percentiles and σ scales will be optimistic"
            );
        }
        let bytes = std::fs::read(model).with_context(|| format!("reading {}", model.display()))?;
        let bytes = with_calibration(&bytes, Some(u.calibration.clone()))?;
        fusionloc::model::write_atomic(model, &bytes)?;
        eprintln!(
            "stored the calibration ({} samples of split '{}') in {}",
            u.calibration.samples,
            a.split,
            model.display()
        );
    }
    if let Some(dir) = &a.plots {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let name = model
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        for seq in &report.sequences {
            let of: Vec<SampleError> = errors
                .iter()
                .filter(|e| e.sequence == seq.sequence)
                .cloned()
                .collect();
            let path = dir.join(format!("errors-{}.png", file_stem(&seq.sequence)));
            let title = format!("{} {} {}", cfg.variant, dataset.meta.name, seq.sequence);
            plots::error_map(&of, &title, &path)?;
            eprintln!("wrote {}", path.display());
        }
        if let Some(u) = &uncertainty {
            let path = dir.join("sparsification.png");
            let title = format!("{} {} sparsification", cfg.variant, dataset.meta.name);
            plots::sparsification(u, &title, &path)?;
            eprintln!("wrote {}", path.display());
        }
        let csv = metrics_csv_path(model);
        if csv.exists() {
            let recs = read_records(&csv)?;
            if !recs.is_empty() {
                let path = dir.join("curves.png");
                plots::error_curves(&recs, &format!("{} {}", name, dataset.meta.name), &path)?;
                eprintln!("wrote {}", path.display());
            }
        }
    }
    Ok(())
}
