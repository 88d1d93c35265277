//! ROS 2 robots reached the way a real rmw_zenoh deployment routes: through
//! a Zenoh router configured as `rmw_zenohd` ships (failover brokering off,
//! gossip as rmw_zenoh sets it), the robot's nodes as peer sessions that
//! connect only to it and listen on loopback only, and the server in each
//! setup docs/ROS2.md documents: a client of the robot's router, a client
//! of a fleet router the robots' routers join, or a router itself joined to
//! the robot's router. The Trigger call gets a pose on `initialpose`.
//!
//! The undocumented setup (the server a *peer* connected to the robot's
//! router) needs a second host to fail as it does on a real network (on one
//! host gossip lets the peers meet over loopback): the last test puts the
//! robot in a network namespace, and skips, saying why, where it cannot
//! make one (not root).

mod serve_common;

use fusionloc::client::ros2::{rmw_zenohd_config, RobotSession, SimRobot, SimRobotConfig};
use fusionloc::serve::ros2::{Ros2Bridge, Ros2Robot, Ros2Settings};
use fusionloc::serve::{open_session_retrying, Server, ServerOptions, ZenohSettings};
use serve_common::*;
use std::sync::Arc;
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(15);

async fn rmw_router(listen: &str, connect: &[String]) -> zenoh::Session {
    zenoh::open(rmw_zenohd_config(&[listen.to_string()], connect).unwrap())
        .await
        .unwrap()
}

/// A plain Zenoh router (the fleet's), as `fusionloc router` runs it.
async fn fleet_router(listen: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"router\"").unwrap();
    c.insert_json5("listen/endpoints", &serde_json::json!([listen]).to_string())
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    zenoh::open(c).await.unwrap()
}

/// The server's service and a Ros2Bridge serving `robot1` of `cafe`, on a
/// session in `mode` connected to `connect`.
async fn server(mode: &str, connect: &str) -> (Server, Ros2Bridge) {
    let ts_service = {
        let b: Arc<dyn fusionloc::serve::PoseBackend> = TestBackend::new(0.0);
        let service = fusionloc::serve::Service::new(
            fusionloc::serve::BatchConfig::default(),
            fusionloc::serve::Limits::default(),
            2,
        )
        .unwrap();
        service
            .add_site("cafe", None)
            .unwrap()
            .activate(fusionloc::serve::ActiveModel::new("v1", b));
        service
    };
    let settings = ZenohSettings {
        mode: mode.into(),
        listen: vec![],
        connect: vec![connect.into()],
        ..Default::default()
    };
    let cfg =
        fusionloc::serve::server_zenoh_config(&settings, &fusionloc::serve::Limits::default())
            .unwrap();
    let session = open_session_retrying(cfg, &settings).await.unwrap();
    let server = Server::start_on(ts_service.clone(), session, ServerOptions::default())
        .await
        .unwrap();
    let bridge = Ros2Bridge::start(
        ts_service,
        server.session().clone(),
        &Ros2Settings {
            node_name: None,
            robots: vec![Ros2Robot::from_flag("robot1=cafe", 0).unwrap()],
        },
    )
    .await
    .unwrap();
    (server, bridge)
}

/// The robot's node (rmw_zenoh peer of `router`) calls the service with a
/// fresh pair and must get the pose on initialpose.
async fn robot_gets_a_pose(router: &str) {
    let mut c = SimRobotConfig::new(0, "robot1");
    c.session = RobotSession::RmwNode;
    let robot = SimRobot::connect(&[router.to_string()], c).await.unwrap();
    robot.wait_for_service(T).await.unwrap();
    let t = publish_ros2_pair(&robot, 4).await;
    relocalize_ros2(&robot, t).await;
    robot.close().await.unwrap();
}

