//! Hardening against a hostile client (issue 13): each test is one defect an
//! outside client found, run with small numbers and lowered limits.

mod serve_common;

use fusionloc::proto::{self, Status};
use fusionloc::registry::Registry;
use fusionloc::serve::admin::{self, AdminConfig, AdminState, HttpLimits};
use fusionloc::serve::{
    ActiveModel, BackendError, BatchConfig, Limits, LoadedModel, ModelLoader, ModelManager,
    ModelSummary, ModelVersion, Models, PoseBackend, PredictorLoader, Service, ZenohSettings,
};
use parking_lot::Mutex;
use prost::Message;
use serve_common::*;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Loads any bytes as a [`TestBackend`] (the registry tests store no real models).
struct TestLoader;

impl ModelLoader for TestLoader {
    fn load(&self, _bytes: &[u8]) -> Result<LoadedModel, BackendError> {
        Ok(LoadedModel {
            backend: TestBackend::new(0.0),
            summary: ModelSummary {
                config: serde_json::json!({}),
                training: None,
                site_id: None,
            },
        })
    }
}

/// The model lifecycle over the registry in `dir`, with `loader`.
fn manager(dir: &std::path::Path, loader: Arc<dyn ModelLoader>) -> Arc<ModelManager> {
    let service = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
    Arc::new(ModelManager::new(
        Registry::open(dir).unwrap(),
        service,
        loader,
        Box::new(|_: &str| BatchConfig::default()),
    ))
}

/// A one-worker service whose site `cafe` is served by `TestBackend::new(0.0)`.
fn cafe_service(limits: Limits) -> Arc<Service> {
    let service = Service::new(BatchConfig::default(), limits, 1).unwrap();
    let b: Arc<dyn PoseBackend> = TestBackend::new(0.0);
    service
        .add_site("cafe", None)
        .unwrap()
        .activate(ActiveModel::new("v1", b));
    service
}

/// Admin state over a [`manager`] in `dir` that loads real models on the CPU.
fn cpu_admin(dir: &std::path::Path, config: AdminConfig) -> AdminState {
    AdminState::new(manager(dir, Arc::new(PredictorLoader::cpu())), config)
}

/// Serves `state` with the admin server on a free loopback port; returns the
/// base URL and the address.
async fn start_admin(state: AdminState, limits: HttpLimits) -> (String, std::net::SocketAddr) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let counters = state.http.clone();
    let app = admin::router(state);
    tokio::spawn(admin::http::serve(
        listener,
        app,
        limits,
        counters,
        std::future::pending(),
    ));
    (format!("http://{addr}"), addr)
}

fn tiny_model(seed: u64) -> Vec<u8> {
    use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Variant};
    let cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let (vm, _, _) = build_model(&cfg, seed, &candle_core::Device::Cpu).unwrap();
    model_to_bytes(&vm, &cfg).unwrap()
}

fn is_problem(r: &reqwest::Response) -> bool {
    r.headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v == "application/problem+json")
}

// (4) A JPEG with valid headers and no or partial scan data gets UNDECODABLE_IMAGE.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn truncated_jpeg_is_undecodable_image() {
    bounded(async {
        let service = cafe_service(Limits::default());
        let full = jpeg(64, 64, 1);
        let sos = full.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
        let data = sos + 2 + u16::from_be_bytes([full[sos + 2], full[sos + 3]]) as usize;
        let s = scan(1);
        let ok = relocalize_bytes(
            &service,
            &request(full.clone(), proto::ImageFormat::Jpeg, &s).encode_to_vec(),
            "cafe",
            "r1",
        )
        .await;
        assert_eq!(ok.response.status(), Status::Ok, "{}", ok.response.message);
        for cut in [data, data + (full.len() - data) / 2] {
            let r = relocalize_bytes(
                &service,
                &request(full[..cut].to_vec(), proto::ImageFormat::Jpeg, &s).encode_to_vec(),
                "cafe",
                "r1",
            )
            .await;
            assert_eq!(
                r.response.status(),
                Status::UndecodableImage,
                "cut at {cut} of {}: {}",
                full.len(),
                r.response.message
            );
        }
    })
    .await;
}

