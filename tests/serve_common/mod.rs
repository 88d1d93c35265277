//! Shared helpers of the serve_* integration tests: a small deterministic
//! backend, inputs, and a real server on an ephemeral loopback port.
#![allow(dead_code)]

use fusionloc::model::preprocess::{InputSpec, PreparedSample, PreprocessConfig};
use fusionloc::proto::{self, RangeEncoding, RelocalizeRequest};
use fusionloc::sensor::{LaserScan, Pose2};
use fusionloc::serve::{
    ActiveModel, BackendError, BatchConfig, Limits, PoseBackend, Server, Service, ZenohSettings,
};
use parking_lot::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// A request for `image` (encoded as `fmt`) and `scan` (ranges in metres),
/// request id 7.
pub fn request(image: Vec<u8>, fmt: proto::ImageFormat, scan: &LaserScan) -> RelocalizeRequest {
    RelocalizeRequest {
        request_id: 7,
        image: Some(proto::Image {
            format: fmt as i32,
            data: image,
        }),
        scan: Some(proto::LaserScan::from_sensor(scan, RangeEncoding::Metres)),
        ..Default::default()
    }
}

/// Picks a free loopback TCP port (bind to :0, read it, drop the listener).
pub fn free_endpoint() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = l.local_addr().unwrap().port();
    drop(l);
    format!("tcp/127.0.0.1:{port}")
}

pub fn small_preprocess() -> PreprocessConfig {
    PreprocessConfig {
        image_size: 16,
        num_points: 32,
        min_valid_points: 4,
        ..Default::default()
    }
}

/// pose = (mean point x + offset, mean point y, mean image value): a real
/// computation on each sample, so answers can be matched to requests.
pub fn reference_pose(s: &PreparedSample, offset: f64) -> Pose2 {
    let n = (s.points.len() / 2) as f64;
    let mx: f64 = s.points.chunks(2).map(|p| p[0] as f64).sum::<f64>() / n;
    let my: f64 = s.points.chunks(2).map(|p| p[1] as f64).sum::<f64>() / n;
    let mi: f64 = s.image.iter().map(|&v| v as f64).sum::<f64>() / s.image.len() as f64;
    Pose2::new(mx + offset, my, mi)
}

/// A deterministic backend. With a gate, each `infer` call first waits for
/// one `()` on the gate (the test releases batches one at a time).
pub struct TestBackend {
    pub inputs: InputSpec,
    pub offset: f64,
    pub gate: Mutex<Option<std::sync::mpsc::Receiver<()>>>,
    pub calls: AtomicUsize,
    pub samples: AtomicUsize,
    /// Samples of `infer` calls started (counted before the gate).
    pub entered_samples: AtomicUsize,
}

impl TestBackend {
    pub fn new(offset: f64) -> Arc<Self> {
        Arc::new(Self {
            inputs: InputSpec::both(small_preprocess()),
            offset,
            gate: Mutex::new(None),
            calls: AtomicUsize::new(0),
            samples: AtomicUsize::new(0),
            entered_samples: AtomicUsize::new(0),
        })
    }

    /// A backend whose forward passes wait for the returned sender.
    pub fn gated(offset: f64) -> (Arc<Self>, std::sync::mpsc::Sender<()>) {
        let (tx, rx) = std::sync::mpsc::channel();
        let b = Self::new(offset);
        *b.gate.lock() = Some(rx);
        (b, tx)
    }
}

impl PoseBackend for TestBackend {
    fn inputs(&self) -> &InputSpec {
        &self.inputs
    }

    fn infer(&self, batch: &[PreparedSample]) -> Result<Vec<Pose2>, BackendError> {
        self.entered_samples
            .fetch_add(batch.len(), Ordering::SeqCst);
        if let Some(rx) = &*self.gate.lock() {
            rx.recv_timeout(Duration::from_secs(30))
                .map_err(|_| BackendError::Inference("gate never opened".into()))?;
        }
        self.calls.fetch_add(1, Ordering::SeqCst);
        self.samples.fetch_add(batch.len(), Ordering::SeqCst);
        Ok(batch
            .iter()
            .map(|s| reference_pose(s, self.offset))
            .collect())
    }
}

