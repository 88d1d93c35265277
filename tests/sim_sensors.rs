//! Simulator sensor tests: analytic LiDAR ranges, camera colours, view variety.

use fusionloc::sensor::Pose2;
use fusionloc::sim::world::{Material, Texture};
use fusionloc::sim::{CameraSpec, LidarSpec, Person, Simulator, Site, SiteSpec};

fn small_camera() -> CameraSpec {
    CameraSpec::default().scaled(105, 60)
}

/// Distance from `(x, y)` along `a` to the inner faces of the box
/// `[x0, x1] x [y0, y1]` (the robot is inside).
fn analytic(x: f64, y: f64, a: f64, b: [f64; 4]) -> f64 {
    let (dx, dy) = (a.cos(), a.sin());
    let mut t = f64::INFINITY;
    if dx > 1e-12 {
        t = t.min((b[2] - x) / dx);
    }
    if dx < -1e-12 {
        t = t.min((b[0] - x) / dx);
    }
    if dy > 1e-12 {
        t = t.min((b[3] - y) / dy);
    }
    if dy < -1e-12 {
        t = t.min((b[1] - y) / dy);
    }
    t
}

#[test]
fn lidar_ranges_in_a_rectangular_room_are_analytic() {
    let site = Site::from_spec(SiteSpec::rect_room("box", 6.0, 4.0, 3)).unwrap();
    let sim = Simulator::with_sensors(site, small_camera(), LidarSpec::default());
    let inner = [0.05, 0.05, 5.95, 3.95];
    for pose in [
        Pose2::new(2.0, 1.5, 0.3),
        Pose2::new(4.7, 3.1, -2.2),
        Pose2::new(1.0, 1.0, 0.0),
    ] {
        let scan = sim.scan(&pose);
        assert_eq!(scan.ranges.len(), 1150);
        assert!((scan.angle_increment.to_degrees() - 0.313).abs() < 0.001);
        for (i, &r) in scan.ranges.iter().enumerate() {
            let a = pose.theta + scan.angle(i) as f64;
            let want = analytic(pose.x, pose.y, a, inner);
            assert!(
                (r as f64 - want).abs() < 2e-3,
                "beam {i} at {pose:?}: got {r}, want {want}"
            );
        }
    }
}

#[test]
fn lidar_beyond_max_range_is_no_return() {
    let site = Site::from_spec(SiteSpec::rect_room("hall", 40.0, 40.0, 3)).unwrap();
    let sim = Simulator::with_sensors(site, small_camera(), LidarSpec::default());
    let scan = sim.scan(&Pose2::new(20.0, 20.0, 0.0));
    assert!(scan.ranges.iter().all(|r| r.is_infinite()));
    assert_eq!(scan.valid_count(), 0);
    // Near a wall, only the beams towards it return.
    let scan = sim.scan(&Pose2::new(20.0, 35.0, 0.0));
    let valid = scan.valid_count();
    assert!(valid > 100 && valid < 1150, "{valid}");
}

#[test]
fn lidar_and_camera_see_people() {
    let site = Site::from_spec(SiteSpec::rect_room("box", 10.0, 6.0, 3)).unwrap();
    let sim = Simulator::with_sensors(site, small_camera(), LidarSpec::default());
    let pose = Pose2::new(2.0, 3.0, 0.0);
    let person = Person {
        x: 4.0,
        y: 3.0,
        heading: 1.57,
        phase: 0.0,
        shirt: [0.1, 0.8, 0.1],
        trousers: [0.1, 0.1, 0.8],
        skin: [0.9, 0.7, 0.6],
        size: 1.0,
        posture: Default::default(),
    };
    let empty = sim.scan_with(&pose, &[], None);
    let with = sim.scan_with(&pose, std::slice::from_ref(&person), None);
    let front = |s: &fusionloc::sensor::LaserScan| {
        (0..s.ranges.len())
            .filter(|&i| s.angle(i).abs() < 10f32.to_radians())
            .map(|i| s.ranges[i])
            .fold(f32::INFINITY, f32::min)
    };
    assert!((front(&empty) - 7.95).abs() < 0.05, "{}", front(&empty));
    let f = front(&with);
    assert!(f > 1.7 && f < 2.1, "person legs at about 1.9 m, got {f}");
    let a = sim.render_camera_with(&pose, &[], None);
    let b = sim.render_camera_with(&pose, &[person], None);
    assert_ne!(a.as_raw(), b.as_raw());
}

