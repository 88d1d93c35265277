//! Writing a whole dataset: plan the trajectories and people sequentially
//! (cheap), then render and write samples in parallel (rayon).

use super::motion::{Driver, Trajectory, DT, STEPS_PER_SAMPLE};
use super::people::{Crowd, Person};
use super::{mix_seed, SimError, Simulator, Site};
use super::{CameraNoise, CameraSpec, LidarNoise, LidarSpec};
use crate::data::format::{write_poses, PoseRow, SequencePaths};
use crate::data::{CameraInfo, LidarInfo, SiteMeta, Splits};
use crate::sensor::Pose2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::Path;

/// First stamp of a dataset: 2023-11-14T22:13:20Z, in nanoseconds.
pub const BASE_STAMP_NS: i64 = 1_700_000_000_000_000_000;
/// Sample period at 1.5 Hz, nanoseconds.
pub const PERIOD_NS: i64 = 666_666_667;

/// Options of [`generate`].
#[derive(Debug, Clone)]
pub struct GenerateOptions {
    pub seed: u64,
    /// Multiplies every sequence length (at least one sample per sequence).
    pub scale: f64,
    /// Keeps one sample in `stride` of the 1.5 Hz run: the same routes with
    /// fewer frames (CPU-sized datasets that still cover the whole site).
    pub stride: usize,
    /// Number of people walking around.
    pub people: usize,
    pub camera: CameraSpec,
    pub lidar: LidarSpec,
    pub camera_noise: CameraNoise,
    pub lidar_noise: LidarNoise,
    pub jpeg_quality: u8,
    /// Replace an existing dataset in the output folder (its `sequences/`,
    /// `site.toml` and `splits.toml`); otherwise such a folder is an error.
    pub overwrite: bool,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        Self {
            seed: 0,
            scale: 1.0,
            stride: 1,
            people: 0,
            camera: CameraSpec::default(),
            lidar: LidarSpec::default(),
            camera_noise: CameraNoise::default(),
            lidar_noise: LidarNoise::default(),
            jpeg_quality: 90,
            overwrite: false,
        }
    }
}

/// One planned sample: its stamp, ground truth and the people around.
#[derive(Debug, Clone)]
pub struct PlannedSample {
    pub stamp_ns: i64,
    pub pose: Pose2,
    pub people: Vec<Person>,
}

#[derive(Debug, Clone)]
pub struct PlannedSequence {
    pub name: String,
    pub split: String,
    pub samples: Vec<PlannedSample>,
}

impl PlannedSequence {
    pub fn trajectory(&self) -> Trajectory {
        Trajectory {
            name: self.name.clone(),
            samples: self.samples.iter().map(|s| (s.stamp_ns, s.pose)).collect(),
        }
    }
}

/// Lengths after scaling.
fn scaled_len(n: usize, scale: f64) -> usize {
    ((n as f64 * scale).round() as usize).max(1)
}

