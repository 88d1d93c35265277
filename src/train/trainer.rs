//! The training loop: the paper's recipe (Sec. IV-B) with resumable checkpoints.
//!
//! Per epoch: the loader's shuffled, augmented train batches; forward in
//! training mode (batch statistics, dropout per the paper's rule); the loss
//! with learnable beta/gamma on normalised positions and `(cos, sin)`
//! orientations; backprop; one [`Adam`] step (torch's L2 semantics) per batch.
//! After each epoch: a row in `<out>.metrics.csv`, an evaluation of the eval
//! split every `eval_every` epochs (and after the last) through
//! [`Predictor`] (the serving path), and a checkpoint
//! `<out>.ckpt.safetensors`. A stop request (Ctrl-C) is honoured after the
//! current batch: checkpoint (with the position inside the epoch) and model
//! are written, and `--resume` continues exactly.
//!
//! Reproducibility: weights are initialised from the seed
//! ([`crate::model::init_varmap`]); each epoch's shuffling/augmentation seed
//! is drawn from a ChaCha8 stream seeded by the seed, whose position is
//! checkpointed. On the CPU the same seed gives the same weights, except
//! for variants with dropout (candle's CPU dropout mask is not seedable).

use super::checkpoint::{
    load_checkpoint, rng_from_seed, save_checkpoint, CheckpointMeta, RngState,
    CHECKPOINT_FORMAT_VERSION,
};
use super::log::{append_record, checkpoint_path, metrics_csv_path, truncate_after, EpochRecord};
use super::metrics::{EvalReport, SampleError};
use super::optim::{Adam, AdamConfig};
use super::TrainError;
use crate::data::{read_sample, ColorJitter, Dataset, Loader, LoaderConfig, Sample};
use crate::model::preprocess::{Crop, PreparedSample};
use crate::model::varmap_tensors;
use crate::model::{
    build_model, fill_varmap, import_torchvision, load_model_bytes, model_to_bytes,
    named_trainable_vars, save_model, ModelConfig, PoseLoss, PoseNet, PoseStats, Predictor,
};
use crate::sensor::Pose2;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{RngCore, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// The optimisation settings of a run (stored in checkpoints; `--resume`
/// requires the same values except `epochs`, `eval_every`, `max_batches`,
/// `workers` and `cache_mb`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Last epoch to train (1-based, inclusive).
    pub epochs: usize,
    pub batch: usize,
    pub adam: AdamConfig,
    pub seed: u64,
    /// Evaluate every K epochs (0: only after the last epoch).
    pub eval_every: usize,
    pub eval_split: String,
    /// Loader worker threads.
    pub workers: usize,
    /// Stop each epoch after this many batches (throughput measurements).
    #[serde(default)]
    pub max_batches: Option<usize>,
    /// The paper's colour jitter on training images (random crops are always on).
    #[serde(default = "yes")]
    pub jitter: bool,
    /// MiB of decoded training samples the loader keeps for later epochs
    /// ([`crate::data::LoaderConfig::cache_bytes`]; 0: decode every epoch).
    #[serde(default = "default_cache_mb")]
    pub cache_mb: usize,
}

fn yes() -> bool {
    true
}

/// [`crate::data::DEFAULT_CACHE_BYTES`] in MiB.
pub const DEFAULT_CACHE_MB: usize = crate::data::DEFAULT_CACHE_BYTES >> 20;

fn default_cache_mb() -> usize {
    DEFAULT_CACHE_MB
}

impl Default for TrainConfig {
    /// The paper's recipe: batch 256, Adam lr = wd = 1e-4, up to 1000 epochs.
    fn default() -> Self {
        Self {
            epochs: 1000,
            batch: 256,
            adam: AdamConfig::default(),
            seed: 0,
            eval_every: 100,
            eval_split: "eval".into(),
            workers: 2,
            max_batches: None,
            jitter: true,
            cache_mb: DEFAULT_CACHE_MB,
        }
    }
}

