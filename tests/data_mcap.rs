//! ROS 2 bags: the simulator writes them, `data import-mcap` reads them back
//! into the same samples, and broken bags fail with a message that says where.

use fusionloc::data::mcap::{import, ImportError, ImportOptions, PoseSource};
use fusionloc::data::{check, format, CheckOptions, Dataset};
use fusionloc::ros::bag::BagWriter;
use fusionloc::ros::convert::{scan_to_ros, transform_from_iso};
use fusionloc::ros::msg;
use fusionloc::sensor::LaserScan;
use fusionloc::sim::{self, CameraSpec, GenerateOptions, Site, SiteSpec};
use std::path::{Path, PathBuf};
use std::process::Command;

/// A small simulated run: a dataset in `dir/ds` and its bags in `dir/bags`.
fn simulate(dir: &Path) -> (PathBuf, PathBuf) {
    let site = Site::from_spec(SiteSpec::rect_room("bagroom", 8.0, 6.0, 6)).unwrap();
    let o = GenerateOptions {
        seed: 3,
        camera: CameraSpec::default().scaled(105, 60),
        ..Default::default()
    };
    let planned = sim::plan(&site, &o).unwrap();
    let (ds, bags) = (dir.join("ds"), dir.join("bags"));
    sim::generate_planned_with_bags(&site, &o, &planned, &ds, Some(&bags), &|_| {}).unwrap();
    (ds, bags)
}

fn bag_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    v.sort();
    v
}

fn opts(site: &str) -> ImportOptions {
    ImportOptions {
        site: site.into(),
        ..Default::default()
    }
}

/// Every sample of `a` is in `b` with the same image bytes, and scans and
/// poses equal within float tolerance.
fn assert_same_samples(a: &Path, b: &Path) {
    let (da, db) = (Dataset::open(a).unwrap(), Dataset::open(b).unwrap());
    for split in ["train", "eval"] {
        let (sa, sb) = (da.split(split).unwrap(), db.split(split).unwrap());
        assert_eq!(sa.len(), sb.len(), "{split}");
        assert!(!sa.is_empty());
        for (x, y) in sa.iter().zip(&sb) {
            assert_eq!(x.seq, y.seq);
            assert_eq!(x.stamp_ns, y.stamp_ns);
            assert_eq!(
                std::fs::read(&x.image).unwrap(),
                std::fs::read(&y.image).unwrap(),
                "{}",
                y.image.display()
            );
            let (p, q) = (x.pose, y.pose);
            assert!(p.position_error(&q) < 1e-6 && p.orientation_error_deg(&q) < 1e-4);
            let (s, t) = (
                LaserScan::read_file(&x.scan).unwrap(),
                LaserScan::read_file(&y.scan).unwrap(),
            );
            assert_eq!(s.ranges.len(), t.ranges.len());
            assert!((s.angle_min - t.angle_min).abs() < 1e-6);
            assert!((s.angle_increment - t.angle_increment).abs() < 1e-9);
            for (r, u) in s.ranges.iter().zip(&t.ranges) {
                assert!(r == u || (r - u).abs() < 1e-6 || (r.is_nan() && u.is_nan()));
            }
        }
    }
}

#[test]
fn simulated_bags_import_as_the_simulators_own_dataset() {
    let d = tempfile::tempdir().unwrap();
    let (ds, bags) = simulate(d.path());
    let files = bag_files(&bags);
    assert_eq!(files.len(), 2, "one bag per sequence: {files:?}");
    let splits = format::Splits::read(&ds).unwrap();
    // Through TF (map -> odom -> base_link, the default) ...
    let out = d.path().join("tf");
    let o = ImportOptions {
        eval_sequences: splits.eval.clone(),
        ..opts("bagroom")
    };
    let s = import(&files, &out, &o, &|_| {}).unwrap();
    assert_eq!(s.kept(), 12, "{s}");
    assert_eq!(s.dropped().total(), 0, "{s}");
    assert_eq!(format::Splits::read(&out).unwrap(), splits);
    let r = check(&out, &CheckOptions::default());
    assert!(r.is_ok(), "{r}");
    assert_same_samples(&ds, &out);
    // ... and through the ground-truth pose topic.
    let out = d.path().join("gt");
    let o = ImportOptions {
        pose: PoseSource::Topic(sim::bag::GROUND_TRUTH_TOPIC.into()),
        ..o
    };
    import(&files, &out, &o, &|_| {}).unwrap();
    assert_same_samples(&ds, &out);
    let meta = format::SiteMeta::read(&out).unwrap();
    assert_eq!(meta.lidar.unwrap().height, Some(0.2f32 as f64));
}

