//! One site: its hot-swappable model slot, its dynamic batcher and inference
//! threads, and its statistics.

use super::backend::ActiveModel;
use super::batcher::{self, Job, SiteShared};
use super::config::{validate_reject_above_percentile, BatchConfig, PolicyError};
use super::request::ReplyStatus as Status;
use super::slot::ModelSlot;
use super::stats::{SiteStats, SiteStatsSnapshot};
use parking_lot::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

/// `pending` while [`Site::try_evict`] empties the slot: admission waits
/// the few instructions it takes.
const EVICTING: usize = usize::MAX;

/// Milliseconds since the first call (a process-wide monotonic clock).
fn now_ms() -> u64 {
    static EPOCH: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    EPOCH.get_or_init(Instant::now).elapsed().as_millis() as u64
}

/// A served site. Created by [`super::Service::add_site`].
pub struct Site {
    pub(crate) shared: Arc<SiteShared>,
    config: BatchConfig,
    tx: Mutex<Option<crossbeam_channel::Sender<Job>>>,
    workers: Mutex<Vec<JoinHandle<()>>>,
    /// [`now_ms`] of the last admitted request (for least-recently-used eviction).
    last_used: AtomicU64,
}

/// A site's reservation for one admitted request; released on drop.
pub(crate) struct PendingGuard {
    shared: Arc<SiteShared>,
}

