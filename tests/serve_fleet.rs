//! The simulated fleet against a real server: every robot's answers arrive,
//! are counted, and their pose errors are computed against the truth given.

mod serve_common;

use fusionloc::client::fleet::{run_fleet, FleetConfig, FleetFrame};
use fusionloc::client::{RequestOptions, Transport};
use fusionloc::sensor::{ImageFormat, Pose2};
use serve_common::*;
use std::sync::Arc;
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fleet_reports_latency_errors_and_pose_error() {
    bounded(async {
        let srv = start_cafe().await;
        // Two sequences; truth of the first frame is off by (3, 4) m, others exact.
        let mut sequences = Vec::new();
        for q in 0..2u32 {
            let mut frames = Vec::new();
            for k in 0..3u32 {
                let image = png(24, 24, (q * 10 + k) as u8);
                let s = scan(q * 10 + k);
                let mut truth = expected_pose(&image, &s, 0.0);
                if q == 0 && k == 0 {
                    truth = Pose2::new(truth.x + 3.0, truth.y + 4.0, truth.theta);
                }
                frames.push(FleetFrame {
                    image: Arc::new(image),
                    format: ImageFormat::Png,
                    scan: Arc::new(s),
                    truth: Some(truth),
                });
            }
            sequences.push(frames);
        }
        let cfg = FleetConfig {
            endpoints: vec![srv.endpoint.clone()],
            site: "cafe".into(),
            robot_prefix: "sim-".into(),
            count: 4,
            rate_hz: 20.0,
            duration: Duration::from_millis(600),
            timeout: Duration::from_secs(10),
            options: RequestOptions {
                transport: Transport::PubSub,
                ..Default::default()
            },
        };
        let rep = run_fleet(&cfg, &sequences).await.unwrap();
        assert!(rep.requests >= 4, "{rep:?}");
        assert_eq!(rep.ok, rep.requests, "{:?}", rep.errors);
        assert!(rep.errors.is_empty());
        assert_eq!(rep.pose_error.count, rep.ok);
        // Robots 0 and 2 replay sequence 0 from its first (wrong-truth) frame.
        assert!(rep.pose_error.mean_position_m > 0.0);
        assert!(rep.pose_error.median_orientation_deg.abs() < 1e-6);
        assert!(rep.latency.p50_ms > 0.0 && rep.latency.p99_ms >= rep.latency.p50_ms);
        let st = srv.service().site("cafe").unwrap().stats();
        assert_eq!(st.ok as usize, rep.ok);
        assert!(rep.to_text().contains("pose error"));
        assert!(srv.server.shutdown(Duration::from_secs(10)).await);
    })
    .await;
}
