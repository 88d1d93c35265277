//! The transport-independent core: admission, decoding, preprocessing and the
//! hand-off to a site's batcher. A transport hands it an [`Incoming`] request
//! (the Zenoh endpoint its protobuf bytes, decoded here once admitted; the
//! ROS 2 bridge a request it has decoded) and sends the one [`Answer`] it
//! returns in its own wire format. No wire type is known here.

use super::backend::ActiveModel;
use super::batcher::{BatchError, Job, Outcome};
use super::config::{BatchConfig, Limits};
use super::fair::FairPool;
use super::outbox::OutboxCounters;
use super::rate::RobotRateLimiter;
use super::request::{
    Answer, AnswerSpread, EncodedImage, Incoming, Refusal, ReplyStatus as Status,
};
use super::site::{Site, SiteError};
use super::stats::{SiteStats, SiteStatsSnapshot};
use crate::model::preprocess::{Crop, Input, PrepareError, PreparedSample};
use crate::proto::keys;
use crate::sensor::{decode_image, ImageLimits, LaserScan};
use parking_lot::RwLock;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, OwnedSemaphorePermit, Semaphore};

/// Site name under which requests that belong to no served site are counted.
pub const UNROUTED: &str = "_unrouted";

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Site(#[from] SiteError),
    #[error("invalid site id {site:?}: {source}")]
    SiteId {
        site: String,
        source: keys::KeyError,
    },
    #[error("cannot build preprocessing pool: {0}")]
    Pool(String),
}

/// Why a site's model could not be loaded on demand.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ColdStartError {
    /// The site has no (loadable) active model: answered NO_ACTIVE_MODEL.
    #[error("{0}")]
    NoModel(String),
    /// The model budget is taken by sites that are all busy: OVERLOADED.
    #[error("{0}")]
    Busy(String),
}

/// Loads a served site's model on demand (lazy loading); the model manager
/// implements it. The service calls it when an admitted request finds its
/// site's slot empty, and waits for it within the request's deadline.
pub trait ColdStart: Send + Sync + 'static {
    /// Resolves once `site`'s active model is in its slot, with the time the
    /// load took (zero when it was there already), or with why it cannot
    /// be. One load per site at a time: concurrent calls share it, and a
    /// call dropped early (deadline) does not cancel it. Must not block.
    fn load(
        &self,
        site: &str,
    ) -> futures_util::future::BoxFuture<'static, Result<Duration, ColdStartError>>;
}

/// An answer plus the admission permit of its request: keep it until the
/// answer has been sent, so that shutdown waits for the send too.
pub struct Reply {
    pub answer: Answer,
    _permit: Option<OwnedSemaphorePermit>,
}

/// The relocalization service: sites, limits and the preprocessing pool.
pub struct Service {
    sites: RwLock<BTreeMap<String, Arc<Site>>>,
    default_batching: BatchConfig,
    limits: Limits,
    /// Decoding and preprocessing, shared round robin between sites.
    pool: FairPool,
    inflight: Arc<Semaphore>,
    accepting: AtomicBool,
    batch_ids: Arc<AtomicU64>,
    unrouted: SiteStats,
    robot_rate: RobotRateLimiter,
    /// Per site: its share of the preprocessing pool (see
    /// [`Limits::max_site_preprocess`]).
    preprocess_slots: parking_lot::Mutex<BTreeMap<String, Arc<Semaphore>>>,
    /// Hard cap per site on top of the round robin; `None`: none.
    site_preprocess: Option<usize>,
    /// What happened to the replies the transport sent (its outbox counts).
    reply_counters: Arc<OutboxCounters>,
    /// Transport-level outcomes that are no request of their own, by
    /// (transport, event): e.g. ("ros2", "stale_pair").
    transport_events: parking_lot::Mutex<BTreeMap<(&'static str, &'static str), u64>>,
    /// Lazy loading; `None`: an empty slot is NO_ACTIVE_MODEL.
    cold_start: RwLock<Option<std::sync::Weak<dyn ColdStart>>>,
}

