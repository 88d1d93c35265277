//! The ROS 2 side of the server over real Zenoh (loopback, explicit
//! endpoints): a simulated rmw_zenoh robot publishes CompressedImage and
//! LaserScan with rmw_zenoh keys and attachments (both layouts), calls the
//! Trigger service and gets on `initialpose` the pose `fusionloc predict`
//! gives for the same pair; every error path is counted and answered
//! success=false without a pose on initialpose.

mod serve_common;

use candle_core::Device;
use fusionloc::client::ros2::{now_ns, SimRobot, SimRobotConfig};
use fusionloc::model::preprocess::PreparedSample;
use fusionloc::model::{
    build_model, model_to_bytes, ModelConfig, Predictor, UncertaintyConfig, Variant,
};
use fusionloc::ros::msg::{self, RosMessage};
use fusionloc::ros::rmw::{self, AttachmentLayout};
use fusionloc::ros::{cdr, convert, typehash};
use fusionloc::sensor::{decode_image, yaw_from_quaternion, ImageFormat};
use fusionloc::serve::ros2::{AutoRelocalize, Ros2Bridge, Ros2Robot, Ros2Settings};
use fusionloc::serve::{BatchConfig, Limits, ModelLoader, PoseBackend, PredictorLoader};
use serve_common::*;
use std::sync::Arc;
use std::time::Duration;

const T: Duration = Duration::from_secs(10);

fn robot_cfg(ns: &str, site: &str) -> Ros2Robot {
    Ros2Robot::from_flag(&format!("{ns}={site}"), 0).unwrap()
}

async fn bridge(ts: &TestServer, robots: Vec<Ros2Robot>) -> Ros2Bridge {
    let settings = Ros2Settings {
        node_name: None,
        robots,
    };
    Ros2Bridge::start(ts.service().clone(), ts.server.session().clone(), &settings)
        .await
        .unwrap()
}

async fn sim(ts: &TestServer, ns: &str, layout: AttachmentLayout) -> SimRobot {
    let mut c = SimRobotConfig::new(0, ns);
    c.layout = layout;
    let r = SimRobot::connect(std::slice::from_ref(&ts.endpoint), c)
        .await
        .unwrap();
    r.wait_for_service(T).await.unwrap();
    r
}

