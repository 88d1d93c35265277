//! The admin API's one error type, rendered as RFC 9457 `application/problem+json`.

use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::registry::RegistryError;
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

impl From<RegistryError> for ApiError {
    fn from(e: RegistryError) -> Self {
        match e {
            RegistryError::UnknownSite(_) | RegistryError::UnknownVersion { .. } => {
                ApiError::NotFound(e.to_string())
            }
            RegistryError::VersionActive { .. } => ApiError::Conflict(e.to_string()),
            RegistryError::InvalidSiteId(_) => ApiError::BadRequest(e.to_string()),
            RegistryError::Corrupt { .. }
            | RegistryError::Io { .. }
            | RegistryError::BadMetadata { .. } => ApiError::Internal(e.to_string()),
        }
    }
}

impl From<ModelsError> for ApiError {
    fn from(e: ModelsError) -> Self {
        match e {
            ModelsError::Registry(e) => e.into(),
            ModelsError::EmptyUpload | ModelsError::InvalidModel(_) => {
                ApiError::InvalidModel(e.to_string())
            }
            ModelsError::WrongSite { .. } => {
                ApiError::InvalidModel(format!("{e} (add ?force=true to store it anyway)"))
            }
            ModelsError::UnknownSite(_) => ApiError::NotFound(e.to_string()),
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
