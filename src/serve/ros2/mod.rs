//! The ROS 2 side of the server: speaks rmw_zenoh's native wire format, so a
//! Nav2 robot on rmw_zenoh is relocalized with nothing of ours installed on
//! it (docs/ROS2.md).
//!
//! Per configured robot ([`Ros2Robot`]) the bridge, on the server's Zenoh
//! session:
//! - subscribes to the robot's `sensor_msgs/CompressedImage` and
//!   `sensor_msgs/LaserScan` topics (any type and hash in the key, so a
//!   wrong type or hash is counted and logged instead of silently unmatched)
//!   and keeps the latest pairs ([`pairing`]);
//! - serves `std_srvs/srv/Trigger` on `<ns>/fusionloc/relocalize` (a
//!   complete queryable): the latest pair enters the same
//!   [`Service`] as a decoded request ([`Decoded`] into
//!   [`Service::relocalize`]: limits, batching, per-site model, stats), and the answer goes out as
//!   `geometry_msgs/PoseWithCovarianceStamped` on `<ns>/initialpose` (OK
//!   only) and `<ns>/fusionloc/pose` (OK and LOW_CONFIDENCE), then as the
//!   Trigger response;
//! - optionally relocalizes on its own when `amcl_pose`'s covariance says
//!   AMCL is lost, at most once per interval;
//! - declares rmw_zenoh liveliness tokens (node, subscriptions, publishers,
//!   service) so `ros2 node/topic/service list` show it.
//!
//! Every publication and reply carries an rmw_zenoh attachment in the layout
//! the robot itself sends (both layouts are read). Sends go through the
//! per-robot outbox (`serve::outbox`), never on the async runtime. Nothing here reaches
//! the model or the batcher.

pub mod pairing;

pub use super::ros2_settings::{AttachmentChoice, AutoRelocalize, Ros2Robot, Ros2Settings};

use super::outbox::Outbox;
use super::request::{Decoded, EncodedImage, LocalizeRequest, ReplyStatus as Status};
use super::service::{Reply, Service};
use super::warn_limit::{truncate_for_log, WarnLimiter};
use crate::ros::msg::{self, RosMessage};
use crate::ros::rmw::{self, Attachment, AttachmentLayout, EntityKind, NodeIdentity};
use crate::ros::{cdr, convert, typehash};
use crate::sensor::ImageFormat;
use pairing::{PairBuffer, Stamped};
use parking_lot::Mutex;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use zenoh::bytes::ZBytes;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zenoh::Wait;

/// Relative name of the Trigger service in each robot's namespace.
pub const SERVICE_NAME: &str = "fusionloc/relocalize";
/// Relative name of the topic every answer (also LOW_CONFIDENCE) goes to.
pub const POSE_TOPIC: &str = "fusionloc/pose";
/// Relative name of AMCL's initial pose topic.
pub const INITIALPOSE_TOPIC: &str = "initialpose";
/// Default node name of the server in each robot's namespace.
pub const DEFAULT_NODE_NAME: &str = "fusionloc";

#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid [ros2] settings: {0}")]
    Config(String),
    #[error(transparent)]
    TypeHash(#[from] typehash::TypeHashError),
}

fn zerr(e: impl std::fmt::Display) -> Ros2Error {
    Ros2Error::Zenoh(e.to_string())
}

/// Name of this transport in the service's transport event counters.
pub const TRANSPORT: &str = "ros2";

/// What happened on the ROS 2 side, by outcome (`image`, `scan`,
/// `malformed_cdr`, `wrong_type`, `wrong_type_hash`, `bad_attachment`,
/// `no_pair`, `pair_too_far_apart`, `stale_pair`, `service_call`,
/// `auto_relocalize`, `relocalize_failed`, `low_confidence`,
/// `initialpose_published`, `pose_published`, ...), kept in the service's
/// transport event counters (so `/metrics` shows them as
/// `fusionloc_transport_events_total{transport="ros2",event=...}`).
pub struct Ros2Counters {
    service: Arc<Service>,
}

impl Ros2Counters {
    fn add(&self, what: &'static str) {
        self.service.count_transport_event(TRANSPORT, what);
    }

    pub fn get(&self, what: &str) -> u64 {
        self.service
            .transport_events()
            .into_iter()
            .find(|(t, e, _)| t == TRANSPORT && e == what)
            .map_or(0, |(_, _, n)| n)
    }

    pub fn snapshot(&self) -> BTreeMap<String, u64> {
        self.service
            .transport_events()
            .into_iter()
            .filter(|(t, _, _)| t == TRANSPORT)
            .map(|(_, e, n)| (e, n))
            .collect()
    }
}

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// How the server's session joined Zenoh, for the diagnoses of
/// [`Ros2Bridge::warn_if_silent`].
#[derive(Debug, Clone, Default)]
pub struct Ros2Network {
    /// `peer`, `client` or `router`.
    pub mode: String,
    /// The endpoints the session connects to.
    pub connect: Vec<String>,
}

