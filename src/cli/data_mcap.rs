//! `fusionloc data import-mcap`: ROS 2 bags to a dataset.

use clap::Args;
use fusionloc::data::mcap::{import, ImportOptions, PoseSource};
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct ImportMcapArgs {
    /// Bags: `.mcap` files or rosbag2 folders (their .mcap files in name
    /// order). Each bag is one sequence named after the file or folder.
    #[arg(required = true)]
    pub bags: Vec<PathBuf>,
    /// Output dataset folder (must not exist, or be empty, unless --overwrite).
    #[arg(long)]
    pub out: PathBuf,
    /// Site name written to site.toml.
    #[arg(long)]
    pub site: String,
    /// Camera topic: sensor_msgs/msg/CompressedImage (JPEG/PNG kept as
    /// recorded) or sensor_msgs/msg/Image (rgb8, bgr8, mono8; encoded to JPEG).
    #[arg(long, default_value = "/camera/image_raw/compressed")]
    pub image_topic: String,
    /// sensor_msgs/msg/LaserScan topic.
    #[arg(long, default_value = "/scan")]
    pub scan_topic: String,
    /// Pose from a geometry_msgs/msg/PoseWithCovarianceStamped (e.g.
    /// /amcl_pose) or nav_msgs/msg/Odometry topic in the map frame.
    #[arg(long, conflicts_with = "pose_tf")]
    pub pose_topic: Option<String>,
    /// Pose from TF (/tf and /tf_static): MAP_FRAME:BASE_FRAME. The default
    /// when no --pose-topic is given.
    #[arg(long, default_value = "map:base_link")]
    pub pose_tf: String,
    /// The map frame (poses from --pose-topic must be in it).
    #[arg(long, default_value = "map")]
    pub map_frame: String,
    /// Robot frame scans are moved into through the static TF (default: the
    /// TF child frame, the odometry's child frame, else base_link).
    #[arg(long)]
    pub base_frame: Option<String>,
    /// Pair an image with the nearest scan at most this far away in time.
    #[arg(long, default_value_t = 50.0)]
    pub sync_tolerance_ms: f64,
    /// Interpolate the pose only between poses (transforms) at most this far apart.
    #[arg(long, default_value_t = 1000.0)]
    pub max_pose_gap_ms: f64,
    /// Keep a frame only after the robot moved this many metres since the last kept one...
    #[arg(long, default_value_t = 0.0)]
    pub min_travel: f64,
    /// ...or turned this many degrees.
    #[arg(long, default_value_t = 0.0)]
    pub min_rotation_deg: f64,
    /// Sequences (bag names) in the eval split, comma separated; the rest train.
    #[arg(long, value_delimiter = ',')]
    pub eval_sequences: Vec<String>,
    /// JPEG quality for raw sensor_msgs/msg/Image frames.
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// Replace a dataset already at --out.
    #[arg(long)]
    pub overwrite: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: ImportMcapArgs) -> anyhow::Result<()> {
    let pose = match a.pose_topic {
        Some(t) => PoseSource::Topic(t),
        None => PoseSource::tf(&a.pose_tf)?,
    };
    let opts = ImportOptions {
        site: a.site,
        map_frame: a.map_frame,
        image_topic: a.image_topic,
        scan_topic: a.scan_topic,
        pose,
        base_frame: a.base_frame,
        sync_tolerance_ms: a.sync_tolerance_ms,
        max_pose_gap_ms: a.max_pose_gap_ms,
        min_travel_m: a.min_travel,
        min_rotation_deg: a.min_rotation_deg,
        eval_sequences: a.eval_sequences,
        jpeg_quality: a.jpeg_quality,
        overwrite: a.overwrite,
    };
    let mut total = 0u64;
    for b in &a.bags {
        total += bag_bytes(b);
    }
    // Each bag is read twice (stamps and poses, then the kept images).
    let pb = indicatif::ProgressBar::new(2 * total);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} {elapsed_precise} [{bar:40}] {bytes}/{total_bytes} read ({bytes_per_sec}, eta {eta})",
        )?
        .progress_chars("=> "),
    );
    let start = std::time::Instant::now();
    let res = import(&a.bags, &a.out, &opts, &|n| pb.inc(n));
    pb.finish_and_clear();
    let summary = res?;
    let secs = start.elapsed().as_secs_f64();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!("{summary}");
        println!(
            "{:.1} s, {:.0} frames/s",
            secs,
            summary.images() as f64 / secs.max(1e-9)
        );
    }
    Ok(())
}

fn bag_bytes(p: &std::path::Path) -> u64 {
    match std::fs::read_dir(p) {
        Ok(rd) => rd
            .filter_map(|e| e.ok())
            .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
            .filter_map(|e| e.metadata().ok())
            .map(|m| m.len())
            .sum(),
        Err(_) => std::fs::metadata(p).map(|m| m.len()).unwrap_or(0),
    }
}
