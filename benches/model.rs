//! Eval-mode inference of FusionLoc (ResNet-34, 256x256, d_I = d_P = 256,
//! N_h = 2, N_l = 6, 1024 points) at batch 1 and 8, and each branch alone.
//! Run: `cargo bench --bench model` (results in docs/PERFORMANCE.md).

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use fusionloc::model::preprocess::PreparedSample;
use fusionloc::model::synthetic_sample;
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Predictor, Variant};
use std::time::Duration;

fn predictor() -> Predictor {
    let cfg = ModelConfig::new(Variant::FusionLoc);
    let (vm, _, _) = build_model(&cfg, 0, &Device::Cpu).expect("model");
    let bytes = model_to_bytes(&vm, &cfg).expect("bytes");
    Predictor::from_bytes(&bytes, &Device::Cpu).expect("predictor")
}

fn bench(c: &mut Criterion) {
    let p = predictor();
    let cfg = p.config().clone();
    let mut g = c.benchmark_group("fusionloc_resnet34_256");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(
            std::env::var("FUSIONLOC_BENCH_SECS")
                .ok()
                .and_then(|s| s.parse().ok())
                .unwrap_or(20),
        ));
    for b in [1usize, 8] {
        let batch: Vec<PreparedSample> = (0..b).map(|k| synthetic_sample(&cfg, k)).collect();
        let (img, pts) = p.batch_tensors(&batch).expect("tensors");
        let (img, pts): (Tensor, Tensor) = (img.expect("image"), pts.expect("points"));
        g.throughput(Throughput::Elements(b as u64));
        g.bench_with_input(BenchmarkId::new("full_predict", b), &batch, |bn, batch| {
            bn.iter(|| p.predict(batch).expect("predict"))
        });
        g.bench_with_input(BenchmarkId::new("image_branch", b), &img, |bn, img| {
            bn.iter(|| p.net().image_features(img, false).expect("image"))
        });
        g.bench_with_input(BenchmarkId::new("scan_branch", b), &pts, |bn, pts| {
            bn.iter(|| p.net().scan_features(pts, false).expect("scan"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
