//! Lazy loading with a model budget: a server that keeps at most 3 of 10
//! sites' models in memory serves every site under rotating load, loading
//! each on demand (one load per site however many requests wait for it),
//! evicting the least recently used idle site, and reporting cold starts
//! in the reply timings and in `/metrics`.

mod serve_common;

use candle_core::Device;
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Variant};
use fusionloc::proto::{self, Status};
use fusionloc::registry::Registry;
use fusionloc::sensor::ImageFormat;
use fusionloc::serve::{
    wire, App, BackendError, BatchConfig, Limits, LoadMode, LoadPolicy, LoadedModel, ModelLoader,
    ModelManager, ModelSummary, PoseBackend, PredictorLoader, ServeConfig, ServerState, Service,
};
use prost::Message;
use serve_common::*;
use std::sync::Arc;
use std::time::Duration;

const T: Duration = Duration::from_secs(60);
const SITES: usize = 10;
const BUDGET: usize = 3;

fn tiny_model(seed: u64) -> Vec<u8> {
    let cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let (vm, _, _) = build_model(&cfg, seed, &Device::Cpu).unwrap();
    model_to_bytes(&vm, &cfg).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_budget_of_three_models_serves_ten_sites() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        let sites: Vec<String> = (0..SITES).map(|i| format!("site{i:02}")).collect();
        for (i, site) in sites.iter().enumerate() {
            let meta = reg
                .put(
                    site,
                    &tiny_model(i as u64),
                    "test",
                    serde_json::json!({}),
                    None,
                )
                .unwrap();
            reg.activate(site, meta.version).unwrap();
        }
        drop(reg);
        // Started as `fusionloc serve --registry DIR` starts it, with lazy
        // loading and a budget of three models (no admin API).
        let endpoint = free_endpoint();
        let cfg = ServeConfig {
            loading: LoadPolicy {
                mode: LoadMode::Lazy,
                max_loaded_models: Some(BUDGET),
                ..Default::default()
            },
            ..registry_server_config(dir.path(), &endpoint)
        };
        let app = App::start(&cfg, Arc::new(PredictorLoader::cpu()), &[])
            .await
            .unwrap();
        let (service, manager) = (app.service().clone(), app.manager().clone());
        assert_eq!(service.site_names().len(), SITES, "every site is served");
        assert_eq!(
            manager.loaded_stats().loaded_models,
            0,
            "lazy: nothing loaded"
        );
        assert!(
            manager.readiness().not_ready.is_empty(),
            "unloaded sites are ready"
        );

        let mut robots = Vec::new();
        for site in &sites {
            robots.push(Arc::new(robot(&endpoint, site, "r0").await));
        }
        let image = png(48, 40, 3);
        let s = scan(3);

        // Four robots' requests at once on a cold site: one load.
        let first = futures_util::future::join_all((0..4).map(|_| {
            let c = robots[0].clone();
            let (image, s) = (image.clone(), s.clone());
            async move { c.relocalize(&image, ImageFormat::Png, &s, T).await.unwrap() }
        }))
        .await;
        assert_eq!(manager.loaded_stats().cold_starts, 1, "one load per site");
        assert!(
            first.iter().any(|r| r.timings.cold_start > Duration::ZERO),
            "the cold start is reported in the reply timings"
        );

        // Rotating load: three sites at a time, round after round.
        let mut cold_seen = 0;
        for round in 0..3 {
            for chunk in (0..SITES).collect::<Vec<_>>().chunks(BUDGET) {
                let replies = futures_util::future::join_all(chunk.iter().map(|&i| {
                    let c = robots[i].clone();
                    let (image, s) = (image.clone(), s.clone());
                    async move { c.relocalize(&image, ImageFormat::Png, &s, T).await }
                }))
                .await;
                for (r, &i) in replies.into_iter().zip(chunk) {
                    let r = r.unwrap_or_else(|e| panic!("round {round} site {i}: {e}"));
                    assert_eq!(r.model_version, "1");
                    if r.timings.cold_start > Duration::ZERO {
                        cold_seen += 1;
                    }
                }
                let now = manager.loaded_stats();
                assert!(now.loaded_models <= BUDGET, "{now:?}");
            }
        }
        let stats = manager.loaded_stats();
        assert!(stats.peak_loaded_models <= BUDGET, "{stats:?}");
        assert_eq!(stats.loaded_models, BUDGET, "{stats:?}");
        // Every site was loaded at least once, most of them again after
        // being evicted (a site stays only while it is among the 3 used last).
        assert!(stats.cold_starts >= SITES as u64, "{stats:?}");
        assert!(
            stats.evictions >= stats.cold_starts - BUDGET as u64,
            "{stats:?}"
        );
        assert!(
            cold_seen as u64 >= stats.cold_starts - 1,
            "{cold_seen} {stats:?}"
        );
        let metrics = manager.metrics();
        assert!(
            metrics.contains(&format!("fusionloc_loaded_models {BUDGET}")),
            "{metrics}"
        );
        assert!(
            metrics.contains(&format!(
                "fusionloc_cold_start_seconds_count {}",
                stats.cold_starts
            )),
            "{metrics}"
        );
        eprintln!(
            "cold starts: {} in {:?} (mean {:?}), evictions {}",
            stats.cold_starts,
            stats.cold_start_total,
            stats.cold_start_total / stats.cold_starts as u32,
            stats.evictions
        );

        // An idle site can be unloaded; its next request loads it again.
        let loaded = manager.loaded_sites();
        assert!(manager.unload(&loaded[0]));
        assert_eq!(manager.loaded_stats().loaded_models, BUDGET - 1);
        for c in robots {
            if let Ok(c) = Arc::try_unwrap(c) {
                c.close().await.unwrap();
            }
        }
        app.shutdown(Duration::from_secs(10)).await;
    })
    .await;
}

