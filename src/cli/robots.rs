//! `fusionloc robots`: a simulated fleet replaying a dataset's eval sequences
//! against a running server, with a latency / error / accuracy report.

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use fusionloc::client::fleet::{run_fleet_with, FleetConfig, FleetFrame};
use fusionloc::client::{RequestOptions, RetryPolicy, Transport};
use fusionloc::data::Dataset;
use fusionloc::proto::RangeEncoding;
use fusionloc::sensor::{ImageFormat, LaserScan};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum TransportArg {
    /// Zenoh query on .../relocalize.
    Query,
    /// Put on .../request, response on .../pose.
    Pubsub,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum RangesArg {
    /// float32 metres.
    M,
    /// uint16 millimetres (2 bytes per beam).
    Mm,
}

#[derive(Debug, Args)]
pub struct RobotsArgs {
    /// Zenoh endpoint of the server or a router (repeatable).
    #[arg(long = "zenoh-connect", default_value = "tcp/127.0.0.1:7447")]
    pub zenoh_connect: Vec<String>,
    /// Dataset folder whose sequences the robots replay.
    #[arg(long)]
    pub data: PathBuf,
    /// Site id the robots belong to (default: the dataset's site name).
    #[arg(long)]
    pub site: Option<String>,
    /// Number of robots.
    #[arg(long, default_value_t = 1)]
    pub count: usize,
    /// Requests per second per robot (the paper's robots: 1.5 Hz).
    #[arg(long, default_value_t = 1.5)]
    pub rate: f64,
    /// Length of the run, seconds.
    #[arg(long, default_value_t = 30.0)]
    pub duration: f64,
    /// Which split's sequences to replay.
    #[arg(long, default_value = "eval")]
    pub split: String,
    /// Frames loaded per sequence at most (robots cycle through them).
    #[arg(long, default_value_t = 300)]
    pub max_frames: usize,
    #[arg(long, value_enum, default_value = "query")]
    pub transport: TransportArg,
    #[arg(long, value_enum, default_value = "mm")]
    pub ranges: RangesArg,
    /// Reply timeout per request, milliseconds.
    #[arg(long, default_value_t = 5000)]
    pub timeout_ms: u64,
    /// Server-side budget per request (deadline_ms), milliseconds.
    #[arg(long)]
    pub deadline_ms: Option<u32>,
    /// Robot names are <prefix><index>.
    #[arg(long, default_value = "sim-")]
    pub robot_prefix: String,
    /// Send a request that timed out or was answered OVERLOADED /
    /// SHUTTING_DOWN / NO_ACTIVE_MODEL again, up to N times, with backoff
    /// (fusionloc::client::RetryPolicy); errors then count requests that
    /// got no pose after all retries.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub retry: u32,
    /// Overall budget of one request with its retries, milliseconds
    /// (default: 2 x --timeout-ms).
    #[arg(long)]
    pub retry_deadline_ms: Option<u64>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Exit with an error when more than this fraction (0 to 1) of the
    /// requests got no pose. Without it, the run fails only when no request
    /// succeeded.
    #[arg(long, value_name = "FRACTION")]
    pub max_error_rate: Option<f64>,
    /// Behave as ROS 2 robots on rmw_zenoh instead (docs/ROS2.md): publish
    /// CompressedImage + LaserScan, call <ns>/fusionloc/relocalize, read
    /// <ns>/initialpose. The server needs --ros2-robot <ns>=<site> for each.
    #[command(flatten)]
    pub ros2: super::robots_ros2::Ros2FleetArgs,
}

/// Why a finished run counts as failed: no pose at all, or more errors than
/// `max_error_rate` allows.
fn run_verdict(requests: usize, ok: usize, max_error_rate: Option<f64>) -> Result<(), String> {
    if ok == 0 {
        return Err(format!("no request succeeded ({requests} sent)"));
    }
    let rate = 1.0 - ok as f64 / requests.max(1) as f64;
    match max_error_rate {
        Some(max) if rate > max => Err(format!(
            "{:.1} % of {requests} requests failed, more than the {:.1} % allowed",
            rate * 100.0,
            max * 100.0
        )),
        _ => Ok(()),
    }
}

fn image_format(bytes: &[u8]) -> anyhow::Result<ImageFormat> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Ok(ImageFormat::Jpeg)
    } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Ok(ImageFormat::Png)
    } else {
        bail!("neither JPEG nor PNG")
    }
}

