//! One site: its hot-swappable model slot, its dynamic batcher and inference
//! threads, and its statistics.

use super::backend::ActiveModel;
use super::batcher::{self, Job, SiteShared};
use super::config::BatchConfig;
use super::slot::ModelSlot;
use super::stats::{SiteStats, SiteStatsSnapshot};
use crate::proto::Status;
use parking_lot::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

/// A served site. Created by [`super::Service::add_site`].
pub struct Site {
    pub(crate) shared: Arc<SiteShared>,
    config: BatchConfig,
    tx: Mutex<Option<crossbeam_channel::Sender<Job>>>,
    workers: Mutex<Vec<JoinHandle<()>>>,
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
        })
    }

    pub fn name(&self) -> &str {
        &self.shared.name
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

    pub fn stats(&self) -> SiteStatsSnapshot {
        self.shared.stats.snapshot(
            self.name(),
            self.active_model().map(|m| m.version.clone()),
            self.shared.pending.load(Ordering::Acquire),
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
        self.shared
            .pending
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |p| {
                (p < cap).then_some(p + 1)
            })
            .ok()
            .map(|_| PendingGuard {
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