/// A PNG with a seed-dependent gradient.
pub fn png(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x as u8).wrapping_mul(7).wrapping_add(seed),
            (y as u8).wrapping_mul(5),
            seed.wrapping_mul(31),
        ])
    });
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

pub fn jpeg(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x as u8).wrapping_add(seed), (y as u8).wrapping_mul(3), 90])
    });
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(
            &mut std::io::Cursor::new(&mut out),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
    out
}

/// A 360-beam scan of a seed-dependent room.
pub fn scan(seed: u32) -> LaserScan {
    let ranges = (0..360)
        .map(|i| 1.0 + ((i * 7 + seed * 13) % 50) as f32 * 0.1)
        .collect();
    LaserScan {
        angle_min: -std::f32::consts::PI,
        angle_increment: 1f32.to_radians(),
        range_min: 0.1,
        range_max: 12.0,
        ranges,
    }
}

/// The pose the server must answer for these inputs with `TestBackend(offset)`.
pub fn expected_pose(image: &[u8], scan: &LaserScan, offset: f64) -> Pose2 {
    let cfg = small_preprocess();
    let img = fusionloc::sensor::decode_image(image, None, &Default::default()).unwrap();
    reference_pose(&cfg.prepare(&img, scan).unwrap(), offset)
}

pub struct TestServer {
    pub server: Server,
    pub endpoint: String,
}

impl TestServer {
    pub fn service(&self) -> &Arc<Service> {
        self.server.service()
    }
}

/// Starts a server on a free loopback port, serving `sites` (a backend, or
/// `None` for a site without a model; model version `v1`).
pub async fn start_server(
    sites: Vec<(&str, Option<Arc<dyn PoseBackend>>)>,
    batching: BatchConfig,
    limits: Limits,
) -> TestServer {
    let service = Service::new(batching, limits.clone(), 2).unwrap();
    for (name, backend) in sites {
        let site = service.add_site(name, None).unwrap();
        if let Some(b) = backend {
            site.activate(ActiveModel::new("v1", b));
        }
    }
    // Bind may race with another test taking the same port: retry.
    for _ in 0..5 {
        let endpoint = free_endpoint();
        let settings = ZenohSettings {
            listen: vec![endpoint.clone()],
            ..Default::default()
        };
        let cfg = fusionloc::serve::server_zenoh_config(&settings, &limits).unwrap();
        match Server::start(service.clone(), cfg, Some("test-server".into())).await {
            Ok(server) => return TestServer { server, endpoint },
            Err(e) => eprintln!("server start failed, retrying: {e}"),
        }
    }
    panic!("cannot start a server");
}

/// A server with the one site `cafe`, served by `TestBackend::new(0.0)`, with
/// default batching and limits.
pub async fn start_cafe() -> TestServer {
    let b: Arc<dyn PoseBackend> = TestBackend::new(0.0);
    start_server(
        vec![("cafe", Some(b))],
        BatchConfig::default(),
        Limits::default(),
    )
    .await
}

/// A client connected to `endpoint` that has seen the server's token.
pub async fn robot(endpoint: &str, site: &str, robot: &str) -> fusionloc::client::RobotClient {
    let c = fusionloc::client::RobotClient::connect(&[endpoint.to_string()], site, robot)
        .await
        .unwrap();
    c.wait_for_server(Duration::from_secs(10)).await.unwrap();
    c
}

/// The body of a GET of `url` as text (panics on a transport error).
pub async fn get_text(http: &reqwest::Client, url: impl reqwest::IntoUrl) -> String {
    http.get(url).send().await.unwrap().text().await.unwrap()
}

/// The body of a GET of `url` as JSON (panics on a transport or parse error).
pub async fn get_json(http: &reqwest::Client, url: impl reqwest::IntoUrl) -> serde_json::Value {
    http.get(url).send().await.unwrap().json().await.unwrap()
}

/// Runs a test body with an overall time bound.
pub async fn bounded<F: std::future::Future<Output = ()>>(f: F) {
    tokio::time::timeout(Duration::from_secs(120), f)
        .await
        .expect("test took longer than 120 s");
}

