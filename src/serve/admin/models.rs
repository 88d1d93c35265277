//! Model versions per site: upload, list, describe, activate, delete; site stats.

use axum::extract::{FromRequest, Multipart, Path, Query, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::Json;
use bytes::Bytes;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::error::{ApiError, Problem};
use super::upload_body::{body_to_file, BodyError, BodyLimits, ReceivedFile, SafetensorsPrefix};
use super::{AdminState, SiteStats};
use crate::serve::backend::ModelVersion;
use crate::serve::models::{
    check_site_id, Activation, SiteModels, SitePolicy, UploadOptions, VersionInfo,
};

/// A site as the registry and the service see it.
#[derive(Debug, Serialize, ToSchema)]
pub struct SiteSummary {
    pub site: String,
    /// Intact stored versions.
    pub versions: usize,
    /// Every version in the store with its state (active, inactive,
    /// corrupt), oldest first: what to delete or replace.
    pub stored: Vec<crate::serve::models::StoredVersion>,
    pub active_version: Option<u64>,
    /// The version the service is serving right now: a registry version
    /// number, or the `file-…` name of a model file given on the command line.
    #[schema(value_type = Option<Object>)]
    pub loaded_version: Option<ModelVersion>,
    /// With sharding (`fusionloc serve --shard`): the servers serving the
    /// site now, primary first. Absent on a server that is not sharded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub served_by: Option<Vec<String>>,
}

impl From<SiteModels> for SiteSummary {
    fn from(s: SiteModels) -> Self {
        Self {
            site: s.site,
            versions: s.versions,
            stored: s.stored,
            active_version: s.active_version,
            loaded_version: s.loaded_version,
            served_by: s.served_by,
        }
    }
}

/// One stored model version.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct VersionView {
    pub site: String,
    pub version: u64,
    pub sha256: String,
    pub size: u64,
    /// Seconds since the Unix epoch.
    pub uploaded_at: u64,
    /// Name of the token that uploaded it.
    pub uploaded_by: String,
    pub active: bool,
    /// The model config from the file's metadata.
    #[schema(value_type = Object)]
    pub config: serde_json::Value,
    /// The training summary from the file's metadata.
    #[schema(value_type = Option<Object>)]
    pub training: Option<serde_json::Value>,
}

impl VersionView {
    fn new(m: VersionInfo, active: Option<u64>) -> Self {
        Self {
            active: active == Some(m.version),
            site: m.site,
            version: m.version,
            sha256: m.sha256,
            size: m.size,
            uploaded_at: m.uploaded_at,
            uploaded_by: m.uploaded_by,
            config: m.config,
            training: m.training,
        }
    }
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ActivateReply {
    pub site: String,
    pub active_version: u64,
    pub previous_version: Option<u64>,
}

impl From<Activation> for ActivateReply {
    fn from(a: Activation) -> Self {
        Self {
            site: a.site,
            active_version: a.active_version,
            previous_version: a.previous_version,
        }
    }
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct UploadParams {
    /// Activate the new version once stored.
    #[serde(default)]
    pub activate: bool,
    /// Accept a model whose metadata names a different site.
    #[serde(default)]
    pub force: bool,
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::Internal(format!("admin worker failed: {e}")))?
}

fn body_error(e: BodyError) -> ApiError {
    match e {
        BodyError::TooLarge(limit) => {
            ApiError::PayloadTooLarge(format!("model uploads are limited to {limit} bytes"))
        }
        BodyError::Idle(_) | BodyError::Slow(_) => ApiError::Timeout(e.to_string()),
        BodyError::Read(_) => ApiError::BadRequest(e.to_string()),
        BodyError::Io(_) => ApiError::Internal(e.to_string()),
        BodyError::NotSafetensors(_) => ApiError::InvalidModel(e.to_string()),
    }
}

/// Receives the upload (raw body, or the multipart field `model`) into a
/// temporary file in the models' incoming folder (see [`body_to_file`]).
async fn read_upload(req: Request, state: &AdminState) -> Result<ReceivedFile, ApiError> {
    let limits = BodyLimits {
        max_bytes: state.config.max_upload_bytes as u64,
        idle_timeout: state.config.body_idle_timeout,
        total_timeout: state.config.upload_timeout,
    };
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limits.max_bytes) {
        return Err(body_error(BodyError::TooLarge(limits.max_bytes)));
    }
    let dir = state.server.incoming_dir();
    let is_multipart = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("multipart/form-data"));
    if !is_multipart {
        let body = req.into_body().into_data_stream();
        return body_to_file(body, &dir, limits, Some(SafetensorsPrefix::default()))
            .await
            .map_err(body_error);
    }
    let mut mp = Multipart::from_request(req, state)
        .await
        .map_err(|e| ApiError::BadRequest(e.body_text()))?;
    loop {
        let next = tokio::time::timeout(limits.idle_timeout, mp.next_field()).await;
        let field = match next {
            Err(_) => return Err(body_error(BodyError::Idle(limits.idle_timeout))),
            Ok(Err(e)) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                return Err(body_error(BodyError::TooLarge(limits.max_bytes)))
            }
            Ok(Err(e)) => return Err(ApiError::BadRequest(e.body_text())),
            Ok(Ok(None)) => {
                return Err(ApiError::BadRequest(
                    "multipart upload has no 'model' file field".into(),
                ))
            }
            Ok(Ok(Some(f))) => f,
        };
        if field.name() == Some("model") || field.file_name().is_some() {
            return body_to_file(field, &dir, limits, Some(SafetensorsPrefix::default()))
                .await
                .map_err(body_error);
        }
    }
}

