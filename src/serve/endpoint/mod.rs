//! The Zenoh side of the service: the request subscriber, the relocalize
//! queryable, the pose publications and the server's liveliness token.

pub mod wire;

use super::config::{Limits, ZenohSettings};
use super::outbox::{Outbox, OutboxCounters};
use super::request::ReplyStatus;
use super::service::Service;
use super::warn_limit::{truncate_for_log, WarnLimiter};
use crate::proto::keys;
use crate::proto::{RelocalizeResponse, Status};
use prost::Message;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zenoh::Wait;

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid zenoh settings: {0}")]
    Config(String),
    #[error("invalid server id {0:?}")]
    ServerId(String),
}

fn zerr(e: impl std::fmt::Display) -> ServerError {
    ServerError::Zenoh(e.to_string())
}

/// Builds the Zenoh configuration of the server's session from `settings`.
/// The transport's receive limit is set to `4 x limits.max_message_bytes`, so
/// that a message somewhat over the service limit still arrives and gets a
/// PAYLOAD_TOO_LARGE reply, while absurd messages are dropped by Zenoh.
pub fn server_zenoh_config(
    settings: &ZenohSettings,
    limits: &Limits,
) -> Result<zenoh::Config, ServerError> {
    let mut c = match &settings.config_file {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| ServerError::Config(e.to_string()))?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| ServerError::Config(format!("{k} = {v}: {e}")))
    };
    set(&mut c, "mode", serde_json::json!(settings.mode).to_string())?;
    set(
        &mut c,
        "listen/endpoints",
        serde_json::json!(settings.listen).to_string(),
    )?;
    set(
        &mut c,
        "connect/endpoints",
        serde_json::json!(settings.connect).to_string(),
    )?;
    set(
        &mut c,
        "scouting/multicast/enabled",
        settings.multicast_scouting.to_string(),
    )?;
    let rx = limits.max_message_bytes.saturating_mul(4).max(1 << 20);
    set(&mut c, "transport/link/rx/max_message_size", rx.to_string())?;
    Ok(c)
}

/// Retry schedule of [`open_session_retrying`]: the first wait, and the
/// longest (each wait doubles).
pub const OPEN_RETRY_FIRST: Duration = Duration::from_millis(500);
pub const OPEN_RETRY_MAX: Duration = Duration::from_secs(10);

/// Opens the server's Zenoh session, waiting for the router when the
/// session is a client (`settings.mode == "client"`): a client session
/// cannot open without one, and on a robot or a fleet host the router and
/// the server start in any order. Each failed try is logged with the
/// endpoints and the next wait (0.5 s doubling to 10 s); the call returns
/// as soon as the router answers, and never gives up (the caller stops it
/// by dropping the future). Other modes open once: a peer or a router
/// opens without its connect endpoints and keeps trying them itself, and
/// their errors (a listen port in use) do not go away by waiting. Once
/// open, a client reconnects by itself when its router restarts, and its
/// declarations follow it.
pub async fn open_session_retrying(
    config: zenoh::Config,
    settings: &ZenohSettings,
) -> Result<zenoh::Session, ServerError> {
    if settings.mode != "client" {
        return zenoh::open(config).await.map_err(zerr);
    }
    let mut wait = OPEN_RETRY_FIRST;
    let mut tries = 0u64;
    loop {
        match zenoh::open(config.clone()).await {
            Ok(s) => {
                if tries > 0 {
                    tracing::info!(connect = ?settings.connect, tries = tries + 1, "Zenoh router reached; serving");
                }
                return Ok(s);
            }
            Err(e) => {
                tries += 1;
                tracing::warn!(
                    connect = ?settings.connect,
                    error = %e,
                    retry_in_ms = wait.as_millis() as u64,
                    tries,
                    "Zenoh router not reachable (client mode); waiting for it, the server serves as soon as it is up"
                );
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(OPEN_RETRY_MAX);
            }
        }
    }
}

/// How a [`Server`] presents itself on Zenoh.
#[derive(Debug, Clone, Default)]
pub struct ServerOptions {
    /// Liveliness token name; default `fl-<zenoh session id>`.
    pub server_id: Option<String>,
    /// Declare the subscriber and queryable per served site instead of for
    /// every site (see [`ZenohSettings::answer_unknown_sites`]).
    pub only_own_sites: bool,
    /// Sharding (`serve::shard`): declare nothing at start; the shard
    /// controller declares each owned site's keys with
    /// [`Server::set_site_role`]. Implies `only_own_sites`.
    pub sharded: bool,
}

