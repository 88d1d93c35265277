//! Writing a whole dataset: plan the trajectories and people sequentially
//! (cheap), then render and write samples in parallel (rayon).

use super::day::{Day, Levels};
use super::light::Lighting;
use super::motion::{Driver, Trajectory, DT, STEPS_PER_SAMPLE};
use super::people::{Crowd, Person};
use super::{mix_seed, SimError, Simulator, Site};
use super::{CameraNoise, CameraSpec, LidarNoise, LidarSpec};
use crate::data::format::{write_poses, PoseRow, SequencePaths};
use crate::data::{CameraInfo, LidarInfo, SiteMeta, Splits};
use crate::sensor::Pose2;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;

/// One day in nanoseconds.
const DAY_NS: i64 = 86_400_000_000_000;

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
    /// Days the run spans (1 = the reference day only, as before). Days 1 to
    /// `days - 1` give the training sequences (day 1 also the `eval` =
    /// `same-day` ones); the last day gives the `next-day` split (the eval
    /// sequences' routes) and the `anywhere` split.
    pub days: usize,
    /// Levels of the day-to-day changes (0 = none, 1 = the site's settings).
    pub changes: f64,
    pub busy: f64,
    pub light: f64,
    /// Kidnapped poses on the last day: anywhere reachable, any heading.
    pub anywhere: usize,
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
            days: 1,
            changes: 1.0,
            busy: 1.0,
            light: 1.0,
            anywhere: 0,
        }
    }
}

/// One planned sample: its stamp, ground truth, the people around and the light.
#[derive(Debug, Clone)]
pub struct PlannedSample {
    pub stamp_ns: i64,
    pub pose: Pose2,
    pub people: Vec<Person>,
    pub light: Lighting,
}

#[derive(Debug, Clone)]
pub struct PlannedSequence {
    pub name: String,
    /// `train`, `eval` (= `same-day`), `next-day` or `anywhere`.
    pub split: String,
    pub samples: Vec<PlannedSample>,
    /// The day (1 = reference) and its site; `None` = the site itself.
    pub day: u32,
    pub site: Option<Arc<Site>>,
    /// Share of the movable furniture changed against day 1 ([`Day`]).
    pub changed_furniture: f64,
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
    if opts.days == 0 || opts.days > 30 {
        return Err(SimError::Options(format!(
            "days {} must be in [1, 30]",
            opts.days
        )));
    }
    if opts.anywhere > 0 && opts.days < 2 {
        return Err(SimError::Options(
            "kidnapped poses (--anywhere) are on a later day: use --days 2 or more".into(),
        ));
    }
    if opts.anywhere > 100_000 {
        return Err(SimError::Options(format!(
            "{} kidnapped poses is more than 100,000",
            opts.anywhere
        )));
    }
    for (name, v) in [
        ("changes", opts.changes),
        ("busy", opts.busy),
        ("light", opts.light),
    ] {
        if !(v.is_finite() && (0.0..=5.0).contains(&v)) {
            return Err(SimError::Options(format!("--{name} {v} must be in [0, 5]")));
        }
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
                    light: Lighting::reference(),
                });
            }
            out.push(PlannedSequence {
                name: seqs[si].name.clone(),
                split: seqs[si].split.clone(),
                samples,
                day: 1,
                site: None,
                changed_furniture: 0.0,
            });
        }
    }
    if opts.days > 1 {
        plan_later_days(site, opts, &mut out)?;
    }
    Ok(out)
}

fn hour_of(stamp_ns: i64, midnight: i64) -> f64 {
    (stamp_ns - midnight) as f64 / 3.6e12
}

