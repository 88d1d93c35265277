//! Liveness, readiness, Prometheus metrics and the OpenAPI document.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::Json;
use serde::Serialize;
use utoipa::{OpenApi, ToSchema};

use super::{AdminState, ApiDoc};

#[derive(Debug, Serialize, ToSchema)]
pub struct Readiness {
    pub ready: bool,
    /// Sites whose recorded active version is not (yet) the one being
    /// served: not loaded yet, failed to load, or missing/corrupt on disk.
    pub not_ready: Vec<String>,
    /// Registry problems found at start-up (corrupt files and the like):
    /// site, version, state, reason.
    pub problems: Vec<crate::serve::models::StoreProblem>,
}

/// The process is up.
#[utoipa::path(get, path = "/healthz", tag = "health", responses((status = 200, description = "Alive")))]
pub async fn healthz() -> &'static str {
    "ok"
}

/// Ready when every site with an active version is serving it (a site whose
/// active version is corrupt or missing is not ready).
#[utoipa::path(get, path = "/readyz", tag = "health",
    responses((status = 200, body = Readiness), (status = 503, body = Readiness)))]
pub async fn readyz(State(state): State<AdminState>) -> impl IntoResponse {
    let r = state.server.readiness();
    let ready = r.not_ready.is_empty();
    let code = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (
        code,
        Json(Readiness {
            ready,
            not_ready: r.not_ready,
            problems: r.problems,
        }),
    )
}

/// Metrics in the OpenMetrics text format (which Prometheus scrapes);
/// latencies in seconds.
#[utoipa::path(get, path = "/metrics", tag = "health", responses((status = 200, description = "OpenMetrics text format", content_type = "application/openmetrics-text")))]
pub async fn metrics(State(state): State<AdminState>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, crate::serve::metrics::CONTENT_TYPE)],
        state.server.metrics(),
    )
}

/// This API's OpenAPI 3 document.
#[utoipa::path(get, path = "/openapi.json", tag = "health", responses((status = 200, description = "OpenAPI document")))]
pub async fn openapi_json() -> impl IntoResponse {
    Json(ApiDoc::openapi())
}
