//! The admin API's one error type, rendered as RFC 9457 `application/problem+json`.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::serve::models::ModelsError;

/// A problem document: what went wrong, for a person and for a program.
#[derive(Debug, Serialize, ToSchema)]
pub struct Problem {
    /// A URI naming the problem kind (`about:blank` or a `urn:fusionloc:` name).
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("{0}")]
    Unauthorized(String),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    BadRequest(String),
    /// The uploaded file is not an acceptable model; names the problem.
    #[error("{0}")]
    InvalidModel(String),
    #[error("{0}")]
    PayloadTooLarge(String),
    /// The client sent its request too slowly (408).
    #[error("{0}")]
    Timeout(String),
    /// Too many requests of this kind at once; retry later (429).
    #[error("{0}")]
    TooManyRequests(String),
    #[error("{0}")]
    Internal(String),
}

impl ApiError {
    fn parts(&self) -> (StatusCode, &'static str, &'static str) {
        match self {
            ApiError::Unauthorized(_) => (StatusCode::UNAUTHORIZED, "unauthorized", "Unauthorized"),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "not-found", "Not found"),
            ApiError::Conflict(_) => (StatusCode::CONFLICT, "conflict", "Conflict"),
            ApiError::BadRequest(_) => (StatusCode::BAD_REQUEST, "bad-request", "Bad request"),
            ApiError::InvalidModel(_) => (
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid-model",
                "Invalid model file",
            ),
            ApiError::PayloadTooLarge(_) => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "payload-too-large",
                "Upload too large",
            ),
            ApiError::Timeout(_) => (
                StatusCode::REQUEST_TIMEOUT,
                "request-timeout",
                "Request timeout",
            ),
            ApiError::TooManyRequests(_) => (
                StatusCode::TOO_MANY_REQUESTS,
                "too-many-requests",
                "Too many requests",
            ),
            ApiError::Internal(_) => (
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                "Internal error",
            ),
        }
    }

    pub fn problem(&self) -> Problem {
        let (status, kind, title) = self.parts();
        Problem {
            kind: format!("urn:fusionloc:problem:{kind}"),
            title: title.to_string(),
            status: status.as_u16(),
            detail: self.to_string(),
        }
    }
}

impl From<ModelsError> for ApiError {
    fn from(e: ModelsError) -> Self {
        match e {
            ModelsError::UnknownVersion { .. } => ApiError::NotFound(e.to_string()),
            ModelsError::VersionActive { .. } => ApiError::Conflict(e.to_string()),
            ModelsError::InvalidSiteId(_) => ApiError::BadRequest(e.to_string()),
            ModelsError::Store(_) => ApiError::Internal(e.to_string()),
            ModelsError::EmptyUpload | ModelsError::InvalidModel(_) => {
                ApiError::InvalidModel(e.to_string())
            }
            ModelsError::WrongSite { .. } => {
                ApiError::InvalidModel(format!("{e} (add ?force=true to store it anyway)"))
            }
            ModelsError::UnknownSite(_) => ApiError::NotFound(e.to_string()),
            ModelsError::NoActiveVersion(_) => ApiError::Conflict(e.to_string()),
            ModelsError::BudgetFull { .. } => ApiError::TooManyRequests(e.to_string()),
            ModelsError::Policy(_) => ApiError::BadRequest(e.to_string()),
            ModelsError::Load { .. } | ModelsError::Service(_) => ApiError::Internal(e.to_string()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let problem = self.problem();
        if problem.status >= 500 {
            tracing::error!(detail = %problem.detail, "admin request failed");
        } else {
            tracing::info!(status = problem.status, detail = %problem.detail, "admin request refused");
        }
        let body = serde_json::to_vec(&problem).unwrap_or_default();
        (
            StatusCode::from_u16(problem.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR),
            [(header::CONTENT_TYPE, "application/problem+json")],
            body,
        )
            .into_response()
    }
}

/// Every error the admin API sends is `application/problem+json`, also the
/// ones axum makes itself (a path or query that does not parse, an unknown
/// route, a wrong method): those are rewritten here, their text kept as the
/// `detail`.
pub(super) async fn ensure_problem_json(resp: Response) -> Response {
    let status = resp.status();
    // A JSON document of its own (e.g. /readyz's 503 Readiness) is left alone.
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            v.starts_with("application/problem+json") || v.starts_with("application/json")
        });
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    let (parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 16 * 1024)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let title = status.canonical_reason().unwrap_or("Error").to_string();
    let kind = title.to_ascii_lowercase().replace(' ', "-");
    let problem = Problem {
        kind: format!("urn:fusionloc:problem:{kind}"),
        detail: if text.is_empty() { title.clone() } else { text },
        title,
        status: status.as_u16(),
    };
    let body = serde_json::to_vec(&problem).unwrap_or_default();
    let mut out = (status, body).into_response();
    // Keep what the original response said besides its body (Allow on 405...).
    for (k, v) in parts.headers.iter() {
        if k != header::CONTENT_TYPE && k != header::CONTENT_LENGTH {
            out.headers_mut().insert(k.clone(), v.clone());
        }
    }
    out.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/problem+json"),
    );
    out
}

/// The answer for a path the API does not have.
pub(super) async fn not_found(uri: axum::http::Uri) -> ApiError {
    let path = crate::serve::warn_limit::truncate_for_log(uri.path(), 200);
    ApiError::NotFound(format!("no such endpoint: {path}"))
}
