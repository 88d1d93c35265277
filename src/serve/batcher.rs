//! The per-site dynamic batcher (Triton style): an inference thread takes the
//! oldest queued request, waits at most `max_queue_delay` (counted from that
//! request's arrival in the queue) for up to `max_batch_size - 1` more, then
//! runs one forward pass on the model read from the slot at batch start.

use super::backend::{ActiveModel, BackendError, Inferred, ModelVersion};
use super::config::BatchConfig;
use super::slot::ModelSlot;
use super::stats::SiteStats;
use crate::model::preprocess::PreparedSample;
use crossbeam_channel::{Receiver, RecvTimeoutError};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// One prepared request waiting for its batch.
pub(crate) struct Job {
    pub(crate) sample: PreparedSample,
    /// The model whose preprocessing produced `sample`.
    pub(crate) prepared_for: Arc<ActiveModel>,
    pub(crate) enqueued: Instant,
    pub(crate) deadline: Option<Instant>,
    pub(crate) reply: oneshot::Sender<Outcome>,
}

/// A computed pose, its uncertainty, and the site's rejection threshold on
/// the uncertainty score for the model that computed it (when the site has
/// `reject_above_percentile` and the model a calibration).
#[derive(Debug)]
pub(crate) struct Computed {
    pub(crate) prediction: Inferred,
    pub(crate) score_threshold: Option<f64>,
}

/// State shared by a site's handle and its inference threads.
pub(crate) struct SiteShared {
    pub(crate) name: String,
    pub(crate) slot: ModelSlot,
    pub(crate) stats: SiteStats,
    /// Requests admitted and not yet answered.
    pub(crate) pending: AtomicUsize,
    pub(crate) batch_ids: Arc<AtomicU64>,
    /// `reject_above_percentile` as f64 bits; NaN: off.
    pub(crate) reject_above: AtomicU64,
}

impl SiteShared {
    /// The site's serving policy: answers whose uncertainty score is above
    /// this percentile of the model's calibration set are LOW_CONFIDENCE.
    pub(crate) fn reject_above_percentile(&self) -> Option<f64> {
        let v = f64::from_bits(self.reject_above.load(Ordering::Acquire));
        (!v.is_nan()).then_some(v)
    }
}

/// Why a job got no pose; the service maps it to a wire status.
#[derive(Debug, Clone, thiserror::Error)]
pub(crate) enum BatchError {
    #[error("site {site} has no active model")]
    NoActiveModel { site: String },
    #[error("deadline passed after {} ms in the queue", .waited.as_millis())]
    DeadlineExceeded { waited: Duration },
    /// The forward pass failed (shared by every job of the batch).
    #[error("{0}")]
    Backend(Arc<BackendError>),
}

/// What the batcher answers for one job.
#[derive(Debug)]
pub(crate) struct Outcome {
    pub(crate) result: Result<Computed, BatchError>,
    /// The model that ran the job, `None` when none did.
    pub(crate) model_version: Option<ModelVersion>,
    pub(crate) queue: Duration,
    pub(crate) inference: Duration,
    pub(crate) batch_size: usize,
    pub(crate) batch_id: u64,
}