impl Ros2Network {
    /// The setup docs/ROS2.md warns about: a peer connected to a router.
    /// An rmw_zenohd router runs with failover brokering off and forwards
    /// nothing between two peers, and the robot's nodes are peers that
    /// listen on the robot's loopback only: such a server meets them only
    /// when it runs on the robot itself.
    pub fn misconfiguration(&self) -> Option<String> {
        (self.mode == "peer" && !self.connect.is_empty()).then(|| {
            format!(
                "the server is a Zenoh peer connected to {:?}: an rmw_zenohd router forwards nothing between peers (failover brokering is off), so on another host the robots' ROS nodes and this server never meet; run it as a client of that router (--zenoh-mode client), docs/ROS2.md",
                self.connect
            )
        })
    }

    fn silent_robot(&self, namespace: &str, domain: u32, after: Duration) -> String {
        let mut m = format!(
            "nothing from ROS 2 robot {namespace} (domain {domain}) arrived within {} s: no image, scan or service call",
            after.as_secs()
        );
        match self.misconfiguration() {
            Some(w) => m += &format!("; {w}"),
            None if self.connect.is_empty() => m += "; the server connects nowhere: it meets the robot only if the robot's rmw_zenohd connects to it (docs/ROS2.md)",
            None => m += &format!(
                "; check that {:?} is the robot's (or the fleet's) router, that the robot's ROS_DOMAIN_ID is {domain} and its namespace {namespace} (docs/ROS2.md, \"Nothing arrives\")",
                self.connect
            ),
        }
        m
    }
}

/// A topic this node publishes on: key, GID and sequence numbers.
struct RosPub {
    key: String,
    gid: [u8; 16],
    seq: AtomicI64,
}

impl RosPub {
    fn next_attachment(&self) -> Attachment {
        Attachment {
            sequence_number: self.seq.fetch_add(1, Ordering::Relaxed) + 1,
            source_timestamp: now_ns(),
            source_gid: self.gid,
        }
    }
}

/// A topic this node reads: its fully qualified name, expected type and hash.
#[derive(Clone)]
struct Expect {
    name: String,
    dds_type: String,
    hash: String,
}

/// One robot's state.
struct RobotLink {
    cfg: Ros2Robot,
    robot_id: String,
    image: Expect,
    scan: Expect,
    amcl: Option<Expect>,
    service: Expect,
    /// Received CDR payloads (header checked), decoded when a pair is used.
    pairs: Mutex<PairBuffer<ZBytes>>,
    /// Layout of the robot's last publication: 0 none seen, 1 compact, 2 labelled.
    seen_layout: AtomicU8,
    initialpose: RosPub,
    pose: RosPub,
    last_auto: Mutex<Option<Instant>>,
    auto_running: AtomicBool,
    next_request_id: AtomicU64,
    /// Publications and calls received from the robot (of any type).
    arrivals: AtomicU64,
}

impl RobotLink {
    /// The layout to write on this robot's topics.
    fn layout(&self) -> AttachmentLayout {
        if let Some(l) = self.cfg.attachment.fixed() {
            return l;
        }
        match self.seen_layout.load(Ordering::Relaxed) {
            2 => AttachmentLayout::Labelled,
            _ => AttachmentLayout::Compact,
        }
    }

    fn saw_layout(&self, l: AttachmentLayout) {
        let v = match l {
            AttachmentLayout::Compact => 1,
            AttachmentLayout::Labelled => 2,
        };
        self.seen_layout.store(v, Ordering::Relaxed);
    }
}

/// What the callbacks share.
#[derive(Clone)]
struct Ctx {
    service: Arc<Service>,
    session: zenoh::Session,
    outbox: Arc<Outbox>,
    counters: Arc<Ros2Counters>,
    warn: Arc<WarnLimiter>,
    runtime: tokio::runtime::Handle,
}

/// The running ROS 2 side (see the module doc). Keep it alive while serving.
pub struct Ros2Bridge {
    ctx: Ctx,
    robots: Vec<Arc<RobotLink>>,
    tokens: Mutex<Vec<LivelinessToken>>,
    subscribers: Mutex<Vec<Subscriber<()>>>,
    queryables: Mutex<Vec<Queryable<()>>>,
}

fn expect(domain_ns: &Ros2Robot, rel: &str, type_name: &str) -> Result<Expect, Ros2Error> {
    let hash = if domain_ns.humble {
        typehash::HASH_NOT_SUPPORTED.to_string()
    } else {
        typehash::rihs01(type_name)?
    };
    Ok(Expect {
        name: rmw::qualify(&domain_ns.namespace, rel),
        dds_type: msg::dds_type_name(type_name),
        hash,
    })
}