fn load_frames(a: &RobotsArgs, ds: &Dataset) -> anyhow::Result<Vec<Vec<FleetFrame>>> {
    let names = ds.splits.get(&a.split)?.to_vec();
    let mut sequences = Vec::new();
    for name in names {
        let seq = ds.sequence(&name).with_context(|| {
            format!("sequence {name} listed in the {} split is missing", a.split)
        })?;
        let mut frames = Vec::new();
        for s in seq.samples.iter().take(a.max_frames) {
            let image = std::fs::read(&s.image)
                .with_context(|| format!("reading {}", s.image.display()))?;
            let format = image_format(&image).with_context(|| format!("{}", s.image.display()))?;
            let scan = LaserScan::read_file(&s.scan)
                .with_context(|| format!("reading {}", s.scan.display()))?;
            frames.push(FleetFrame {
                image: Arc::new(image),
                format,
                scan: Arc::new(scan),
                truth: Some(s.pose),
            });
        }
        if !frames.is_empty() {
            sequences.push(frames);
        }
    }
    if sequences.is_empty() {
        bail!(
            "the {} split of {} has no samples",
            a.split,
            ds.root.display()
        );
    }
    Ok(sequences)
}

pub fn run(a: RobotsArgs) -> anyhow::Result<()> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if a.count == 0 || !positive(a.rate) || !positive(a.duration) {
        bail!("--count, --rate and --duration must be positive");
    }
    if let Some(r) = a.max_error_rate {
        if !(0.0..=1.0).contains(&r) {
            bail!("--max-error-rate must be between 0 and 1");
        }
    }
    let ds = Dataset::open(&a.data).with_context(|| format!("opening {}", a.data.display()))?;
    let site = a.site.clone().unwrap_or_else(|| ds.meta.name.clone());
    let sequences = load_frames(&a, &ds)?;
    if a.ros2.ros2 {
        let verdict = |requests, ok| run_verdict(requests, ok, a.max_error_rate);
        let run = super::robots_ros2::Ros2Run {
            ros2: &a.ros2,
            zenoh_connect: &a.zenoh_connect,
            count: a.count,
            rate: a.rate,
            duration: a.duration,
            timeout_ms: a.timeout_ms,
            json: a.json,
        };
        return super::robots_ros2::run(&run, &sequences, verdict);
    }
    let cfg = FleetConfig {
        endpoints: a.zenoh_connect.clone(),
        site,
        robot_prefix: a.robot_prefix.clone(),
        count: a.count,
        rate_hz: a.rate,
        duration: Duration::from_secs_f64(a.duration),
        timeout: Duration::from_millis(a.timeout_ms),
        options: RequestOptions {
            transport: match a.transport {
                TransportArg::Query => Transport::Query,
                TransportArg::Pubsub => Transport::PubSub,
            },
            ranges: match a.ranges {
                RangesArg::M => RangeEncoding::Metres,
                RangesArg::Mm => RangeEncoding::Millimetres,
            },
            deadline_ms: a.deadline_ms,
            stamp_ns: None,
        },
    };
    tracing::info!(
        robots = cfg.count,
        site = %cfg.site,
        sequences = sequences.len(),
        frames = sequences.iter().map(Vec::len).sum::<usize>(),
        "starting fleet"
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let retry = RetryPolicy::new(
        a.retry,
        Duration::from_millis(a.retry_deadline_ms.unwrap_or(2 * a.timeout_ms)),
    );
    let report = rt.block_on(run_fleet_with(&cfg, &sequences, retry))?;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        out!("{}", report.to_text());
    }
    if let Err(why) = run_verdict(report.requests, report.ok, a.max_error_rate) {
        bail!("{why}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::run_verdict;

    #[test]
    fn a_run_fails_without_poses_or_above_the_error_rate() {
        assert!(run_verdict(10, 0, None).is_err());
        assert!(run_verdict(0, 0, None).is_err());
        assert!(run_verdict(10, 1, None).is_ok());
        assert!(run_verdict(10, 8, Some(0.1)).is_err());
        assert!(run_verdict(10, 9, Some(0.1)).is_ok());
        assert!(run_verdict(10, 10, Some(0.0)).is_ok());
    }
}