/// Everything `fusionloc train` needs.
#[derive(Debug, Clone)]
pub struct TrainRun {
    pub data: PathBuf,
    /// The model file to write; the CSV and checkpoint go beside it.
    pub out: PathBuf,
    /// The architecture; `pose_stats`, `site_id` and `training` are filled in.
    pub model: ModelConfig,
    pub train: TrainConfig,
    pub pretrained_backbone: Option<PathBuf>,
    pub resume: Option<PathBuf>,
    pub device: Device,
    pub progress: bool,
    /// The command line, recorded in the training summary.
    pub command: String,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// Epochs fully completed.
    pub epochs_done: usize,
    /// True when a stop request ended the run early.
    pub stopped: bool,
    pub model_path: PathBuf,
    pub checkpoint_path: PathBuf,
    pub csv_path: PathBuf,
    /// The last evaluation of the eval split, if one ran.
    pub final_eval: Option<EvalReport>,
    /// Mean training throughput of this invocation.
    pub samples_per_s: f64,
    /// Share of this invocation's training time spent waiting for the data
    /// loader's next batch (0 when decoding and augmentation on the worker
    /// threads always kept ahead of the steps).
    pub loader_wait_fraction: f64,
    /// Wall time of each training step of this invocation (forward,
    /// backward and optimizer update; loader waits excluded), seconds, in
    /// order. The first pays one-time costs (fresh memory, scratch buffers).
    pub step_seconds: Vec<f64>,
    pub train_samples: usize,
}

impl TrainOutcome {
    /// The median of [`Self::step_seconds`]: the steady-state step time.
    pub fn median_step_s(&self) -> Option<f64> {
        super::metrics::median(&self.step_seconds)
    }
}

/// Position normalisation from the train split: per-axis mean and population
/// standard deviation (AtLoc's `pose_stats`); a degenerate axis gets std 1.
pub fn pose_stats(poses: &[Pose2]) -> PoseStats {
    let n = poses.len().max(1) as f64;
    let mut mean = [0f64; 2];
    for p in poses {
        mean[0] += p.x / n;
        mean[1] += p.y / n;
    }
    let mut var = [0f64; 2];
    for p in poses {
        var[0] += (p.x - mean[0]).powi(2) / n;
        var[1] += (p.y - mean[1]).powi(2) / n;
    }
    let std = var.map(|v| {
        let s = v.sqrt();
        if s.is_finite() && s > 1e-6 {
            s as f32
        } else {
            1.0
        }
    });
    PoseStats {
        mean: mean.map(|m| m as f32),
        std,
    }
}

/// Reads, decodes and preprocesses one sample the way the server does (the
/// model config's [`crate::model::preprocess::InputSpec`], centre crop; see
/// [`crate::data::read_sample`]).
pub fn prepare_sample(cfg: &ModelConfig, s: &Sample) -> Result<PreparedSample, TrainError> {
    Ok(read_sample(s, &cfg.inputs(), Crop::Center)?)
}

/// Predicts every sample through `predictor` in batches of `batch`
/// (decoding in parallel) and returns the per-sample errors.
pub fn evaluate_samples(
    predictor: &Predictor,
    samples: &[Sample],
    batch: usize,
) -> Result<Vec<SampleError>, TrainError> {
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(batch.max(1)) {
        let prepared: Vec<PreparedSample> = chunk
            .par_iter()
            .map(|s| prepare_sample(predictor.config(), s))
            .collect::<Result<_, _>>()?;
        let preds = predictor.predict_with_uncertainty(&prepared)?;
        for (s, p) in chunk.iter().zip(preds) {
            let mut e = SampleError::new(&s.seq, &s.stamp_ns.to_string(), s.pose, p.pose);
            e.uncertainty = p.uncertainty;
            out.push(e);
        }
    }
    Ok(out)
}

/// Evaluates a split of an opened dataset.
pub fn evaluate_split(
    predictor: &Predictor,
    dataset: &Dataset,
    split: &str,
    batch: usize,
) -> Result<Vec<SampleError>, TrainError> {
    let samples = dataset.split(split)?;
    if samples.is_empty() {
        return Err(TrainError::Invalid(format!(
            "split '{split}' has no samples"
        )));
    }
    evaluate_samples(predictor, &samples, batch)
}

