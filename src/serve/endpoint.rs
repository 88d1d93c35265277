//! The Zenoh side of the service: the request subscriber, the relocalize
//! queryable, the pose publications and the server's liveliness token.

use super::config::{Limits, ZenohSettings};
use super::service::Service;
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

/// How a [`Server`] presents itself on Zenoh.
#[derive(Debug, Clone, Default)]
pub struct ServerOptions {
    /// Liveliness token name; default `fl-<zenoh session id>`.
    pub server_id: Option<String>,
    /// Declare the subscriber and queryable per served site instead of for
    /// every site (see [`ZenohSettings::answer_unknown_sites`]).
    pub only_own_sites: bool,
}

struct Declarations {
    subscriber: Subscriber<()>,
    queryable: Queryable<()>,
}

/// A running server: the service behind a Zenoh session.
pub struct Server {
    service: Arc<Service>,
    session: zenoh::Session,
    server_id: String,
    only_own_sites: bool,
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
        };
        Self::start_with(service, config, opts).await
    }

    pub async fn start_with(
        service: Arc<Service>,
        config: zenoh::Config,
        opts: ServerOptions,
    ) -> Result<Self, ServerError> {
        let session = zenoh::open(config).await.map_err(zerr)?;
        let server_id = opts
            .server_id
            .unwrap_or_else(|| format!("fl-{}", session.zid()));
        keys::validate_id(&server_id).map_err(|_| ServerError::ServerId(server_id.clone()))?;
        let server = Self {
            service: service.clone(),
            session,
            server_id,
            only_own_sites: opts.only_own_sites,
            runtime: tokio::runtime::Handle::current(),
            token: parking_lot::Mutex::new(None),
            declared: tokio::sync::Mutex::new(BTreeMap::new()),
        };
        if server.only_own_sites {
            for site in service.site_names() {
                server.serve_site(&site).await?;
            }
        } else {
            server.declare("*").await?;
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
        self.declare(site).await
    }

    async fn declare(&self, site: &str) -> Result<(), ServerError> {
        let mut declared = self.declared.lock().await;
        if declared.contains_key(site) {
            return Ok(());
        }
        let (svc, sess, handle) = (
            self.service.clone(),
            self.session.clone(),
            self.runtime.clone(),
        );
        let subscriber = self
            .session
            .declare_subscriber(format!("{}/{site}/*/request", keys::PREFIX))
            .callback(move |sample: Sample| {
                let (svc, sess) = (svc.clone(), sess.clone());
                handle.spawn(on_sample(svc, sess, sample));
            })
            .await
            .map_err(zerr)?;
        let (svc, handle) = (self.service.clone(), self.runtime.clone());
        let queryable = self
            .session
            .declare_queryable(format!("{}/{site}/*/relocalize", keys::PREFIX))
            .callback(move |query: Query| {
                handle.spawn(on_query(svc.clone(), query));
            })
            .await
            .map_err(zerr)?;
        declared.insert(
            site.to_string(),
            Declarations {
                subscriber,
                queryable,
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

    /// Graceful shutdown: withdraws the liveliness token, answers every
    /// accepted request (new ones get SHUTTING_DOWN) for at most `timeout`,
    /// then closes the session. Returns whether every request was answered.
    pub async fn shutdown(&self, timeout: Duration) -> bool {
        let token = self.token.lock().take();
        if let Some(t) = token {
            if let Err(e) = t.undeclare().await {
                tracing::warn!(error = %e, "cannot withdraw liveliness token");
            }
        }
        let drained = self.service.shutdown(timeout).await;
        let declared = std::mem::take(&mut *self.declared.lock().await);
        for (_, d) in declared {
            let _ = d.subscriber.undeclare().await;
            let _ = d.queryable.undeclare().await;
        }
        if let Err(e) = self.session.close().await {
            tracing::warn!(error = %e, "closing zenoh session");
        }
        tracing::info!(drained, "server stopped");
        drained
    }
}

fn malformed_key(key: &str, e: &keys::KeyError) -> RelocalizeResponse {
    RelocalizeResponse {
        status: Status::MalformedMessage as i32,
        message: format!("bad key {key:?}: {e}"),
        ..Default::default()
    }
}

async fn on_sample(service: Arc<Service>, session: zenoh::Session, sample: Sample) {
    let key = sample.key_expr().as_str();
    let (site, robot) = match keys::parse_robot_key(key, "request") {
        Ok(v) => v,
        Err(e) => {
            // No robot-specific key to answer on: count and drop.
            service.record_unrouted(Status::MalformedMessage);
            tracing::warn!(key, error = %e, "request on an invalid key dropped");
            return;
        }
    };
    let payload = sample.payload().to_bytes();
    let reply = service.relocalize(&payload, site, robot).await;
    let bytes = reply.response.encode_to_vec();
    if let Err(e) = session
        .put(keys::pose_key(site, robot), bytes)
        .congestion_control(CongestionControl::Block)
        .await
    {
        tracing::warn!(site, robot, error = %e, "cannot publish response");
    }
    drop(reply);
}

async fn on_query(service: Arc<Service>, query: Query) {
    let key = query.key_expr().as_str().to_string();
    let (site, robot) = match keys::parse_robot_key(&key, "relocalize") {
        Ok(v) => v,
        Err(e) => {
            service.record_unrouted(Status::MalformedMessage);
            let bytes = malformed_key(&key, &e).encode_to_vec();
            let _ = query.reply_err(bytes).await;
            return;
        }
    };
    let payload = query.payload().map(|p| p.to_bytes()).unwrap_or_default();
    let reply = service.relocalize(&payload, site, robot).await;
    let bytes = reply.response.encode_to_vec();
    if let Err(e) = query.reply(query.key_expr().clone(), bytes).await {
        tracing::warn!(site, robot, error = %e, "cannot send reply");
    }
    drop(reply);
}
