//! The registry on a real S3-compatible server started by the test: the
//! `s3s` protocol layer (SigV4 authentication, the S3 REST/XML API) over
//! `s3s-fs` (objects in a local folder), on a localhost port, reached
//! through object_store's S3 client configured from the `AWS_*` variables.
//!
//! s3s-fs ignores `If-None-Match` / `If-Match`; the registry detects that
//! and refuses to open (versions could collide between servers). The
//! other tests run on s3s-fs with the two preconditions added in front of
//! its PUT (as S3, MinIO and R2 do them), and show that several servers
//! writing one site at once get unique version numbers and lose no
//! activation.

mod serve_common;

use candle_core::Device;
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Variant};
use fusionloc::registry::{Location, Registry, RegistryError};
use fusionloc::sensor::ImageFormat;
use md5::{Digest, Md5};
use s3s::dto::*;
use s3s::{s3_error, S3Request, S3Response, S3Result, S3};
use serve_common::*;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

const KEY_ID: &str = "fleet-test";
const SECRET: &str = "fleet-test-secret";

/// s3s-fs plus conditional PUTs, checked under one lock.
struct ConditionalFs {
    fs: s3s_fs::FileSystem,
    root: PathBuf,
    lock: tokio::sync::Mutex<()>,
}

fn unquote(s: &str) -> &str {
    s.trim().trim_matches('"')
}

#[async_trait::async_trait]
impl S3 for ConditionalFs {
    async fn put_object(
        &self,
        req: S3Request<PutObjectInput>,
    ) -> S3Result<S3Response<PutObjectOutput>> {
        let _g = self.lock.lock().await;
        let path = self.root.join(&req.input.bucket).join(&req.input.key);
        let current = tokio::fs::read(&path)
            .await
            .ok()
            .map(|b| hex::encode(Md5::digest(&b)));
        if req.input.if_none_match.as_deref().map(str::trim) == Some("*") && current.is_some() {
            return Err(s3_error!(PreconditionFailed));
        }
        if let Some(want) = &req.input.if_match {
            if current.as_deref() != Some(unquote(want)) {
                return Err(s3_error!(PreconditionFailed));
            }
        }
        self.fs.put_object(req).await
    }
    async fn get_object(
        &self,
        req: S3Request<GetObjectInput>,
    ) -> S3Result<S3Response<GetObjectOutput>> {
        self.fs.get_object(req).await
    }
    async fn head_object(
        &self,
        req: S3Request<HeadObjectInput>,
    ) -> S3Result<S3Response<HeadObjectOutput>> {
        self.fs.head_object(req).await
    }
    async fn delete_object(
        &self,
        req: S3Request<DeleteObjectInput>,
    ) -> S3Result<S3Response<DeleteObjectOutput>> {
        let _g = self.lock.lock().await;
        self.fs.delete_object(req).await
    }
    async fn list_objects_v2(
        &self,
        req: S3Request<ListObjectsV2Input>,
    ) -> S3Result<S3Response<ListObjectsV2Output>> {
        self.fs.list_objects_v2(req).await
    }
}

/// An S3 server on 127.0.0.1 over `root` (bucket `models` created); its
/// endpoint URL. With `conditional`, PUT honours If-None-Match / If-Match.
async fn start_s3(root: &std::path::Path, conditional: bool) -> String {
    std::fs::create_dir_all(root.join("models")).unwrap();
    let fs = s3s_fs::FileSystem::new(root).unwrap();
    let mut b = if conditional {
        s3s::service::S3ServiceBuilder::new(ConditionalFs {
            fs,
            root: root.to_path_buf(),
            lock: tokio::sync::Mutex::new(()),
        })
    } else {
        s3s::service::S3ServiceBuilder::new(fs)
    };
    b.set_auth(s3s::auth::SimpleAuth::from_single(KEY_ID, SECRET));
    let service = b.build().into_shared();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        loop {
            let Ok((sock, _)) = listener.accept().await else {
                return;
            };
            let svc = service.clone();
            tokio::spawn(async move {
                let io = hyper_util::rt::TokioIo::new(sock);
                let _ = hyper::server::conn::http1::Builder::new()
                    .serve_connection(io, svc)
                    .await;
            });
        }
    });
    format!("http://{addr}")
}

