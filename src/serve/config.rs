//! `fusionloc.toml`: the service's configuration (every field has a default).

pub use super::fusionloc::{Precision, PrecisionPolicy};
use super::ros2_settings::Ros2Settings;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

/// Triton-style dynamic batching of one site.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BatchConfig {
    /// Most requests in one forward pass. 1 turns batching off.
    pub max_batch_size: usize,
    /// How long the oldest queued request may wait for others to join its
    /// batch, milliseconds. A batch starts as soon as it is full, this
    /// passes, or no other admitted request is on its way (so a lone request
    /// at low load never waits).
    pub max_queue_delay_ms: u64,
    /// Most requests a site holds at once (being preprocessed or queued);
    /// beyond it requests are answered OVERLOADED at once.
    pub queue_capacity: usize,
    /// Dedicated inference threads (std threads) of the site, each running
    /// its own batches.
    pub inference_threads: usize,
    /// Threads one forward pass uses: `0` shares the process-wide compute
    /// pool (one thread per core) between all inference threads; `n > 0`
    /// gives each inference thread a pool of its own with `n` threads. On 2
    /// cores, 2 inference threads x 1 compute thread served 33 % more
    /// samples/s at batch 8 than 1 x 2, at 1.5x the latency (docs/PERFORMANCE.md).
    pub compute_threads: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        Self {
            max_batch_size: 8,
            max_queue_delay_ms: 5,
            queue_capacity: 64,
            inference_threads: 1,
            compute_threads: 0,
        }
    }
}

impl BatchConfig {
    pub fn max_queue_delay(&self) -> Duration {
        Duration::from_millis(self.max_queue_delay_ms)
    }

    /// The same with batching off (one request per forward pass).
    pub fn unbatched(&self) -> Self {
        Self {
            max_batch_size: 1,
            max_queue_delay_ms: 0,
            ..self.clone()
        }
    }
}

/// Bounds that keep memory and work per request bounded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest request message, bytes; larger ones get PAYLOAD_TOO_LARGE before
    /// any decoding. The Zenoh transport of the embedded session drops messages
    /// above `4 x` this (see docs/PROTOCOL.md).
    pub max_message_bytes: usize,
    /// Largest encoded image, bytes.
    pub max_image_bytes: usize,
    pub max_image_width: u32,
    pub max_image_height: u32,
    /// Most requests being handled at once over all sites (admission control
    /// in front of the per-site queues).
    pub max_inflight: usize,
    /// Budget of a request that names none, milliseconds (0 = none).
    pub default_deadline_ms: u32,
    /// Requests per second one robot (`<site>/<robot>`) may send on average;
    /// beyond it (after a burst of `robot_burst`) it is answered OVERLOADED
    /// at once. 0 = no limit.
    pub robot_rate: f64,
    pub robot_burst: u32,
    /// Replies to one robot queued and not yet sent while its current send
    /// has been blocked for 500 ms or more; further replies to it are
    /// dropped and counted (a robot that does not read its pose key must
    /// not hold up the others). A robot whose replies go out may queue
    /// `serve::outbox::BURST_FACTOR` (256) times as many, a burst of calls.
    pub max_queued_replies_per_robot: usize,
    /// Most requests of one site decoded and preprocessed at once. The
    /// preprocessing threads always take the sites' requests in turn (round
    /// robin), so one site's large images never queue in front of another
    /// site's request; this adds a hard cap per site. 0 = no cap.
    pub max_site_preprocess: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_message_bytes: 16 * 1024 * 1024,
            max_image_bytes: 8 * 1024 * 1024,
            max_image_width: 4096,
            max_image_height: 4096,
            max_inflight: 1024,
            default_deadline_ms: 10_000,
            robot_rate: 100.0,
            robot_burst: 200,
            max_queued_replies_per_robot: 16,
            max_site_preprocess: 0,
        }
    }
}

/// When a site's model is loaded into memory.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LoadMode {
    /// At start-up and at activation (every site with an active version).
    #[default]
    Eager,
    /// On a site's first request; activation loads only sites already in memory.
    Lazy,
}

impl std::str::FromStr for LoadMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "eager" => Ok(Self::Eager),
            "lazy" => Ok(Self::Lazy),
            _ => Err(format!("{s:?}: use eager or lazy")),
        }
    }
}