// (5) A site whose active version is corrupt, or with versions but none
// active, answers NO_ACTIVE_MODEL; /readyz is 503 for the corrupt one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corrupt_or_missing_active_version_is_no_active_model_and_not_ready() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let mut reg = Registry::open(dir.path()).unwrap();
        for site in ["bad", "idle", "good"] {
            reg.put(site, site.as_bytes(), "t", serde_json::json!({}), None)
                .unwrap();
        }
        reg.activate("bad", 1).unwrap();
        reg.activate("good", 1).unwrap();
        drop(reg);
        std::fs::write(dir.path().join("bad/versions/000001.safetensors"), b"bax").unwrap();
        let m = manager(dir.path(), Arc::new(TestLoader));
        let failed = m.load_active();
        assert!(failed.iter().any(|(s, _)| s == "bad"), "{failed:?}");
        let service = m.service().clone();
        let payload = request(png(20, 20, 1), proto::ImageFormat::Png, &scan(1)).encode_to_vec();
        for (site, want) in [
            ("bad", Status::NoActiveModel),
            ("idle", Status::NoActiveModel),
            ("good", Status::Ok),
            ("nowhere", Status::UnknownSite),
        ] {
            let r = relocalize_bytes(&service, &payload, site, "r1").await;
            assert_eq!(r.response.status(), want, "{site}: {}", r.response.message);
        }

        let state = AdminState::new(m, AdminConfig::default());
        let (url, _) = start_admin(state, HttpLimits::default()).await;
        let r = reqwest::get(format!("{url}/readyz")).await.unwrap();
        assert_eq!(r.status().as_u16(), 503);
        let v: serde_json::Value = r.json().await.unwrap();
        assert_eq!(v["not_ready"], serde_json::json!(["bad"]), "{v}");
        // The problem in typed fields, one entry for the version.
        let problems = v["problems"].as_array().unwrap();
        assert_eq!(problems.len(), 1, "{v}");
        let p = &problems[0];
        assert_eq!(
            (
                &p["site"],
                &p["version"],
                &p["state"],
                &p["recorded_active"]
            ),
            (
                &serde_json::json!("bad"),
                &serde_json::json!(1),
                &serde_json::json!("corrupt"),
                &serde_json::json!(true)
            ),
            "{v}"
        );
        let reason = p["reason"].as_str().unwrap();
        assert!(!reason.is_empty() && !reason.contains("Some("), "{reason}");
        // The site listing shows every stored version with its state.
        let sites: serde_json::Value = reqwest::get(format!("{url}/v1/sites"))
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let site = |name: &str| {
            sites
                .as_array()
                .unwrap()
                .iter()
                .find(|s| s["site"] == name)
                .cloned()
                .unwrap_or_else(|| panic!("{name} missing: {sites}"))
        };
        let bad = site("bad");
        assert_eq!(bad["versions"], 0, "{bad}");
        assert_eq!(bad["stored"][0]["version"], 1, "{bad}");
        assert_eq!(bad["stored"][0]["state"], "corrupt", "{bad}");
        assert!(bad["stored"][0]["reason"].as_str().is_some(), "{bad}");
        assert_eq!(site("good")["stored"][0]["state"], "active");
        assert_eq!(site("idle")["stored"][0]["state"], "inactive");
    })
    .await;
}