impl Service {
    /// A service with no sites yet. `preprocess_threads == 0`: one per core.
    pub fn new(
        default_batching: BatchConfig,
        limits: Limits,
        preprocess_threads: usize,
    ) -> Result<Arc<Self>, ServiceError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(preprocess_threads)
            .thread_name(|i| format!("preprocess-{i}"))
            .build()
            .map_err(|e| ServiceError::Pool(e.to_string()))?;
        let site_preprocess =
            (limits.max_site_preprocess > 0).then_some(limits.max_site_preprocess);
        let pool = FairPool::new(pool);
        Ok(Arc::new(Self {
            robot_rate: RobotRateLimiter::new(limits.robot_rate, limits.robot_burst),
            preprocess_slots: parking_lot::Mutex::new(BTreeMap::new()),
            reply_counters: Arc::default(),
            transport_events: parking_lot::Mutex::new(BTreeMap::new()),
            cold_start: RwLock::new(None),
            site_preprocess,
            sites: RwLock::new(BTreeMap::new()),
            default_batching,
            inflight: Arc::new(Semaphore::new(limits.max_inflight)),
            limits,
            pool,
            accepting: AtomicBool::new(true),
            batch_ids: Arc::new(AtomicU64::new(0)),
            unrouted: SiteStats::default(),
        }))
    }

    /// Turns on lazy loading: requests that find their site's slot empty
    /// wait for `loader` to fill it (within their deadline). Held weakly.
    pub fn set_cold_start(&self, loader: std::sync::Weak<dyn ColdStart>) {
        *self.cold_start.write() = Some(loader);
    }

    fn cold_start(&self) -> Option<Arc<dyn ColdStart>> {
        self.cold_start.read().as_ref()?.upgrade()
    }

    /// Requests being handled now (admitted, reply not yet sent), all sites.
    pub fn in_flight(&self) -> usize {
        self.limits
            .max_inflight
            .saturating_sub(self.inflight.available_permits())
    }

    /// False once shutdown has begun.
    pub fn is_accepting(&self) -> bool {
        self.accepting.load(Ordering::Acquire)
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Serves `site` from now on (no-op if it is served already), with
    /// `batching` or the service default. Starts its inference threads.
    pub fn add_site(
        &self,
        site: &str,
        batching: Option<BatchConfig>,
    ) -> Result<Arc<Site>, ServiceError> {
        keys::validate_id(site).map_err(|source| ServiceError::SiteId {
            site: site.to_string(),
            source,
        })?;
        let mut sites = self.sites.write();
        if let Some(s) = sites.get(site) {
            return Ok(s.clone());
        }
        let cfg = batching.unwrap_or_else(|| self.default_batching.clone());
        let s = Arc::new(Site::start(site, cfg, self.batch_ids.clone())?);
        sites.insert(site.to_string(), s.clone());
        tracing::info!(site, "site added");
        Ok(s)
    }

    pub fn site(&self, site: &str) -> Option<Arc<Site>> {
        self.sites.read().get(site).cloned()
    }

    pub fn site_names(&self) -> Vec<String> {
        self.sites.read().keys().cloned().collect()
    }

    /// The semaphore bounding how many of `site`'s requests are preprocessed
    /// at once, when `limits.max_site_preprocess` sets a cap.
    fn preprocess_slots(&self, site: &str) -> Option<Arc<Semaphore>> {
        let n = self.site_preprocess?;
        Some(
            self.preprocess_slots
                .lock()
                .entry(site.to_string())
                .or_insert_with(|| Arc::new(Semaphore::new(n)))
                .clone(),
        )
    }

    /// Replies sent, dropped and slow, as counted by the transport's outbox.
    pub fn reply_counters(&self) -> &Arc<OutboxCounters> {
        &self.reply_counters
    }

    /// Counts one transport-level outcome (`/metrics`:
    /// `fusionloc_transport_events_total{transport, event}`).
    pub fn count_transport_event(&self, transport: &'static str, event: &'static str) {
        *self
            .transport_events
            .lock()
            .entry((transport, event))
            .or_default() += 1;
    }

    /// How often each transport-level outcome happened: (transport, event, count).
    pub fn transport_events(&self) -> Vec<(String, String, u64)> {
        self.transport_events
            .lock()
            .iter()
            .map(|((t, e), n)| (t.to_string(), e.to_string(), *n))
            .collect()
    }

    /// Counts a request that could not even be attributed to a robot (bad key).
    pub fn record_unrouted(&self, status: Status) {
        self.unrouted.record_reply(status, Duration::ZERO);
    }

    /// Statistics of every site, plus [`UNROUTED`] for requests no site took.
    pub fn stats(&self) -> Vec<SiteStatsSnapshot> {
        let mut v: Vec<_> = self.sites.read().values().map(|s| s.stats()).collect();
        v.push(self.unrouted.snapshot(UNROUTED, None, 0));
        v
    }

    /// Handles one request received on the key of `(key_site, key_robot)`
    /// (already validated ids). Every call yields exactly one answer.
    pub async fn relocalize<I: Incoming>(
        &self,
        incoming: I,
        key_site: &str,
        key_robot: &str,
    ) -> Reply {
        let received = Instant::now();
        let site = self.site(key_site);
        let mut answer = Answer::new(incoming.request_id());
        let mut permit = None;
        let outcome = match self.admit(key_site, key_robot) {
            Err(r) => Err(r),
            Ok(p) => {
                permit = Some(p);
                self.process(
                    incoming,
                    key_site,
                    key_robot,
                    site.as_ref(),
                    received,
                    &mut answer,
                )
                .await
            }
        };
        match outcome {
            Ok(status) => answer.status = status,
            Err(r) => {
                answer.status = r.status;
                answer.message = r.message;
                answer.pose = None;
            }
        }
        let total = received.elapsed();
        answer.timings.total = total;
        let status = answer.status;
        match &site {
            Some(s) => s.record_reply(status, total),
            None => self.unrouted.record_reply(status, total),
        }
        if !status.has_pose() {
            tracing::debug!(site = key_site, robot = key_robot, request_id = answer.request_id, status = status.code_name(), message = %answer.message, "error reply");
        }
        Reply {
            answer,
            _permit: permit,
        }
    }

    /// Server-wide admission: accepting, the robot's rate, the in-flight cap.
    fn admit(&self, key_site: &str, key_robot: &str) -> Result<OwnedSemaphorePermit, Refusal> {
        if !self.accepting.load(Ordering::Acquire) {
            return Err(reject(Status::ShuttingDown, "server is shutting down"));
        }
        if !self.robot_rate.allow(key_site, key_robot) {
            return Err(reject(
                Status::Overloaded,
                format!(
                    "robot {key_robot:?} sends more than {} requests/s (burst {})",
                    self.limits.robot_rate, self.limits.robot_burst
                ),
            ));
        }
        self.inflight.clone().try_acquire_owned().map_err(|_| {
            reject(
                Status::Overloaded,
                format!(
                    "server handles {} requests already",
                    self.limits.max_inflight
                ),
            )
        })
    }

    /// An admitted request, step by step: read it, find its site, admit it
    /// to the site, make sure the site's model is loaded, prepare and
    /// enqueue it, and await the batch's answer.
    async fn process<I: Incoming>(
        &self,
        incoming: I,
        key_site: &str,
        key_robot: &str,
        site: Option<&Arc<Site>>,
        received: Instant,
        answer: &mut Answer,
    ) -> Result<Status, Refusal> {
        let req = self.read(incoming, key_site, key_robot, answer)?;
        let site = site.ok_or_else(|| {
            reject(
                Status::UnknownSite,
                format!("this server does not serve site {key_site:?}"),
            )
        })?;
        // Admit first: a site with a request in flight is never evicted, so
        // the model read below stays until this request is answered.
        let Some(_pending) = site.try_admit() else {
            return Err(reject(
                Status::Overloaded,
                format!(
                    "site {key_site:?} holds {} requests already",
                    site.batch_config().queue_capacity
                ),
            ));
        };
        let deadline = Deadline::new(req.deadline_ms, self.limits.default_deadline_ms, received);
        let model = self.ensure_model(site, key_site, deadline, answer).await?;
        model
            .backend
            .inputs()
            .check_present(req.image.is_some(), req.scan.is_some())
            .map_err(|e| prepare_rejection(&e))?;
        let batched = self
            .prepare_and_enqueue(site, key_site, model, req.image, req.scan, deadline, answer)
            .await?;
        await_answer(batched, answer).await
    }

    /// The size limit, the decoding and the ids' check against the key's.
    fn read<I: Incoming>(
        &self,
        incoming: I,
        key_site: &str,
        key_robot: &str,
        answer: &mut Answer,
    ) -> Result<super::request::LocalizeRequest, Refusal> {
        let size = incoming.wire_bytes();
        if size > self.limits.max_message_bytes {
            return Err(reject(
                Status::PayloadTooLarge,
                format!(
                    "message is {size} bytes, more than the {} allowed",
                    self.limits.max_message_bytes
                ),
            ));
        }
        let req = incoming.decode()?;
        answer.request_id = req.request_id;
        answer.stamp_ns = req.stamp_ns;
        for (field, body, key) in [
            ("site_id", &req.site_id, key_site),
            ("robot_id", &req.robot_id, key_robot),
        ] {
            if !body.is_empty() && body != key {
                // (The body's id is untrusted and may be huge: echo only its start.)
                let body = super::warn_limit::truncate_for_log(body, keys::MAX_ID_LEN);
                return Err(reject(
                    Status::MalformedMessage,
                    format!("{field} {body:?} does not match the key's {key:?}"),
                ));
            }
        }
        Ok(req)
    }

    /// The site's active model, loaded on demand (lazy loading) within the
    /// request's deadline.
    async fn ensure_model(
        &self,
        site: &Site,
        key_site: &str,
        deadline: Deadline,
        answer: &mut Answer,
    ) -> Result<Arc<ActiveModel>, Refusal> {
        if let Some(model) = site.active_model() {
            return Ok(model);
        }
        if let Some(cold) = self.cold_start() {
            let waited = Instant::now();
            let load = cold.load(key_site);
            let r = match deadline.at {
                Some(d) => tokio::time::timeout_at(d.into(), load).await.ok(),
                None => Some(load.await),
            };
            // Reported also when the deadline cut the wait short.
            answer.timings.cold_start = waited.elapsed();
            let r = r.ok_or_else(|| {
                reject(
                    Status::DeadlineExceeded,
                    format!(
                        "deadline of {} ms passed while site {key_site:?}'s model was loading",
                        deadline.budget_ms
                    ),
                )
            })?;
            match r {
                Ok(_) => {}
                Err(ColdStartError::NoModel(m)) => return Err(reject(Status::NoActiveModel, m)),
                Err(ColdStartError::Busy(m)) => return Err(reject(Status::Overloaded, m)),
            }
        }
        site.active_model().ok_or_else(|| {
            reject(
                Status::NoActiveModel,
                format!("site {key_site:?} has no active model"),
            )
        })
    }

    /// Decodes and preprocesses on the pool, off the async runtime; the pool
    /// takes the sites' jobs in turn (one site's big images queue behind each
    /// other, not in front of another site's requests). The pool thread hands
    /// the prepared sample to the site's batcher itself: the request's path
    /// has no wake-up of this task between preprocessing and inference.
    #[allow(clippy::too_many_arguments)]
    async fn prepare_and_enqueue(
        &self,
        site: &Arc<Site>,
        key_site: &str,
        model: Arc<ActiveModel>,
        image: Option<Result<EncodedImage, Refusal>>,
        scan: Option<Result<LaserScan, Refusal>>,
        deadline: Deadline,
        answer: &mut Answer,
    ) -> Result<oneshot::Receiver<Outcome>, Refusal> {
        // An optional hard cap on the site's share of the pool.
        let _slot = match self.preprocess_slots(key_site) {
            None => None,
            Some(slots) => {
                let slot = match deadline.at {
                    Some(d) => tokio::time::timeout_at(d.into(), slots.acquire_owned())
                        .await
                        .map_err(|_| {
                            reject(
                                Status::DeadlineExceeded,
                                format!(
                                    "deadline of {} ms passed waiting to be preprocessed",
                                    deadline.budget_ms
                                ),
                            )
                        })?,
                    None => slots.acquire_owned().await,
                };
                Some(slot.map_err(|_| reject(Status::Internal, "preprocessing closed"))?)
            }
        };
        let (tx, rx) = oneshot::channel();
        let limits = ImageLimits {
            max_bytes: self.limits.max_image_bytes,
            max_width: self.limits.max_image_width,
            max_height: self.limits.max_image_height,
        };
        let site_handle = site.clone();
        self.pool.spawn(key_site, move || {
            let t0 = Instant::now();
            let r = prepare(&model, image, scan, &limits);
            let took = t0.elapsed();
            let queued = r.and_then(|sample| enqueue(&site_handle, sample, model, deadline));
            let _ = tx.send((queued, took));
        });
        let (queued, preprocess_time) = rx
            .await
            .map_err(|_| reject(Status::Internal, "preprocessing task failed"))?;
        answer.timings.preprocess = preprocess_time;
        queued
    }

    /// Graceful shutdown: new requests get SHUTTING_DOWN; waits (at most
    /// `timeout`) until every admitted request has been answered and sent,
    /// then stops the sites' inference threads. Returns whether all drained.
    pub async fn shutdown(&self, timeout: Duration) -> bool {
        self.accepting.store(false, Ordering::Release);
        let all = u32::try_from(self.limits.max_inflight).unwrap_or(u32::MAX);
        let drained = tokio::time::timeout(timeout, self.inflight.acquire_many(all))
            .await
            .map(|r| r.is_ok())
            .unwrap_or(false);
        if !drained {
            tracing::warn!("shutdown: not every request was answered in time");
        }
        let sites: Vec<_> = self.sites.read().values().cloned().collect();
        let _ = tokio::task::spawn_blocking(move || {
            for s in sites {
                s.stop();
            }
        })
        .await;
        drained
    }
}

