//! `fusionloc robots` against `fusionloc serve` on a simulated dataset: the
//! fleet's reported pose errors are exactly those of `Predictor::predict` on
//! the frames the robots replayed.

use candle_core::Device;
use fusionloc::client::fleet::summarize_pose_errors;
use fusionloc::data::Dataset;
use fusionloc::model::preprocess::PreparedSample;
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Predictor, Variant};
use fusionloc::sensor::{decode_image, LaserScan};
use std::process::{Command, Stdio};
use std::time::Duration;

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fusionloc"));
    c.env("FUSIONLOC_LOG", "warn");
    c
}

struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn fleet_report_matches_local_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("set01");
    let out = bin()
        .args([
            "sim", "generate", "--site", "set01", "--scale", "0.01", "--out",
        ])
        .arg(&data)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let (vm, _, _) = build_model(&cfg, 2, &Device::Cpu).unwrap();
    let bytes = model_to_bytes(&vm, &cfg).unwrap();
    let model = dir.path().join("m.safetensors");
    std::fs::write(&model, &bytes).unwrap();

    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let ep = format!("tcp/127.0.0.1:{port}");
    let _server = Child(
        bin()
            .args([
                "serve",
                "--zenoh-listen",
                &ep,
                "--stats-interval",
                "0",
                "--model",
            ])
            .arg(format!("set01={}", model.display()))
            .args(["--no-admin", "--registry"])
            .arg(dir.path().join("registry"))
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // `robots` waits for the server's liveliness token; retry while it starts.
    let mut report = None;
    for _ in 0..50 {
        let out = bin()
            .args(["robots", "--zenoh-connect", &ep, "--data"])
            .arg(&data)
            .args(["--count", "1", "--rate", "10", "--duration", "1", "--json"])
            .output()
            .unwrap();
        if out.status.success() {
            report = Some(serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap());
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let report = report.expect("robots never reached the server");
    let requests = report["requests"].as_u64().unwrap() as usize;
    assert!(requests >= 2, "{report}");
    assert_eq!(
        report["ok"].as_u64().unwrap() as usize,
        requests,
        "{report}"
    );
    assert!(
        report["latency"]["p99_ms"].as_f64().unwrap()
            >= report["latency"]["p50_ms"].as_f64().unwrap()
    );

    // Robot 0 replays the first non-empty eval sequence from its start, cycling.
    let ds = Dataset::open(&data).unwrap();
    let seq = ds
        .splits
        .eval
        .iter()
        .filter_map(|n| ds.sequence(n))
        .find(|s| !s.samples.is_empty())
        .unwrap();
    let p = Predictor::from_bytes(&bytes, &Device::Cpu).unwrap();
    let pp = &p.config().preprocess;
    let mut pairs = Vec::new();
    for k in 0..requests {
        let s = &seq.samples[k % seq.samples.len()];
        let img =
            decode_image(&std::fs::read(&s.image).unwrap(), None, &Default::default()).unwrap();
        let scan = LaserScan::read_file(&s.scan).unwrap();
        // The robots send millimetre ranges by default: round like the wire does.
        let wire = fusionloc::proto::LaserScan::from_sensor(
            &scan,
            fusionloc::proto::RangeEncoding::Millimetres,
        )
        .to_sensor()
        .unwrap();
        let sample = PreparedSample {
            image: pp.prepare_image(&img).unwrap(),
            points: pp.prepare_scan(&wire).unwrap(),
        };
        pairs.push((p.predict(&[sample]).unwrap()[0], s.pose));
    }
    let want = summarize_pose_errors(&pairs);
    let got = &report["pose_error"];
    assert_eq!(got["count"].as_u64().unwrap() as usize, requests);
    for (k, v) in [
        ("median_position_m", want.median_position_m),
        ("mean_position_m", want.mean_position_m),
        ("median_orientation_deg", want.median_orientation_deg),
        ("mean_orientation_deg", want.mean_orientation_deg),
    ] {
        assert!(
            (got[k].as_f64().unwrap() - v).abs() < 1e-4,
            "{k}: {} vs {v}",
            got[k]
        );
    }
}
