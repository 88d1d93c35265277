//! The admin handlers in process, against a fake [`Models`]: HTTP parsing,
//! auth, status codes and problem documents, with no registry or model code.

use super::*;
use crate::serve::backend::{BackendError, ModelVersion};
use crate::serve::models::{
    Activation, ModelsError, Readiness, ReceivedModel, ServerState, SiteModels, SitePolicy,
    UploadOptions, Uploaded, VersionInfo,
};
use crate::serve::stats::SiteStats as LiveStats;
use axum::body::Body;
use axum::http::{Request, StatusCode};
use parking_lot::Mutex;
use tower::ServiceExt;

/// Stores uploads in memory; bytes `bad` are an invalid model. Records the
/// calls it got.
#[derive(Default)]
struct FakeModels {
    versions: Mutex<Vec<VersionInfo>>,
    active: Mutex<Option<u64>>,
    calls: Mutex<Vec<String>>,
    policy: Mutex<Option<f64>>,
}

impl Models for FakeModels {
    fn sites(&self) -> Vec<SiteModels> {
        let n = self.versions.lock().len();
        if n == 0 {
            return vec![];
        }
        let active = *self.active.lock();
        let stored = self
            .versions
            .lock()
            .iter()
            .map(|m| crate::serve::models::StoredVersion {
                version: m.version,
                state: if Some(m.version) == active {
                    crate::serve::models::VersionState::Active
                } else {
                    crate::serve::models::VersionState::Inactive
                },
                recorded_active: Some(m.version) == active,
                reason: None,
            })
            .collect();
        vec![SiteModels {
            site: "cafe".into(),
            versions: n,
            stored,
            active_version: active,
            loaded_version: active.map(ModelVersion::Stored),
            served_by: None,
        }]
    }

    fn versions(&self, site: &str) -> Result<Vec<VersionInfo>, ModelsError> {
        if site != "cafe" {
            return Err(ModelsError::UnknownSite(site.into()));
        }
        Ok(self.versions.lock().clone())
    }

    fn version(&self, site: &str, version: u64) -> Result<VersionInfo, ModelsError> {
        self.versions(site)?
            .into_iter()
            .find(|m| m.version == version)
            .ok_or_else(|| ModelsError::UnknownVersion {
                site: site.into(),
                version,
            })
    }

    fn active_version(&self, _site: &str) -> Option<u64> {
        *self.active.lock()
    }

    fn upload(
        &self,
        site: &str,
        model: ReceivedModel,
        uploaded_by: &str,
        options: UploadOptions,
    ) -> Result<Uploaded, ModelsError> {
        let bytes = model.bytes().as_ref();
        let bytes = bytes.strip_prefix(ST_PREFIX).unwrap_or(bytes);
        self.calls
            .lock()
            .push(format!("upload {site} {} by {uploaded_by}", bytes.len()));
        if bytes == b"bad" {
            return Err(ModelsError::InvalidModel(BackendError::Invalid(
                "not a model".into(),
            )));
        }
        let mut v = self.versions.lock();
        let meta = VersionInfo {
            site: site.into(),
            version: v.len() as u64 + 1,
            sha256: String::new(),
            size: bytes.len() as u64,
            uploaded_at: 0,
            uploaded_by: uploaded_by.into(),
            config: serde_json::json!({}),
            training: None,
        };
        v.push(meta.clone());
        if options.activate {
            *self.active.lock() = Some(meta.version);
        }
        Ok(Uploaded {
            meta,
            active_version: *self.active.lock(),
            repeated: false,
        })
    }

    fn activate(&self, site: &str, version: u64) -> Result<Activation, ModelsError> {
        self.version(site, version)?;
        let previous_version = self.active.lock().replace(version);
        Ok(Activation {
            site: site.into(),
            active_version: version,
            previous_version,
        })
    }

    fn delete(&self, site: &str, version: u64) -> Result<(), ModelsError> {
        if *self.active.lock() == Some(version) {
            return Err(ModelsError::VersionActive {
                site: site.into(),
                version,
            });
        }
        self.version(site, version)?;
        self.versions.lock().retain(|m| m.version != version);
        Ok(())
    }

    fn site_stats(&self, site: &str) -> Result<SiteStatsSnapshot, ModelsError> {
        if site != "cafe" {
            return Err(ModelsError::UnknownSite(site.into()));
        }
        let live = LiveStats::default();
        live.record_reply(
            crate::serve::ReplyStatus::Overloaded,
            std::time::Duration::ZERO,
        );
        Ok(live.snapshot(site, self.active.lock().map(ModelVersion::Stored), 0))
    }

    fn policy(&self, site: &str) -> Result<SitePolicy, ModelsError> {
        if site != "cafe" {
            return Err(ModelsError::UnknownSite(site.into()));
        }
        let p = *self.policy.lock();
        Ok(SitePolicy {
            reject_above_percentile: p,
            model_has_uncertainty: true,
            model_calibrated: true,
            score_threshold: p.map(|p| p / 100.0),
        })
    }