/// Mid-epoch position saved by a stop request.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PartialEpoch {
    pub batches: usize,
    pub samples: usize,
    pub loss_sum: f64,
    pub loss_position_sum: f64,
    pub loss_orientation_sum: f64,
    pub seconds: f64,
}

/// The trainer's view of the checkpoint's `train_config`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SavedTrainState {
    train: TrainConfig,
    #[serde(default)]
    partial: Option<PartialEpoch>,
    /// Seed of the epoch in progress (when `partial` is set).
    #[serde(default)]
    partial_epoch_seed: Option<u64>,
}

/// The model pieces being trained.
struct Model {
    varmap: VarMap,
    net: PoseNet,
    loss: PoseLoss,
    cfg: ModelConfig,
}

/// Targets of a batch: normalised positions `(B, 2)` and `(cos, sin)` `(B, 2)`.
fn targets(
    poses: &[Pose2],
    stats: &PoseStats,
    device: &Device,
) -> Result<(Tensor, Tensor), TrainError> {
    let b = poses.len();
    let mut p = Vec::with_capacity(2 * b);
    let mut q = Vec::with_capacity(2 * b);
    for pose in poses {
        p.push(((pose.x - stats.mean[0] as f64) / stats.std[0] as f64) as f32);
        p.push(((pose.y - stats.mean[1] as f64) / stats.std[1] as f64) as f32);
        q.push(pose.theta.cos() as f32);
        q.push(pose.theta.sin() as f32);
    }
    Ok((
        Tensor::from_vec(p, (b, 2), device)?,
        Tensor::from_vec(q, (b, 2), device)?,
    ))
}

/// One host batch, as the data loader produces it.
pub struct HostBatch {
    /// `B * 3 * S * S` floats, CHW per sample (empty when the variant has no image).
    pub images: Vec<f32>,
    /// `B * N * 2` floats (empty when the variant has no scan).
    pub points: Vec<f32>,
    pub poses: Vec<Pose2>,
}

fn batch_inputs(
    cfg: &ModelConfig,
    b: &HostBatch,
    device: &Device,
) -> Result<(Option<Tensor>, Option<Tensor>), TrainError> {
    let n = b.poses.len();
    let s = cfg.preprocess.image_size;
    let np = cfg.preprocess.num_points;
    let inputs = cfg.inputs();
    let images = if inputs.image {
        if b.images.len() != n * 3 * s * s {
            return Err(TrainError::Invalid(format!(
                "loader batch has {} image values, expected {n}*3*{s}*{s}",
                b.images.len()
            )));
        }
        Some(Tensor::from_slice(&b.images, (n, 3, s, s), device)?)
    } else {
        None
    };
    let points = if inputs.scan {
        if b.points.len() != n * np * 2 {
            return Err(TrainError::Invalid(format!(
                "loader batch has {} point values, expected {n}*{np}*2",
                b.points.len()
            )));
        }
        Some(Tensor::from_slice(&b.points, (n, np, 2), device)?)
    } else {
        None
    };
    Ok((images, points))
}

/// Seconds since the Unix epoch as `YYYY-MM-DDTHH:MM:SSZ`.
pub fn utc_timestamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

fn now_utc() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    utc_timestamp(secs)
}

/// Config comparison for resume, ignoring what the trainer itself fills in.
fn same_architecture(a: &ModelConfig, b: &ModelConfig) -> Result<(), String> {
    let strip = |c: &ModelConfig| {
        let mut c = c.clone();
        c.training = None;
        c.site_id = None;
        c.calibration = None;
        serde_json::to_value(c).unwrap_or_default()
    };
    let (va, vb) = (strip(a), strip(b));
    if let (Some(ma), Some(mb)) = (va.as_object(), vb.as_object()) {
        // Both ways: optional settings (the uncertainty head) are absent from
        // one side's JSON when off.
        for k in ma.keys().chain(mb.keys()) {
            let (x, y) = (ma.get(k), mb.get(k));
            if x != y {
                let show = |v: Option<&serde_json::Value>| {
                    v.map(|v| v.to_string()).unwrap_or_else(|| "none".into())
                };
                return Err(format!(
                    "model setting `{k}` differs: checkpoint {}, now {}",
                    show(y),
                    show(x)
                ));
            }
        }
    }
    Ok(())
}

