use super::*;
use crate::model::preprocess::{InputSpec, PreparedSample, PreprocessConfig};
use crate::registry::Registry;
use crate::sensor::Pose2;
use crate::serve::backend::{BackendError, LoadedModel};
use crate::serve::backend::{ModelSummary, PoseBackend};
use crate::serve::config::Limits;
use sha2::Digest;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Answers `x = first byte of the file` for every sample.
struct ByteBackend(InputSpec, f64);

impl PoseBackend for ByteBackend {
    fn inputs(&self) -> &InputSpec {
        &self.0
    }
    fn infer(&self, b: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError> {
        Ok(vec![Pose2::new(self.1, 0.0, 0.0); b.len()])
    }
}

/// Loads any file starting with `M`; the second byte names the trained-for
/// site (`-`: none). Counts loads.
#[derive(Default)]
struct TestLoader {
    loads: AtomicUsize,
}

impl ModelLoader for TestLoader {
    fn load(&self, bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        self.loads.fetch_add(1, Ordering::SeqCst);
        if bytes.first() != Some(&b'M') {
            return Err(BackendError::Invalid("not a test model".into()));
        }
        let site_id = match bytes.get(1) {
            Some(b'-') | None => None,
            Some(&c) => Some((c as char).to_string()),
        };
        Ok(LoadedModel {
            backend: Arc::new(ByteBackend(
                InputSpec::both(PreprocessConfig::default()),
                bytes.len() as f64,
            )),
            summary: ModelSummary {
                config: serde_json::json!({"len": bytes.len()}),
                training: None,
                site_id,
            },
        })
    }
}

fn manager(dir: &std::path::Path) -> (ModelManager, Arc<TestLoader>) {
    let reg = Registry::open(dir).unwrap();
    let service = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
    let loader = Arc::new(TestLoader::default());
    let m = ModelManager::new(
        reg,
        service,
        loader.clone(),
        Box::new(|_: &str| BatchConfig::default()),
    );
    (m, loader)
}

fn serving(m: &ModelManager, site: &str) -> Option<ModelVersion> {
    m.loaded_version(site)
}

/// A received upload of `bytes`.
fn file(bytes: &[u8]) -> ReceivedModel {
    ReceivedModel::from_bytes(bytes.to_vec())
}

/// Store and activate, refusing a model trained for another site.
const ACTIVATE: UploadOptions = UploadOptions {
    activate: true,
    force: false,
};

#[test]
fn upload_parses_once_stores_and_activates() {
    let dir = tempfile::tempdir().unwrap();
    let (m, loader) = manager(dir.path());
    let opts = ACTIVATE;
    let up = m.upload("cafe", file(b"M-one"), "ops", opts).unwrap();
    assert_eq!(up.meta.version, 1);
    assert_eq!(up.active_version, Some(1));
    assert_eq!(up.meta.config["len"], 5);
    assert_eq!(loader.loads.load(Ordering::SeqCst), 1, "parsed once");
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
    // Stored only: the service keeps serving version 1.
    let up = m
        .upload("cafe", file(b"M-two!"), "ops", UploadOptions::default())
        .unwrap();
    assert_eq!((up.meta.version, up.active_version), (2, Some(1)));
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
    let a = m.activate("cafe", 2).unwrap();
    assert_eq!((a.active_version, a.previous_version), (2, Some(1)));
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(2)));
    assert!(m.readiness().not_ready.is_empty());
    // The active one cannot be deleted; the other can.
    assert!(matches!(
        m.delete("cafe", 2),
        Err(ModelsError::VersionActive { .. })
    ));
    m.delete("cafe", 1).unwrap();
    assert_eq!(m.sites()[0].versions, 1);
}

/// A site whose versions are all inactive answers the same before and
/// after a restart: served without a model (NO_ACTIVE_MODEL), not
/// unknown.
#[test]
fn a_site_with_only_inactive_versions_is_served_without_a_model_before_and_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let (m, _) = manager(dir.path());
    let up = m
        .upload("cafe", file(b"M-one"), "ops", UploadOptions::default())
        .unwrap();
    assert_eq!(up.active_version, None);
    let served = |m: &ModelManager| m.service.site("cafe").map(|s| s.active_model().is_none());
    assert_eq!(served(&m), Some(true), "served, without a model");
    drop(m);
    let (m, _) = manager(dir.path());
    assert!(m.load_active().is_empty());
    assert_eq!(served(&m), Some(true), "the same after a restart");
}

