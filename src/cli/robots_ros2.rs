//! `fusionloc robots --ros2`: the simulated fleet as ROS 2 robots on rmw_zenoh.

use anyhow::bail;
use clap::{Args, ValueEnum};
use fusionloc::client::fleet::FleetFrame;
use fusionloc::client::ros2::{run_ros2_fleet, OwnRouter, RobotSession, Ros2FleetConfig};
use fusionloc::ros::rmw::{AttachmentLayout, RmwRelease};
use std::time::Duration;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LayoutArg {
    /// Jazzy 0.2.4+, Kilted, Rolling 0.6.0+, Lyrical, Humble 0.1.2+.
    Compact,
    /// Jazzy 0.2.0 to 0.2.3, Rolling up to 0.5.0, Humble 0.1.0 and 0.1.1.
    Labelled,
}

#[derive(Debug, Args)]
pub struct Ros2FleetArgs {
    /// Run as ROS 2 robots (rmw_zenoh wire format) instead of protobuf clients.
    #[arg(long)]
    pub ros2: bool,
    /// ROS_DOMAIN_ID of the simulated robots.
    #[arg(long = "ros2-domain", default_value_t = 0)]
    pub ros2_domain: u32,
    /// Robot i has the namespace <prefix><i> (robot0, robot1, ...).
    #[arg(long = "ros2-namespace-prefix", default_value = "robot")]
    pub ros2_namespace_prefix: String,
    /// Attachment layout the robots' rmw_zenoh release writes.
    #[arg(long = "ros2-attachment", value_enum, default_value = "compact")]
    pub ros2_attachment: LayoutArg,
    /// Run the robots as a real rmw_zenoh deployment does: an rmw_zenohd
    /// (router, failover brokering off) listening here, e.g.
    /// tcp/0.0.0.0:7447, and each robot's node a peer of it that listens on
    /// loopback only (--zenoh-connect is not used).
    #[arg(long = "ros2-router", value_name = "LISTEN")]
    pub ros2_router: Option<String>,
    /// Where the --ros2-router router connects (repeatable): the fleet
    /// router, as ZENOH_CONFIG_OVERRIDE='connect/endpoints=[...]' does on a
    /// robot. None: the server connects to the robots' router.
    #[arg(long = "ros2-router-connect", requires = "ros2_router")]
    pub ros2_router_connect: Vec<String>,
    /// The robots' sessions are rmw_zenoh node peers of the --zenoh-connect
    /// router (a real rmw_zenohd), instead of Zenoh clients.
    #[arg(long = "ros2-nodes", conflicts_with = "ros2_router")]
    pub ros2_nodes: bool,
    /// Publish images as Rolling 0.12 / Lyrical 0.10.5 do (buffer-aware:
    /// only on each subscription's `_buf_cpu` / `_buf/<gid>` channel).
    #[arg(long = "ros2-buffer-aware")]
    pub ros2_buffer_aware: bool,
    /// Act as this rmw_zenoh_cpp release, e.g. jazzy/0.2.3 or
    /// rolling/0.12.0: sets the attachment layout, buffer-aware images and
    /// (Humble) keys without type hashes.
    #[arg(long = "ros2-release", value_name = "DISTRO/VERSION", conflicts_with_all = ["ros2_attachment", "ros2_buffer_aware"])]
    pub ros2_release: Option<RmwRelease>,
}

/// What a ROS 2 fleet run takes from `fusionloc robots`' arguments (the
/// common ones; `robots` builds it, so this file does not import it).
pub struct Ros2Run<'a> {
    pub ros2: &'a Ros2FleetArgs,
    pub zenoh_connect: &'a [String],
    pub count: usize,
    /// Requests per robot per second.
    pub rate: f64,
    /// Seconds.
    pub duration: f64,
    pub timeout_ms: u64,
    pub json: bool,
}

pub fn run(
    a: &Ros2Run<'_>,
    sequences: &[Vec<FleetFrame>],
    verdict: impl Fn(usize, usize) -> Result<(), String>,
) -> anyhow::Result<()> {
    let mut cfg = Ros2FleetConfig {
        endpoints: a.zenoh_connect.to_vec(),
        domain: a.ros2.ros2_domain,
        namespace_prefix: a.ros2.ros2_namespace_prefix.clone(),
        count: a.count,
        rate_hz: a.rate,
        duration: Duration::from_secs_f64(a.duration),
        timeout: Duration::from_millis(a.timeout_ms),
        layout: match a.ros2.ros2_attachment {
            LayoutArg::Compact => AttachmentLayout::Compact,
            LayoutArg::Labelled => AttachmentLayout::Labelled,
        },
        session: if a.ros2.ros2_nodes {
            RobotSession::RmwNode
        } else {
            RobotSession::Client
        },
        own_router: a.ros2.ros2_router.clone().map(|listen| OwnRouter {
            listen,
            connect: a.ros2.ros2_router_connect.clone(),
        }),
        buffer_aware: a.ros2.ros2_buffer_aware,
        humble: false,
    };
    if let Some(r) = a.ros2.ros2_release {
        cfg.as_release(r);
    }
    tracing::info!(
        robots = cfg.count,
        domain = cfg.domain,
        "starting ROS 2 fleet"
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let report = rt.block_on(run_ros2_fleet(&cfg, sequences))?;
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        out!("{}", report.to_text());
    }
    if let Err(why) = verdict(report.requests, report.ok) {
        bail!("{why}");
    }
    Ok(())
}