impl Ros2Bridge {
    /// Declares every configured robot's subscriptions, service, publishers
    /// and liveliness tokens on `session` (the server's). Must be called
    /// inside a tokio runtime; request handling runs on it.
    pub async fn start(
        service: Arc<Service>,
        session: zenoh::Session,
        settings: &Ros2Settings,
    ) -> Result<Self, Ros2Error> {
        settings.validate().map_err(Ros2Error::Config)?;
        let runtime = tokio::runtime::Handle::current();
        let ctx = Ctx {
            outbox: Outbox::new(
                service.limits().max_queued_replies_per_robot,
                service.reply_counters().clone(),
                runtime.clone(),
            ),
            counters: Arc::new(Ros2Counters {
                service: service.clone(),
            }),
            service,
            session,
            warn: Arc::new(WarnLimiter::new(Duration::from_secs(10))),
            runtime,
        };
        let bridge = Self {
            ctx,
            robots: Vec::new(),
            tokens: Mutex::new(Vec::new()),
            subscribers: Mutex::new(Vec::new()),
            queryables: Mutex::new(Vec::new()),
        };
        let node_name = settings
            .node_name
            .clone()
            .unwrap_or_else(|| DEFAULT_NODE_NAME.into());
        let zid = bridge.ctx.session.zid().to_string();
        let mut next_id = 0u64;
        let mut robots = Vec::new();
        for r in &settings.robots {
            let link = bridge
                .declare_robot(r, &node_name, &zid, &mut next_id)
                .await?;
            tracing::info!(
                domain = r.domain,
                namespace = %rmw::normalize_namespace(&r.namespace),
                site = %r.site,
                image = %link.image.name,
                scan = %link.scan.name,
                service = %link.service.name,
                attachment = ?r.attachment,
                humble = r.humble,
                "ROS 2 robot served"
            );
            robots.push(link);
        }
        Ok(Self { robots, ..bridge })
    }

    async fn declare_robot(
        &self,
        r: &Ros2Robot,
        node_name: &str,
        zid: &str,
        next_id: &mut u64,
    ) -> Result<Arc<RobotLink>, Ros2Error> {
        let mut id = || {
            let v = *next_id;
            *next_id += 1;
            v
        };
        let node = NodeIdentity {
            domain: r.domain,
            zid: zid.to_string(),
            node_id: id(),
            namespace: rmw::normalize_namespace(&r.namespace),
            name: node_name.to_string(),
        };
        let image = expect(r, &r.image_topic, msg::CompressedImage::TYPE_NAME)?;
        let scan = expect(r, &r.scan_topic, msg::LaserScan::TYPE_NAME)?;
        let amcl = match &r.auto_relocalize {
            Some(a) => Some(expect(
                r,
                &a.topic,
                msg::PoseWithCovarianceStamped::TYPE_NAME,
            )?),
            None => None,
        };
        let service = expect(r, SERVICE_NAME, "std_srvs/srv/Trigger")?;
        let initialpose_t = expect(
            r,
            INITIALPOSE_TOPIC,
            msg::PoseWithCovarianceStamped::TYPE_NAME,
        )?;
        let pose_t = expect(r, POSE_TOPIC, msg::PoseWithCovarianceStamped::TYPE_NAME)?;

        let mut tokens = vec![node.node_token()];
        let mut entity_with = |kind: EntityKind, e: &Expect, id: u64, backends: Option<&str>| {
            let mut t = node.entity_token(
                id,
                kind,
                &e.name,
                &e.dds_type,
                &e.hash,
                rmw::QOS_RELIABLE_VOLATILE_DEPTH_10,
            );
            if let Some(b) = backends {
                t = format!("{t}/{b}");
            }
            tokens.push(t.clone());
            t
        };
        // The image subscription says it takes CPU buffers, so that a
        // Rolling 0.12 / Lyrical 0.10.5 publisher (buffer-aware for
        // CompressedImage) sends it the images on `<key>/_buf_cpu`; older
        // releases ignore the 14th chunk.
        let image_token = entity_with(
            EntityKind::Subscription,
            &image,
            id(),
            Some(rmw::BACKENDS_CPU),
        );
        let image_gid = rmw::gid_hex(&rmw::gid_of(&image_token));
        let mut entity = |kind: EntityKind, e: &Expect, id: u64| entity_with(kind, e, id, None);
        entity(EntityKind::Subscription, &scan, id());
        if let Some(a) = &amcl {
            entity(EntityKind::Subscription, a, id());
        }
        entity(EntityKind::ServiceServer, &service, id());
        let publisher = |e: &Expect, token: String| RosPub {
            key: rmw::data_key(r.domain, &e.name, &e.dds_type, &e.hash),
            gid: rmw::gid_of(&token),
            seq: AtomicI64::new(0),
        };
        let t = entity(EntityKind::Publisher, &initialpose_t, id());
        let initialpose = publisher(&initialpose_t, t);
        let t = entity(EntityKind::Publisher, &pose_t, id());
        let pose = publisher(&pose_t, t);

        let link = Arc::new(RobotLink {
            robot_id: r.robot_id(),
            cfg: r.clone(),
            image,
            scan,
            amcl,
            service,
            pairs: Mutex::new(PairBuffer::default()),
            seen_layout: AtomicU8::new(0),
            initialpose,
            pose,
            last_auto: Mutex::new(None),
            auto_running: AtomicBool::new(false),
            next_request_id: AtomicU64::new(1),
            arrivals: AtomicU64::new(0),
        });

        // Any type and hash on the topic's name: mismatches are counted.
        let any = |e: &Expect| rmw::data_key(r.domain, &e.name, "*", "*");
        // Images also on the buffer-aware channels a Rolling 0.12 publisher
        // uses for this subscription (the CPU one, and its own by GID).
        let image_keys = [
            any(&link.image),
            rmw::Channel::BufCpu.key(&any(&link.image)),
            rmw::Channel::Buf(image_gid).key(&any(&link.image)),
        ];
        let mut subs = Vec::new();
        for (key, kind) in image_keys
            .into_iter()
            .map(|k| (k, Topic::Image))
            .chain([(any(&link.scan), Topic::Scan)])
            .chain(link.amcl.as_ref().map(|a| (any(a), Topic::Amcl)))
        {
            let (ctx, l) = (self.ctx.clone(), link.clone());
            let s = self
                .ctx
                .session
                .declare_subscriber(key)
                .callback(move |sample: Sample| on_topic(&ctx, &l, kind, sample))
                .await
                .map_err(zerr)?;
            subs.push(s);
        }
        let (ctx, l) = (self.ctx.clone(), link.clone());
        let q = self
            .ctx
            .session
            .declare_queryable(any(&link.service))
            .complete(true)
            .callback(move |query: Query| {
                let (ctx, l) = (ctx.clone(), l.clone());
                ctx.runtime.clone().spawn(on_call(ctx, l, query));
            })
            .await
            .map_err(zerr)?;
        let mut declared = Vec::new();
        for t in tokens {
            declared.push(
                self.ctx
                    .session
                    .liveliness()
                    .declare_token(t)
                    .await
                    .map_err(zerr)?,
            );
        }
        self.tokens.lock().extend(declared);
        self.subscribers.lock().extend(subs);
        self.queryables.lock().push(q);
        Ok(link)
    }

