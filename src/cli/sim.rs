//! `fusionloc sim`: generate datasets from simulated sites and preview them.

use clap::{Args, Subcommand};
use fusionloc::sim::{self, GenerateOptions, Site};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct SimArgs {
    #[command(subcommand)]
    pub command: SimCommand,
}

#[derive(Debug, Args)]
pub struct SiteOpts {
    /// Built-in site (set01, set02) or a site description .toml file.
    #[arg(long)]
    pub site: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Multiplies every sequence length, e.g. 0.05 for CPU-sized runs.
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Keep one frame in N of the 1.5 Hz run: the same routes and coverage of
    /// the site with N times fewer samples (a sequence then has about
    /// length * scale / N samples).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// People walking around the robot.
    #[arg(long, default_value_t = 0)]
    pub people: usize,
    /// Turn off camera and LiDAR noise.
    #[arg(long)]
    pub no_noise: bool,
    /// Days the run spans: 1 = the reference day only (as before); with N > 1
    /// days 1..N-1 train, day N gives the next-day (and anywhere) splits.
    #[arg(long, default_value_t = 1)]
    pub days: usize,
    /// How much the furniture moves from day to day (0 = not at all, 1 = the
    /// site's settings, docs/SIMULATOR.md).
    #[arg(long, default_value_t = 1.0)]
    pub changes: f64,
    /// How busy the room is on days after the first (0 = nobody but
    /// --people, 1 = the site's lunch/dinner crowd).
    #[arg(long, default_value_t = 1.0)]
    pub busy: f64,
    /// How much the light changes on days after the first (0 = as on day 1,
    /// 1 = the site's daylight, dimming and lamps out).
    #[arg(long, default_value_t = 1.0)]
    pub light: f64,
    /// Kidnapped poses on the last day (the anywhere split); needs --days 2+.
    #[arg(long, default_value_t = 0)]
    pub anywhere: usize,
}

impl SiteOpts {
    fn options(&self) -> GenerateOptions {
        let mut o = GenerateOptions {
            seed: self.seed,
            scale: self.scale,
            stride: self.stride,
            people: self.people,
            days: self.days,
            changes: self.changes,
            busy: self.busy,
            light: self.light,
            anywhere: self.anywhere,
            ..Default::default()
        };
        if self.no_noise {
            o.camera_noise = sim::CameraNoise::none();
            o.lidar_noise = sim::LidarNoise::none();
        }
        o
    }
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Write a dataset (images, scans, poses, splits) for a site.
    Generate {
        #[command(flatten)]
        site: SiteOpts,
        /// Output dataset folder.
        #[arg(long)]
        out: PathBuf,
        /// Replace a dataset already in the output folder.
        #[arg(long)]
        overwrite: bool,
        /// Also write the run as ROS 2 bags: one <sequence>.mcap per sequence in this folder.
        #[arg(long)]
        mcap: Option<PathBuf>,
    },
    /// Draw the floor plan with trajectories and a strip of sample frames (PNG).
    Preview {
        #[command(flatten)]
        site: SiteOpts,
        #[arg(long)]
        out: PathBuf,
        /// Sample frames shown under the map.
        #[arg(long, default_value_t = 4)]
        samples: usize,
        /// Two days side by side, e.g. `1,3`: each day's map (moved
        /// furniture, people) over frames from the same poses on both days.
        #[arg(long, value_delimiter = ',')]
        compare_days: Option<Vec<u32>>,
    },
    /// Render one camera frame (PNG) and LiDAR scan (CSV) from a map pose.
    Render {
        #[command(flatten)]
        site: SiteOpts,
        /// Robot pose in the map frame: metres and degrees.
        #[arg(long, allow_hyphen_values = true)]
        x: f64,
        #[arg(long, allow_hyphen_values = true)]
        y: f64,
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        yaw_deg: f64,
        /// Output PNG; the scan goes next to it as .csv.
        #[arg(long)]
        out: PathBuf,
        /// Render on this day (1 = the reference day; later days with their
        /// furniture and light as `sim generate --days` draws them, no people).
        #[arg(long, default_value_t = 1)]
        day: u32,
        /// Local time of day for a later day's light, hours.
        #[arg(long, default_value_t = 12.0)]
        hour: f64,
    },
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    match args.command {
        SimCommand::Generate {
            site,
            out,
            overwrite,
            mcap,
        } => {
            let s = Site::load(&site.site)?;
            let opts = GenerateOptions {
                overwrite,
                ..site.options()
            };
            let planned = sim::plan(&s, &opts)?;
            let total: usize = planned.iter().map(|p| p.samples.len()).sum();
            let pb = indicatif::ProgressBar::new(total as u64);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} {elapsed_precise} [{bar:40}] {pos}/{len} samples ({per_sec}, eta {eta})",
                )?
                .progress_chars("=> "),
            );
            let start = std::time::Instant::now();
            let summary = sim::generate_planned_with_bags(
                &s,
                &opts,
                &planned,
                &out,
                mcap.as_deref(),
                &|n| pb.inc(n),
            )?;
            pb.finish();
            let secs = start.elapsed().as_secs_f64();
            outln!(
                "wrote {} samples in {} sequences to {} in {:.1} s ({:.1} samples/s)",
                summary.samples,
                summary.sequences,
                out.display(),
                secs,
                summary.samples as f64 / secs.max(1e-9)
            );
            Ok(())
        }
        SimCommand::Preview {
            site,
            out,
            samples,
            compare_days,
        } => {
            let s = Site::load(&site.site)?;
            let img = match compare_days.as_deref() {
                Some(&[a, b]) => sim::preview::preview_days(&s, &site.options(), [a, b], samples)?,
                Some(_) => anyhow::bail!("--compare-days takes two days, e.g. 1,3"),
                None => sim::preview::preview(&s, &site.options(), samples)?,
            };
            img.save(&out)?;
            outln!("wrote {}", out.display());
            Ok(())
        }
        SimCommand::Render {
            site,
            x,
            y,
            yaw_deg,
            out,
            day,
            hour,
        } => {
            let s = Site::load(&site.site)?;
            let opts = site.options();
            if day == 0 || day > 30 || !(0.0..=24.0).contains(&hour) {
                anyhow::bail!("--day must be in 1..=30 and --hour in 0..=24");
            }
            let levels = sim::Levels {
                changes: opts.changes,
                busy: opts.busy,
                light: opts.light,
            };
            let d = sim::Day::draw(&s, opts.seed, day, levels)?;
            let light = d.lighting(hour, &d.light_draws(&mut d.rng(0)));
            let mut sim = sim::Simulator::new((*d.site).clone());
            sim.camera_noise = opts.camera_noise.clone();
            sim.lidar_noise = opts.lidar_noise.clone();
            let pose = fusionloc::sensor::Pose2::new(x, y, yaw_deg.to_radians());
            let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(opts.seed);
            let img = sim.render_camera_lit(&pose, &[], &light, Some(&mut rng));
            let scan = sim.scan_with(&pose, &[], Some(&mut rng));
            img.save(&out)?;
            let csv = out.with_extension("csv");
            std::fs::write(&csv, scan.to_csv())?;
            outln!("wrote {} and {}", out.display(), csv.display());
            Ok(())
        }
    }
}