/// What a sharded server declares for a site it owns (docs/PROTOCOL.md,
/// "Several servers: sharding with replicas").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SiteRole {
    /// The site's first owner: its relocalize queryable, declared
    /// *complete*, and its request subscriber. Zenoh routes a query with
    /// target BEST_MATCHING (the client's default) to one complete
    /// queryable when there is one: the primary answers every query.
    Primary,
    /// Another owner: the relocalize queryable only, not complete. Zenoh
    /// routes a query to the non-complete queryables only when no complete
    /// one matches, i.e. the moment the primary's session is gone, before
    /// any server has noticed: the replica answers then, until the shard
    /// controllers promote a new primary. (With 3 or more replicas, the
    /// replicas all answer in that window; the client takes the first.)
    Replica,
}

struct Declarations {
    subscriber: Option<Subscriber<()>>,
    queryable: Queryable<()>,
    role: Option<SiteRole>,
}

/// A running server: the service behind a Zenoh session.
pub struct Server {
    service: Arc<Service>,
    /// Replies on their way to robots (never sent on the async runtime).
    outbox: Arc<Outbox>,
    /// Warnings about bad keys, at most one per kind per 10 s.
    warn: Arc<WarnLimiter>,
    session: zenoh::Session,
    server_id: String,
    only_own_sites: bool,
    sharded: bool,
    runtime: tokio::runtime::Handle,
    token: parking_lot::Mutex<Option<LivelinessToken>>,
    /// Key expression prefix (`*` or a site id) -> its declarations.
    declared: tokio::sync::Mutex<BTreeMap<String, Declarations>>,
}

impl Server {
    /// Opens the Zenoh session, declares the subscriber and queryable for
    /// every site and the liveliness token `fusionloc/@server/<server_id>`.
    /// Must be called inside a tokio runtime; request handling runs on it.
    pub async fn start(
        service: Arc<Service>,
        config: zenoh::Config,
        server_id: Option<String>,
    ) -> Result<Self, ServerError> {
        let opts = ServerOptions {
            server_id,
            only_own_sites: false,
            sharded: false,
        };
        Self::start_with(service, config, opts).await
    }

    pub async fn start_with(
        service: Arc<Service>,
        config: zenoh::Config,
        opts: ServerOptions,
    ) -> Result<Self, ServerError> {
        let session = zenoh::open(config).await.map_err(zerr)?;
        Self::start_on(service, session, opts).await
    }

    /// Like [`Self::start_with`] on a session already open (see
    /// [`open_session_retrying`]).
    pub async fn start_on(
        service: Arc<Service>,
        session: zenoh::Session,
        opts: ServerOptions,
    ) -> Result<Self, ServerError> {
        let server_id = opts
            .server_id
            .unwrap_or_else(|| format!("fl-{}", session.zid()));
        keys::validate_id(&server_id).map_err(|_| ServerError::ServerId(server_id.clone()))?;
        let runtime = tokio::runtime::Handle::current();
        let server = Self {
            outbox: Outbox::new(
                service.limits().max_queued_replies_per_robot,
                service.reply_counters().clone(),
                runtime.clone(),
            ),
            warn: Arc::new(WarnLimiter::new(Duration::from_secs(10))),
            service: service.clone(),
            session,
            server_id,
            only_own_sites: opts.only_own_sites || opts.sharded,
            sharded: opts.sharded,
            runtime,
            token: parking_lot::Mutex::new(None),
            declared: tokio::sync::Mutex::new(BTreeMap::new()),
        };
        if opts.sharded {
            // The shard controller declares the owned sites.
        } else if server.only_own_sites {
            for site in service.site_names() {
                server.serve_site(&site).await?;
            }
        } else {
            server.declare("*", None).await?;
        }
        let token = server
            .session
            .liveliness()
            .declare_token(keys::server_token_key(&server.server_id))
            .await
            .map_err(zerr)?;
        tracing::info!(server_id = %server.server_id, zid = %server.session.zid(), sites = ?service.site_names(), only_own_sites = server.only_own_sites, "serving");
        *server.token.lock() = Some(token);
        Ok(server)
    }

    /// With `only_own_sites`, starts listening for a site added to the
    /// service after start (e.g. by the admin API); otherwise a no-op.
    pub async fn serve_site(&self, site: &str) -> Result<(), ServerError> {
        if !self.only_own_sites {
            return Ok(());
        }
        keys::validate_id(site).map_err(|e| ServerError::Config(format!("site {site:?}: {e}")))?;
        self.declare(site, None).await
    }

