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
    /// Registry problems found at start-up (corrupt files and the like).
    pub problems: Vec<String>,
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
    let reg = state.registry.lock();
    let not_ready: Vec<String> = reg
        .sites()
        .into_iter()
        .filter(|s| {
            reg.recorded_active(s)
                .is_some_and(|v| state.host.loaded_version(s) != Some(v))
        })
        .collect();
    let problems = reg
        .problems()
        .iter()
        .map(|p| format!("{} {:?}: {}", p.site, p.version, p.detail))
        .collect();
    let ready = not_ready.is_empty();
    let code = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (
        code,
        Json(Readiness {
            ready,
            not_ready,
            problems,
        }),
    )
}

/// Metrics in the Prometheus text format.
#[utoipa::path(get, path = "/metrics", tag = "health", responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
pub async fn metrics(State(state): State<AdminState>) -> impl IntoResponse {
    let mut out = state.host.metrics();
    {
        let reg = state.registry.lock();
        out.push_str("# HELP fusionloc_registry_versions Model versions stored per site.\n");
        out.push_str("# TYPE fusionloc_registry_versions gauge\n");
        for s in reg.sites() {
            let n = reg.versions(&s).map(|v| v.len()).unwrap_or(0);
            out.push_str(&format!(
                "fusionloc_registry_versions{{site=\"{s}\"}} {n}\n"
            ));
        }
        out.push_str("# HELP fusionloc_active_version Active model version per site.\n");
        out.push_str("# TYPE fusionloc_active_version gauge\n");
        for s in reg.sites() {
            if let Some(m) = reg.active(&s) {
                out.push_str(&format!(
                    "fusionloc_active_version{{site=\"{s}\"}} {}\n",
                    m.version
                ));
            }
        }
        out.push_str("# HELP fusionloc_registry_problems Registry problems found at start-up.\n");
        out.push_str("# TYPE fusionloc_registry_problems gauge\n");
        out.push_str(&format!(
            "fusionloc_registry_problems {}\n",
            reg.problems().len()
        ));
    }
    out.push_str("# HELP fusionloc_admin_refused_connections_total Admin connections refused at the connection limit.\n");
    out.push_str("# TYPE fusionloc_admin_refused_connections_total counter\n");
    out.push_str(&format!(
        "fusionloc_admin_refused_connections_total {}\n",
        state
            .http
            .refused_connections
            .load(std::sync::atomic::Ordering::Relaxed)
    ));
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out)
}

/// This API's OpenAPI 3 document.
#[utoipa::path(get, path = "/openapi.json", tag = "health", responses((status = 200, description = "OpenAPI document")))]
pub async fn openapi_json() -> impl IntoResponse {
    Json(ApiDoc::openapi())
}