/// The server in `mode` connected to `server_connect`, a robot node of the
/// router at `robot_router`: one relocalization, then everything closed.
async fn served_through(mode: &str, server_connect: &str, robot_router: &str) {
    let (server, bridge) = server(mode, server_connect).await;
    robot_gets_a_pose(robot_router).await;
    bridge.shutdown().await;
    server.shutdown(Duration::from_secs(5)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_as_a_client_of_the_robots_rmw_zenohd() {
    bounded(async {
        let ep = free_endpoint();
        let router = rmw_router(&ep, &[]).await;
        served_through("client", &ep, &ep).await;
        router.close().await.unwrap();
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_router_the_robots_rmw_zenohd_joins_and_the_server_a_client_of_it() {
    bounded(async {
        let (fleet_ep, robot_ep) = (free_endpoint(), free_endpoint());
        let fleet = fleet_router(&fleet_ep).await;
        // On the robot: ZENOH_CONFIG_OVERRIDE='connect/endpoints=["<fleet>"]'.
        let robot_router = rmw_router(&robot_ep, std::slice::from_ref(&fleet_ep)).await;
        served_through("client", &fleet_ep, &robot_ep).await;
        robot_router.close().await.unwrap();
        fleet.close().await.unwrap();
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_as_a_router_joined_to_the_robots_rmw_zenohd() {
    bounded(async {
        let ep = free_endpoint();
        let router = rmw_router(&ep, &[]).await;
        served_through("router", &ep, &ep).await;
        router.close().await.unwrap();
    })
    .await;
}

/// A client server started before its router waits for it, serves as soon
/// as it is up, and serves again after the router restarts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_server_waits_for_its_router_and_survives_its_restart() {
    bounded(async {
        let ep = free_endpoint();
        let started = Instant::now();
        let ep2 = ep.clone();
        let pending = tokio::spawn(async move { server("client", &ep2).await });
        tokio::time::sleep(Duration::from_millis(1500)).await;
        assert!(!pending.is_finished(), "no router yet: still waiting");
        let router = rmw_router(&ep, &[]).await;
        let (server, bridge) = tokio::time::timeout(T, pending)
            .await
            .expect("the server came up once the router did")
            .unwrap();
        assert!(started.elapsed() >= Duration::from_millis(1500));
        robot_gets_a_pose(&ep).await;

        // The router restarts on the same port.
        router.close().await.unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        let router = rmw_router(&ep, &[]).await;
        // The client reconnects with Zenoh's retry period (1 s, up to 4 s);
        // its declarations follow it. The robot retries until it sees them.
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let mut c = SimRobotConfig::new(0, "robot1");
            c.session = RobotSession::RmwNode;
            let robot = SimRobot::connect(std::slice::from_ref(&ep), c)
                .await
                .unwrap();
            let seen = robot.wait_for_service(Duration::from_secs(3)).await.is_ok();
            robot.close().await.unwrap();
            if seen {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "the server never came back after the router restart"
            );
        }
        robot_gets_a_pose(&ep).await;
        bridge.shutdown().await;
        server.shutdown(Duration::from_secs(5)).await;
        router.close().await.unwrap();
    })
    .await;
}

// ---------------------------------------------------------------------------
// Two hosts: the robot in its own network namespace.

/// A network namespace with a veth pair to this host: the robot's "host".
/// The addresses are in 198.18.0.0/15 (RFC 2544's benchmarking range), only
/// on these two interfaces.
struct RobotHost {
    ns: String,
    host_ip: String,
    robot_ip: String,
}

impl RobotHost {
    fn create() -> Result<Self, String> {
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            return Err("not root: cannot make a network namespace".into());
        }
        let id = std::process::id();
        let ns = format!("flrobot{id}");
        let (h, r) = (format!("flh{id}"), format!("flr{id}"));
        let sub = (id % 64) * 4;
        let (host_ip, robot_ip) = (
            format!("198.18.3.{}", sub + 1),
            format!("198.18.3.{}", sub + 2),
        );
        let run = |args: &[&str]| -> Result<(), String> {
            let out = std::process::Command::new("ip")
                .args(args)
                .output()
                .map_err(|e| format!("ip {args:?}: {e}"))?;
            if out.status.success() {
                Ok(())
            } else {
                Err(format!(
                    "ip {args:?}: {}",
                    String::from_utf8_lossy(&out.stderr).trim()
                ))
            }
        };
        run(&["netns", "add", &ns])?;
        let host = Self {
            ns: ns.clone(),
            host_ip: host_ip.clone(),
            robot_ip: robot_ip.clone(),
        };
        run(&["link", "add", &h, "type", "veth", "peer", "name", &r])?;
        run(&["link", "set", &r, "netns", &ns])?;
        run(&["addr", "add", &format!("{host_ip}/30"), "dev", &h])?;
        run(&["link", "set", &h, "up"])?;
        let inside = |args: &[&str]| {
            let mut v = vec!["netns", "exec", &ns, "ip"];
            v.extend_from_slice(args);
            run(&v)
        };
        inside(&["addr", "add", &format!("{robot_ip}/30"), "dev", &r])?;
        inside(&["link", "set", &r, "up"])?;
        inside(&["link", "set", "lo", "up"])?;
        Ok(host)
    }

    /// `fusionloc` run on the robot's host.
    fn command(&self) -> std::process::Command {
        let mut c = std::process::Command::new("ip");
        c.args(["netns", "exec", &self.ns, env!("CARGO_BIN_EXE_fusionloc")]);
        c.env("FUSIONLOC_LOG", "warn");
        c
    }
}

impl Drop for RobotHost {
    fn drop(&mut self) {
        // Deleting the namespace removes the veth pair with it.
        let _ = std::process::Command::new("ip")
            .args(["netns", "del", &self.ns])
            .output();
    }
}

/// `fusionloc robots --ros2 --ros2-router ...` on the robot's host: one
/// robot (`robot0`) with its own rmw_zenohd; the report's JSON, or stderr.
fn robots_on(
    host: &RobotHost,
    data: &std::path::Path,
    extra: &[&str],
) -> Result<serde_json::Value, String> {
    let out = host
        .command()
        .args(["robots", "--ros2", "--data"])
        .arg(data)
        .args(["--count", "1", "--rate", "4", "--duration", "1", "--json"])
        .args(["--ros2-router", "tcp/0.0.0.0:7447"])
        .args(extra)
        .output()
        .map_err(|e| e.to_string())?;
    if out.status.success() {
        serde_json::from_slice(&out.stdout).map_err(|e| e.to_string())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).into_owned())
    }
}

fn serve(model: &std::path::Path, dir: &std::path::Path, extra: &[&str]) -> Child {
    Child(
        std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
            .env("FUSIONLOC_LOG", "warn")
            .args(["serve", "--stats-interval", "0", "--no-admin"])
            .arg("--model")
            .arg(format!("set01={}", model.display()))
            .args(["--ros2-robot", "robot0=set01", "--registry"])
            .arg(dir.join(format!("registry-{}", extra.join("-").replace('/', "_"))))
            .args(extra)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    )
}

/// The operator's check on one host, all three commands as documented:
/// `fusionloc router --rmw-zenohd` stands in for the robot's router, the
/// server joins it with `--zenoh-connect` (a client by default with
/// `--ros2-robot`), and `robots --ros2 --ros2-nodes` are its nodes, here
/// as Rolling 0.12 robots (images on the buffer-aware channels only).
#[test]
fn the_cli_check_through_an_rmw_zenohd_router() {
    let dir = tempfile::tempdir().unwrap();
    let (data, model) = dataset_and_model(dir.path());
    let ep = free_endpoint();
    let _router = Child(
        std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
            .args(["router", "--rmw-zenohd", "--listen", &ep])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let server = serve(&model, dir.path(), &["--zenoh-connect", &ep]);
    let mut last = String::new();
    for _ in 0..5 {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
            .env("FUSIONLOC_LOG", "warn")
            .args([
                "robots",
                "--ros2",
                "--ros2-nodes",
                "--zenoh-connect",
                &ep,
                "--data",
            ])
            .arg(&data)
            .args(["--count", "1", "--rate", "4", "--duration", "1", "--json"])
            // Buffer-aware images, compact attachments.
            .args(["--ros2-release", "rolling/0.12.0"])
            .output()
            .unwrap();
        if out.status.success() {
            assert_served(&serde_json::from_slice(&out.stdout).unwrap());
            // A client of the router: no start-up warning about peers.
            let log = server.stop();
            assert!(!log.contains("forwards nothing between peers"), "{log}");
            return;
        }
        last = String::from_utf8_lossy(&out.stderr).into_owned();
        std::thread::sleep(Duration::from_millis(300));
    }
    panic!("robots --ros2 --ros2-nodes never succeeded: {last}");
}

fn assert_served(report: &serde_json::Value) {
    let requests = report["requests"].as_u64().unwrap();
    assert!(requests >= 2, "{report}");
    assert_eq!(report["ok"].as_u64().unwrap(), requests, "{report}");
    assert_eq!(
        report["initialpose_received"].as_u64().unwrap(),
        requests,
        "{report}"
    );
}

/// On two hosts: the documented setups carry the robot's calls; the old
/// documented one (a peer server connected to the robot's rmw_zenohd)
/// delivers nothing, and the server says why.
#[test]
fn across_hosts_the_documented_setups_deliver_and_a_peer_server_does_not() {
    let host = match RobotHost::create() {
        Ok(h) => h,
        Err(why) => {
            eprintln!("skipped: {why} (this test needs a network namespace for the robot)");
            return;
        }
    };
    let dir = tempfile::tempdir().unwrap();
    let (data, model) = dataset_and_model(dir.path());
    let robot_router = format!("tcp/{}:7447", host.robot_ip);

    // 1. One robot: the server a client of the robot's rmw_zenohd (the
    //    default now with --ros2-robot and --zenoh-connect). The server
    //    starts first and waits for the router.
    let server = serve(&model, dir.path(), &["--zenoh-connect", &robot_router]);
    let report = robots_on(&host, &data, &[]).unwrap_or_else(|e| panic!("client setup: {e}"));
    assert_served(&report);
    drop(server);

    // 2. A fleet: a fleet router on this host, the robot's rmw_zenohd joins
    //    it, the server is a client of it.
    let fleet_ep = format!("tcp/{}:{}", host.host_ip, 17447 + std::process::id() % 1000);
    let fleet = Child(
        std::process::Command::new(env!("CARGO_BIN_EXE_fusionloc"))
            .args(["router", "--listen", &fleet_ep])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let server = serve(&model, dir.path(), &["--zenoh-connect", &fleet_ep]);
    let report = robots_on(&host, &data, &["--ros2-router-connect", &fleet_ep])
        .unwrap_or_else(|e| panic!("fleet setup: {e}"));
    assert_served(&report);
    drop(server);
    drop(fleet);

    // 3. The old docs: a peer server connected to the robot's router. The
    //    robot never sees the service; the server warns that nothing came.
    let server = serve(
        &model,
        dir.path(),
        &["--zenoh-mode", "peer", "--zenoh-connect", &robot_router],
    );
    let started = Instant::now();
    let e = robots_on(&host, &data, &[])
        .expect_err("a peer server behind rmw_zenohd must not be reached");
    assert!(e.contains("did not appear in the ROS graph"), "{e}");
    // The silent-robot warning comes 5 s after start.
    std::thread::sleep(Duration::from_secs(6).saturating_sub(started.elapsed()));
    let log = server.stop();
    assert!(
        log.contains("forwards nothing between peers"),
        "start-up warning missing: {log}"
    );
    assert!(
        log.contains("nothing from ROS 2 robot /robot0 (domain 0) arrived within 5 s"),
        "silent-robot warning missing: {log}"
    );
}
