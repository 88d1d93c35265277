//! The robot-side client: sends a camera image and a laser scan to the fleet
//! server over Zenoh and waits for the pose (docs/PROTOCOL.md).
//! [`RobotClient::relocalize_retrying`] adds the retry policy
//! ([`RetryPolicy`]) that rides out a server's death or a site moving
//! between sharded servers.
//!
//! ```no_run
//! # async fn f(jpeg: Vec<u8>, scan: fusionloc::sensor::LaserScan) -> Result<(), fusionloc::client::ClientError> {
//! use fusionloc::client::RobotClient;
//! use fusionloc::sensor::ImageFormat;
//! let client = RobotClient::connect(&["tcp/127.0.0.1:7447".to_string()], "cafe", "robot-7").await?;
//! let r = client
//!     .relocalize(&jpeg, ImageFormat::Jpeg, &scan, std::time::Duration::from_secs(2))
//!     .await?;
//! println!("at {:?} (model {})", r.pose, r.model_version);
//! # Ok(()) }
//! ```

pub mod fleet;
mod retry;
pub mod ros2;

pub use retry::{Retried, RetryPolicy};

use crate::proto::keys::{self, RobotId, SiteId};
use crate::proto::{self, RangeEncoding, RelocalizeRequest, RelocalizeResponse, Status};
use crate::sensor::{ImageFormat, LaserScan, Pose2};
use parking_lot::Mutex;
use prost::Message;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("no reply within {0:?}")]
    Timeout(Duration),
    #[error("server answered {}: {message}", status.code_name())]
    Server { status: Status, message: String },
    #[error("zenoh transport: {0}")]
    Transport(String),
    #[error("invalid id: {0}")]
    InvalidId(#[from] keys::KeyError),
    #[error("undecodable reply: {0}")]
    BadReply(String),
}

impl ClientError {
    /// The server's status code, for server errors.
    pub fn status(&self) -> Option<Status> {
        match self {
            ClientError::Server { status, .. } => Some(*status),
            _ => None,
        }
    }
}

fn terr(e: impl std::fmt::Display) -> ClientError {
    ClientError::Transport(e.to_string())
}

/// Which Zenoh pattern carries a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Transport {
    /// A query on `fusionloc/<site>/<robot>/relocalize`; the reply is the response.
    #[default]
    Query,
    /// A put on `.../request`; the response arrives on `.../pose`.
    PubSub,
}

/// Server-side timings of one answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ServerTimings {
    pub queue: Duration,
    pub preprocess: Duration,
    pub inference: Duration,
    /// Receipt to reply on the server.
    pub total: Duration,
    pub batch_size: u32,
    pub batch_id: u64,
    /// How long the request waited for its site's model to load (zero: it
    /// was loaded).
    pub cold_start: Duration,
}

impl From<&proto::Timings> for ServerTimings {
    fn from(t: &proto::Timings) -> Self {
        Self {
            queue: Duration::from_micros(t.queue_us),
            preprocess: Duration::from_micros(t.preprocess_us),
            inference: Duration::from_micros(t.inference_us),
            total: Duration::from_micros(t.total_us),
            batch_size: t.batch_size,
            batch_id: t.batch_id,
            cold_start: Duration::from_micros(t.cold_start_us),
        }
    }
}

/// A successful answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Relocalization {
    /// Map frame: metres, radians.
    pub pose: Pose2,
    pub model_version: String,
    pub timings: ServerTimings,
    pub request_id: u64,
    /// Send to receipt on the robot.
    pub round_trip: Duration,
    /// The pose's uncertainty, when the model has an uncertainty head.
    pub uncertainty: Option<ReplyUncertainty>,
    /// The server answered LOW_CONFIDENCE: the pose is above the site's
    /// `reject_above_percentile`; it is still here for the robot to judge.
    pub low_confidence: bool,
}

/// The uncertainty fields of a reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplyUncertainty {
    /// Row-major covariance of (x, y, theta), map frame (m², m·rad, rad²).
    pub covariance: [[f64; 3]; 3],
    pub score: f64,
    /// Percentile among the model's calibration set, if it has one.
    pub percentile: Option<f64>,
}

impl ReplyUncertainty {
    /// From a response; `None` when it has no (well-formed) covariance.
    pub fn from_response(r: &RelocalizeResponse) -> Option<Self> {
        if r.covariance.len() != 9 {
            return None;
        }
        let mut covariance = [[0.0; 3]; 3];
        for (i, v) in r.covariance.iter().enumerate() {
            covariance[i / 3][i % 3] = *v;
        }
        Some(Self {
            covariance,
            score: r.uncertainty_score.unwrap_or(f64::NAN),
            percentile: r.score_percentile,
        })
    }
}

