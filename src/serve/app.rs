//! The composition root of a fleet server: what `fusionloc serve` runs,
//! started by one call so that the CLI, the tests and the benches start the
//! same thing. [`App::start`] wires the service, the model manager on the
//! registry, the Zenoh endpoint, sharding or the new-site hook, the ROS 2
//! bridge and the admin API; [`AppHandle::shutdown`] stops them in order
//! (admin, ROS 2, shard, then the drain of accepted requests).

use super::admin;
use super::backend::ModelLoader;
use super::config::{PolicyError, ServeConfig};
use super::endpoint::{
    open_session_retrying, server_zenoh_config, Server, ServerError, ServerOptions,
};
use super::models::{ModelManager, ModelsError};
use super::ros2::{Ros2Bridge, Ros2Error, Ros2Network};
use super::service::{Service, ServiceError};
use super::shard::{Shard, ShardOptions};
use crate::registry::{Registry, RegistryError};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// After this long without a message from a configured ROS 2 robot, the
/// bridge warns (once per robot) with what to check.
pub const SILENT_ROBOT_WARNING_AFTER: Duration = Duration::from_secs(5);

/// Why a server could not start.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("opening registry {location}: {source}")]
    Registry {
        location: String,
        source: RegistryError,
    },
    #[error("reading model file {path}: {source}")]
    ModelFile {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("loading {path}: {source}")]
    Model { path: PathBuf, source: ModelsError },
    #[error("a model file cannot be sharded: upload the model to the shared registry (fusionloc models upload)")]
    ShardedModelFile,
    #[error(
        "no site to serve: give a registry with sites, a model file for a site or a site name"
    )]
    NoSite,
    #[error(transparent)]
    Server(#[from] ServerError),
    #[error(transparent)]
    Ros2(#[from] Ros2Error),
    #[error(transparent)]
    AdminToken(#[from] admin::BindError),
    #[error("admin address {address}: {detail}")]
    AdminAddress { address: String, detail: String },
}

/// A model file served directly for a site (`fusionloc serve --model
/// SITE=PATH`): not stored in the registry, named by its checksum.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFile {
    pub site: String,
    pub path: PathBuf,
}

/// The fleet server's entry point.
pub struct App;

/// A running server: its parts, and the one way to stop it.
pub struct AppHandle {
    service: Arc<Service>,
    manager: Arc<ModelManager>,
    server: Arc<Server>,
    shard: Option<Arc<Shard>>,
    ros2: Option<Ros2Bridge>,
    admin: Option<Admin>,
}

struct Admin {
    addr: SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<()>,
}

impl App {
    /// Starts a server from a validated config: sites of the config, the
    /// registry's sites with their active versions (unless sharded: the
    /// shard controller loads the sites this server owns), `files` served
    /// directly, the Zenoh endpoint (a client waits for its router; drop the
    /// future to give up), sharding, the ROS 2 bridge and the admin API.
    /// Must run inside a tokio runtime.
    pub async fn start(
        cfg: &ServeConfig,
        loader: Arc<dyn ModelLoader>,
        files: &[ModelFile],
    ) -> Result<AppHandle, AppError> {
        let service = Service::new(
            cfg.batching.clone(),
            cfg.limits.clone(),
            cfg.preprocess_threads,
        )?;
        for (name, settings) in &cfg.sites {
            service
                .add_site(name, Some(cfg.batching_for(name)))?
                .set_reject_above_percentile(settings.reject_above_percentile)?;
        }
        let registry = Registry::open_at(&cfg.registry).map_err(|source| AppError::Registry {
            location: cfg.registry.to_string(),
            source,
        })?;
        for p in registry.problems() {
            tracing::error!(site = %p.site, version = ?p.version, detail = %p.detail, "registry problem");
        }
        let batching = cfg.clone();
        let manager = Arc::new(ModelManager::new(
            registry,
            service.clone(),
            loader,
            Box::new(move |s: &str| batching.batching_for(s)),
        ));
        manager.set_load_policy(cfg.loading.clone());
        manager.attach();
        let sharded = cfg.shard.enabled;
        if sharded && !files.is_empty() {
            return Err(AppError::ShardedModelFile);
        }
        if !sharded {
            for (site, e) in manager.load_active() {
                tracing::error!(site = %site, error = %e, "site served without a model");
            }
        }
        for f in files {
            let bytes = std::fs::read(&f.path).map_err(|source| AppError::ModelFile {
                path: f.path.clone(),
                source,
            })?;
            manager
                .serve_file(&f.site, &bytes)
                .map_err(|source| AppError::Model {
                    path: f.path.clone(),
                    source,
                })?;
        }
        let admin_enabled = !cfg.admin.listen.is_empty();
        if service.site_names().is_empty() && !admin_enabled && !sharded {
            return Err(AppError::NoSite);
        }
        let zcfg = server_zenoh_config(&cfg.zenoh, &cfg.limits)?;
        let opts = ServerOptions {
            server_id: cfg.server_id.clone(),
            only_own_sites: !cfg.zenoh.answer_unknown_sites,
            sharded,
        };
        let session = open_session_retrying(zcfg, &cfg.zenoh).await?;
        let server = Arc::new(Server::start_on(service.clone(), session, opts).await?);
        let shard = if sharded {
            let opts = ShardOptions {
                replicas: cfg.shard.replicas,
                extra_sites: cfg.sites.keys().cloned().collect(),
                rescan_interval: Duration::from_secs(cfg.shard.rescan_interval_s),
                ..Default::default()
            };
            Some(Shard::start(server.clone(), manager.clone(), opts).await?)
        } else {
            // Sites the manager adds from now on get their key declarations.
            let (srv, rt) = (server.clone(), tokio::runtime::Handle::current());
            manager.on_new_site(move |site: &str| {
                let (server, site) = (srv.clone(), site.to_string());
                rt.spawn(async move {
                    if let Err(e) = server.serve_site(&site).await {
                        tracing::error!(site = %site, error = %e, "cannot declare the new site's keys");
                    }
                });
            });
            None
        };
        let ros2 = if cfg.ros2.robots.is_empty() {
            None
        } else {
            let b = Ros2Bridge::start(service.clone(), server.session().clone(), &cfg.ros2).await?;
            let network = Ros2Network {
                mode: cfg.zenoh.mode.clone(),
                connect: cfg.zenoh.connect.clone(),
            };
            if let Some(w) = network.misconfiguration() {
                tracing::warn!("{w}");
            }
            b.warn_if_silent(SILENT_ROBOT_WARNING_AFTER, network);
            Some(b)
        };
        let admin = if admin_enabled {
            Some(start_admin(cfg, manager.clone()).await?)
        } else {
            None
        };
        for s in service.site_names() {
            let Some(site) = service.site(&s) else {
                continue;
            };
            let b = site.batch_config();
            tracing::info!(
                site = %s,
                version = %site.active_model().map_or("none".to_string(), |m| m.version.to_string()),
                max_batch = b.max_batch_size,
                max_queue_delay_ms = b.max_queue_delay_ms,
                queue_capacity = b.queue_capacity,
                inference_threads = b.inference_threads,
                compute_threads = b.compute_threads,
                "site ready"
            );
        }
        Ok(AppHandle {
            service,
            manager,
            server,
            shard,
            ros2,
            admin,
        })
    }
}

impl AppHandle {
    pub fn service(&self) -> &Arc<Service> {
        &self.service
    }

    pub fn manager(&self) -> &Arc<ModelManager> {
        &self.manager
    }

    pub fn server(&self) -> &Arc<Server> {
        &self.server
    }

    /// The shard controller, when sharded.
    pub fn shard(&self) -> Option<&Arc<Shard>> {
        self.shard.as_ref()
    }

    /// The ROS 2 bridge, when robots are configured.
    pub fn ros2(&self) -> Option<&Ros2Bridge> {
        self.ros2.as_ref()
    }

    /// Where the admin API listens (the bound address: port 0 resolved).
    pub fn admin_addr(&self) -> Option<SocketAddr> {
        self.admin.as_ref().map(|a| a.addr)
    }

    /// Stops the server: the admin API first (no lifecycle change races the
    /// drain), the ROS 2 bridge, sharding, then new requests are refused
    /// and accepted ones answered and sent (at most `drain`). Returns
    /// whether every accepted request was answered in time.
    pub async fn shutdown(self, drain: Duration) -> bool {
        if let Some(a) = self.admin {
            let _ = a.stop.send(());
            let _ = a.task.await;
        }
        if let Some(b) = &self.ros2 {
            b.shutdown().await;
            tracing::info!(counts = ?b.counters().snapshot(), "ROS 2 side stopped");
        }
        drop(self.shard);
        self.server.shutdown(drain).await
    }
}

/// Binds the admin API (refusing a non-loopback address without a token) and
/// serves it until stopped.
async fn start_admin(cfg: &ServeConfig, manager: Arc<ModelManager>) -> Result<Admin, AppError> {
    let tokens = admin::Tokens::new(&cfg.admin.tokens)?;
    let address = cfg.admin.listen.clone();
    let bad = |detail: String| AppError::AdminAddress {
        address: address.clone(),
        detail,
    };
    let addr = tokio::net::lookup_host(&cfg.admin.listen)
        .await
        .map_err(|e| bad(e.to_string()))?
        .next()
        .ok_or_else(|| bad("resolves to nothing".into()))?;
    tokens.check_bind(addr)?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| bad(format!("cannot bind {addr}: {e}")))?;
    let bound = listener.local_addr().map_err(|e| bad(e.to_string()))?;
    let state = admin::AdminState::new(
        manager,
        admin::AdminConfig::from_settings(&cfg.admin, tokens),
    );
    let counters = state.http.clone();
    let app = admin::router(state);
    let (stop, rx) = tokio::sync::oneshot::channel::<()>();
    let limits = admin::HttpLimits::from_settings(&cfg.admin);
    let task = tokio::spawn(async move {
        admin::http::serve(listener, app, limits, counters, async {
            let _ = rx.await;
        })
        .await;
    });
    tracing::info!(%bound, "admin API listening");
    Ok(Admin {
        addr: bound,
        stop,
        task,
    })
}