fn coloured_room(color: [f32; 3]) -> Site {
    let mut spec = SiteSpec::rect_room("colour", 12.0, 12.0, 3);
    spec.wall = Some(Material::new(Texture::Plain, color));
    spec.ceiling_height = 6.0;
    Site::from_spec(spec).unwrap()
}

#[test]
fn camera_facing_a_wall_sees_its_colour() {
    for (color, channel) in [
        ([0.8, 0.1, 0.1], 0usize),
        ([0.1, 0.1, 0.8], 2),
        ([0.1, 0.7, 0.1], 1),
    ] {
        let sim =
            Simulator::with_sensors(coloured_room(color), small_camera(), LidarSpec::default());
        // 1.5 m from the east wall, facing it.
        let img = sim.render_camera(&Pose2::new(10.3, 6.0, 0.0));
        let (w, h) = img.dimensions();
        let p = img.get_pixel(w / 2, h / 2).0;
        let others: Vec<u8> = (0..3).filter(|&c| c != channel).map(|c| p[c]).collect();
        assert!(
            p[channel] as f32 > 3.0 * (others[0].max(others[1]) as f32).max(8.0),
            "colour {color:?}: centre pixel {p:?}"
        );
        assert!(p[channel] > 60, "wall is lit: {p:?}");
    }
}

#[test]
fn views_differ_between_poses_and_are_never_constant() {
    let site = Site::builtin("set01").unwrap();
    let sim = Simulator::with_sensors(site, small_camera(), LidarSpec::default());
    let poses = [
        Pose2::new(2.5, 5.0, 0.0),
        Pose2::new(7.0, 3.5, 0.5),
        Pose2::new(12.0, 8.6, -2.4),
        Pose2::new(5.0, 1.0, 1.57),
    ];
    let imgs: Vec<_> = poses.iter().map(|p| sim.render_camera(p)).collect();
    for (k, img) in imgs.iter().enumerate() {
        let v: Vec<f64> = img.as_raw().iter().map(|&b| b as f64).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        assert!(std > 15.0, "image {k} nearly constant: std {std}");
        assert!(
            mean > 40.0 && mean < 220.0,
            "image {k} exposure: mean {mean}"
        );
    }
    for i in 0..imgs.len() {
        for j in i + 1..imgs.len() {
            let diff: u64 = imgs[i]
                .as_raw()
                .iter()
                .zip(imgs[j].as_raw())
                .map(|(a, b)| (*a as i64 - *b as i64).unsigned_abs())
                .sum();
            let mean_diff = diff as f64 / imgs[i].as_raw().len() as f64;
            assert!(
                mean_diff > 10.0,
                "views {i} and {j} too similar: {mean_diff}"
            );
        }
    }
}

#[test]
fn builtin_sites_and_example_file_load() {
    for name in ["set01", "set02"] {
        let s = Site::builtin(name).unwrap();
        assert!(s.stops.len() >= 10, "{name}: {} stops", s.stops.len());
    }
    let s1 = Site::builtin("set01").unwrap();
    let lens: Vec<usize> = s1.spec.sequences.iter().map(|s| s.samples).collect();
    assert_eq!(lens, vec![394, 374, 389, 359, 429, 401, 390, 404, 408, 416]);
    let eval: Vec<&str> = s1
        .spec
        .sequences
        .iter()
        .filter(|s| s.split == "eval")
        .map(|s| s.name.as_str())
        .collect();
    assert_eq!(eval, ["seq-03", "seq-06", "seq-09"]);
    let s2 = Site::builtin("set02").unwrap();
    let b = s2.world.bounds;
    assert!(
        b[2] - b[0] > 24.0,
        "set02 is larger than twice the LiDAR range"
    );
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/examples/cafe.toml");
    let cafe = Site::from_toml(std::path::Path::new(path)).unwrap();
    assert_eq!(cafe.spec.name, "cafe");
    assert!(!cafe.stops.is_empty());
    assert!(Site::builtin("set99").is_err());
    let bad = std::env::temp_dir().join("fusionloc-bad-site.toml");
    std::fs::write(&bad, "name = \"x\"\nwalls = 3\n").unwrap();
    assert!(Site::from_toml(&bad).is_err());
}