fn s3_client(endpoint: &str) -> Arc<dyn object_store::ObjectStore> {
    Arc::new(
        object_store::aws::AmazonS3Builder::new()
            .with_bucket_name("models")
            .with_region("us-east-1")
            .with_access_key_id(KEY_ID)
            .with_secret_access_key(SECRET)
            .with_endpoint(endpoint)
            .with_allow_http(true)
            .build()
            .unwrap(),
    )
}

fn put(reg: &mut Registry, site: &str, bytes: &[u8]) -> u64 {
    reg.put(site, bytes, "ops", serde_json::json!({}), None)
        .unwrap()
        .version
}

/// Runs blocking registry code off the test's runtime.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    tokio::task::spawn_blocking(f).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_without_conditional_writes_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = start_s3(dir.path(), false).await;
    let store = s3_client(&endpoint);
    let r = blocking(move || Registry::open_store(store, "fleet", "s3://models/fleet")).await;
    assert!(
        matches!(r, Err(RegistryError::NoConditionalWrites(_))),
        "{r:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_registry_on_s3_from_the_environment() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = start_s3(dir.path(), true).await;
    // The usual variables (the only test of this binary that sets them).
    for (k, v) in [
        ("AWS_ACCESS_KEY_ID", KEY_ID),
        ("AWS_SECRET_ACCESS_KEY", SECRET),
        ("AWS_REGION", "us-east-1"),
        ("AWS_ENDPOINT_URL", endpoint.as_str()),
        ("AWS_ALLOW_HTTP", "true"),
    ] {
        std::env::set_var(k, v);
    }
    let location: Location = "s3://models/eu/prod".parse().unwrap();
    let root = dir.path().to_path_buf();
    blocking(move || {
        let mut reg = Registry::open_at(&location).unwrap();
        assert!(reg.sites().is_empty());
        assert_eq!(put(&mut reg, "cafe", b"model one"), 1);
        assert_eq!(put(&mut reg, "cafe", b"model two"), 2);
        reg.activate("cafe", 2).unwrap();
        assert!(matches!(
            reg.delete("cafe", 2),
            Err(RegistryError::VersionActive { .. })
        ));
        reg.delete("cafe", 1).unwrap();
        // The objects are where the docs say, under the prefix.
        let obj = root.join("models/eu/prod/cafe/versions/000002.safetensors");
        assert_eq!(std::fs::read(&obj).unwrap(), b"model two");
        assert!(root.join("models/eu/prod/cafe/site.json").is_file());
        drop(reg);

        // Another server opening the same prefix sees it all.
        let reg = Registry::open_at(&location).unwrap();
        assert!(reg.problems().is_empty(), "{:?}", reg.problems());
        assert_eq!(reg.sites(), vec!["cafe".to_string()]);
        assert_eq!(reg.active("cafe").unwrap().version, 2);
        assert_eq!(reg.read_model("cafe", 2).unwrap(), b"model two");
        // Bytes changed behind the registry's back are never handed out.
        std::fs::write(&obj, b"model 2!!").unwrap();
        assert!(matches!(
            reg.read_model("cafe", 2),
            Err(RegistryError::Corrupt { .. })
        ));
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn servers_writing_one_site_at_once_lose_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = start_s3(dir.path(), true).await;
    const WRITERS: usize = 3;
    const PUTS: usize = 4;
    let store = s3_client(&endpoint);
    blocking(move || {
        let mut first = Registry::open_store(store.clone(), "fleet", "s3://models/fleet").unwrap();
        let v0 = put(&mut first, "cafe", b"base");
        first.activate("cafe", v0).unwrap();
        // Three servers store versions of the same site while a fourth
        // keeps activating: with a lost manifest update an activation
        // would be undone, or two uploads would share a number.
        let mut handles = Vec::new();
        for w in 0..WRITERS {
            let store = store.clone();
            handles.push(std::thread::spawn(move || {
                let mut reg = Registry::open_store(store, "fleet", "s3://models/fleet").unwrap();
                (0..PUTS)
                    .map(|i| {
                        let bytes = format!("writer {w} model {i}");
                        (put(&mut reg, "cafe", bytes.as_bytes()), bytes)
                    })
                    .collect::<Vec<_>>()
            }));
        }
        let mut activated = Vec::new();
        for _ in 0..PUTS * 2 {
            first.refresh_site("cafe").unwrap();
            let newest = first.versions("cafe").unwrap().last().unwrap().version;
            first.activate("cafe", newest).unwrap();
            activated.push(newest);
        }
        let mut stored: Vec<(u64, String)> = handles
            .into_iter()
            .flat_map(|h| h.join().unwrap())
            .collect();
        stored.sort();
        let numbers: Vec<u64> = stored.iter().map(|(v, _)| *v).collect();
        let expected: Vec<u64> = (2..2 + (WRITERS * PUTS) as u64).collect();
        assert_eq!(numbers, expected, "every version got its own number");

        let reg = Registry::open_store(store, "fleet", "s3://models/fleet").unwrap();
        assert!(reg.problems().is_empty(), "{:?}", reg.problems());
        assert_eq!(reg.versions("cafe").unwrap().len(), 1 + WRITERS * PUTS);
        for (v, bytes) in &stored {
            assert_eq!(reg.read_model("cafe", *v).unwrap(), bytes.as_bytes());
        }
        assert_eq!(
            reg.active("cafe").map(|m| m.version),
            activated.last().copied(),
            "the last activation stands"
        );
    })
    .await;
}

struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `fusionloc serve` on the S3 store, lazily loading at most one model;
/// returns the process and its admin URL.
async fn serve_on_s3(s3: &str, zenoh: &str) -> (Child, String) {
    let mut child = Child(
        std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
            .args(["serve", "--zenoh-listen", zenoh, "--stats-interval", "0"])
            .args(["--admin-listen", "127.0.0.1:0", "--admin-token", "t0ken"])
            .args(["--registry", "s3://models/fleet"])
            .args(["--load", "lazy", "--max-loaded-models", "1"])
            .env("AWS_ACCESS_KEY_ID", KEY_ID)
            .env("AWS_SECRET_ACCESS_KEY", SECRET)
            .env("AWS_REGION", "us-east-1")
            .env("AWS_ENDPOINT_URL", s3)
            .env("AWS_ALLOW_HTTP", "true")
            .env("FUSIONLOC_LOG", "warn")
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let stderr = child.0.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(url) = line.split("admin API on ").nth(1) {
                let _ = tx.send(url.trim().to_string());
            }
        }
    });
    let url = blocking(move || rx.recv_timeout(Duration::from_secs(60)).unwrap()).await;
    (child, url)
}