/// `fusionloc predict` (the binary) on files holding `image` and `scan`.
fn predict_cli(model: &[u8], image: &[u8], scan: &fusionloc::sensor::LaserScan) -> (f64, f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let (m, i, s) = (
        dir.path().join("m.safetensors"),
        dir.path().join("i.png"),
        dir.path().join("s.csv"),
    );
    std::fs::write(&m, model).unwrap();
    std::fs::write(&i, image).unwrap();
    std::fs::write(&s, scan.to_csv()).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
        .args(["predict", "--model"])
        .arg(&m)
        .arg("--image")
        .arg(&i)
        .arg("--scan")
        .arg(&s)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = |k: &str| v[k].as_f64().unwrap();
    (f("x"), f("y"), f("theta"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ros2_robot_gets_the_predict_pose_on_initialpose_in_both_attachment_layouts() {
    bounded(async {
        let mut cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
        cfg.uncertainty = Some(UncertaintyConfig::default());
        let (vm, _, _) = build_model(&cfg, 21, &Device::Cpu).unwrap();
        let model = model_to_bytes(&vm, &cfg).unwrap();
        let backend: Arc<dyn PoseBackend> = PredictorLoader::cpu().load(&model).unwrap().backend;
        let ts = start_server(
            vec![("cafe", Some(backend))],
            BatchConfig::default(),
            Limits::default(),
        )
        .await;
        let br = bridge(
            &ts,
            vec![robot_cfg("robot1", "cafe"), robot_cfg("robot2", "cafe")],
        )
        .await;
        let predictor = Predictor::from_bytes(&model, &Device::Cpu).unwrap();

        for (k, (ns, layout)) in [
            ("robot1", AttachmentLayout::Compact),
            ("robot2", AttachmentLayout::Labelled),
        ]
        .into_iter()
        .enumerate()
        {
            let robot = sim(&ts, ns, layout).await;
            let (image, scan) = (png(48, 40, 11 + k as u8), scan(3 + k as u32));
            let stamp = now_ns();
            robot.publish_scan(stamp + 20_000_000, &scan).await.unwrap();
            robot
                .publish_image(stamp, &image, ImageFormat::Png)
                .await
                .unwrap();
            let a = robot.call_relocalize(T).await.unwrap();
            assert!(a.response.success, "{}", a.response.message);
            assert!(
                a.response.message.starts_with("x="),
                "{}",
                a.response.message
            );
            assert!(a.response.message.contains("2σ="), "{}", a.response.message);
            // The reply echoes the call's sequence number and GID, in its layout.
            let (att, got_layout) = a.attachment.expect("reply attachment");
            assert_eq!(got_layout, layout);
            assert_eq!(att.sequence_number, a.sent.sequence_number);
            assert_eq!(att.source_gid, a.sent.source_gid);

            let ip = robot
                .next_initialpose(T)
                .await
                .expect("a pose on initialpose");
            assert_eq!(
                ip.attachment,
                Some(layout),
                "publication in the robot's layout"
            );
            let m = &ip.msg;
            assert_eq!(m.header.frame_id, "map");
            assert_eq!(
                m.header.stamp,
                msg::Time::from_nanos(stamp),
                "the image's stamp"
            );
            let q = m.pose.pose.orientation;
            assert!((q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w - 1.0).abs() < 1e-9);
            assert_eq!((q.x, q.y), (0.0, 0.0));
            let (x, y, theta) = predict_cli(&model, &image, &scan);
            assert!(
                (m.pose.pose.position.x - x).abs() < 1e-9,
                "{} vs {x}",
                m.pose.pose.position.x
            );
            assert!((m.pose.pose.position.y - y).abs() < 1e-9);
            assert!((yaw_from_quaternion(q.x, q.y, q.z, q.w) - theta).abs() < 1e-6);
            assert_eq!(m.pose.pose.position.z, 0.0);

            // The covariance of the uncertainty head, where AMCL reads it.
            let pp = &predictor.config().preprocess;
            let sample = PreparedSample {
                image: pp
                    .prepare_image(&decode_image(&image, None, &Default::default()).unwrap())
                    .unwrap(),
                points: pp.prepare_scan(&scan).unwrap(),
            };
            let u = predictor.predict_with_uncertainty(&[sample]).unwrap()[0]
                .uncertainty
                .clone()
                .expect("the model has the head");
            let c = &m.pose.covariance.0;
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1e-12);
            assert!(
                close(c[0], u.covariance[0][0]),
                "{} {}",
                c[0],
                u.covariance[0][0]
            );
            assert!(close(c[1], u.covariance[0][1]));
            assert!(close(c[6], u.covariance[1][0]));
            assert!(close(c[7], u.covariance[1][1]));
            assert!(close(c[35], u.covariance[2][2]));
            assert!(c[0] > 0.0 && c[7] > 0.0 && c[35] > 0.0);
            assert!(c.iter().all(|v| v.is_finite()));

            // fusionloc/pose carries the same message.
            let p = robot.next_pose(T).await.expect("a pose on fusionloc/pose");
            assert_eq!(&p.msg, m);
            robot.close().await.unwrap();
        }
        // The requests went through the service core and its stats.
        let cafe = ts.service().site("cafe").unwrap().stats();
        assert_eq!((cafe.requests, cafe.ok), (2, 2));
        assert_eq!(br.counters().get("initialpose_published"), 2);
        br.shutdown().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_counted_and_answered_without_a_pose_on_initialpose() {
    bounded(async {
        let ts = start_cafe().await;
        let mut rc = robot_cfg("robot1", "cafe");
        rc.max_pair_age_ms = 300;
        let br = bridge(&ts, vec![rc]).await;
        let robot = sim(&ts, "robot1", AttachmentLayout::Compact).await;
        let c = br.counters().clone();

        // The server is in the ROS graph: node, subscriptions, publishers, service.
        let graph: Vec<String> = {
            let replies = robot
                .session()
                .liveliness()
                .get("@ros2_lv/0/**")
                .await
                .unwrap();
            let mut v = Vec::new();
            while let Ok(r) = replies.recv_async().await {
                if let Ok(s) = r.result() {
                    v.push(s.key_expr().as_str().to_string());
                }
            }
            v
        };
        let has = |kind: &str, tail: &str| {
            graph
                .iter()
                .any(|k| k.contains(&format!("/{kind}/%/%robot1/fusionloc")) && k.contains(tail))
        };
        assert!(has("NN", ""), "{graph:?}");
        assert!(
            has(
                "MS",
                "/%robot1%scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_"
            ),
            "{graph:?}"
        );
        assert!(
            has(
                "MS",
                "/%robot1%camera%image_raw%compressed/sensor_msgs::msg::dds_::CompressedImage_/"
            ),
            "{graph:?}"
        );
        assert!(
            has(
                "MP",
                "/%robot1%initialpose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/"
            ),
            "{graph:?}"
        );
        assert!(has("MP", "/%robot1%fusionloc%pose/"), "{graph:?}");
        assert!(
            has(
                "SS",
                "/%robot1%fusionloc%relocalize/std_srvs::srv::dds_::Trigger_/RIHS01_eeff2cd6"
            ),
            "{graph:?}"
        );

        // No pair yet.
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(!a.response.success);
        assert!(
            a.response.message.contains("no image"),
            "{}",
            a.response.message
        );
        assert_eq!(c.get("no_pair"), 1);

        // Malformed CDR, a wrong type, a wrong hash: ignored and counted (a
        // call after them is handled after them: same session, in order).
        robot
            .publish_raw(robot.image_key(), vec![0, 1, 0, 0, 9], None)
            .await
            .unwrap();
        let scan_m = convert::scan_to_ros(&scan(1), msg::Header::new(now_ns(), "laser"), 0.1);
        let scan_cdr = cdr::encode(&scan_m).unwrap();
        let wrong_type = rmw::data_key(
            0,
            "/robot1/scan",
            "std_msgs::msg::dds_::String_",
            &typehash::rihs01(msg::LaserScan::TYPE_NAME).unwrap(),
        );
        robot
            .publish_raw(&wrong_type, scan_cdr.clone(), None)
            .await
            .unwrap();
        let wrong_hash = rmw::data_key(
            0,
            "/robot1/scan",
            "sensor_msgs::msg::dds_::LaserScan_",
            &format!("RIHS01_{}", "0".repeat(64)),
        );
        robot
            .publish_raw(&wrong_hash, scan_cdr.clone(), None)
            .await
            .unwrap();
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(!a.response.success);
        assert_eq!(c.get("malformed_cdr"), 1);
        assert_eq!(c.get("wrong_type"), 1);
        assert_eq!(c.get("wrong_type_hash"), 1);
        assert_eq!(c.get("bad_attachment"), 1, "the raw publications had none");
        assert_eq!(c.get("scan"), 0);
        assert_eq!(c.get("no_pair"), 2);

        // A pair too far apart in time.
        let (image, s) = (png(40, 30, 5), scan(2));
        let t0 = now_ns();
        robot.publish_scan(t0, &s).await.unwrap();
        robot
            .publish_image(t0 + 500_000_000, &image, ImageFormat::Png)
            .await
            .unwrap();
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(!a.response.success);
        assert!(
            a.response.message.contains("within 100 ms"),
            "{}",
            a.response.message
        );
        assert_eq!(c.get("pair_too_far_apart"), 1);

        // A stale pair: the time passing is the event under test.
        let t1 = now_ns();
        robot.publish_scan(t1, &s).await.unwrap();
        robot
            .publish_image(t1, &image, ImageFormat::Png)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(400)).await;
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(!a.response.success);
        assert!(
            a.response.message.contains("more than the 300 ms"),
            "{}",
            a.response.message
        );
        assert_eq!(c.get("stale_pair"), 1);

        // A call whose request is not a Trigger request.
        let svc = rmw::data_key(
            0,
            "/robot1/fusionloc/relocalize",
            "std_srvs::srv::dds_::Trigger_",
            &typehash::rihs01("std_srvs/srv/Trigger").unwrap(),
        );
        let a = robot.call_raw(&svc, vec![1, 2], T).await.unwrap();
        assert!(!a.response.success);
        assert!(
            a.response.message.contains("malformed"),
            "{}",
            a.response.message
        );
        assert_eq!(c.get("malformed_cdr"), 2);

        // A truncated image body (its header reads): found when the pair is used.
        let t3 = now_ns();
        let mut cut = cdr::encode(&msg::CompressedImage {
            header: msg::Header::new(t3, "camera"),
            format: "png".into(),
            data: image.clone(),
        })
        .unwrap();
        cut.truncate(cut.len() - 10);
        robot.publish_scan(t3, &s).await.unwrap();
        robot
            .publish_raw(robot.image_key(), cut, None)
            .await
            .unwrap();
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(!a.response.success);
        assert!(
            a.response
                .message
                .contains("malformed message on /robot1/camera/image_raw/compressed"),
            "{}",
            a.response.message
        );
        assert_eq!(c.get("malformed_cdr"), 3);

        // None of that put anything on initialpose or took the service down.
        assert!(robot.drain_initialpose().await.is_empty());
        assert_eq!(ts.service().site("cafe").unwrap().stats().requests, 0);
        let t2 = now_ns();
        robot.publish_scan(t2, &s).await.unwrap();
        robot
            .publish_image(t2, &image, ImageFormat::Png)
            .await
            .unwrap();
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(a.response.success, "{}", a.response.message);
        let ip = robot.next_initialpose(T).await.unwrap();
        assert_eq!(ip.msg.header.stamp, msg::Time::from_nanos(t2));
        let want = expected_pose(&image, &s, 0.0);
        assert!((ip.msg.pose.pose.position.x - want.x).abs() < 1e-9);
        // No uncertainty head: the configured default covariance.
        assert_eq!(ip.msg.pose.covariance.0[0], 0.25);
        assert_eq!(ip.msg.pose.covariance.0[35], 0.07);
        assert!(robot
            .next_initialpose(Duration::from_millis(300))
            .await
            .is_none());
        br.shutdown().await;
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_amcl_triggers_one_relocalization_per_interval() {
    bounded(async {
        let ts = start_cafe().await;
        let mut rc = robot_cfg("robot1", "cafe");
        rc.auto_relocalize = Some(AutoRelocalize {
            xy_trace_above: 1.0,
            min_interval_s: 600.0,
            ..Default::default()
        });
        let br = bridge(&ts, vec![rc]).await;
        let robot = sim(&ts, "robot1", AttachmentLayout::Compact).await;
        let (image, s) = (png(40, 30, 9), scan(4));
        let t = now_ns();
        robot.publish_scan(t, &s).await.unwrap();
        robot
            .publish_image(t, &image, ImageFormat::Png)
            .await
            .unwrap();
        let amcl_key = rmw::data_key(
            0,
            "/robot1/amcl_pose",
            &msg::dds_type_name(msg::PoseWithCovarianceStamped::TYPE_NAME),
            &typehash::rihs01(msg::PoseWithCovarianceStamped::TYPE_NAME).unwrap(),
        );
        let amcl = |var: f64| {
            let mut m = msg::PoseWithCovarianceStamped::default();
            m.header.frame_id = "map".into();
            m.pose.covariance = msg::Covariance::diagonal([var, var, 0.0, 0.0, 0.0, 0.01]);
            cdr::encode(&m).unwrap()
        };
        // Confident: nothing happens.
        robot.publish_raw(&amcl_key, amcl(0.1), None).await.unwrap();
        // Lost: one relocalization, its pose on initialpose.
        robot.publish_raw(&amcl_key, amcl(3.0), None).await.unwrap();
        let ip = robot
            .next_initialpose(T)
            .await
            .expect("automatic initialpose");
        assert_eq!(ip.msg.header.stamp, msg::Time::from_nanos(t));
        // Still lost, but within the interval: no second one.
        robot.publish_raw(&amcl_key, amcl(3.0), None).await.unwrap();
        let a = robot.call_relocalize(T).await.unwrap(); // in order after the amcl message
        assert!(a.response.success);
        assert_eq!(br.counters().get("amcl_pose"), 3);
        assert_eq!(br.counters().get("auto_relocalize"), 1);
        br.shutdown().await;
    })
    .await;
}

/// Kills the child process when the test ends (also on a failure).
#[test]
fn the_cli_serves_a_simulated_ros2_fleet() {
    let bin = || {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"));
        c.env("FUSIONLOC_LOG", "warn");
        c
    };
    let dir = tempfile::tempdir().unwrap();
    let (data, model) = dataset_and_model(dir.path());
    let ep = free_endpoint();
    let _server = Child(
        bin()
            .args([
                "serve",
                "--zenoh-listen",
                &ep,
                "--stats-interval",
                "0",
                "--no-admin",
            ])
            .arg("--model")
            .arg(format!("set01={}", model.display()))
            .args([
                "--ros2-robot",
                "robot0=set01",
                "--ros2-robot",
                "robot1=set01",
            ])
            .arg("--registry")
            .arg(dir.path().join("registry"))
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    // `robots --ros2` waits up to 10 s for the service in the ROS graph.
    let mut report = None;
    let mut last = String::new();
    for _ in 0..10 {
        let out = bin()
            .args(["robots", "--ros2", "--zenoh-connect", &ep, "--data"])
            .arg(&data)
            .args(["--count", "2", "--rate", "10", "--duration", "1", "--json"])
            .args(["--ros2-attachment", "labelled"])
            .output()
            .unwrap();
        if out.status.success() {
            report = Some(serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap());
            break;
        }
        last = String::from_utf8_lossy(&out.stderr).into_owned();
        std::thread::sleep(Duration::from_millis(300));
    }
    let report = report.unwrap_or_else(|| panic!("robots --ros2 never succeeded: {last}"));
    let requests = report["requests"].as_u64().unwrap();
    assert!(requests >= 4, "{report}");
    assert_eq!(report["ok"].as_u64().unwrap(), requests, "{report}");
    assert_eq!(
        report["initialpose_received"].as_u64().unwrap(),
        requests,
        "{report}"
    );
    assert!(
        report["pose_error"]["count"].as_u64().unwrap() > 0,
        "{report}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_humble_robot_without_type_hashes_is_served_when_configured_so() {
    bounded(async {
        let ts = start_cafe().await;
        let mut rc = robot_cfg("robot1", "cafe");
        rc.humble = true;
        let br = bridge(&ts, vec![rc]).await;
        let mut c = SimRobotConfig::new(0, "robot1");
        c.humble = true;
        let robot = SimRobot::connect(std::slice::from_ref(&ts.endpoint), c)
            .await
            .unwrap();
        robot.wait_for_service(T).await.unwrap();
        assert!(robot.scan_key().ends_with("/TypeHashNotSupported"));
        let (image, s) = (png(40, 30, 3), scan(8));
        let t = now_ns();
        robot.publish_scan(t, &s).await.unwrap();
        robot
            .publish_image(t, &image, ImageFormat::Png)
            .await
            .unwrap();
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(a.response.success, "{}", a.response.message);
        let ip = robot
            .next_initialpose(T)
            .await
            .expect("initialpose on the Humble key");
        assert_eq!(ip.msg.header.stamp, msg::Time::from_nanos(t));
        assert_eq!(br.counters().get("wrong_type_hash"), 0);
        br.shutdown().await;
    })
    .await;
}

/// A backend with an uncertainty head whose every score (1.0) is above the
/// calibration's threshold (0.5 at any percentile).
struct Uncertain(Arc<TestBackend>);

impl PoseBackend for Uncertain {
    fn inputs(&self) -> &fusionloc::model::preprocess::InputSpec {
        self.0.inputs()
    }
    fn infer(
        &self,
        batch: &[PreparedSample],
    ) -> Result<Vec<fusionloc::sensor::Pose2>, fusionloc::serve::BackendError> {
        self.0.infer(batch)
    }
    fn infer_with_uncertainty(
        &self,
        batch: &[PreparedSample],
    ) -> Result<Vec<fusionloc::serve::Inferred>, fusionloc::serve::BackendError> {
        Ok(self
            .0
            .infer(batch)?
            .into_iter()
            .map(|pose| fusionloc::serve::Inferred {
                pose,
                uncertainty: Some(fusionloc::serve::PoseSpread {
                    covariance: [[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.3]],
                    score: 1.0,
                    percentile: Some(99.0),
                }),
            })
            .collect())
    }
    fn score_threshold(&self, _percentile: f64) -> Option<f64> {
        Some(0.5)
    }
    fn has_uncertainty(&self) -> bool {
        true
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_low_confidence_pose_goes_to_fusionloc_pose_only() {
    bounded(async {
        let b: Arc<dyn PoseBackend> = Arc::new(Uncertain(TestBackend::new(0.0)));
        let ts = start_server(
            vec![("cafe", Some(b))],
            BatchConfig::default(),
            Limits::default(),
        )
        .await;
        let site = ts.service().site("cafe").unwrap();
        site.set_reject_above_percentile(Some(50.0)).unwrap();
        let br = bridge(&ts, vec![robot_cfg("robot1", "cafe")]).await;
        let robot = sim(&ts, "robot1", AttachmentLayout::Compact).await;
        let (image, s) = (png(40, 30, 1), scan(6));
        let t = now_ns();
        robot.publish_scan(t, &s).await.unwrap();
        robot
            .publish_image(t, &image, ImageFormat::Png)
            .await
            .unwrap();
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(!a.response.success);
        assert!(
            a.response.message.starts_with("LOW_CONFIDENCE"),
            "{}",
            a.response.message
        );
        let p = robot
            .next_pose(T)
            .await
            .expect("the pose on fusionloc/pose");
        assert_eq!(p.msg.header.stamp, msg::Time::from_nanos(t));
        assert_eq!(p.msg.pose.covariance.0[7], 0.09);
        assert_eq!(p.msg.pose.covariance.0[35], 0.3);
        assert!(robot.drain_initialpose().await.is_empty());
        assert_eq!(br.counters().get("low_confidence"), 1);
        assert_eq!(br.counters().get("initialpose_published"), 0);
        // The policy off: the same pair goes to initialpose too.
        site.set_reject_above_percentile(None).unwrap();
        let a = robot.call_relocalize(T).await.unwrap();
        assert!(a.response.success, "{}", a.response.message);
        let ip = robot.next_initialpose(T).await.expect("initialpose");
        assert_eq!(ip.msg.pose.covariance.0[0], 0.04);
        assert_eq!(site.stats().low_confidence, 1);
        br.shutdown().await;
    })
    .await;
}

/// A robot that calls the service 2,000 times at once gets exactly one
/// Trigger reply per call (success, or success=false with the reason), as
/// protobuf robots get one reply per query: a ROS 2 client with no reply
/// would wait for its whole query timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_trigger_calls_gets_one_reply_each() {
    bounded(async {
        let ts = start_cafe().await;
        let br = bridge(&ts, vec![robot_cfg("robot1", "cafe")]).await;
        let robot = Arc::new(sim(&ts, "robot1", AttachmentLayout::Compact).await);
        publish_ros2_pair(&robot, 5).await;
        const CALLS: usize = 2_000;
        let started = std::time::Instant::now();
        let calls: Vec<_> = (0..CALLS)
            .map(|_| {
                let r = robot.clone();
                tokio::spawn(async move { r.call_relocalize(Duration::from_secs(30)).await })
            })
            .collect();
        let (mut ok, mut refused, mut none) = (0, 0, Vec::new());
        for c in calls {
            match c.await.unwrap() {
                Ok(a) if a.response.success => ok += 1,
                Ok(a) => {
                    assert!(!a.response.message.is_empty());
                    refused += 1
                }
                Err(e) => none.push(e.to_string()),
            }
        }
        eprintln!(
            "{CALLS} calls in {:.2} s: {ok} success, {refused} refused, {} without a reply",
            started.elapsed().as_secs_f64(),
            none.len()
        );
        assert!(
            none.is_empty(),
            "{} calls got no reply: {:?}",
            none.len(),
            &none[..none.len().min(3)]
        );
        assert_eq!(ok + refused, CALLS);
        assert!(ok > 0);
        assert_eq!(br.counters().get("service_call"), CALLS as u64);
        br.shutdown().await;
    })
    .await;
}

/// A Rolling 0.12 / Lyrical 0.10.5 robot publishes CompressedImage
/// "buffer-aware": only on the per-subscriber channels it derives from the
/// subscriptions' tokens, never on the topic key. The server's image
/// subscription says `backends:cpu:`, so the images come on `_buf_cpu`, and
/// the Trigger call gets its pose; a subscriber whose token has no backends
/// chunk (every older release) is sent its images on `_buf/<its gid>`,
/// where it does not listen.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rolling_buffer_aware_robot_sends_images_the_server_receives() {
    bounded(async {
        let ts = start_cafe().await;
        let br = bridge(&ts, vec![robot_cfg("robot1", "cafe")]).await;
        // An older subscriber of the same image topic: its token has no
        // backends chunk, and it listens on the topic key only.
        let old_session = zenoh::open(
            fusionloc::client::client_zenoh_config(std::slice::from_ref(&ts.endpoint)).unwrap(),
        )
        .await
        .unwrap();
        let hash = typehash::rihs01(msg::CompressedImage::TYPE_NAME).unwrap();
        let image_type = msg::dds_type_name(msg::CompressedImage::TYPE_NAME);
        let old_token = rmw::NodeIdentity {
            domain: 0,
            zid: old_session.zid().to_string(),
            node_id: 0,
            namespace: "/robot1".into(),
            name: "old_viewer".into(),
        }
        .entity_token(
            1,
            rmw::EntityKind::Subscription,
            "/robot1/camera/image_raw/compressed",
            &image_type,
            &hash,
            "::,10:,:,:,,",
        );
        let _old_token = old_session
            .liveliness()
            .declare_token(old_token.clone())
            .await
            .unwrap();
        let base_key = rmw::data_key(0, "/robot1/camera/image_raw/compressed", &image_type, &hash);
        let on_base = old_session
            .declare_subscriber(base_key.clone())
            .await
            .unwrap();

        let mut c = SimRobotConfig::new(0, "robot1");
        c.buffer_aware = true;
        let robot = SimRobot::connect(std::slice::from_ref(&ts.endpoint), c)
            .await
            .unwrap();
        robot.wait_for_service(T).await.unwrap();
        // Both subscriptions discovered (the old one may come a moment later).
        let want_old = rmw::Channel::Buf(rmw::gid_hex(&rmw::gid_of(&old_token))).key(&base_key);
        let mut channels = Vec::new();
        for _ in 0..100 {
            channels = robot.image_channels().unwrap();
            if channels.len() == 2 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        channels.sort();
        let mut want = vec![rmw::Channel::BufCpu.key(&base_key), want_old];
        want.sort();
        assert_eq!(
            channels, want,
            "the server's CPU channel and the old subscriber's own"
        );

        let t = publish_ros2_pair(&robot, 6).await;
        relocalize_ros2(&robot, t).await;
        assert_eq!(br.counters().get("image"), 1, "one image, on _buf_cpu");
        assert_eq!(br.counters().get("wrong_type"), 0);
        // Nothing went to the topic key itself: a server that subscribes only
        // there (as before) would have had no image.
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert!(on_base.try_recv().unwrap().is_none());
        robot.close().await.unwrap();
        old_session.close().await.unwrap();
        br.shutdown().await;
    })
    .await;
}

/// A relocalization that takes longer than the robot's budget
/// (`reply_within_ms`: a forward pass that does not finish) is answered
/// `success: false` with DEADLINE_EXCEEDED within that budget, so the robot's
/// service client (10 s query timeout on the oldest releases) always has a reply.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_relocalization_past_the_reply_budget_is_answered_in_time() {
    bounded(async {
        let (b, gate) = TestBackend::gated(0.0);
        let backend: Arc<dyn PoseBackend> = b;
        let ts = start_server(
            vec![("cafe", Some(backend))],
            BatchConfig::default(),
            Limits::default(),
        )
        .await;
        let mut rc = robot_cfg("robot1", "cafe");
        rc.reply_within_ms = 400;
        let br = bridge(&ts, vec![rc]).await;
        let robot = sim(&ts, "robot1", AttachmentLayout::Compact).await;
        publish_ros2_pair(&robot, 2).await;
        let started = std::time::Instant::now();
        let a = robot.call_relocalize(T).await.unwrap();
        let took = started.elapsed();
        assert!(!a.response.success);
        assert!(
            a.response.message.starts_with("deadline_exceeded"),
            "{}",
            a.response.message
        );
        assert!(
            took >= Duration::from_millis(350) && took < Duration::from_secs(3),
            "{took:?}"
        );
        assert_eq!(br.counters().get("initialpose_published"), 0);
        assert!(robot
            .next_initialpose(Duration::from_millis(200))
            .await
            .is_none());
        gate.send(()).unwrap();
        br.shutdown().await;
    })
    .await;
}