/// A request's deadline: when it passes (`None`: never) and the budget it
/// came from, milliseconds (for the messages).
#[derive(Debug, Clone, Copy)]
struct Deadline {
    at: Option<Instant>,
    budget_ms: u32,
}

impl Deadline {
    /// The request's own budget, or the server's default when it has none
    /// (0: no deadline).
    fn new(requested_ms: Option<u32>, default_ms: u32, received: Instant) -> Self {
        let budget_ms = match requested_ms {
            Some(ms) if ms > 0 => ms,
            _ => default_ms,
        };
        Self {
            at: (budget_ms > 0).then(|| received + Duration::from_millis(budget_ms as u64)),
            budget_ms,
        }
    }
}

fn reject(status: Status, message: impl Into<String>) -> Refusal {
    Refusal::new(status, message)
}

/// Hands a prepared sample to `site`'s batcher (unless the deadline passed
/// while it was prepared); the receiver gets the batcher's one outcome.
fn enqueue(
    site: &Site,
    sample: PreparedSample,
    model: Arc<ActiveModel>,
    deadline: Deadline,
) -> Result<oneshot::Receiver<Outcome>, Refusal> {
    if deadline.at.is_some_and(|d| Instant::now() >= d) {
        return Err(reject(
            Status::DeadlineExceeded,
            format!(
                "deadline of {} ms passed during preprocessing",
                deadline.budget_ms
            ),
        ));
    }
    let (tx, rx) = oneshot::channel();
    let job = Job {
        sample,
        prepared_for: model,
        enqueued: Instant::now(),
        deadline: deadline.at,
        reply: tx,
    };
    if site.submit(job).is_err() {
        return Err(reject(Status::ShuttingDown, "site is stopping"));
    }
    Ok(rx)
}