fn same_training(saved: &TrainConfig, now: &TrainConfig) -> Result<(), String> {
    let norm = |t: &TrainConfig| TrainConfig {
        epochs: 0,
        eval_every: 0,
        max_batches: None,
        workers: 0,
        cache_mb: 0,
        ..t.clone()
    };
    if norm(saved) != norm(now) {
        return Err(format!(
            "training settings differ from the checkpoint's: checkpoint batch {} lr {} wd {} seed {} split {}, now batch {} lr {} wd {} seed {} split {}",
            saved.batch, saved.adam.lr, saved.adam.weight_decay, saved.seed, saved.eval_split,
            now.batch, now.adam.lr, now.adam.weight_decay, now.seed, now.eval_split
        ));
    }
    Ok(())
}

fn build(cfg: &ModelConfig, seed: u64, device: &Device) -> Result<Model, TrainError> {
    let (varmap, net, loss) = build_model(cfg, seed, device)?;
    Ok(Model {
        varmap,
        net,
        loss,
        cfg: cfg.clone(),
    })
}

fn rebuild_with(cfg: &ModelConfig, device: &Device, varmap: VarMap) -> Result<Model, TrainError> {
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let net = PoseNet::new(vb.clone(), cfg)?;
    let loss = PoseLoss::for_config(vb, cfg)?;
    Ok(Model {
        varmap,
        net,
        loss,
        cfg: cfg.clone(),
    })
}

/// A predictor on a detached copy of the current weights (eval mode).
fn predictor_of(m: &Model, device: &Device) -> Result<Predictor, TrainError> {
    let tensors = varmap_tensors(&m.varmap)
        .into_iter()
        .map(|(k, t)| Ok((k, t.detach().copy()?)))
        .collect::<Result<std::collections::HashMap<_, _>, candle_core::Error>>()?;
    Ok(Predictor::from_tensors(m.cfg.clone(), tensors, device)?)
}

/// [`train`] with a stop flag (what Ctrl-C sets), polled after every batch.
pub fn train_until(run: &TrainRun, stop: &AtomicBool) -> Result<TrainOutcome, TrainError> {
    train(run, &|_, _| stop.load(Ordering::SeqCst))
}

/// Keeps freed heap memory in the process for the rest of the run (glibc
/// only). Training allocates and frees the same multi-megabyte tensors every
/// step; with glibc's defaults each one above the (adaptive) mmap threshold
/// is a fresh `mmap` whose pages fault in zeroed, and the heap top is
/// trimmed back to the kernel between steps. A profile of the small PointLoc
/// config spent ~15 % of its time in page faults and page clearing.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // glibc caps the mmap threshold at 32 MiB on 64-bit.
        let settings = [
            (libc::M_MMAP_THRESHOLD, 32 << 20),
            (libc::M_TRIM_THRESHOLD, 1 << 30),
            (libc::M_TOP_PAD, 64 << 20),
        ];
        for (param, value) in settings {
            // SAFETY: mallopt only changes allocator tunables; it is safe to
            // call at any time from any thread.
            if unsafe { libc::mallopt(param, value) } != 1 {
                tracing::debug!(param, value, "mallopt refused a setting");
            }
        }
    }
}

