//! What the service does to one request's image before the model sees it
//! (issue 17, "the service keeps up with the model"): decode the robot's
//! 420x240 JPEG, resize the short side and crop (the paper's 256 and the
//! test models' 64), normalise to CHW floats. `resize_then_crop` is the
//! reference path (`image`'s resize of the whole frame, then the crop) that
//! `resize_crop` reproduces byte for byte; `prepare_image` is `resize_crop`
//! and `normalize` fused into one pass (the same floats).
//!
//! `cargo bench --bench preprocess` (reuses the release build's artifacts).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use fusionloc::model::preprocess::{
    crop_square, resize_crop, resize_short_side, Crop, PreprocessConfig,
};
use fusionloc::sensor::{decode_image, ImageFormat, ImageLimits, Pose2};
use fusionloc::sim::{Simulator, Site};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let sim = Simulator::new(Site::builtin("set01").expect("set01"));
    let frame = sim.render_camera_with(&Pose2::new(4.9, 3.4, 0.4), &[], None);
    let jpeg = fusionloc::sim::encode_jpeg(&frame, 90).expect("jpeg");
    let limits = ImageLimits::default();
    let img = decode_image(&jpeg, Some(ImageFormat::Jpeg), &limits).expect("decode");
    c.bench_function("decode_jpeg_420x240", |b| {
        b.iter(|| {
            black_box(decode_image(
                black_box(&jpeg),
                Some(ImageFormat::Jpeg),
                &limits,
            ))
        })
    });
    let mut g = c.benchmark_group("resize_crop_420x240");
    for s in [256usize, 64] {
        g.bench_with_input(BenchmarkId::new("resize_then_crop", s), &s, |b, &s| {
            b.iter(|| black_box(crop_square(&resize_short_side(&img, s), s, Crop::Center)))
        });
        g.bench_with_input(BenchmarkId::new("resize_crop", s), &s, |b, &s| {
            b.iter(|| black_box(resize_crop(&img, s, Crop::Center)))
        });
        let cfg = PreprocessConfig {
            image_size: s,
            ..Default::default()
        };
        let crop = resize_crop(&img, s, Crop::Center);
        g.bench_with_input(BenchmarkId::new("normalize", s), &s, |b, _| {
            b.iter(|| black_box(cfg.normalize(&crop)))
        });
        // Resize, crop and normalise in one pass (what the service runs).
        g.bench_with_input(BenchmarkId::new("prepare_image", s), &s, |b, _| {
            b.iter(|| black_box(cfg.prepare_image(&img)))
        });
        g.bench_with_input(BenchmarkId::new("decode_and_prepare", s), &s, |b, _| {
            b.iter(|| {
                let img = decode_image(&jpeg, Some(ImageFormat::Jpeg), &limits).expect("decode");
                black_box(cfg.prepare_image(&img))
            })
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = bench
}
criterion_main!(benches);