#[test]
fn unreasonable_site_descriptions_are_rejected() {
    let ok = SiteSpec::rect_room("r", 6.0, 4.0, 3);
    assert!(Site::from_spec(ok.clone()).is_ok());
    let mut s = ok.clone();
    s.walls[0].to = [5000.0, 0.0];
    assert!(Site::from_spec(s).is_err(), "huge floor plan");
    let mut s = ok.clone();
    s.route.home = [f64::NAN, 1.0];
    assert!(Site::from_spec(s).is_err(), "NaN");
    let mut s = ok.clone();
    s.route.home = [5.95, 3.95];
    s.route.stops.clear();
    assert!(Site::from_spec(s).is_err(), "home in a wall and no stops");
    let mut s = ok.clone();
    s.sequences[0].split = "test".into();
    assert!(Site::from_spec(s).is_err(), "bad split");
    let mut s = ok;
    s.sequences[0].name = "../x".into();
    assert!(
        Site::from_spec(s).is_err(),
        "sequence names are folder names"
    );
}

#[test]
fn grid_accelerated_ray_casting_matches_brute_force() {
    use fusionloc::sim::world::intersect_prism;
    use rand::{Rng, SeedableRng};
    let site = Site::builtin("set01").unwrap();
    let w = &site.world;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let mut checked = 0;
    for _ in 0..4000 {
        let o = [
            rng.random_range(0.3f32..13.7),
            rng.random_range(0.3f32..9.7),
            rng.random_range(0.05f32..2.7),
        ];
        let a: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let e: f32 = rng.random_range(-1.2..1.2);
        let d = [a.cos() * e.cos(), a.sin() * e.cos(), e.sin()];
        // Skip origins inside an object (those rays ignore it by design).
        if w.prisms
            .iter()
            .any(|p| p.shape.contains(o[0], o[1], 0.0) && o[2] >= p.z0 && o[2] <= p.z1)
        {
            continue;
        }
        let mut best = if d[2] < 0.0 {
            -o[2] / d[2]
        } else if d[2] > 0.0 {
            (w.ceiling_height - o[2]) / d[2]
        } else {
            200.0
        };
        for p in &w.prisms {
            if let Some(h) = intersect_prism(p, o, d) {
                best = best.min(h.t);
            }
        }
        let got = w.trace(o, d).t;
        assert!(
            (got - best).abs() < 1e-4,
            "ray {o:?} {d:?}: grid {got}, brute force {best}"
        );
        checked += 1;
    }
    assert!(checked > 3000);
    // The LiDAR plane's own grid agrees with brute force too.
    for k in 0..360 {
        let a = (k as f32).to_radians();
        let (x, y) = (7.0f32, 6.6f32);
        let lidar = w.trace_2d(x, y, a.cos(), a.sin(), 12.0).map(|h| h.0);
        let mut best = f32::INFINITY;
        for p in w
            .prisms
            .iter()
            .filter(|p| p.z0 <= w.lidar_height && p.z1 >= w.lidar_height)
        {
            if let Some(h) = p.shape.intersect(x, y, a.cos(), a.sin()) {
                if h.t_in >= 0.0 {
                    best = best.min(h.t_in);
                }
            }
        }
        let want = (best <= 12.0).then_some(best);
        match (lidar, want) {
            (Some(g), Some(b)) => assert!((g - b).abs() < 1e-4, "beam {k}: {g} vs {b}"),
            (g, b) => assert_eq!(g, b, "beam {k}"),
        }
    }
}
