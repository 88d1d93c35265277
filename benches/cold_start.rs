//! Cold start: loading a site's model on demand, as a lazily loading server
//! does on a site's first request (`ModelManager::ensure_loaded` after
//! `unload`): read the file from a local registry, verify its sha256, parse
//! and validate it (every tensor, a test forward pass) and install it. Three
//! sizes: tiny (the tests' model), small (the README's CPU training
//! setting) and default (the paper's ResNet-34 FusionLoc, 22.5 M
//! parameters). Run: `cargo bench --bench cold_start` (results in
//! docs/PERFORMANCE.md).

use candle_core::Device;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Variant};
use fusionloc::registry::Registry;
use fusionloc::serve::{
    BatchConfig, Limits, LoadMode, LoadPolicy, ModelManager, PredictorLoader, Service,
};
use std::sync::Arc;
use std::time::Duration;

fn sizes() -> Vec<(&'static str, ModelConfig)> {
    let tiny = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let mut small = ModelConfig::tiny(Variant::FusionLoc, 64, 128);
    small.d_img = 128;
    small.d_scan = 128;
    let default = ModelConfig::new(Variant::FusionLoc);
    vec![("tiny", tiny), ("small", small), ("default", default)]
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("cold_start");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(
            std::env::var("FUSIONLOC_BENCH_SECS")
                .ok()
                .and_then(|s| s.parse().ok())
                .unwrap_or(10),
        ));
    for (name, cfg) in sizes() {
        let (vm, _, _) = build_model(&cfg, 0, &Device::Cpu).expect("model");
        let bytes = model_to_bytes(&vm, &cfg).expect("bytes");
        let dir = tempfile::tempdir().expect("tempdir");
        let mut reg = Registry::open(dir.path()).expect("registry");
        let v = reg
            .put("cafe", &bytes, "bench", serde_json::json!({}), None)
            .expect("put")
            .version;
        reg.activate("cafe", v).expect("activate");
        let service = Service::new(BatchConfig::default(), Limits::default(), 1).expect("service");
        let manager = Arc::new(ModelManager::new(
            reg,
            service,
            Arc::new(PredictorLoader::cpu()),
            Box::new(|_: &str| BatchConfig::default()),
        ));
        manager.set_load_policy(LoadPolicy {
            mode: LoadMode::Lazy,
            ..Default::default()
        });
        manager.load_active();
        manager.ensure_loaded("cafe").expect("load");
        let params = manager.loaded_stats().loaded_bytes / 4;
        eprintln!(
            "cold_start/{name}: {params} parameters, file {} bytes",
            bytes.len()
        );
        g.bench_function(BenchmarkId::new("ensure_loaded", name), |b| {
            b.iter(|| {
                assert!(manager.unload("cafe"));
                manager.ensure_loaded("cafe").expect("load")
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
