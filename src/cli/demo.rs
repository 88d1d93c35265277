//! `fusionloc demo`: the whole story on one machine, on embedded defaults.
//!
//! It runs the same commands an operator would, as child processes of this
//! binary: generate a simulated site, train a small FusionLoc model, evaluate
//! it, start `fusionloc serve` (embedded Zenoh + admin API), upload the model
//! through the HTTP API, replay the eval sequences with `fusionloc robots`,
//! then write a report with the computed errors and latencies.

use anyhow::{bail, Context, Result};
use clap::Args;
use fusionloc::train::metrics::EvalReport;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Folder for the dataset, model, plots, registry and report.
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// The smallest setting (what CI runs): a tiny site, a few epochs, a short fleet run.
    #[arg(long)]
    pub quick: bool,
    /// Keep one frame in N of the simulated 1.5 Hz run (fewer samples, same routes).
    #[arg(long)]
    pub stride: Option<usize>,
    /// Training epochs.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Simulated robots.
    #[arg(long)]
    pub robots: Option<usize>,
    /// Length of the fleet run, seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// The settings a demo run uses.
#[derive(Debug, Clone, serde::Serialize)]
struct Settings {
    site: &'static str,
    stride: usize,
    epochs: usize,
    robots: usize,
    duration_s: f64,
    seed: u64,
    image_size: usize,
    points: usize,
    d: usize,
    heads: usize,
    layers: usize,
    batch: usize,
    lr: f64,
}

impl Settings {
    fn from(a: &DemoArgs) -> Self {
        let (stride, epochs, robots, duration) = if a.quick {
            (50, 3, 2, 6.0)
        } else {
            (20, 100, 4, 20.0)
        };
        Settings {
            site: "set01",
            stride: a.stride.unwrap_or(stride),
            epochs: a.epochs.unwrap_or(epochs),
            robots: a.robots.unwrap_or(robots),
            duration_s: a.duration.unwrap_or(duration),
            seed: a.seed,
            image_size: 64,
            points: 128,
            d: 128,
            heads: 2,
            layers: 2,
            batch: 8,
            lr: 1e-3,
        }
    }
}

fn step(n: usize, what: &str) {
    eprintln!("\n=== [{n}/6] {what}");
}

fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("locating the fusionloc binary")
}

/// Runs `fusionloc <args>` to completion, its output shown to the user.
fn run_cmd(args: &[String]) -> Result<()> {
    eprintln!("$ fusionloc {}", args.join(" "));
    let status = Command::new(exe()?)
        .args(args)
        .stdin(Stdio::null())
        .status()
        .with_context(|| format!("starting fusionloc {}", args[0]))?;
    if !status.success() {
        bail!("fusionloc {} failed ({status})", args.join(" "));
    }
    Ok(())
}

fn free_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(l.local_addr()?.port())
}

fn s<T: ToString>(v: T) -> String {
    v.to_string()
}

/// The server child; stopped gracefully (SIGTERM) when dropped.
struct ServerProcess {
    child: Child,
}