/// Per-request options beyond the defaults of [`RobotClient::relocalize`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RequestOptions {
    pub transport: Transport,
    pub ranges: RangeEncoding,
    /// Server-side budget (`deadline_ms`); `None`: the server default.
    pub deadline_ms: Option<u32>,
    /// Robot capture time, ns since the Unix epoch; `None`: now.
    pub stamp_ns: Option<u64>,
}

type Waiters = Arc<Mutex<HashMap<u64, oneshot::Sender<RelocalizeResponse>>>>;

/// One robot's connection to the fleet server.
pub struct RobotClient {
    session: zenoh::Session,
    site: SiteId,
    robot: RobotId,
    next_id: AtomicU64,
    waiters: Waiters,
    _poses: Subscriber<()>,
}

/// The Zenoh configuration of a robot: client mode, explicit endpoints, no
/// multicast scouting.
pub fn client_zenoh_config(endpoints: &[String]) -> Result<zenoh::Config, ClientError> {
    let mut c = zenoh::Config::default();
    set_json5(&mut c, "mode", "\"client\"")?;
    let endpoints = serde_json::json!(endpoints).to_string();
    set_json5(&mut c, "connect/endpoints", &endpoints)?;
    set_json5(&mut c, "scouting/multicast/enabled", "false")?;
    Ok(c)
}

/// Sets one key of a Zenoh configuration (a `/` path, a JSON5 value).
pub(crate) fn set_json5(c: &mut zenoh::Config, k: &str, v: &str) -> Result<(), ClientError> {
    c.insert_json5(k, v)
        .map_err(|e| ClientError::Transport(format!("zenoh config {k} = {v}: {e}")))
}

impl RobotClient {
    /// Connects to the server (or a router in front of it) at `endpoints`,
    /// e.g. `tcp/127.0.0.1:7447`, as robot `robot` of site `site`.
    pub async fn connect(
        endpoints: &[String],
        site: &str,
        robot: &str,
    ) -> Result<Self, ClientError> {
        Self::connect_with(client_zenoh_config(endpoints)?, site, robot).await
    }