    /// After `after`, logs a warning for each robot from which nothing (no
    /// publication, no call) has arrived, with what to check given how the
    /// server joined Zenoh (`network`), and counts it as `silent_robot`.
    pub fn warn_if_silent(&self, after: Duration, network: Ros2Network) {
        let robots = self.robots.clone();
        let counters = self.ctx.counters.clone();
        self.ctx.runtime.spawn(async move {
            tokio::time::sleep(after).await;
            for r in robots {
                if r.arrivals.load(Ordering::Relaxed) == 0 {
                    counters.add("silent_robot");
                    let ns = rmw::normalize_namespace(&r.cfg.namespace);
                    tracing::warn!(robot = %r.robot_id, "{}", network.silent_robot(&ns, r.cfg.domain, after));
                }
            }
        });
    }

    /// Outcome counts since start.
    pub fn counters(&self) -> &Arc<Ros2Counters> {
        &self.ctx.counters
    }

    /// (domain, namespace, site) of each served robot.
    pub fn robots(&self) -> Vec<(u32, String, String)> {
        self.robots
            .iter()
            .map(|r| {
                (
                    r.cfg.domain,
                    rmw::normalize_namespace(&r.cfg.namespace),
                    r.cfg.site.clone(),
                )
            })
            .collect()
    }

    /// Withdraws the liveliness tokens (the ROS graph sees the node leave)
    /// and the declarations. Call before the server's shutdown.
    pub async fn shutdown(&self) {
        let tokens = std::mem::take(&mut *self.tokens.lock());
        for t in tokens {
            let _ = t.undeclare().await;
        }
        let subs = std::mem::take(&mut *self.subscribers.lock());
        for s in subs {
            let _ = s.undeclare().await;
        }
        let qs = std::mem::take(&mut *self.queryables.lock());
        for q in qs {
            let _ = q.undeclare().await;
        }
    }
}

#[derive(Clone, Copy, Debug)]
enum Topic {
    Image,
    Scan,
    Amcl,
}