// (7) Error bodies are application/problem+json, also axum's own rejections.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_admin_error_is_problem_json() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let state = cpu_admin(dir.path(), AdminConfig::default());
        let (url, _) = start_admin(state, HttpLimits::default()).await;
        let http = reqwest::Client::new();
        let cases = [
            (http.get(format!("{url}/v1/sites/a/models/notanumber")), 400),
            (
                http.post(format!("{url}/v1/sites/a/models?activate=maybe")),
                400,
            ),
            (http.get(format!("{url}/no/such/path")), 404),
            (http.delete(format!("{url}/healthz")), 405),
            (http.get(format!("{url}/v1/sites/a/models")), 404),
        ];
        for (req, code) in cases {
            let r = req.send().await.unwrap();
            assert_eq!(r.status().as_u16(), code);
            assert!(is_problem(&r), "{:?}", r.headers());
            let p: serde_json::Value = r.json().await.unwrap();
            assert_eq!(p["status"], code);
            assert!(p["detail"].as_str().is_some_and(|d| !d.is_empty()), "{p}");
        }
    })
    .await;
}

/// Reads until EOF or `within`; true when the server closed the connection.
async fn closed_within(s: &mut tokio::net::TcpStream, within: Duration) -> (bool, Vec<u8>) {
    let mut got = Vec::new();
    let mut buf = [0u8; 1024];
    let r = tokio::time::timeout(within, async {
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => got.extend_from_slice(&buf[..n]),
            }
        }
    })
    .await;
    (r.is_ok(), got)
}

// A 500 MiB upload of bytes that are no safetensors file is refused (422)
// after its first chunk, not after it has all arrived: the server answers
// while the client is still sending, and keeps no file.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_of_random_bytes_is_refused_at_its_first_bytes() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let state = cpu_admin(dir.path(), AdminConfig::default());
        let (_url, addr) = start_admin(state, HttpLimits::default()).await;
        let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
        c.write_all(
            b"POST /v1/sites/cafe/models HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\nContent-Length: 524288000\r\n\r\n",
        )
        .await
        .unwrap();
        // 64 KiB of the 500 MiB announced, then nothing more.
        c.write_all(&[0xab; 65536]).await.unwrap();
        let (_, reply) = closed_within(&mut c, Duration::from_secs(5)).await;
        let text = String::from_utf8_lossy(&reply);
        assert!(text.starts_with("HTTP/1.1 422"), "{text}");
        assert!(text.contains("not a safetensors file"), "{text}");
        let incoming = dir.path().join(fusionloc::registry::INCOMING_DIR);
        let left = std::fs::read_dir(&incoming).map(|d| d.count()).unwrap_or(0);
        assert_eq!(left, 0, "no temporary file left");
    })
    .await;
}

// A client that sends requests and never reads the responses holds a
// connection only for the write timeout: the server closes it, with most of
// the responses never written, instead of waiting on it for ever.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_never_reads_is_cut_off_after_the_write_timeout() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let state = cpu_admin(dir.path(), AdminConfig::default());
        let limits = HttpLimits {
            write_timeout: Duration::from_millis(300),
            ..Default::default()
        };
        let (url, addr) = start_admin(state, limits).await;
        let one = reqwest::get(format!("{url}/openapi.json"))
            .await
            .unwrap()
            .bytes()
            .await
            .unwrap()
            .len();
        // Enough pipelined requests that their responses overflow every
        // socket buffer on the way (the client's receive buffer is small).
        const N: usize = 2_000;
        let sock = tokio::net::TcpSocket::new_v4().unwrap();
        sock.set_recv_buffer_size(4096).unwrap();
        let mut c = sock.connect(addr).await.unwrap();
        let req = b"GET /openapi.json HTTP/1.1\r\nHost: x\r\n\r\n";
        let all: Vec<u8> = req.iter().copied().cycle().take(req.len() * N).collect();
        // The server may stop reading once it is stuck writing: send what it takes.
        let _ = tokio::time::timeout(Duration::from_secs(2), c.write_all(&all)).await;
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let (closed, got) = closed_within(&mut c, Duration::from_secs(10)).await;
        let responses = String::from_utf8_lossy(&got)
            .matches("HTTP/1.1 200")
            .count();
        assert!(closed, "the connection is still open");
        assert!(
            responses < N,
            "{responses} of {N} responses ({one} bytes each) arrived: no write timeout"
        );
        // The server itself is fine.
        assert_eq!(
            reqwest::get(format!("{url}/healthz"))
                .await
                .unwrap()
                .status(),
            200
        );
    })
    .await;
}