fn model(seed: u64) -> Vec<u8> {
    let cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let (vm, _, _) = build_model(&cfg, seed, &Device::Cpu).unwrap();
    model_to_bytes(&vm, &cfg).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fusionloc_serve_on_s3_loads_lazily_and_a_second_server_sees_the_models() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let s3 = start_s3(dir.path(), true).await;
        let zenoh = free_endpoint();
        let (first, url) = serve_on_s3(&s3, &zenoh).await;
        let http = reqwest::Client::new();
        for (site, seed) in [("cafe", 1), ("deli", 2)] {
            let r = http
                .post(format!("{url}/v1/sites/{site}/models?activate=true"))
                .bearer_auth("t0ken")
                .body(model(seed))
                .send()
                .await
                .unwrap();
            assert!(r.status().is_success(), "{:?}", r.text().await);
        }
        let cafe = robot(&zenoh, "cafe", "r1").await;
        let deli = robot(&zenoh, "deli", "r1").await;
        let (image, s) = (png(40, 40, 3), scan(3));
        // One model in memory: each switch of site is a cold start.
        for _ in 0..2 {
            for c in [&cafe, &deli] {
                let got = c
                    .relocalize(&image, ImageFormat::Png, &s, Duration::from_secs(30))
                    .await
                    .unwrap();
                assert_eq!(got.model_version, "1");
                assert!(got.timings.cold_start > Duration::ZERO, "{got:?}");
            }
        }
        let metrics = get_text(&http, format!("{url}/metrics")).await;
        assert!(metrics.contains("fusionloc_loaded_models 1"), "{metrics}");
        assert!(
            metrics.contains("fusionloc_cold_start_seconds_count 4"),
            "{metrics}"
        );
        cafe.close().await.unwrap();
        deli.close().await.unwrap();
        drop(first);

        // A second server on the same bucket serves what the first stored.
        let zenoh = free_endpoint();
        let (_second, url) = serve_on_s3(&s3, &zenoh).await;
        let sites = get_json(&http, format!("{url}/v1/sites")).await;
        assert_eq!(sites.as_array().map(Vec::len), Some(2), "{sites}");
        let deli = robot(&zenoh, "deli", "r2").await;
        let got = deli
            .relocalize(&image, ImageFormat::Png, &s, Duration::from_secs(30))
            .await
            .unwrap();
        assert_eq!(got.model_version, "1");
        deli.close().await.unwrap();
    })
    .await;
}