/// Checks a received key's type and hash against what the topic expects.
fn check_key(ctx: &Ctx, key: &str, e: &Expect) -> bool {
    let (ty, hash) = match rmw::parse_data_key(key) {
        Ok(k) => (k.dds_type, k.hash),
        Err(_) => {
            ctx.counters.add("wrong_type");
            return false;
        }
    };
    if ty != e.dds_type {
        ctx.counters.add("wrong_type");
        if let Some(suppressed) = ctx.warn.allow("ros2-wrong-type") {
            tracing::warn!(topic = %e.name, got = %truncate_for_log(ty, 96), want = %e.dds_type, suppressed, "ROS 2 message of the wrong type ignored");
        }
        return false;
    }
    if hash == typehash::HASH_NOT_SUPPORTED && e.hash != hash {
        // A Humble robot: its data is fine, but it will not match our
        // publications unless the robot is configured `humble = true`.
        ctx.counters.add("humble_hash_seen");
        if let Some(suppressed) = ctx.warn.allow("ros2-humble") {
            tracing::warn!(topic = %e.name, suppressed, "robot sends TypeHashNotSupported (Humble): set humble = true for it, or its initialpose subscription will not match ours");
        }
    }
    if hash != e.hash && hash != typehash::HASH_NOT_SUPPORTED {
        ctx.counters.add("wrong_type_hash");
        if let Some(suppressed) = ctx.warn.allow("ros2-wrong-hash") {
            tracing::warn!(topic = %e.name, got = %truncate_for_log(hash, 96), want = %e.hash, suppressed, "ROS 2 message with another definition of its type (type hash differs) ignored");
        }
        return false;
    }
    true
}

fn malformed(ctx: &Ctx, what: &str, e: &cdr::CdrError) {
    ctx.counters.add("malformed_cdr");
    if let Some(suppressed) = ctx.warn.allow("ros2-malformed") {
        tracing::warn!(topic = %what, error = %e, suppressed, "malformed CDR message ignored");
    }
}

/// A publication on one of the robot's topics (runs on Zenoh's thread:
/// decodes and stores, nothing slow).
fn on_topic(ctx: &Ctx, link: &Arc<RobotLink>, kind: Topic, sample: Sample) {
    link.arrivals.fetch_add(1, Ordering::Relaxed);
    let e = match kind {
        Topic::Image => &link.image,
        Topic::Scan => &link.scan,
        Topic::Amcl => match &link.amcl {
            Some(a) => a,
            None => return,
        },
    };
    if !check_key(ctx, sample.key_expr().as_str(), e) {
        return;
    }
    match sample
        .attachment()
        .map(|a| Attachment::decode(&a.to_bytes()))
    {
        Some(Ok((_, layout))) => link.saw_layout(layout),
        Some(Err(_)) | None => {
            // rmw_zenoh itself drops such samples; the data is still usable.
            ctx.counters.add("bad_attachment");
            if let Some(suppressed) = ctx.warn.allow("ros2-attachment") {
                tracing::warn!(topic = %e.name, suppressed, "publication without a readable rmw_zenoh attachment");
            }
        }
    }
    let payload = sample.payload();
    let received = Instant::now();
    match kind {
        // Images and scans: only the header now (the robot publishes far
        // more often than it relocalizes); the body is decoded when used.
        Topic::Image | Topic::Scan => match cdr::decode::<msg::HeaderOnly>(&payload.to_bytes()) {
            Ok(h) => {
                let m = Stamped {
                    stamp_ns: h.header.stamp.to_nanos(),
                    received,
                    msg: payload.clone(),
                    wire_bytes: payload.len(),
                };
                if matches!(kind, Topic::Image) {
                    ctx.counters.add("image");
                    link.pairs.lock().push_image(m);
                } else {
                    ctx.counters.add("scan");
                    link.pairs.lock().push_scan(m);
                }
            }
            Err(err) => malformed(ctx, &e.name, &err),
        },
        Topic::Amcl => match cdr::decode::<msg::PoseWithCovarianceStamped>(&payload.to_bytes()) {
            Ok(m) => on_amcl(ctx, link, &m),
            Err(err) => malformed(ctx, &e.name, &err),
        },
    }
}

/// AMCL's estimate: relocalize when its covariance passes the thresholds.
fn on_amcl(ctx: &Ctx, link: &Arc<RobotLink>, m: &msg::PoseWithCovarianceStamped) {
    ctx.counters.add("amcl_pose");
    let Some(a) = &link.cfg.auto_relocalize else {
        return;
    };
    let c = &m.pose.covariance.0;
    let (xy, yaw) = (c[0] + c[7], c[35]);
    // NaN compares false: a broken estimate also counts as lost.
    let lost = !(xy <= a.xy_trace_above && yaw <= a.yaw_variance_above);
    if !lost {
        return;
    }
    {
        let mut last = link.last_auto.lock();
        let interval = Duration::from_secs_f64(a.min_interval_s);
        if last.is_some_and(|t| t.elapsed() < interval)
            || link.auto_running.swap(true, Ordering::AcqRel)
        {
            return;
        }
        *last = Some(Instant::now());
    }
    ctx.counters.add("auto_relocalize");
    tracing::info!(robot = %link.robot_id, xy_trace = xy, yaw_variance = yaw, "AMCL looks lost: relocalizing");
    let (ctx, link) = (ctx.clone(), link.clone());
    ctx.runtime.clone().spawn(async move {
        let outcome = relocalize(&ctx, &link).await;
        let (success, message) = outcome.text();
        tracing::info!(robot = %link.robot_id, success, message = %message, "automatic relocalization");
        outcome.send(&ctx, &link, None);
        link.auto_running.store(false, Ordering::Release);
    });
}

