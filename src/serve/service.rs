//! The transport-independent core: admission, decoding, preprocessing and the
//! hand-off to a site's batcher. The Zenoh endpoint (and tests) feed it raw
//! request bytes and publish the response it returns.

use super::backend::ActiveModel;
use super::batcher::{BatchError, Job};
use super::config::{BatchConfig, Limits};
use super::site::{Site, SiteError};
use super::stats::{SiteStats, SiteStatsSnapshot};
use crate::model::preprocess::{Crop, Input, PrepareError, PreparedSample};
use crate::proto::keys;
use crate::proto::{self, RelocalizeRequest, RelocalizeResponse, Status, Timings};
use crate::sensor::{decode_image, ImageLimits};
use parking_lot::RwLock;
use prost::Message;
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

/// A response plus the admission permit of its request: keep it until the
/// response has been sent, so that shutdown waits for the send too.
pub struct Reply {
    pub response: RelocalizeResponse,
    _permit: Option<OwnedSemaphorePermit>,
}

/// The relocalization service: sites, limits and the preprocessing pool.
pub struct Service {
    sites: RwLock<BTreeMap<String, Arc<Site>>>,
    default_batching: BatchConfig,
    limits: Limits,
    pool: rayon::ThreadPool,
    inflight: Arc<Semaphore>,
    accepting: AtomicBool,
    batch_ids: Arc<AtomicU64>,
    unrouted: SiteStats,
}

struct Rejection {
    status: Status,
    message: String,
}

