//! The service with real FusionLoc models: robots get the poses that
//! `Predictor::predict` and `fusionloc predict` give on the same inputs, both
//! through the library and through the `fusionloc serve` binary.

mod serve_common;

use candle_core::Device;
use fusionloc::client::{RequestOptions, RobotClient, Transport};
use fusionloc::model::preprocess::PreparedSample;
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Predictor, Variant};
use fusionloc::registry::Registry;
use fusionloc::sensor::{decode_image, ImageFormat, LaserScan, Pose2};
use fusionloc::serve::{App, BatchConfig, PredictorLoader, ServeConfig};
use serve_common::*;
use std::sync::Arc;
use std::time::Duration;

const T: Duration = Duration::from_secs(60);

fn tiny_model(seed: u64) -> Vec<u8> {
    let cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let (vm, _, _) = build_model(&cfg, seed, &Device::Cpu).unwrap();
    model_to_bytes(&vm, &cfg).unwrap()
}

fn predict_locally(p: &Predictor, image: &[u8], scan: &LaserScan) -> Pose2 {
    let pp = &p.config().preprocess;
    let img = decode_image(image, None, &Default::default()).unwrap();
    let sample = PreparedSample {
        image: pp.prepare_image(&img).unwrap(),
        points: pp.prepare_scan(scan).unwrap(),
    };
    p.predict(&[sample]).unwrap()[0]
}

fn assert_close(a: &Pose2, b: &Pose2, tol: f64) {
    assert!(
        (a.x - b.x).abs() < tol && (a.y - b.y).abs() < tol && (a.theta - b.theta).abs() < tol,
        "{a:?} vs {b:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn robots_get_predictor_poses_from_the_registry_model() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let bytes = tiny_model(11);
        let mut reg = Registry::open(dir.path()).unwrap();
        let meta = reg
            .put("cafe", &bytes, "test", serde_json::json!({}), None)
            .unwrap();
        reg.activate("cafe", meta.version).unwrap();

        // Two inference threads with a compute pool of one thread each (the
        // poses must still equal `predict`'s, bit for bit).
        let batching = BatchConfig {
            max_batch_size: 4,
            max_queue_delay_ms: 20,
            inference_threads: 2,
            compute_threads: 1,
            ..Default::default()
        };
        drop(reg);
        // Started as `fusionloc serve` starts it (the library's composition
        // root), without the admin API.
        let endpoint = free_endpoint();
        let cfg = ServeConfig {
            batching,
            ..registry_server_config(dir.path(), &endpoint)
        };
        let app = App::start(&cfg, Arc::new(PredictorLoader::cpu()), &[])
            .await
            .unwrap();
        let service = app.service().clone();

        let reference = Arc::new(Predictor::from_bytes(&bytes, &Device::Cpu).unwrap());
        let mut tasks = Vec::new();
        for r in 0..6u32 {
            let c = robot(&endpoint, "cafe", &format!("r{r}")).await;
            let reference = reference.clone();
            let version = meta.version.to_string();
            tasks.push(tokio::spawn(async move {
                let image = if r % 2 == 0 {
                    png(48, 40, r as u8)
                } else {
                    jpeg(40, 64, r as u8)
                };
                let fmt = if r % 2 == 0 {
                    ImageFormat::Png
                } else {
                    ImageFormat::Jpeg
                };
                let s = scan(r);
                let transport = if r % 3 == 0 {
                    Transport::PubSub
                } else {
                    Transport::Query
                };
                let opts = RequestOptions {
                    transport,
                    ..Default::default()
                };
                let got = c.relocalize_with(&image, fmt, &s, T, opts).await.unwrap();
                assert_eq!(got.model_version, version);
                // Batched on the server, single here: equal within 1e-5.
                assert_close(&got.pose, &predict_locally(&reference, &image, &s), 1e-5);
                c.close().await.unwrap();
            }));
        }
        for t in tasks {
            t.await.unwrap();
        }
        let st = service.site("cafe").unwrap().stats();
        assert_eq!(st.ok, 6);
        assert!(app.shutdown(T).await);
    })
    .await;
}

/// Spawns the binary; killed on drop if the test fails before it exits.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fusionloc_serve_binary_answers_like_fusionloc_predict_and_stops_on_sigint() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("m.safetensors");
        std::fs::write(&model, tiny_model(5)).unwrap();
        let image = png(50, 40, 9);
        let image_path = dir.path().join("frame.png");
        std::fs::write(&image_path, &image).unwrap();
        let s = scan(4);
        let scan_path = dir.path().join("scan.csv");
        std::fs::write(&scan_path, s.to_csv()).unwrap();

        let out = std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
            .args(["predict", "--model", model.to_str().unwrap()])
            .args([
                "--image",
                image_path.to_str().unwrap(),
                "--scan",
                scan_path.to_str().unwrap(),
            ])
            .env("FUSIONLOC_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let predicted = Pose2::new(
            v["x"].as_f64().unwrap(),
            v["y"].as_f64().unwrap(),
            v["theta"].as_f64().unwrap(),
        );

        let endpoint = free_endpoint();
        let mut child = Child(
            std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
                .args([
                    "serve",
                    "--zenoh-listen",
                    &endpoint,
                    "--stats-interval",
                    "0",
                ])
                .args([
                    "--model",
                    &format!("cafe={}", model.display()),
                    "--server-id",
                    "bin-test",
                ])
                .args(["--no-admin", "--registry"])
                .arg(dir.path().join("registry"))
                .env("FUSIONLOC_LOG", "warn")
                .spawn()
                .unwrap(),
        );
        // The server takes a moment to load and listen: retry connecting.
        let mut client = None;
        for _ in 0..200 {
            if let Ok(c) = RobotClient::connect(std::slice::from_ref(&endpoint), "cafe", "r1").await
            {
                if c.wait_for_server(Duration::from_secs(2)).await.is_ok() {
                    client = Some(c);
                    break;
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let c = client.expect("server never came up");
        assert_eq!(
            c.servers(Duration::from_secs(5)).await.unwrap(),
            vec!["bin-test".to_string()]
        );
        for transport in [Transport::Query, Transport::PubSub] {
            let opts = RequestOptions {
                transport,
                ..Default::default()
            };
            let r = c
                .relocalize_with(&image, ImageFormat::Png, &s, T, opts)
                .await
                .unwrap();
            assert!(r.model_version.starts_with("file-"), "{}", r.model_version);
            assert_close(&r.pose, &predicted, 1e-6);
        }
        let e = RobotClient::connect(std::slice::from_ref(&endpoint), "other", "r1")
            .await
            .unwrap()
            .relocalize(&image, ImageFormat::Png, &s, T)
            .await
            .unwrap_err();
        assert_eq!(e.status(), Some(fusionloc::proto::Status::UnknownSite));

        let pid = child.0.id().to_string();
        assert!(std::process::Command::new("kill")
            .args(["-INT", &pid])
            .status()
            .unwrap()
            .success());
        let status = tokio::task::spawn_blocking(move || child.0.wait().unwrap())
            .await
            .unwrap();
        assert!(status.success(), "serve exited with {status:?}");
    })
    .await;
}