#[test]
fn bad_uploads_store_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (m, _) = manager(dir.path());
    let o = UploadOptions::default();
    assert!(matches!(
        m.upload("cafe", file(b""), "ops", o),
        Err(ModelsError::EmptyUpload)
    ));
    assert!(matches!(
        m.upload("cafe", file(b"junk"), "ops", o),
        Err(ModelsError::InvalidModel(_))
    ));
    assert!(matches!(
        m.upload("a/b", file(b"M-"), "ops", o),
        Err(ModelsError::InvalidSiteId(_))
    ));
    // Trained for site "x": refused unless forced.
    assert!(matches!(
        m.upload("cafe", file(b"Mx"), "ops", o),
        Err(ModelsError::WrongSite { .. })
    ));
    assert!(m.sites().is_empty());
    let forced = UploadOptions { force: true, ..o };
    assert_eq!(
        m.upload("cafe", file(b"Mx"), "ops", forced)
            .unwrap()
            .meta
            .version,
        1
    );
}

#[test]
fn a_version_that_fails_to_load_leaves_the_previous_one_serving() {
    let dir = tempfile::tempdir().unwrap();
    let (m, _) = manager(dir.path());
    let act = ACTIVATE;
    m.upload("cafe", file(b"M-good"), "ops", act).unwrap();
    // Store a version the loader rejects, behind the manager's back.
    m.registry
        .lock()
        .put("cafe", b"broken", "ops", serde_json::json!({}), None)
        .unwrap();
    let e = m.activate("cafe", 2).unwrap_err();
    assert!(matches!(e, ModelsError::Load { .. }), "{e}");
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
    assert_eq!(m.active_version("cafe"), Some(1));
}

#[test]
fn a_failed_record_rolls_the_slot_back() {
    let dir = tempfile::tempdir().unwrap();
    let (m, _) = manager(dir.path());
    let act = ACTIVATE;
    m.upload("cafe", file(b"M-good"), "ops", act).unwrap();
    m.upload("cafe", file(b"M-next"), "ops", UploadOptions::default())
        .unwrap();
    // Make the registry's state write fail: its target is now a folder.
    let state = dir.path().join("cafe").join("site.json");
    assert!(state.is_file());
    std::fs::remove_file(&state).unwrap();
    std::fs::create_dir_all(state.join("blocker")).unwrap();
    let e = m.activate("cafe", 2).unwrap_err();
    assert!(matches!(e, ModelsError::Store(_)), "{e}");
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
}

#[test]
fn load_active_serves_every_stored_site_and_reports_failures() {
    let dir = tempfile::tempdir().unwrap();
    {
        let mut reg = Registry::open(dir.path()).unwrap();
        let a = reg
            .put("cafe", b"M-cafe", "t", serde_json::json!({}), None)
            .unwrap();
        reg.activate("cafe", a.version).unwrap();
        let b = reg
            .put("bar", b"broken", "t", serde_json::json!({}), None)
            .unwrap();
        reg.activate("bar", b.version).unwrap();
        reg.put("idle", b"M-idle", "t", serde_json::json!({}), None)
            .unwrap();
    }
    let (m, _) = manager(dir.path());
    let added = Arc::new(Mutex::new(Vec::new()));
    let a = added.clone();
    m.on_new_site(move |s| a.lock().push(s.to_string()));
    let failed = m.load_active();
    assert_eq!(failed.len(), 1);
    assert_eq!(failed[0].0, "bar");
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
    assert_eq!(serving(&m, "bar"), None);
    assert!(m.service().site("idle").is_some());
    assert_eq!(*added.lock(), vec!["bar", "cafe", "idle"]);
    assert_eq!(m.readiness().not_ready, vec!["bar"]);
    let v = m.serve_file("dock", b"M-file").unwrap();
    assert!(v.to_string().starts_with("file-"));
    assert_eq!(serving(&m, "dock"), Some(v));
    assert!(m
        .metrics()
        .contains("fusionloc_registry_versions{site=\"cafe\"} 1"));
}

