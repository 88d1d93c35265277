//! The operator REST admin API (axum), versioned under `/v1`: HTTP only.
//!
//! Every handler parses the request, calls the model lifecycle through
//! [`Models`] (the server's [`crate::serve::ModelManager`]; tests plug in a
//! fake) and renders the answer; no handler touches the registry, a site's
//! slot or the model code.

mod auth;
mod error;
mod health;
pub mod http;
mod models;
#[cfg(test)]
mod tests;
pub mod upload_body;

pub use auth::{BindError, Tokens};
pub use error::{ApiError, Problem};
pub use http::{HttpCounters, HttpLimits};

use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use axum::Router;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::Arc;
use utoipa::{OpenApi, ToSchema};

use super::metrics::status_label;
use super::models::{Models, ServerState};
use super::stats::SiteStatsSnapshot;

/// One bucket of a cumulative histogram.
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct Bucket {
    /// Upper bound (inclusive); `None` is +Inf.
    pub le: Option<f64>,
    pub count: u64,
}

/// Serving statistics of one site since the server started.
#[derive(Debug, Clone, Serialize, ToSchema, Default, PartialEq)]
pub struct SiteStats {
    pub requests: u64,
    pub ok: u64,
    /// Poses answered LOW_CONFIDENCE (uncertainty above the site's policy).
    pub low_confidence: u64,
    /// Error replies by status code name, e.g. `OVERLOADED`.
    pub errors: BTreeMap<String, u64>,
    /// End-to-end latency histogram, milliseconds (cumulative buckets).
    pub latency_ms: Vec<Bucket>,
    /// How many batches of each size ran.
    pub batch_sizes: BTreeMap<usize, u64>,
    /// The version being served: a registry version number, or the
    /// `file-…` name of a model file given on the command line.
    #[schema(value_type = Option<Object>)]
    pub loaded_version: Option<super::backend::ModelVersion>,
}

impl SiteStats {
    /// The admin API's view of a site snapshot: cumulative latency buckets.
    pub fn from_snapshot(s: &SiteStatsSnapshot) -> Self {
        let mut acc = 0;
        let latency_ms = s
            .latency_ms
            .iter()
            .map(|&(ub, c)| {
                acc += c;
                Bucket {
                    le: ub.is_finite().then_some(ub),
                    count: acc,
                }
            })
            .collect();
        SiteStats {
            requests: s.requests,
            ok: s.ok,
            low_confidence: s.low_confidence,
            errors: s
                .errors
                .iter()
                .map(|(k, v)| (status_label(k), *v))
                .collect(),
            latency_ms,
            batch_sizes: s.batch_sizes.clone(),
            loaded_version: s.active_version.clone(),
        }
    }
}

/// Admin API settings.
#[derive(Debug, Clone)]
pub struct AdminConfig {
    pub max_upload_bytes: usize,
    pub tokens: Tokens,
    /// Uploads received or validated at once; more get 429.
    pub max_concurrent_uploads: usize,
    /// Longest pause between two chunks of an upload body; then 408.
    pub body_idle_timeout: std::time::Duration,
    /// Longest time a whole upload body may take; then 408.
    pub upload_timeout: std::time::Duration,
}

impl Default for AdminConfig {
    fn default() -> Self {
        Self {
            max_upload_bytes: 512 * 1024 * 1024,
            tokens: Tokens::default(),
            max_concurrent_uploads: 2,
            body_idle_timeout: std::time::Duration::from_secs(30),
            upload_timeout: std::time::Duration::from_secs(600),
        }
    }
}

impl AdminConfig {
    /// The `[admin]` section of the config file as the router takes it.
    pub fn from_settings(s: &super::config::AdminSettings, tokens: Tokens) -> Self {
        Self {
            max_upload_bytes: s.max_upload_bytes,
            tokens,
            max_concurrent_uploads: s.max_concurrent_uploads,
            body_idle_timeout: std::time::Duration::from_millis(s.body_idle_timeout_ms),
            upload_timeout: std::time::Duration::from_secs(s.upload_timeout_s),
        }
    }
}

impl HttpLimits {
    /// The connection limits of the `[admin]` config section.
    pub fn from_settings(s: &super::config::AdminSettings) -> Self {
        Self {
            header_read_timeout: std::time::Duration::from_millis(s.header_read_timeout_ms),
            write_timeout: std::time::Duration::from_millis(s.write_timeout_ms),
            max_connections: s.max_connections,
            ..Default::default()
        }
    }
}

/// Shared state of the admin handlers.
#[derive(Clone)]
pub struct AdminState {
    /// The model lifecycle (the admin API's port).
    pub models: Arc<dyn Models>,
    /// Readiness, metrics and the upload folder.
    pub server: Arc<dyn ServerState>,
    pub config: Arc<AdminConfig>,
    /// One permit per upload being received or validated.
    pub uploads: Arc<tokio::sync::Semaphore>,
    /// Counters of the HTTP server in front of the router (give the same
    /// `Arc` to [`http::serve`]), exported in `/metrics`.
    pub http: Arc<HttpCounters>,
}

impl AdminState {
    /// The state over one implementation of both traits (the
    /// [`crate::serve::ModelManager`], or a test's fake).
    pub fn new<M: Models + ServerState>(models: Arc<M>, config: AdminConfig) -> Self {
        Self {
            server: models.clone(),
            models,
            uploads: Arc::new(tokio::sync::Semaphore::new(
                config.max_concurrent_uploads.max(1),
            )),
            config: Arc::new(config),
            http: Arc::default(),
        }
    }
}

#[derive(OpenApi)]
#[openapi(
    info(title = "FusionLoc admin API", description = "Upload, activate and roll back per-site relocalization models; service health and statistics."),
    paths(
        models::upload, models::list_sites, models::list_versions, models::describe,
        models::activate, models::delete, models::site_stats, models::get_policy, models::put_policy,
        health::healthz, health::readyz, health::metrics, health::openapi_json
    ),
    components(schemas(
        Problem, SiteStats, models::PolicyView, models::PolicyUpdate, Bucket, models::SiteSummary, models::VersionView, models::ActivateReply,
        health::Readiness, crate::serve::models::StoredVersion, crate::serve::models::VersionState,
        crate::serve::models::StoreProblem, crate::serve::models::ProblemState
    )),
    modifiers(&BearerAuth)
)]
pub struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The admin router. Bodies larger than `max_upload_bytes` get 413.
pub fn router(state: AdminState) -> Router {
    let limit = state.config.max_upload_bytes;
    Router::new()
        .route("/v1/sites", get(models::list_sites))
        .route(
            "/v1/sites/{site}/models",
            get(models::list_versions).post(models::upload),
        )
        .route(
            "/v1/sites/{site}/models/{version}",
            get(models::describe).delete(models::delete),
        )
        .route(
            "/v1/sites/{site}/models/{version}/activate",
            post(models::activate),
        )
        .route("/v1/sites/{site}/stats", get(models::site_stats))
        .route(
            "/v1/sites/{site}/policy",
            get(models::get_policy).put(models::put_policy),
        )
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/metrics", get(health::metrics))
        .route("/openapi.json", get(health::openapi_json))
        .fallback(error::not_found)
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::map_response(error::ensure_problem_json))
        .with_state(state)
}
