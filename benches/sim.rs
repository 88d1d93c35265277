//! Simulator benchmarks: one camera frame, one LiDAR scan, and one full
//! dataset sample (render + scan + JPEG encode) on set01.
//!
//! `cargo bench --bench sim` (release-like bench profile) or, reusing the
//! prebuilt dev dependencies, `cargo bench --profile dev --bench sim`.

use criterion::{criterion_group, criterion_main, Criterion};
use fusionloc::sensor::Pose2;
use fusionloc::sim::{Person, Simulator, Site};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

fn people() -> Vec<Person> {
    (0..4)
        .map(|i| Person {
            x: 6.0 + i as f32,
            y: 3.4 + 0.3 * i as f32,
            heading: 0.5,
            phase: i as f32,
            shirt: [0.8, 0.2, 0.2],
            trousers: [0.1, 0.1, 0.3],
            skin: [0.9, 0.7, 0.6],
            size: 1.0,
            posture: Default::default(),
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let site = Site::builtin("set01").expect("set01");
    let sim = Simulator::new(site);
    let pose = Pose2::new(4.9, 3.4, 0.4);
    let crowd = people();
    // Single-threaded numbers: generation parallelises across samples.
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    c.bench_function("camera_frame_420x240_1thread", |b| {
        one.install(|| b.iter(|| black_box(sim.render_camera_with(&pose, &crowd, None))))
    });
    c.bench_function("lidar_scan_1150_beams", |b| {
        b.iter(|| black_box(sim.scan_with(&pose, &crowd, None)))
    });
    c.bench_function("dataset_sample_render_scan_jpeg_1thread", |b| {
        one.install(|| {
            b.iter(|| {
                let mut rng = ChaCha8Rng::seed_from_u64(3);
                let img = sim.render_camera_with(&pose, &crowd, Some(&mut rng));
                let scan = sim.scan_with(&pose, &crowd, Some(&mut rng));
                let jpeg = fusionloc::sim::encode_jpeg(&img, 90).expect("jpeg");
                black_box((jpeg, scan.to_binary()))
            })
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
