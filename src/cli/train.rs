//! `fusionloc train`: fit a model on a dataset with the paper's recipe.

use anyhow::Context;
use clap::Args;
use fusionloc::model::Variant;
use fusionloc::train::optim::AdamConfig;
use fusionloc::train::{train_until, TrainConfig, TrainRun};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Dataset folder (site.toml, splits.toml, sequences/).
    #[arg(long)]
    pub data: PathBuf,
    /// atloc | pointloc | concat | fusionloc
    #[arg(long)]
    pub variant: Variant,
    #[command(flatten)]
    pub arch: super::arch::ArchArgs,
    /// Last epoch to train (the paper trains up to 1000).
    #[arg(long, default_value_t = 1000)]
    pub epochs: usize,
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// L2 weight decay (torch.optim.Adam's weight_decay).
    #[arg(long, default_value_t = 1e-4)]
    pub weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Evaluate the eval split every K epochs (0: only after the last).
    #[arg(long, default_value_t = 100)]
    pub eval_every: usize,
    /// Split evaluated during training.
    #[arg(long, default_value = "eval")]
    pub eval_split: String,
    /// torchvision ResNet state_dict (safetensors) for the image backbone.
    #[arg(long)]
    pub pretrained_backbone: Option<PathBuf>,
    /// Continue from a checkpoint (`<out>.ckpt.safetensors`).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// cpu | cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Loader worker threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// MiB of decoded training images and scans kept in memory for later
    /// epochs (each file then decoded once per run while they fit; 0: decode
    /// every epoch).
    #[arg(long, default_value_t = fusionloc::train::DEFAULT_CACHE_MB)]
    pub cache_mb: usize,
    /// Stop every epoch after N batches (for throughput measurements).
    #[arg(long)]
    pub max_batches: Option<usize>,
    /// Turn off the colour jitter (random crops stay on).
    #[arg(long)]
    pub no_jitter: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// The model file to write; `<out>.metrics.csv` and `<out>.ckpt.safetensors` go beside it.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: TrainArgs) -> anyhow::Result<()> {
    let device = super::parse_device(&a.device)?;
    let mut model = a.arch.config(a.variant);
    if let Some(rp) = &a.resume {
        // Settings added after a checkpoint may have been written: when not
        // given, continue with the checkpoint's (an old checkpoint reads as
        // the old forms), so `--resume` with the same command line still works.
        if a.arch.scan_attention.is_none()
            || a.arch.loss_reduction.is_none()
            || a.arch.uncertainty_loss.is_none()
        {
            let saved = fusionloc::train::checkpoint::checkpoint_model_config(rp)?;
            if a.arch.scan_attention.is_none() {
                model.scan_attention = saved.scan_attention;
            }
            if a.arch.loss_reduction.is_none() {
                model.loss_reduction = saved.loss_reduction;
            }
            if a.arch.uncertainty_loss.is_none() {
                if let (Some(u), Some(s)) = (model.uncertainty.as_mut(), &saved.uncertainty) {
                    u.loss = s.loss;
                }
            }
        }
    }
    model.validate()?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond interrupt: exiting without saving");
                std::process::exit(130);
            }
            eprintln!(
                "\ninterrupt: finishing the current batch, then saving a checkpoint and the model"
            );
        })
        .context("installing the Ctrl-C handler")?;
    }
    let run = TrainRun {
        data: a.data,
        out: a.out,
        model,
        train: TrainConfig {
            epochs: a.epochs,
            batch: a.batch,
            adam: AdamConfig {
                lr: a.lr,
                weight_decay: a.weight_decay,
                ..AdamConfig::default()
            },
            seed: a.seed,
            eval_every: a.eval_every,
            eval_split: a.eval_split,
            workers: a.workers,
            max_batches: a.max_batches,
            jitter: !a.no_jitter,
            cache_mb: a.cache_mb,
        },
        pretrained_backbone: a.pretrained_backbone,
        resume: a.resume,
        device,
        progress: !a.quiet,
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    let out = train_until(&run, &stop)?;
    outln!(
        "{} after {} epochs: {} ({} train samples, {:.1} samples/s, {:.1} % of the time waiting for the loader)",
        if out.stopped { "stopped" } else { "trained" },
        out.epochs_done,
        out.model_path.display(),
        out.train_samples,
        out.samples_per_s,
        100.0 * out.loader_wait_fraction
    );
    if let (Some(median), Some(first)) = (out.median_step_s(), out.step_seconds.first()) {
        outln!(
            "steps: {}, median {:.3} s, first {:.3} s (forward, backward and update; loader waits excluded)",
            out.step_seconds.len(),
            median,
            first
        );
    }
    outln!("metrics: {}", out.csv_path.display());
    outln!("checkpoint: {}", out.checkpoint_path.display());
    if let Some(r) = &out.final_eval {
        outln!("\n{}", r.table());
    }
    Ok(())
}