/// Runs (or resumes) a training run. `should_stop(epoch, batches_done)` is
/// asked after every batch (`batches_done` counts the epoch's batches so
/// far); when it says yes the run saves a checkpoint and the model and returns.
pub fn train(
    run: &TrainRun,
    should_stop: &dyn Fn(usize, usize) -> bool,
) -> Result<TrainOutcome, TrainError> {
    let tc = &run.train;
    tc.adam.validate()?;
    keep_freed_memory();
    if tc.batch < 2 {
        return Err(TrainError::Invalid(
            "batch must be at least 2 (batch norm needs batch statistics)".into(),
        ));
    }
    if tc.epochs == 0 {
        return Err(TrainError::Invalid("epochs must be at least 1".into()));
    }
    let device = &run.device;
    let dataset = Dataset::open(&run.data)?;
    let train_samples = dataset.split("train")?;
    if train_samples.len() < 2 {
        return Err(TrainError::Invalid(format!(
            "the train split of {} has {} samples; at least 2 are needed",
            run.data.display(),
            train_samples.len()
        )));
    }
    let eval_samples = dataset.split(&tc.eval_split)?;
    let site_id = dataset.meta.name.clone();

    let mut cfg = run.model.clone();
    cfg.pose_stats = pose_stats(&train_samples.iter().map(|s| s.pose).collect::<Vec<_>>());
    cfg.site_id = Some(site_id.clone());
    cfg.training = None;
    cfg.calibration = None;
    cfg.validate()?;

    let csv = metrics_csv_path(&run.out);
    let ckpt_path = checkpoint_path(&run.out);
    if let Some(dir) = run.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
    }

    // Model, optimizer, RNG and position: fresh or from a checkpoint.
    let (model, mut opt, mut rng, start_epoch, mut global_step, mut partial, mut partial_seed) =
        if let Some(rp) = &run.resume {
            let ck = load_checkpoint(rp, device)?;
            let saved_cfg: ModelConfig = serde_json::from_value(ck.meta.model_config.clone())
                .map_err(|e| TrainError::format(rp, format!("checkpoint model config: {e}")))?;
            same_architecture(&cfg, &saved_cfg)
                .map_err(|e| TrainError::Invalid(format!("cannot resume {}: {e}", rp.display())))?;
            let saved: SavedTrainState = serde_json::from_value(ck.meta.train_config.clone())
                .map_err(|e| TrainError::format(rp, format!("checkpoint train config: {e}")))?;
            same_training(&saved.train, tc)
                .map_err(|e| TrainError::Invalid(format!("cannot resume {}: {e}", rp.display())))?;
            let mut varmap = crate::model::init_varmap(&saved_cfg, tc.seed, device)?;
            fill_varmap(&mut varmap, &ck.model)?;
            let m = rebuild_with(&saved_cfg, device, varmap)?;
            let mut opt = Adam::new(named_trainable_vars(&m.varmap), tc.adam)?;
            opt.load_state(&ck.meta.optim, &ck.optim)?;
            let rng = ck.meta.rng.restore()?;
            tracing::info!(
                checkpoint = %rp.display(),
                epoch = ck.meta.epoch,
                step = ck.meta.global_step,
                "resuming"
            );
            truncate_after(&csv, ck.meta.epoch)?;
            (
                m,
                opt,
                rng,
                ck.meta.epoch + 1,
                ck.meta.global_step,
                saved.partial,
                saved.partial_epoch_seed,
            )
        } else {
            let mut m = build(&cfg, tc.seed, device)?;
            if let Some(bb) = &run.pretrained_backbone {
                let tv = std::fs::read(bb).map_err(|e| TrainError::io(bb, e))?;
                let bytes = model_to_bytes(&m.varmap, &m.cfg)?;
                let (bytes, report) = import_torchvision(&bytes, &tv)?;
                let (_, tensors) = load_model_bytes(&bytes, device)?;
                fill_varmap(&mut m.varmap, &tensors)?;
                tracing::info!(
                    file = %bb.display(),
                    imported = report.imported,
                    skipped = report.skipped.len(),
                    "pretrained backbone imported"
                );
            }
            let opt = Adam::new(named_trainable_vars(&m.varmap), tc.adam)?;
            if csv.exists() {
                std::fs::remove_file(&csv).map_err(|e| TrainError::io(&csv, e))?;
            }
            (m, opt, rng_from_seed(tc.seed), 1, 0, None, None)
        };

    let loader = TrainLoader::new(&train_samples, &model.cfg, tc)?;
    let batches_per_epoch = loader
        .batches_per_epoch()
        .min(tc.max_batches.unwrap_or(usize::MAX));
    let mut final_eval = None;
    let mut stopped = false;
    let mut run_samples = 0usize;
    let mut run_seconds = 0f64;
    let mut run_wait = 0f64;
    let mut step_seconds = Vec::new();
    let mut epochs_done = start_epoch - 1;

    let save_ck = |model: &Model,
                   opt: &Adam,
                   epoch_done: usize,
                   step: u64,
                   rng: &RngState,
                   partial: Option<PartialEpoch>,
                   partial_seed: Option<u64>|
     -> Result<(), TrainError> {
        let meta = CheckpointMeta {
            format_version: CHECKPOINT_FORMAT_VERSION,
            epoch: epoch_done,
            global_step: step,
            rng: rng.clone(),
            model_config: serde_json::to_value(&model.cfg)
                .map_err(|e| TrainError::Invalid(e.to_string()))?,
            train_config: serde_json::to_value(SavedTrainState {
                train: tc.clone(),
                partial,
                partial_epoch_seed: partial_seed,
            })
            .map_err(|e| TrainError::Invalid(e.to_string()))?,
            optim: opt.state(),
        };
        let tensors: Vec<(String, Tensor)> = varmap_tensors(&model.varmap).into_iter().collect();
        save_checkpoint(&ckpt_path, &tensors, opt, &meta)
    };

    for epoch in start_epoch..=tc.epochs {
        // A mid-epoch checkpoint stores the epoch's seed and the RNG state
        // after drawing it, so a resumed run draws the same seeds afterwards.
        let epoch_seed = match partial_seed.take() {
            Some(s) => s,
            None => rng.next_u64(),
        };
        let resume_from = partial.take().unwrap_or_default();
        let skip = resume_from.batches;
        let mut acc = resume_from.clone();
        let pb = progress_bar(run.progress, batches_per_epoch as u64, epoch, tc.epochs);
        pb.set_position(skip as u64);
        let t0 = Instant::now();
        let mut epoch_samples = 0usize;
        let mut interrupted = false;
        let mut stop_after_epoch = false;
        // Time spent blocked on the loader, i.e. the steps the workers did not
        // keep ahead of (reported per epoch and per run).
        let mut wait = 0f64;
        let mut batches = loader
            .epoch(epoch_seed, skip, batches_per_epoch)?
            .enumerate();
        loop {
            let tw = Instant::now();
            let Some((bi, batch)) = batches.next() else {
                break;
            };
            wait += tw.elapsed().as_secs_f64();
            let t_step = Instant::now();
            let batch = batch?;
            let (images, points) = batch_inputs(&model.cfg, &batch, device)?;
            let (tp, tq) = targets(&batch.poses, &model.cfg.pose_stats, device)?;
            // Dropout masks come from a stream fixed by the epoch's seed and the
            // batch index, so runs are reproducible and a resumed run draws the
            // same masks as one trained straight through.
            let mut dropout_rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                epoch_seed ^ ((skip + bi) as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            let out = model.net.forward_train_with_rng(
                images.as_ref(),
                points.as_ref(),
                &mut dropout_rng,
            )?;
            let parts = model.loss.forward(&out, &tp, &tq)?;
            let total = parts.total.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            if !total.is_finite() {
                return Err(TrainError::Invalid(format!(
                    "loss is {total} at epoch {epoch} batch {}",
                    skip + bi + 1
                )));
            }
            opt.backward_step(&parts.total)?;
            let step_s = t_step.elapsed().as_secs_f64();
            step_seconds.push(step_s);
            tracing::debug!(step = global_step + 1, seconds = step_s, "step");
            global_step += 1;
            let n = batch.poses.len();
            acc.batches += 1;
            acc.samples += n;
            epoch_samples += n;
            acc.loss_sum += total;
            acc.loss_position_sum += parts.position.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            acc.loss_orientation_sum +=
                parts.orientation.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            let el = t0.elapsed().as_secs_f64();
            let sps = epoch_samples as f64 / el.max(1e-9);
            pb.set_message(format!(
                "loss {:.4} beta {:.3} gamma {:.3} {:.1} samples/s",
                acc.loss_sum / acc.batches as f64,
                model.loss.beta(),
                model.loss.gamma(),
                sps
            ));
            pb.inc(1);
            if should_stop(epoch, skip + bi + 1) {
                if skip + bi + 1 < batches_per_epoch {
                    interrupted = true;
                } else {
                    stop_after_epoch = true;
                }
                break;
            }
        }
        let secs = t0.elapsed().as_secs_f64();
        run_samples += epoch_samples;
        run_seconds += secs;
        run_wait += wait;
        acc.seconds += secs;
        pb.finish_and_clear();
        if interrupted {
            save_ck(
                &model,
                &opt,
                epoch - 1,
                global_step,
                &RngState::capture(&rng),
                Some(acc.clone()),
                Some(epoch_seed),
            )?;
            stopped = true;
            tracing::warn!(
                epoch,
                batches = acc.batches,
                checkpoint = %ckpt_path.display(),
                "stopped inside the epoch; resume with --resume"
            );
            break;
        }
        let evaluate = epoch == tc.epochs
            || (tc.eval_every > 0 && epoch % tc.eval_every == 0)
            || stop_after_epoch;
        let eval = if evaluate && !eval_samples.is_empty() {
            let p = predictor_of(&model, device)?;
            let errs = evaluate_samples(&p, &eval_samples, tc.batch)?;
            let rep = EvalReport::from_samples(&errs)?;
            tracing::info!(
                epoch,
                median_m = %format_args!("{:.3}", rep.average.median_position_m),
                mean_m = %format_args!("{:.3}", rep.average.mean_position_m),
                median_deg = %format_args!("{:.2}", rep.average.median_orientation_deg),
                mean_deg = %format_args!("{:.2}", rep.average.mean_orientation_deg),
                "eval"
            );
            Some(rep)
        } else {
            None
        };
        let nb = acc.batches.max(1) as f64;
        let rec = EpochRecord {
            epoch,
            loss: acc.loss_sum / nb,
            loss_position: acc.loss_position_sum / nb,
            loss_orientation: acc.loss_orientation_sum / nb,
            beta: model.loss.beta() as f64,
            gamma: model.loss.gamma() as f64,
            lr: opt.config().lr,
            samples_per_s: acc.samples as f64 / acc.seconds.max(1e-9),
            eval: eval.as_ref().map(|r| r.average),
        };
        append_record(&csv, &rec)?;
        tracing::info!(
            epoch,
            loss = %format_args!("{:.4}", rec.loss),
            beta = %format_args!("{:.3}", rec.beta),
            gamma = %format_args!("{:.3}", rec.gamma),
            samples_per_s = %format_args!("{:.1}", rec.samples_per_s),
            loader_wait_pct = %format_args!("{:.1}", 100.0 * wait / secs.max(1e-9)),
            "epoch done"
        );
        if eval.is_some() {
            final_eval = eval;
        }
        epochs_done = epoch;
        save_ck(
            &model,
            &opt,
            epoch,
            global_step,
            &RngState::capture(&rng),
            None,
            None,
        )?;
        if stop_after_epoch {
            stopped = epoch < tc.epochs;
            break;
        }
    }

    // A resumed run that had nothing left to train still reports its metrics.
    if final_eval.is_none() && !stopped && !eval_samples.is_empty() {
        let p = predictor_of(&model, device)?;
        final_eval = Some(EvalReport::from_samples(&evaluate_samples(
            &p,
            &eval_samples,
            tc.batch,
        )?)?);
    }

    // The model file: weights, site id and a training summary.
    let mut out_cfg = model.cfg.clone();
    out_cfg.site_id = Some(site_id);
    out_cfg.training = Some(serde_json::json!({
        "variant": out_cfg.variant,
        "norm": out_cfg.norm,
        "backbone": out_cfg.backbone,
        "epochs": epochs_done,
        "epochs_planned": tc.epochs,
        "stopped_early": stopped,
        "global_steps": global_step,
        // Full batches only (the loader drops the last partial one).
        "samples_seen": global_step * tc.batch as u64,
        "train_samples": train_samples.len(),
        "eval_samples": eval_samples.len(),
        "batch": tc.batch,
        "lr": tc.adam.lr,
        "weight_decay": tc.adam.weight_decay,
        "seed": tc.seed,
        "dataset": run.data.display().to_string(),
        "pretrained_backbone": run.pretrained_backbone.as_ref().map(|p| p.display().to_string()),
        "final_eval": final_eval.as_ref().map(|r| serde_json::json!({
            "split": tc.eval_split,
            "average": r.average,
            "sequences": r.sequences,
        })),
        "date": now_utc(),
        "command": run.command,
    }));
    save_model(&run.out, &model.varmap, &out_cfg)?;
    Ok(TrainOutcome {
        epochs_done,
        stopped,
        model_path: run.out.clone(),
        checkpoint_path: ckpt_path,
        csv_path: csv,
        final_eval,
        samples_per_s: run_samples as f64 / run_seconds.max(1e-9),
        loader_wait_fraction: run_wait / run_seconds.max(1e-9),
        step_seconds,
        train_samples: train_samples.len(),
    })
}

