//! A simulated fleet: N robots, each replaying recorded frames through its own
//! [`RobotClient`] at a fixed rate, and the report of what came back.

use super::{ClientError, RequestOptions, RetryPolicy, RobotClient};
use crate::sensor::{ImageFormat, LaserScan, Pose2};
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One recorded frame: what the robot sends, and where it really was.
#[derive(Debug, Clone)]
pub struct FleetFrame {
    pub image: Arc<Vec<u8>>,
    pub format: ImageFormat,
    pub scan: Arc<LaserScan>,
    /// Ground truth, map frame (metres, radians).
    pub truth: Option<Pose2>,
}

#[derive(Debug, Clone)]
pub struct FleetConfig {
    pub endpoints: Vec<String>,
    pub site: String,
    /// Robot `i` is named `<robot_prefix><i>`.
    pub robot_prefix: String,
    pub count: usize,
    /// Requests per second per robot (the paper's robots: 1.5 Hz).
    pub rate_hz: f64,
    pub duration: Duration,
    /// Per-request reply timeout.
    pub timeout: Duration,
    pub options: RequestOptions,
}

/// One request's fate.
#[derive(Debug, Clone)]
struct Sample {
    round_trip: Duration,
    /// Attempts beyond the first (the retry policy's).
    retries: u32,
    result: Result<Relocated, String>,
}

#[derive(Debug, Clone)]
struct Relocated {
    pose: Pose2,
    truth: Option<Pose2>,
    server_total: Duration,
    preprocess: Duration,
    queue: Duration,
    inference: Duration,
    batch_size: u32,
    low_confidence: bool,
}

/// Percentiles and means of a set of durations, milliseconds.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct LatencySummary {
    pub count: usize,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub max_ms: f64,
}

/// Pose errors against ground truth, as in evaluation.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct PoseErrorSummary {
    pub count: usize,
    pub median_position_m: f64,
    pub mean_position_m: f64,
    pub median_orientation_deg: f64,
    pub mean_orientation_deg: f64,
}

#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct FleetReport {
    pub robots: usize,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub requests: usize,
    /// Poses answered OK (accepted).
    pub ok: usize,
    /// Poses answered LOW_CONFIDENCE (the site's uncertainty policy).
    pub low_confidence: usize,
    /// `ok / (ok + low_confidence)`: the share of poses the policy accepted.
    pub acceptance_rate: f64,
    /// Error replies by status name, plus `timeout` and `transport`: the
    /// requests that got no pose after all retries.
    pub errors: BTreeMap<String, usize>,
    /// Attempts sent again by the retry policy (`fusionloc robots --retry`),
    /// over all requests; the failed attempts by error name.
    pub retries: usize,
    pub retried_errors: BTreeMap<String, usize>,
    /// Successful replies per second over the run.
    pub throughput_rps: f64,
    /// Robot-side round trip of successful requests.
    pub latency: LatencySummary,
    /// Server-side receipt-to-reply time of successful requests.
    pub server_latency: LatencySummary,
    /// Mean per-request server stages, milliseconds.
    pub mean_preprocess_ms: f64,
    pub mean_queue_ms: f64,
    pub mean_inference_ms: f64,
    pub mean_batch_size: f64,
    /// Mean model forward time over mean round trip (how much of the
    /// end-to-end time is the model).
    pub model_share: f64,
    /// Mean round trip minus mean forward time: decode, preprocessing,
    /// queueing and Zenoh, milliseconds.
    pub service_overhead_ms: f64,
    /// `service_overhead_ms / mean_inference_ms`.
    pub overhead_vs_model: f64,
    /// Over every reply that carried a pose (OK and LOW_CONFIDENCE).
    pub pose_error: PoseErrorSummary,
    /// Over the accepted (OK) replies only.
    pub pose_error_accepted: PoseErrorSummary,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return 0.0;
    }
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Latency summary of durations.
pub fn summarize_latency(d: &[Duration]) -> LatencySummary {
    let mut ms: Vec<f64> = d.iter().map(|d| d.as_secs_f64() * 1e3).collect();
    ms.sort_by(f64::total_cmp);
    LatencySummary {
        count: ms.len(),
        p50_ms: percentile(&ms, 0.50),
        p95_ms: percentile(&ms, 0.95),
        p99_ms: percentile(&ms, 0.99),
        mean_ms: mean(&ms),
        max_ms: ms.last().copied().unwrap_or(0.0),
    }
}