impl Drop for PendingGuard {
    fn drop(&mut self) {
        self.shared.pending.fetch_sub(1, Ordering::AcqRel);
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SiteError {
    #[error("cannot start inference thread for site {site}: {source}")]
    Spawn {
        site: String,
        source: std::io::Error,
    },
}

impl Site {
    pub(crate) fn start(
        name: &str,
        config: BatchConfig,
        batch_ids: Arc<AtomicU64>,
    ) -> Result<Self, SiteError> {
        let shared = Arc::new(SiteShared {
            name: name.to_string(),
            slot: ModelSlot::default(),
            stats: SiteStats::default(),
            pending: AtomicUsize::new(0),
            batch_ids,
            reject_above: AtomicU64::new(f64::NAN.to_bits()),
        });
        // Unbounded channel: its length is bounded by the pending reservations
        // (queue_capacity), taken before a request is decoded.
        let (tx, rx) = crossbeam_channel::unbounded::<Job>();
        let mut workers = Vec::new();
        for i in 0..config.inference_threads.max(1) {
            let rx = rx.clone();
            let shared = shared.clone();
            let cfg = config.clone();
            let h = std::thread::Builder::new()
                .name(format!("infer-{name}-{i}"))
                .spawn(move || run_inference_thread(&shared, &cfg, &rx))
                .map_err(|source| SiteError::Spawn {
                    site: name.to_string(),
                    source,
                })?;
            workers.push(h);
        }
        Ok(Self {
            shared,
            config,
            tx: Mutex::new(Some(tx)),
            workers: Mutex::new(workers),
            last_used: AtomicU64::new(now_ms()),
        })
    }

    pub fn name(&self) -> &str {
        &self.shared.name
    }

    /// Sets the serving policy (`None`: off, the default). Batches started
    /// afterwards use it.
    pub fn set_reject_above_percentile(&self, p: Option<f64>) -> Result<(), PolicyError> {
        validate_reject_above_percentile(p)?;
        self.shared
            .reject_above
            .store(p.unwrap_or(f64::NAN).to_bits(), Ordering::Release);
        Ok(())
    }

    pub fn reject_above_percentile(&self) -> Option<f64> {
        self.shared.reject_above_percentile()
    }

    pub fn batch_config(&self) -> &BatchConfig {
        &self.config
    }

    /// The model serving new batches, if any.
    pub fn active_model(&self) -> Option<Arc<ActiveModel>> {
        self.shared.slot.current()
    }

    /// Hot swap: new batches use `model`; batches in flight finish on the old
    /// one, which is returned.
    pub fn activate(&self, model: Arc<ActiveModel>) -> Option<Arc<ActiveModel>> {
        let old = self.shared.slot.replace(Some(model.clone()));
        tracing::info!(site = %self.name(), version = %model.version, "model activated");
        old
    }

    /// Puts `model` back as it was (`None`: no model), e.g. to roll back a
    /// failed activation; returns what was there.
    pub fn restore(&self, model: Option<Arc<ActiveModel>>) -> Option<Arc<ActiveModel>> {
        self.shared.slot.replace(model)
    }

    /// Clears the slot: new requests get NO_ACTIVE_MODEL.
    pub fn deactivate(&self) -> Option<Arc<ActiveModel>> {
        self.shared.slot.replace(None)
    }

    /// Empties the slot if no request is in flight (admitted and not yet
    /// answered), atomically with admission: a request admitted before
    /// keeps the site from being evicted, one admitted after finds the slot
    /// empty (and has its model loaded again). Returns the model taken
    /// out; `None` when requests are in flight or the slot was empty.
    pub fn try_evict(&self) -> Option<Arc<ActiveModel>> {
        self.shared
            .pending
            .compare_exchange(0, EVICTING, Ordering::AcqRel, Ordering::Acquire)
            .ok()?;
        let old = self.shared.slot.replace(None);
        self.shared.pending.store(0, Ordering::Release);
        if let Some(m) = &old {
            tracing::info!(site = %self.name(), version = %m.version, "model unloaded");
        }
        old
    }

    /// Installs `model` if the slot is empty (see [`ModelSlot::fill_if_empty`]).
    pub fn fill_if_empty(&self, model: Arc<ActiveModel>) -> bool {
        let version = model.version.clone();
        let filled = self.shared.slot.fill_if_empty(model);
        if filled {
            tracing::info!(site = %self.name(), version = %version, "model loaded");
        }
        filled
    }

    /// Requests admitted and not yet answered.
    pub fn in_flight(&self) -> usize {
        match self.shared.pending.load(Ordering::Acquire) {
            EVICTING => 0,
            n => n,
        }
    }

    /// When the site last admitted a request (milliseconds on a
    /// process-wide monotonic clock; larger is more recent).
    pub fn last_used_ms(&self) -> u64 {
        self.last_used.load(Ordering::Relaxed)
    }

    pub fn stats(&self) -> SiteStatsSnapshot {
        self.shared.stats.snapshot(
            self.name(),
            self.active_model().map(|m| m.version.clone()),
            self.in_flight(),
        )
    }

    pub(crate) fn record_reply(&self, status: Status, latency: std::time::Duration) {
        self.shared.stats.record_reply(status, latency);
    }

    /// Requests prepared and waiting in the queue for a batch (not counting
    /// those being preprocessed or in a running batch).
    pub fn queued(&self) -> usize {
        self.tx.lock().as_ref().map_or(0, |tx| tx.len())
    }

    /// Reserves room for one request, or `None` when the site is full.
    pub(crate) fn try_admit(&self) -> Option<PendingGuard> {
        let cap = self.config.queue_capacity;
        loop {
            match self
                .shared
                .pending
                .fetch_update(Ordering::AcqRel, Ordering::Acquire, |p| {
                    (p != EVICTING && p < cap).then_some(p + 1)
                }) {
                Ok(_) => break,
                // An eviction is emptying the slot right now: a few instructions.
                Err(EVICTING) => std::hint::spin_loop(),
                Err(_) => return None,
            }
        }
        self.last_used.store(now_ms(), Ordering::Relaxed);
        Some(PendingGuard {
            shared: self.shared.clone(),
        })
    }

    /// Queues a prepared request for the batcher; gives it back when the site
    /// has been stopped.
    pub(crate) fn submit(&self, job: Job) -> Result<(), Job> {
        match &*self.tx.lock() {
            Some(tx) => tx.send(job).map_err(|e| e.into_inner()),
            None => Err(job),
        }
    }

    /// Stops taking jobs and waits for the inference threads to answer what
    /// is queued and exit. Blocking.
    pub(crate) fn stop(&self) {
        drop(self.tx.lock().take());
        let workers = std::mem::take(&mut *self.workers.lock());
        for w in workers {
            if w.join().is_err() {
                tracing::error!(site = %self.name(), "inference thread panicked");
            }
        }
    }
}

impl Drop for Site {
    fn drop(&mut self) {
        // Closing the channel lets the threads exit; they are not joined here.
        drop(self.tx.lock().take());
    }
}

/// One inference thread: its batches run on the process-wide compute pool,
/// or on a pool of its own when `compute_threads > 0`.
fn run_inference_thread(
    shared: &SiteShared,
    cfg: &BatchConfig,
    rx: &crossbeam_channel::Receiver<Job>,
) {
    if cfg.compute_threads == 0 {
        return batcher::run_worker(shared, cfg, rx);
    }
    let name = shared.name.clone();
    match rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.compute_threads)
        .thread_name(move |i| format!("compute-{name}-{i}"))
        .build()
    {
        // The worker loop itself runs on the pool, so the forward passes'
        // parallel loops stay inside it.
        Ok(pool) => pool.install(|| batcher::run_worker(shared, cfg, rx)),
        Err(e) => {
            tracing::warn!(site = %shared.name, error = %e,
                "no compute pool of its own; using the shared one");
            batcher::run_worker(shared, cfg, rx)
        }
    }
}
