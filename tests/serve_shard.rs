//! Sharding with replicas and failover, with real processes: a `fusionloc
//! router`, three `fusionloc serve --shard --replicas 2` sharing one
//! registry folder, and 20 robots (2 on each of 10 sites) in this process.
//! Half the robots query, half use pub/sub. One server is killed with
//! SIGKILL under load: every robot keeps getting poses, and with the
//! client's retry policy no request fails. `/v1/sites` names the new owners;
//! a version activated through one server's admin API is served by both
//! owners; a second server stopped with SIGTERM hands its sites over
//! without a failed request; the router stops cleanly on SIGTERM.

mod serve_common;

use candle_core::Device;
use fusionloc::client::{RequestOptions, RetryPolicy, RobotClient, Transport};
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

/// Per robot, what came back in each phase of the test.
#[derive(Default)]
struct Counts {
    /// Poses for requests sent in phase 0 (all up), 1 (after the kill -9)
    /// and 2 (after the SIGTERM).
    ok: [AtomicUsize; 3],
    /// Requests that got no pose after all retries (must stay 0).
    failed: AtomicUsize,
    /// Attempts that failed and were sent again.
    retried: AtomicUsize,
}

impl Counts {
    fn ok_in(&self, phase: usize) -> usize {
        self.ok[phase].load(Ordering::SeqCst)
    }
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
        // The robots, connected to the router only; odd ones use pub/sub.
        let mut robots = Vec::new();
        for i in 0..SITES * ROBOTS_PER_SITE {
            let c = RobotClient::connect(
                std::slice::from_ref(&router_ep),
                &site(i % SITES),
                &format!("robot-{i}"),
            )
            .await
            .unwrap();
            let opts = RequestOptions {
                transport: if i % 2 == 1 {
                    Transport::PubSub
                } else {
                    Transport::Query
                },
                ..Default::default()
            };
            robots.push((Arc::new(c), opts));
        }
        // All three servers up (their tokens reach the router).
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            let s = robots[0].0.servers(Duration::from_secs(1)).await.unwrap();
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
        for (r, opts) in &robots {
            let warm = RetryPolicy {
                retries: 100,
                deadline: Duration::from_secs(30),
                ..policy
            };
            let got = r
                .relocalize_retrying(&image, ImageFormat::Png, &sc, per_try, *opts, &warm)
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
        let phase = Arc::new(AtomicUsize::new(0));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let counts: Arc<Vec<Counts>> =
            Arc::new((0..robots.len()).map(|_| Counts::default()).collect());
        let mut tasks = Vec::new();
        for (i, (r, opts)) in robots.iter().enumerate() {
            let (r, opts, image, sc, phase, stop, counts) = (
                r.clone(),
                *opts,
                image.clone(),
                sc.clone(),
                phase.clone(),
                stop.clone(),
                counts.clone(),
            );
            tasks.push(tokio::spawn(async move {
                while !stop.load(Ordering::SeqCst) {
                    let sent_in = phase.load(Ordering::SeqCst);
                    let got = r
                        .relocalize_retrying(&image, ImageFormat::Png, &sc, per_try, opts, &policy)
                        .await;
                    for e in &got.failed_attempts {
                        eprintln!(
                            "phase {sent_in} {} ({:?}) retried after: {e}",
                            r.robot(),
                            opts.transport
                        );
                    }
                    let c = &counts[i];
                    c.retried
                        .fetch_add(got.failed_attempts.len(), Ordering::SeqCst);
                    match got.result {
                        Ok(_) => c.ok[sent_in].fetch_add(1, Ordering::SeqCst),
                        Err(e) => {
                            eprintln!(
                                "{} ({:?}): request failed after {} attempts: {e}",
                                r.robot(),
                                opts.transport,
                                got.attempts
                            );
                            c.failed.fetch_add(1, Ordering::SeqCst)
                        }
                    };
                }
            }));
        }
        let wait_for = |phase: usize, n: usize, what: &'static str| {
            let counts = counts.clone();
            async move {
                let until = Instant::now() + Duration::from_secs(30);
                while counts.iter().any(|c| c.ok_in(phase) < n) {
                    assert!(Instant::now() < until, "{what}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        };
        wait_for(0, 3, "no steady load").await;

        // SIGKILL the busiest server but s0 (whose admin API the test
        // reads): Zenoh sends each query to its site's primary, so that one
        // has requests in flight.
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
        let survivor = 3 - v;
        eprintln!(
            "requests handled per server {handled:?}; killing {}",
            ids[v]
        );
        let mut victim = servers[v].take().unwrap();
        victim.0.kill().unwrap();
        phase.store(1, Ordering::SeqCst);
        let _ = victim.0.wait();
        drop(victim);
        wait_for(1, 5, "robots stopped getting poses after the kill").await;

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
            assert!(Instant::now() < until, "placement never converged: {sites}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }

        // Each survivor is ready: it serves the active version of every site
        // it owns (the sites it does not own do not count).
        for a in [&admin[0], &admin[survivor]] {
            let until = Instant::now() + Duration::from_secs(15);
            loop {
                let r = http.get(format!("http://{a}/readyz")).send().await.unwrap();
                if r.status().is_success() {
                    break;
                }
                let body = r.text().await.unwrap_or_default();
                assert!(Instant::now() < until, "{a} never ready: {body}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }

        // Activation through the other survivor's admin API, under load:
        // both owners hot-swap to it.
        let resp = http
            .post(format!(
                "http://{}/v1/sites/site-3/models?activate=true",
                admin[survivor]
            ))
            .body(tiny_model(2))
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
                assert!(
                    Instant::now() < until,
                    "{a} never served version 2: {s3}\n{}",
                    logs()
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
        let (r3, o3) = &robots[3];
        let r = r3
            .relocalize_retrying(&image, ImageFormat::Png, &sc, per_try, *o3, &policy)
            .await;
        assert_eq!(r.result.unwrap().model_version, "2");

        // A graceful stop (SIGTERM) of the other survivor under load: it
        // withdraws its keys first, drains, and exits 0; s0 takes every site.
        let mut stopping = servers[survivor].take().unwrap();
        let term = Command::new("kill")
            .args(["-TERM", &stopping.0.id().to_string()])
            .status()
            .unwrap();
        assert!(term.success());
        phase.store(2, Ordering::SeqCst);
        wait_for(2, 3, "robots stopped getting poses after the SIGTERM").await;
        let until = Instant::now() + Duration::from_secs(15);
        let status = loop {
            if let Some(s) = stopping.0.try_wait().unwrap() {
                break s;
            }
            assert!(Instant::now() < until, "the server did not stop on SIGTERM");
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        assert!(status.success(), "server exit after SIGTERM: {status:?}");
        drop(stopping);

        stop.store(true, Ordering::SeqCst);
        for t in tasks {
            t.await.unwrap();
        }
        let ok = |p: usize| -> usize { counts.iter().map(|c| c.ok_in(p)).sum() };
        let failed: usize = counts.iter().map(|c| c.failed.load(Ordering::SeqCst)).sum();
        let retried: usize = counts
            .iter()
            .map(|c| c.retried.load(Ordering::SeqCst))
            .sum();
        eprintln!(
            "poses: all up {}, after the kill {}, after the SIGTERM {}; failed attempts retried {retried}; failed requests {failed}",
            ok(0),
            ok(1),
            ok(2)
        );
        assert_eq!(failed, 0, "requests failed despite the retry policy");
        // Ownership is deterministic (fixed ids and site names): s1 is the
        // primary of pub/sub sites 3 and 7, s2 of pub/sub site 1, so either
        // victim leaves pub/sub requests unanswered that must be retried.
        assert!(
            retried > 0,
            "no request was in flight at the killed server (nothing was retried)"
        );
        for (r, _) in robots {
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
