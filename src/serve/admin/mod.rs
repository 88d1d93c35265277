//! The operator REST admin API (axum), versioned under `/v1`.
//!
//! It owns the durable [`Registry`] and talks to the running service only
//! through [`ModelHost`] (load a version, read stats), and to the model code
//! only through [`ModelValidator`] (is this file a model we can serve?).

mod auth;
mod error;
mod health;
pub mod http;
mod models;
pub mod upload_body;

pub use auth::{BindError, Token, Tokens};
pub use error::{ApiError, Problem};
pub use http::{HttpCounters, HttpLimits};

use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use axum::Router;
use parking_lot::Mutex;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::Arc;
use utoipa::{OpenApi, ToSchema};

use crate::registry::Registry;

/// What the admin API needs from the running service.
pub trait ModelHost: Send + Sync + 'static {
    /// Loads a model file (already validated, checksum verified) and makes it
    /// the site's serving model. Batches in flight finish on the old model.
    fn install(&self, site: &str, version: u64, bytes: &[u8]) -> Result<(), String>;
    /// Serves `site` without a model (robots get NO_ACTIVE_MODEL) unless it
    /// is served already: a registry site whose active version is missing or
    /// corrupt, or that has versions but none active.
    fn add_site(&self, site: &str) -> Result<(), String>;
    /// The version a site is serving now, if any.
    fn loaded_version(&self, site: &str) -> Option<u64>;
    /// Serving statistics of a site, if the service knows it.
    fn site_stats(&self, site: &str) -> Option<SiteStats>;
    /// The service's metrics in the Prometheus text format.
    fn metrics(&self) -> String;
}

/// What the admin API needs from the model code: full validation of a file.
pub trait ModelValidator: Send + Sync + 'static {
    /// Parses the file, checks its config and every tensor, runs a dummy
    /// forward pass and checks the output is finite.
    fn validate(&self, bytes: &[u8]) -> Result<ModelSummary, String>;
}

/// What validation learnt about a model file.
#[derive(Debug, Clone)]
pub struct ModelSummary {
    pub config: serde_json::Value,
    pub training: Option<serde_json::Value>,
    /// The site the model was trained for, from its metadata.
    pub site_id: Option<String>,
}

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
    /// Error replies by status code name, e.g. `OVERLOADED`.
    pub errors: BTreeMap<String, u64>,
    /// End-to-end latency histogram, milliseconds (cumulative buckets).
    pub latency_ms: Vec<Bucket>,
    /// How many batches of each size ran.
    pub batch_sizes: BTreeMap<usize, u64>,
    pub loaded_version: Option<u64>,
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

/// Shared state of the admin handlers.
#[derive(Clone)]
pub struct AdminState {
    pub registry: Arc<Mutex<Registry>>,
    pub host: Arc<dyn ModelHost>,
    pub validator: Arc<dyn ModelValidator>,
    pub config: Arc<AdminConfig>,
    /// One permit per upload being received or validated.
    pub uploads: Arc<tokio::sync::Semaphore>,
    /// Counters of the HTTP server in front of the router (give the same
    /// `Arc` to [`http::serve`]), exported in `/metrics`.
    pub http: Arc<HttpCounters>,
}

impl AdminState {
    pub fn new(
        registry: Registry,
        host: Arc<dyn ModelHost>,
        validator: Arc<dyn ModelValidator>,
        config: AdminConfig,
    ) -> Self {
        Self {
            registry: Arc::new(Mutex::new(registry)),
            host,
            validator,
            uploads: Arc::new(tokio::sync::Semaphore::new(
                config.max_concurrent_uploads.max(1),
            )),
            config: Arc::new(config),
            http: Arc::default(),
        }
    }
}

/// Loads every site's active version into the host at start-up. A site whose
/// model cannot be read or loaded is reported and skipped; the others serve.
/// Returns the sites that failed, with why.
pub fn load_active_models(registry: &Registry, host: &dyn ModelHost) -> Vec<(String, String)> {
    let mut failed = Vec::new();
    for site in registry.sites() {
        let Some(meta) = registry.active(&site) else {
            if let Err(e) = host.add_site(&site) {
                tracing::error!(site = %site, error = %e, "cannot serve site");
                failed.push((site, e));
            } else if let Some(v) = registry.recorded_active(&site) {
                let e = format!("active version {v} is missing or corrupt");
                tracing::error!(site = %site, version = v, "site served without a model: {e}");
                failed.push((site, e));
            }
            continue;
        };
        let res = registry
            .read_model(&site, meta.version)
            .map_err(|e| e.to_string())
            .and_then(|bytes| host.install(&site, meta.version, &bytes));
        match res {
            Ok(()) => tracing::info!(site = %site, version = meta.version, "serving active model"),
            Err(e) => {
                tracing::error!(site = %site, version = meta.version, error = %e, "cannot load active model");
                if let Err(e2) = host.add_site(&site) {
                    tracing::error!(site = %site, error = %e2, "cannot serve site");
                }
                failed.push((site, e));
            }
        }
    }
    failed
}

#[derive(OpenApi)]
#[openapi(
    info(title = "FusionLoc admin API", description = "Upload, activate and roll back per-site relocalization models; service health and statistics."),
    paths(
        models::upload, models::list_sites, models::list_versions, models::describe,
        models::activate, models::delete, models::site_stats,
        health::healthz, health::readyz, health::metrics, health::openapi_json
    ),
    components(schemas(
        Problem, SiteStats, Bucket, models::SiteSummary, models::VersionView, models::ActivateReply,
        health::Readiness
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
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/metrics", get(health::metrics))
        .route("/openapi.json", get(health::openapi_json))
        .fallback(error::not_found)
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::map_response(error::ensure_problem_json))
        .with_state(state)
}

/// The validator the server uses: the model code's full check on the CPU.
#[derive(Debug, Clone, Default)]
pub struct ModelFileValidator;

impl ModelValidator for ModelFileValidator {
    fn validate(&self, bytes: &[u8]) -> Result<ModelSummary, String> {
        let predictor = crate::model::validate_model_bytes(bytes, &candle_core::Device::Cpu)
            .map_err(|e| e.to_string())?;
        let cfg = predictor.config();
        Ok(ModelSummary {
            config: serde_json::to_value(cfg).map_err(|e| e.to_string())?,
            training: cfg.training.clone(),
            site_id: cfg.site_id.clone(),
        })
    }
}
