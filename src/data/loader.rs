//! The batch loader: decoding and augmentation on worker threads that run
//! ahead of the consumer (bounded prefetch over crossbeam channels).
//!
//! Training augmentation follows the paper (AtLoc's recipe): resize the short
//! side to S, a random S x S crop, colour jitter (brightness, contrast and
//! saturation 0.7, hue 0.5, torchvision `ColorJitter` semantics, random
//! order) on the 8-bit image, then ImageNet normalisation. Evaluation takes
//! the centre crop without jitter. Decoding and preparing is the model's one
//! path ([`read_sample`] over [`InputSpec`], as at serving time); the loader
//! only picks the crop and the jitter, applied to the 8-bit crop through
//! [`InputSpec::image_pixels_augmented`] (without jitter it prepares as the
//! server does, [`InputSpec::image_pixels`]). Inputs the model does not read are
//! neither read nor decoded.
//!
//! Reproducibility: the epoch's order is a ChaCha8 shuffle of
//! `(seed, epoch)`, and each sample's augmentation draws from its own
//! generator seeded by `(seed, epoch, sample index)`, so batches do not
//! depend on the number of workers or on thread timing.

use super::dataset::Sample;
use super::DataError;
use crate::model::preprocess::{Crop, InputSpec, PreparedSample};
use crate::sensor::{decode_image, ImageLimits, LaserScan, Pose2};
use crossbeam_channel::{bounded, unbounded, Receiver, Sender};
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;

/// Colour jitter strengths (torchvision `ColorJitter` arguments).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorJitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl ColorJitter {
    /// The paper's setting: 0.7, 0.7, 0.7 and hue 0.5.
    pub const PAPER: ColorJitter = ColorJitter {
        brightness: 0.7,
        contrast: 0.7,
        saturation: 0.7,
        hue: 0.5,
    };
}

/// How batches are formed.
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderConfig {
    pub batch_size: usize,
    /// Shuffle each epoch (training) or keep dataset order (evaluation).
    pub shuffle: bool,
    /// Random crop and colour jitter (training); `None` = centre crop only.
    pub jitter: Option<ColorJitter>,
    pub seed: u64,
    /// Decoding threads.
    pub workers: usize,
    /// Batches prepared ahead of the consumer.
    pub prefetch: usize,
    /// Drop the last incomplete batch.
    pub drop_last: bool,
    /// Bytes of decoded samples (8-bit images, parsed scans) kept in memory
    /// for later epochs, so each file is read and decoded once per run
    /// while they fit; samples beyond the budget are decoded every epoch.
    /// 0 keeps none. Batches are the same either way.
    pub cache_bytes: usize,
}

/// [`LoaderConfig::train`]'s decode cache: 2 GiB, about 7,000 of the
/// simulator's 420x240 frames with their scans.
pub const DEFAULT_CACHE_BYTES: usize = 2 << 30;

impl LoaderConfig {
    /// Training: shuffled, random crop + the paper's jitter, full batches only.
    pub fn train(batch_size: usize, seed: u64) -> Self {
        Self {
            batch_size,
            shuffle: true,
            jitter: Some(ColorJitter::PAPER),
            seed,
            workers: default_workers(),
            prefetch: 4,
            drop_last: true,
            cache_bytes: DEFAULT_CACHE_BYTES,
        }
    }

    /// Evaluation: dataset order, centre crop, no jitter, every sample.
    pub fn eval(batch_size: usize) -> Self {
        Self {
            batch_size,
            shuffle: false,
            jitter: None,
            seed: 0,
            workers: default_workers(),
            prefetch: 4,
            drop_last: false,
            cache_bytes: 0,
        }
    }
}

fn default_workers() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
        .clamp(1, 8)
}

/// One batch, laid out for the trainer to wrap in tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// `B * 3 * S * S` normalised floats, CHW per sample (empty when the
    /// model reads no image).
    pub images: Vec<f32>,
    /// `B * N * 2` robot-frame points, metres, `(x, y)` interleaved (empty
    /// when the model reads no scan).
    pub points: Vec<f32>,
    /// Ground-truth poses, map frame.
    pub poses: Vec<Pose2>,
    /// Sequence name and stamp (ns) of each sample.
    pub seqs: Vec<String>,
    pub stamps: Vec<i64>,
    /// Index of each sample in the loader's sample list.
    pub indices: Vec<usize>,
    /// S and N.
    pub image_size: usize,
    pub num_points: usize,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.poses.len()
    }
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }
}

