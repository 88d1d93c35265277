//! The operator REST admin API (axum), versioned under `/v1`.
//!
//! It owns the durable [`Registry`] and talks to the running service only
//! through [`ModelHost`] (load a version, read stats), and to the model code
//! only through [`ModelValidator`] (is this file a model we can serve?).

mod auth;
mod error;
mod health;
mod models;

pub use auth::{BindError, Token, Tokens};
pub use error::{ApiError, Problem};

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
    /// The version a site is serving now, if any.
    fn loaded_version(&self, site: &str) -> Option<u64>;
    /// Serving statistics of a site, if the service knows it.
    fn site_stats(&self, site: &str) -> Option<SiteStats>;
    /// The service's metrics in the Prometheus text format.
    fn metrics(&self) -> String;
    /// A served site's uncertainty policy and what its active model offers.
    fn policy(&self, site: &str) -> Option<SitePolicy>;
    /// Sets a served site's `reject_above_percentile` (`None`: off).
    fn set_policy(
        &self,
        site: &str,
        reject_above_percentile: Option<f64>,
    ) -> Result<SitePolicy, String>;
}

/// A site's serving policy on uncertainty (docs/API.md).
#[derive(Debug, Clone, Serialize, serde::Deserialize, ToSchema, Default, PartialEq)]
pub struct SitePolicy {
    /// Poses whose uncertainty score is above this percentile (0..=100) of
    /// the active model's calibration set are answered LOW_CONFIDENCE;
    /// `null`: off (the default).
    pub reject_above_percentile: Option<f64>,
    /// Whether the active model has an uncertainty head.
    #[serde(default)]
    pub model_has_uncertainty: bool,
    /// Whether the active model carries a calibration (without one the
    /// policy rejects nothing).
    #[serde(default)]
    pub model_calibrated: bool,
    /// The score threshold the policy means for the active model.
    #[serde(default)]
    pub score_threshold: Option<f64>,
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
    /// Poses answered LOW_CONFIDENCE (uncertainty above the site's policy).
    pub low_confidence: u64,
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
}

impl Default for AdminConfig {
    fn default() -> Self {
        Self {
            max_upload_bytes: 512 * 1024 * 1024,
            tokens: Tokens::default(),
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
            config: Arc::new(config),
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
        models::activate, models::delete, models::site_stats, models::get_policy, models::put_policy,
        health::healthz, health::readyz, health::metrics, health::openapi_json
    ),
    components(schemas(
        Problem, SiteStats, SitePolicy, models::PolicyUpdate, Bucket, models::SiteSummary, models::VersionView, models::ActivateReply,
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
        .route(
            "/v1/sites/{site}/policy",
            get(models::get_policy).put(models::put_policy),
        )
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/metrics", get(health::metrics))
        .route("/openapi.json", get(health::openapi_json))
        .layer(DefaultBodyLimit::max(limit))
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
