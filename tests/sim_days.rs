//! Days that change (issue 34): determinism across thread counts, moved
//! furniture in the scan, seated people, the benchmark splits and old
//! datasets still opening.

mod sim_common;
use sim_common::files;

use fusionloc::data::Dataset;
use fusionloc::sensor::{LaserScan, Pose2};
use fusionloc::sim::{
    self, CameraSpec, ChairSpec, CounterSpec, Day, GenerateOptions, Levels, LidarSpec, Person,
    Posture, Simulator, Site, SiteSpec, TableSpec,
};
use std::collections::BTreeSet;
use std::path::Path;

/// A small café: a room with four tables of four chairs and a counter.
fn cafe() -> Site {
    let mut spec = SiteSpec::rect_room("cafe", 9.0, 7.0, 4);
    for (x, y) in [(3.5, 2.0), (6.5, 2.0), (3.5, 5.0), (6.5, 5.0)] {
        spec.tables.push(TableSpec {
            at: [x, y],
            size: Some([1.2, 0.8]),
            radius: None,
            yaw_deg: 0.0,
            height: 0.75,
            chairs: 4,
            material: None,
        });
    }
    spec.counters.push(CounterSpec {
        at: [0.5, 3.5],
        size: [0.6, 3.0],
        yaw_deg: 0.0,
        height: 1.05,
        material: None,
    });
    spec.route.home = [1.6, 1.0];
    spec.route.stops.clear();
    spec.days = Some(sim::DaySettings {
        windows: vec![sim::WindowSpec {
            at: [4.5, 0.05],
            yaw_deg: 90.0,
            width: 2.0,
            z: [1.6, 2.4],
        }],
        ..Default::default()
    });
    Site::from_spec(spec).unwrap()
}

fn day_opts(seed: u64) -> GenerateOptions {
    GenerateOptions {
        seed,
        stride: 10,
        days: 3,
        anywhere: 4,
        busy: 2.0,
        camera: CameraSpec::default().scaled(84, 48),
        ..Default::default()
    }
}

#[test]
fn days_are_deterministic_whatever_the_thread_count() {
    let site = cafe();
    let o = day_opts(5);
    let run = |threads: usize| {
        let dir = tempfile::tempdir().unwrap();
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| sim::generate(&site, &o, dir.path(), &|_| {}).unwrap());
        (files(dir.path()), dir)
    };
    let (a, _da) = run(1);
    let (b, _db) = run(3);
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in &a {
        assert!(b[k] == *v, "{k} differs between 1 and 3 threads");
    }
    // Days 2 and 3 are really there and differ from day 1.
    assert!(a.keys().any(|k| k.starts_with("sequences/day02-seq-01/")));
    assert!(a.keys().any(|k| k.starts_with("sequences/day03-seq-02/")));
    assert!(a.keys().any(|k| k.starts_with("sequences/day03-anywhere/")));
    // Another seed, another world.
    let dir = tempfile::tempdir().unwrap();
    sim::generate(&site, &day_opts(6), dir.path(), &|_| {}).unwrap();
    assert_ne!(files(dir.path()), a);
}