#[test]
fn another_servers_activation_is_picked_up_by_invalidate_and_lazy_loads() {
    let dir = tempfile::tempdir().unwrap();
    let (m, loader) = manager(dir.path());
    let m = Arc::new(m);
    m.attach();
    m.upload("cafe", file(b"M-one"), "ops", ACTIVATE).unwrap();
    // Another server on the same store stores and activates version 2.
    {
        let mut other = Registry::open(dir.path()).unwrap();
        let v = other
            .put("cafe", b"M-two", "ops", serde_json::json!({}), None)
            .unwrap();
        assert_eq!(v.version, 2, "numbers stay unique across servers");
        other.activate("cafe", 2).unwrap();
        other
            .put("deli", b"M-deli", "ops", serde_json::json!({}), None)
            .unwrap();
    }
    assert_eq!(m.refresh_sites().unwrap(), vec!["deli".to_string()]);
    assert!(m.refresh_sites().unwrap().is_empty());
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
    assert_eq!(
        m.invalidate("cafe").unwrap(),
        Some(ModelVersion::Stored(2)),
        "hot-swapped to the store's active version"
    );
    assert_eq!(m.active_version("cafe"), Some(2));
    // Unloaded, a site stays unloaded on invalidate, and its next load
    // takes the active version; a second call finds it loaded.
    assert!(m.unload("cafe"));
    assert!(!m.unload("cafe"), "nothing left to unload");
    assert_eq!(m.invalidate("cafe").unwrap(), None);
    let loads = loader.loads.load(Ordering::SeqCst);
    let o = m.ensure_loaded("cafe").unwrap();
    assert_eq!(o.version, ModelVersion::Stored(2));
    assert!(o.cold_start.is_some());
    assert!(m.ensure_loaded("cafe").unwrap().cold_start.is_none());
    assert_eq!(loader.loads.load(Ordering::SeqCst), loads + 1);
    assert_eq!(m.loaded_sites(), vec!["cafe".to_string()]);
    assert!(m.readiness().not_ready.is_empty());
    // A site with no active version: a typed error, nothing loaded.
    m.registry
        .lock()
        .put("bare", b"M-b", "ops", serde_json::json!({}), None)
        .unwrap();
    assert!(matches!(
        m.ensure_loaded("bare"),
        Err(ModelsError::NoActiveVersion(_))
    ));
    assert!(matches!(
        m.ensure_loaded("nowhere"),
        Err(ModelsError::UnknownSite(_))
    ));
}

#[test]
fn a_budget_evicts_the_least_recently_used_idle_site() {
    let dir = tempfile::tempdir().unwrap();
    let (m, _) = manager(dir.path());
    m.set_load_policy(LoadPolicy {
        max_loaded_models: Some(2),
        ..Default::default()
    });
    for site in ["a", "b", "c"] {
        m.upload(site, file(b"M-model"), "ops", ACTIVATE).unwrap();
    }
    // Eager activations count too: "a" (used least recently) went.
    assert_eq!(m.loaded_sites(), vec!["b", "c"]);
    assert_eq!(serving(&m, "a"), None);
    let st = m.loaded_stats();
    assert_eq!(
        (st.loaded_models, st.peak_loaded_models, st.evictions),
        (2, 2, 1)
    );
    // A site with a request in flight is never evicted.
    let b = m.service().site("b").unwrap();
    let _in_flight = b.try_admit().unwrap();
    m.ensure_loaded("a").unwrap();
    assert_eq!(m.loaded_sites(), vec!["a", "b"]);
    assert!(m.metrics().contains("fusionloc_model_evictions_total 2"));
}

#[test]
fn a_memory_budget_counts_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (m, _) = manager(dir.path());
    // The test backend reports no parameter bytes: file sizes count.
    m.set_load_policy(LoadPolicy {
        memory_budget_bytes: Some(10),
        ..Default::default()
    });
    m.upload("a", file(b"M-aaaa"), "ops", ACTIVATE).unwrap(); // 6 bytes
    m.upload("b", file(b"M-bb"), "ops", ACTIVATE).unwrap(); // 4: 10 in all
    assert_eq!(m.loaded_sites(), vec!["a", "b"]);
    m.upload("c", file(b"M-c"), "ops", ACTIVATE).unwrap(); // 3: "a" goes
    assert_eq!(m.loaded_sites(), vec!["b", "c"]);
    assert_eq!(m.loaded_stats().loaded_bytes, 7);
    assert!(m.loaded_stats().peak_loaded_bytes <= 10);
    // Larger than the whole budget: refused at once, nothing evicted.
    let e = m
        .upload("d", file(b"M-ddddddddddd"), "ops", ACTIVATE)
        .unwrap_err();
    assert!(matches!(e, ModelsError::BudgetFull { .. }), "{e}");
    assert_eq!(m.loaded_sites(), vec!["b", "c"]);
}