/// Reads, decodes and prepares samples into batches.
#[derive(Debug, Clone)]
pub struct Loader {
    samples: Arc<Vec<Sample>>,
    inputs: Arc<InputSpec>,
    cfg: LoaderConfig,
    /// Shared by every epoch's workers (and by clones of this loader).
    cache: Arc<RawCache>,
}

impl Loader {
    /// Batches of `samples` prepared for a model reading `inputs` (a
    /// `ModelConfig::inputs()`).
    pub fn new(
        samples: Vec<Sample>,
        inputs: &InputSpec,
        cfg: LoaderConfig,
    ) -> Result<Self, DataError> {
        let pre = &inputs.preprocess;
        if cfg.batch_size == 0 {
            return Err(DataError::Loader("batch_size must be at least 1".into()));
        }
        if pre.image_size == 0 || pre.num_points == 0 {
            return Err(DataError::Loader(
                "image_size and num_points must be positive".into(),
            ));
        }
        Ok(Self {
            cache: Arc::new(RawCache::new(samples.len(), cfg.cache_bytes)),
            samples: Arc::new(samples),
            inputs: Arc::new(inputs.clone()),
            cfg,
        })
    }

    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    pub fn config(&self) -> &LoaderConfig {
        &self.cfg
    }

    /// Batches per epoch.
    pub fn num_batches(&self) -> usize {
        let n = self.samples.len();
        if self.cfg.drop_last {
            n / self.cfg.batch_size
        } else {
            n.div_ceil(self.cfg.batch_size)
        }
    }

    /// Sample order of an epoch.
    pub fn order(&self, epoch: u64) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.samples.len()).collect();
        if self.cfg.shuffle {
            let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(self.cfg.seed, 0x5eed, epoch));
            idx.shuffle(&mut rng);
        }
        idx
    }

    /// Prepares one sample as the epoch would.
    pub fn prepare(&self, index: usize, epoch: u64) -> Result<PreparedSample, DataError> {
        prepare_sample(
            &self.samples,
            &self.inputs,
            &self.cfg,
            &self.cache,
            index,
            epoch,
        )
    }

    /// Bytes of decoded samples held by the cache now.
    pub fn cached_bytes(&self) -> usize {
        self.cache.used.load(Ordering::Relaxed)
    }

    /// Starts the workers for `epoch` and returns the batches in order.
    /// Dropping the iterator stops the workers.
    pub fn epoch(&self, epoch: u64) -> EpochIter {
        let order = self.order(epoch);
        let bs = self.cfg.batch_size;
        let batches: Vec<Vec<usize>> = order
            .chunks(bs)
            .filter(|c| !self.cfg.drop_last || c.len() == bs)
            .map(|c| c.to_vec())
            .collect();
        let (work_tx, work_rx) = unbounded::<(usize, Vec<usize>)>();
        let (res_tx, res_rx) = bounded::<(usize, Result<Batch, DataError>)>(
            self.cfg.prefetch.max(1) + self.cfg.workers,
        );
        let mut handles = Vec::new();
        for _ in 0..self.cfg.workers.max(1) {
            let rx: Receiver<(usize, Vec<usize>)> = work_rx.clone();
            let tx: Sender<(usize, Result<Batch, DataError>)> = res_tx.clone();
            let samples = self.samples.clone();
            let inputs = self.inputs.clone();
            let cfg = self.cfg.clone();
            let cache = self.cache.clone();
            handles.push(std::thread::spawn(move || {
                while let Ok((bi, idx)) = rx.recv() {
                    let b = build_batch(&samples, &inputs, &cfg, &cache, &idx, epoch);
                    if tx.send((bi, b)).is_err() {
                        break;
                    }
                }
            }));
        }
        EpochIter {
            batches,
            next_dispatch: 0,
            next_yield: 0,
            prefetch: self.cfg.prefetch.max(1),
            work_tx: Some(work_tx),
            res_rx,
            pending: BTreeMap::new(),
            handles,
        }
    }
}

/// The batches of one epoch, in order, prepared ahead by worker threads.
pub struct EpochIter {
    batches: Vec<Vec<usize>>,
    next_dispatch: usize,
    next_yield: usize,
    prefetch: usize,
    work_tx: Option<Sender<(usize, Vec<usize>)>>,
    res_rx: Receiver<(usize, Result<Batch, DataError>)>,
    pending: BTreeMap<usize, Result<Batch, DataError>>,
    handles: Vec<JoinHandle<()>>,
}

