//! `fusionloc eval`: a model's errors on a dataset split, in the paper's table form.

use anyhow::Context;
use clap::Args;
use fusionloc::data::Dataset;
use fusionloc::model::Predictor;
use fusionloc::train::log::{metrics_csv_path, read_records};
use fusionloc::train::metrics::{EvalReport, SampleError};
use fusionloc::train::{evaluate_split, plots};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset folder.
    #[arg(long)]
    pub data: PathBuf,
    /// Model file.
    #[arg(long)]
    pub model: PathBuf,
    /// Split to evaluate: train | eval.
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
    let device = super::parse_device(&a.device)?;
    let predictor = Predictor::load(&a.model, &device)
        .with_context(|| format!("loading model {}", a.model.display()))?;
    let dataset =
        Dataset::open(&a.data).with_context(|| format!("opening dataset {}", a.data.display()))?;
    let cfg = predictor.config();
    if let Some(site) = &cfg.site_id {
        if site != &dataset.meta.name {
            tracing::warn!(model_site = %site, dataset_site = %dataset.meta.name, "model was trained on another site");
        }
    }
    let errors = evaluate_split(&predictor, &dataset, &a.split, a.batch)?;
    let report = EvalReport::from_samples(&errors)?;
    let json = serde_json::json!({
        "model": a.model.display().to_string(),
        "data": a.data.display().to_string(),
        "split": a.split,
        "variant": cfg.variant,
        "norm": cfg.norm,
        "site_id": cfg.site_id,
        "report": report,
    });
    if let Some(p) = &a.json_out {
        std::fs::write(p, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        outln!(
            "{} ({}{}) on {} split '{}':\n",
            a.model.display(),
            cfg.variant,
            if cfg.variant == fusionloc::model::Variant::FusionLoc {
                format!("-{:?}", cfg.norm).to_lowercase()
            } else {
                String::new()
            },
            dataset.meta.name,
            a.split
        );
        out!("{}", report.table());
    }
    if let Some(dir) = &a.plots {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let name = a
            .model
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
        let csv = metrics_csv_path(&a.model);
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