// (3) Idle and half-sent-header connections are closed after the header read
// timeout; beyond the connection limit new ones get 503 at once, and once the
// idle ones are gone /healthz answers again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_and_slow_connections_are_closed_and_the_limit_holds() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let state = cpu_admin(dir.path(), AdminConfig::default());
        let limits = HttpLimits {
            header_read_timeout: Duration::from_millis(400),
            max_connections: 4,
            ..Default::default()
        };
        let counters = state.http.clone();
        let (url, addr) = start_admin(state, limits).await;
        let mut held = Vec::new();
        for i in 0..4 {
            let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
            if i % 2 == 1 {
                s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                    .await
                    .unwrap();
            }
            held.push(s);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        // The fifth is refused at once, with a problem document.
        let mut extra = tokio::net::TcpStream::connect(addr).await.unwrap();
        let (closed, body) = closed_within(&mut extra, Duration::from_secs(5)).await;
        let text = String::from_utf8_lossy(&body);
        assert!(closed && text.starts_with("HTTP/1.1 503"), "{text}");
        assert!(text.contains("application/problem+json"), "{text}");
        // The idle and the half-sent ones are closed by the server.
        for (i, s) in held.iter_mut().enumerate() {
            let (closed, _) = closed_within(s, Duration::from_secs(5)).await;
            assert!(closed, "connection {i} still open after the header timeout");
        }
        let r = reqwest::get(format!("{url}/healthz")).await.unwrap();
        assert_eq!(r.status().as_u16(), 200);
        let refused = counters
            .refused_connections
            .load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(refused, 1);
    })
    .await;
}

// (3) A half-sent upload body times out (408), a second upload while one is
// running is refused (429), nothing is left in the incoming folder, and a
// streamed upload is stored byte for byte.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_upload_times_out_and_concurrent_uploads_are_capped() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let state = cpu_admin(
            dir.path(),
            AdminConfig {
                max_concurrent_uploads: 1,
                body_idle_timeout: Duration::from_millis(500),
                ..Default::default()
            },
        );
        let (url, addr) = start_admin(state, HttpLimits::default()).await;
        let mut slow = tokio::net::TcpStream::connect(addr).await.unwrap();
        slow.write_all(
            b"POST /v1/sites/cafe/models HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\nContent-Length: 100000\r\n\r\n\x02\0\0\0\0\0\0\0{}",
        )
        .await
        .unwrap();
        tokio::time::sleep(Duration::from_millis(150)).await;
        let model = tiny_model(1);
        let http = reqwest::Client::new();
        let r = http
            .post(format!("{url}/v1/sites/cafe/models"))
            .body(model.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 429);
        assert!(is_problem(&r));
        let (_, reply) = closed_within(&mut slow, Duration::from_secs(5)).await;
        let text = String::from_utf8_lossy(&reply);
        assert!(text.starts_with("HTTP/1.1 408"), "{text}");
        let incoming = dir.path().join(fusionloc::registry::INCOMING_DIR);
        let left = std::fs::read_dir(&incoming).map(|d| d.count()).unwrap_or(0);
        assert_eq!(left, 0, "temporary upload files left behind");
        // Now the slot is free: a multipart upload streams and is stored.
        let mut form = b"--XyZ\r\nContent-Disposition: form-data; name=\"model\"; filename=\"m.safetensors\"\r\nContent-Type: application/octet-stream\r\n\r\n".to_vec();
        form.extend_from_slice(&model);
        form.extend_from_slice(b"\r\n--XyZ--\r\n");
        let r = http
            .post(format!("{url}/v1/sites/cafe/models"))
            .header("content-type", "multipart/form-data; boundary=XyZ")
            .body(form)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 201, "{:?}", r.text().await);
        let stored = std::fs::read(dir.path().join("cafe/versions/000001.safetensors")).unwrap();
        assert_eq!(stored, model);
    })
    .await;
}