pub fn assert_pose_eq(a: &Pose2, b: &Pose2) {
    assert!(
        (a.x - b.x).abs() < 1e-9 && (a.y - b.y).abs() < 1e-9 && (a.theta - b.theta).abs() < 1e-9,
        "{a:?} != {b:?}"
    );
}

/// Publishes a fresh pair on a simulated ROS 2 robot, scan then image (a
/// PNG from `seed`), both stamped now; returns the stamp.
pub async fn publish_ros2_pair(robot: &fusionloc::client::ros2::SimRobot, seed: u8) -> i64 {
    let t = fusionloc::client::ros2::now_ns();
    robot.publish_scan(t, &scan(seed as u32)).await.unwrap();
    robot
        .publish_image(t, &png(40, 30, seed), fusionloc::sensor::ImageFormat::Png)
        .await
        .unwrap();
    t
}

/// Calls the robot's Trigger service, which must succeed, and returns the
/// pose that came on initialpose for the pair stamped `stamp`.
pub async fn relocalize_ros2(
    robot: &fusionloc::client::ros2::SimRobot,
    stamp: i64,
) -> fusionloc::client::ros2::ReceivedPose {
    let t = Duration::from_secs(15);
    let a = robot.call_relocalize(t).await.unwrap();
    assert!(a.response.success, "{}", a.response.message);
    let ip = robot
        .next_initialpose(t)
        .await
        .expect("a pose on initialpose");
    assert_eq!(
        ip.msg.header.stamp,
        fusionloc::ros::msg::Time::from_nanos(stamp)
    );
    ip
}

/// A tiny simulated set01 and an untrained small FusionLoc model in `dir`.
pub fn dataset_and_model(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let data = dir.join("set01");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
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
    let cfg = fusionloc::model::ModelConfig::tiny(fusionloc::model::Variant::FusionLoc, 32, 64);
    let (vm, _, _) = fusionloc::model::build_model(&cfg, 2, &candle_core::Device::Cpu).unwrap();
    let model = dir.join("m.safetensors");
    std::fs::write(&model, fusionloc::model::model_to_bytes(&vm, &cfg).unwrap()).unwrap();
    (data, model)
}

/// A child process, killed when dropped.
pub struct Child(pub std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Child {
    /// SIGINT, then what the process wrote on stderr.
    pub fn stop(mut self) -> String {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.0.id() as i32, libc::SIGINT);
        }
        let mut err = String::new();
        if let Some(mut e) = self.0.stderr.take() {
            use std::io::Read;
            let _ = e.read_to_string(&mut err);
        }
        err
    }
}

/// A protobuf response and the service's reply it came from (hold it as the
/// endpoint does, until the response is "sent").
pub struct ProtoReply {
    pub response: fusionloc::proto::RelocalizeResponse,
    _reply: fusionloc::serve::Reply,
}

/// Hands protobuf request bytes to the service core as the Zenoh endpoint
/// does, and encodes its answer as the endpoint would.
pub async fn relocalize_bytes(
    service: &fusionloc::serve::Service,
    payload: &[u8],
    site: &str,
    robot: &str,
) -> ProtoReply {
    use fusionloc::serve::wire;
    let reply = service
        .relocalize(wire::ProtoRequest(payload), site, robot)
        .await;
    ProtoReply {
        response: wire::response(&reply.answer, site, robot),
        _reply: reply,
    }
}

/// The config of a `fusionloc serve --registry DIR --zenoh-listen ENDPOINT
/// --no-admin` (for `serve::App::start`); callers change what their test is about.
pub fn registry_server_config(
    registry: &std::path::Path,
    endpoint: &str,
) -> fusionloc::serve::ServeConfig {
    fusionloc::serve::ServeConfig {
        registry: fusionloc::registry::Location::Local(registry.to_path_buf()),
        preprocess_threads: 2,
        zenoh: ZenohSettings {
            listen: vec![endpoint.to_string()],
            ..Default::default()
        },
        admin: fusionloc::serve::AdminSettings {
            listen: String::new(),
            ..Default::default()
        },
        ..Default::default()
    }
}