fn reject(status: Status, message: impl Into<String>) -> Rejection {
    Rejection {
        status,
        message: message.into(),
    }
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
        Ok(Arc::new(Self {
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
    /// (already validated ids). Every call yields exactly one response.
    pub async fn relocalize(&self, payload: &[u8], key_site: &str, key_robot: &str) -> Reply {
        let received = Instant::now();
        let request_id = proto::peek_request_id(payload).unwrap_or(0);
        let site = self.site(key_site);
        let mut response = RelocalizeResponse {
            request_id,
            site_id: key_site.to_string(),
            robot_id: key_robot.to_string(),
            ..Default::default()
        };
        let mut permit = None;
        let outcome = if !self.accepting.load(Ordering::Acquire) {
            Err(reject(Status::ShuttingDown, "server is shutting down"))
        } else {
            match self.inflight.clone().try_acquire_owned() {
                Ok(p) => {
                    permit = Some(p);
                    self.process(
                        payload,
                        key_site,
                        key_robot,
                        site.as_deref(),
                        received,
                        &mut response,
                    )
                    .await
                }
                Err(_) => Err(reject(
                    Status::Overloaded,
                    format!(
                        "server handles {} requests already",
                        self.limits.max_inflight
                    ),
                )),
            }
        };
        match outcome {
            Ok(()) => response.status = Status::Ok as i32,
            Err(r) => {
                response.status = r.status as i32;
                response.message = r.message;
                response.pose = None;
            }
        }
        let total = received.elapsed();
        response
            .timings
            .get_or_insert_with(Timings::default)
            .total_us = total.as_micros() as u64;
        let status = response.status();
        match &site {
            Some(s) => s.record_reply(status, total),
            None => self.unrouted.record_reply(status, total),
        }
        if status != Status::Ok {
            tracing::debug!(site = key_site, robot = key_robot, request_id, status = status.code_name(), message = %response.message, "error reply");
        }
        Reply {
            response,
            _permit: permit,
        }
    }

    async fn process(
        &self,
        payload: &[u8],
        key_site: &str,
        key_robot: &str,
        site: Option<&Site>,
        received: Instant,
        response: &mut RelocalizeResponse,
    ) -> Result<(), Rejection> {
        if payload.len() > self.limits.max_message_bytes {
            return Err(reject(
                Status::PayloadTooLarge,
                format!(
                    "message is {} bytes, more than the {} allowed",
                    payload.len(),
                    self.limits.max_message_bytes
                ),
            ));
        }
        let req = RelocalizeRequest::decode(payload).map_err(|e| {
            reject(
                Status::MalformedMessage,
                format!("not a RelocalizeRequest: {e}"),
            )
        })?;
        response.request_id = req.request_id;
        response.stamp_ns = req.stamp_ns;
        for (field, body, key) in [
            ("site_id", &req.site_id, key_site),
            ("robot_id", &req.robot_id, key_robot),
        ] {
            if !body.is_empty() && body != key {
                return Err(reject(
                    Status::MalformedMessage,
                    format!("{field} {body:?} does not match the key's {key:?}"),
                ));
            }
        }
        let site = site.ok_or_else(|| {
            reject(
                Status::UnknownSite,
                format!("this server does not serve site {key_site:?}"),
            )
        })?;
        let model = site.active_model().ok_or_else(|| {
            reject(
                Status::NoActiveModel,
                format!("site {key_site:?} has no active model"),
            )
        })?;
        let Some(_pending) = site.try_admit() else {
            return Err(reject(
                Status::Overloaded,
                format!(
                    "site {key_site:?} holds {} requests already",
                    site.batch_config().queue_capacity
                ),
            ));
        };
        model
            .backend
            .inputs()
            .check_present(req.image.is_some(), req.scan.is_some())
            .map_err(|e| prepare_rejection(&e))?;
        let (image, scan) = (req.image, req.scan);
        let budget_ms = match req.deadline_ms {
            Some(ms) if ms > 0 => ms,
            _ => self.limits.default_deadline_ms,
        };
        let deadline = (budget_ms > 0).then(|| received + Duration::from_millis(budget_ms as u64));

        // Decode and preprocess on the pool, off the async runtime.
        let (tx, rx) = oneshot::channel();
        let limits = ImageLimits {
            max_bytes: self.limits.max_image_bytes,
            max_width: self.limits.max_image_width,
            max_height: self.limits.max_image_height,
        };
        let prep_model = model.clone();
        self.pool.spawn(move || {
            let t0 = Instant::now();
            let r = prepare(&prep_model, image.as_ref(), scan.as_ref(), &limits);
            let _ = tx.send((r, t0.elapsed()));
        });
        let (prepared, preprocess_time) = rx
            .await
            .map_err(|_| reject(Status::Internal, "preprocessing task failed"))?;
        let timings = response.timings.get_or_insert_with(Timings::default);
        timings.preprocess_us = preprocess_time.as_micros() as u64;
        let sample = prepared?;
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(reject(
                Status::DeadlineExceeded,
                format!("deadline of {budget_ms} ms passed during preprocessing"),
            ));
        }

        let (tx, rx) = oneshot::channel();
        let job = Job {
            sample,
            prepared_for: model,
            enqueued: Instant::now(),
            deadline,
            reply: tx,
        };
        if site.submit(job).is_err() {
            return Err(reject(Status::ShuttingDown, "site is stopping"));
        }
        let out = rx
            .await
            .map_err(|_| reject(Status::Internal, "inference thread failed"))?;
        let timings = response.timings.get_or_insert_with(Timings::default);
        timings.queue_us = out.queue.as_micros() as u64;
        timings.inference_us = out.inference.as_micros() as u64;
        timings.batch_size = out.batch_size as u32;
        timings.batch_id = out.batch_id;
        response.model_version = out.model_version.map(|v| v.to_string()).unwrap_or_default();
        let pose = out.result.map_err(|e| batch_rejection(&e))?;
        response.pose = Some(pose.into());
        Ok(())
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

/// The wire status of a batcher error.
fn batch_rejection(e: &BatchError) -> Rejection {
    let status = match e {
        BatchError::NoActiveModel { .. } => Status::NoActiveModel,
        BatchError::DeadlineExceeded { .. } => Status::DeadlineExceeded,
        BatchError::Backend(_) => Status::Internal,
    };
    reject(status, e.to_string())
}

/// The wire status of a preparation error.
fn prepare_rejection(e: &PrepareError) -> Rejection {
    match e {
        PrepareError::Missing(i) => reject(Status::MalformedMessage, format!("request has no {i}")),
        PrepareError::Scan(e) => reject(Status::InvalidScan, e.to_string()),
        PrepareError::Image(e) => reject(Status::UndecodableImage, e.to_string()),
    }
}

/// Scan first (cheap), then the image, through the model's input spec; only
/// the inputs the model reads are decoded (the caller has checked those are
/// present). Errors map to their wire status.
fn prepare(
    model: &ActiveModel,
    image: Option<&proto::Image>,
    scan: Option<&proto::LaserScan>,
    limits: &ImageLimits,
) -> Result<PreparedSample, Rejection> {
    let inputs = model.backend.inputs();
    let scan = match scan {
        Some(scan) if inputs.uses(Input::Scan) => Some(
            scan.to_sensor()
                .map_err(|e| reject(Status::InvalidScan, e.to_string()))?,
        ),
        _ => None,
    };
    let points = inputs
        .scan_points(scan.as_ref())
        .map_err(|e| prepare_rejection(&e))?;
    let image = match image {
        Some(image) if inputs.uses(Input::Image) => {
            let format = proto::ImageFormat::try_from(image.format).map_err(|_| {
                reject(
                    Status::MalformedMessage,
                    format!("unknown image format {}", image.format),
                )
            })?;
            Some(
                decode_image(&image.data, format.to_sensor(), limits)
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