/// Collects one batch: blocks for the first job, takes whatever is queued,
/// then waits for more until the batch is full or the first job has waited
/// `max_queue_delay`, but only while `in_flight() > batch.len()`, i.e. while
/// other admitted requests are still being preprocessed and about to arrive.
/// A lone request at low load therefore starts at once. `None` when the
/// queue is closed and empty.
pub(crate) fn collect_batch(
    rx: &Receiver<Job>,
    cfg: &BatchConfig,
    in_flight: &dyn Fn() -> usize,
) -> Option<Vec<Job>> {
    let first = rx.recv().ok()?;
    let until = first.enqueued + cfg.max_queue_delay();
    let max = cfg.max_batch_size.max(1);
    let mut batch = Vec::with_capacity(max);
    batch.push(first);
    while batch.len() < max {
        // Whatever is already queued joins without waiting.
        match rx.try_recv() {
            Ok(j) => {
                batch.push(j);
                continue;
            }
            Err(crossbeam_channel::TryRecvError::Disconnected) => break,
            Err(crossbeam_channel::TryRecvError::Empty) => {}
        }
        if in_flight() <= batch.len() {
            break;
        }
        match rx.recv_deadline(until) {
            Ok(j) => batch.push(j),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    Some(batch)
}

pub(crate) fn run_worker(shared: &SiteShared, cfg: &BatchConfig, rx: &Receiver<Job>) {
    let in_flight = || shared.pending.load(Ordering::Acquire);
    while let Some(batch) = collect_batch(rx, cfg, &in_flight) {
        run_batch(shared, batch);
    }
    tracing::debug!(site = %shared.name, "inference thread exits");
}

fn fail(job: Job, error: BatchError, now: Instant) {
    let _ = job.reply.send(Outcome {
        result: Err(error),
        model_version: None,
        queue: now.saturating_duration_since(job.enqueued),
        inference: Duration::ZERO,
        batch_size: 0,
        batch_id: 0,
    });
}

/// Runs one collected batch and answers each job exactly once.
fn run_batch(shared: &SiteShared, batch: Vec<Job>) {
    let start = Instant::now();
    let Some(current) = shared.slot.current() else {
        for j in batch {
            fail(
                j,
                BatchError::NoActiveModel {
                    site: shared.name.clone(),
                },
                start,
            );
        }
        return;
    };
    // Jobs prepared with the current model's preprocessing run on it; jobs
    // prepared for a model since swapped out with different preprocessing run
    // on the model they were prepared for (still alive through their Arc).
    let mut groups: Vec<(Arc<ActiveModel>, Vec<Job>)> = Vec::new();
    for j in batch {
        if j.deadline.is_some_and(|d| d <= start) {
            let waited = start.saturating_duration_since(j.enqueued);
            fail(j, BatchError::DeadlineExceeded { waited }, start);
            continue;
        }
        let compatible = j.prepared_for.backend.inputs() == current.backend.inputs();
        let model = if Arc::ptr_eq(&j.prepared_for, &current) || compatible {
            current.clone()
        } else {
            j.prepared_for.clone()
        };
        match groups.iter_mut().find(|(m, _)| Arc::ptr_eq(m, &model)) {
            Some((_, g)) => g.push(j),
            None => groups.push((model, vec![j])),
        }
    }
    for (model, jobs) in groups {
        run_group(shared, &model, jobs, start);
    }
}

fn run_group(shared: &SiteShared, model: &ActiveModel, jobs: Vec<Job>, start: Instant) {
    let batch_id = shared.batch_ids.fetch_add(1, Ordering::Relaxed) + 1;
    let n = jobs.len();
    let mut samples = Vec::with_capacity(n);
    let mut rest = Vec::with_capacity(n);
    for j in jobs {
        let Job {
            sample,
            enqueued,
            reply,
            ..
        } = j;
        samples.push(sample);
        rest.push((enqueued, reply));
    }
    let t0 = Instant::now();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        model.backend.infer_with_uncertainty(&samples)
    }))
    .unwrap_or_else(|_| Err(BackendError::Inference("model panicked".into())))
    .and_then(|poses| {
        if poses.len() == n {
            Ok(poses)
        } else {
            Err(BackendError::WrongCount {
                expected: n,
                got: poses.len(),
            })
        }
    });
    let inference = t0.elapsed();
    shared.stats.record_batch(n, inference);
    let score_threshold = shared
        .reject_above_percentile()
        .and_then(|p| model.backend.score_threshold(p));
    match result {
        Ok(poses) => {
            for ((enqueued, reply), prediction) in rest.into_iter().zip(poses) {
                let _ = reply.send(Outcome {
                    result: Ok(Computed {
                        prediction,
                        score_threshold,
                    }),
                    model_version: Some(model.version.clone()),
                    queue: start.saturating_duration_since(enqueued),
                    inference,
                    batch_size: n,
                    batch_id,
                });
            }
        }
        Err(e) => {
            tracing::error!(site = %shared.name, version = %model.version, error = %e, "batch failed");
            let e = Arc::new(e);
            for (enqueued, reply) in rest {
                let _ = reply.send(Outcome {
                    result: Err(BatchError::Backend(e.clone())),
                    model_version: Some(model.version.clone()),
                    queue: start.saturating_duration_since(enqueued),
                    inference,
                    batch_size: n,
                    batch_id,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::preprocess::{InputSpec, PreprocessConfig};
    use crate::sensor::Pose2;
    use crate::serve::backend::PoseBackend;

    struct Null(InputSpec);

    impl Null {
        fn new(pre: PreprocessConfig) -> Arc<Self> {
            Arc::new(Null(InputSpec::both(pre)))
        }
    }

    fn v(name: &str) -> ModelVersion {
        ModelVersion::from(name)
    }

    impl PoseBackend for Null {
        fn inputs(&self) -> &InputSpec {
            &self.0
        }
        fn infer(&self, b: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError> {
            Ok(vec![Pose2::default(); b.len()])
        }
    }

    fn job(model: &Arc<ActiveModel>, enqueued: Instant) -> (Job, oneshot::Receiver<Outcome>) {
        let (tx, rx) = oneshot::channel();
        let j = Job {
            sample: PreparedSample {
                image: vec![],
                points: vec![],
            },
            prepared_for: model.clone(),
            enqueued,
            deadline: None,
            reply: tx,
        };
        (j, rx)
    }

    #[test]
    fn takes_what_is_queued_up_to_the_max_and_stops_at_the_delay() {
        let m = ActiveModel::new(v("v"), Null::new(PreprocessConfig::default()));
        let (tx, rx) = crossbeam_channel::unbounded();
        let cfg = BatchConfig {
            max_batch_size: 3,
            max_queue_delay_ms: 1,
            ..Default::default()
        };
        let mut keep = Vec::new();
        for _ in 0..5 {
            let (j, r) = job(&m, Instant::now());
            tx.send(j).map_err(|_| ()).unwrap();
            keep.push(r);
        }
        let busy = || 100;
        assert_eq!(collect_batch(&rx, &cfg, &busy).unwrap().len(), 3);
        // Two left, more announced: the batch closes after the oldest one's delay.
        assert_eq!(collect_batch(&rx, &cfg, &busy).unwrap().len(), 2);
        // Nothing else on its way: no waiting at all, even with a long delay.
        let (j, r) = job(&m, Instant::now());
        tx.send(j).map_err(|_| ()).unwrap();
        keep.push(r);
        let long = BatchConfig {
            max_queue_delay_ms: 3_600_000,
            ..cfg.clone()
        };
        assert_eq!(collect_batch(&rx, &long, &|| 1).unwrap().len(), 1);
        // Batching off: one at a time.
        for _ in 0..2 {
            let (j, r) = job(&m, Instant::now());
            tx.send(j).map_err(|_| ()).unwrap();
            keep.push(r);
        }
        let off = cfg.unbatched();
        assert_eq!(collect_batch(&rx, &off, &busy).unwrap().len(), 1);
        assert_eq!(collect_batch(&rx, &off, &busy).unwrap().len(), 1);
        drop(tx);
        assert!(collect_batch(&rx, &cfg, &busy).is_none());
    }

    #[test]
    fn queued_jobs_prepared_for_a_swapped_out_model_run_on_it() {
        let old = ActiveModel::new(v("old"), Null::new(PreprocessConfig::default()));
        let same = ActiveModel::new(v("same-prep"), Null::new(PreprocessConfig::default()));
        let other = PreprocessConfig {
            image_size: 128,
            ..Default::default()
        };
        let new = ActiveModel::new(v("new"), Null::new(other));
        let shared = SiteShared {
            name: "s".into(),
            slot: ModelSlot::default(),
            stats: SiteStats::default(),
            pending: AtomicUsize::new(0),
            batch_ids: Arc::new(AtomicU64::new(0)),
            reject_above: AtomicU64::new(f64::NAN.to_bits()),
        };
        let now = Instant::now();
        // Current model with the same preprocessing: the old job runs on it.
        shared.slot.replace(Some(same.clone()));
        let (j, r) = job(&old, now);
        run_batch(&shared, vec![j]);
        assert_eq!(
            r.blocking_recv().unwrap().model_version,
            Some(v("same-prep"))
        );
        // Different preprocessing: it runs on the model it was prepared for,
        // while a job prepared for the new model runs on the new one, in
        // separate forward passes.
        shared.slot.replace(Some(new.clone()));
        let (a, ra) = job(&old, now);
        let (b, rb) = job(&new, now);
        run_batch(&shared, vec![a, b]);
        let (oa, ob) = (ra.blocking_recv().unwrap(), rb.blocking_recv().unwrap());
        assert_eq!((oa.model_version, oa.batch_size), (Some(v("old")), 1));
        assert_eq!((ob.model_version, ob.batch_size), (Some(v("new")), 1));
        assert_ne!(oa.batch_id, ob.batch_id);
        // No model at all: NO_ACTIVE_MODEL, and an expired job DEADLINE_EXCEEDED.
        shared.slot.replace(None);
        let (c, rc) = job(&new, now);
        run_batch(&shared, vec![c]);
        assert!(matches!(
            rc.blocking_recv().unwrap().result,
            Err(BatchError::NoActiveModel { .. })
        ));
        shared.slot.replace(Some(new.clone()));
        let (mut d, rd) = job(&new, now);
        d.deadline = Some(now);
        run_batch(&shared, vec![d]);
        assert!(matches!(
            rd.blocking_recv().unwrap().result,
            Err(BatchError::DeadlineExceeded { .. })
        ));
    }
}