impl EpochIter {
    pub fn num_batches(&self) -> usize {
        self.batches.len()
    }
}

impl Iterator for EpochIter {
    type Item = Result<Batch, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next_yield >= self.batches.len() {
            return None;
        }
        // Keep up to `prefetch` batches in flight ahead of the consumer.
        while self.next_dispatch < self.batches.len()
            && self.next_dispatch < self.next_yield + self.prefetch
        {
            let tx = self.work_tx.as_ref()?;
            let idx = std::mem::take(&mut self.batches[self.next_dispatch]);
            if tx.send((self.next_dispatch, idx)).is_err() {
                return Some(Err(DataError::Loader("worker threads stopped".into())));
            }
            self.next_dispatch += 1;
        }
        loop {
            if let Some(b) = self.pending.remove(&self.next_yield) {
                self.next_yield += 1;
                return Some(b);
            }
            match self.res_rx.recv() {
                Ok((i, b)) => {
                    self.pending.insert(i, b);
                }
                Err(_) => {
                    self.next_yield = self.batches.len();
                    return Some(Err(DataError::Loader("worker threads stopped".into())));
                }
            }
        }
    }
}

impl Drop for EpochIter {
    fn drop(&mut self) {
        self.work_tx = None;
        // Unblock workers waiting to send.
        while self.res_rx.try_recv().is_ok() {}
        for h in self.handles.drain(..) {
            // Workers exit when the work channel closes; drain results meanwhile.
            while !h.is_finished() {
                while self.res_rx.try_recv().is_ok() {}
                std::thread::yield_now();
            }
            let _ = h.join();
        }
    }
}

fn build_batch(
    samples: &[Sample],
    inputs: &InputSpec,
    cfg: &LoaderConfig,
    cache: &RawCache,
    idx: &[usize],
    epoch: u64,
) -> Result<Batch, DataError> {
    let pre = &inputs.preprocess;
    let s = pre.image_size;
    let mut b = Batch {
        images: Vec::with_capacity(if inputs.image {
            idx.len() * 3 * s * s
        } else {
            0
        }),
        points: Vec::with_capacity(if inputs.scan {
            idx.len() * pre.num_points * 2
        } else {
            0
        }),
        poses: Vec::with_capacity(idx.len()),
        seqs: Vec::with_capacity(idx.len()),
        stamps: Vec::with_capacity(idx.len()),
        indices: idx.to_vec(),
        image_size: s,
        num_points: pre.num_points,
    };
    for &i in idx {
        let prepared = prepare_sample(samples, inputs, cfg, cache, i, epoch)?;
        let smp = &samples[i];
        b.images.extend_from_slice(&prepared.image);
        b.points.extend_from_slice(&prepared.points);
        b.poses.push(smp.pose);
        b.seqs.push(smp.seq.clone());
        b.stamps.push(smp.stamp_ns);
    }
    Ok(b)
}

fn prepare_sample(
    samples: &[Sample],
    inputs: &InputSpec,
    cfg: &LoaderConfig,
    cache: &RawCache,
    index: usize,
    epoch: u64,
) -> Result<PreparedSample, DataError> {
    let smp = samples
        .get(index)
        .ok_or_else(|| DataError::Loader(format!("sample index {index} out of range")))?;
    let raw = cache.get_or_read(index, || read_raw_sample(smp, inputs.image, inputs.scan))?;
    match cfg.jitter {
        None => prepare_raw(smp, &raw, inputs, Crop::Center, None::<fn(&mut RgbImage)>),
        Some(j) => {
            let mut rng =
                ChaCha8Rng::seed_from_u64(mix_seed(cfg.seed ^ 0xa076_1d64, epoch, index as u64));
            let crop = Crop::At {
                fx: rng.random::<f32>(),
                fy: rng.random::<f32>(),
            };
            prepare_raw(
                smp,
                &raw,
                inputs,
                crop,
                Some(|img: &mut RgbImage| color_jitter(img, &j, &mut rng)),
            )
        }
    }
}

/// Decoded samples by index, filled as epochs read them, up to a byte
/// budget (first come, first kept; nothing is evicted).
#[derive(Debug)]
struct RawCache {
    slots: Vec<OnceLock<Arc<RawSample>>>,
    budget: usize,
    used: AtomicUsize,
}