/// How many site models a server keeps in memory (`[loading]`). With a
/// limit, loading one more evicts the least recently used site that has no
/// request in flight; it is loaded again on its next request.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoadPolicy {
    pub mode: LoadMode,
    /// Most site models loaded at once (`None`: no limit).
    pub max_loaded_models: Option<usize>,
    /// Most bytes of model parameters loaded at once (`None`: no limit); a
    /// model counts its parameter bytes (fp32: 4 per parameter), or its
    /// file size when the backend cannot tell.
    pub memory_budget_bytes: Option<u64>,
    /// Longest a load waits for a loaded site to become idle so it can be
    /// evicted, milliseconds (0: 30000); then the request is answered
    /// OVERLOADED.
    pub evict_wait_ms: u64,
}

impl LoadPolicy {
    pub fn validate(&self) -> Result<(), String> {
        if self.max_loaded_models == Some(0) {
            return Err("[loading] max_loaded_models must be >= 1".into());
        }
        if self.memory_budget_bytes == Some(0) {
            return Err("[loading] memory_budget_bytes must be >= 1".into());
        }
        Ok(())
    }

    /// Whether `count` models of `bytes` in all fit.
    pub fn fits(&self, count: usize, bytes: u64) -> bool {
        self.max_loaded_models.is_none_or(|m| count <= m)
            && self.memory_budget_bytes.is_none_or(|b| bytes <= b)
    }

    pub fn evict_wait(&self) -> Duration {
        Duration::from_millis(if self.evict_wait_ms == 0 {
            30_000
        } else {
            self.evict_wait_ms
        })
    }
}

/// How the server joins Zenoh.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohSettings {
    /// `peer` (default; robots connect to the server directly) or `router`.
    pub mode: String,
    /// Endpoints to listen on; empty with `connect` set means listen nowhere.
    pub listen: Vec<String>,
    /// Routers (or peers) to join.
    pub connect: Vec<String>,
    /// Multicast scouting (off by default: explicit endpoints only).
    pub multicast_scouting: bool,
    /// true (default): subscribe to every site's keys and answer requests for
    /// sites this server does not serve with UNKNOWN_SITE. false: subscribe
    /// only to the served sites' keys, so that several servers can split the
    /// sites of one Zenoh network (requests for a site nobody serves then get
    /// no reply).
    pub answer_unknown_sites: bool,
    /// A Zenoh JSON5 config file to start from (TLS, access control, ...);
    /// the fields above are applied on top of it.
    pub config_file: Option<PathBuf>,
}

impl Default for ZenohSettings {
    fn default() -> Self {
        Self {
            mode: "peer".into(),
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            multicast_scouting: false,
            answer_unknown_sites: true,
            config_file: None,
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SiteSettings {
    /// Overrides `[batching]` for this site.
    pub batching: Option<BatchConfig>,
    /// Answer poses whose uncertainty score is above this percentile
    /// (0..=100) of the active model's calibration set with LOW_CONFIDENCE
    /// (pose and covariance still sent). Absent: off. Settable at run time
    /// with `PUT /v1/sites/{site}/policy`.
    pub reject_above_percentile: Option<f64>,
    /// Overrides the top-level `precision` for this site's models.
    pub precision: Option<Precision>,
}

/// Why a serving policy was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("reject_above_percentile = {0} must be in 0..=100")]
pub struct PolicyError(pub f64);

/// Checks a `reject_above_percentile` value.
pub fn validate_reject_above_percentile(p: Option<f64>) -> Result<(), PolicyError> {
    match p {
        Some(v) if !(0.0..=100.0).contains(&v) => Err(PolicyError(v)),
        _ => Ok(()),
    }
}

/// A named bearer token from the config file or the environment.
#[derive(Clone, Deserialize)]
pub struct Token {
    pub name: String,
    pub token: String,
}

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Token")
            .field("name", &self.name)
            .field("token", &"<redacted>")
            .finish()
    }
}

/// The operator REST admin API (docs/API.md).
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdminSettings {
    /// Address of the admin API; empty string: no admin API.
    pub listen: String,
    /// Largest model upload, bytes.
    pub max_upload_bytes: usize,
    /// Bearer tokens for the mutating endpoints (`[[admin.tokens]]` with
    /// `name` and `token`); `FUSIONLOC_ADMIN_TOKEN` adds one named `env`.
    pub tokens: Vec<Token>,
    /// Longest wait for a complete request head, also between keep-alive
    /// requests, milliseconds; then the connection is closed.
    pub header_read_timeout_ms: u64,
    /// Longest pause between two chunks of an upload body, milliseconds; then 408.
    pub body_idle_timeout_ms: u64,
    /// Longest time a whole upload body may take, seconds; then 408.
    pub upload_timeout_s: u64,
    /// Longest time a response may wait for the client to take its bytes
    /// (a client that never reads), milliseconds; then the connection is
    /// closed.
    pub write_timeout_ms: u64,
    /// Most admin connections open at once; more get 503 and are closed.
    pub max_connections: usize,
    /// Uploads received or validated at once; more get 429.
    pub max_concurrent_uploads: usize,
}

impl Default for AdminSettings {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".into(),
            max_upload_bytes: 512 * 1024 * 1024,
            tokens: vec![],
            header_read_timeout_ms: 10_000,
            body_idle_timeout_ms: 30_000,
            upload_timeout_s: 600,
            write_timeout_ms: 30_000,
            max_connections: 256,
            max_concurrent_uploads: 2,
        }
    }
}

