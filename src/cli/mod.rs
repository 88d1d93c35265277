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
    /// Simulated sites: generate datasets, preview floor plans.
    Sim(sim::SimArgs),
    /// Dataset tools: validate a dataset folder.
    Data(data::DataArgs),
    /// Train a model on a dataset (the paper's recipe; resumable).
    Train(train::TrainArgs),
    /// A model's median/mean errors on a dataset split, with optional plots.
    Eval(eval::EvalArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Models(a) => models::run(a),
        Command::Model(a) => model::run(a),
        Command::Predict(a) => predict::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Robots(a) => robots::run(a),
        Command::Sim(a) => sim::run(a),
        Command::Data(a) => data::run(a),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
    }
}
