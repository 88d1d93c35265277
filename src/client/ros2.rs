//! A simulated ROS 2 robot on rmw_zenoh, and a fleet of them: what a Nav2
//! robot puts on Zenoh (CompressedImage and LaserScan publications with
//! rmw_zenoh keys and attachments, a Trigger call of
//! `<ns>/fusionloc/relocalize`) and what it listens to (`<ns>/initialpose`,
//! `<ns>/fusionloc/pose`). For tests, load runs (`fusionloc robots --ros2`)
//! and a server check without a real robot; no ROS installation needed.

use super::fleet::PoseErrorSummary;
use super::fleet::{summarize_latency, summarize_pose_errors, FleetFrame, LatencySummary};
use super::{client_zenoh_config, set_json5, ClientError};
use crate::ros::msg::{self, RosMessage};
use crate::ros::rmw::{self, Attachment, AttachmentLayout, EntityKind, NodeIdentity};
use crate::ros::{cdr, convert, typehash};
use crate::sensor::{ImageFormat, LaserScan, Pose2};
use parking_lot::Mutex;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tokio::sync::mpsc;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};

fn terr(e: impl std::fmt::Display) -> ClientError {
    ClientError::Transport(e.to_string())
}

/// Nanoseconds since the Unix epoch, now.
pub fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Zenoh settings of an rmw_zenoh deployment, from the files rmw_zenoh_cpp
/// ships (`config/DEFAULT_RMW_ZENOH_ROUTER_CONFIG.json5` and
/// `DEFAULT_RMW_ZENOH_SESSION_CONFIG.json5`, the same in Jazzy 0.2.10 and
/// Rolling 0.12): what decides who routes to whom.
mod rmw_zenoh_config {
    /// Both files: gossip on, one hop, a peer gossips to routers only.
    pub const GOSSIP_TARGET: &str = r#"{ router: ["router", "peer"], peer: ["router"] }"#;
    pub const TIMESTAMPING: &str = "{ router: true, peer: true, client: true }";
    /// The session file: a node connects to a peer it learnt of by gossip
    /// only when its Zenoh id is the greater.
    pub const NODE_AUTOCONNECT_STRATEGY: &str =
        r#"{ peer: { to_router: "always", to_peer: "greater-zid" } }"#;
}

