//! The `fusionloc` command line: one small module per subcommand.

use clap::{Parser, Subcommand};

mod arch;
mod data;
mod data_mcap;
mod demo;
pub mod eval;
pub mod model;
mod models;
pub mod predict;
mod robots;
mod robots_ros2;
mod router;
pub mod serve;
mod sim;
pub mod train;

#[derive(Debug, Parser)]
#[command(
    name = "fusionloc",
    version,
    about = "FusionLoc fleet relocalization: model, simulator, trainer and service"
)]
pub struct Cli {
    /// Log filter (tracing EnvFilter syntax), e.g. `info` or `fusionloc=debug`.
    /// Zenoh's own logs stay at `warn` unless the filter names `zenoh`
    /// (e.g. `info,zenoh=info`).
    #[arg(long, global = true, env = "FUSIONLOC_LOG", default_value = "info")]
    pub log: String,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// The whole story on embedded defaults: simulate, train, serve, upload, run robots, report.
    Demo(demo::DemoArgs),
    // Each subcommand module adds its variant here.
    /// Operate the admin API: upload, list, activate and delete site models.
    Models(models::ModelsArgs),
    /// Create, inspect, import into and benchmark model files.
    Model(model::ModelArgs),
    /// Predict a pose from an image and a scan with a model file.
    Predict(predict::PredictArgs),
    /// Run the fleet relocalization server over Zenoh.
    Serve(serve::ServeArgs),
    /// Run simulated robots replaying a dataset against a server.
    Robots(robots::RobotsArgs),
    /// Run a Zenoh router (embedded) for robots and sharded servers.
    Router(router::RouterArgs),
    /// Simulated sites: generate datasets, preview floor plans.
    Sim(sim::SimArgs),
    /// Dataset tools: validate a dataset folder.
    Data(data::DataArgs),
    /// Train a model on a dataset (the paper's recipe; resumable).
    Train(train::TrainArgs),
    /// A model's median/mean errors on a dataset split, with optional plots.
    Eval(eval::EvalArgs),
}

/// `cpu` or `cuda:N` (`cuda` = `cuda:0`).
pub fn parse_device(s: &str) -> anyhow::Result<candle_core::Device> {
    let s = s.trim().to_ascii_lowercase();
    if s == "cpu" {
        return Ok(candle_core::Device::Cpu);
    }
    let ordinal = match s.strip_prefix("cuda") {
        Some("") => 0,
        Some(rest) => match rest.strip_prefix(':').map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => anyhow::bail!("bad device `{s}`: expected cpu or cuda:N"),
        },
        None => anyhow::bail!("bad device `{s}`: expected cpu or cuda:N"),
    };
    if !cfg!(feature = "cuda") {
        anyhow::bail!(
            "device `{s}` needs a build with CUDA: cargo build --release --features cuda"
        );
    }
    use anyhow::Context as _;
    candle_core::Device::new_cuda(ordinal).with_context(|| format!("opening CUDA device {ordinal}"))
}

/// The log filter for `--log`: Zenoh's INFO chatter (sessions, links,
/// scouting) is kept at WARN unless the user's filter mentions zenoh.
pub fn log_filter(user: &str) -> String {
    if user.contains("zenoh") {
        user.to_string()
    } else if user.trim().is_empty() {
        "zenoh=warn".to_string()
    } else {
        format!("{user},zenoh=warn")
    }
}

/// Inference commands turn candle's own element-wise thread pool off (unless
/// `CANDLE_NUM_THREADS` is set): its worker spins for a while after every
/// op, and between the many small per-sample ops of the model's tail it
/// competes with the conv engines' rayon threads for the two cores (model
/// bench measured 25 ms instead of 94-114 ms per sample on a loaded host,
/// docs/PERFORMANCE.md). candle's matmuls keep their rayon threads.
fn single_threaded_candle_elementwise() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // Before any candle op: the pool is sized once, on first use. No
        // other thread of ours exists yet.
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    if matches!(
        cli.command,
        Command::Predict(_) | Command::Serve(_) | Command::Eval(_) | Command::Model(_)
    ) {
        single_threaded_candle_elementwise();
    }
    match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Models(a) => models::run(a),
        Command::Model(a) => model::run(a),
        Command::Predict(a) => predict::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Robots(a) => robots::run(a),
        Command::Router(a) => router::run(a),
        Command::Sim(a) => sim::run(a),
        Command::Data(a) => data::run(a),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn zenoh_logs_at_warn_unless_asked_for() {
        assert_eq!(super::log_filter("info"), "info,zenoh=warn");
        assert_eq!(super::log_filter("debug,zenoh=debug"), "debug,zenoh=debug");
        assert_eq!(super::log_filter(""), "zenoh=warn");
    }
}
