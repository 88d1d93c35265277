//! `fusionloc robots --ros2`: the simulated fleet as ROS 2 robots on rmw_zenoh.

use super::robots::RobotsArgs;
use anyhow::bail;
use clap::{Args, ValueEnum};
use fusionloc::client::fleet::FleetFrame;
use fusionloc::client::ros2::{run_ros2_fleet, Ros2FleetConfig};
use fusionloc::ros::rmw::AttachmentLayout;
use std::time::Duration;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LayoutArg {
    /// rmw_zenoh 0.2.4+ (Jazzy), 0.6.0+ (Kilted), Rolling.
    Compact,
    /// rmw_zenoh 0.2.0 to 0.2.3 (Jazzy).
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
}

pub fn run(
    a: &RobotsArgs,
    sequences: &[Vec<FleetFrame>],
    verdict: impl Fn(usize, usize) -> Result<(), String>,
) -> anyhow::Result<()> {
    let cfg = Ros2FleetConfig {
        endpoints: a.zenoh_connect.clone(),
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
    };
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
