//! Sharding with replicas and failover, with real processes: a `fusionloc
//! router`, three `fusionloc serve --shard --replicas 2` sharing one
//! registry folder, and 20 robots (2 on each of 10 sites) in this process.
//! One server is killed with SIGKILL under load: every robot keeps getting
//! poses, and with the client's retry policy no request fails. Then a new
//! version activated through one server's admin API is served by the
//! site's owners, and `/v1/sites` names the owners.

mod serve_common;

use candle_core::Device;
use fusionloc::client::{RequestOptions, RetryPolicy, RobotClient};
use fusionloc::model::{build_model, model_to_bytes, ModelConfig, Variant};
use fusionloc::registry::Registry;
use fusionloc::sensor::ImageFormat;
use serve_common::{free_endpoint, png, scan};
use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const SITES: usize = 10;
const ROBOTS_PER_SITE: usize = 2;

/// A child process killed (SIGKILL) and reaped when dropped.
struct Child(std::process::Child);

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fusionloc"));
    c.env("FUSIONLOC_LOG", "info");
    c
}

fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

fn tiny_model(seed: u64) -> Vec<u8> {
    let cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    let (vm, _, _) = build_model(&cfg, seed, &Device::Cpu).unwrap();
    model_to_bytes(&vm, &cfg).unwrap()
}

fn site(i: usize) -> String {
    format!("site-{i}")
}

/// A server's log, for the failure message.
fn log_of(dir: &Path, id: &str) -> String {
    let text = std::fs::read_to_string(dir.join(format!("{id}.log"))).unwrap_or_default();
    let tail: Vec<&str> = text.lines().rev().take(40).collect();
    format!(
        "--- {id} ---\n{}",
        tail.into_iter().rev().collect::<Vec<_>>().join("\n")
    )
}

