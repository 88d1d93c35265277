//! `fusionloc models`: the operator's client for the admin API.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct ModelsArgs {
    /// Admin API base URL.
    #[arg(
        long,
        default_value = "http://127.0.0.1:8080",
        env = "FUSIONLOC_ADMIN_URL"
    )]
    pub server: String,
    /// Bearer token for mutating calls.
    #[arg(long, env = "FUSIONLOC_ADMIN_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    #[command(subcommand)]
    pub command: ModelsCommand,
}

#[derive(Debug, Subcommand)]
pub enum ModelsCommand {
    /// Upload a model file for a site (validated by the server before it is stored).
    Upload {
        #[arg(long)]
        site: String,
        /// The model's safetensors file.
        file: PathBuf,
        /// Activate the new version right away.
        #[arg(long)]
        activate: bool,
        /// Store it even if the model's metadata names another site.
        #[arg(long)]
        force: bool,
    },
    /// List sites, or a site's versions with --site.
    List {
        #[arg(long)]
        site: Option<String>,
    },
    /// Activate a version (also how to roll back).
    Activate {
        #[arg(long)]
        site: String,
        version: u64,
    },
    /// Delete a version (refused for the active one).
    Delete {
        #[arg(long)]
        site: String,
        version: u64,
    },
    /// A site's serving statistics.
    Stats {
        #[arg(long)]
        site: String,
    },
}

async fn send(req: reqwest::RequestBuilder) -> Result<serde_json::Value> {
    let resp = req.send().await.context("admin API request failed")?;
    let status = resp.status();
    let text = resp.text().await.context("reading admin API reply")?;
    if !status.is_success() {
        let detail = serde_json::from_str::<serde_json::Value>(&text)
            .ok()
            .and_then(|v| {
                Some(format!(
                    "{}: {}",
                    v.get("title")?.as_str()?,
                    v.get("detail")?.as_str()?
                ))
            })
            .unwrap_or(text);
        bail!("{status}: {detail}");
    }
    if text.is_empty() {
        return Ok(serde_json::Value::Null);
    }
    serde_json::from_str(&text).context("admin API reply is not JSON")
}

pub fn run(args: ModelsArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(run_async(args))
}

async fn run_async(args: ModelsArgs) -> Result<()> {
    let client = reqwest::Client::new();
    let base = args.server.trim_end_matches('/').to_string();
    let auth = |r: reqwest::RequestBuilder| match &args.token {
        Some(t) => r.bearer_auth(t),
        None => r,
    };
    let out = match &args.command {
        ModelsCommand::Upload {
            site,
            file,
            activate,
            force,
        } => {
            let bytes =
                std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
            let url = format!("{base}/v1/sites/{site}/models?activate={activate}&force={force}");
            send(auth(
                client
                    .post(url)
                    .header("content-type", "application/octet-stream")
                    .body(bytes),
            ))
            .await?
        }
        ModelsCommand::List { site: None } => send(client.get(format!("{base}/v1/sites"))).await?,
        ModelsCommand::List { site: Some(site) } => {
            send(client.get(format!("{base}/v1/sites/{site}/models"))).await?
        }
        ModelsCommand::Activate { site, version } => {
            send(auth(client.post(format!(
                "{base}/v1/sites/{site}/models/{version}/activate"
            ))))
            .await?
        }
        ModelsCommand::Delete { site, version } => {
            send(auth(
                client.delete(format!("{base}/v1/sites/{site}/models/{version}")),
            ))
            .await?;
            serde_json::json!({"deleted": {"site": site, "version": version}})
        }
        ModelsCommand::Stats { site } => {
            send(client.get(format!("{base}/v1/sites/{site}/stats"))).await?
        }
    };
    outln!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