#[test]
fn broken_bags_fail_naming_the_offset_topic_or_frame_and_leave_nothing() {
    let d = tempfile::tempdir().unwrap();
    let (_, bags) = simulate(d.path());
    let files = bag_files(&bags);
    let out = d.path().join("out");
    let leftovers = || -> Vec<String> {
        std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.') || n == "out")
            .collect()
    };

    // Truncated: the second bag cut in the middle. The first one is imported
    // before the error, and still nothing is left behind.
    let bytes = std::fs::read(&files[1]).unwrap();
    let cut = d.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = import(&[files[0].clone(), cut.clone()], &out, &opts("x"), &|_| {}).unwrap_err();
    let m = e.to_string();
    assert!(matches!(e, ImportError::Bag { .. }), "{m}");
    assert!(m.contains("cut.mcap") && m.contains("byte offset"), "{m}");
    assert!(leftovers().is_empty(), "{:?}", leftovers());

    // A topic that is not in the bag.
    let o = ImportOptions {
        scan_topic: "/base_scan".into(),
        ..opts("x")
    };
    let m = import(&files, &out, &o, &|_| {}).unwrap_err().to_string();
    assert!(
        m.contains("/base_scan") && m.contains("/scan [sensor_msgs/msg/LaserScan]"),
        "{m}"
    );
    let o = ImportOptions {
        pose: PoseSource::Topic("/amcl_pose".into()),
        ..opts("x")
    };
    let m = import(&files, &out, &o, &|_| {}).unwrap_err().to_string();
    assert!(m.contains("no topic /amcl_pose"), "{m}");
    // A topic of the wrong type.
    let o = ImportOptions {
        image_topic: "/scan".into(),
        ..opts("x")
    };
    let m = import(&files, &out, &o, &|_| {}).unwrap_err().to_string();
    assert!(
        m.contains("topic /scan carries sensor_msgs/msg/LaserScan"),
        "{m}"
    );

    // A TF tree without the chain.
    let o = ImportOptions {
        pose: PoseSource::tf("map:base_footprint").unwrap(),
        ..opts("x")
    };
    let m = import(&files, &out, &o, &|_| {}).unwrap_err().to_string();
    assert!(m.contains("'base_footprint' is not in the TF tree"), "{m}");
    assert!(m.contains("base_link") && m.contains("laser"), "{m}");

    // A pose topic outside the map frame.
    let o = ImportOptions {
        pose: PoseSource::Topic(sim::bag::ODOM_TOPIC.into()),
        ..opts("x")
    };
    let m = import(&files, &out, &o, &|_| {}).unwrap_err().to_string();
    assert!(m.contains("frame 'odom'"), "{m}");

    // An unknown message encoding.
    let json = d.path().join("json.mcap");
    {
        let f = std::io::BufWriter::new(std::fs::File::create(&json).unwrap());
        let mut w = mcap::Writer::new(f).unwrap();
        let schema = w
            .add_schema("sensor_msgs/msg/LaserScan", "jsonschema", b"{}")
            .unwrap();
        let ch = w
            .add_channel(schema, "/scan", "json", &Default::default())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: 0,
                log_time: 1,
                publish_time: 1,
            },
            b"{}",
        )
        .unwrap();
        w.finish().unwrap();
    }
    let m = import(&[json], &out, &opts("x"), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(m.contains("topic /scan has message encoding 'json'"), "{m}");
    assert!(leftovers().is_empty(), "{:?}", leftovers());

    // An existing dataset is not replaced without --overwrite.
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep"), b"x").unwrap();
    let e = import(&files, &out, &opts("x"), &|_| {}).unwrap_err();
    assert!(matches!(e, ImportError::OutputExists(_)), "{e}");
    let o = ImportOptions {
        overwrite: true,
        ..opts("x")
    };
    import(&files, &out, &o, &|_| {}).unwrap();
    assert!(!out.join("keep").exists() && out.join("site.toml").exists());
}