// (7) An upload with activate=true that died between store and activate:
// the retry with the same bytes activates the stored version instead of
// storing a second copy; repeating it again changes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retried_upload_with_activate_is_idempotent() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let model = tiny_model(2);
        let mut reg = Registry::open(dir.path()).unwrap();
        // What a crash after `put` and before `activate` leaves.
        reg.put("cafe", &model, "ops", serde_json::json!({}), None)
            .unwrap();
        drop(reg);
        let m = manager(dir.path(), Arc::new(PredictorLoader::cpu()));
        let state = AdminState::new(m.clone(), AdminConfig::default());
        let (url, _) = start_admin(state, HttpLimits::default()).await;
        let http = reqwest::Client::new();
        for _ in 0..2 {
            let r = http
                .post(format!("{url}/v1/sites/cafe/models?activate=true"))
                .body(model.clone())
                .send()
                .await
                .unwrap();
            assert_eq!(r.status().as_u16(), 200);
            let v: serde_json::Value = r.json().await.unwrap();
            assert_eq!(
                (v["version"].as_u64(), v["active"].as_bool()),
                (Some(1), Some(true)),
                "{v}"
            );
        }
        assert_eq!(m.versions("cafe").unwrap().len(), 1);
        assert_eq!(m.active_version("cafe"), Some(1));
        let served = m.service().site("cafe").unwrap().active_model().unwrap();
        assert_eq!(
            served.version,
            ModelVersion::Stored(1),
            "the stored version is served"
        );
        // Different bytes are a new version as before.
        let r = http
            .post(format!("{url}/v1/sites/cafe/models"))
            .body(tiny_model(3))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 201);
    })
    .await;
}

// (1) The crafted model is refused with 422 and a reason, and the server lives on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn crafted_model_gets_422_with_a_reason() {
    bounded(async {
        use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Variant};
        let cfg = ModelConfig::tiny(Variant::PointLoc, 32, 64);
        let (vm, _, _) = build_model(&cfg, 1, &candle_core::Device::Cpu).unwrap();
        let good = model_to_bytes(&vm, &cfg).unwrap();
        // Same tensors, metadata asking for 16,384 centroids x 1,024 neighbours over 65,536 points.
        let (_, meta) = safetensors::SafeTensors::read_metadata(&good).unwrap();
        let mut md = meta.metadata().clone().unwrap();
        let mut j: serde_json::Value = serde_json::from_str(&md["fusionloc.config"]).unwrap();
        j["preprocess"]["num_points"] = 65_536.into();
        j["sa"][0]["npoint"] = 16_384.into();
        j["sa"][0]["nsample"] = 1024.into();
        md.insert("fusionloc.config".into(), j.to_string());
        let tensors =
            candle_core::safetensors::load_buffer(&good, &candle_core::Device::Cpu).unwrap();
        let attack = safetensors::serialize(
            tensors.iter().map(|(k, v)| (k.clone(), v.clone())),
            Some(md),
        )
        .unwrap();

        let dir = tempfile::tempdir().unwrap();
        let state = cpu_admin(dir.path(), AdminConfig::default());
        let (url, _) = start_admin(state, HttpLimits::default()).await;
        let r = reqwest::Client::new()
            .post(format!("{url}/v1/sites/cafe/models"))
            .body(attack)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 422);
        let p: serde_json::Value = r.json().await.unwrap();
        assert!(p["detail"].as_str().unwrap().contains("num_points"), "{p}");
        let r = reqwest::get(format!("{url}/healthz")).await.unwrap();
        assert_eq!(r.status().as_u16(), 200);
    })
    .await;
}

