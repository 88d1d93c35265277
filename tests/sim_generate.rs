//! Dataset generation: determinism, trajectories and the written layout.

mod sim_common;
use sim_common::files;

use fusionloc::data::Dataset;
use fusionloc::sim::{self, CameraSpec, GenerateOptions, Site, SiteSpec};

fn opts(seed: u64) -> GenerateOptions {
    GenerateOptions {
        seed,
        people: 2,
        camera: CameraSpec::default().scaled(105, 60),
        ..Default::default()
    }
}

#[test]
fn same_seed_gives_identical_bytes() {
    let site = Site::from_spec(SiteSpec::rect_room("det", 8.0, 6.0, 4)).unwrap();
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    sim::generate(&site, &opts(7), a.path(), &|_| {}).unwrap();
    sim::generate(&site, &opts(7), b.path(), &|_| {}).unwrap();
    sim::generate(&site, &opts(8), c.path(), &|_| {}).unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert_eq!(
        fa.len(),
        2 + 2 * (1 + 4 + 4),
        "site, splits, and per sequence poses + 4 images + 4 scans"
    );
    assert_eq!(fa, fb);
    assert_ne!(fa, fc, "another seed gives another dataset");
    // An existing dataset is not silently mixed with a new one.
    assert!(sim::generate(&site, &opts(8), a.path(), &|_| {}).is_err());
    let over = GenerateOptions {
        overwrite: true,
        ..opts(8)
    };
    sim::generate(&site, &over, a.path(), &|_| {}).unwrap();
    assert_eq!(files(a.path()), fc);
}

#[test]
fn generated_dataset_reads_back() {
    let site = Site::from_spec(SiteSpec::rect_room("rt", 8.0, 6.0, 5)).unwrap();
    let o = opts(3);
    let planned = sim::plan(&site, &o).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let summary = sim::generate(&site, &o, dir.path(), &|_| {}).unwrap();
    assert_eq!(summary.samples, 10);
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.meta.name, "rt");
    assert_eq!(ds.splits.train, ["seq-01"]);
    assert_eq!(ds.splits.eval, ["seq-02"]);
    assert_eq!(ds.len(), 10);
    for p in &planned {
        let s = ds.sequence(&p.name).unwrap();
        assert_eq!(s.samples.len(), p.samples.len());
        for (got, want) in s.samples.iter().zip(&p.samples) {
            assert_eq!(got.stamp_ns, want.stamp_ns);
            assert!(got.pose.position_error(&want.pose) < 1e-5);
            assert!(got.pose.orientation_error_deg(&want.pose) < 1e-4);
            let scan = fusionloc::sensor::LaserScan::read_file(&got.scan).unwrap();
            assert_eq!(scan.ranges.len(), 1150);
            let bytes = std::fs::read(&got.image).unwrap();
            let img = fusionloc::sensor::decode_image(&bytes, None, &Default::default()).unwrap();
            assert_eq!(img.dimensions(), (105, 60));
        }
    }
    assert_eq!(ds.split("eval").unwrap().len(), 5);
    assert!(ds.split("test").is_err());
}

#[test]
fn robot_moves_at_serving_speeds_and_stays_in_free_space() {
    let site = Site::builtin("set01").unwrap();
    let o = GenerateOptions {
        scale: 0.25,
        ..Default::default()
    };
    let planned = sim::plan(&site, &o).unwrap();
    assert_eq!(planned.len(), 10);
    let poses: Vec<_> = planned.iter().flat_map(|s| s.samples.iter()).collect();
    let mut moving = 0;
    let mut max_speed: f64 = 0.0;
    for w in poses.windows(2) {
        let dt = (w[1].stamp_ns - w[0].stamp_ns) as f64 / 1e9;
        assert!((dt - 1.0 / 1.5).abs() < 1e-6, "1.5 Hz sampling");
        let v = w[0].pose.position_error(&w[1].pose) / dt;
        max_speed = max_speed.max(v);
        if v > 0.2 {
            moving += 1;
        }
        assert!(
            site.collision
                .is_free(w[1].pose.x as f32, w[1].pose.y as f32),
            "robot body touches an obstacle"
        );
    }
    assert!(max_speed <= 0.85, "serving speeds: max {max_speed}");
    assert!(
        moving * 3 > poses.len(),
        "robot drives most of the time: {moving}/{}",
        poses.len()
    );
    // The run covers the room.
    let xs: Vec<f64> = poses.iter().map(|p| p.pose.x).collect();
    let span =
        xs.iter().cloned().fold(f64::MIN, f64::max) - xs.iter().cloned().fold(f64::MAX, f64::min);
    assert!(span > 5.0, "x span {span}");
}

#[test]
fn live_robot_produces_frames() {
    let site = Site::from_spec(SiteSpec::rect_room("live", 8.0, 6.0, 3)).unwrap();
    let sim = std::sync::Arc::new(sim::Simulator::with_sensors(
        site,
        CameraSpec::default().scaled(105, 60),
        sim::LidarSpec::default(),
    ));
    let mut a = sim::LiveRobot::new(sim.clone(), 5, 1);
    let mut b = sim::LiveRobot::new(sim, 5, 1);
    for _ in 0..3 {
        let (fa, fb) = (a.next_frame(), b.next_frame());
        assert_eq!(fa.pose, fb.pose);
        assert_eq!(fa.image.as_raw(), fb.image.as_raw());
        assert_eq!(fa.scan.ranges.len(), 1150);
    }
}

#[test]
fn stride_keeps_every_nth_frame_of_the_same_run() {
    let site = Site::builtin("set01").unwrap();
    let full = GenerateOptions {
        scale: 0.05,
        ..opts(3)
    };
    let strided = GenerateOptions {
        stride: 5,
        ..full.clone()
    };
    let a = sim::plan(&site, &full).unwrap();
    let b = sim::plan(&site, &strided).unwrap();
    // The first sequence: frame k of the strided plan is frame 5k+4 of the full one.
    let (fa, fb) = (&a[0].samples, &b[0].samples);
    assert_eq!(fb.len(), (fa.len() as f64 / 5.0).round() as usize);
    for (k, s) in fb.iter().enumerate() {
        let t = &fa[5 * k + 4];
        assert_eq!(s.stamp_ns, t.stamp_ns);
        assert!((s.pose.x - t.pose.x).abs() < 1e-12 && (s.pose.y - t.pose.y).abs() < 1e-12);
    }
    assert!(sim::plan(&site, &GenerateOptions { stride: 0, ..full }).is_err());
}