    fn set_policy(&self, site: &str, p: Option<f64>) -> Result<SitePolicy, ModelsError> {
        if site != "cafe" {
            return Err(ModelsError::UnknownSite(site.into()));
        }
        crate::serve::config::validate_reject_above_percentile(p)?;
        *self.policy.lock() = p;
        self.calls.lock().push(format!("policy {site} {p:?}"));
        self.policy(site)
    }
}

impl ServerState for FakeModels {
    fn readiness(&self) -> Readiness {
        Readiness::default()
    }

    fn incoming_dir(&self) -> std::path::PathBuf {
        std::env::temp_dir().join("fusionloc-admin-tests")
    }

    fn metrics(&self) -> String {
        "fake_metric 1\n# EOF\n".into()
    }
}

fn app(models: Arc<FakeModels>) -> Router {
    let config = AdminConfig {
        max_upload_bytes: 64,
        tokens: Tokens::new(&[crate::serve::config::Token {
            name: "ops".into(),
            token: "s3cret".into(),
        }])
        .unwrap(),
        ..Default::default()
    };
    router(AdminState::new(models, config))
}

async fn call(app: &Router, req: Request<Body>) -> (StatusCode, serde_json::Value) {
    let r = app.clone().oneshot(req).await.unwrap();
    let status = r.status();
    let body = axum::body::to_bytes(r.into_body(), 1 << 20).await.unwrap();
    let json = serde_json::from_slice(&body)
        .unwrap_or_else(|_| serde_json::Value::String(String::from_utf8_lossy(&body).into()));
    (status, json)
}

/// What the fake models' bodies start with: the smallest safetensors header
/// (`{}`), which the handler checks before anything else is read.
const ST_PREFIX: &[u8] = b"\x02\0\0\0\0\0\0\0{}";

/// A POST of `body` behind [`ST_PREFIX`] (an empty body stays empty).
fn post(uri: &str, body: &'static [u8], token: Option<&str>) -> Request<Body> {
    let body = if body.is_empty() {
        Vec::new()
    } else {
        [ST_PREFIX, body].concat()
    };
    post_raw(uri, body, token)
}

fn post_raw(uri: &str, body: Vec<u8>, token: Option<&str>) -> Request<Body> {
    let mut b = Request::post(uri).header("content-type", "application/octet-stream");
    if let Some(t) = token {
        b = b.header("authorization", format!("Bearer {t}"));
    }
    b.body(Body::from(body)).unwrap()
}

fn get(uri: &str) -> Request<Body> {
    Request::get(uri).body(Body::empty()).unwrap()
}