/// Sites sharded over several servers sharing one registry folder
/// (`[shard]`, `fusionloc serve --shard`; docs/OPERATIONS.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShardSettings {
    /// Shard the registry's sites over the live servers (off: this server
    /// serves every site it knows).
    pub enabled: bool,
    /// Servers per site (rendezvous hashing over the live servers).
    pub replicas: usize,
    /// Seconds between re-listings of the registry folder, for sites whose
    /// announcement this server missed.
    pub rescan_interval_s: u64,
}

impl Default for ShardSettings {
    fn default() -> Self {
        Self {
            enabled: false,
            replicas: 2,
            rescan_interval_s: 30,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// Name of the liveliness token `fusionloc/@server/<server_id>`;
    /// default: `fl-` and the Zenoh session id.
    pub server_id: Option<String>,
    /// Where the durable model registry is ([`crate::registry::Registry`]):
    /// `file://DIR`, `s3://BUCKET/PREFIX` (credentials and endpoint from the
    /// `AWS_*` environment variables) or a folder.
    pub registry: crate::registry::Location,
    /// Threads decoding and preprocessing requests (0: one per core).
    pub preprocess_threads: usize,
    pub zenoh: ZenohSettings,
    pub limits: Limits,
    /// Default batching of every site.
    pub batching: BatchConfig,
    /// Default arithmetic of every site's image backbone on the CPU:
    /// `"fp32"` (default) or `"bf16"` (AMX; where the CPU or OS lacks it the
    /// server logs once and serves fp32).
    pub precision: Precision,
    /// Sites served even before they have a model (NO_ACTIVE_MODEL until
    /// then), with optional per-site settings. Sites found in the registry are
    /// served too.
    pub sites: BTreeMap<String, SiteSettings>,
    pub admin: AdminSettings,
    /// ROS 2 robots served over rmw_zenoh (`[[ros2.robots]]`, docs/ROS2.md).
    pub ros2: Ros2Settings,
    /// When site models are loaded and how many stay in memory.
    pub loading: LoadPolicy,
    pub shard: ShardSettings,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            server_id: None,
            registry: crate::registry::Location::Local(PathBuf::from("var/registry")),
            preprocess_threads: 0,
            zenoh: ZenohSettings::default(),
            limits: Limits::default(),
            batching: BatchConfig::default(),
            precision: Precision::Fp32,
            sites: BTreeMap::new(),
            admin: AdminSettings::default(),
            ros2: Ros2Settings::default(),
            loading: LoadPolicy::default(),
            shard: ShardSettings::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("invalid config {path}: {source}")]
    Parse {
        path: PathBuf,
        source: toml::de::Error,
    },
    #[error("invalid config: {0}")]
    Invalid(String),
}

impl ServeConfig {
    pub fn from_file(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let cfg: Self = toml::from_str(&text).map_err(|source| ConfigError::Parse {
            path: path.to_path_buf(),
            source,
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Rejects settings the service cannot run with.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        for (name, b) in std::iter::once(("[batching]".to_string(), &self.batching)).chain(
            self.sites
                .iter()
                .filter_map(|(s, v)| v.batching.as_ref().map(|b| (format!("[sites.{s}]"), b))),
        ) {
            if b.max_batch_size == 0 || b.queue_capacity == 0 || b.inference_threads == 0 {
                return bad(format!(
                    "{name}: max_batch_size, queue_capacity and inference_threads must be >= 1"
                ));
            }
            if b.compute_threads > 1024 || b.inference_threads > 1024 {
                return bad(format!(
                    "{name}: inference_threads and compute_threads must be <= 1024"
                ));
            }
        }
        for (s, v) in &self.sites {
            if let Err(e) = crate::proto::keys::validate_id(s) {
                return bad(format!("site {s:?}: {e}"));
            }
            if let Err(e) = validate_reject_above_percentile(v.reject_above_percentile) {
                return bad(format!("[sites.{s}]: {e}"));
            }
        }
        if let Some(id) = &self.server_id {
            if let Err(e) = crate::proto::keys::validate_id(id) {
                return bad(format!("server_id {id:?}: {e}"));
            }
        }
        if self.shard.replicas == 0 || self.shard.rescan_interval_s == 0 {
            return bad("[shard] replicas and rescan_interval_s must be >= 1".into());
        }
        if !["peer", "client", "router"].contains(&self.zenoh.mode.as_str()) {
            return bad(format!(
                "zenoh.mode {:?}: use \"peer\", \"client\" or \"router\"",
                self.zenoh.mode
            ));
        }
        if self.shard.enabled
            && self.zenoh.mode == "peer"
            && self.zenoh.listen.is_empty()
            && !self.zenoh.multicast_scouting
        {
            // Such peers never see each other's liveliness tokens.
            return bad("[shard] needs servers that see each other: zenoh.mode = \"client\", connected to a router".into());
        }
        if let Err(e) = self.loading.validate() {
            return bad(e);
        }
        let a = &self.admin;
        if a.header_read_timeout_ms == 0
            || a.write_timeout_ms == 0
            || a.body_idle_timeout_ms == 0
            || a.upload_timeout_s == 0
            || a.max_connections == 0
            || a.max_concurrent_uploads == 0
        {
            return bad(
                "[admin] timeouts, max_connections and max_concurrent_uploads must be >= 1".into(),
            );
        }
        let l = &self.limits;
        if !(l.robot_rate.is_finite() && l.robot_rate >= 0.0) || l.robot_burst == 0 {
            return bad("limits.robot_rate must be >= 0 and limits.robot_burst >= 1".into());
        }
        if l.max_queued_replies_per_robot == 0 {
            return bad("limits.max_queued_replies_per_robot must be >= 1".into());
        }
        if self.limits.max_inflight == 0 || self.limits.max_message_bytes == 0 {
            return bad("limits.max_inflight and limits.max_message_bytes must be >= 1".into());
        }
        self.ros2.validate().map_err(ConfigError::Invalid)?;
        Ok(())
    }

    /// The precision asked for each site (see [`PrecisionPolicy`]).
    pub fn precision_policy(&self) -> PrecisionPolicy {
        PrecisionPolicy {
            default: self.precision,
            sites: self
                .sites
                .iter()
                .filter_map(|(s, v)| v.precision.map(|p| (s.clone(), p)))
                .collect(),
        }
    }

    /// The batching of `site`: its own section, else the default.
    pub fn batching_for(&self, site: &str) -> BatchConfig {
        self.sites
            .get(site)
            .and_then(|s| s.batching.clone())
            .unwrap_or_else(|| self.batching.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_partial_toml_and_validates() {
        let cfg: ServeConfig = toml::from_str(
            r#"
            registry = "/tmp/reg"
            [batching]
            max_batch_size = 4
            [sites.cafe]
            batching = { max_batch_size = 1 }
            [admin]
            listen = "127.0.0.1:9090"
            tokens = [{ name = "ops", token = "s3cret" }]
            "#,
        )
        .unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.batching.max_batch_size, 4);
        assert_eq!(cfg.batching.queue_capacity, 64);
        assert_eq!(cfg.batching_for("cafe").max_batch_size, 1);
        assert_eq!(cfg.batching_for("other").max_batch_size, 4);
        assert_eq!(cfg.admin.listen, "127.0.0.1:9090");
        assert_eq!(cfg.admin.tokens[0].name, "ops");
        assert!(!format!("{cfg:?}").contains("s3cret"));
        assert!(toml::from_str::<ServeConfig>("nope = 1").is_err());
        let mut bad = cfg.clone();
        bad.batching.max_batch_size = 0;
        assert!(bad.validate().is_err());
        let mut bad = cfg;
        bad.sites.insert("a/b".into(), SiteSettings::default());
        assert!(bad.validate().is_err());
    }

    #[test]
    fn registry_locations_and_loading_are_checked() {
        let cfg: ServeConfig = toml::from_str(
            r#"
            registry = "s3://fleet-models/prod"
            [loading]
            mode = "lazy"
            max_loaded_models = 3
            "#,
        )
        .unwrap();
        cfg.validate().unwrap();
        assert_eq!(
            cfg.registry,
            crate::registry::Location::S3 {
                bucket: "fleet-models".into(),
                prefix: "prod".into()
            }
        );
        assert_eq!(cfg.loading.mode, LoadMode::Lazy);
        assert!(cfg.loading.fits(3, u64::MAX) && !cfg.loading.fits(4, 0));
        assert!(toml::from_str::<ServeConfig>(r#"registry = "gs://x/y""#).is_err());
        assert!(toml::from_str::<ServeConfig>("[loading]\nmode = \"sometimes\"").is_err());
        let mut bad = cfg.clone();
        bad.loading.max_loaded_models = Some(0);
        assert!(bad.validate().is_err());
        let mut bad = cfg;
        bad.loading.memory_budget_bytes = Some(0);
        assert!(bad.validate().is_err());
    }

    #[test]
    fn shard_settings_need_servers_that_see_each_other() {
        let mut cfg: ServeConfig = toml::from_str(
            r#"
            [shard]
            enabled = true
            replicas = 3
            [zenoh]
            mode = "client"
            listen = []
            connect = ["tcp/router:7447"]
            "#,
        )
        .unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.shard.replicas, 3);
        assert_eq!(cfg.shard.rescan_interval_s, 30);
        // Peers behind a router without listen endpoints never see each other.
        cfg.zenoh.mode = "peer".into();
        assert!(cfg.validate().is_err());
        cfg.zenoh.mode = "bogus".into();
        assert!(cfg.validate().is_err());
        cfg.zenoh.mode = "client".into();
        cfg.shard.replicas = 0;
        assert!(cfg.validate().is_err());
        let off: ServeConfig = toml::from_str("").unwrap();
        assert!(!off.shard.enabled);
        assert_eq!(off.shard.replicas, 2);
    }

    #[test]
    fn precision_is_fp32_unless_set_and_per_site() {
        let cfg: ServeConfig = toml::from_str("").unwrap();
        assert_eq!(cfg.precision_policy().for_site("x"), Precision::Fp32);
        let cfg: ServeConfig = toml::from_str(
            r#"
            precision = "bf16"
            [sites.cafe]
            precision = "fp32"
            [sites.deli]
            "#,
        )
        .unwrap();
        let p = cfg.precision_policy();
        assert_eq!(p.for_site("cafe"), Precision::Fp32);
        assert_eq!(p.for_site("deli"), Precision::Bf16);
        assert_eq!(p.for_site("unlisted"), Precision::Bf16);
        assert!(toml::from_str::<ServeConfig>(r#"precision = "fp16""#).is_err());
    }

    #[test]
    fn the_sample_in_protocol_md_parses() {
        let doc = include_str!("../../docs/PROTOCOL.md");
        let sample = doc
            .rsplit("```toml\n")
            .next()
            .and_then(|t| t.split("```").next())
            .unwrap();
        let cfg: ServeConfig = toml::from_str(sample).unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.server_id.as_deref(), Some("fleet-a"));
        assert_eq!(cfg.batching_for("cafe").max_batch_size, 4);
        assert_eq!(cfg.admin.tokens.len(), 1);
    }
}