impl ServerProcess {
    fn stop(&mut self) {
        if let Ok(Some(_)) = self.child.try_wait() {
            return;
        }
        #[cfg(unix)]
        {
            let _ = Command::new("kill")
                .arg("-TERM")
                .arg(self.child.id().to_string())
                .status();
            let deadline = Instant::now() + Duration::from_secs(20);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        self.stop();
    }
}

async fn wait_http(client: &reqwest::Client, url: &str, timeout: Duration) -> Result<()> {
    let start = Instant::now();
    loop {
        if let Ok(r) = client.get(url).send().await {
            if r.status().is_success() {
                return Ok(());
            }
        }
        if start.elapsed() > timeout {
            bail!("{url} not ready after {:?}", timeout);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn f(v: &Value, path: &[&str]) -> Option<f64> {
    let mut cur = v;
    for p in path {
        cur = cur.get(p)?;
    }
    cur.as_f64()
}

pub fn run(a: DemoArgs) -> Result<()> {
    let st = Settings::from(&a);
    let started = Instant::now();
    let out = a.out.clone();
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let data = out.join("data");
    let model = out.join("model.safetensors");
    let plots = out.join("plots");
    let registry = out.join("registry");
    let eval_json = out.join("eval.json");
    let p = |x: &Path| x.display().to_string();
    eprintln!(
        "fusionloc demo: site {} (1 frame in {}), FusionLoc-BN small model, {} epochs, {} robots for {} s; output in {}",
        st.site,
        st.stride,
        st.epochs,
        st.robots,
        st.duration_s,
        out.display()
    );

    step(1, "simulate the serving robot in site set01");
    run_cmd(&[
        s("sim"),
        s("generate"),
        s("--site"),
        s(st.site),
        s("--stride"),
        s(st.stride),
        s("--seed"),
        s(st.seed),
        s("--out"),
        p(&data),
        s("--overwrite"),
    ])?;

    step(
        2,
        "train a small FusionLoc model (camera + 2D LiDAR, MHSA fusion)",
    );
    let t_train = Instant::now();
    run_cmd(&[
        s("train"),
        s("--data"),
        p(&data),
        s("--variant"),
        s("fusionloc"),
        s("--norm"),
        s("bn"),
        s("--backbone"),
        s("small"),
        s("--image-size"),
        s(st.image_size),
        s("--points"),
        s(st.points),
        s("--d-img"),
        s(st.d),
        s("--d-scan"),
        s(st.d),
        s("--heads"),
        s(st.heads),
        s("--layers"),
        s(st.layers),
        s("--batch"),
        s(st.batch),
        s("--lr"),
        s(st.lr),
        s("--epochs"),
        s(st.epochs),
        s("--eval-every"),
        s(st.epochs),
        s("--seed"),
        s(st.seed),
        // The paper's colour jitter needs far more epochs than a demo has
        // (docs/RESULTS.md); random crops stay on.
        s("--no-jitter"),
        s("--out"),
        p(&model),
    ])?;
    let train_s = t_train.elapsed().as_secs_f64();

    step(3, "evaluate it offline on the eval sequences (plots too)");
    run_cmd(&[
        s("eval"),
        s("--data"),
        p(&data),
        s("--model"),
        p(&model),
        s("--plots"),
        p(&plots),
        s("--json-out"),
        p(&eval_json),
    ])?;
    let eval_doc: Value = serde_json::from_slice(
        &std::fs::read(&eval_json).with_context(|| format!("reading {}", eval_json.display()))?,
    )
    .context("eval JSON")?;
    let eval: EvalReport = serde_json::from_value(
        eval_doc
            .get("report")
            .cloned()
            .context("eval JSON has no report")?,
    )
    .context("eval JSON report")?;

    step(4, "start the fleet server (embedded Zenoh + admin API)");
    let zport = free_port()?;
    let aport = free_port()?;
    let zenoh = format!("tcp/127.0.0.1:{zport}");
    let admin = format!("http://127.0.0.1:{aport}");
    let _ = std::fs::remove_dir_all(&registry);
    let server_args = [
        s("serve"),
        s("--zenoh-listen"),
        zenoh.clone(),
        s("--admin-listen"),
        format!("127.0.0.1:{aport}"),
        s("--registry"),
        p(&registry),
        s("--stats-interval"),
        s(0),
    ];
    eprintln!("$ fusionloc {}", server_args.join(" "));
    let mut server = ServerProcess {
        child: Command::new(exe()?)
            .args(server_args)
            .stdin(Stdio::null())
            .env("FUSIONLOC_LOG", "warn")
            .spawn()
            .context("starting fusionloc serve")?,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    // The server closes keep-alive connections idle for 10 s
    // (`[admin] header_read_timeout_ms`); this runtime does not run between
    // steps, so the pool would not notice and would reuse a closed one for
    // the stats request after the robots' run. Idle connections are
    // retired before that.
    let client = reqwest::Client::builder()
        .pool_idle_timeout(Duration::from_secs(5))
        .build()?;
    rt.block_on(async {
        wait_http(
            &client,
            &format!("{admin}/healthz"),
            Duration::from_secs(60),
        )
        .await?;

        step(5, "upload the model through the admin API and activate it");
        let bytes = std::fs::read(&model)?;
        eprintln!(
            "POST {admin}/v1/sites/{}/models?activate=true ({} bytes)",
            st.site,
            bytes.len()
        );
        let resp = client
            .post(format!("{admin}/v1/sites/{}/models?activate=true", st.site))
            .header("content-type", "application/octet-stream")
            .body(bytes)
            .send()
            .await
            .context("uploading the model")?;
        let status = resp.status();
        let body: Value = resp.json().await.unwrap_or(Value::Null);
        if !status.is_success() {
            bail!("upload refused: {status} {body}");
        }
        eprintln!(
            "stored as version {} (sha256 {})",
            body.get("version").cloned().unwrap_or(Value::Null),
            body.get("sha256").and_then(Value::as_str).unwrap_or("?")
        );
        wait_http(&client, &format!("{admin}/readyz"), Duration::from_secs(60)).await?;
        Ok::<_, anyhow::Error>(())
    })?;

    step(
        6,
        "run simulated robots against it (replaying the eval sequences)",
    );
    let robots_args = [
        s("robots"),
        s("--zenoh-connect"),
        zenoh.clone(),
        s("--data"),
        p(&data),
        s("--site"),
        s(st.site),
        s("--count"),
        s(st.robots),
        s("--rate"),
        s(1.5),
        s("--duration"),
        s(st.duration_s),
        s("--json"),
    ];
    eprintln!("$ fusionloc {}", robots_args.join(" "));
    let fleet_out = Command::new(exe()?)
        .args(robots_args)
        .stdin(Stdio::null())
        .stderr(Stdio::inherit())
        .output()
        .context("starting fusionloc robots")?;
    if !fleet_out.status.success() {
        bail!("fusionloc robots failed ({})", fleet_out.status);
    }
    let fleet: Value = serde_json::from_slice(&fleet_out.stdout).context("robots JSON report")?;
    let site_stats: Value = rt.block_on(async {
        let r = client
            .get(format!("{admin}/v1/sites/{}/stats", st.site))
            .send()
            .await?;
        Ok::<_, anyhow::Error>(r.json().await.unwrap_or(Value::Null))
    })?;
    server.stop();

    let report = Report {
        settings: &st,
        train_s,
        eval: &eval,
        fleet: &fleet,
        site_stats: &site_stats,
        total_s: started.elapsed().as_secs_f64(),
        out: &out,
    };
    let md = report.markdown();
    std::fs::write(out.join("report.md"), &md)?;
    std::fs::write(
        out.join("report.json"),
        serde_json::to_vec_pretty(&serde_json::json!({
            "settings": st, "train_seconds": train_s, "eval": eval, "fleet": fleet,
            "site_stats": site_stats, "total_seconds": report.total_s,
        }))?,
    )?;
    outln!("{md}");
    eprintln!("report: {}", out.join("report.md").display());
    Ok(())
}

struct Report<'a> {
    settings: &'a Settings,
    train_s: f64,
    eval: &'a EvalReport,
    fleet: &'a Value,
    site_stats: &'a Value,
    total_s: f64,
    out: &'a Path,
}

impl Report<'_> {
    fn markdown(&self) -> String {
        let st = self.settings;
        let avg = &self.eval.average;
        let (pm, pmean) = (avg.median_position_m, avg.mean_position_m);
        let (om, omean) = (avg.median_orientation_deg, avg.mean_orientation_deg);
        let fl = self.fleet;
        let g = |k: &[&str]| f(fl, k).unwrap_or(f64::NAN);
        let mut md = String::new();
        md += "# FusionLoc demo report\n\n";
        md += &format!(
            "Site `{}` (simulated, 1 frame in {} of the 1.5 Hz run, seed {}); FusionLoc-BN, small backbone, {}x{} images, {} scan points, d_I = d_P = {}, N_h = {}, N_l = {}; {} epochs, batch {}, Adam lr {}, random crops without colour jitter. Total run time {:.0} s (training {:.0} s).\n\n",
            st.site, st.stride, st.seed, st.image_size, st.image_size, st.points, st.d, st.heads, st.layers,
            st.epochs, st.batch, st.lr, self.total_s, self.train_s
        );
        md += "## Accuracy on the eval sequences (offline, `fusionloc eval`)\n\n";
        md += "| sequence | samples | median | mean |\n|---|---|---|---|\n";
        for q in &self.eval.sequences {
            md += &format!(
                "| {} | {} | {:.2} m, {:.2}° | {:.2} m, {:.2}° |\n",
                q.sequence,
                q.samples,
                q.stats.median_position_m,
                q.stats.median_orientation_deg,
                q.stats.mean_position_m,
                q.stats.mean_orientation_deg
            );
        }
        md += &format!(
            "| **average** | {} | {pm:.2} m, {om:.2}° | {pmean:.2} m, {omean:.2}° |\n\n",
            self.eval.samples
        );
        md += "## Through the service (`fusionloc robots` over Zenoh)\n\n";
        md += &format!(
            "{} robots at {} Hz for {:.1} s: {} requests, {} answered with a pose, errors: {}.\n\n",
            g(&["robots"]),
            g(&["rate_hz"]),
            g(&["duration_s"]),
            g(&["requests"]),
            g(&["ok"]),
            match fl.get("errors").and_then(Value::as_object) {
                Some(e) if !e.is_empty() => e
                    .iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                _ => "none".to_string(),
            }
        );
        md += "| | value |\n|---|---|\n";
        md += &format!(
            "| position error median / mean | {:.2} m / {:.2} m |\n",
            g(&["pose_error", "median_position_m"]),
            g(&["pose_error", "mean_position_m"])
        );
        md += &format!(
            "| orientation error median / mean | {:.2}° / {:.2}° |\n",
            g(&["pose_error", "median_orientation_deg"]),
            g(&["pose_error", "mean_orientation_deg"])
        );
        md += &format!(
            "| latency p50 / p95 / p99 (robot round trip) | {:.1} / {:.1} / {:.1} ms |\n",
            g(&["latency", "p50_ms"]),
            g(&["latency", "p95_ms"]),
            g(&["latency", "p99_ms"])
        );
        md += &format!(
            "| mean model forward / service overhead | {:.1} ms / {:.1} ms |\n",
            g(&["mean_inference_ms"]),
            g(&["service_overhead_ms"])
        );
        md += &format!("| mean batch size | {:.2} |\n", g(&["mean_batch_size"]));
        if let Some(b) = self.site_stats.get("batch_sizes") {
            md += &format!("| batches by size (server) | {b} |\n");
        }
        md += &format!(
            "\nFiles: `{0}/model.safetensors` (the model), `{0}/plots/` (error maps and training curves), `{0}/eval.json`, `{0}/report.json`, `{0}/registry/` (the server's registry), `{0}/data/` (the dataset).\n",
            self.out.display()
        );
        md
    }
}