#[test]
fn two_managers_sharing_a_registry_see_each_others_changes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = manager(dir.path());
    let (b, b_loads) = manager(dir.path());
    let told = Arc::new(Mutex::new(Vec::new()));
    let t = told.clone();
    a.share_registry(move |c| t.lock().push(c.clone()));
    b.share_registry(|_| {});
    b.set_placement("owner-of-cafe", |site| vec![format!("owner-of-{site}")]);
    a.upload("cafe", file(b"M-one"), "ops", ACTIVATE).unwrap();
    assert_eq!(
        *told.lock(),
        vec![SiteChange {
            site: "cafe".into(),
            kind: SiteChangeKind::Activated,
            version: 1
        }]
    );
    // b learns of the site from the folder and loads it on demand.
    let sites = b.sites();
    assert_eq!(sites.len(), 1);
    assert_eq!(sites[0].served_by, Some(vec!["owner-of-cafe".to_string()]));
    assert_eq!(
        b.serve_active("cafe").unwrap(),
        Some(ModelVersion::Stored(1))
    );
    assert_eq!(serving(&b, "cafe"), Some(ModelVersion::Stored(1)));
    let loads = b_loads.loads.load(Ordering::SeqCst);
    assert_eq!(
        b.serve_active("cafe").unwrap(),
        Some(ModelVersion::Stored(1))
    );
    assert_eq!(b_loads.loads.load(Ordering::SeqCst), loads, "no reload");
    // An activation through a, then b hot-swaps on serve_active.
    a.upload("cafe", file(b"M-two!"), "ops", UploadOptions::default())
        .unwrap();
    a.activate("cafe", 2).unwrap();
    assert_eq!(
        b.serve_active("cafe").unwrap(),
        Some(ModelVersion::Stored(2))
    );
    assert_eq!(serving(&b, "cafe"), Some(ModelVersion::Stored(2)));
    // b's version numbers follow a's (it re-reads before storing).
    let up = b
        .upload("cafe", file(b"M-three"), "ops", UploadOptions::default())
        .unwrap();
    assert_eq!(up.meta.version, 3);
    assert!(b.unload("cafe"));
    assert!(!b.unload("cafe"));
    assert_eq!(serving(&b, "cafe"), None);
    assert_eq!(b.readiness().not_ready, vec!["cafe"], "b owns cafe");
    a.upload("deli", file(b"M-deli"), "ops", ACTIVATE).unwrap();
    b.reread("deli").unwrap();
    assert!(
        !b.readiness().not_ready.contains(&"deli".to_string()),
        "not b's site"
    );
    let kinds: Vec<_> = told.lock().iter().map(|c| (c.kind, c.version)).collect();
    assert_eq!(
        kinds,
        vec![
            (SiteChangeKind::Activated, 1),
            (SiteChangeKind::Stored, 2),
            (SiteChangeKind::Activated, 2),
            (SiteChangeKind::Activated, 1)
        ]
    );
}

/// Loads any file (a backend answering its size).
struct AcceptAll;

impl ModelLoader for AcceptAll {
    fn load(&self, bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        Ok(LoadedModel {
            backend: Arc::new(ByteBackend(
                InputSpec::both(PreprocessConfig::default()),
                bytes.len() as f64,
            )),
            summary: ModelSummary {
                config: serde_json::json!({}),
                training: None,
                site_id: None,
            },
        })
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_through_the_admin_api_reads_its_file_once_and_hashes_it_once() {
    use crate::serve::admin::{router, AdminConfig, AdminState, Tokens};
    use axum::body::Body;
    use axum::http::{Request, StatusCode};
    use tower::ServiceExt;

    let dir = tempfile::tempdir().unwrap();
    let service = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
    let m = Arc::new(ModelManager::new(
        Registry::open(dir.path()).unwrap(),
        service,
        Arc::new(AcceptAll),
        Box::new(|_: &str| BatchConfig::default()),
    ));
    let config = AdminConfig {
        tokens: Tokens::new(&[crate::serve::config::Token {
            name: "ops".into(),
            token: "s3cret".into(),
        }])
        .unwrap(),
        ..Default::default()
    };
    let app = router(AdminState::new(m.clone(), config));
    // A size no other test's file has: the pass counts are by length.
    let len = 777_777;
    let mut body = b"\x02\0\0\0\0\0\0\0{}".to_vec();
    body.resize(len, 7);
    let req = Request::post("/v1/sites/cafe/models?activate=true")
        .header("content-type", "application/octet-stream")
        .header("authorization", "Bearer s3cret")
        .body(Body::from(body.clone()))
        .unwrap();
    let r = app.oneshot(req).await.unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    use crate::passes::count;
    assert_eq!(count("hash", len), 1, "hashed while received, not again");
    assert_eq!(count("read", len), 1, "read once from the received file");
    // What was stored is the file, under the hash computed on the way in.
    let meta = m.version("cafe", 1).unwrap();
    assert_eq!(meta.size, len as u64);
    assert_eq!(meta.sha256, hex::encode(sha2::Sha256::digest(&body)));
    assert_eq!(serving(&m, "cafe"), Some(ModelVersion::Stored(1)));
}