fn progress_bar(show: bool, len: u64, epoch: usize, epochs: usize) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(len);
    let style = indicatif::ProgressStyle::with_template(
        "epoch {prefix} [{bar:30}] {pos}/{len} {elapsed_precise} {msg}",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
    .progress_chars("=> ");
    pb.set_style(style);
    pb.set_prefix(format!("{epoch}/{epochs}"));
    pb
}

/// Adapter over [`Loader`]: shuffled, augmented, full train batches of an epoch.
struct TrainLoader {
    loader: Loader,
}

impl TrainLoader {
    fn new(samples: &[Sample], cfg: &ModelConfig, tc: &TrainConfig) -> Result<Self, TrainError> {
        let mut lc = LoaderConfig::train(tc.batch, tc.seed);
        lc.workers = tc.workers.max(1);
        lc.cache_bytes = tc.cache_mb.saturating_mul(1 << 20);
        if !tc.jitter {
            // Zero strengths: random crops without colour changes.
            lc.jitter = Some(ColorJitter {
                brightness: 0.0,
                contrast: 0.0,
                saturation: 0.0,
                hue: 0.0,
            });
        }
        let loader = Loader::new(samples.to_vec(), &cfg.inputs(), lc)?;
        if loader.num_batches() == 0 {
            return Err(TrainError::Invalid(format!(
                "the train split has {} samples, fewer than one batch of {}",
                samples.len(),
                tc.batch
            )));
        }
        Ok(Self { loader })
    }

