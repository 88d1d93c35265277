//! The `fusionloc` command line: one small module per subcommand.

use clap::{Parser, Subcommand};

pub mod eval;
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
    // Each subcommand module adds its variant here.
    /// Train a model on a dataset (the paper's recipe; resumable).
    Train(train::TrainArgs),
    /// A model's median/mean errors on a dataset split, with optional plots.
    Eval(eval::EvalArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
    }
}