impl RawCache {
    fn new(samples: usize, budget: usize) -> Self {
        Self {
            slots: if budget > 0 {
                (0..samples).map(|_| OnceLock::new()).collect()
            } else {
                Vec::new()
            },
            budget,
            used: AtomicUsize::new(0),
        }
    }

    /// Sample `index`, from the cache or from `read` (kept when it fits the
    /// budget). Errors are not cached: a file that fails is read again
    /// (and fails again) the next time.
    fn get_or_read(
        &self,
        index: usize,
        read: impl FnOnce() -> Result<RawSample, DataError>,
    ) -> Result<Arc<RawSample>, DataError> {
        let Some(slot) = self.slots.get(index) else {
            return read().map(Arc::new);
        };
        if let Some(raw) = slot.get() {
            return Ok(raw.clone());
        }
        let raw = Arc::new(read()?);
        let size = raw.heap_bytes();
        let reserved = self
            .used
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |u| {
                (u + size <= self.budget).then_some(u + size)
            })
            .is_ok();
        if reserved && slot.set(raw.clone()).is_err() {
            // another worker stored it first
            self.used.fetch_sub(size, Ordering::Relaxed);
        }
        Ok(raw)
    }
}

/// A dataset sample's files read and decoded, nothing prepared.
#[derive(Debug, Clone)]
pub struct RawSample {
    /// The camera image (when asked for), full size, 8-bit RGB.
    pub image: Option<RgbImage>,
    /// The laser scan (when asked for), robot frame.
    pub scan: Option<LaserScan>,
}

impl RawSample {
    /// Bytes held: the image's pixels and the scan's ranges.
    pub fn heap_bytes(&self) -> usize {
        let image = self.image.as_ref().map_or(0, |i| i.as_raw().len());
        let scan = self
            .scan
            .as_ref()
            .map_or(0, |s| std::mem::size_of_val(s.ranges.as_slice()));
        std::mem::size_of::<Self>() + image + scan
    }
}

/// Reads and decodes one dataset sample's image (when `image`) and scan
/// (when `scan`): the one decode of dataset files, which [`read_sample`]
/// prepares for a model and the training-free baselines
/// (`train::baselines`) use as they are.
pub fn read_raw_sample(smp: &Sample, image: bool, scan: bool) -> Result<RawSample, DataError> {
    let err = |p: &std::path::Path, m: String| DataError::Sample {
        path: p.to_path_buf(),
        message: m,
    };
    let image = if image {
        let bytes = std::fs::read(&smp.image).map_err(|e| DataError::Io {
            path: smp.image.clone(),
            source: e,
        })?;
        let img = decode_image(&bytes, None, &ImageLimits::default())
            .map_err(|e| err(&smp.image, e.to_string()))?;
        Some(img)
    } else {
        None
    };
    let scan = if scan {
        Some(LaserScan::read_file(&smp.scan).map_err(|e| err(&smp.scan, e.to_string()))?)
    } else {
        None
    };
    Ok(RawSample { image, scan })
}

/// Reads one dataset sample from disk and prepares it for a model reading
/// `inputs`, without augmentation: the one decode ([`read_raw_sample`]) +
/// the server's preparation ([`InputSpec::image_pixels`], `crop`) of
/// dataset samples (evaluation's `train::prepare_sample` uses it; the
/// loader prepares what it has read the same way). Only the inputs the
/// model reads are read and decoded.
pub fn read_sample(
    smp: &Sample,
    inputs: &InputSpec,
    crop: Crop,
) -> Result<PreparedSample, DataError> {
    let raw = read_raw_sample(smp, inputs.image, inputs.scan)?;
    prepare_raw(smp, &raw, inputs, crop, None::<fn(&mut RgbImage)>)
}