// (7) Per-robot rate limit: a flooding robot gets OVERLOADED, another robot is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flooding_robot_is_rate_limited_and_others_are_served() {
    bounded(async {
        let limits = Limits {
            robot_rate: 5.0,
            robot_burst: 3,
            ..Default::default()
        };
        let service = cafe_service(limits);
        let payload = request(png(20, 20, 1), proto::ImageFormat::Png, &scan(1)).encode_to_vec();
        let mut limited = 0;
        for _ in 0..30 {
            let r = relocalize_bytes(&service, &payload, "cafe", "flood").await;
            if r.response.status() == Status::Overloaded {
                assert!(
                    r.response.message.contains("requests/s"),
                    "{}",
                    r.response.message
                );
                limited += 1;
            }
        }
        assert!(limited >= 25, "only {limited} of 30 limited");
        let r = relocalize_bytes(&service, &payload, "cafe", "calm").await;
        assert_eq!(r.response.status(), Status::Ok);
    })
    .await;
}

// (6) Many large PNGs for one site do not hold up another site's request:
// it is preprocessed after at most the flood's share of the pool.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_sites_big_images_do_not_starve_another_site() {
    bounded(async {
        let service = Service::new(BatchConfig::default(), Limits::default(), 2).unwrap();
        for site in ["busy", "quiet"] {
            let b: Arc<dyn PoseBackend> = TestBackend::new(0.0);
            service
                .add_site(site, None)
                .unwrap()
                .activate(ActiveModel::new("v1", b));
        }
        let big = Arc::new(
            request(png(1024, 1024, 5), proto::ImageFormat::Png, &scan(2)).encode_to_vec(),
        );
        let done = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let n = 24;
        let mut flood = Vec::new();
        for k in 0..n {
            let (svc, big, done) = (service.clone(), big.clone(), done.clone());
            flood.push(tokio::spawn(async move {
                let r = relocalize_bytes(&svc, &big, "busy", &format!("r{k}")).await;
                done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                r.response.status()
            }));
        }
        tokio::time::sleep(Duration::from_millis(30)).await;
        let small = request(png(32, 32, 1), proto::ImageFormat::Png, &scan(1)).encode_to_vec();
        let r = relocalize_bytes(&service, &small, "quiet", "q1").await;
        let busy_done = done.load(std::sync::atomic::Ordering::SeqCst);
        assert_eq!(r.response.status(), Status::Ok);
        for f in flood {
            assert_eq!(f.await.unwrap(), Status::Ok);
        }
        assert!(
            busy_done < n / 2,
            "the quiet site waited for {busy_done} of the busy site's {n} images"
        );
    })
    .await;
}

/// A server whose listening socket has a tiny send buffer (so a robot that
/// does not read fills it quickly).
async fn start_small_buffer_server(service: Arc<Service>) -> (fusionloc::serve::Server, String) {
    for _ in 0..5 {
        let endpoint = free_endpoint();
        let settings = ZenohSettings {
            listen: vec![format!("{endpoint}#so_sndbuf=4096")],
            ..Default::default()
        };
        let cfg = fusionloc::serve::server_zenoh_config(&settings, service.limits()).unwrap();
        match fusionloc::serve::Server::start(service.clone(), cfg, Some("hard".into())).await {
            Ok(s) => return (s, endpoint),
            Err(e) => eprintln!("retrying server start: {e}"),
        }
    }
    panic!("cannot start a server");
}