    /// Sharding: declares (or, with `None`, undeclares) this server's keys
    /// for `site` as `role`. Changing a site's role redeclares it; requests
    /// already received are still answered.
    pub async fn set_site_role(
        &self,
        site: &str,
        role: Option<SiteRole>,
    ) -> Result<(), ServerError> {
        keys::validate_id(site).map_err(|e| ServerError::Config(format!("site {site:?}: {e}")))?;
        let old = {
            let mut declared = self.declared.lock().await;
            match declared.get(site) {
                Some(d) if d.role == role && role.is_some() => return Ok(()),
                _ => declared.remove(site),
            }
        };
        if let Some(r) = role {
            self.declare(site, Some(r)).await?;
        }
        if let Some(d) = old {
            // After the new declarations: a role change never leaves a gap.
            if let Some(s) = d.subscriber {
                let _ = s.undeclare().await;
            }
            let _ = d.queryable.undeclare().await;
        }
        Ok(())
    }

    /// The sites declared with a role, and their roles.
    pub async fn site_roles(&self) -> BTreeMap<String, SiteRole> {
        self.declared
            .lock()
            .await
            .iter()
            .filter_map(|(s, d)| d.role.map(|r| (s.clone(), r)))
            .collect()
    }

    /// Declares `site`'s keys (`*`: every site's); a primary's queryable
    /// is complete, a replica has no subscriber (see [`SiteRole`]).
    async fn declare(&self, site: &str, role: Option<SiteRole>) -> Result<(), ServerError> {
        let mut declared = self.declared.lock().await;
        if declared.contains_key(site) {
            return Ok(());
        }
        let ctx = Ctx {
            service: self.service.clone(),
            session: self.session.clone(),
            outbox: self.outbox.clone(),
            warn: self.warn.clone(),
        };
        let (c, handle) = (ctx.clone(), self.runtime.clone());
        let subscriber = if role == Some(SiteRole::Replica) {
            None
        } else {
            let s = self
                .session
                .declare_subscriber(format!("{}/{site}/*/request", keys::PREFIX))
                .callback(move |sample: Sample| {
                    handle.spawn(on_sample(c.clone(), sample));
                })
                .await
                .map_err(zerr)?;
            Some(s)
        };
        let handle = self.runtime.clone();
        let queryable = self
            .session
            .declare_queryable(format!("{}/{site}/*/relocalize", keys::PREFIX))
            .complete(role == Some(SiteRole::Primary))
            .callback(move |query: Query| {
                handle.spawn(on_query(ctx.clone(), query));
            })
            .await
            .map_err(zerr)?;
        declared.insert(
            site.to_string(),
            Declarations {
                subscriber,
                queryable,
                role,
            },
        );
        Ok(())
    }