    /// Like [`Self::connect`] with a full Zenoh configuration (TLS, auth, ...).
    pub async fn connect_with(
        config: zenoh::Config,
        site: &str,
        robot: &str,
    ) -> Result<Self, ClientError> {
        let (site, robot) = (SiteId::new(site)?, RobotId::new(robot)?);
        let session = zenoh::open(config).await.map_err(terr)?;
        let waiters: Waiters = Arc::default();
        let w = waiters.clone();
        let poses = session
            .declare_subscriber(keys::pose_key(site.as_str(), robot.as_str()))
            .callback(move |sample: Sample| {
                match RelocalizeResponse::decode(&*sample.payload().to_bytes()) {
                    Ok(resp) => {
                        if let Some(tx) = w.lock().remove(&resp.request_id) {
                            let _ = tx.send(resp);
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "undecodable pose message"),
                }
            })
            .await
            .map_err(terr)?;
        // Random start so that two processes using the same robot id rarely collide.
        let start = rand::random::<u64>() >> 1 | 1;
        Ok(Self {
            session,
            site,
            robot,
            next_id: AtomicU64::new(start),
            waiters,
            _poses: poses,
        })
    }

    pub fn site(&self) -> &str {
        self.site.as_str()
    }

    pub fn robot(&self) -> &str {
        self.robot.as_str()
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Ids of the servers whose liveliness tokens are visible now.
    pub async fn servers(&self, timeout: Duration) -> Result<Vec<String>, ClientError> {
        let replies = self
            .session
            .liveliness()
            .get(keys::SERVER_TOKENS)
            .timeout(timeout)
            .await
            .map_err(terr)?;
        let mut out = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.into_result() {
                let k = s.key_expr().as_str();
                out.push(k.rsplit('/').next().unwrap_or(k).to_string());
            }
        }
        Ok(out)
    }

    /// Waits until at least one server's liveliness token is visible.
    pub async fn wait_for_server(&self, timeout: Duration) -> Result<Vec<String>, ClientError> {
        let until = Instant::now() + timeout;
        loop {
            let left = until.saturating_duration_since(Instant::now());
            let s = self.servers(left.min(Duration::from_millis(500))).await?;
            if !s.is_empty() {
                return Ok(s);
            }
            if Instant::now() >= until {
                return Err(ClientError::Timeout(timeout));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Relocalizes from one camera frame (the camera's own JPEG/PNG bytes)
    /// and one scan, over a Zenoh query, waiting at most `timeout`.
    pub async fn relocalize(
        &self,
        image: &[u8],
        format: ImageFormat,
        scan: &LaserScan,
        timeout: Duration,
    ) -> Result<Relocalization, ClientError> {
        self.relocalize_with(image, format, scan, timeout, RequestOptions::default())
            .await
    }

    pub async fn relocalize_with(
        &self,
        image: &[u8],
        format: ImageFormat,
        scan: &LaserScan,
        timeout: Duration,
        opts: RequestOptions,
    ) -> Result<Relocalization, ClientError> {
        let request = self.build_request(image, format, scan, &opts);
        let id = request.request_id;
        let t0 = Instant::now();
        let resp = self
            .send_raw(request.encode_to_vec(), opts.transport, timeout)
            .await?;
        let round_trip = t0.elapsed();
        if resp.request_id != id {
            return Err(ClientError::BadReply(format!(
                "reply for request {} instead of {id}",
                resp.request_id
            )));
        }
        let low_confidence = match resp.status() {
            Status::Ok => false,
            Status::LowConfidence => true,
            status => {
                return Err(ClientError::Server {
                    status,
                    message: resp.message,
                })
            }
        };
        let uncertainty = ReplyUncertainty::from_response(&resp);
        let pose = resp
            .pose
            .ok_or_else(|| ClientError::BadReply("OK reply without a pose".into()))?;
        Ok(Relocalization {
            pose: pose.into(),
            model_version: resp.model_version,
            timings: resp.timings.as_ref().map(Into::into).unwrap_or_default(),
            request_id: id,
            round_trip,
            uncertainty,
            low_confidence,
        })
    }

    /// The request [`Self::relocalize_with`] sends, with a fresh request id.
    pub fn build_request(
        &self,
        image: &[u8],
        format: ImageFormat,
        scan: &LaserScan,
        opts: &RequestOptions,
    ) -> RelocalizeRequest {
        let stamp_ns = opts.stamp_ns.unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0)
        });
        RelocalizeRequest {
            request_id: self.next_request_id(),
            site_id: self.site.to_string(),
            robot_id: self.robot.to_string(),
            stamp_ns,
            image: Some(proto::Image {
                format: proto::ImageFormat::from(format) as i32,
                data: image.to_vec(),
            }),
            scan: Some(proto::LaserScan::from_sensor(scan, opts.ranges)),
            deadline_ms: opts.deadline_ms,
        }
    }

    /// A fresh, non-zero request id.
    pub fn next_request_id(&self) -> u64 {
        loop {
            let id = self.next_id.fetch_add(1, Ordering::Relaxed);
            if id != 0 {
                return id;
            }
        }
    }

    /// Sends already encoded bytes as a request and returns whatever response
    /// comes back, error statuses included (for tools and tests). On the
    /// pub/sub path the reply is matched by the request id found in the
    /// bytes (0 when they hold none).
    pub async fn send_raw(
        &self,
        payload: Vec<u8>,
        transport: Transport,
        timeout: Duration,
    ) -> Result<RelocalizeResponse, ClientError> {
        match transport {
            Transport::Query => self.send_query(payload, timeout).await,
            Transport::PubSub => self.send_put(payload, timeout).await,
        }
    }

    async fn send_query(
        &self,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<RelocalizeResponse, ClientError> {
        let replies = self
            .session
            .get(keys::query_key(self.site.as_str(), self.robot.as_str()))
            .payload(payload)
            .congestion_control(CongestionControl::Block)
            .timeout(timeout)
            .await
            .map_err(terr)?;
        let reply =
            match tokio::time::timeout(timeout + Duration::from_millis(200), replies.recv_async())
                .await
            {
                Ok(Ok(r)) => r,
                // The channel closes without a reply when the query times out
                // (or no server answers the key).
                Ok(Err(_)) | Err(_) => return Err(ClientError::Timeout(timeout)),
            };
        let (bytes, is_err) = match reply.result() {
            Ok(sample) => (sample.payload().to_bytes(), false),
            Err(err) => (err.payload().to_bytes(), true),
        };
        RelocalizeResponse::decode(&*bytes).map_err(|e| {
            if is_err {
                // An error reply that is not ours: Zenoh's own (e.g. a timeout).
                ClientError::Transport(format!(
                    "query failed: {}",
                    String::from_utf8_lossy(&bytes[..bytes.len().min(200)])
                ))
            } else {
                ClientError::BadReply(e.to_string())
            }
        })
    }

    async fn send_put(
        &self,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<RelocalizeResponse, ClientError> {
        let id = proto::peek_request_id(&payload).unwrap_or(0);
        let (tx, rx) = oneshot::channel();
        self.waiters.lock().insert(id, tx);
        let sent = self
            .session
            .put(
                keys::request_key(self.site.as_str(), self.robot.as_str()),
                payload,
            )
            .congestion_control(CongestionControl::Block)
            .await;
        if let Err(e) = sent {
            self.waiters.lock().remove(&id);
            return Err(terr(e));
        }
        match tokio::time::timeout(timeout, rx).await {
            Ok(Ok(resp)) => Ok(resp),
            Ok(Err(_)) | Err(_) => {
                self.waiters.lock().remove(&id);
                Err(ClientError::Timeout(timeout))
            }
        }
    }

    /// Closes the Zenoh session.
    pub async fn close(self) -> Result<(), ClientError> {
        self.session.close().await.map_err(terr)
    }
}