/// Upload a model for a site (raw body or multipart field `model`).
///
/// The file is fully validated (parse, config, every tensor, a dummy forward
/// pass with finite output) before anything is stored. Bytes identical to a
/// stored version of the site store nothing: the reply is 200 with that
/// version (activated first if `activate=true`), so a retry is safe.
#[utoipa::path(post, path = "/v1/sites/{site}/models", tag = "models",
    params(("site" = String, Path, description = "Site id"), UploadParams),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The model's safetensors file"),
    responses(
        (status = 201, description = "Stored", body = VersionView),
        (status = 200, description = "The same bytes are stored already as this version", body = VersionView),
        (status = 408, body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Too many uploads at once", body = Problem, content_type = "application/problem+json"),
        (status = 401, body = Problem, content_type = "application/problem+json"),
        (status = 413, body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Not a valid model", body = Problem, content_type = "application/problem+json")),
    security(("bearer" = [])))]
pub async fn upload(
    State(state): State<AdminState>,
    Path(site): Path<String>,
    Query(params): Query<UploadParams>,
    req: Request,
) -> Result<(StatusCode, Json<VersionView>), ApiError> {
    let who = state.config.tokens.authorize(req.headers())?;
    check_site_id(&site)?;
    // Bounds the memory and CPU of uploads: each holds its file's bytes and
    // loaded tensors while it is validated.
    let Ok(_permit) = state.uploads.clone().try_acquire_owned() else {
        return Err(ApiError::TooManyRequests(format!(
            "{} uploads are in progress already; retry later",
            state.config.max_concurrent_uploads
        )));
    };
    let model = read_upload(req, &state)
        .await?
        .into_model()
        .await
        .map_err(|e| ApiError::Internal(format!("cannot read the received upload: {e}")))?;
    let options = UploadOptions {
        activate: params.activate,
        force: params.force,
    };
    let models = state.models.clone();
    let up = blocking(move || Ok(models.upload(&site, model, &who, options)?)).await?;
    // The same bytes as a stored version: nothing new was stored (a retry).
    let code = if up.repeated {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((code, Json(VersionView::new(up.meta, up.active_version))))
}

/// List sites.
#[utoipa::path(get, path = "/v1/sites", tag = "sites",
    responses((status = 200, body = Vec<SiteSummary>)))]
pub async fn list_sites(State(state): State<AdminState>) -> Json<Vec<SiteSummary>> {
    Json(state.models.sites().into_iter().map(Into::into).collect())
}

/// List a site's stored versions, oldest first.
#[utoipa::path(get, path = "/v1/sites/{site}/models", tag = "models",
    params(("site" = String, Path, description = "Site id")),
    responses((status = 200, body = Vec<VersionView>),
        (status = 404, body = Problem, content_type = "application/problem+json")))]
pub async fn list_versions(
    State(state): State<AdminState>,
    Path(site): Path<String>,
) -> Result<Json<Vec<VersionView>>, ApiError> {
    let active = state.models.active_version(&site);
    Ok(Json(
        state
            .models
            .versions(&site)?
            .into_iter()
            .map(|m| VersionView::new(m, active))
            .collect(),
    ))
}

/// Describe one version.
#[utoipa::path(get, path = "/v1/sites/{site}/models/{version}", tag = "models",
    params(("site" = String, Path, description = "Site id"), ("version" = u64, Path, description = "Version number")),
    responses((status = 200, body = VersionView),
        (status = 404, body = Problem, content_type = "application/problem+json")))]
pub async fn describe(
    State(state): State<AdminState>,
    Path((site, version)): Path<(String, u64)>,
) -> Result<Json<VersionView>, ApiError> {
    let active = state.models.active_version(&site);
    Ok(Json(VersionView::new(
        state.models.version(&site, version)?,
        active,
    )))
}

/// Activate a version (also how to roll back). Requests in flight finish on
/// the old model; new batches use the new one.
#[utoipa::path(post, path = "/v1/sites/{site}/models/{version}/activate", tag = "models",
    params(("site" = String, Path, description = "Site id"), ("version" = u64, Path, description = "Version number")),
    responses((status = 200, body = ActivateReply),
        (status = 401, body = Problem, content_type = "application/problem+json"),
        (status = 404, body = Problem, content_type = "application/problem+json")),
    security(("bearer" = [])))]