/// What one relocalization produced: messages to publish and the answer.
struct Outcome {
    success: bool,
    message: String,
    /// CDR of the PoseWithCovarianceStamped to publish, and whether it also
    /// goes to initialpose.
    pose: Option<(Vec<u8>, bool)>,
    /// Holds the service's admission until everything is sent.
    reply: Option<Reply>,
}

impl Outcome {
    fn failed(message: String) -> Self {
        Self {
            success: false,
            message,
            pose: None,
            reply: None,
        }
    }

    fn text(&self) -> (bool, String) {
        (self.success, self.message.clone())
    }

    /// Publishes the pose (initialpose first), then sends `respond` (the
    /// Trigger response), all from the robot's outbox queue.
    fn send(
        self,
        ctx: &Ctx,
        link: &Arc<RobotLink>,
        respond: Option<Box<dyn FnOnce() + Send + 'static>>,
    ) {
        let layout = link.layout();
        let mut puts = Vec::new();
        if let Some((bytes, to_initialpose)) = &self.pose {
            if *to_initialpose {
                puts.push((
                    link.initialpose.key.clone(),
                    bytes.clone(),
                    link.initialpose.next_attachment().encode(layout),
                    "initialpose_published",
                ));
            }
            puts.push((
                link.pose.key.clone(),
                bytes.clone(),
                link.pose.next_attachment().encode(layout),
                "pose_published",
            ));
        }
        if puts.is_empty() && respond.is_none() {
            return;
        }
        let (session, counters, warn) =
            (ctx.session.clone(), ctx.counters.clone(), ctx.warn.clone());
        let robot = link.robot_id.clone();
        let reply = self.reply;
        ctx.outbox.submit(
            &link.cfg.site,
            &format!("ros2:{robot}"),
            Box::new(move || {
                for (key, bytes, att, what) in puts {
                    match session
                        .put(key, bytes)
                        .attachment(att)
                        .congestion_control(CongestionControl::Drop)
                        .wait()
                    {
                        Ok(()) => counters.add(what),
                        Err(e) => {
                            if warn.allow("ros2-publish").is_some() {
                                tracing::warn!(robot = %robot, error = %e, "cannot publish pose");
                            }
                        }
                    }
                }
                if let Some(r) = respond {
                    r();
                }
                drop(reply);
            }),
        );
    }
}

/// The 6x6 ROS covariance (x, y, z, roll, pitch, yaw) of a 3x3 (x, y, θ)
/// one; z, roll and pitch rows stay 0.
fn covariance6(c3: &[[f64; 3]; 3]) -> msg::Covariance {
    let idx = [0usize, 1, 5];
    let mut c = [0.0; 36];
    for (i, ri) in idx.iter().enumerate() {
        for (j, cj) in idx.iter().enumerate() {
            c[ri * 6 + cj] = c3[i][j];
        }
    }
    msg::Covariance(c)
}

/// 2σ of the position: twice the square root of the xy block's larger eigenvalue, metres.
fn two_sigma_m(c: &msg::Covariance) -> f64 {
    let (a, b, d) = (c.0[0], c.0[1], c.0[7]);
    let l = (a + d) / 2.0 + (((a - d) / 2.0).powi(2) + b * b).sqrt();
    2.0 * l.max(0.0).sqrt()
}

/// Image format of a CompressedImage: its `format` field, else the bytes' signature.
fn image_format(m: &msg::CompressedImage) -> Option<ImageFormat> {
    let f = m.format.to_ascii_lowercase();
    if f.contains("png") || m.data.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(ImageFormat::Png)
    } else if f.contains("jpeg") || f.contains("jpg") || m.data.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageFormat::Jpeg)
    } else {
        None
    }
}