#[derive(Default)]
struct Counts {
    ok_before: AtomicUsize,
    ok_after: AtomicUsize,
    /// Requests that got no pose after all retries (must stay 0).
    failed: AtomicUsize,
    /// Attempts that failed and were sent again.
    retried: AtomicUsize,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_a_server_under_load_loses_no_request() {
    let dir = tempfile::tempdir().unwrap();
    let registry = dir.path().join("registry");
    let model = tiny_model(1);
    {
        let mut reg = Registry::open(&registry).unwrap();
        for i in 0..SITES {
            let m = reg
                .put(&site(i), &model, "test", serde_json::json!({}), None)
                .unwrap();
            reg.activate(&site(i), m.version).unwrap();
        }
    }

    let router_ep = free_endpoint();
    let mut router = Child(
        bin()
            .args(["router", "--listen", &router_ep])
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // The router accepts connections before anyone joins it.
    let addr = router_ep.trim_start_matches("tcp/").to_string();
    let until = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(&addr).is_err() {
        assert!(
            Instant::now() < until,
            "the router never listened on {addr}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let ids = ["s0", "s1", "s2"];
    let admin: Vec<String> = ids
        .iter()
        .map(|_| format!("127.0.0.1:{}", free_port()))
        .collect();
    let mut servers: Vec<Option<Child>> = Vec::new();
    for (id, admin) in ids.iter().zip(&admin) {
        let log = std::fs::File::create(dir.path().join(format!("{id}.log"))).unwrap();
        servers.push(Some(Child(
            bin()
                .args(["serve", "--shard", "--replicas", "2", "--server-id", id])
                .args(["--zenoh-connect", &router_ep, "--admin-listen", admin])
                .args(["--stats-interval", "0", "--drain-timeout", "2"])
                .arg("--registry")
                .arg(&registry)
                .stdout(Stdio::null())
                .stderr(log)
                .spawn()
                .unwrap(),
        )));
    }
    let logs = || {
        ids.iter()
            .map(|id| log_of(dir.path(), id))
            .collect::<Vec<_>>()
            .join("\n")
    };

    let body = async {
        // The robots, connected to the router only.
        let mut robots = Vec::new();
        for i in 0..SITES * ROBOTS_PER_SITE {
            let c = RobotClient::connect(
                std::slice::from_ref(&router_ep),
                &site(i % SITES),
                &format!("robot-{i}"),
            )
            .await
            .unwrap();
            robots.push(Arc::new(c));
        }
        // All three servers up (their tokens reach the router).
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            let s = robots[0].servers(Duration::from_secs(1)).await.unwrap();
            if s.len() == 3 {
                break;
            }
            assert!(Instant::now() < until, "servers up: {s:?}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let image = Arc::new(png(64, 48, 3));
        let sc = Arc::new(scan(3));
        let per_try = Duration::from_secs(2);
        let policy = RetryPolicy {
            retries: 8,
            initial_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_millis(500),
            deadline: Duration::from_secs(10),
        };
        // Warm-up: each robot's first pose (servers are still claiming sites).
        for r in &robots {
            let warm = RetryPolicy {
                retries: 100,
                deadline: Duration::from_secs(30),
                ..policy
            };
            let got = r
                .relocalize_retrying(
                    &image,
                    ImageFormat::Png,
                    &sc,
                    per_try,
                    RequestOptions::default(),
                    &warm,
                )
                .await;
            assert!(
                got.result.is_ok(),
                "warm-up {}: {:?}",
                r.robot(),
                got.result
            );
        }

        // Load: every robot sends back to back (always one request in
        // flight), with the retry policy.
        let killed = Arc::new(parking_lot::Mutex::new(None::<Instant>));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let counts: Arc<Vec<Counts>> =
            Arc::new((0..robots.len()).map(|_| Counts::default()).collect());
        let mut tasks = Vec::new();
        for (i, r) in robots.iter().enumerate() {
            let (r, image, sc, killed, stop, counts) = (
                r.clone(),
                image.clone(),
                sc.clone(),
                killed.clone(),
                stop.clone(),
                counts.clone(),
            );
            tasks.push(tokio::spawn(async move {
                while !stop.load(Ordering::SeqCst) {
                    let sent_after_kill = killed.lock().is_some();
                    let got = r
                        .relocalize_retrying(
                            &image,
                            ImageFormat::Png,
                            &sc,
                            per_try,
                            RequestOptions::default(),
                            &policy,
                        )
                        .await;
                    let c = &counts[i];
                    c.retried
                        .fetch_add(got.failed_attempts.len(), Ordering::SeqCst);
                    match got.result {
                        Ok(_) if sent_after_kill => c.ok_after.fetch_add(1, Ordering::SeqCst),
                        Ok(_) => c.ok_before.fetch_add(1, Ordering::SeqCst),
                        Err(e) => {
                            eprintln!(
                                "{}: request failed after {} attempts: {e}",
                                r.robot(),
                                got.attempts
                            );
                            c.failed.fetch_add(1, Ordering::SeqCst)
                        }
                    };
                }
            }));
        }
        // Under load for a moment, then SIGKILL the busiest server but s0
        // (whose admin API the test reads later): Zenoh sends each query to
        // one owner of its site, so that one has requests in flight.
        let until = Instant::now() + Duration::from_secs(20);
        while counts
            .iter()
            .any(|c| c.ok_before.load(Ordering::SeqCst) < 3)
        {
            assert!(Instant::now() < until, "no steady load");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let http = reqwest::Client::new();
        let mut handled = vec![0u64; ids.len()];
        for (i, a) in admin.iter().enumerate() {
            for k in 0..SITES {
                let r = http
                    .get(format!("http://{a}/v1/sites/{}/stats", site(k)))
                    .send()
                    .await
                    .unwrap();
                if r.status().is_success() {
                    let v: serde_json::Value = r.json().await.unwrap();
                    handled[i] += v["requests"].as_u64().unwrap_or(0);
                }
            }
        }
        let v = if handled[1] >= handled[2] { 1 } else { 2 };
        let (victim_id, survivor) = (ids[v], 3 - v);
        eprintln!("requests handled per server {handled:?}; killing {victim_id}");
        let victim = servers[v].take().unwrap();
        let mut victim = victim;
        victim.0.kill().unwrap();
        *killed.lock() = Some(Instant::now());
        let _ = victim.0.wait();
        drop(victim);
        // Every robot gets at least 5 poses sent after the kill.
        let until = Instant::now() + Duration::from_secs(30);
        while counts.iter().any(|c| c.ok_after.load(Ordering::SeqCst) < 5) {
            assert!(
                Instant::now() < until,
                "robots stopped getting poses after the kill"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        stop.store(true, Ordering::SeqCst);
        for t in tasks {
            t.await.unwrap();
        }
        let sum = |f: fn(&Counts) -> &AtomicUsize| -> usize {
            counts.iter().map(|c| f(c).load(Ordering::SeqCst)).sum()
        };
        let (before, after, failed, retried) = (
            sum(|c| &c.ok_before),
            sum(|c| &c.ok_after),
            sum(|c| &c.failed),
            sum(|c| &c.retried),
        );
        eprintln!(
            "poses before the kill {before}, after {after}; failed attempts retried {retried}; failed requests {failed}"
        );
        assert_eq!(failed, 0, "requests failed despite the retry policy");
        assert!(
            retried > 0,
            "no request was in flight at the killed server (nothing was retried)"
        );

        // One admin view: the survivors own every site, two each.
        let until = Instant::now() + Duration::from_secs(15);
        loop {
            let sites: serde_json::Value = http
                .get(format!("http://{}/v1/sites", admin[0]))
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            let list = sites.as_array().unwrap();
            let good = list.len() == SITES
                && list.iter().all(|s| {
                    let by: BTreeSet<&str> = s["served_by"]
                        .as_array()
                        .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
                        .unwrap_or_default();
                    by == BTreeSet::from(["s0", ids[survivor]])
                });
            if good {
                break;
            }
            if Instant::now() > until {
                let _ = std::fs::copy(dir.path().join("s0.log"), "/tmp/shard-s0.log");
                panic!("placement never converged: {sites}");
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }

        // Activation through the other survivor's admin API: both owners
        // hot-swap to it.
        let v2 = tiny_model(2);
        let resp = http
            .post(format!(
                "http://{}/v1/sites/site-3/models?activate=true",
                admin[survivor]
            ))
            .body(v2)
            .send()
            .await
            .unwrap();
        assert!(resp.status().is_success(), "{:?}", resp.text().await);
        let until = Instant::now() + Duration::from_secs(15);
        for a in [&admin[0], &admin[survivor]] {
            loop {
                let sites: serde_json::Value = http
                    .get(format!("http://{a}/v1/sites"))
                    .send()
                    .await
                    .unwrap()
                    .json()
                    .await
                    .unwrap();
                let s3 = sites
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|s| s["site"] == "site-3")
                    .cloned()
                    .unwrap();
                if s3["active_version"] == 2 && s3["loaded_version"] == 2 {
                    break;
                }
                assert!(Instant::now() < until, "{a} never served version 2: {s3}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
        let r = robots[3]
            .relocalize_retrying(
                &image,
                ImageFormat::Png,
                &sc,
                per_try,
                RequestOptions::default(),
                &policy,
            )
            .await;
        assert_eq!(r.result.unwrap().model_version, "2");
        for r in robots {
            if let Ok(c) = Arc::try_unwrap(r) {
                let _ = c.close().await;
            }
        }
    };
    use futures_util::FutureExt;
    let bounded = tokio::time::timeout(Duration::from_secs(120), body);
    match std::panic::AssertUnwindSafe(bounded).catch_unwind().await {
        Ok(Ok(())) => {}
        Ok(Err(_)) => panic!("test timed out\n{}", logs()),
        Err(p) => {
            eprintln!("{}", logs());
            std::panic::resume_unwind(p)
        }
    }
    // The router stops cleanly on SIGTERM.
    let term = Command::new("kill")
        .args(["-TERM", &router.0.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let until = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(s) = router.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < until, "the router did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "router exit: {status:?}");
}
