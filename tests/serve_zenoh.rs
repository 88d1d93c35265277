//! A real server and real Zenoh sessions on loopback: poses, batching, typed
//! errors, overload, deadlines, hot swap and graceful shutdown.

mod serve_common;

use fusionloc::client::{ClientError, RequestOptions, Transport};
use fusionloc::proto::{self, RangeEncoding, RelocalizeRequest, Status};
use fusionloc::sensor::ImageFormat;
use fusionloc::serve::{ActiveModel, BatchConfig, Limits, PoseBackend};
use prost::Message;
use serve_common::*;
use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::time::Duration;

const T: Duration = Duration::from_secs(20);

/// Site `cafe` on a gated test backend (each forward pass waits for one
/// `()` on the returned sender), one inference thread, no batching delay.
async fn gated_cafe(
    max_batch_size: usize,
    queue_capacity: usize,
) -> (TestServer, Arc<TestBackend>, std::sync::mpsc::Sender<()>) {
    let (b, gate) = TestBackend::gated(0.0);
    let batching = BatchConfig {
        max_batch_size,
        max_queue_delay_ms: 0,
        queue_capacity,
        inference_threads: 1,
        compute_threads: 0,
    };
    let srv = start_server(
        vec![("cafe", Some(b.clone() as Arc<dyn PoseBackend>))],
        batching,
        Limits::default(),
    )
    .await;
    (srv, b, gate)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn robots_get_the_backend_pose_over_query_and_pubsub() {
    bounded(async {
        let srv = start_cafe().await;
        let c = robot(&srv.endpoint, "cafe", "r1").await;
        assert_eq!(c.servers(T).await.unwrap(), vec!["test-server".to_string()]);
        for (i, transport) in [Transport::Query, Transport::PubSub, Transport::Query]
            .into_iter()
            .enumerate()
        {
            for (image, fmt) in [
                (png(40, 30, i as u8), ImageFormat::Png),
                (jpeg(33, 50, i as u8), ImageFormat::Jpeg),
            ] {
                let s = scan(i as u32);
                let ranges = if i == 2 {
                    RangeEncoding::Millimetres
                } else {
                    RangeEncoding::Metres
                };
                let opts = RequestOptions {
                    transport,
                    ranges,
                    ..Default::default()
                };
                let r = c.relocalize_with(&image, fmt, &s, T, opts).await.unwrap();
                let sent_scan = proto::LaserScan::from_sensor(&s, ranges)
                    .to_sensor()
                    .unwrap();
                assert_pose_eq(&r.pose, &expected_pose(&image, &sent_scan, 0.0));
                assert_eq!(r.model_version, "v1");
                assert!(r.timings.batch_size >= 1 && r.timings.batch_id >= 1);
            }
        }
        let st = srv.service().site("cafe").unwrap().stats();
        assert_eq!((st.requests, st.ok), (6, 6));
        assert_eq!(st.active_version, Some("v1".into()));
        c.close().await.unwrap();
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_load_forms_batches_and_sites_never_share_one() {
    bounded(async {
        let (ba, gate_a) = TestBackend::gated(0.0);
        let (bb, gate_b) = TestBackend::gated(100.0);
        let batching = BatchConfig {
            max_batch_size: 8,
            max_queue_delay_ms: 50,
            queue_capacity: 64,
            inference_threads: 1,
            compute_threads: 0,
        };
        let srv = start_server(
            vec![
                ("site-a", Some(ba.clone() as Arc<dyn PoseBackend>)),
                ("site-b", Some(bb.clone() as Arc<dyn PoseBackend>)),
            ],
            batching,
            Limits::default(),
        )
        .await;
        let mut tasks = Vec::new();
        for site in ["site-a", "site-b"] {
            for r in 0..9u32 {
                let c = robot(&srv.endpoint, site, &format!("r{r}")).await;
                let site = site.to_string();
                tasks.push(tokio::spawn(async move {
                    let image = png(24, 24, r as u8);
                    let s = scan(r);
                    let transport = if r % 2 == 0 {
                        Transport::Query
                    } else {
                        Transport::PubSub
                    };
                    let opts = RequestOptions {
                        transport,
                        ..Default::default()
                    };
                    let res = c
                        .relocalize_with(&image, ImageFormat::Png, &s, T, opts)
                        .await
                        .unwrap();
                    let offset = if site == "site-a" { 0.0 } else { 100.0 };
                    assert_pose_eq(&res.pose, &expected_pose(&image, &s, offset));
                    c.close().await.unwrap();
                    (site, res.timings)
                }));
            }
        }
        // Each site's first batch holds its inference thread at the gate; the
        // other requests queue up behind it. Open the gates once all are in.
        for (site, b) in [("site-a", &ba), ("site-b", &bb)] {
            let s = srv.service().site(site).unwrap();
            while b.entered_samples.load(std::sync::atomic::Ordering::SeqCst) + s.queued() < 9 {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }
        for _ in 0..9 {
            gate_a.send(()).unwrap();
            gate_b.send(()).unwrap();
        }
        let mut by_batch: HashMap<u64, HashSet<String>> = HashMap::new();
        let mut max_batch = 0;
        for t in tasks {
            let (site, timings) = t.await.unwrap();
            max_batch = max_batch.max(timings.batch_size);
            by_batch.entry(timings.batch_id).or_default().insert(site);
        }
        assert!(max_batch > 1, "no batch larger than 1 formed");
        for (id, sites) in &by_batch {
            assert_eq!(sites.len(), 1, "batch {id} mixed sites {sites:?}");
        }
        for site in ["site-a", "site-b"] {
            let st = srv.service().site(site).unwrap().stats();
            assert_eq!(st.ok, 9);
            assert!(st.batch_sizes.keys().any(|&k| k > 1), "{st:?}");
            assert_eq!(
                st.batch_sizes
                    .iter()
                    .map(|(k, v)| k * *v as usize)
                    .sum::<usize>(),
                9
            );
        }
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_bad_input_gets_its_typed_error_and_good_robots_keep_working() {
    bounded(async {
        let b: Arc<dyn PoseBackend> = TestBackend::new(0.0);
        let srv = start_server(
            vec![("cafe", Some(b)), ("empty", None)],
            BatchConfig::default(),
            Limits::default(),
        )
        .await;
        let bad = robot(&srv.endpoint, "cafe", "bad").await;
        let good = robot(&srv.endpoint, "cafe", "good").await;
        let good_image = png(32, 32, 1);
        let good_scan = scan(1);
        let ok = request(good_image.clone(), proto::ImageFormat::Png, &good_scan);

        let mut random = vec![0u8; 4096];
        for (i, b) in random.iter_mut().enumerate() {
            *b = (i as u32).wrapping_mul(2_654_435_761).rotate_left(7) as u8;
        }
        let full = ok.encode_to_vec();
        let truncated = full[..full.len() / 2].to_vec();
        let mut nan = good_scan.clone();
        nan.ranges = vec![f32::NAN; 360];
        let mut zero = good_scan.clone();
        zero.ranges.clear();
        let mut huge = good_scan.clone();
        huge.ranges = vec![2.0; 100_000];
        let mut bad_header = good_scan.clone();
        bad_header.angle_increment = f32::NAN;
        let mut big_image = good_image.clone();
        big_image.resize(50 * 1024 * 1024, 0);
        let mut wrong_site = ok.clone();
        wrong_site.site_id = "elsewhere".into();
        let no_image = RelocalizeRequest {
            image: None,
            ..ok.clone()
        };

        let cases: Vec<(&str, Vec<u8>, Status)> = vec![
            ("random bytes", random, Status::MalformedMessage),
            ("truncated protobuf", truncated, Status::MalformedMessage),
            ("empty payload", vec![], Status::MalformedMessage),
            (
                "site id not the key's",
                wrong_site.encode_to_vec(),
                Status::MalformedMessage,
            ),
            (
                "no image",
                no_image.encode_to_vec(),
                Status::MalformedMessage,
            ),
            (
                "NaN ranges",
                request(good_image.clone(), proto::ImageFormat::Png, &nan).encode_to_vec(),
                Status::InvalidScan,
            ),
            (
                "0 points",
                request(good_image.clone(), proto::ImageFormat::Png, &zero).encode_to_vec(),
                Status::InvalidScan,
            ),
            (
                "100,000 points",
                request(good_image.clone(), proto::ImageFormat::Png, &huge).encode_to_vec(),
                Status::InvalidScan,
            ),
            (
                "NaN angle increment",
                request(good_image.clone(), proto::ImageFormat::Png, &bad_header).encode_to_vec(),
                Status::InvalidScan,
            ),
            (
                "garbage image",
                request(vec![1, 2, 3, 4], proto::ImageFormat::Png, &good_scan).encode_to_vec(),
                Status::UndecodableImage,
            ),
            (
                "truncated png",
                request(
                    good_image[..good_image.len() / 2].to_vec(),
                    proto::ImageFormat::Png,
                    &good_scan,
                )
                .encode_to_vec(),
                Status::UndecodableImage,
            ),
            (
                "png declared jpeg",
                request(good_image.clone(), proto::ImageFormat::Jpeg, &good_scan).encode_to_vec(),
                Status::UndecodableImage,
            ),
            (
                "4x4 image",
                request(png(4, 4, 0), proto::ImageFormat::Png, &good_scan).encode_to_vec(),
                Status::UndecodableImage,
            ),
            (
                "50 MB image",
                request(big_image, proto::ImageFormat::Png, &good_scan).encode_to_vec(),
                Status::PayloadTooLarge,
            ),
        ];
        for (i, (name, payload, want)) in cases.into_iter().enumerate() {
            let transport = if i % 2 == 0 {
                Transport::Query
            } else {
                Transport::PubSub
            };
            let resp = bad
                .send_raw(payload, transport, T)
                .await
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(resp.status(), want, "{name}: {}", resp.message);
            assert!(!resp.message.is_empty() && resp.pose.is_none(), "{name}");
            // The server keeps answering other robots.
            let r = good
                .relocalize(&good_image, ImageFormat::Png, &good_scan, T)
                .await
                .unwrap();
            assert_pose_eq(&r.pose, &expected_pose(&good_image, &good_scan, 0.0));
        }

        // Unknown site and a site without a model, through the typed client API.
        let lost = robot(&srv.endpoint, "nowhere", "r1").await;
        let e = lost
            .relocalize(&good_image, ImageFormat::Png, &good_scan, T)
            .await
            .unwrap_err();
        assert_eq!(e.status(), Some(Status::UnknownSite), "{e}");
        let empty = robot(&srv.endpoint, "empty", "r1").await;
        let opts = RequestOptions {
            transport: Transport::PubSub,
            ..Default::default()
        };
        let e = empty
            .relocalize_with(&good_image, ImageFormat::Png, &good_scan, T, opts)
            .await
            .unwrap_err();
        assert_eq!(e.status(), Some(Status::NoActiveModel), "{e}");
        assert!(matches!(e, ClientError::Server { .. }));

        let st = srv.service().site("cafe").unwrap().stats();
        assert_eq!(st.ok, 14);
        assert_eq!(st.errors.values().sum::<u64>(), 14, "{:?}", st.errors);
        assert_eq!(st.errors.get("payload_too_large"), Some(&1));
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_queue_answers_overloaded_at_once_and_the_rest_succeed() {
    bounded(async {
        let (srv, _b, gate) = gated_cafe(2, 3).await;
        let c = Arc::new(robot(&srv.endpoint, "cafe", "r1").await);
        let image = png(20, 20, 3);
        let s = scan(3);
        // Fill the site: 3 admitted requests, held by the gate.
        let mut held = Vec::new();
        for _ in 0..3 {
            let (c, image, s) = (c.clone(), image.clone(), s.clone());
            held.push(tokio::spawn(async move {
                c.relocalize(&image, ImageFormat::Png, &s, T).await
            }));
        }
        let site = srv.service().site("cafe").unwrap();
        while site.stats().pending < 3 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        // Everything beyond the capacity is refused while the gate is shut.
        for _ in 0..20 {
            let e = c
                .relocalize(&image, ImageFormat::Png, &s, T)
                .await
                .unwrap_err();
            assert_eq!(e.status(), Some(Status::Overloaded), "{e}");
            assert!(site.stats().pending <= 3);
        }
        for _ in 0..3 {
            gate.send(()).unwrap();
        }
        for h in held {
            let r = h.await.unwrap().unwrap();
            assert_pose_eq(&r.pose, &expected_pose(&image, &s, 0.0));
        }
        let st = site.stats();
        assert_eq!((st.ok, st.errors.get("overloaded").copied()), (3, Some(20)));
        assert_eq!(st.pending, 0);
        drop(gate);
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queued_past_its_deadline_is_answered_deadline_exceeded() {
    bounded(async {
        let (srv, b, gate) = gated_cafe(1, 8).await;
        let c = Arc::new(robot(&srv.endpoint, "cafe", "r1").await);
        let image = png(20, 20, 3);
        let s = scan(3);
        let first = {
            let (c, image, s) = (c.clone(), image.clone(), s.clone());
            tokio::spawn(async move { c.relocalize(&image, ImageFormat::Png, &s, T).await })
        };
        while b.entered_samples.load(std::sync::atomic::Ordering::SeqCst) < 1 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let late = {
            let (c, image, s) = (c.clone(), image.clone(), s.clone());
            let opts = RequestOptions {
                deadline_ms: Some(30),
                ..Default::default()
            };
            tokio::spawn(async move {
                c.relocalize_with(&image, ImageFormat::Png, &s, T, opts)
                    .await
            })
        };
        let site = srv.service().site("cafe").unwrap();
        while site.queued() < 1 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        // The 30 ms budget certainly passes while the first batch is held.
        tokio::time::sleep(Duration::from_millis(100)).await;
        gate.send(()).unwrap();
        first.await.unwrap().unwrap();
        let e = late.await.unwrap().unwrap_err();
        assert_eq!(e.status(), Some(Status::DeadlineExceeded), "{e}");
        assert_eq!(
            b.calls.load(std::sync::atomic::Ordering::SeqCst),
            1,
            "the late request must not run"
        );
        drop(gate);
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hot_swap_finishes_the_batch_in_flight_on_the_old_model() {
    bounded(async {
        let (old, gate) = TestBackend::gated(0.0);
        // Two inference threads: one is held in v1's batch, the other is free.
        let batching = BatchConfig {
            max_batch_size: 4,
            max_queue_delay_ms: 0,
            queue_capacity: 16,
            inference_threads: 2,
            compute_threads: 0,
        };
        let srv = start_server(
            vec![("cafe", Some(old.clone() as Arc<dyn PoseBackend>))],
            batching,
            Limits::default(),
        )
        .await;
        let c = Arc::new(robot(&srv.endpoint, "cafe", "r1").await);
        let image = png(20, 20, 9);
        let s = scan(9);
        let in_flight = {
            let (c, image, s) = (c.clone(), image.clone(), s.clone());
            tokio::spawn(async move { c.relocalize(&image, ImageFormat::Png, &s, T).await })
        };
        while old
            .entered_samples
            .load(std::sync::atomic::Ordering::SeqCst)
            < 1
        {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let site = srv.service().site("cafe").unwrap();
        let prev = site.activate(ActiveModel::new("v2", TestBackend::new(1000.0)));
        assert_eq!(prev.unwrap().version.to_string(), "v1");
        // New requests run on v2 right away, while v1's batch is still held.
        let r2 = c.relocalize(&image, ImageFormat::Png, &s, T).await.unwrap();
        assert_eq!(r2.model_version, "v2");
        assert_pose_eq(&r2.pose, &expected_pose(&image, &s, 1000.0));
        gate.send(()).unwrap();
        let r1 = in_flight.await.unwrap().unwrap();
        assert_eq!(r1.model_version, "v1");
        assert_pose_eq(&r1.pose, &expected_pose(&image, &s, 0.0));
        assert_eq!(site.stats().active_version, Some("v2".into()));
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_answers_what_it_accepted() {
    bounded(async {
        let (srv, _b, gate) = gated_cafe(1, 16).await;
        let c = Arc::new(robot(&srv.endpoint, "cafe", "r1").await);
        let image = png(20, 20, 5);
        let s = scan(5);
        let mut accepted = Vec::new();
        for i in 0..4 {
            let (c, image, s) = (c.clone(), image.clone(), s.clone());
            let transport = if i % 2 == 0 {
                Transport::Query
            } else {
                Transport::PubSub
            };
            let opts = RequestOptions {
                transport,
                ..Default::default()
            };
            accepted.push(tokio::spawn(async move {
                c.relocalize_with(&image, ImageFormat::Png, &s, T, opts)
                    .await
            }));
        }
        let site = srv.service().site("cafe").unwrap();
        while site.stats().pending < 4 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let service = srv.service().clone();
        let server = Arc::new(srv.server);
        let stopping = {
            let server = server.clone();
            tokio::spawn(async move { server.shutdown(T).await })
        };
        while service.is_accepting() {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        // A newcomer is refused while the accepted requests are still held.
        let e = c
            .relocalize(&image, ImageFormat::Png, &s, T)
            .await
            .unwrap_err();
        assert_eq!(e.status(), Some(Status::ShuttingDown), "{e}");
        for _ in 0..4 {
            gate.send(()).unwrap();
        }
        for a in accepted {
            let r = a.await.unwrap().unwrap();
            assert_pose_eq(&r.pose, &expected_pose(&image, &s, 0.0));
        }
        assert!(stopping.await.unwrap());
        assert_eq!(service.site("cafe").unwrap().stats().ok, 4);
    })
    .await;
}

/// Shutdown under load with a slow model: 100 queries and 30 pub/sub
/// requests from one robot in flight (most refused OVERLOADED at once, the
/// admitted ones held by the model), then the server stops. Every one of
/// the 130 gets exactly one reply: the refusals of a burst are not dropped
/// by the robot's reply queue, and the accepted ones are answered before
/// the session closes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_under_load_answers_every_request_once() {
    bounded(async {
        let (srv, _b, gate) = gated_cafe(4, 8).await;
        let c = Arc::new(robot(&srv.endpoint, "cafe", "r1").await);
        let (image, s) = (png(20, 20, 7), scan(7));
        let mut calls = Vec::new();
        for i in 0..130 {
            let (c, image, s) = (c.clone(), image.clone(), s.clone());
            let transport = if i < 100 {
                Transport::Query
            } else {
                Transport::PubSub
            };
            let opts = RequestOptions {
                transport,
                ..Default::default()
            };
            calls.push(tokio::spawn(async move {
                c.relocalize_with(&image, ImageFormat::Png, &s, T, opts)
                    .await
            }));
        }
        let site = srv.service().site("cafe").unwrap();
        // All 130 in: answered (the refusals) or held by the model.
        loop {
            let st = site.stats();
            if st.requests + st.pending as u64 >= 130 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let server = Arc::new(srv.server);
        let stopping = {
            let server = server.clone();
            tokio::spawn(async move { server.shutdown(T).await })
        };
        // The slow model: one batch every 50 ms.
        let released = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let done = released.clone();
        let release = std::thread::spawn(move || {
            while !done.load(std::sync::atomic::Ordering::Relaxed) && gate.send(()).is_ok() {
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        let (mut ok, mut refused, mut none) = (0, 0, Vec::new());
        for (i, call) in calls.into_iter().enumerate() {
            match call.await.unwrap() {
                Ok(_) => ok += 1,
                Err(ClientError::Server { status, .. }) => {
                    assert!(
                        matches!(status, Status::Overloaded | Status::ShuttingDown),
                        "{status:?}"
                    );
                    refused += 1
                }
                Err(e) => none.push(format!("request {i}: {e}")),
            }
        }
        assert!(none.is_empty(), "{} without a reply: {none:?}", none.len());
        assert_eq!(ok + refused, 130);
        assert!(ok > 0 && refused > 0, "{ok} ok, {refused} refused");
        released.store(true, std::sync::atomic::Ordering::Relaxed);
        assert!(stopping.await.unwrap());
        let _ = release.join();
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_servers_behind_a_router_split_the_sites() {
    bounded(async {
        use fusionloc::serve::server_zenoh_config;
        use fusionloc::serve::{Server, ServerOptions, Service, ZenohSettings};
        // An in-process Zenoh router, as `zenohd` would be in production.
        let router_ep = free_endpoint();
        let mut rc = zenoh::Config::default();
        rc.insert_json5("mode", "\"router\"").unwrap();
        rc.insert_json5(
            "listen/endpoints",
            &serde_json::json!([router_ep]).to_string(),
        )
        .unwrap();
        rc.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        let router = zenoh::open(rc).await.unwrap();

        let mut servers = Vec::new();
        for (site, offset) in [("north", 0.0), ("south", 500.0)] {
            let svc = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
            svc.add_site(site, None)
                .unwrap()
                .activate(ActiveModel::new("v1", TestBackend::new(offset)));
            let settings = ZenohSettings {
                listen: vec![],
                connect: vec![router_ep.clone()],
                answer_unknown_sites: false,
                ..Default::default()
            };
            let cfg = server_zenoh_config(&settings, svc.limits()).unwrap();
            let opts = ServerOptions {
                server_id: Some(format!("srv-{site}")),
                only_own_sites: true,
                ..Default::default()
            };
            servers.push(Server::start_with(svc, cfg, opts).await.unwrap());
        }
        // A site added later is served once declared.
        let late = servers[1].service().add_site("east", None).unwrap();
        late.activate(ActiveModel::new("v9", TestBackend::new(900.0)));
        servers[1].serve_site("east").await.unwrap();

        let image = png(30, 30, 2);
        let s = scan(2);
        for (site, offset, version) in [
            ("north", 0.0, "v1"),
            ("south", 500.0, "v1"),
            ("east", 900.0, "v9"),
        ] {
            let c = fusionloc::client::RobotClient::connect(
                std::slice::from_ref(&router_ep),
                site,
                "r1",
            )
            .await
            .unwrap();
            let mut seen = c.wait_for_server(T).await.unwrap();
            while seen.len() < 2 {
                tokio::time::sleep(Duration::from_millis(20)).await;
                seen = c.servers(T).await.unwrap();
            }
            seen.sort();
            assert_eq!(seen, vec!["srv-north".to_string(), "srv-south".to_string()]);
            for transport in [Transport::Query, Transport::PubSub] {
                let opts = RequestOptions {
                    transport,
                    ..Default::default()
                };
                let r = c
                    .relocalize_with(&image, ImageFormat::Png, &s, T, opts)
                    .await
                    .unwrap();
                assert_eq!(r.model_version, version);
                assert_pose_eq(&r.pose, &expected_pose(&image, &s, offset));
            }
            c.close().await.unwrap();
        }
        // Neither server answers "unknown site" for the other's site.
        for srv in &servers {
            for st in srv.service().stats() {
                assert!(st.errors.is_empty(), "{st:?}");
            }
        }
        for srv in servers {
            assert!(srv.shutdown(T).await);
        }
        router.close().await.unwrap();
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_wide_inflight_limit_answers_overloaded_for_every_site() {
    bounded(async {
        let (b, gate) = TestBackend::gated(0.0);
        let limits = Limits {
            max_inflight: 2,
            ..Default::default()
        };
        let srv = start_server(
            vec![
                ("a", Some(b.clone() as Arc<dyn PoseBackend>)),
                ("b", Some(TestBackend::new(0.0) as Arc<dyn PoseBackend>)),
            ],
            BatchConfig {
                max_batch_size: 1,
                ..Default::default()
            },
            limits,
        )
        .await;
        let ca = Arc::new(robot(&srv.endpoint, "a", "r1").await);
        let cb = robot(&srv.endpoint, "b", "r1").await;
        let image = png(20, 20, 1);
        let s = scan(1);
        let mut held = Vec::new();
        for _ in 0..2 {
            let (c, image, s) = (ca.clone(), image.clone(), s.clone());
            held.push(tokio::spawn(async move {
                c.relocalize(&image, ImageFormat::Png, &s, T).await
            }));
        }
        let site = srv.service().site("a").unwrap();
        while site.stats().pending < 2 {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        // Site b has room in its own queue, but the server is at its limit.
        let e = cb
            .relocalize(&image, ImageFormat::Png, &s, T)
            .await
            .unwrap_err();
        assert_eq!(e.status(), Some(Status::Overloaded), "{e}");
        gate.send(()).unwrap();
        gate.send(()).unwrap();
        for h in held {
            h.await.unwrap().unwrap();
        }
        cb.relocalize(&image, ImageFormat::Png, &s, T)
            .await
            .unwrap();
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn messages_beyond_the_transport_limit_are_dropped_and_the_link_survives() {
    bounded(async {
        let b: Arc<dyn PoseBackend> = TestBackend::new(0.0);
        // Service limit 1 MiB: Zenoh's receive limit is then 4 MiB.
        let limits = Limits {
            max_message_bytes: 1 << 20,
            ..Default::default()
        };
        let srv = start_server(vec![("cafe", Some(b))], BatchConfig::default(), limits).await;
        let c = robot(&srv.endpoint, "cafe", "r1").await;
        let image = png(32, 32, 1);
        let s = scan(1);
        let mut big = image.clone();
        big.resize(2 << 20, 0);
        let over_service = request(big, proto::ImageFormat::Png, &s).encode_to_vec();
        let r = c.send_raw(over_service, Transport::Query, T).await.unwrap();
        assert_eq!(r.status(), Status::PayloadTooLarge);
        let mut huge = image.clone();
        huge.resize(6 << 20, 0);
        let over_transport = request(huge, proto::ImageFormat::Png, &s).encode_to_vec();
        let e = c
            .send_raw(over_transport, Transport::PubSub, Duration::from_secs(2))
            .await
            .unwrap_err();
        assert!(matches!(e, ClientError::Timeout(_)), "{e}");
        // Same session, same link: still answered.
        let ok = c.relocalize(&image, ImageFormat::Png, &s, T).await.unwrap();
        assert_pose_eq(&ok.pose, &expected_pose(&image, &s, 0.0));
        assert!(srv.server.shutdown(T).await);
    })
    .await;
}