/// The batch's outcome as the answer: pose, spread, timings, and
/// LOW_CONFIDENCE above the site's score threshold.
async fn await_answer(
    batched: oneshot::Receiver<Outcome>,
    answer: &mut Answer,
) -> Result<Status, Refusal> {
    let out = batched
        .await
        .map_err(|_| reject(Status::Internal, "inference thread failed"))?;
    let t = &mut answer.timings;
    t.queue = out.queue;
    t.inference = out.inference;
    t.batch_size = out.batch_size as u32;
    t.batch_id = out.batch_id;
    answer.model_version = out.model_version;
    let inferred = out.result.map_err(|e| batch_rejection(&e))?;
    answer.pose = Some(inferred.prediction.pose);
    let mut status = Status::Ok;
    if let Some(u) = &inferred.prediction.uncertainty {
        answer.spread = Some(AnswerSpread {
            covariance: u.covariance,
            score: u.score,
            percentile: u.percentile,
        });
        if let Some(t) = inferred.score_threshold.filter(|&t| u.score > t) {
            status = Status::LowConfidence;
            answer.message = format!(
                "uncertainty score {:.4} is above the site's reject_above_percentile ({t:.4})",
                u.score
            );
        }
    }
    Ok(status)
}

/// The status of a batcher error.
fn batch_rejection(e: &BatchError) -> Refusal {
    let status = match e {
        BatchError::NoActiveModel { .. } => Status::NoActiveModel,
        BatchError::DeadlineExceeded { .. } => Status::DeadlineExceeded,
        BatchError::Backend(_) => Status::Internal,
    };
    reject(status, e.to_string())
}

