//! `fusionloc serve`: the fleet relocalization server over Zenoh.

use anyhow::{bail, Context};
use clap::Args;
use fusionloc::serve::{App, ModelFile, PredictorLoader, ServeConfig, Service, Token};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// TOML config (docs/PROTOCOL.md, "Server configuration"); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Zenoh endpoint to listen on (repeatable). Default tcp/127.0.0.1:7447,
    /// or none when --zenoh-connect is given.
    #[arg(long = "zenoh-listen")]
    pub zenoh_listen: Vec<String>,
    /// Zenoh router (or peer) to join (repeatable).
    #[arg(long = "zenoh-connect")]
    pub zenoh_connect: Vec<String>,
    /// Zenoh mode: peer, client or router (default peer; with --zenoh-connect
    /// and --shard, or ROS 2 robots without --zenoh-listen: client, so that
    /// the servers and the robots' nodes see each other through the router).
    #[arg(long = "zenoh-mode")]
    pub zenoh_mode: Option<String>,
    /// Durable model registry: a folder (created if missing; default
    /// var/registry), file://DIR or s3://BUCKET/PREFIX (AWS_* environment
    /// variables, docs/OPERATIONS.md): every site in it is served with its
    /// active version.
    #[arg(long)]
    pub registry: Option<fusionloc::registry::Location>,
    /// Address of the admin REST API (default 127.0.0.1:8080; port 0 picks one).
    #[arg(long)]
    pub admin_listen: Option<String>,
    /// Run without the admin API.
    #[arg(long, conflicts_with = "admin_listen")]
    pub no_admin: bool,
    /// Bearer token for the admin API's mutating endpoints (name `env`).
    #[arg(long, env = "FUSIONLOC_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<String>,
    /// Serve a model file directly for a site, `SITE=PATH` (repeatable);
    /// overrides the registry's active version for that site.
    #[arg(long = "model", value_name = "SITE=PATH")]
    pub models: Vec<String>,
    /// Also serve this site before it has a model (repeatable).
    #[arg(long = "site")]
    pub sites: Vec<String>,
    /// Listen only on the keys of the sites this server serves (several
    /// servers splitting one Zenoh network's sites); requests for other sites
    /// are then left to the other servers instead of answered UNKNOWN_SITE.
    #[arg(long)]
    pub only_own_sites: bool,
    /// Name of the liveliness token fusionloc/@server/<ID>.
    #[arg(long)]
    pub server_id: Option<String>,
    /// Shard the sites of a registry (folder or bucket) shared by several servers over
    /// the live servers, each site on --replicas of them (docs/OPERATIONS.md).
    #[arg(long)]
    pub shard: bool,
    /// Servers per site when sharding (default 2; implies --shard).
    #[arg(long, value_name = "R")]
    pub replicas: Option<usize>,
    /// Largest batch per forward pass (overrides the config's [batching]).
    #[arg(long)]
    pub max_batch: Option<usize>,
    /// Longest wait for a batch to fill, milliseconds.
    #[arg(long)]
    pub max_queue_delay_ms: Option<u64>,
    /// Requests a site may hold before answering OVERLOADED.
    #[arg(long)]
    pub queue_capacity: Option<usize>,
    /// Inference threads per site.
    #[arg(long)]
    pub inference_threads: Option<usize>,
    /// Threads per forward pass (0: all inference threads share one pool of
    /// one thread per core; n: each inference thread gets its own n).
    #[arg(long)]
    pub compute_threads: Option<usize>,
    /// One request per forward pass (same as --max-batch 1 --max-queue-delay-ms 0).
    #[arg(long)]
    pub no_batching: bool,
    /// Backbone precision of sites without their own `precision` (overrides
    /// the config's top-level one): fp32 | bf16 (AMX; else fp32).
    #[arg(long)]
    pub precision: Option<fusionloc::model::fast::Precision>,
    /// Seconds between per-site stats log lines (0: never).
    #[arg(long, default_value_t = 30)]
    pub stats_interval: u64,
    /// How long shutdown waits for accepted requests, seconds.
    #[arg(long, default_value_t = 30)]
    pub drain_timeout: u64,
    /// When site models load: eager (at start-up and activation) or lazy
    /// (on a site's first request). Overrides the config's [loading] mode.
    #[arg(long)]
    pub load: Option<fusionloc::serve::LoadMode>,
    /// Most site models in memory at once; the least recently used idle
    /// site is unloaded to load another.
    #[arg(long)]
    pub max_loaded_models: Option<usize>,
    /// Most bytes of model parameters in memory at once (fp32: 4 per
    /// parameter).
    #[arg(long, value_name = "BYTES")]
    pub model_memory_budget: Option<u64>,
    /// Run models on CUDA device 0 (needs the `cuda` feature).
    #[arg(long)]
    pub cuda: bool,
    /// Serve a ROS 2 robot over rmw_zenoh, `NAMESPACE=SITE` (repeatable;
    /// docs/ROS2.md); the config's `[[ros2.robots]]` has every setting.
    #[arg(long = "ros2-robot", value_name = "NAMESPACE=SITE")]
    pub ros2_robots: Vec<String>,
    /// ROS_DOMAIN_ID of the --ros2-robot robots.
    #[arg(long = "ros2-domain", default_value_t = 0)]
    pub ros2_domain: u32,
}