/// Days 2 to `opts.days`: on each, the site's runs at hours drawn inside the
/// opening hours, with the day's furniture, guests, staff and light; the
/// training days keep the train sequences, the last day the eval ones
/// (`next-day`) and `opts.anywhere` kidnapped poses (`anywhere`).
fn plan_later_days(
    site: &Site,
    opts: &GenerateOptions,
    out: &mut Vec<PlannedSequence>,
) -> Result<(), SimError> {
    let levels = Levels {
        changes: opts.changes,
        busy: opts.busy,
        light: opts.light,
    };
    let seqs = &site.spec.sequences;
    let runs: Vec<Vec<usize>> = if site.spec.continuous {
        vec![(0..seqs.len()).collect()]
    } else {
        (0..seqs.len()).map(|i| vec![i]).collect()
    };
    let step_ns = PERIOD_NS * opts.stride as i64;
    let mut last_stamp = out
        .iter()
        .flat_map(|s| s.samples.last().map(|x| x.stamp_ns))
        .max()
        .unwrap_or(BASE_STAMP_NS);
    for d in 2..=opts.days as u32 {
        let day = Day::draw(site, opts.seed, d, levels)?;
        let dsite = day.site.clone();
        let last = d as usize == opts.days;
        let wanted = |split: &str| {
            if last {
                split == "eval"
            } else {
                split == "train"
            }
        };
        let midnight = (last_stamp.div_euclid(DAY_NS) + 1) * DAY_NS;
        let [open, close] = day.settings.hours;
        let mut trng = day.rng(0);
        // Run lengths in hours, then start hours with random gaps between.
        let lens: Vec<usize> = runs
            .iter()
            .map(|m| {
                m.iter()
                    .map(|&si| scaled_len(seqs[si].samples, opts.scale / opts.stride as f64))
                    .sum()
            })
            .collect();
        let hours: Vec<f64> = lens
            .iter()
            .map(|&n| (n as i64 * step_ns + 5_000_000_000) as f64 / 3.6e12)
            .collect();
        let slack = ((close - open) - hours.iter().sum::<f64>()).max(0.0);
        let gaps: Vec<f64> = (0..=runs.len()).map(|_| trng.random::<f64>()).collect();
        let gsum: f64 = gaps.iter().sum::<f64>().max(1e-9);
        let mut t = open;
        let staff_spots: Arc<Vec<[f32; 2]>> = Arc::new(
            dsite
                .stops
                .iter()
                .map(|s| s.at)
                .chain(std::iter::once(dsite.home))
                .collect(),
        );
        for (run, members) in runs.iter().enumerate() {
            t += slack * gaps[run] / gsum;
            let start_h = t;
            t += hours[run];
            let mut rng =
                ChaCha8Rng::seed_from_u64(mix_seed(opts.seed, 100 + run as u64, d as u64));
            let mut prng =
                ChaCha8Rng::seed_from_u64(mix_seed(opts.seed, 200 + run as u64, d as u64));
            let mut srng = day.rng(1 + run as u64);
            let mut driver = Driver::new(&dsite, &mut rng);
            let crowd = Crowd::new(
                dsite.people_nav.clone(),
                dsite.people_spots.clone(),
                opts.people,
                dsite.home,
                &mut prng,
            );
            let (_, _, walking) = day.guest_counts(start_h, &mut srng);
            let guests = Crowd::new(
                dsite.people_nav.clone(),
                dsite.people_spots.clone(),
                walking,
                dsite.home,
                &mut prng,
            );
            let staff = Crowd::new(
                dsite.people_nav.clone(),
                staff_spots.clone(),
                day.staff(),
                dsite.home,
                &mut prng,
            );
            // The --people walkers, the walking guests and the staff.
            let mut crowds = [crowd, guests, staff];
            fn step(
                driver: &mut Driver,
                crowds: &mut [Crowd; 3],
                prng: &mut ChaCha8Rng,
                rng: &mut ChaCha8Rng,
            ) {
                driver.step(rng);
                let r = [driver.pose.x as f32, driver.pose.y as f32];
                for c in crowds.iter_mut() {
                    c.step(DT as f32, r, prng);
                }
            }
            let mut stamp = midnight + (start_h * 3.6e12) as i64;
            for _ in 0..15 * 5 {
                step(&mut driver, &mut crowds, &mut prng, &mut rng);
            }
            stamp += 5_000_000_000;
            for &si in members {
                let n = scaled_len(seqs[si].samples, opts.scale / opts.stride as f64);
                let keep = wanted(&seqs[si].split);
                // Guests at tables and in the queue, and the light, per sequence.
                let h = hour_of(stamp, midnight);
                let (seated, queue, _) = day.guest_counts(h, &mut srng);
                let sitting = day.static_people(seated, queue, None, &mut srng);
                let draws = day.light_draws(&mut srng);
                let mut samples = Vec::with_capacity(if keep { n } else { 0 });
                for _ in 0..n {
                    for _ in 0..STEPS_PER_SAMPLE * opts.stride {
                        step(&mut driver, &mut crowds, &mut prng, &mut rng);
                    }
                    stamp += step_ns;
                    if !keep {
                        continue;
                    }
                    let pose = driver.pose;
                    let (rx, ry) = (pose.x as f32, pose.y as f32);
                    let mut people: Vec<Person> = crowds.iter().flat_map(|c| c.people()).collect();
                    // Whoever stands where the robot drives steps aside.
                    people.extend(
                        sitting
                            .iter()
                            .filter(|p| (p.x - rx).hypot(p.y - ry) > 0.55)
                            .cloned(),
                    );
                    samples.push(PlannedSample {
                        stamp_ns: stamp,
                        pose,
                        people,
                        light: day.lighting(hour_of(stamp, midnight), &draws),
                    });
                }
                if keep {
                    out.push(PlannedSequence {
                        name: format!("day{d:02}-{}", seqs[si].name),
                        split: if last { "next-day" } else { "train" }.into(),
                        samples,
                        day: d,
                        site: Some(dsite.clone()),
                        changed_furniture: day.changed_furniture,
                    });
                }
            }
        }
        last_stamp = last_stamp.max(midnight + (t * 3.6e12) as i64);
        if last && opts.anywhere > 0 {
            let samples = plan_anywhere(&day, opts, midnight)?;
            last_stamp = last_stamp.max(samples.last().map_or(0, |s| s.stamp_ns));
            out.push(PlannedSequence {
                name: format!("day{d:02}-anywhere"),
                split: "anywhere".into(),
                samples,
                day: d,
                site: Some(dsite.clone()),
                changed_furniture: day.changed_furniture,
            });
        }
    }
    Ok(())
}