// (2) A robot that subscribes to its pose key but never reads, while it sends
// many requests, does not stall other robots.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_that_does_not_read_does_not_block_the_others() {
    bounded(async {
        let limits = Limits {
            max_queued_replies_per_robot: 4,
            ..Default::default()
        };
        let service = cafe_service(limits);
        let (server, endpoint) = start_small_buffer_server(service.clone()).await;

        // The stuck robot: its pose callback blocks (until the test ends).
        let mut c = zenoh::Config::default();
        c.insert_json5("mode", "\"client\"").unwrap();
        c.insert_json5(
            "connect/endpoints",
            &serde_json::json!([format!("{endpoint}#so_rcvbuf=4096")]).to_string(),
        )
        .unwrap();
        c.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        let stuck = zenoh::open(c).await.unwrap();
        let (release, gate) = std::sync::mpsc::channel::<()>();
        let gate = Arc::new(std::sync::Mutex::new(gate));
        let g = gate.clone();
        let _sub = stuck
            .declare_subscriber("fusionloc/cafe/stuck/pose")
            .callback(move |_| {
                if let Ok(g) = g.lock() {
                    let _ = g.recv_timeout(Duration::from_secs(60));
                }
            })
            .await
            .unwrap();
        let good = robot(&endpoint, "cafe", "good").await;
        let flooder = {
            let stuck = stuck.clone();
            tokio::spawn(async move {
                for _ in 0..200_000 {
                    let _ = stuck
                        .put("fusionloc/cafe/stuck/request", vec![0xFFu8; 8])
                        .await;
                }
            })
        };
        tokio::time::sleep(Duration::from_millis(300)).await;
        let image = png(40, 40, 1);
        let s = scan(1);
        let mut worst = Duration::ZERO;
        for _ in 0..10 {
            let t0 = Instant::now();
            let r = good
                .relocalize(
                    &image,
                    fusionloc::sensor::ImageFormat::Png,
                    &s,
                    Duration::from_secs(3),
                )
                .await;
            assert!(r.is_ok(), "the good robot was not served: {r:?}");
            worst = worst.max(t0.elapsed());
        }
        flooder.await.unwrap();
        let c = server.reply_counters();
        eprintln!(
            "worst good-robot latency {worst:?}; replies sent {}, dropped {}, slow {}",
            c.sent.load(std::sync::atomic::Ordering::Relaxed),
            c.dropped.load(std::sync::atomic::Ordering::Relaxed),
            c.slow.load(std::sync::atomic::Ordering::Relaxed)
        );
        drop(release);
        good.close().await.unwrap();
        let _ = stuck.close().await;
        assert!(server.shutdown(Duration::from_secs(20)).await);
    })
    .await;
}

/// Everything logged in this test binary (WARN and above), once installed.
fn captured_log() -> Arc<Mutex<Vec<u8>>> {
    static LOG: std::sync::OnceLock<Arc<Mutex<Vec<u8>>>> = std::sync::OnceLock::new();
    LOG.get_or_init(|| {
        let buf = Arc::new(Mutex::new(Vec::new()));
        let b = buf.clone();
        let make = move || Capture(b.clone());
        let sub = tracing_subscriber::fmt()
            .with_max_level(tracing::Level::WARN)
            .with_ansi(false)
            .with_writer(make)
            .finish();
        let _ = tracing::subscriber::set_global_default(sub);
        buf
    })
    .clone()
}

struct Capture(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Capture {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

// (7) Requests on keys with oversized ids: the key is truncated in the log
// and the warning is not repeated for every put.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_ids_are_truncated_and_repeated_warnings_limited() {
    bounded(async {
        let log = captured_log();
        let srv = start_cafe().await;
        let c = robot(&srv.endpoint, "cafe", "r1").await;
        let long = "x".repeat(10_000);
        let key = format!("fusionloc/cafe/{long}/request");
        for _ in 0..50 {
            c.session()
                .put(&key, vec![1u8, 2, 3])
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .unwrap();
        }
        // Wait until the server has counted them all.
        let until = Instant::now() + Duration::from_secs(20);
        loop {
            let st = srv.service().stats();
            let n = st
                .iter()
                .find(|s| s.site == fusionloc::serve::UNROUTED)
                .map(|s| s.requests)
                .unwrap_or(0);
            if n >= 50 || Instant::now() > until {
                assert!(n >= 50, "only {n} of 50 bad requests arrived");
                tokio::time::sleep(Duration::from_millis(200)).await;
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let text = String::from_utf8_lossy(&log.lock()).into_owned();
        let lines: Vec<&str> = text.lines().filter(|l| l.contains("invalid key")).collect();
        assert!(!lines.is_empty(), "no warning at all");
        assert!(lines.len() <= 2, "{} warnings for 50 puts", lines.len());
        assert!(lines.iter().all(|l| l.len() < 1000), "{}", lines[0]);
        c.close().await.unwrap();
        assert!(srv.server.shutdown(Duration::from_secs(20)).await);
    })
    .await;
}