#[test]
fn one_day_is_todays_dataset() {
    // --days 1 with the change levels at their defaults: the same bytes as
    // a plan without any day options.
    let site = cafe();
    let old = GenerateOptions {
        seed: 2,
        people: 1,
        camera: CameraSpec::default().scaled(84, 48),
        ..Default::default()
    };
    let new = GenerateOptions {
        busy: 3.0,
        changes: 2.0,
        light: 1.0,
        ..old.clone()
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    sim::generate(&site, &old, a.path(), &|_| {}).unwrap();
    sim::generate(&site, &new, b.path(), &|_| {}).unwrap();
    assert_eq!(files(a.path()), files(b.path()));
    let splits = std::fs::read_to_string(a.path().join("splits.toml")).unwrap();
    assert!(!splits.contains("next-day") && !splits.contains("conditions"));
}

/// Front-facing beams' nearest return within `deg` of the robot's heading.
fn nearest_within(scan: &LaserScan, from_deg: f32, to_deg: f32) -> f32 {
    (0..scan.ranges.len())
        .filter(|&i| {
            let a = scan.angle(i).to_degrees();
            a >= from_deg && a <= to_deg
        })
        .map(|i| scan.ranges[i])
        .fold(f32::INFINITY, f32::min)
}

#[test]
fn a_moved_chair_shows_up_in_the_scan_at_its_new_place() {
    let mut spec = SiteSpec::rect_room("chair", 8.0, 6.0, 3);
    spec.chairs.push(ChairSpec {
        at: [4.0, 3.0],
        yaw_deg: 0.0,
        material: None,
    });
    let before = Site::from_spec(spec.clone()).unwrap();
    spec.chairs[0].at = [4.0, 4.2];
    let after = Site::from_spec(spec).unwrap();
    let pose = Pose2::new(2.0, 3.0, 0.0);
    let s0 = Simulator::new(before).scan(&pose);
    let s1 = Simulator::new(after).scan(&pose);
    // Ahead (within 10 degrees): the chair's legs (x = 3.81..4.19, 1.8-2.2 m
    // away) before, the far wall (5.95 m) after.
    let a0 = nearest_within(&s0, -10.0, 10.0);
    let a1 = nearest_within(&s1, -10.0, 10.0);
    assert!(a0 > 1.75 && a0 < 2.25, "chair legs ahead before: {a0}");
    assert!(
        (a1 - 5.95).abs() < 0.1,
        "nothing ahead after the move: {a1}"
    );
    // At its new place, 1.2 m to the left: legs at (3.81..4.19, 4.01..4.39),
    // 25-38 degrees left of the heading, the nearest 2.07 m away.
    let l0 = nearest_within(&s0, 25.0, 40.0);
    let l1 = nearest_within(&s1, 25.0, 40.0);
    assert!(l1 < 2.3 && l1 > 1.9, "chair legs at the new place: {l1}");
    assert!(l0 > 3.0, "no chair there before: {l0}");
}

#[test]
fn a_seated_person_is_seen_by_the_camera_and_only_by_the_legs_in_the_scan() {
    let mut spec = SiteSpec::rect_room("seat", 8.0, 6.0, 3);
    spec.chairs.push(ChairSpec {
        at: [4.0, 3.0],
        yaw_deg: 180.0,
        material: None,
    });
    let site = Site::from_spec(spec).unwrap();
    let sim = Simulator::with_sensors(
        site,
        CameraSpec::default().scaled(105, 60),
        LidarSpec::default(),
    );
    let sitter = Person {
        x: 4.0,
        y: 3.0,
        heading: std::f32::consts::PI,
        phase: 0.0,
        shirt: [0.9, 0.1, 0.1],
        trousers: [0.1, 0.1, 0.8],
        skin: [0.9, 0.7, 0.6],
        size: 1.0,
        posture: Posture::Seated,
    };
    // The prisms crossing the 0.2 m scan plane are the two lower legs only.
    let crossing: Vec<_> = sitter
        .prisms()
        .into_iter()
        .filter(|p| p.z0 <= 0.2 && p.z1 >= 0.2)
        .collect();
    assert_eq!(crossing.len(), 2, "two shins cross the scan plane");
    for p in &crossing {
        let bb = p.shape.aabb();
        assert!(bb[2] - bb[0] < 0.12, "a shin, not a body: {bb:?}");
    }
    // The robot faces the sitter from 2 m.
    let pose = Pose2::new(2.0, 3.0, 0.0);
    let people = std::slice::from_ref(&sitter);
    let empty = sim.scan_with(&pose, &[], None);
    let with = sim.scan_with(&pose, people, None);
    let changed: Vec<usize> = (0..with.ranges.len())
        .filter(|&i| (with.ranges[i] - empty.ranges[i]).abs() > 1e-4)
        .collect();
    assert!(!changed.is_empty(), "the shins are in the scan");
    for &i in &changed {
        // Shins at x = 4 - 0.3 = 3.7, y = 3 -+ 0.1, radius 0.055.
        let r = with.ranges[i];
        assert!(
            (r - 1.645).abs() < 0.06,
            "beam {i} hits at {r} m, not at the shins"
        );
        assert!(with.angle(i).abs() < 6f32.to_radians());
    }
    // The body above the seat is what the camera sees.
    let a = sim.render_camera_with(&pose, &[], None);
    let b = sim.render_camera_with(&pose, people, None);
    let differ = a
        .pixels()
        .zip(b.pixels())
        .filter(|(p, q)| p.0 != q.0)
        .count();
    assert!(differ > 200, "the camera sees the sitter: {differ} pixels");
    // And the red shirt is in the picture, above the seat.
    let red = b
        .pixels()
        .filter(|p| p.0[0] > 120 && p.0[1] < 60 && p.0[2] < 60)
        .count();
    assert!(red > 30, "shirt pixels: {red}");
}

#[test]
fn later_days_move_furniture_and_change_light_and_crowd() {
    let site = cafe();
    let day = Day::draw(
        &site,
        3,
        2,
        Levels {
            changes: 3.0,
            busy: 1.0,
            light: 1.0,
        },
    )
    .unwrap();
    assert!(
        day.changed_furniture > 0.0,
        "changes at level 3 move something"
    );
    assert_ne!(day.site.world.prisms, site.world.prisms);
    // Nothing moved to where the robot's home is, and home is still free.
    assert!(day.site.nav.is_free(day.site.home[0], day.site.home[1]));
    let none = Day::draw(
        &site,
        3,
        2,
        Levels {
            changes: 0.0,
            busy: 0.0,
            light: 0.0,
        },
    )
    .unwrap();
    assert_eq!(none.changed_furniture, 0.0);
    assert_eq!(none.site.world.prisms, site.world.prisms);
    assert!(none.mean_guests(12.75) == 0.0);
    // The crowd follows the day: lunch is busier than mid-afternoon.
    assert!(day.mean_guests(12.75) > day.mean_guests(16.0));
    assert_eq!(day.mean_guests(3.0), 0.0, "closed at night");
    // Light: daylight at noon differs from the reference, and the same
    // draws at the same hour give the same light.
    let mut rng = day.rng(7);
    let draws = day.light_draws(&mut rng);
    let noon = day.lighting(12.0, &draws);
    assert!(!noon.is_reference());
    assert_eq!(noon, day.lighting(12.0, &draws));
    assert!(sim::Day::reference(&site, 3, Levels::default())
        .lighting(12.0, &draws)
        .is_reference());
}

#[test]
fn splits_never_share_a_day_and_time_with_training() {
    let site = cafe();
    let o = day_opts(11);
    let planned = sim::plan(&site, &o).unwrap();
    let stamps = |split: &str| -> BTreeSet<i64> {
        planned
            .iter()
            .filter(|p| p.split == split)
            .flat_map(|p| p.samples.iter().map(|s| s.stamp_ns))
            .collect()
    };
    let days = |split: &str| -> BTreeSet<u32> {
        planned
            .iter()
            .filter(|p| p.split == split)
            .map(|p| p.day)
            .collect()
    };
    let train = stamps("train");
    assert!(!train.is_empty());
    assert_eq!(days("train"), BTreeSet::from([1, 2]));
    assert_eq!(days("eval"), BTreeSet::from([1]));
    assert_eq!(days("next-day"), BTreeSet::from([3]));
    assert_eq!(days("anywhere"), BTreeSet::from([3]));
    for split in ["eval", "next-day", "anywhere"] {
        let s = stamps(split);
        assert!(!s.is_empty(), "{split} is empty");
        assert!(s.is_disjoint(&train), "{split} shares a stamp with train");
    }
    // Calendar days: the later splits' stamps fall on no training calendar day.
    let cal = |s: &BTreeSet<i64>| -> BTreeSet<i64> {
        s.iter().map(|t| t.div_euclid(86_400_000_000_000)).collect()
    };
    assert!(cal(&stamps("next-day")).is_disjoint(&cal(&train)));
    assert!(cal(&stamps("anywhere")).is_disjoint(&cal(&train)));
    // Kidnapped poses are on free, reachable floor.
    let any = planned.iter().find(|p| p.split == "anywhere").unwrap();
    let ds = any.site.as_ref().unwrap();
    for s in &any.samples {
        assert!(ds.collision.is_free(s.pose.x as f32, s.pose.y as f32));
    }
    // Written and read back: the splits, days and conditions are in the
    // metadata, and every split opens.
    let dir = tempfile::tempdir().unwrap();
    sim::generate_planned(&site, &o, &planned, dir.path(), &|_| {}).unwrap();
    let data = Dataset::open(dir.path()).unwrap();
    assert_eq!(data.splits.next_day, ["day03-seq-02"]);
    assert_eq!(data.splits.anywhere, ["day03-anywhere"]);
    assert_eq!(data.splits.days["day02-seq-01"], 2);
    let c = &data.splits.conditions;
    assert_eq!(c["same-day"].changed_furniture, 0.0);
    assert_eq!(c["same-day"].changed_light, 0.0);
    assert!(c["next-day"].changed_light > 0.0);
    assert_eq!(c["anywhere"].samples, 4);
    for split in ["train", "eval", "same-day", "next-day", "anywhere"] {
        assert!(!data.split(split).unwrap().is_empty(), "{split}");
    }
    let report = fusionloc::data::check(dir.path(), &Default::default());
    assert!(report.is_ok(), "{report}");
    let text = report.to_string();
    assert!(text.contains("split next-day"), "{text}");
    assert!(text.contains("furniture changed"), "{text}");
}

#[test]
fn anywhere_needs_a_later_day() {
    let site = cafe();
    let o = GenerateOptions {
        anywhere: 3,
        ..Default::default()
    };
    assert!(sim::plan(&site, &o).is_err());
}

#[test]
fn old_datasets_still_open_check_and_evaluate() {
    use fusionloc::train::baselines::{evaluate_baseline, Baseline};
    // A dataset as written before days existed: splits.toml with train and
    // eval only, site.toml's [source] without day options.
    let site = Site::from_spec(SiteSpec::rect_room("old", 8.0, 6.0, 4)).unwrap();
    let o = GenerateOptions {
        camera: CameraSpec::default().scaled(84, 48),
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    sim::generate(&site, &o, dir.path(), &|_| {}).unwrap();
    std::fs::write(
        dir.path().join("splits.toml"),
        "train = [\"seq-01\"]\neval = [\"seq-02\"]\n",
    )
    .unwrap();
    std::fs::write(
        dir.path().join("site.toml"),
        "name = \"old\"\nmap_frame = \"map\"\nsync_tolerance_ms = 50.0\n\n[source]\ngenerator = \"fusionloc sim\"\nseed = 0\nscale = 1.0\npeople = 0\n",
    )
    .unwrap();
    let report = fusionloc::data::check(dir.path(), &Default::default());
    assert!(report.is_ok(), "{report}");
    assert!(report.splits.iter().all(|s| s.conditions.is_none()));
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.split("eval").unwrap(), ds.split("same-day").unwrap());
    let errors = evaluate_baseline(Baseline::ScanNeighbour, &ds, "train", "same-day").unwrap();
    assert_eq!(errors.len(), 4);
    let e = ds.split("next-day").unwrap_err().to_string();
    assert!(e.contains("no 'next-day' split"), "{e}");
    assert!(evaluate_baseline(Baseline::ScanNeighbour, &ds, "train", "anywhere").is_err());
}

#[test]
fn the_sun_is_where_solar_geometry_puts_it() {
    // Equinox at 45 N, north = map +y: noon sun due south at 45 degrees,
    // 6:00 on the eastern horizon, 18:00 on the western one.
    let (d, el) = sim::sun_direction(12.0, 45.0, 90.0);
    assert!((el.to_degrees() - 45.0).abs() < 1e-6);
    assert!(d[0].abs() < 1e-6 && d[1] < -0.7 && d[2] > 0.7, "{d:?}");
    let (d, el) = sim::sun_direction(6.0, 45.0, 90.0);
    assert!(el.abs() < 1e-6 && d[0] > 0.99, "{d:?}");
    let (d, _) = sim::sun_direction(18.0, 45.0, 90.0);
    assert!(d[0] < -0.99, "{d:?}");
}

#[test]
fn daylight_through_open_blinds_brightens_the_room_and_night_does_not() {
    let site = cafe();
    let day = Day::draw(
        &site,
        1,
        2,
        Levels {
            changes: 0.0,
            busy: 0.0,
            light: 1.0,
        },
    )
    .unwrap();
    let sim = Simulator::with_sensors(
        (*day.site).clone(),
        CameraSpec::default().scaled(105, 60),
        LidarSpec::default(),
    );
    let draws = |blind: f64| sim::LightDraws {
        gain: 1.0,
        zone_off: None,
        blinds: vec![blind],
    };
    // Facing the window wall (south, -y) from the room's middle.
    let pose = Pose2::new(4.5, 3.5, -std::f64::consts::FRAC_PI_2);
    let mean = |light: &sim::Lighting| {
        let img = sim.render_camera_lit(&pose, &[], light, None);
        img.as_raw().iter().map(|&v| v as f64).sum::<f64>() / img.as_raw().len() as f64
    };
    let open = mean(&day.lighting(12.0, &draws(1.0)));
    let shut = mean(&day.lighting(12.0, &draws(0.0)));
    let night = mean(&day.lighting(23.5, &draws(1.0)));
    assert!(
        open > shut + 2.0,
        "open blinds at noon {open} vs shut {shut}"
    );
    assert!(night < open, "night {night} vs noon {open}");
    // Lamps dimmed to half: darker than full power with the blinds shut.
    let dim = sim::LightDraws {
        gain: 0.5,
        ..draws(0.0)
    };
    assert!(mean(&day.lighting(12.0, &dim)) < shut - 2.0);
}

#[test]
fn site_descriptions_take_day_settings() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/examples/cafe.toml");
    let cafe = Site::from_toml(Path::new(path)).unwrap();
    let days = cafe.spec.days.as_ref().unwrap();
    assert_eq!(days.hours, [8.0, 19.0]);
    assert_eq!(days.windows.len(), 1);
    assert_eq!(days.busy.guests_peak, 10.0);
    assert_eq!(days.busy.seated, 0.65, "unset keys keep their defaults");
    assert_eq!(days.furniture.table_join, 0.2);
    assert_eq!(days.furniture.chair_pull, 0.35);
    // A later day of the example builds, with its window in the world.
    let d = Day::draw(&cafe, 0, 2, Levels::default()).unwrap();
    assert_eq!(d.site.spec.glazing.len(), 1);
    // Unknown keys are errors, as everywhere in the schema.
    let text = std::fs::read_to_string(path).unwrap() + "\n[days.light]\nlamps_broken = 3\n";
    let bad = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(bad.path(), text).unwrap();
    let e = Site::from_toml(bad.path()).unwrap_err().to_string();
    assert!(e.contains("lamps_broken"), "{e}");
}