/// The preparation of a sample already read (`smp` names its files in
/// errors): with `augment` (applied to the 8-bit crop) as in
/// [`InputSpec::image_pixels_augmented`], without it as
/// [`InputSpec::image_pixels`] (one pass, the same floats as the identity).
fn prepare_raw(
    smp: &Sample,
    raw: &RawSample,
    inputs: &InputSpec,
    crop: Crop,
    augment: Option<impl FnOnce(&mut RgbImage)>,
) -> Result<PreparedSample, DataError> {
    let err = |p: &std::path::Path, m: String| DataError::Sample {
        path: p.to_path_buf(),
        message: m,
    };
    let points = inputs
        .scan_points(raw.scan.as_ref())
        .map_err(|e| err(&smp.scan, e.to_string()))?;
    let image = match augment {
        Some(f) => inputs.image_pixels_augmented(raw.image.as_ref(), crop, f),
        None => inputs.image_pixels(raw.image.as_ref(), crop),
    }
    .map_err(|e| err(&smp.image, e.to_string()))?;
    Ok(PreparedSample { image, points })
}

/// splitmix64 of a seed and two stream indices.
fn mix_seed(seed: u64, a: u64, b: u64) -> u64 {
    let mut z =
        seed ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn gray(p: [f32; 3]) -> f32 {
    0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]
}

/// torchvision `ColorJitter` on an 8-bit RGB image: factors for brightness,
/// contrast and saturation uniform in `[max(0, 1 - s), 1 + s]`, hue shift
/// uniform in `[-h, h]` of the hue circle, applied in random order; values
/// clamp to [0, 1] after each step and the result is requantised to 8 bits.
pub fn color_jitter<R: Rng>(img: &mut RgbImage, j: &ColorJitter, rng: &mut R) {
    let factor = |s: f32, rng: &mut R| -> Option<f32> {
        if s <= 0.0 {
            None
        } else {
            Some(rng.random_range((1.0 - s).max(0.0)..=1.0 + s))
        }
    };
    let b = factor(j.brightness, rng);
    let c = factor(j.contrast, rng);
    let s = factor(j.saturation, rng);
    let h = if j.hue > 0.0 {
        Some(rng.random_range(-j.hue.min(0.5)..=j.hue.min(0.5)))
    } else {
        None
    };
    let mut order = [0u8, 1, 2, 3];
    order.shuffle(rng);
    let mut px: Vec<[f32; 3]> = img
        .pixels()
        .map(|p| {
            [
                p.0[0] as f32 / 255.0,
                p.0[1] as f32 / 255.0,
                p.0[2] as f32 / 255.0,
            ]
        })
        .collect();
    let clamp = |v: f32| v.clamp(0.0, 1.0);
    for op in order {
        match op {
            0 => {
                if let Some(f) = b {
                    for p in px.iter_mut() {
                        *p = [clamp(p[0] * f), clamp(p[1] * f), clamp(p[2] * f)];
                    }
                }
            }
            1 => {
                if let Some(f) = c {
                    let mean = px.iter().map(|p| gray(*p)).sum::<f32>() / px.len().max(1) as f32;
                    for p in px.iter_mut() {
                        *p = [
                            clamp((p[0] - mean) * f + mean),
                            clamp((p[1] - mean) * f + mean),
                            clamp((p[2] - mean) * f + mean),
                        ];
                    }
                }
            }
            2 => {
                if let Some(f) = s {
                    for p in px.iter_mut() {
                        let g = gray(*p);
                        *p = [
                            clamp((p[0] - g) * f + g),
                            clamp((p[1] - g) * f + g),
                            clamp((p[2] - g) * f + g),
                        ];
                    }
                }
            }
            _ => {
                if let Some(shift) = h {
                    for p in px.iter_mut() {
                        let (hh, ss, vv) = rgb_to_hsv(*p);
                        *p = hsv_to_rgb((hh + shift).rem_euclid(1.0), ss, vv);
                    }
                }
            }
        }
    }
    for (dst, p) in img.pixels_mut().zip(px) {
        dst.0 = [
            (p[0] * 255.0).round() as u8,
            (p[1] * 255.0).round() as u8,
            (p[2] * 255.0).round() as u8,
        ];
    }
}

/// RGB in [0, 1] to (hue in [0, 1), saturation, value).
pub fn rgb_to_hsv(p: [f32; 3]) -> (f32, f32, f32) {
    let (r, g, b) = (p[0], p[1], p[2]);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let s = if max > 0.0 { d / max } else { 0.0 };
    let h = if d <= 0.0 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if max == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    (h, s, max)
}

pub fn hsv_to_rgb(h: f32, s: f32, v: f32) -> [f32; 3] {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let p = v * (1.0 - s);
    let q = v * (1.0 - s * f);
    let t = v * (1.0 - s * (1.0 - f));
    match i as i32 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}