/// The status of a preparation error.
fn prepare_rejection(e: &PrepareError) -> Refusal {
    match e {
        PrepareError::Missing(i) => reject(Status::MalformedMessage, format!("request has no {i}")),
        PrepareError::Scan(e) => reject(Status::InvalidScan, e.to_string()),
        PrepareError::Image(e) => reject(Status::UndecodableImage, e.to_string()),
    }
}

/// Scan first (cheap), then the image, through the model's input spec; only
/// the inputs the model reads are decoded (the caller has checked those are
/// present), and only their wire errors count.
fn prepare(
    model: &ActiveModel,
    image: Option<Result<EncodedImage, Refusal>>,
    scan: Option<Result<LaserScan, Refusal>>,
    limits: &ImageLimits,
) -> Result<PreparedSample, Refusal> {
    let inputs = model.backend.inputs();
    let scan = match scan {
        Some(scan) if inputs.uses(Input::Scan) => Some(scan?),
        _ => None,
    };
    let points = inputs
        .scan_points(scan.as_ref())
        .map_err(|e| prepare_rejection(&e))?;
    let image = match image {
        Some(image) if inputs.uses(Input::Image) => {
            let image = image?;
            Some(
                decode_image(&image.data, image.format, limits)
                    .map_err(|e| reject(Status::UndecodableImage, e.to_string()))?,
            )
        }
        _ => None,
    };
    let image = inputs
        .image_pixels(image.as_ref(), Crop::Center)
        .map_err(|e| prepare_rejection(&e))?;
    Ok(PreparedSample { image, points })
}
