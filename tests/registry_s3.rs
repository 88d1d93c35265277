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

use fusionloc::registry::{Location, Registry, RegistryError};
use md5::{Digest, Md5};
use s3s::dto::*;
use s3s::{s3_error, S3Request, S3Response, S3Result, S3};
use std::path::PathBuf;
use std::sync::Arc;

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
