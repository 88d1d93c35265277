//! `fusionloc data`: dataset tools.

use clap::{Args, Subcommand};
use fusionloc::data::{check, CheckOptions};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct DataArgs {
    #[command(subcommand)]
    pub command: DataCommand,
}

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Validate a dataset folder; exits non-zero when problems are found.
    Check {
        dir: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
        /// Skip decoding the images (faster).
        #[arg(long)]
        no_decode: bool,
        /// Example problems listed per kind and sequence.
        #[arg(long, default_value_t = 3)]
        examples: usize,
    },
    /// Import ROS 2 bags (MCAP) as a dataset: images, scans and poses.
    ImportMcap(Box<super::data_mcap::ImportMcapArgs>),
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Check {
            dir,
            json,
            no_decode,
            examples,
        } => {
            let opts = CheckOptions {
                decode_images: !no_decode,
                examples,
            };
            let report = check(&dir, &opts);
            if json {
                outln!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                out!("{report}");
            }
            if report.is_ok() {
                Ok(())
            } else {
                std::process::exit(2);
            }
        }
        DataCommand::ImportMcap(a) => super::data_mcap::run(*a),
    }
}