    pub fn service(&self) -> &Arc<Service> {
        &self.service
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    /// Replies sent, dropped (robot not reading) and slow, since start.
    pub fn reply_counters(&self) -> &OutboxCounters {
        self.outbox.counters()
    }

    /// Graceful shutdown: withdraws the liveliness token, answers every
    /// accepted request (new ones get SHUTTING_DOWN) for at most `timeout`,
    /// then closes the session. Returns whether every request was answered.
    /// A sharded server also withdraws its sites' keys before it drains, so
    /// that Zenoh routes new requests to the sites' other owners at once.
    pub async fn shutdown(&self, timeout: Duration) -> bool {
        let token = self.token.lock().take();
        if let Some(t) = token {
            if let Err(e) = t.undeclare().await {
                tracing::warn!(error = %e, "cannot withdraw liveliness token");
            }
        }
        if self.sharded {
            let declared = std::mem::take(&mut *self.declared.lock().await);
            for (_, d) in declared {
                if let Some(s) = d.subscriber {
                    let _ = s.undeclare().await;
                }
                let _ = d.queryable.undeclare().await;
            }
        }
        let started = std::time::Instant::now();
        let drained = self.service.shutdown(timeout).await;
        let declared = std::mem::take(&mut *self.declared.lock().await);
        for (_, d) in declared {
            if let Some(s) = d.subscriber {
                let _ = s.undeclare().await;
            }
            let _ = d.queryable.undeclare().await;
        }
        // Refusals (OVERLOADED, SHUTTING_DOWN) hold no admission, so the
        // service does not wait for their sends: the session stays open
        // until every queued reply (this server's and the ROS 2 bridge's)
        // has gone out, within what is left of `timeout`.
        let left = timeout.saturating_sub(started.elapsed());
        let replies = self.service.reply_counters();
        if !replies.wait_sent(left).await {
            tracing::warn!(
                pending = replies.pending(),
                "shutdown: replies still queued when the session closed"
            );
        }
        if let Err(e) = self.session.close().await {
            tracing::warn!(error = %e, "closing zenoh session");
        }
        tracing::info!(drained, "server stopped");
        drained
    }
}

/// What the request callbacks share.
#[derive(Clone)]
struct Ctx {
    service: Arc<Service>,
    session: zenoh::Session,
    outbox: Arc<Outbox>,
    warn: Arc<WarnLimiter>,
}

/// Longest part of an untrusted key or id that goes into a log line.
const LOG_KEY_CHARS: usize = 96;

fn malformed_key(key: &str, e: &keys::KeyError) -> RelocalizeResponse {
    RelocalizeResponse {
        status: Status::MalformedMessage as i32,
        message: format!(
            "bad key {:?}: {}",
            truncate_for_log(key, LOG_KEY_CHARS),
            truncate_for_log(&e.to_string(), LOG_KEY_CHARS)
        ),
        ..Default::default()
    }
}

async fn on_sample(ctx: Ctx, sample: Sample) {
    let key = sample.key_expr().as_str();
    let (site, robot) = match keys::parse_robot_key(key, "request") {
        Ok(v) => v,
        Err(e) => {
            // No robot-specific key to answer on: count and drop.
            ctx.service.record_unrouted(ReplyStatus::MalformedMessage);
            if let Some(suppressed) = ctx.warn.allow("bad-request-key") {
                tracing::warn!(
                    key = %truncate_for_log(key, LOG_KEY_CHARS),
                    error = %truncate_for_log(&e.to_string(), LOG_KEY_CHARS),
                    suppressed,
                    "request on an invalid key dropped"
                );
            }
            return;
        }
    };
    let payload = sample.payload().to_bytes();
    let reply = ctx
        .service
        .relocalize(wire::ProtoRequest(&payload), site, robot)
        .await;
    let bytes = wire::response(&reply.answer, site, robot).encode_to_vec();
    let (session, pose_key) = (ctx.session.clone(), keys::pose_key(site, robot));
    let (s, r) = (site.to_string(), robot.to_string());
    let warn = ctx.warn.clone();
    // Drop, never block: a robot that does not read loses its own replies.
    ctx.outbox.submit(
        site,
        robot,
        Box::new(move || {
            if let Err(e) = session
                .put(pose_key, bytes)
                .congestion_control(CongestionControl::Drop)
                .wait()
            {
                if warn.allow("publish").is_some() {
                    tracing::warn!(site = %s, robot = %r, error = %e, "cannot publish response");
                }
            }
            drop(reply);
        }),
    );
}

async fn on_query(ctx: Ctx, query: Query) {
    let key = query.key_expr().as_str().to_string();
    let (site, robot) = match keys::parse_robot_key(&key, "relocalize") {
        Ok(v) => v,
        Err(e) => {
            ctx.service.record_unrouted(ReplyStatus::MalformedMessage);
            if let Some(suppressed) = ctx.warn.allow("bad-query-key") {
                tracing::warn!(
                    key = %truncate_for_log(&key, LOG_KEY_CHARS),
                    error = %truncate_for_log(&e.to_string(), LOG_KEY_CHARS),
                    suppressed,
                    "query on an invalid key answered MALFORMED_MESSAGE"
                );
            }
            let bytes = malformed_key(&key, &e).encode_to_vec();
            // Keyed by the whole (invalid) key: bounded by the outbox like any robot.
            let k = truncate_for_log(&key, LOG_KEY_CHARS);
            ctx.outbox.submit(
                "_invalid",
                &k,
                Box::new(move || {
                    let _ = query.reply_err(bytes).wait();
                }),
            );
            return;
        }
    };
    let payload = query.payload().map(|p| p.to_bytes()).unwrap_or_default();
    let reply = ctx
        .service
        .relocalize(wire::ProtoRequest(&payload), site, robot)
        .await;
    let bytes = wire::response(&reply.answer, site, robot).encode_to_vec();
    let (s, r) = (site.to_string(), robot.to_string());
    let warn = ctx.warn.clone();
    ctx.outbox.submit(
        site,
        robot,
        Box::new(move || {
            if let Err(e) = query.reply(query.key_expr().clone(), bytes).wait() {
                if warn.allow("reply").is_some() {
                    tracing::warn!(site = %s, robot = %r, error = %e, "cannot send reply");
                }
            }
            drop(reply);
        }),
    );
}