/// The configuration `rmw_zenohd` runs with (the router of a ROS 2 robot
/// on rmw_zenoh), listening on `listen` and joining `connect` (what
/// `ZENOH_CONFIG_OVERRIDE='connect/endpoints=[...]'` gives it, Jazzy 0.2.3
/// on). What matters for routing: router mode, multicast scouting off,
/// gossip as rmw_zenoh sets it, and **failover brokering off**: the router
/// forwards nothing from one peer (a ROS node) to another peer. Nodes reach
/// each other over direct links learnt by gossip; clients of the router
/// and other routers are served by it.
pub fn rmw_zenohd_config(
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, ClientError> {
    let mut c = rmw_common_config("router", listen, connect)?;
    // Deprecated in Zenoh 1.10 (its routers never broker between peers),
    // set as rmw_zenohd sets it for the zenoh-c 1.x it ships with.
    set_json5(&mut c, "routing/router/peers_failover_brokering", "false")?;
    set_json5(&mut c, "routing/peer", r#"{ mode: "peer_to_peer" }"#)?;
    Ok(c)
}

/// The configuration of one ROS node's session under rmw_zenoh: a peer
/// that connects only to its router (`router`, rmw_zenoh's default
/// `tcp/localhost:7447`), listens on the host's loopback only
/// (`tcp/127.0.0.1:0`, rmw_zenoh's `tcp/localhost:0`), multicast scouting
/// off, gossip and autoconnect as rmw_zenoh sets them.
pub fn rmw_node_config(router: &[String]) -> Result<zenoh::Config, ClientError> {
    let mut c = rmw_common_config("peer", &["tcp/127.0.0.1:0".to_string()], router)?;
    set_json5(
        &mut c,
        "scouting/gossip/autoconnect_strategy",
        rmw_zenoh_config::NODE_AUTOCONNECT_STRATEGY,
    )?;
    Ok(c)
}

/// What rmw_zenoh's router and session files both set: the mode and
/// endpoints, multicast scouting off, one-hop gossip to routers,
/// timestamps.
fn rmw_common_config(
    mode: &str,
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, ClientError> {
    let mut c = zenoh::Config::default();
    set_json5(&mut c, "mode", &serde_json::json!(mode).to_string())?;
    let json = |v: &[String]| serde_json::json!(v).to_string();
    set_json5(&mut c, "listen/endpoints", &json(listen))?;
    set_json5(&mut c, "connect/endpoints", &json(connect))?;
    set_json5(&mut c, "scouting/multicast/enabled", "false")?;
    set_json5(&mut c, "scouting/gossip/enabled", "true")?;
    set_json5(&mut c, "scouting/gossip/multihop", "false")?;
    let target = rmw_zenoh_config::GOSSIP_TARGET;
    set_json5(&mut c, "scouting/gossip/target", target)?;
    let stamps = rmw_zenoh_config::TIMESTAMPING;
    set_json5(&mut c, "timestamping/enabled", stamps)?;
    Ok(c)
}

/// How a simulated robot's session joins Zenoh.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RobotSession {
    /// A Zenoh client of the given endpoints (the server, or a router):
    /// the shortest path, for tests of the wire format.
    #[default]
    Client,
    /// A peer as an rmw_zenoh node is ([`rmw_node_config`]): the endpoints
    /// are the robot's own `rmw_zenohd`.
    RmwNode,
}

/// How a simulated robot presents itself.
#[derive(Debug, Clone)]
pub struct SimRobotConfig {
    pub domain: u32,
    /// `robot1` or `/robot1`.
    pub namespace: String,
    pub image_topic: String,
    pub scan_topic: String,
    /// The attachment layout its rmw_zenoh release writes.
    pub layout: AttachmentLayout,
    /// Humble: keys carry `TypeHashNotSupported`.
    pub humble: bool,
    pub session: RobotSession,
    /// Publish images as a Rolling 0.12 / Lyrical 0.10.5 publisher does for
    /// CompressedImage (buffer-aware): only on each discovered
    /// subscription's channel (`<key>/_buf_cpu` or `<key>/_buf/<gid>`,
    /// [`rmw::EntityToken::buffer_channel`]), nothing while none is known.
    pub buffer_aware: bool,
}

impl SimRobotConfig {
    pub fn new(domain: u32, namespace: &str) -> Self {
        Self {
            domain,
            namespace: namespace.into(),
            image_topic: "camera/image_raw/compressed".into(),
            scan_topic: "scan".into(),
            layout: AttachmentLayout::Compact,
            humble: false,
            session: RobotSession::Client,
            buffer_aware: false,
        }
    }
}

/// A pose message received, with the layout of its attachment.
#[derive(Debug, Clone)]
pub struct ReceivedPose {
    pub msg: msg::PoseWithCovarianceStamped,
    pub attachment: Option<AttachmentLayout>,
}

/// The answer to a Trigger call.
#[derive(Debug, Clone)]
pub struct TriggerAnswer {
    pub response: msg::TriggerResponse,
    /// The reply's attachment (it echoes the call's sequence number and GID).
    pub attachment: Option<(Attachment, AttachmentLayout)>,
    /// The call's own attachment.
    pub sent: Attachment,
}

struct Pub {
    key: String,
    gid: [u8; 16],
    seq: AtomicI64,
}

/// The image subscriptions a buffer-aware publisher has discovered: token
/// -> the channel key it publishes on for it.
type BufferTargets = Arc<Mutex<BTreeMap<String, String>>>;

/// One simulated ROS 2 robot (see the module doc).
pub struct SimRobot {
    cfg: SimRobotConfig,
    session: zenoh::Session,
    image: Pub,
    scan: Pub,
    client_gid: [u8; 16],
    client_seq: AtomicI64,
    service_key: String,
    initialpose: tokio::sync::Mutex<mpsc::UnboundedReceiver<ReceivedPose>>,
    pose: tokio::sync::Mutex<mpsc::UnboundedReceiver<ReceivedPose>>,
    /// Buffer-aware mode: where each image goes (see [`SimRobotConfig::buffer_aware`]).
    buffer_targets: Option<BufferTargets>,
    _subs: Vec<Subscriber<()>>,
    _tokens: Vec<LivelinessToken>,
}

fn hash_of(cfg: &SimRobotConfig, type_name: &str) -> Result<String, ClientError> {
    if cfg.humble {
        return Ok(typehash::HASH_NOT_SUPPORTED.into());
    }
    typehash::rihs01(type_name).map_err(|e| ClientError::Transport(e.to_string()))
}

fn key_of(cfg: &SimRobotConfig, rel: &str, type_name: &str) -> Result<String, ClientError> {
    Ok(rmw::data_key(
        cfg.domain,
        &rmw::qualify(&cfg.namespace, rel),
        &msg::dds_type_name(type_name),
        &hash_of(cfg, type_name)?,
    ))
}

impl SimRobot {
    /// Opens a session to `endpoints` (as [`SimRobotConfig::session`]
    /// says) and declares the robot's node (`<ns>/sim_robot`), publishers,
    /// subscriptions and service client.
    pub async fn connect(endpoints: &[String], cfg: SimRobotConfig) -> Result<Self, ClientError> {
        let zcfg = match cfg.session {
            RobotSession::Client => client_zenoh_config(endpoints)?,
            RobotSession::RmwNode => rmw_node_config(endpoints)?,
        };
        let session = zenoh::open(zcfg).await.map_err(terr)?;
        let node = NodeIdentity {
            domain: cfg.domain,
            zid: session.zid().to_string(),
            node_id: 0,
            namespace: rmw::normalize_namespace(&cfg.namespace),
            name: "sim_robot".into(),
        };
        let mut tokens = vec![node.node_token()];
        let mut next = 1u64;
        let mut entity =
            |kind: EntityKind, rel: &str, type_name: &str| -> Result<String, ClientError> {
                let t = node.entity_token(
                    next,
                    kind,
                    &rmw::qualify(&cfg.namespace, rel),
                    &msg::dds_type_name(type_name),
                    &hash_of(&cfg, type_name)?,
                    rmw::QOS_RELIABLE_VOLATILE_DEPTH_10,
                );
                next += 1;
                tokens.push(t.clone());
                Ok(t)
            };
        let t = entity(
            EntityKind::Publisher,
            &cfg.image_topic,
            msg::CompressedImage::TYPE_NAME,
        )?;
        let image = Pub {
            key: key_of(&cfg, &cfg.image_topic, msg::CompressedImage::TYPE_NAME)?,
            gid: rmw::gid_of(&t),
            seq: AtomicI64::new(0),
        };
        let t = entity(
            EntityKind::Publisher,
            &cfg.scan_topic,
            msg::LaserScan::TYPE_NAME,
        )?;
        let scan = Pub {
            key: key_of(&cfg, &cfg.scan_topic, msg::LaserScan::TYPE_NAME)?,
            gid: rmw::gid_of(&t),
            seq: AtomicI64::new(0),
        };
        let pwcs = msg::PoseWithCovarianceStamped::TYPE_NAME;
        entity(EntityKind::Subscription, "initialpose", pwcs)?;
        entity(EntityKind::Subscription, "fusionloc/pose", pwcs)?;
        let t = entity(
            EntityKind::ServiceClient,
            "fusionloc/relocalize",
            "std_srvs/srv/Trigger",
        )?;
        let client_gid = rmw::gid_of(&t);
        let service_key = key_of(&cfg, "fusionloc/relocalize", "std_srvs/srv/Trigger")?;
        let mut subs = Vec::new();
        let mut rxs = Vec::new();
        for rel in ["initialpose", "fusionloc/pose"] {
            let (tx, rx) = mpsc::unbounded_channel();
            let s = session
                .declare_subscriber(key_of(&cfg, rel, pwcs)?)
                .callback(move |sample: Sample| {
                    let layout = sample
                        .attachment()
                        .and_then(|a| Attachment::decode(&a.to_bytes()).ok())
                        .map(|(_, l)| l);
                    match cdr::decode::<msg::PoseWithCovarianceStamped>(
                        &sample.payload().to_bytes(),
                    ) {
                        Ok(m) => {
                            let _ = tx.send(ReceivedPose {
                                msg: m,
                                attachment: layout,
                            });
                        }
                        Err(e) => tracing::warn!(error = %e, "undecodable pose"),
                    }
                })
                .await
                .map_err(terr)?;
            subs.push(s);
            rxs.push(rx);
        }
        let buffer_targets = if cfg.buffer_aware {
            let targets = BufferTargets::default();
            let t = targets.clone();
            let topic = rmw::qualify(&cfg.namespace, &cfg.image_topic);
            let (image_type, base) = (
                msg::dds_type_name(msg::CompressedImage::TYPE_NAME),
                image.key.clone(),
            );
            let s = session
                .liveliness()
                .declare_subscriber(format!("{}/{}/**", rmw::ADMIN_SPACE, cfg.domain))
                .history(true)
                .callback(move |sample: Sample| {
                    let token = sample.key_expr().as_str();
                    let Ok(e) = rmw::EntityToken::parse(token) else {
                        return;
                    };
                    if e.kind != rmw::EntityKind::Subscription
                        || e.fq_name != topic
                        || e.dds_type != image_type
                    {
                        return;
                    }
                    let mut t = t.lock();
                    if sample.kind() == SampleKind::Delete {
                        t.remove(token);
                    } else {
                        t.insert(token.to_string(), e.buffer_channel(token).key(&base));
                    }
                })
                .await
                .map_err(terr)?;
            subs.push(s);
            Some(targets)
        } else {
            None
        };
        let mut declared = Vec::new();
        for t in tokens {
            declared.push(session.liveliness().declare_token(t).await.map_err(terr)?);
        }
        let pose = rxs.pop().ok_or_else(|| terr("no pose channel"))?;
        let initialpose = rxs.pop().ok_or_else(|| terr("no initialpose channel"))?;
        Ok(Self {
            cfg,
            session,
            image,
            scan,
            client_gid,
            client_seq: AtomicI64::new(0),
            service_key,
            initialpose: tokio::sync::Mutex::new(initialpose),
            pose: tokio::sync::Mutex::new(pose),
            buffer_targets,
            _subs: subs,
            _tokens: declared,
        })
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    pub fn config(&self) -> &SimRobotConfig {
        &self.cfg
    }

    /// Waits until the server's Trigger service is in the ROS graph (its
    /// `SS` liveliness token for this namespace) and, buffer-aware, until
    /// an image subscription is known.
    pub async fn wait_for_service(&self, timeout: Duration) -> Result<(), ClientError> {
        let name = rmw::mangle(&rmw::qualify(&self.cfg.namespace, "fusionloc/relocalize"));
        let deadline = Instant::now() + timeout;
        loop {
            let replies = self
                .session
                .liveliness()
                .get(format!("{}/{}/**", rmw::ADMIN_SPACE, self.cfg.domain))
                .timeout(Duration::from_secs(2))
                .await
                .map_err(terr)?;
            // Read every reply (dropping the receiver early makes Zenoh log errors).
            let mut found = false;
            while let Ok(r) = replies.recv_async().await {
                if let Ok(s) = r.result() {
                    let k = s.key_expr().as_str();
                    found |= k.contains("/SS/") && k.contains(&format!("/{name}/"));
                }
            }
            // A buffer-aware publisher also needs the image subscription.
            let channels = self
                .buffer_targets
                .as_ref()
                .is_none_or(|t| !t.lock().is_empty());
            if found && channels {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(ClientError::Timeout(timeout));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    fn attach(&self, p: &Pub) -> Vec<u8> {
        Attachment {
            sequence_number: p.seq.fetch_add(1, Ordering::Relaxed) + 1,
            source_timestamp: now_ns(),
            source_gid: p.gid,
        }
        .encode(self.cfg.layout)
    }

    /// Publishes the camera's JPEG/PNG bytes stamped `stamp_ns`.
    pub async fn publish_image(
        &self,
        stamp_ns: i64,
        data: &[u8],
        format: ImageFormat,
    ) -> Result<(), ClientError> {
        let m = msg::CompressedImage {
            header: msg::Header::new(stamp_ns, "camera"),
            format: match format {
                ImageFormat::Jpeg => "jpeg".into(),
                ImageFormat::Png => "png".into(),
            },
            data: data.to_vec(),
        };
        let bytes = cdr::encode(&m).map_err(terr)?;
        let Some(targets) = &self.buffer_targets else {
            return self
                .publish_raw(&self.image.key, bytes, Some(self.attach(&self.image)))
                .await;
        };
        // As rmw_zenoh 0.12's publish_buffer_aware: one put per distinct
        // channel (each with its own sequence number), none without a
        // discovered subscription.
        let keys: std::collections::BTreeSet<String> = targets.lock().values().cloned().collect();
        for key in keys {
            self.publish_raw(&key, bytes.clone(), Some(self.attach(&self.image)))
                .await?;
        }
        Ok(())
    }

    /// Buffer-aware mode: the channel keys images go to now (one per
    /// discovered image subscription); `None` in the plain mode.
    pub fn image_channels(&self) -> Option<Vec<String>> {
        self.buffer_targets
            .as_ref()
            .map(|t| t.lock().values().cloned().collect())
    }

    /// Publishes a scan stamped `stamp_ns` in frame `laser`.
    pub async fn publish_scan(&self, stamp_ns: i64, scan: &LaserScan) -> Result<(), ClientError> {
        let m = convert::scan_to_ros(scan, msg::Header::new(stamp_ns, "laser"), 0.1);
        let bytes = cdr::encode(&m).map_err(terr)?;
        self.publish_raw(&self.scan.key, bytes, Some(self.attach(&self.scan)))
            .await
    }

    /// The key the image topic is published on.
    pub fn image_key(&self) -> &str {
        &self.image.key
    }

    /// The key the scan topic is published on.
    pub fn scan_key(&self) -> &str {
        &self.scan.key
    }

    /// Any bytes on any key, with or without an attachment (tests of the
    /// server's error paths).
    pub async fn publish_raw(
        &self,
        key: &str,
        payload: Vec<u8>,
        attachment: Option<Vec<u8>>,
    ) -> Result<(), ClientError> {
        let mut put = self.session.put(key.to_string(), payload);
        if let Some(a) = attachment {
            put = put.attachment(a);
        }
        put.await.map_err(terr)
    }

    /// Calls `<ns>/fusionloc/relocalize` (std_srvs/srv/Trigger) as an
    /// rmw_zenoh client does: a `get` with the CDR request and an attachment.
    pub async fn call_relocalize(&self, timeout: Duration) -> Result<TriggerAnswer, ClientError> {
        let payload = cdr::encode(&msg::TriggerRequest::default()).map_err(terr)?;
        self.call_raw(&self.service_key.clone(), payload, timeout)
            .await
    }

    /// A Trigger call on `key` with any payload.
    pub async fn call_raw(
        &self,
        key: &str,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Result<TriggerAnswer, ClientError> {
        let sent = Attachment {
            sequence_number: self.client_seq.fetch_add(1, Ordering::Relaxed) + 1,
            source_timestamp: now_ns(),
            source_gid: self.client_gid,
        };
        let replies = self
            .session
            .get(key.to_string())
            .payload(payload)
            .attachment(sent.encode(self.cfg.layout))
            .target(zenoh::query::QueryTarget::AllComplete)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(timeout)
            .await
            .map_err(terr)?;
        let reply = tokio::time::timeout(timeout, replies.recv_async())
            .await
            .map_err(|_| ClientError::Timeout(timeout))?
            .map_err(|_| ClientError::Timeout(timeout))?;
        let sample = reply.result().map_err(|e| {
            ClientError::BadReply(format!(
                "error reply: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            ))
        })?;
        let response = cdr::decode::<msg::TriggerResponse>(&sample.payload().to_bytes())
            .map_err(|e| ClientError::BadReply(e.to_string()))?;
        let attachment = sample
            .attachment()
            .and_then(|a| Attachment::decode(&a.to_bytes()).ok());
        Ok(TriggerAnswer {
            response,
            attachment,
            sent,
        })
    }

    /// The next message on `<ns>/initialpose`, if one comes within `timeout`.
    pub async fn next_initialpose(&self, timeout: Duration) -> Option<ReceivedPose> {
        let mut rx = self.initialpose.lock().await;
        tokio::time::timeout(timeout, rx.recv())
            .await
            .ok()
            .flatten()
    }

    /// The next message on `<ns>/fusionloc/pose`, if one comes within `timeout`.
    pub async fn next_pose(&self, timeout: Duration) -> Option<ReceivedPose> {
        let mut rx = self.pose.lock().await;
        tokio::time::timeout(timeout, rx.recv())
            .await
            .ok()
            .flatten()
    }

    /// Messages already received on initialpose (without waiting).
    pub async fn drain_initialpose(&self) -> Vec<ReceivedPose> {
        let mut rx = self.initialpose.lock().await;
        let mut v = Vec::new();
        while let Ok(m) = rx.try_recv() {
            v.push(m);
        }
        v
    }

    pub async fn close(self) -> Result<(), ClientError> {
        self.session.close().await.map_err(terr)
    }
}

/// A simulated ROS 2 fleet run (`fusionloc robots --ros2`).
#[derive(Debug, Clone)]
pub struct Ros2FleetConfig {
    pub endpoints: Vec<String>,
    pub domain: u32,
    /// Robot `i` has namespace `<namespace_prefix><i>`.
    pub namespace_prefix: String,
    pub count: usize,
    /// Relocalizations per second per robot.
    pub rate_hz: f64,
    pub duration: Duration,
    pub timeout: Duration,
    pub layout: AttachmentLayout,
    /// How each robot joins: a client of `endpoints`, or rmw_zenoh nodes.
    pub session: RobotSession,
    /// Run the robots' own `rmw_zenohd`; every robot is then an rmw_zenoh
    /// node of that router and `endpoints` is not used.
    pub own_router: Option<OwnRouter>,
    /// Images as Rolling 0.12's buffer-aware publishers send them.
    pub buffer_aware: bool,
    /// Humble robots: keys carry `TypeHashNotSupported`.
    pub humble: bool,
}

impl Ros2FleetConfig {
    /// Sets what depends on the robots' rmw_zenoh release: the attachment
    /// layout, buffer-aware images, type hashes.
    pub fn as_release(&mut self, release: rmw::RmwRelease) {
        self.layout = release.attachment_layout();
        self.buffer_aware = release.buffer_aware_images();
        self.humble = release.without_type_hashes();
    }
}

/// The robots' own `rmw_zenohd` ([`rmw_zenohd_config`]).
#[derive(Debug, Clone)]
pub struct OwnRouter {
    /// Where it listens: an explicit port, e.g. `tcp/0.0.0.0:7447`.
    pub listen: String,
    /// Where it connects: a fleet router (on a robot:
    /// `ZENOH_CONFIG_OVERRIDE='connect/endpoints=[...]'`); empty when the
    /// server connects to it.
    pub connect: Vec<String>,
}

/// `tcp/0.0.0.0:7447` -> `tcp/127.0.0.1:7447` (`[::]` -> `[::1]`): where a
/// node on the same host reaches a router listening on every interface.
fn local_endpoint(listen: &str) -> String {
    listen
        .replacen("/0.0.0.0:", "/127.0.0.1:", 1)
        .replacen("/[::]:", "/[::1]:", 1)
}

/// What a ROS 2 fleet run measured.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Ros2FleetReport {
    pub robots: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    /// Trigger calls made.
    pub requests: usize,
    /// Calls answered success=true.
    pub ok: usize,
    /// Calls answered success=false, by the start of the message.
    pub failures: BTreeMap<String, usize>,
    /// Calls with no answer in time (or a transport error).
    pub errors: BTreeMap<String, usize>,
    /// success=true calls whose pose came on initialpose with the image's stamp.
    pub initialpose_received: usize,
    pub throughput_rps: f64,
    /// From publishing the image/scan pair to the Trigger response.
    pub latency: LatencySummary,
    /// initialpose pose vs the frame's ground truth.
    pub pose_error: PoseErrorSummary,
}

impl Ros2FleetReport {
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "{} ROS 2 robots x {:.2} Hz for {:.1} s: {} Trigger calls, {} ok, {} on initialpose, {:.2} calls/s\n",
            self.robots,
            self.rate_hz,
            self.duration_s,
            self.requests,
            self.ok,
            self.initialpose_received,
            self.throughput_rps
        );
        let l = &self.latency;
        s += &format!(
            "latency (pair published -> Trigger response) ms: p50 {:.1}  p95 {:.1}  p99 {:.1}  mean {:.1}  max {:.1}\n",
            l.p50_ms, l.p95_ms, l.p99_ms, l.mean_ms, l.max_ms
        );
        if self.pose_error.count > 0 {
            s += &format!(
                "pose error (initialpose vs truth): median {:.2} m / {:.1} deg, mean {:.2} m / {:.1} deg\n",
                self.pose_error.median_position_m,
                self.pose_error.median_orientation_deg,
                self.pose_error.mean_position_m,
                self.pose_error.mean_orientation_deg
            );
        }
        for (k, v) in self.failures.iter().chain(&self.errors) {
            s += &format!("  {k}: {v}\n");
        }
        s
    }
}

struct Call {
    latency: Duration,
    result: Result<(bool, String), String>,
    pose: Option<(Pose2, Option<Pose2>)>,
}

/// Runs the fleet: robot `i` replays `sequences[i % len]` at `rate_hz`; each
/// tick publishes the frame's image and scan (stamped now), calls the
/// Trigger service and, on success, waits for the pose on initialpose.
pub async fn run_ros2_fleet(
    cfg: &Ros2FleetConfig,
    sequences: &[Vec<FleetFrame>],
) -> Result<Ros2FleetReport, ClientError> {
    let sequences: Vec<&Vec<FleetFrame>> = sequences.iter().filter(|s| !s.is_empty()).collect();
    if sequences.is_empty() || cfg.count == 0 || cfg.rate_hz <= 0.0 {
        return Ok(Ros2FleetReport {
            robots: cfg.count,
            rate_hz: cfg.rate_hz,
            ..Default::default()
        });
    }
    // The robots' rmw_zenohd, when they bring their own.
    let (router, node_endpoints, session) = match &cfg.own_router {
        Some(OwnRouter { listen, connect }) => {
            if listen.ends_with(":0") {
                return Err(terr(format!(
                    "the robots' router needs an explicit port, not {listen}"
                )));
            }
            let r = zenoh::open(rmw_zenohd_config(std::slice::from_ref(listen), connect)?)
                .await
                .map_err(|e| terr(format!("starting the robots' rmw_zenohd on {listen}: {e}")))?;
            tracing::info!(listen = %listen, connect = ?connect, "robots' rmw_zenohd up");
            (Some(r), vec![local_endpoint(listen)], RobotSession::RmwNode)
        }
        None => (None, cfg.endpoints.clone(), cfg.session),
    };
    let mut robots = Vec::new();
    for i in 0..cfg.count {
        let mut rc = SimRobotConfig::new(cfg.domain, &format!("{}{i}", cfg.namespace_prefix));
        rc.layout = cfg.layout;
        rc.session = session;
        rc.buffer_aware = cfg.buffer_aware;
        rc.humble = cfg.humble;
        let r = SimRobot::connect(&node_endpoints, rc).await?;
        r.wait_for_service(Duration::from_secs(10))
            .await
            .map_err(|e| match e {
                ClientError::Timeout(t) => terr(format!(
                    "the server's {} did not appear in the ROS graph within {t:?}: it is not \
                     on this robot's Zenoh network (docs/ROS2.md, \"Nothing arrives\")",
                    rmw::qualify(&r.config().namespace, "fusionloc/relocalize")
                )),
                e => e,
            })?;
        robots.push(r);
    }
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let start = Instant::now();
    let end = start + cfg.duration;
    let mut tasks = Vec::new();
    for (i, robot) in robots.into_iter().enumerate() {
        let frames = sequences[i % sequences.len()].clone();
        let offset = period.mul_f64(i as f64 / cfg.count as f64);
        let timeout = cfg.timeout;
        tasks.push(tokio::spawn(async move {
            let mut out = Vec::new();
            let mut tick =
                tokio::time::interval_at(tokio::time::Instant::from_std(start + offset), period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut k = 0usize;
            loop {
                tick.tick().await;
                if Instant::now() >= end {
                    break;
                }
                let f = &frames[k % frames.len()];
                k += 1;
                let stamp = now_ns();
                let t0 = Instant::now();
                let sent = async {
                    robot.publish_scan(stamp, &f.scan).await?;
                    robot.publish_image(stamp, &f.image, f.format).await?;
                    robot.call_relocalize(timeout).await
                }
                .await;
                let latency = t0.elapsed();
                let mut pose = None;
                let result = match sent {
                    Ok(a) => {
                        if a.response.success {
                            // The pose went out before the response.
                            let want = msg::Time::from_nanos(stamp);
                            while let Some(p) = robot.next_initialpose(timeout).await {
                                if p.msg.header.stamp == want {
                                    pose =
                                        Some((convert::pose2_from_ros(&p.msg.pose.pose), f.truth));
                                    break;
                                }
                            }
                        }
                        Ok((a.response.success, a.response.message))
                    }
                    Err(e) => Err(super::fleet::error_name(&e)),
                };
                out.push(Call {
                    latency,
                    result,
                    pose,
                });
            }
            let _ = robot.close().await;
            out
        }));
    }
    let mut calls = Vec::new();
    for t in tasks {
        calls.extend(
            t.await
                .map_err(|e| ClientError::Transport(format!("robot task failed: {e}")))?,
        );
    }
    let elapsed = start.elapsed().as_secs_f64();
    if let Some(r) = router {
        let _ = r.close().await;
    }
    let mut rep = Ros2FleetReport {
        robots: cfg.count,
        rate_hz: cfg.rate_hz,
        duration_s: elapsed,
        requests: calls.len(),
        ..Default::default()
    };
    let mut lat = Vec::new();
    let mut pairs = Vec::new();
    for c in &calls {
        match &c.result {
            Ok((true, _)) => {
                rep.ok += 1;
                lat.push(c.latency);
            }
            Ok((false, m)) => {
                let head: String = m
                    .split([':', ' '])
                    .next()
                    .unwrap_or("")
                    .chars()
                    .take(40)
                    .collect();
                *rep.failures.entry(head).or_default() += 1;
            }
            Err(e) => *rep.errors.entry(e.clone()).or_default() += 1,
        }
        if let Some((p, truth)) = c.pose {
            rep.initialpose_received += 1;
            if let Some(t) = truth {
                pairs.push((p, t));
            }
        }
    }
    rep.throughput_rps = if elapsed > 0.0 {
        rep.ok as f64 / elapsed
    } else {
        0.0
    };
    rep.latency = summarize_latency(&lat);
    rep.pose_error = summarize_pose_errors(&pairs);
    Ok(rep)
}
