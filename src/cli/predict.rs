//! `fusionloc predict`: one pose from an image and a scan file.

use anyhow::{bail, Context};
use clap::Args;
use fusionloc::model::Predictor;
use fusionloc::sensor::{decode_image, ImageLimits, LaserScan};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct PredictArgs {
    /// Model file (safetensors with FusionLoc metadata).
    #[arg(long)]
    pub model: PathBuf,
    /// Camera frame, JPEG or PNG (needed unless the model is pointloc).
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// Laser scan file, CSV or binary (needed unless the model is atloc).
    #[arg(long)]
    pub scan: Option<PathBuf>,
    /// Run on CUDA device 0 (needs the `cuda` feature).
    #[arg(long)]
    pub cuda: bool,
    /// Backbone precision on the CPU: fp32 | bf16 (AMX; else fp32 with a warning).
    #[arg(long, default_value = "fp32")]
    pub precision: fusionloc::model::fast::Precision,
}

pub fn run(a: PredictArgs) -> anyhow::Result<()> {
    let dev = super::model::device(a.cuda)?;
    let p = Predictor::load(&a.model, &dev)
        .and_then(|p| p.with_precision(a.precision))
        .with_context(|| format!("loading {}", a.model.display()))?;
    let cfg = p.config();
    let inputs = cfg.inputs();
    let image = match (&a.image, inputs.image) {
        (Some(path), true) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            Some(
                decode_image(&bytes, None, &ImageLimits::default())
                    .with_context(|| format!("decoding {}", path.display()))?,
            )
        }
        (None, true) => bail!("this {} model needs --image", cfg.variant),
        (_, false) => None,
    };
    let scan = match (&a.scan, inputs.scan) {
        (Some(path), true) => Some(
            LaserScan::read_file(path).with_context(|| format!("reading {}", path.display()))?,
        ),
        (None, true) => bail!("this {} model needs --scan", cfg.variant),
        (_, false) => None,
    };
    let sample = inputs.prepare(image.as_ref(), scan.as_ref())?;
    let pose = p.predict(&[sample])?;
    let pose = pose.first().context("no prediction")?;
    outln!(
        "{}",
        serde_json::json!({ "x": pose.x, "y": pose.y, "theta": pose.theta })
    );
    Ok(())
}