fn config_from(a: &ServeArgs) -> anyhow::Result<ServeConfig> {
    let mut cfg = match &a.config {
        Some(p) => ServeConfig::from_file(p)?,
        None => ServeConfig::default(),
    };
    if !a.zenoh_listen.is_empty() {
        cfg.zenoh.listen = a.zenoh_listen.clone();
    } else if !a.zenoh_connect.is_empty() {
        cfg.zenoh.listen.clear();
    }
    if !a.zenoh_connect.is_empty() {
        cfg.zenoh.connect = a.zenoh_connect.clone();
    }
    if let Some(r) = &a.registry {
        cfg.registry = r.clone();
    }
    if let Some(l) = &a.admin_listen {
        cfg.admin.listen = l.clone();
    }
    if a.no_admin {
        cfg.admin.listen.clear();
    }
    if let Some(t) = &a.admin_token {
        cfg.admin.tokens.push(Token {
            name: "env".into(),
            token: t.clone(),
        });
    }
    if a.only_own_sites {
        cfg.zenoh.answer_unknown_sites = false;
    }
    if let Some(id) = &a.server_id {
        cfg.server_id = Some(id.clone());
    }
    if let Some(p) = a.precision {
        cfg.precision = p;
    }
    if a.shard || a.replicas.is_some() {
        cfg.shard.enabled = true;
    }
    if let Some(r) = a.replicas {
        cfg.shard.replicas = r;
    }
    let b = &mut cfg.batching;
    if let Some(v) = a.max_batch {
        b.max_batch_size = v;
    }
    if let Some(v) = a.max_queue_delay_ms {
        b.max_queue_delay_ms = v;
    }
    if let Some(v) = a.queue_capacity {
        b.queue_capacity = v;
    }
    if let Some(v) = a.inference_threads {
        b.inference_threads = v;
    }
    if let Some(v) = a.compute_threads {
        b.compute_threads = v;
    }
    if a.no_batching {
        *b = b.unbatched();
        for s in cfg.sites.values_mut() {
            s.batching = s.batching.as_ref().map(|b| b.unbatched());
        }
    }
    for s in &a.sites {
        cfg.sites.entry(s.clone()).or_default();
    }
    for spec in &a.ros2_robots {
        let r = fusionloc::serve::ros2::Ros2Robot::from_flag(spec, a.ros2_domain)
            .map_err(anyhow::Error::msg)?;
        cfg.ros2.robots.push(r);
    }
    if let Some(m) = &a.zenoh_mode {
        cfg.zenoh.mode = m.clone();
    } else if (a.shard || a.replicas.is_some()) && !a.zenoh_connect.is_empty() {
        // Zenoh peers reach each other only over direct links (or
        // multicast); as clients of a router they see each other through it.
        cfg.zenoh.mode = "client".into();
    } else if !cfg.ros2.robots.is_empty()
        && !a.zenoh_connect.is_empty()
        && a.zenoh_listen.is_empty()
        && cfg.zenoh.mode == "peer"
    {
        // rmw_zenohd (failover brokering off) forwards nothing between two
        // peers: a peer server behind it never meets the robot's nodes,
        // while a client of it does (docs/ROS2.md).
        cfg.zenoh.mode = "client".into();
        tracing::info!(connect = ?cfg.zenoh.connect, "ROS 2 robots behind --zenoh-connect: the server runs as a Zenoh client of that router (rmw_zenohd routes nothing between peers)");
    }
    // A ROS 2 robot's site is served (NO_ACTIVE_MODEL until it has a model).
    let ros_sites: Vec<String> = cfg.ros2.robots.iter().map(|r| r.site.clone()).collect();
    for s in ros_sites {
        cfg.sites.entry(s).or_default();
    }
    if let Some(m) = a.load {
        cfg.loading.mode = m;
    }
    if let Some(n) = a.max_loaded_models {
        cfg.loading.max_loaded_models = Some(n);
    }
    if let Some(b) = a.model_memory_budget {
        cfg.loading.memory_budget_bytes = Some(b);
    }
    cfg.validate()?;
    Ok(cfg)
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let cfg = config_from(&a)?;
    let device = super::model::device(a.cuda)?;
    let loader = PredictorLoader {
        device,
        precision: cfg.precision_policy(),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("serve-io")
        .build()?;
    rt.block_on(serve(a, cfg, loader))
}

async fn serve(a: ServeArgs, cfg: ServeConfig, loader: PredictorLoader) -> anyhow::Result<()> {
    let files = a
        .models
        .iter()
        .map(|spec| {
            let (site, path) = spec
                .split_once('=')
                .with_context(|| format!("--model {spec:?}: expected SITE=PATH"))?;
            Ok(ModelFile {
                site: site.to_string(),
                path: PathBuf::from(path),
            })
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    if cfg.zenoh.mode == "client" {
        eprintln!(
            "fusionloc serve: connecting to the Zenoh router {:?} (client mode; waiting for it if it is not up)",
            cfg.zenoh.connect
        );
    }
    let app = tokio::select! {
        app = App::start(&cfg, Arc::new(loader), &files) => app?,
        _ = wait_for_signal() => {
            eprintln!("fusionloc serve: stopped before the server was up (the Zenoh router was not reached)");
            return Ok(());
        }
    };
    if let Some(b) = app.ros2() {
        eprintln!("fusionloc serve: ROS 2 (rmw_zenoh) robots {:?}", b.robots());
    }
    if let Some(addr) = app.admin_addr() {
        eprintln!("fusionloc serve: admin API on http://{addr}");
    }
    if let Some(s) = app.shard() {
        eprintln!(
            "fusionloc serve: sharding with {} replicas per site; live servers {:?}; serving {} sites",
            cfg.shard.replicas,
            s.live(),
            s.roles().len()
        );
    }
    eprintln!(
        "fusionloc serve: server {} listening on {:?}{}; Ctrl-C to stop",
        app.server().server_id(),
        cfg.zenoh.listen,
        if cfg.zenoh.connect.is_empty() {
            String::new()
        } else {
            format!(", joined {:?}", cfg.zenoh.connect)
        }
    );
    let stats_service = app.service().clone();
    let ros2_counts = app.ros2().map(|b| b.counters().clone());
    let interval = a.stats_interval;
    let stats_task = tokio::spawn(async move {
        if interval == 0 {
            return;
        }
        let mut t = tokio::time::interval(Duration::from_secs(interval));
        t.tick().await;
        loop {
            t.tick().await;
            log_stats(&stats_service);
            if let Some(c) = &ros2_counts {
                tracing::info!(counts = ?c.snapshot(), "ROS 2 stats");
            }
        }
    });
    wait_for_signal().await;
    eprintln!("fusionloc serve: stopping, answering accepted requests...");
    stats_task.abort();
    let service = app.service().clone();
    let drained = app.shutdown(Duration::from_secs(a.drain_timeout)).await;
    log_stats(&service);
    if !drained {
        bail!(
            "some accepted requests were not answered within {} s",
            a.drain_timeout
        );
    }
    Ok(())
}

fn log_stats(service: &Arc<Service>) {
    for s in service.stats() {
        if s.requests == 0 && s.site == fusionloc::serve::UNROUTED {
            continue;
        }
        tracing::info!(
            site = %s.site,
            version = %s.active_version.as_ref().map_or("none".to_string(), |v| v.to_string()),
            requests = s.requests,
            ok = s.ok,
            errors = ?s.errors,
            latency_mean_ms = format!("{:.1}", s.latency_mean_ms),
            batches = s.batches,
            batch_sizes = ?s.batch_sizes,
            "stats"
        );
    }
}

/// Waits for Ctrl-C or SIGTERM.
pub(crate) async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