/// Kidnapped poses: `opts.anywhere` samples at times spread over the day's
/// opening hours, each anywhere the robot's body fits on the floor reachable
/// from home (not inside furniture), with a uniform heading, the guests and
/// light of its moment.
fn plan_anywhere(
    day: &Day,
    opts: &GenerateOptions,
    midnight: i64,
) -> Result<Vec<PlannedSample>, SimError> {
    let site = &day.site;
    let free = site.collision.reachable_from(site.home[0], site.home[1]);
    if free.is_empty() {
        return Err(SimError::InvalidSite(
            "no free floor reachable from home for kidnapped poses".into(),
        ));
    }
    let [open, close] = day.settings.hours;
    let span = (close - open).max(0.1) / opts.anywhere as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(opts.seed, 500, day.day as u64));
    let mut srng = day.rng(10_000);
    let mut out = Vec::with_capacity(opts.anywhere);
    for k in 0..opts.anywhere {
        let h = open + (k as f64 + rng.random_range(0.1..0.9)) * span;
        let c = free[rng.random_range(0..free.len())];
        let pose = Pose2::new(
            c[0] as f64,
            c[1] as f64,
            rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
        );
        let (seated, queue, walking) = day.guest_counts(h, &mut srng);
        let mut people = day.static_people(seated, queue, Some(c), &mut srng);
        let crowd = Crowd::new(
            site.people_nav.clone(),
            site.people_spots.clone(),
            walking + day.staff() + opts.people,
            c,
            &mut srng,
        );
        people.extend(crowd.people());
        let draws = day.light_draws(&mut srng);
        out.push(PlannedSample {
            stamp_ns: midnight + (h * 3.6e12) as i64,
            pose,
            people,
            light: day.lighting(h, &draws),
        });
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
    if opts.days > 1 {
        source.insert("stride".into(), toml::Value::Integer(opts.stride as i64));
        source.insert("days".into(), toml::Value::Integer(opts.days as i64));
        source.insert("changes".into(), toml::Value::Float(opts.changes));
        source.insert("busy".into(), toml::Value::Float(opts.busy));
        source.insert("light".into(), toml::Value::Float(opts.light));
        source.insert(
            "anywhere".into(),
            toml::Value::Integer(opts.anywhere as i64),
        );
    }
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

/// The `splits.toml` of a plan: the sequences by split; for a plan over
/// several days also every sequence's day and each split's conditions
/// (`same-day` is `eval`'s name there).
pub fn splits_of(planned: &[PlannedSequence]) -> Splits {
    let mut splits = Splits::default();
    for p in planned {
        match p.split.as_str() {
            "eval" => splits.eval.push(p.name.clone()),
            "next-day" => splits.next_day.push(p.name.clone()),
            "anywhere" => splits.anywhere.push(p.name.clone()),
            _ => splits.train.push(p.name.clone()),
        }
    }
    if planned.iter().all(|p| p.day <= 1) {
        return splits;
    }
    for p in planned {
        splits.days.insert(p.name.clone(), p.day);
    }
    for (name, key) in [
        ("train", "train"),
        ("same-day", "eval"),
        ("next-day", "next-day"),
        ("anywhere", "anywhere"),
    ] {
        let seqs: Vec<&PlannedSequence> = planned.iter().filter(|p| p.split == key).collect();
        let n: usize = seqs.iter().map(|p| p.samples.len()).sum();
        if n == 0 {
            continue;
        }
        let mut days: Vec<u32> = seqs.iter().map(|p| p.day).collect();
        days.sort_unstable();
        days.dedup();
        let samples = || seqs.iter().flat_map(|p| &p.samples);
        let c = crate::data::SplitConditions {
            days,
            samples: n,
            changed_furniture: seqs
                .iter()
                .map(|p| p.changed_furniture * p.samples.len() as f64)
                .sum::<f64>()
                / n as f64,
            people: samples().map(|s| s.people.len()).sum::<usize>() as f64 / n as f64,
            with_people: samples().filter(|s| !s.people.is_empty()).count() as f64 / n as f64,
            changed_light: samples().filter(|s| !s.light.is_reference()).count() as f64 / n as f64,
        };
        splits.conditions.insert(name.into(), c);
    }
    splits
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
    splits_of(planned).write(out)?;
    let mut total = 0;
    for (si, seq) in planned.iter().enumerate() {
        // A later day renders in its own world.
        let day_sim = seq.site.as_ref().map(|ds| {
            let mut s =
                Simulator::with_sensors((**ds).clone(), opts.camera.clone(), opts.lidar.clone());
            s.camera_noise = opts.camera_noise.clone();
            s.lidar_noise = opts.lidar_noise.clone();
            s
        });
        let sim = day_sim.as_ref().unwrap_or(&sim);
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
                    let img = sim.render_camera_lit(&s.pose, &s.people, &s.light, Some(&mut rng));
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
