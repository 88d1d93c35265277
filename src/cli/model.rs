//! `fusionloc model ...`: create, inspect, import into and time model files.

use anyhow::{bail, Context};
use candle_core::Device;
use clap::{Args, Subcommand};
use fusionloc::model::fast::ConvEngine;
use fusionloc::model::preprocess::PreparedSample;
use fusionloc::model::synthetic_sample;
use fusionloc::model::{
    build_model, count_macs, import_torchvision, parameter_count, read_config, save_model,
    Predictor, Variant,
};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Args)]
pub struct ModelArgs {
    #[command(subcommand)]
    pub command: ModelCommand,
}

#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Create a freshly initialised (seeded) model file.
    Init(InitArgs),
    /// Print a model file's config, parameter count and FLOPs per sample.
    Summary {
        model: PathBuf,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Load a torchvision ResNet state_dict (safetensors) into the image backbone.
    ImportBackbone {
        /// torchvision `resnet18`/`resnet34` state_dict saved with safetensors.
        #[arg(long)]
        torchvision: PathBuf,
        /// Model file to update in place (atomic rewrite).
        #[arg(long)]
        into: PathBuf,
    },
    /// Time eval-mode inference (ms per sample) on synthetic inputs.
    Bench(BenchArgs),
}

#[derive(Debug, Args)]
pub struct InitArgs {
    /// atloc | pointloc | concat | fusionloc
    #[arg(long, default_value = "fusionloc")]
    pub variant: Variant,
    #[command(flatten)]
    pub arch: super::arch::ArchArgs,
    /// Seed of the weight initialisation (same seed, same file contents).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Site this model serves (stored in the file's config).
    #[arg(long)]
    pub site_id: Option<String>,
    /// Model file to write.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    pub model: PathBuf,
    /// Comma-separated batch sizes.
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    pub batch: Vec<usize>,
    /// Timed iterations per batch size (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Run on CUDA device 0 (needs the `cuda` feature).
    #[arg(long)]
    pub cuda: bool,
    /// Backbone precision on the CPU: fp32 | bf16 (AMX; else fp32 with a warning).
    #[arg(long, default_value = "fp32")]
    pub precision: fusionloc::model::fast::Precision,
}

pub fn device(cuda: bool) -> anyhow::Result<Device> {
    super::parse_device(if cuda { "cuda:0" } else { "cpu" })
}

pub fn run(args: ModelArgs) -> anyhow::Result<()> {
    match args.command {
        ModelCommand::Init(a) => init(a),
        ModelCommand::Summary { model, json } => summary(&model, json),
        ModelCommand::ImportBackbone { torchvision, into } => {
            let model =
                std::fs::read(&into).with_context(|| format!("reading {}", into.display()))?;
            let tv = std::fs::read(&torchvision)
                .with_context(|| format!("reading {}", torchvision.display()))?;
            let (bytes, report) = import_torchvision(&model, &tv)?;
            fusionloc::model::write_atomic(&into, &bytes)?;
            outln!(
                "imported {} tensors into {} (skipped {}: fc.* and num_batches_tracked)",
                report.imported,
                into.display(),
                report.skipped.len()
            );
            Ok(())
        }
        ModelCommand::Bench(a) => bench(a),
    }
}

fn init(a: InitArgs) -> anyhow::Result<()> {
    let mut cfg = a.arch.config(a.variant);
    cfg.site_id = a.site_id;
    cfg.validate()?;
    let (varmap, _net, _loss) = build_model(&cfg, a.seed, &Device::Cpu)?;
    save_model(&a.out, &varmap, &cfg)?;
    outln!(
        "wrote {} ({}, {}, {} parameters)",
        a.out.display(),
        cfg.variant,
        if cfg.inputs().image {
            format!("{:?}", cfg.backbone).to_lowercase()
        } else {
            "no image branch".into()
        },
        parameter_count(&cfg)?
    );
    Ok(())
}