/// Plans every sequence of the site: robot poses and people per sample.
/// Continuous sites are one long run cut into the sequences; otherwise each
/// sequence is its own run (own generator stream) over the same site.
pub fn plan(site: &Site, opts: &GenerateOptions) -> Result<Vec<PlannedSequence>, SimError> {
    if !(opts.scale.is_finite() && opts.scale > 0.0 && opts.scale <= 100.0) {
        return Err(SimError::Options(format!(
            "scale {} must be in (0, 100]",
            opts.scale
        )));
    }
    if opts.stride == 0 || opts.stride > 1000 {
        return Err(SimError::Options(format!(
            "stride {} must be in [1, 1000]",
            opts.stride
        )));
    }
    if opts.people > 200 {
        return Err(SimError::Options(format!(
            "{} people is more than 200",
            opts.people
        )));
    }
    let seqs = &site.spec.sequences;
    let mut out = Vec::with_capacity(seqs.len());
    let runs: Vec<Vec<usize>> = if site.spec.continuous {
        vec![(0..seqs.len()).collect()]
    } else {
        (0..seqs.len()).map(|i| vec![i]).collect()
    };
    for (run, members) in runs.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(opts.seed, 100 + run as u64, 0));
        let mut prng = ChaCha8Rng::seed_from_u64(mix_seed(opts.seed, 200 + run as u64, 0));
        let mut driver = Driver::new(site, &mut rng);
        let mut crowd = Crowd::new(
            site.people_nav.clone(),
            site.people_spots.clone(),
            opts.people,
            site.home,
            &mut prng,
        );
        // Separate runs start on different days.
        let mut stamp = BASE_STAMP_NS + run as i64 * 86_400_000_000_000;
        // Let the robot leave home before the first sample.
        for _ in 0..15 * 5 {
            driver.step(&mut rng);
            crowd.step(
                DT as f32,
                [driver.pose.x as f32, driver.pose.y as f32],
                &mut prng,
            );
        }
        for &si in members {
            let n = scaled_len(seqs[si].samples, opts.scale / opts.stride as f64);
            let mut samples = Vec::with_capacity(n);
            for _ in 0..n {
                for _ in 0..STEPS_PER_SAMPLE * opts.stride {
                    driver.step(&mut rng);
                    crowd.step(
                        DT as f32,
                        [driver.pose.x as f32, driver.pose.y as f32],
                        &mut prng,
                    );
                }
                stamp += PERIOD_NS * opts.stride as i64;
                samples.push(PlannedSample {
                    stamp_ns: stamp,
                    pose: driver.pose,
                    people: crowd.people(),
                });
            }
            out.push(PlannedSequence {
                name: seqs[si].name.clone(),
                split: seqs[si].split.clone(),
                samples,
            });
        }
    }
    Ok(out)
}

/// What [`generate`] wrote.
#[derive(Debug, Clone)]
pub struct GenerateSummary {
    pub sequences: usize,
    pub samples: usize,
}

/// The `site.toml` of a generated dataset.
pub fn site_meta(site: &Site, opts: &GenerateOptions) -> SiteMeta {
    // f32 settings printed as short decimals.
    let f = |v: f32| -> f64 { format!("{v}").parse().unwrap_or(v as f64) };
    let c = &opts.camera;
    let l = &opts.lidar;
    let mut source = toml::Table::new();
    source.insert("generator".into(), "fusionloc sim".into());
    source.insert("seed".into(), toml::Value::Integer(opts.seed as i64));
    source.insert("scale".into(), toml::Value::Float(opts.scale));
    source.insert("people".into(), toml::Value::Integer(opts.people as i64));
    SiteMeta {
        name: site.spec.name.clone(),
        map_frame: site.spec.map_frame.clone(),
        sync_tolerance_ms: 50.0,
        camera: Some(CameraInfo {
            width: c.width,
            height: c.height,
            fx: f(c.fx),
            fy: f(c.fy),
            cx: f(c.cx),
            cy: f(c.cy),
            mount: [f(c.mount_x), f(c.mount_y), f(c.mount_z)],
            pitch_deg: f(c.pitch_deg),
            rate_hz: Some(super::motion::SAMPLE_HZ),
        }),
        lidar: Some(LidarInfo {
            beams: l.beams,
            angle_min: f(l.angle_min),
            angle_increment: f(l.angle_increment()),
            range_min: f(l.range_min),
            range_max: f(l.range_max),
            height: Some(f(l.height)),
        }),
        source: Some(source),
    }
}

/// Encodes an image as JPEG.
pub fn encode_jpeg(img: &image::RgbImage, quality: u8) -> Result<Vec<u8>, SimError> {
    let mut buf = Vec::with_capacity(32 * 1024);
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, quality.clamp(1, 100));
    img.write_with_encoder(enc)
        .map_err(|e| SimError::Encode(e.to_string()))?;
    Ok(buf)
}