    fn batches_per_epoch(&self) -> usize {
        self.loader.num_batches()
    }

    /// Batches `skip..take` of the epoch whose shuffle and augmentation are
    /// seeded by `epoch_seed` (skipped batches are still prepared, then dropped).
    fn epoch(
        &self,
        epoch_seed: u64,
        skip: usize,
        take: usize,
    ) -> Result<impl Iterator<Item = Result<HostBatch, TrainError>>, TrainError> {
        Ok(self
            .loader
            .epoch(epoch_seed)
            .take(take)
            .skip(skip)
            .map(|b| {
                let b = b?;
                Ok(HostBatch {
                    images: b.images,
                    points: b.points,
                    poses: b.poses,
                })
            }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_timestamps() {
        assert_eq!(utc_timestamp(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_timestamp(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_timestamp(1_797_205_000), "2026-12-13T23:36:40Z");
    }

    #[test]
    fn pose_stats_are_mean_and_population_std() {
        let poses = [Pose2::new(1.0, 5.0, 0.0), Pose2::new(3.0, 5.0, 1.0)];
        let s = pose_stats(&poses);
        assert_eq!(s.mean, [2.0, 5.0]);
        assert_eq!(s.std, [1.0, 1.0]); // x: population std 1; y: degenerate -> 1
        let s = pose_stats(&[Pose2::new(0.0, 0.0, 0.0), Pose2::new(4.0, -2.0, 0.0)]);
        assert_eq!(s.std, [2.0, 1.0]);
        assert_eq!(s.mean, [2.0, -1.0]);
    }

    #[test]
    fn targets_normalise_positions_and_encode_headings() {
        let stats = PoseStats {
            mean: [1.0, 2.0],
            std: [2.0, 4.0],
        };
        let (p, q) = targets(
            &[Pose2::new(3.0, 6.0, std::f64::consts::FRAC_PI_2)],
            &stats,
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(p.to_vec2::<f32>().unwrap(), vec![vec![1.0, 1.0]]);
        let q = q.to_vec2::<f32>().unwrap();
        assert!(q[0][0].abs() < 1e-6 && (q[0][1] - 1.0).abs() < 1e-6);
    }
}
