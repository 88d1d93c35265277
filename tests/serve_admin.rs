//! `fusionloc serve` with its admin API: a model uploaded over HTTP is served
//! to robots over Zenoh, a second upload hot-swaps it, and the site's stats
//! and metrics count what the robots sent.

mod serve_common;

use candle_core::Device;
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Variant};
use fusionloc::sensor::ImageFormat;
use serve_common::*;
use std::io::{BufRead, BufReader};
use std::time::Duration;

struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn model(seed: u64) -> Vec<u8> {
    let cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let (vm, _, _) = build_model(&cfg, seed, &Device::Cpu).unwrap();
    model_to_bytes(&vm, &cfg).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_activate_and_hot_swap_through_the_admin_api() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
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
                    "--admin-listen",
                    "127.0.0.1:0",
                    "--admin-token",
                    "t0ken",
                    "--site",
                    "cafe",
                ])
                .args(["--registry", dir.path().join("reg").to_str().unwrap()])
                .env("FUSIONLOC_LOG", "warn")
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap(),
        );
        // The admin address is printed on stderr once bound.
        let stderr = child.0.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(url) = line.split("admin API on ").nth(1) {
                    let _ = tx.send(url.trim().to_string());
                }
            }
        });
        let url =
            tokio::task::spawn_blocking(move || rx.recv_timeout(Duration::from_secs(60)).unwrap())
                .await
                .unwrap();
        let http = reqwest::Client::new();
        let c = robot(&endpoint, "cafe", "r1").await;
        let image = png(40, 40, 3);
        let s = scan(3);
        let e = c
            .relocalize(&image, ImageFormat::Png, &s, Duration::from_secs(30))
            .await
            .unwrap_err();
        assert_eq!(e.status(), Some(fusionloc::proto::Status::NoActiveModel));

        // Without the token: refused. (Its own client: the server answers 401
        // without reading the body and drops that connection.)
        let r = reqwest::Client::new()
            .post(format!("{url}/v1/sites/cafe/models?activate=true"))
            .body(model(1))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 401);
        let mut versions = Vec::new();
        for seed in [1, 2] {
            let r = http
                .post(format!("{url}/v1/sites/cafe/models?activate=true"))
                .bearer_auth("t0ken")
                .header("content-type", "application/octet-stream")
                .body(model(seed))
                .send()
                .await
                .unwrap();
            assert!(r.status().is_success(), "{:?}", r.text().await);
            let v: serde_json::Value = r.json().await.unwrap();
            let version = v["version"].as_u64().unwrap().to_string();
            let got = c
                .relocalize(&image, ImageFormat::Png, &s, Duration::from_secs(30))
                .await
                .unwrap();
            assert_eq!(got.model_version, version);
            versions.push((version, got.pose));
        }
        assert_ne!(versions[0].0, versions[1].0);
        assert_ne!(
            versions[0].1, versions[1].1,
            "the swapped-in model answers differently"
        );

        let st = get_json(&http, format!("{url}/v1/sites/cafe/stats")).await;
        assert_eq!(st["requests"], 3, "{st}");
        assert_eq!(st["ok"], 2, "{st}");
        assert_eq!(st["errors"]["NO_ACTIVE_MODEL"], 1, "{st}");
        assert_eq!(
            st["loaded_version"].as_u64().unwrap().to_string(),
            versions[1].0
        );
        let metrics = get_text(&http, format!("{url}/metrics")).await;
        assert!(
            metrics.contains("fusionloc_requests_total{site=\"cafe\",status=\"OK\"} 2"),
            "{metrics}"
        );
        let ready = http.get(format!("{url}/readyz")).send().await.unwrap();
        assert_eq!(ready.status().as_u16(), 200);

        // A new site uploaded at run time is served too.
        let r = http
            .post(format!("{url}/v1/sites/bar/models?activate=true"))
            .bearer_auth("t0ken")
            .body(model(3))
            .send()
            .await
            .unwrap();
        assert!(r.status().is_success());
        let b = robot(&endpoint, "bar", "r9").await;
        b.relocalize(&image, ImageFormat::Png, &s, Duration::from_secs(30))
            .await
            .unwrap();

        // Hot swap under load: robots keep sending while versions change.
        let frames = vec![(0..3u32)
            .map(|k| fusionloc::client::fleet::FleetFrame {
                image: std::sync::Arc::new(png(40, 40, k as u8)),
                format: ImageFormat::Png,
                scan: std::sync::Arc::new(scan(k)),
                truth: None,
            })
            .collect::<Vec<_>>()];
        let cfg = fusionloc::client::fleet::FleetConfig {
            endpoints: vec![endpoint.clone()],
            site: "cafe".into(),
            robot_prefix: "load-".into(),
            count: 4,
            rate_hz: 20.0,
            duration: Duration::from_secs(3),
            timeout: Duration::from_secs(30),
            options: Default::default(),
        };
        let fleet =
            tokio::spawn(async move { fusionloc::client::fleet::run_fleet(&cfg, &frames).await });
        for seed in [4, 5, 6] {
            let r = http
                .post(format!("{url}/v1/sites/cafe/models?activate=true"))
                .bearer_auth("t0ken")
                .body(model(seed))
                .send()
                .await
                .unwrap();
            assert!(r.status().is_success());
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        let rep = fleet.await.unwrap().unwrap();
        assert!(rep.requests > 0);
        assert!(
            rep.errors.is_empty(),
            "failed during hot swap: {:?}",
            rep.errors
        );
        assert_eq!(rep.ok, rep.requests);

        let pid = child.0.id().to_string();
        assert!(std::process::Command::new("kill")
            .args(["-INT", &pid])
            .status()
            .unwrap()
            .success());
        let status = tokio::task::spawn_blocking(move || child.0.wait().unwrap())
            .await
            .unwrap();
        assert!(status.success(), "{status:?}");
    })
    .await;
}