/// Generates a dataset for `site` into `out` (created if needed). Calls
/// `progress(n)` as samples are written (from worker threads).
pub fn generate(
    site: &Site,
    opts: &GenerateOptions,
    out: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<GenerateSummary, SimError> {
    let planned = plan(site, opts)?;
    generate_planned(site, opts, &planned, out, progress)
}

/// [`generate`] from an existing [`plan`] (which must come from the same
/// site and options).
pub fn generate_planned(
    site: &Site,
    opts: &GenerateOptions,
    planned: &[PlannedSequence],
    out: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<GenerateSummary, SimError> {
    generate_planned_with_bags(site, opts, planned, out, None, progress)
}

/// [`generate_planned`], also writing the run as ROS 2 bags when `bags` is
/// given: one `<sequence>.mcap` per sequence in that folder ([`super::bag`]),
/// with the same image bytes, scans and poses as the dataset.
pub fn generate_planned_with_bags(
    site: &Site,
    opts: &GenerateOptions,
    planned: &[PlannedSequence],
    out: &Path,
    bags: Option<&Path>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<GenerateSummary, SimError> {
    let mut sim = Simulator::with_sensors(site.clone(), opts.camera.clone(), opts.lidar.clone());
    sim.camera_noise = opts.camera_noise.clone();
    sim.lidar_noise = opts.lidar_noise.clone();
    let seq_dir = out.join(crate::data::format::SEQUENCES_DIR);
    if seq_dir.exists() {
        if !opts.overwrite {
            return Err(SimError::Options(format!(
                "{} already holds a dataset; choose another folder or overwrite it",
                out.display()
            )));
        }
        std::fs::remove_dir_all(&seq_dir).map_err(|e| SimError::Io {
            path: seq_dir.clone(),
            source: e,
        })?;
    }
    std::fs::create_dir_all(out).map_err(|e| SimError::Io {
        path: out.to_path_buf(),
        source: e,
    })?;
    site_meta(site, opts).write(out)?;
    let mut splits = Splits::default();
    for p in planned {
        match p.split.as_str() {
            "eval" => splits.eval.push(p.name.clone()),
            _ => splits.train.push(p.name.clone()),
        }
    }
    splits.write(out)?;
    let mut total = 0;
    for (si, seq) in planned.iter().enumerate() {
        let paths = SequencePaths::new(out, &seq.name);
        paths.create()?;
        let rows: Vec<PoseRow> = seq
            .samples
            .iter()
            .map(|s| PoseRow::from_pose(s.stamp_ns, &s.pose))
            .collect();
        write_poses(&paths.poses(), &rows)?;
        let mut bag = match bags {
            Some(dir) => {
                std::fs::create_dir_all(dir).map_err(|e| SimError::Io {
                    path: dir.to_path_buf(),
                    source: e,
                })?;
                let path = dir.join(format!("{}.mcap", seq.name));
                Some(super::bag::SimBag::create(
                    &path,
                    &site.spec.map_frame,
                    &opts.camera,
                    &opts.lidar,
                )?)
            }
            None => None,
        };
        // Rendered in parallel a block at a time, so the bag gets the samples in order.
        const BLOCK: usize = 64;
        let keep = bag.is_some();
        for (b, block) in seq.samples.chunks(BLOCK).enumerate() {
            let rendered = block
                .par_iter()
                .enumerate()
                .map(|(k, s)| -> Result<_, SimError> {
                    let i = b * BLOCK + k;
                    let mut rng =
                        ChaCha8Rng::seed_from_u64(mix_seed(opts.seed, 1000 + si as u64, i as u64));
                    let img = sim.render_camera_with(&s.pose, &s.people, Some(&mut rng));
                    let scan = sim.scan_with(&s.pose, &s.people, Some(&mut rng));
                    let jpeg = encode_jpeg(&img, opts.jpeg_quality)?;
                    paths.write_sample(s.stamp_ns, &jpeg, &scan)?;
                    progress(1);
                    Ok(keep.then_some((jpeg, scan)))
                })
                .collect::<Result<Vec<_>, _>>()?;
            if let Some(bag) = bag.as_mut() {
                for (s, r) in block.iter().zip(rendered) {
                    if let Some((jpeg, scan)) = r {
                        bag.write_sample(s.stamp_ns, &s.pose, &jpeg, &scan)?;
                    }
                }
            }
        }
        if let Some(bag) = bag {
            let path = bag.finish()?;
            tracing::info!(bag = %path.display(), "bag written");
        }
        total += seq.samples.len();
    }
    tracing::info!(site = %site.spec.name, samples = total, out = %out.display(), "dataset written");
    Ok(GenerateSummary {
        sequences: planned.len(),
        samples: total,
    })
}