#[tokio::test]
async fn upload_list_activate_delete_through_the_handlers() {
    let models = Arc::new(FakeModels::default());
    let app = app(models.clone());

    let (st, p) = call(&app, post("/v1/sites/cafe/models", b"model", None)).await;
    assert_eq!(st, StatusCode::UNAUTHORIZED);
    assert_eq!(p["status"], 401);
    assert!(models.calls.lock().is_empty(), "refused before the manager");

    let (st, v) = call(
        &app,
        post(
            "/v1/sites/cafe/models?activate=true",
            b"model",
            Some("s3cret"),
        ),
    )
    .await;
    assert_eq!(st, StatusCode::CREATED, "{v}");
    assert_eq!(
        (v["version"].as_u64(), v["active"].as_bool()),
        (Some(1), Some(true))
    );
    assert_eq!(v["uploaded_by"], "ops");
    assert_eq!(models.calls.lock()[0], "upload cafe 5 by ops");

    let (st, v) = call(&app, post("/v1/sites/cafe/models", b"two", Some("s3cret"))).await;
    assert_eq!(st, StatusCode::CREATED);
    assert_eq!(v["active"], false);

    let (_, sites) = call(&app, get("/v1/sites")).await;
    assert_eq!(sites[0]["versions"], 2);
    assert_eq!(sites[0]["loaded_version"], 1);
    let (_, list) = call(&app, get("/v1/sites/cafe/models")).await;
    assert_eq!(list.as_array().unwrap().len(), 2);

    let (st, a) = call(
        &app,
        post("/v1/sites/cafe/models/2/activate", b"", Some("s3cret")),
    )
    .await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(
        (a["active_version"].as_u64(), a["previous_version"].as_u64()),
        (Some(2), Some(1))
    );

    let del = |v: u64| {
        Request::delete(format!("/v1/sites/cafe/models/{v}"))
            .header("authorization", "Bearer s3cret")
            .body(Body::empty())
            .unwrap()
    };
    let (st, p) = call(&app, del(2)).await;
    assert_eq!(st, StatusCode::CONFLICT);
    assert_eq!(p["type"], "urn:fusionloc:problem:conflict");
    let (st, _) = call(&app, del(1)).await;
    assert_eq!(st, StatusCode::NO_CONTENT);
    let (st, _) = call(&app, get("/v1/sites/cafe/models/1")).await;
    assert_eq!(st, StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn bad_requests_get_problem_documents() {
    let models = Arc::new(FakeModels::default());
    let app = app(models.clone());
    let (st, p) = call(&app, post("/v1/sites/cafe/models", b"bad", Some("s3cret"))).await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(p["detail"], "not a model");
    // Bytes that do not start as a safetensors file never reach the models.
    let calls = models.calls.lock().len();
    let (st, p) = call(
        &app,
        post_raw(
            "/v1/sites/cafe/models",
            b"random bytes".to_vec(),
            Some("s3cret"),
        ),
    )
    .await;
    assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        p["detail"]
            .as_str()
            .is_some_and(|d| d.starts_with("not a safetensors file")),
        "{p}"
    );
    assert_eq!(models.calls.lock().len(), calls);
    let (st, _) = call(
        &app,
        post("/v1/sites/ca%2Ffe/models", b"model", Some("s3cret")),
    )
    .await;
    assert_eq!(st, StatusCode::BAD_REQUEST);
    let big: &'static [u8] = &[b'M'; 100];
    let (st, p) = call(&app, post("/v1/sites/cafe/models", big, Some("s3cret"))).await;
    assert_eq!(st, StatusCode::PAYLOAD_TOO_LARGE, "{p}");
    let (st, _) = call(&app, get("/v1/sites/nowhere/stats")).await;
    assert_eq!(st, StatusCode::NOT_FOUND);
    assert_eq!(
        models.calls.lock().len(),
        1,
        "only the valid-looking upload reached it"
    );
}

#[tokio::test]
async fn stats_readiness_and_metrics_come_from_the_manager() {
    let models = Arc::new(FakeModels::default());
    let app = app(models);
    let (st, s) = call(&app, get("/v1/sites/cafe/stats")).await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(s["errors"]["OVERLOADED"], 1);
    assert_eq!(s["latency_ms"][0]["count"], 1);
    let (st, r) = call(&app, get("/readyz")).await;
    assert_eq!((st, r["ready"].as_bool()), (StatusCode::OK, Some(true)));
    let r = app.clone().oneshot(get("/metrics")).await.unwrap();
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("application/openmetrics-text"));
    let body = axum::body::to_bytes(r.into_body(), 1 << 20).await.unwrap();
    assert_eq!(&body[..], b"fake_metric 1\n# EOF\n");
}

#[tokio::test]
async fn policy_get_and_put_through_the_handlers() {
    let models = Arc::new(FakeModels::default());
    let app = app(models.clone());
    let put = |uri: &str, body: &'static str, token: Option<&str>| {
        let mut b = Request::put(uri).header("content-type", "application/json");
        if let Some(t) = token {
            b = b.header("authorization", format!("Bearer {t}"));
        }
        b.body(Body::from(body)).unwrap()
    };
    let (st, v) = call(&app, get("/v1/sites/cafe/policy")).await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(v["reject_above_percentile"], serde_json::Value::Null);
    let body = r#"{"reject_above_percentile": 80}"#;
    let (st, _) = call(&app, put("/v1/sites/cafe/policy", body, None)).await;
    assert_eq!(st, StatusCode::UNAUTHORIZED);
    let (st, v) = call(&app, put("/v1/sites/cafe/policy", body, Some("s3cret"))).await;
    assert_eq!(st, StatusCode::OK, "{v}");
    assert_eq!(v["reject_above_percentile"], 80.0);
    assert_eq!(v["score_threshold"], 0.8);
    assert_eq!(*models.policy.lock(), Some(80.0));
    let (st, p) = call(
        &app,
        put(
            "/v1/sites/cafe/policy",
            r#"{"reject_above_percentile": 101}"#,
            Some("s3cret"),
        ),
    )
    .await;
    assert_eq!(st, StatusCode::BAD_REQUEST, "{p}");
    let (st, _) = call(
        &app,
        put("/v1/sites/cafe/policy", r#"{"oops": 1}"#, Some("s3cret")),
    )
    .await;
    assert_eq!(st, StatusCode::BAD_REQUEST);
    let (st, _) = call(&app, put("/v1/sites/nowhere/policy", body, Some("s3cret"))).await;
    assert_eq!(st, StatusCode::NOT_FOUND);
    let (st, v) = call(
        &app,
        put(
            "/v1/sites/cafe/policy",
            r#"{"reject_above_percentile": null}"#,
            Some("s3cret"),
        ),
    )
    .await;
    assert_eq!(st, StatusCode::OK);
    assert_eq!(v["reject_above_percentile"], serde_json::Value::Null);
}