pub async fn activate(
    State(state): State<AdminState>,
    Path((site, version)): Path<(String, u64)>,
    headers: HeaderMap,
) -> Result<Json<ActivateReply>, ApiError> {
    state.config.tokens.authorize(&headers)?;
    let models = state.models.clone();
    let a = blocking(move || Ok(models.activate(&site, version)?)).await?;
    Ok(Json(a.into()))
}

/// Delete a version; refused (409) for the active one.
#[utoipa::path(delete, path = "/v1/sites/{site}/models/{version}", tag = "models",
    params(("site" = String, Path, description = "Site id"), ("version" = u64, Path, description = "Version number")),
    responses((status = 204, description = "Deleted"),
        (status = 401, body = Problem, content_type = "application/problem+json"),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The version is active", body = Problem, content_type = "application/problem+json")),
    security(("bearer" = [])))]
pub async fn delete(
    State(state): State<AdminState>,
    Path((site, version)): Path<(String, u64)>,
    headers: HeaderMap,
) -> Result<StatusCode, ApiError> {
    state.config.tokens.authorize(&headers)?;
    let models = state.models.clone();
    blocking(move || Ok(models.delete(&site, version)?)).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// A site's serving statistics: requests, errors by code, latency histogram,
/// batch sizes, active version.
#[utoipa::path(get, path = "/v1/sites/{site}/stats", tag = "sites",
    params(("site" = String, Path, description = "Site id")),
    responses((status = 200, body = SiteStats),
        (status = 404, body = Problem, content_type = "application/problem+json")))]
pub async fn site_stats(
    State(state): State<AdminState>,
    Path(site): Path<String>,
) -> Result<Json<SiteStats>, ApiError> {
    let snap = state.models.site_stats(&site)?;
    Ok(Json(SiteStats::from_snapshot(&snap)))
}

/// The body of `PUT /v1/sites/{site}/policy`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PolicyUpdate {
    /// 0..=100, or `null` to turn rejection off.
    pub reject_above_percentile: Option<f64>,
}

/// A site's uncertainty policy (docs/API.md).
#[derive(Debug, Serialize, ToSchema)]
pub struct PolicyView {
    /// Poses whose uncertainty score is above this percentile (0..=100) of
    /// the active model's calibration set are answered LOW_CONFIDENCE;
    /// `null`: off (the default).
    pub reject_above_percentile: Option<f64>,
    /// Whether the active model has an uncertainty head.
    pub model_has_uncertainty: bool,
    /// Whether the active model carries a calibration (without one the
    /// policy rejects nothing).
    pub model_calibrated: bool,
    /// The score threshold the policy means for the active model.
    pub score_threshold: Option<f64>,
}

impl From<SitePolicy> for PolicyView {
    fn from(p: SitePolicy) -> Self {
        Self {
            reject_above_percentile: p.reject_above_percentile,
            model_has_uncertainty: p.model_has_uncertainty,
            model_calibrated: p.model_calibrated,
            score_threshold: p.score_threshold,
        }
    }
}

/// A served site's uncertainty policy, and whether the active model can apply it.
#[utoipa::path(get, path = "/v1/sites/{site}/policy", tag = "sites",
    params(("site" = String, Path, description = "Site id")),
    responses((status = 200, body = PolicyView),
        (status = 404, body = Problem, content_type = "application/problem+json")))]
pub async fn get_policy(
    State(state): State<AdminState>,
    Path(site): Path<String>,
) -> Result<Json<PolicyView>, ApiError> {
    Ok(Json(state.models.policy(&site)?.into()))
}

/// Set a served site's `reject_above_percentile` (in effect for batches that
/// start afterwards; not persisted: the serve config's value applies again
/// after a restart).
#[utoipa::path(put, path = "/v1/sites/{site}/policy", tag = "sites",
    params(("site" = String, Path, description = "Site id")),
    request_body = PolicyUpdate,
    responses((status = 200, body = PolicyView),
        (status = 400, body = Problem, content_type = "application/problem+json"),
        (status = 401, body = Problem, content_type = "application/problem+json"),
        (status = 404, body = Problem, content_type = "application/problem+json")),
    security(("bearer" = [])))]
pub async fn put_policy(
    State(state): State<AdminState>,
    Path(site): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<PolicyView>, ApiError> {
    state.config.tokens.authorize(&headers)?;
    let update: PolicyUpdate = serde_json::from_slice(&body)
        .map_err(|e| ApiError::BadRequest(format!("invalid policy JSON: {e}")))?;
    Ok(Json(
        state
            .models
            .set_policy(&site, update.reject_above_percentile)?
            .into(),
    ))
}
