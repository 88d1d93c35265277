//! The floor under the service's transport share (docs/PERFORMANCE.md,
//! "Service overhead"): a bare Zenoh query round trip with the size of a
//! relocalization request (31,000 bytes out, 200 back), between a client
//! session and a peer session with a queryable that answers from its
//! callback, over TCP on loopback. No protobuf, no service, no model.
//!
//! Two paces: one query every 150 ms (what a robot at 1.5 Hz among four
//! looks like to the server: the threads sleep between requests) and back
//! to back. Prints mean / p50 / p99 / min per pace.
//!
//! `cargo bench --bench zenoh_floor` (reuses the release build's artifacts;
//! `FUSIONLOC_BENCH_QUERIES` sets the count per pace, default 60).

use std::time::{Duration, Instant};
use zenoh::Wait;

const PORT: u16 = 17_781;
const REQUEST_BYTES: usize = 31_000;
const REPLY_BYTES: usize = 200;

fn config(pairs: &[(&str, String)]) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    for (k, v) in pairs {
        c.insert_json5(k, v).expect("valid zenoh setting");
    }
    c
}

fn stats(mut v: Vec<f64>) -> String {
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    format!(
        "mean {:.3} / p50 {:.3} / p99 {:.3} / min {:.3} ms",
        v.iter().sum::<f64>() / v.len() as f64,
        at(0.5),
        at(0.99),
        v[0]
    )
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    if std::env::args().any(|a| a == "--list") {
        // `cargo bench -- --list` asks every bench for its names.
        println!("zenoh_floor: bench");
        return;
    }
    let queries: usize = std::env::var("FUSIONLOC_BENCH_QUERIES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(60);
    let endpoint = format!("[\"tcp/127.0.0.1:{PORT}\"]");
    let server = zenoh::open(config(&[
        ("mode", "\"peer\"".into()),
        ("listen/endpoints", endpoint.clone()),
        ("scouting/multicast/enabled", "false".into()),
    ]))
    .await
    .expect("server session");
    let _queryable = server
        .declare_queryable("fusionloc-bench/floor")
        .callback(|q: zenoh::query::Query| {
            let _request = q.payload().map(|p| p.to_bytes());
            if let Err(e) = q.reply(q.key_expr().clone(), vec![0u8; REPLY_BYTES]).wait() {
                eprintln!("reply: {e}");
            }
        })
        .await
        .expect("queryable");
    let client = zenoh::open(config(&[
        ("mode", "\"client\"".into()),
        ("connect/endpoints", endpoint),
        ("scouting/multicast/enabled", "false".into()),
    ]))
    .await
    .expect("client session");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let payload = vec![1u8; REQUEST_BYTES];
    for (pace, gap) in [
        ("every 150 ms", Duration::from_millis(150)),
        ("back to back", Duration::ZERO),
    ] {
        let mut times = Vec::with_capacity(queries);
        for i in 0..queries + 5 {
            if !gap.is_zero() {
                tokio::time::sleep(gap).await;
            }
            let t0 = Instant::now();
            let replies = client
                .get("fusionloc-bench/floor")
                .payload(payload.clone())
                .await
                .expect("query");
            let reply = replies.recv_async().await.expect("a reply");
            let bytes = reply.result().expect("an ok reply").payload().to_bytes();
            assert_eq!(bytes.len(), REPLY_BYTES);
            if i >= 5 {
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!(
            "zenoh query {REQUEST_BYTES} B -> {REPLY_BYTES} B, {pace}: {}",
            stats(times)
        );
    }
}