fn summary(path: &PathBuf, json: bool) -> anyhow::Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    // Full check of every tensor, not just the header.
    let p = Predictor::from_bytes(&bytes, &Device::Cpu)?;
    let cfg = p.config();
    debug_assert_eq!(&read_config(&bytes)?, cfg);
    let params = parameter_count(cfg)?;
    let macs = count_macs(cfg);
    if json {
        let v = serde_json::json!({
            "config": cfg,
            "parameters": params,
            "macs_per_sample": macs,
            "gflops_per_sample": 2.0 * macs.total() as f64 / 1e9,
            "file_bytes": bytes.len(),
        });
        outln!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    outln!(
        "model file   {} ({:.1} MB)",
        path.display(),
        bytes.len() as f64 / 1e6
    );
    outln!("variant      {}", cfg.variant);
    if cfg.inputs().image {
        outln!(
            "image        {:?} backbone, {}x{} input, d_img = {}",
            cfg.backbone,
            cfg.preprocess.image_size,
            cfg.preprocess.image_size,
            cfg.d_img
        );
    }
    if cfg.inputs().scan {
        let sa: Vec<String> = cfg
            .sa
            .iter()
            .map(|s| format!("{}/{}/{}/{:?}", s.npoint, s.radius, s.nsample, s.mlp))
            .collect();
        outln!(
            "scan         {} points, SA {}, attention {}, group-all {:?} -> d_scan = {}",
            cfg.preprocess.num_points,
            sa.join(" "),
            match cfg.scan_attention {
                fusionloc::model::ScanAttention::Point => "point (one weight per point)",
                fusionloc::model::ScanAttention::Channel => "channel (per-channel gate)",
            },
            cfg.group_all,
            cfg.d_scan
        );
    }
    if cfg.variant == Variant::FusionLoc {
        outln!(
            "fusion       {} MHSA blocks, {} heads, norm {:?}",
            cfg.layers,
            cfg.heads,
            cfg.norm
        );
    }
    outln!(
        "heads        {:?} -> 2 (x2), dropout {}",
        cfg.head_hidden,
        cfg.effective_dropout()
    );
    outln!(
        "loss         L1 terms: {} over the coordinates",
        cfg.loss_reduction
    );
    outln!(
        "pose stats   mean {:?} std {:?}; site {}",
        cfg.pose_stats.mean,
        cfg.pose_stats.std,
        cfg.site_id.as_deref().unwrap_or("-")
    );
    if let Some(u) = &cfg.uncertainty {
        outln!(
            "uncertainty  aleatoric scale head {:?} -> 3 ({} loss), MC dropout {} x {} passes of the last layers",
            cfg.head_hidden, u.loss, u.dropout, u.samples
        );
        match &cfg.calibration {
            Some(c) => outln!(
                "calibration  {} samples of '{}' ({}): p50 {:.4} p80 {:.4} p90 {:.4} p95 {:.4}; σ scales {:.3} {:.3} {:.3}; ±2σ x {:.0} % y {:.0} % θ {:.0} %",
                c.samples,
                c.split,
                c.site,
                c.threshold(50.0),
                c.threshold(80.0),
                c.threshold(90.0),
                c.threshold(95.0),
                c.sigma_scale[0],
                c.sigma_scale[1],
                c.sigma_scale[2],
                100.0 * c.check.total_calibrated.within_2sigma[0],
                100.0 * c.check.total_calibrated.within_2sigma[1],
                100.0 * c.check.total_calibrated.within_2sigma[2]
            ),
            None => outln!("calibration  none (run `fusionloc eval` on the model)"),
        }
    }
    outln!("parameters   {params}");
    outln!(
        "FLOPs/sample {:.3} G (image {:.3}, scan {:.4}, fusion {:.4}, heads {:.5}; 2 x MACs)",
        2.0 * macs.total() as f64 / 1e9,
        2.0 * macs.image as f64 / 1e9,
        2.0 * macs.scan as f64 / 1e9,
        2.0 * macs.fusion as f64 / 1e9,
        2.0 * macs.heads as f64 / 1e9
    );
    if let Some(t) = &cfg.training {
        outln!("training     {}", serde_json::to_string(t)?);
    }
    Ok(())
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    if a.batch.is_empty() || a.batch.contains(&0) || a.iters == 0 {
        bail!("--batch sizes and --iters must be positive");
    }
    let dev = device(a.cuda)?;
    let p = Predictor::load(&a.model, &dev)?.with_precision(a.precision)?;
    let cfg = p.config().clone();
    let engine = match p.net().conv_engine() {
        Some(ConvEngine::Packed) => format!(
            "packed {} GEMM{}, fp32",
            fusionloc::model::fast::gemm::kernel_name(),
            if fusionloc::model::fast::winograd::enabled() {
                " (3x3 stride 1 as Winograd F(2x2, 3x3))"
            } else {
                ""
            }
        ),
        Some(ConvEngine::Candle) => "im2col + candle matmul, fp32".into(),
        Some(ConvEngine::Amx) => "AMX tiles, bf16 (fp32 sums)".into(),
        None if cfg.inputs().image => "candle conv2d".into(),
        None => "none (no image branch)".into(),
    };
    outln!(
        "{} ({}, {}x{}, {} points), device {:?}, {} threads, convs: {engine}",
        a.model.display(),
        cfg.variant,
        cfg.preprocess.image_size,
        cfg.preprocess.image_size,
        cfg.preprocess.num_points,
        dev,
        rayon::current_num_threads()
    );
    let mut results = Vec::new();
    for &b in &a.batch {
        let batch: Vec<PreparedSample> = (0..b).map(|k| synthetic_sample(&cfg, k)).collect();
        let together = p.predict(&batch)?; // warm-up
                                           // The server batches requests: a batch must answer like single calls.
        let mut dev_max = 0f64;
        for (i, s) in batch.iter().enumerate().take(2) {
            let one = p.predict(std::slice::from_ref(s))?;
            let (a, b) = (&together[i], &one[0]);
            dev_max = dev_max
                .max((a.x - b.x).abs())
                .max((a.y - b.y).abs())
                .max(fusionloc::sensor::angle_diff(a.theta, b.theta).abs());
        }
        let uncertain = p.has_uncertainty();
        if uncertain {
            p.predict_with_uncertainty(&batch)?; // warm-up
        }
        // Pose-only and pose + uncertainty passes alternate, so both see the
        // same machine load.
        let mut times = Vec::with_capacity(a.iters);
        let mut times_u = Vec::with_capacity(a.iters);
        for _ in 0..a.iters {
            let t = Instant::now();
            p.predict(&batch)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            if uncertain {
                let t = Instant::now();
                p.predict_with_uncertainty(&batch)?;
                times_u.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        let per = median / b as f64;
        outln!(
            "batch {b:>3}: {per:8.2} ms/sample  ({median:.1} ms/batch median of {}, min {:.1}, max {:.1}; \
             batch vs single max deviation {dev_max:.1e})",
            a.iters,
            times[0],
            times[times.len() - 1]
        );
        let mut row = serde_json::json!({
            "batch": b, "ms_per_sample": per, "ms_per_batch": median, "batch_vs_single_max_dev": dev_max
        });
        if uncertain {
            times_u.sort_by(f64::total_cmp);
            let median_u = times_u[times_u.len() / 2];
            // Min over runs is the least noisy estimate on a shared machine.
            let overhead = 100.0 * (median_u / median - 1.0);
            let overhead_min = 100.0 * (times_u[0] / times[0] - 1.0);
            outln!(
                "           with uncertainty {:8.2} ms/sample ({median_u:.1} ms/batch median, min {:.1}): \
                 {overhead:+.1} % (median), {overhead_min:+.1} % (min) over the pose-only forward",
                median_u / b as f64,
                times_u[0]
            );
            row["uncertainty_ms_per_batch"] = serde_json::json!(median_u);
            row["uncertainty_overhead_pct"] = serde_json::json!(overhead);
            row["uncertainty_overhead_pct_min"] = serde_json::json!(overhead_min);
        }
        results.push(row);
    }
    outln!("{}", serde_json::json!({ "bench": results }));
    Ok(())
}