/// Position (m) and orientation (deg) errors of `(estimate, truth)` pairs.
pub fn summarize_pose_errors(pairs: &[(Pose2, Pose2)]) -> PoseErrorSummary {
    let mut pos: Vec<f64> = pairs.iter().map(|(e, t)| e.position_error(t)).collect();
    let mut ori: Vec<f64> = pairs
        .iter()
        .map(|(e, t)| e.orientation_error_deg(t))
        .collect();
    PoseErrorSummary {
        count: pairs.len(),
        mean_position_m: mean(&pos),
        mean_orientation_deg: mean(&ori),
        median_position_m: median(&mut pos),
        median_orientation_deg: median(&mut ori),
    }
}

pub(super) fn error_name(e: &ClientError) -> String {
    match e {
        ClientError::Server { status, .. } => status.code_name().to_string(),
        ClientError::Timeout(_) => "timeout".into(),
        ClientError::Transport(_) => "transport".into(),
        ClientError::InvalidId(_) => "invalid_id".into(),
        ClientError::BadReply(_) => "bad_reply".into(),
    }
}

/// Runs the fleet: robot `i` replays `sequences[i % len]` (cycling) at
/// `rate_hz`, starting at a stagger of `i / count` of the period, with at most
/// one request outstanding (a late reply delays the robot's next request).
pub async fn run_fleet(
    cfg: &FleetConfig,
    sequences: &[Vec<FleetFrame>],
) -> Result<FleetReport, ClientError> {
    run_fleet_with(cfg, sequences, RetryPolicy::none()).await
}