/// Relocalizes the robot with its latest pair through the service core.
async fn relocalize(ctx: &Ctx, link: &Arc<RobotLink>) -> Outcome {
    let cfg = &link.cfg;
    let pair = link.pairs.lock().latest_pair(
        Duration::from_millis(cfg.pair_tolerance_ms),
        Duration::from_millis(cfg.max_pair_age_ms),
        Instant::now(),
        (&link.image.name, &link.scan.name),
    );
    let (image, scan) = match pair {
        Ok(p) => p,
        Err(e) => {
            ctx.counters.add(e.code());
            tracing::info!(robot = %link.robot_id, reason = %e, "no pair to relocalize with");
            return Outcome::failed(e.to_string());
        }
    };
    let decoded = cdr::decode::<msg::CompressedImage>(&image.msg.to_bytes())
        .map_err(|e| (&link.image.name, e))
        .and_then(|i| {
            cdr::decode::<msg::LaserScan>(&scan.msg.to_bytes())
                .map(|s| (i, s))
                .map_err(|e| (&link.scan.name, e))
        });
    let (image_msg, scan_msg) = match decoded {
        Ok(v) => v,
        Err((topic, e)) => {
            malformed(ctx, topic, &e);
            return Outcome::failed(format!("malformed message on {topic}: {e}"));
        }
    };
    let Some(format) = image_format(&image_msg) else {
        ctx.counters.add("unsupported_image_format");
        return Outcome::failed(format!(
            "image format {:?} is neither jpeg nor png",
            truncate_for_log(&image_msg.format, 64)
        ));
    };
    let request = LocalizeRequest {
        request_id: link.next_request_id.fetch_add(1, Ordering::Relaxed),
        site_id: cfg.site.clone(),
        robot_id: link.robot_id.clone(),
        stamp_ns: image.stamp_ns.max(0) as u64,
        image: Some(Ok(EncodedImage {
            format: Some(format),
            data: image_msg.data,
        })),
        scan: Some(Ok(convert::scan_from_ros(&scan_msg))),
        // Within the robot's query timeout (settings: reply_within_ms).
        deadline_ms: Some(cfg.reply_within_ms.min(u32::MAX as u64) as u32),
    };
    // The service's deadline covers a cold start and the queues; a forward
    // pass already under way is not cut by it, so the call's reply is bounded
    // here too: the robot's client gives up after its query timeout, and an
    // answer after that is lost to it.
    let budget = Duration::from_millis(cfg.reply_within_ms);
    let reply = match tokio::time::timeout(
        budget,
        ctx.service.relocalize(
            Decoded {
                request,
                wire_bytes: image.wire_bytes + scan.wire_bytes,
            },
            &cfg.site,
            &link.robot_id,
        ),
    )
    .await
    {
        Ok(reply) => reply,
        Err(_) => {
            ctx.counters.add("reply_deadline");
            return Outcome::failed(format!(
                "{}: no answer within reply_within_ms = {} ms (the robot's query timeout is 10 s on the oldest releases)",
                Status::DeadlineExceeded.code_name(),
                cfg.reply_within_ms
            ));
        }
    };
    let r = &reply.answer;
    let status = r.status;
    let low = status == Status::LowConfidence;
    let pose = match r.pose {
        Some(p) if status.has_pose() => p,
        _ => {
            ctx.counters.add("relocalize_failed");
            return Outcome {
                success: false,
                message: format!("{}: {}", status.code_name(), r.message),
                pose: None,
                reply: Some(reply),
            };
        }
    };
    let covariance = match &r.spread {
        Some(s) => covariance6(&s.covariance),
        None => {
            let [vx, vy, vt] = cfg.default_covariance;
            covariance6(&[[vx, 0.0, 0.0], [0.0, vy, 0.0], [0.0, 0.0, vt]])
        }
    };
    let m = msg::PoseWithCovarianceStamped {
        header: msg::Header {
            stamp: msg::Time::from_nanos(image.stamp_ns),
            frame_id: cfg.map_frame.clone(),
        },
        pose: msg::PoseWithCovariance {
            pose: convert::pose_to_ros(&pose),
            covariance,
        },
    };
    let finite = [pose.x, pose.y, pose.theta]
        .iter()
        .chain(covariance.0.iter())
        .all(|v| v.is_finite());
    if !finite {
        ctx.counters.add("non_finite_pose");
        return Outcome {
            success: false,
            message: "the model answered a non-finite pose or covariance".into(),
            pose: None,
            reply: Some(reply),
        };
    }
    let bytes = match cdr::encode(&m) {
        Ok(b) => b,
        Err(e) => {
            return Outcome {
                success: false,
                message: e.to_string(),
                pose: None,
                reply: Some(reply),
            }
        }
    };
    let text = format!(
        "x={:.3} y={:.3} θ={:.3}, 2σ={:.2} m (model {})",
        pose.x,
        pose.y,
        pose.theta,
        two_sigma_m(&covariance),
        r.model_version
            .as_ref()
            .map(|v| v.to_string())
            .unwrap_or_default()
    );
    if low {
        ctx.counters.add("low_confidence");
        return Outcome {
            success: false,
            message: format!(
                "LOW_CONFIDENCE: {text}; published on {} only, not on initialpose ({})",
                POSE_TOPIC, r.message
            ),
            pose: Some((bytes, false)),
            reply: Some(reply),
        };
    }
    Outcome {
        success: true,
        message: text,
        pose: Some((bytes, true)),
        reply: Some(reply),
    }
}

