//! The fleet relocalization service: robots send a camera image and a laser
//! scan over Zenoh, each site's dynamic batcher runs them through the site's
//! active model on dedicated inference threads, and every request gets
//! exactly one reply (a pose or a typed error). See docs/PROTOCOL.md.
//!
//! Data path: a transport ([`Server`], the Zenoh endpoint with protobuf; the
//! [`ros2`] bridge with CDR) turns its wire format into an [`Incoming`]
//! request -> [`Service::relocalize`] (limits, decoding, preprocessing on a
//! thread pool) -> [`Site`] queue -> batcher -> [`PoseBackend::infer`] -> one
//! [`Answer`], which the transport turns back into its wire format.
//!
//! Model path: [`admin`] (HTTP) -> [`ModelManager`] (validate once, store,
//! activate with roll-back) -> registry + [`Site`] slot. The FusionLoc model
//! enters only through the adapter [`PredictorLoader`] / [`FusionLocBackend`].

pub mod admin;
mod app;
mod backend;
mod batcher;
mod config;
mod endpoint;
mod fair;
mod fusionloc;
mod metrics;
mod models;
mod outbox;
mod rate;
mod request;
pub mod ros2;
/// The `[ros2]` settings: plain data beside the config (the bridge and the
/// config both read them; `serve::ros2` re-exports them).
mod ros2_settings;
mod service;
mod shard;
mod site;
mod slot;
mod stats;
mod warn_limit;

pub use app::{App, AppError, AppHandle, ModelFile, SILENT_ROBOT_WARNING_AFTER};
pub use backend::{
    ActiveModel, BackendError, Inferred, LoadedModel, ModelCodeError, ModelLoader, ModelSummary,
    ModelVersion, PoseBackend, PoseSpread,
};
pub use config::{
    validate_reject_above_percentile, AdminSettings, BatchConfig, ConfigError, Limits, LoadMode,
    LoadPolicy, PolicyError, ServeConfig, ShardSettings, SiteSettings, Token, ZenohSettings,
};
/// The Zenoh endpoint's protobuf conversions (requests in, answers out).
pub use endpoint::wire;
pub use endpoint::{
    open_session_retrying, server_zenoh_config, Server, ServerError, ServerOptions, SiteRole,
};
pub use fusionloc::{FusionLocBackend, PrecisionPolicy, PredictorLoader};
pub use models::{
    Activation, LoadOutcome, LoadedStats, ModelManager, Models, ModelsError, Readiness,
    ReceivedModel, ServerState, SiteChange, SiteChangeKind, SiteModels, SitePolicy, UploadOptions,
    Uploaded, VersionInfo,
};
pub use outbox::OutboxCounters;
pub use request::{
    Answer, AnswerSpread, Decoded, EncodedImage, Incoming, LocalizeRequest, Refusal, ReplyStatus,
    RequestTimings,
};
pub use service::{ColdStart, ColdStartError, Reply, Service, ServiceError, UNROUTED};
pub use shard::{owners, rendezvous_weight, role_of, Shard, ShardOptions};
pub use site::{Site, SiteError};
pub use slot::ModelSlot;
pub use stats::{SiteStats, SiteStatsSnapshot, LATENCY_BUCKETS_MS};
