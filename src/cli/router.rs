//! `fusionloc router`: Zenoh's own router, embedded (the zenoh crate in
//! router mode), for tests and small deployments; `zenohd` is the same
//! router as a separate program.

use anyhow::Context;
use clap::Args;

#[derive(Debug, Args)]
pub struct RouterArgs {
    /// Endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long = "listen", default_value = "tcp/127.0.0.1:7447")]
    pub listen: Vec<String>,
    /// Another router to join (repeatable), for a mesh of routers.
    #[arg(long = "connect")]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 config file to start from (TLS, access control...);
    /// the flags above apply on top of it.
    #[arg(long, conflicts_with = "rmw_zenohd")]
    pub config: Option<std::path::PathBuf>,
    /// Run with the routing settings of ROS 2's rmw_zenohd (failover
    /// brokering off, gossip as rmw_zenoh sets it): a stand-in for a
    /// robot's router, to check a deployment without a robot (docs/ROS2.md).
    #[arg(long)]
    pub rmw_zenohd: bool,
}

/// The router's Zenoh configuration: router mode, explicit endpoints, no
/// multicast scouting.
pub fn router_config(a: &RouterArgs) -> anyhow::Result<zenoh::Config> {
    if a.rmw_zenohd {
        return Ok(fusionloc::client::ros2::rmw_zenohd_config(
            &a.listen, &a.connect,
        )?);
    }
    let mut c = match &a.config {
        Some(p) => {
            zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => zenoh::Config::default(),
    };
    let mut set = |k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set("mode", "\"router\"".into())?;
    set("listen/endpoints", serde_json::json!(a.listen).to_string())?;
    set(
        "connect/endpoints",
        serde_json::json!(a.connect).to_string(),
    )?;
    set("scouting/multicast/enabled", "false".into())?;
    Ok(c)
}

pub fn run(a: RouterArgs) -> anyhow::Result<()> {
    let cfg = router_config(&a)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("router-io")
        .build()?;
    rt.block_on(async {
        let session = zenoh::open(cfg)
            .await
            .map_err(|e| anyhow::anyhow!("starting the zenoh router: {e}"))
            .with_context(|| format!("listening on {:?}", a.listen))?;
        tracing::info!(zid = %session.zid(), listen = ?a.listen, connect = ?a.connect, "router up");
        eprintln!(
            "fusionloc router: listening on {:?} (zid {}); Ctrl-C to stop",
            a.listen,
            session.zid()
        );
        super::serve::wait_for_signal().await;
        eprintln!("fusionloc router: stopping");
        session
            .close()
            .await
            .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_config_is_a_router_on_the_given_endpoints() {
        let a = RouterArgs {
            listen: vec!["tcp/127.0.0.1:17447".into()],
            connect: vec!["tcp/10.0.0.2:7447".into()],
            config: None,
            rmw_zenohd: false,
        };
        let c = router_config(&a).unwrap();
        let j = |k: &str| c.get_json(k).unwrap();
        assert_eq!(j("mode"), "\"router\"");
        assert!(j("listen/endpoints").contains("tcp/127.0.0.1:17447"));
        assert!(j("connect/endpoints").contains("tcp/10.0.0.2:7447"));
        assert_eq!(j("scouting/multicast/enabled"), "false");
        let c = router_config(&RouterArgs {
            rmw_zenohd: true,
            ..a
        })
        .unwrap();
        let j = |k: &str| c.get_json(k).unwrap();
        assert_eq!(j("mode"), "\"router\"");
        assert!(j("listen/endpoints").contains("tcp/127.0.0.1:17447"));
        assert_eq!(j("routing/router/peers_failover_brokering"), "false");
        assert_eq!(j("scouting/multicast/enabled"), "false");
    }
}