/// [`run_fleet`] with each request retried per `retry`
/// ([`RobotClient::relocalize_retrying`], each attempt waiting at most
/// `cfg.timeout`); round trips include the retries.
pub async fn run_fleet_with(
    cfg: &FleetConfig,
    sequences: &[Vec<FleetFrame>],
    retry: RetryPolicy,
) -> Result<FleetReport, ClientError> {
    let sequences: Vec<Vec<FleetFrame>> = sequences
        .iter()
        .filter(|s| !s.is_empty())
        .cloned()
        .collect();
    if sequences.is_empty() || cfg.count == 0 || cfg.rate_hz <= 0.0 {
        return Ok(FleetReport {
            robots: cfg.count,
            rate_hz: cfg.rate_hz,
            ..Default::default()
        });
    }
    let mut clients = Vec::with_capacity(cfg.count);
    for i in 0..cfg.count {
        let c = RobotClient::connect(
            &cfg.endpoints,
            &cfg.site,
            &format!("{}{i}", cfg.robot_prefix),
        )
        .await?;
        clients.push(c);
    }
    clients[0].wait_for_server(Duration::from_secs(10)).await?;
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let start = Instant::now();
    let end = start + cfg.duration;
    let mut tasks = Vec::with_capacity(cfg.count);
    for (i, client) in clients.into_iter().enumerate() {
        let frames = sequences[i % sequences.len()].clone();
        let offset = period.mul_f64(i as f64 / cfg.count as f64);
        let (timeout, options) = (cfg.timeout, cfg.options);
        tasks.push(tokio::spawn(async move {
            let mut out = Vec::new();
            let first = tokio::time::Instant::from_std(start + offset);
            let mut tick = tokio::time::interval_at(first, period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut k = 0usize;
            loop {
                tick.tick().await;
                if Instant::now() >= end {
                    break;
                }
                let f = &frames[k % frames.len()];
                k += 1;
                let t0 = Instant::now();
                let r = client
                    .relocalize_retrying(&f.image, f.format, &f.scan, timeout, options, &retry)
                    .await;
                let round_trip = t0.elapsed();
                let failed: Vec<String> = r.failed_attempts.iter().map(error_name).collect();
                out.push((
                    failed,
                    Sample {
                        round_trip,
                        retries: r.attempts.saturating_sub(1),
                        result: r
                            .result
                            .map(|r| Relocated {
                                pose: r.pose,
                                truth: f.truth,
                                server_total: r.timings.total,
                                preprocess: r.timings.preprocess,
                                queue: r.timings.queue,
                                inference: r.timings.inference,
                                batch_size: r.timings.batch_size,
                                low_confidence: r.low_confidence,
                            })
                            .map_err(|e| error_name(&e)),
                    },
                ));
            }
            let _ = client.close().await;
            out
        }));
    }
    let mut samples = Vec::new();
    let mut retried_errors = BTreeMap::<String, usize>::new();
    for t in tasks {
        match t.await {
            Ok(s) => {
                for (failed, sample) in s {
                    for name in failed {
                        *retried_errors.entry(name).or_default() += 1;
                    }
                    samples.push(sample);
                }
            }
            Err(e) => return Err(ClientError::Transport(format!("robot task failed: {e}"))),
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let mut r = report(cfg, &samples, elapsed);
    r.retried_errors = retried_errors;
    Ok(r)
}

fn report(cfg: &FleetConfig, samples: &[Sample], elapsed_s: f64) -> FleetReport {
    let mut errors = BTreeMap::new();
    let mut rtt = Vec::new();
    let mut server = Vec::new();
    let (mut pre, mut queue, mut inf, mut bs) = (vec![], vec![], vec![], vec![]);
    let mut pairs = Vec::new();
    let mut accepted_pairs = Vec::new();
    let mut low = 0usize;
    for s in samples {
        match &s.result {
            Ok(r) => {
                rtt.push(s.round_trip);
                server.push(r.server_total);
                pre.push(r.preprocess.as_secs_f64() * 1e3);
                queue.push(r.queue.as_secs_f64() * 1e3);
                inf.push(r.inference.as_secs_f64() * 1e3);
                bs.push(r.batch_size as f64);
                if r.low_confidence {
                    low += 1;
                }
                if let Some(t) = r.truth {
                    pairs.push((r.pose, t));
                    if !r.low_confidence {
                        accepted_pairs.push((r.pose, t));
                    }
                }
            }
            Err(name) => *errors.entry(name.clone()).or_default() += 1,
        }
    }
    let latency = summarize_latency(&rtt);
    let mean_inference_ms = mean(&inf);
    FleetReport {
        robots: cfg.count,
        rate_hz: cfg.rate_hz,
        duration_s: elapsed_s,
        requests: samples.len(),
        ok: rtt.len() - low,
        low_confidence: low,
        acceptance_rate: if rtt.is_empty() {
            0.0
        } else {
            (rtt.len() - low) as f64 / rtt.len() as f64
        },
        errors,
        retries: samples.iter().map(|s| s.retries as usize).sum(),
        retried_errors: BTreeMap::new(),
        throughput_rps: if elapsed_s > 0.0 {
            rtt.len() as f64 / elapsed_s
        } else {
            0.0
        },
        model_share: if latency.mean_ms > 0.0 {
            mean_inference_ms / latency.mean_ms
        } else {
            0.0
        },
        service_overhead_ms: latency.mean_ms - mean_inference_ms,
        overhead_vs_model: if mean_inference_ms > 0.0 {
            (latency.mean_ms - mean_inference_ms) / mean_inference_ms
        } else {
            0.0
        },
        latency,
        server_latency: summarize_latency(&server),
        mean_preprocess_ms: mean(&pre),
        mean_queue_ms: mean(&queue),
        mean_inference_ms,
        mean_batch_size: mean(&bs),
        pose_error: summarize_pose_errors(&pairs),
        pose_error_accepted: summarize_pose_errors(&accepted_pairs),
    }
}

impl FleetReport {
    /// Human-readable lines for the terminal.
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "{} robots at {:.2} Hz for {:.1} s: {} requests, {} ok, {:.2} ok/s\n",
            self.robots, self.rate_hz, self.duration_s, self.requests, self.ok, self.throughput_rps
        );
        let l = &self.latency;
        s += &format!(
            "latency (robot round trip) p50 {:.1} ms, p95 {:.1} ms, p99 {:.1} ms, mean {:.1} ms, max {:.1} ms\n",
            l.p50_ms, l.p95_ms, l.p99_ms, l.mean_ms, l.max_ms
        );
        s += &format!(
            "server: total mean {:.1} ms = preprocess {:.2} + queue {:.2} + inference {:.1} ms (mean batch {:.2}); model share of round trip {:.1}%, service overhead {:.2} ms = {:.1}% of model time\n",
            self.server_latency.mean_ms,
            self.mean_preprocess_ms,
            self.mean_queue_ms,
            self.mean_inference_ms,
            self.mean_batch_size,
            self.model_share * 100.0,
            self.service_overhead_ms,
            self.overhead_vs_model * 100.0
        );
        if self.errors.is_empty() {
            s += "errors: none\n";
        } else {
            let e: Vec<String> = self
                .errors
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            s += &format!("errors: {}\n", e.join(", "));
        }
        if self.retries > 0 {
            let e: Vec<String> = self
                .retried_errors
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            s += &format!(
                "retries: {} attempts sent again (failed attempts: {})\n",
                self.retries,
                e.join(", ")
            );
        }
        let p = &self.pose_error;
        if p.count > 0 {
            s += &format!(
                "pose error over {} answers: position median {:.3} m, mean {:.3} m; orientation median {:.2} deg, mean {:.2} deg\n",
                p.count, p.median_position_m, p.mean_position_m, p.median_orientation_deg, p.mean_orientation_deg
            );
        }
        if self.low_confidence > 0 || self.pose_error_accepted.count != p.count {
            let a = &self.pose_error_accepted;
            s += &format!(
                "uncertainty policy: {} OK, {} LOW_CONFIDENCE, acceptance rate {:.1}%\n",
                self.ok,
                self.low_confidence,
                100.0 * self.acceptance_rate
            );
            if a.count > 0 {
                s += &format!(
                    "pose error over {} accepted answers: position median {:.3} m, mean {:.3} m; orientation median {:.2} deg, mean {:.2} deg\n",
                    a.count, a.median_position_m, a.mean_position_m, a.median_orientation_deg, a.mean_orientation_deg
                );
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summaries() {
        let d: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        let l = summarize_latency(&d);
        assert_eq!(l.count, 100);
        assert!((l.p50_ms - 51.0).abs() < 1e-9 || (l.p50_ms - 50.0).abs() < 1e-9);
        assert!((l.p99_ms - 99.0).abs() < 1e-9);
        assert!((l.mean_ms - 50.5).abs() < 1e-9);
        let t = Pose2::new(0.0, 0.0, 0.0);
        let pairs = vec![
            (Pose2::new(3.0, 4.0, 0.1), t),
            (Pose2::new(1.0, 0.0, -0.2), t),
            (Pose2::new(0.0, 0.0, 0.0), t),
        ];
        let p = summarize_pose_errors(&pairs);
        assert!((p.median_position_m - 1.0).abs() < 1e-9);
        assert!((p.mean_position_m - 2.0).abs() < 1e-9);
        assert!((p.median_orientation_deg - 0.1f64.to_degrees()).abs() < 1e-9);
    }

    #[test]
    fn report_separates_accepted_from_low_confidence() {
        let t = Pose2::new(0.0, 0.0, 0.0);
        let sample = |err: f64, low: bool| Sample {
            round_trip: Duration::from_millis(10),
            retries: 1,
            result: Ok(Relocated {
                pose: Pose2::new(err, 0.0, 0.0),
                truth: Some(t),
                server_total: Duration::from_millis(5),
                preprocess: Duration::ZERO,
                queue: Duration::ZERO,
                inference: Duration::from_millis(4),
                batch_size: 1,
                low_confidence: low,
            }),
        };
        let samples = vec![
            sample(1.0, false),
            sample(1.0, false),
            sample(1.0, false),
            sample(9.0, true),
            Sample {
                round_trip: Duration::from_millis(1),
                retries: 0,
                result: Err("overloaded".into()),
            },
        ];
        let cfg = FleetConfig {
            endpoints: vec![],
            site: "s".into(),
            robot_prefix: "r".into(),
            count: 1,
            rate_hz: 1.0,
            duration: Duration::from_secs(1),
            timeout: Duration::from_secs(1),
            options: RequestOptions::default(),
        };
        let r = report(&cfg, &samples, 1.0);
        assert_eq!((r.requests, r.ok, r.low_confidence), (5, 3, 1));
        assert!((r.acceptance_rate - 0.75).abs() < 1e-12);
        assert_eq!(r.pose_error.count, 4);
        assert!((r.pose_error.mean_position_m - 3.0).abs() < 1e-9);
        assert_eq!(r.pose_error_accepted.count, 3);
        assert!((r.pose_error_accepted.mean_position_m - 1.0).abs() < 1e-9);
        let text = r.to_text();
        assert!(text.contains("acceptance rate 75.0%"), "{text}");
        assert!(text.contains("3 accepted answers"), "{text}");
        assert_eq!(r.retries, 4);
        assert!(text.contains("retries: 4 attempts"), "{text}");
    }
}