/// Loads every file as a test backend, each load waiting for a go from the
/// test (a slow model store or a big model).
struct GatedLoader {
    go: parking_lot::Mutex<std::sync::mpsc::Receiver<()>>,
    loads: std::sync::atomic::AtomicUsize,
}

impl ModelLoader for GatedLoader {
    fn load(&self, _bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        self.loads.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let _ = self.go.lock().recv_timeout(Duration::from_secs(60));
        let backend: Arc<dyn PoseBackend> = TestBackend::new(1.0);
        Ok(LoadedModel {
            backend,
            summary: ModelSummary {
                config: serde_json::json!({}),
                training: None,
                site_id: None,
            },
        })
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_wait_for_a_load_within_their_deadline() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        let v = reg
            .put("cafe", b"any model", "test", serde_json::json!({}), None)
            .unwrap();
        reg.activate("cafe", v.version).unwrap();
        let (go, rx) = std::sync::mpsc::channel();
        let loader = Arc::new(GatedLoader {
            go: parking_lot::Mutex::new(rx),
            loads: Default::default(),
        });
        let service = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
        let manager = Arc::new(ModelManager::new(
            reg,
            service.clone(),
            loader.clone(),
            Box::new(|_: &str| BatchConfig::default()),
        ));
        manager.set_load_policy(LoadPolicy {
            mode: LoadMode::Lazy,
            ..Default::default()
        });
        manager.attach();
        manager.load_active();
        let ask = |deadline_ms: u32| {
            let service = service.clone();
            async move {
                let mut req = request(png(40, 40, 1), proto::ImageFormat::Png, &scan(1));
                req.deadline_ms = Some(deadline_ms);
                let bytes = req.encode_to_vec();
                let reply = service
                    .relocalize(wire::ProtoRequest(&bytes), "cafe", "r1")
                    .await;
                wire::response(&reply.answer, "cafe", "r1")
            }
        };
        // The load is held: a request with a short deadline gives up.
        let short = ask(150).await;
        assert_eq!(short.status(), Status::DeadlineExceeded, "{short:?}");
        assert!(short.message.contains("loading"), "{}", short.message);
        assert!(short.timings.unwrap().cold_start_us >= 100_000);
        // Two more wait for the same load; then it goes through.
        let waiting = tokio::spawn(futures_util::future::join(ask(30_000), ask(30_000)));
        tokio::time::sleep(Duration::from_millis(100)).await;
        go.send(()).unwrap();
        let (a, b) = waiting.await.unwrap();
        for r in [&a, &b] {
            assert_eq!(r.status(), Status::Ok, "{r:?}");
            assert!(r.timings.as_ref().unwrap().cold_start_us > 0);
        }
        assert_eq!(
            loader.loads.load(std::sync::atomic::Ordering::SeqCst),
            1,
            "one load for all three requests"
        );
        // Loaded now: no wait.
        let warm = ask(30_000).await;
        assert_eq!(warm.status(), Status::Ok);
        assert_eq!(warm.timings.unwrap().cold_start_us, 0);
    })
    .await;
}