/// A hand-made robot bag: raw bgr8 images at 10 Hz, scans from a laser
/// mounted 0.3 m ahead (static TF) 20 ms after each image, AMCL poses at
/// 5 Hz for the first second only, and one scan missing.
#[test]
fn robot_bag_pairs_interpolates_moves_scans_and_counts_drops() {
    let d = tempfile::tempdir().unwrap();
    let bag = d.path().join("robot.mcap");
    let t0: i64 = 1_700_000_000_000_000_000;
    let ms = 1_000_000i64;
    {
        let mut w = BagWriter::create(&bag).unwrap();
        let mount = nalgebra::Isometry3::translation(0.3, 0.0, 0.25);
        let tf = msg::TFMessage {
            transforms: vec![msg::TransformStamped {
                header: msg::Header::new(t0, "base_link"),
                child_frame_id: "laser".into(),
                transform: transform_from_iso(&mount),
            }],
        };
        w.write("/tf_static", t0, &tf).unwrap();
        for k in 0..=5 {
            // Driving along x at 1 m/s.
            let t = t0 + k * 200 * ms;
            let p = msg::PoseWithCovarianceStamped {
                header: msg::Header::new(t, "map"),
                pose: msg::PoseWithCovariance {
                    pose: fusionloc::ros::convert::pose_to_ros(&fusionloc::sensor::Pose2::new(
                        k as f64 * 0.2,
                        1.0,
                        0.0,
                    )),
                    covariance: msg::Covariance::diagonal([0.01, 0.01, 0.0, 0.0, 0.0, 0.02]),
                },
            };
            w.write("/amcl_pose", t, &p).unwrap();
        }
        for k in 0..20 {
            let t = t0 + k * 100 * ms;
            let img = msg::Image {
                header: msg::Header::new(t, "camera"),
                height: 16,
                width: 24,
                encoding: "bgr8".into(),
                is_bigendian: 0,
                step: 24 * 3,
                data: (0..16 * 24 * 3).map(|i| (i * 7 % 251) as u8).collect(),
            };
            w.write("/camera/color/image_raw", t, &img).unwrap();
            if k != 3 {
                let s = LaserScan {
                    angle_min: -std::f32::consts::PI,
                    angle_increment: std::f32::consts::PI / 180.0,
                    range_min: 0.1,
                    range_max: 10.0,
                    ranges: vec![2.0; 360],
                };
                let m = scan_to_ros(&s, msg::Header::new(t + 20 * ms, "laser"), 0.1);
                w.write("/scan", t + 20 * ms, &m).unwrap();
            }
        }
        w.finish().unwrap();
    }
    let out = d.path().join("robot-ds");
    let o = ImportOptions {
        image_topic: "/camera/color/image_raw".into(),
        pose: PoseSource::Topic("/amcl_pose".into()),
        sync_tolerance_ms: 30.0,
        ..opts("robot")
    };
    let s = import(std::slice::from_ref(&bag), &out, &o, &|_| {}).unwrap();
    // Images at 0..1.9 s; poses cover 0..1.0 s: 11 have a pose, one of those
    // lacks its scan.
    let q = &s.sequences[0];
    assert_eq!((q.images, q.kept), (20, 10), "{s}");
    assert_eq!((q.dropped.no_pose, q.dropped.no_scan), (9, 1), "{s}");
    assert_eq!(q.scans_moved_from.as_deref(), Some("laser"));
    let r = check(&out, &CheckOptions::default());
    assert!(r.is_ok(), "{r}");
    let ds = Dataset::open(&out).unwrap();
    let samples = ds.split("train").unwrap();
    assert_eq!(samples.len(), 10);
    // Interpolated between the 5 Hz poses: x = 1 m/s * t.
    let x = &samples[2];
    assert_eq!(x.stamp_ns, t0 + 200 * ms);
    assert!((x.pose.x - 0.2).abs() < 1e-9 && (x.pose.y - 1.0).abs() < 1e-9);
    let x = &samples[4];
    assert_eq!(x.stamp_ns, t0 + 500 * ms);
    assert!((x.pose.x - 0.5).abs() < 1e-9, "{:?}", x.pose);
    // The image was encoded to JPEG; the scan is now about the robot's origin:
    // the wall 2 m ahead of the laser is 2.3 m ahead of the robot.
    let img = image::open(&x.image).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (24, 16));
    let scan = LaserScan::read_file(&x.scan).unwrap();
    assert!(
        (scan.ranges[180] - 2.3).abs() < 0.02,
        "{}",
        scan.ranges[180]
    );
    let meta = format::SiteMeta::read(&out).unwrap();
    assert_eq!(meta.lidar.unwrap().height, Some(0.25));

    // Minimum travel keeps one frame per 0.25 m.
    let out = d.path().join("sparse");
    let o = ImportOptions {
        min_travel_m: 0.25,
        ..o
    };
    let s = import(&[bag], &out, &o, &|_| {}).unwrap();
    assert_eq!(s.kept(), 4, "{s}"); // x = 0, 0.4, 0.7 and 1.0 (0.3 has no scan)
    assert_eq!(s.dropped().min_travel, 6, "{s}");
}

#[test]
fn cli_round_trip_passes_data_check() {
    let d = tempfile::tempdir().unwrap();
    let exe = env!("CARGO_BIN_EXE_fusionloc");
    let (ds, bags) = (d.path().join("ds"), d.path().join("bags"));
    let run = |args: &[&str]| {
        let o = Command::new(exe)
            .args(["--log", "warn"])
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let (ds_s, bags_s) = (ds.to_str().unwrap(), bags.to_str().unwrap());
    run(&[
        "sim", "generate", "--site", "set01", "--scale", "0.01", "--out", ds_s, "--mcap", bags_s,
    ]);
    let imported = d.path().join("imported");
    let eval = format::Splits::read(&ds).unwrap().eval.join(",");
    let mut args = vec!["data", "import-mcap"];
    let files: Vec<String> = bag_files(&bags)
        .iter()
        .map(|p| p.to_str().unwrap().to_string())
        .collect();
    assert_eq!(files.len(), 10);
    args.extend(files.iter().map(String::as_str));
    args.extend([
        "--out",
        imported.to_str().unwrap(),
        "--site",
        "set01",
        "--eval-sequences",
        &eval,
    ]);
    let out = run(&args);
    let n = Dataset::open(&ds).unwrap().split("train").unwrap().len()
        + Dataset::open(&ds).unwrap().split("eval").unwrap().len();
    assert!(
        out.contains(&format!("kept {n} of {n} frames in 10 sequences")),
        "{out}"
    );
    run(&["data", "check", imported.to_str().unwrap()]);
    assert_same_samples(&ds, &imported);
}
