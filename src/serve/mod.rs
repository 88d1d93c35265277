//! The fleet relocalization service: robots send a camera image and a laser
//! scan over Zenoh, each site's dynamic batcher runs them through the site's
//! active model on dedicated inference threads, and every request gets
//! exactly one reply (a pose or a typed error). See docs/PROTOCOL.md.
//!
//! Data path: [`endpoint`] (Zenoh) -> [`Service::relocalize`] (limits,
//! decoding, preprocessing on a thread pool) -> [`site::Site`] queue ->
//! [`batcher`] -> [`backend::PoseBackend::infer`].

pub mod admin;
pub mod backend;
pub(crate) mod batcher;
pub mod config;
pub mod endpoint;
pub mod host;
pub mod keys;
pub mod predictor;
pub mod service;
pub mod site;
pub mod stats;
pub mod store;

pub use backend::{ActiveModel, BackendError, ModelLoader, PoseBackend};
pub use config::{BatchConfig, Limits, ServeConfig, ZenohSettings};
pub use endpoint::{Server, ServerError, ServerOptions};
pub use predictor::{PrecisionPolicy, PredictorLoader};
pub use service::{Reply, Service, ServiceError};
pub use site::{ModelSlot, Site};
pub use stats::{SiteStats, SiteStatsSnapshot};
pub use store::{ModelStore, StoreError, StoredModel};