/// A call of `<ns>/fusionloc/relocalize`: exactly one Trigger response.
async fn on_call(ctx: Ctx, link: Arc<RobotLink>, query: Query) {
    link.arrivals.fetch_add(1, Ordering::Relaxed);
    ctx.counters.add("service_call");
    let key = query.key_expr().as_str().to_string();
    let (type_ok, hash_ok) = match rmw::parse_data_key(&key) {
        Ok(k) if k.channel == rmw::Channel::Base => (
            k.dds_type == link.service.dds_type,
            k.hash == link.service.hash || k.hash == typehash::HASH_NOT_SUPPORTED,
        ),
        // A buffer channel or no data key: not a Trigger call.
        _ => (false, false),
    };
    if !type_ok {
        // Not a Trigger call: a Trigger response would not parse there.
        ctx.counters.add("wrong_type");
        if let Some(suppressed) = ctx.warn.allow("ros2-wrong-service-type") {
            tracing::warn!(key = %truncate_for_log(&key, 160), suppressed, "service call of another type answered with an error");
        }
        let text = format!("{} is a std_srvs/srv/Trigger service", link.service.name);
        ctx.outbox.submit(
            &link.cfg.site,
            &format!("ros2:{}", link.robot_id),
            Box::new(move || {
                let _ = query.reply_err(text).wait();
            }),
        );
        return;
    }
    let (request_att, layout) = match query
        .attachment()
        .map(|a| Attachment::decode(&a.to_bytes()))
    {
        Some(Ok((a, l))) => (Some(a), l),
        _ => {
            ctx.counters.add("bad_attachment");
            (None, link.layout())
        }
    };
    let payload = query.payload().map(|p| p.to_bytes().into_owned());
    let outcome = if !hash_ok {
        ctx.counters.add("wrong_type_hash");
        Outcome::failed(format!(
            "type hash of the call differs from std_srvs/srv/Trigger's {}",
            link.service.hash
        ))
    } else {
        match cdr::decode::<msg::TriggerRequest>(payload.as_deref().unwrap_or_default()) {
            Err(e) => {
                malformed(&ctx, &link.service.name, &e);
                Outcome::failed(format!("malformed Trigger request: {e}"))
            }
            Ok(_) => relocalize(&ctx, &link).await,
        }
    };
    let response = msg::TriggerResponse {
        success: outcome.success,
        message: outcome.message.clone(),
    };
    if !outcome.success {
        tracing::debug!(robot = %link.robot_id, message = %response.message, "Trigger answered success=false");
    }
    let bytes = match cdr::encode(&response) {
        Ok(b) => b,
        Err(e) => {
            tracing::error!(error = %e, "cannot encode a Trigger response");
            let text = e.to_string();
            let respond = Box::new(move || {
                let _ = query.reply_err(text).wait();
            });
            outcome.send(&ctx, &link, Some(respond));
            return;
        }
    };
    // A reply echoes the request's sequence number and client GID.
    let att = Attachment {
        sequence_number: request_att.map_or(0, |a| a.sequence_number),
        source_timestamp: now_ns(),
        source_gid: request_att.map_or([0; 16], |a| a.source_gid),
    }
    .encode(layout);
    let warn = ctx.warn.clone();
    let respond = Box::new(move || {
        if let Err(e) = query
            .reply(query.key_expr().clone(), bytes)
            .attachment(att)
            .wait()
        {
            if warn.allow("ros2-reply").is_some() {
                tracing::warn!(error = %e, "cannot send Trigger response");
            }
        }
    });
    outcome.send(&ctx, &link, Some(respond));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covariance_lands_where_amcl_reads_it() {
        let c = covariance6(&[
            [0.04, 0.01, 0.002],
            [0.01, 0.09, 0.003],
            [0.002, 0.003, 0.25],
        ]);
        assert_eq!((c.0[0], c.0[1], c.0[6], c.0[7]), (0.04, 0.01, 0.01, 0.09));
        assert_eq!(c.0[35], 0.25);
        assert_eq!(
            (c.0[5], c.0[30], c.0[11], c.0[31]),
            (0.002, 0.002, 0.003, 0.003)
        );
        assert_eq!(c.0[14], 0.0);
        let d = covariance6(&[[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [0.0, 0.0, 0.1]]);
        assert!((two_sigma_m(&d) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn image_formats_from_the_field_or_the_bytes() {
        let m = |f: &str, d: &[u8]| msg::CompressedImage {
            format: f.into(),
            data: d.to_vec(),
            ..Default::default()
        };
        assert_eq!(
            image_format(&m("bgr8; jpeg compressed bgr8", b"")),
            Some(ImageFormat::Jpeg)
        );
        assert_eq!(image_format(&m("png", b"")), Some(ImageFormat::Png));
        assert_eq!(
            image_format(&m("", &[0xFF, 0xD8, 0xFF, 0])),
            Some(ImageFormat::Jpeg)
        );
        assert_eq!(image_format(&m("rgb8", b"raw")), None);
    }
}
