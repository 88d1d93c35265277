//! Importing ROS 2 bags (MCAP files, as `ros2 bag record` writes them) as a
//! dataset in the format of docs/DATASET.md.
//!
//! Each bag is one sequence. The bag is read twice, streaming: the first
//! pass collects image stamps, scans, poses and TF; the frames to keep are
//! chosen from those; the second pass fetches the kept images and writes
//! them, in parallel, with their scans. Every file of a sample is named by
//! the image's stamp, and its pose is the robot's (base frame's) pose in the
//! map frame at that stamp, interpolated. Scans given in a laser frame are
//! re-expressed in the base frame with the static TF base -> laser.
//!
//! The dataset is written into a hidden folder beside `out` and renamed into
//! place at the end, so a failed import leaves nothing behind.

mod options;
mod passes;
mod staging;

pub use options::{
    Dropped, ImportError, ImportOptions, ImportSummary, PoseSource, SequenceSummary,
};

use crate::data::format::{write_poses, PoseRow, SequencePaths};
use crate::data::{LidarInfo, SiteMeta, Splits};
use crate::ros::convert::scan_to_frame;
use crate::ros::msg::{self, RosMessage};
use crate::sensor::LaserScan;
use nalgebra::Isometry3;
use rayon::prelude::*;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use options::*;
use passes::*;
use staging::Staging;

/// Imports `bags` (each an `.mcap` file or a rosbag2 folder; each one
/// sequence) into a new dataset at `out`. `progress(n)` is called with the
/// bytes read (each bag is read twice: the total is twice the bags' size).
pub fn import(
    bags: &[PathBuf],
    out: &Path,
    opts: &ImportOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<ImportSummary, ImportError> {
    if opts.site.trim().is_empty() {
        return Err(ImportError::Options("the site name is empty".into()));
    }
    if bags.is_empty() {
        return Err(ImportError::Options("no bags given".into()));
    }
    for (name, v) in [
        ("sync tolerance", opts.sync_tolerance_ms),
        ("max pose gap", opts.max_pose_gap_ms),
        ("min travel", opts.min_travel_m),
        ("min rotation", opts.min_rotation_deg),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(ImportError::Options(format!(
                "{name} {v} is not a non-negative number"
            )));
        }
    }
    let inputs = bags
        .iter()
        .map(|b| bag_input(b))
        .collect::<Result<Vec<_>, _>>()?;
    let mut names = HashSet::new();
    for b in &inputs {
        if !names.insert(b.name.as_str()) {
            return Err(ImportError::Options(format!(
                "two bags are named '{}' (sequence names come from bag names)",
                b.name
            )));
        }
    }
    for e in &opts.eval_sequences {
        if !names.contains(e.as_str()) {
            let mut all: Vec<_> = names.iter().copied().collect();
            all.sort();
            return Err(ImportError::Options(format!(
                "--eval-sequences names '{e}', which is not a bag (sequences: {})",
                all.join(", ")
            )));
        }
    }
    if out.exists() {
        let empty = out.is_dir()
            && std::fs::read_dir(out)
                .map_err(io_err(out))?
                .next()
                .is_none();
        if !empty && !opts.overwrite {
            return Err(ImportError::OutputExists(out.to_path_buf()));
        }
    }
    let staging = Staging::new(out)?;
    let mut summaries = Vec::new();
    let mut first_scan: Option<LaserScan> = None;
    let mut laser_height = None;
    for bag in &inputs {
        let (s, scan, h) = import_bag(bag, &staging.dir, opts, progress)?;
        first_scan = first_scan.or(scan);
        laser_height = laser_height.or(h);
        summaries.push(s);
    }
    let mut meta = SiteMeta::new(&opts.site);
    meta.map_frame = opts.map_frame.clone();
    meta.sync_tolerance_ms = opts.sync_tolerance_ms;
    meta.lidar = first_scan.map(|s| LidarInfo {
        beams: s.ranges.len(),
        angle_min: s.angle_min as f64,
        angle_increment: s.angle_increment as f64,
        range_min: s.range_min as f64,
        range_max: s.range_max as f64,
        height: laser_height,
    });
    let mut source = toml::Table::new();
    source.insert("generator".into(), "fusionloc data import-mcap".into());
    source.insert(
        "bags".into(),
        toml::Value::Array(
            inputs
                .iter()
                .map(|b| b.path.display().to_string().into())
                .collect(),
        ),
    );
    source.insert("image_topic".into(), opts.image_topic.clone().into());
    source.insert("scan_topic".into(), opts.scan_topic.clone().into());
    source.insert("pose".into(), opts.pose.to_string().into());
    meta.source = Some(source);
    meta.write(&staging.dir)?;
    let mut splits = Splits::default();
    for b in &inputs {
        if opts.eval_sequences.contains(&b.name) {
            splits.eval.push(b.name.clone());
        } else {
            splits.train.push(b.name.clone());
        }
    }
    splits.write(&staging.dir)?;
    staging.commit(out, opts.overwrite)?;
    let summary = ImportSummary {
        out: out.to_path_buf(),
        sequences: summaries,
    };
    tracing::info!(out = %out.display(), kept = summary.kept(), "bags imported");
    Ok(summary)
}

/// Imports one bag into `root/sequences/<name>`. Returns its summary, its
/// first kept scan and the laser's height above the base frame (when TF has it).
fn import_bag(
    bag: &BagInput,
    root: &Path,
    opts: &ImportOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(SequenceSummary, Option<LaserScan>, Option<f64>), ImportError> {
    let fp = first_pass(bag, opts, progress)?;
    let missing = |topic: &str, role: &'static str| ImportError::MissingTopic {
        bag: bag.path.clone(),
        topic: topic.into(),
        role,
        available: topic_list(&fp.topics),
    };
    if !fp.topics.contains_key(&opts.image_topic) {
        return Err(missing(&opts.image_topic, "images"));
    }
    if !fp.topics.contains_key(&opts.scan_topic) {
        return Err(missing(&opts.scan_topic, "scans"));
    }
    let max_gap = (opts.max_pose_gap_ms * 1e6).round() as i64;
    let tol = (opts.sync_tolerance_ms * 1e6).round() as i64;
    let tf_chain = match &opts.pose {
        PoseSource::Topic(t) => {
            if !fp.topics.contains_key(t) {
                return Err(missing(t, "poses"));
            }
            None
        }
        PoseSource::Tf { parent, child } => {
            if !fp.topics.contains_key("/tf") && !fp.topics.contains_key("/tf_static") {
                return Err(missing("/tf", "TF for the pose"));
            }
            let chain = fp
                .tf
                .chain(parent, child)
                .map_err(|detail| ImportError::NoTfChain {
                    bag: bag.path.clone(),
                    parent: parent.clone(),
                    child: child.clone(),
                    detail,
                })?;
            Some(chain)
        }
    };
    let pose_at = |t: i64| -> Option<Isometry3<f64>> {
        match &tf_chain {
            Some(c) => fp.tf.lookup(c, Some(t), max_gap),
            None => fp.poses.at(t, max_gap),
        }
    };
    // The robot frame and the laser's mount in it.
    let base = opts.base_frame.clone().unwrap_or_else(|| match &opts.pose {
        PoseSource::Tf { child, .. } => child.clone(),
        PoseSource::Topic(_) => fp
            .pose_child
            .clone()
            .filter(|c| !c.is_empty())
            .unwrap_or_else(|| "base_link".into()),
    });
    let mut mounts: HashMap<String, Option<Isometry3<f64>>> = HashMap::new();
    let mut mount_of = |frame: &str| -> Option<Isometry3<f64>> {
        if frame.is_empty() || frame == base {
            return None;
        }
        *mounts.entry(frame.to_string()).or_insert_with(|| {
            let m = fp
                .tf
                .chain(&base, frame)
                .ok()
                .and_then(|c| fp.tf.lookup(&c, None, 0));
            if m.is_none() {
                tracing::warn!(bag = %bag.path.display(), frame, base = %base,
                    "no static TF from the base frame to the scan frame; scans kept as measured");
            }
            m
        })
    };

    // Choose the frames.
    let mut dropped = Dropped::default();
    let mut images: Vec<(u64, i64)> = Vec::with_capacity(fp.images.len());
    for &(ord, stamp) in &fp.images {
        match stamp {
            Some(s) => images.push((ord, s)),
            None => dropped.undecodable_image += 1,
        }
    }
    images.sort_by_key(|&(o, s)| (s, o));
    let mut selected: Vec<Selected> = Vec::new();
    let mut last: Option<Isometry3<f64>> = None;
    let mut scans_moved_from = None;
    let mut laser_height = None;
    let min_rot = opts.min_rotation_deg.to_radians();
    for (ord, stamp) in images {
        if selected.last().is_some_and(|s| s.stamp == stamp) {
            dropped.duplicate_stamp += 1;
            continue;
        }
        let Some(pose) = pose_at(stamp) else {
            dropped.no_pose += 1;
            continue;
        };
        let i = fp.scans.partition_point(|(t, _, _)| *t < stamp);
        let near = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|k| fp.scans.get(k))
            .min_by_key(|(t, _, _)| (t - stamp).abs());
        let Some((_, frame, scan)) = near.filter(|(t, _, _)| (t - stamp).abs() <= tol) else {
            dropped.no_scan += 1;
            continue;
        };
        if scan.validate().is_err() || scan.valid_count() == 0 {
            dropped.bad_scan += 1;
            continue;
        }
        if opts.min_travel_m > 0.0 || min_rot > 0.0 {
            if let Some(l) = &last {
                let d = (pose.translation.vector - l.translation.vector).norm();
                let r = pose.rotation.angle_to(&l.rotation);
                if d < opts.min_travel_m && (min_rot == 0.0 || r < min_rot) {
                    dropped.min_travel += 1;
                    continue;
                }
            }
        }
        let scan = match mount_of(frame.as_str()) {
            Some(m) => {
                scans_moved_from.get_or_insert_with(|| frame.clone());
                laser_height.get_or_insert(m.translation.z);
                scan_to_frame(scan, &m)
            }
            None => scan.clone(),
        };
        if scan.valid_count() == 0 {
            dropped.bad_scan += 1;
            continue;
        }
        last = Some(pose);
        selected.push(Selected {
            ordinal: ord,
            stamp,
            pose,
            scan,
        });
    }

    // Second pass: fetch, check and write the kept images with their scans.
    let paths = SequencePaths::new(root, &bag.name);
    paths.create()?;
    let by_ordinal: HashMap<u64, usize> = selected
        .iter()
        .enumerate()
        .map(|(i, s)| (s.ordinal, i))
        .collect();
    let raw = fp
        .topics
        .get(&opts.image_topic)
        .is_some_and(|t| t.schema == msg::Image::TYPE_NAME);
    let mut ok = vec![false; selected.len()];
    let mut remaining = selected.len();
    let mut ordinal = 0u64;
    let mut batch: Vec<(usize, Vec<u8>)> = Vec::new();
    const BATCH: usize = 64;
    let flush =
        |batch: &mut Vec<(usize, Vec<u8>)>, ok: &mut Vec<bool>| -> Result<(), ImportError> {
            let results: Vec<Result<Option<usize>, ImportError>> = batch
                .par_iter()
                .map(|(i, data)| {
                    let s = &selected[*i];
                    match dataset_image(raw, data, opts.jpeg_quality) {
                        Ok((bytes, ext)) => {
                            let name = format!("{}.{ext}", super::format::format_stamp(s.stamp));
                            super::format::write_file(&paths.images().join(name), &bytes)?;
                            super::format::write_file(&paths.scan(s.stamp), &s.scan.to_binary())?;
                            Ok(Some(*i))
                        }
                        Err(e) => {
                            tracing::debug!(stamp = s.stamp, error = %e, "undecodable image");
                            Ok(None)
                        }
                    }
                })
                .collect();
            for r in results {
                if let Some(i) = r? {
                    ok[i] = true;
                }
            }
            batch.clear();
            Ok(())
        };
    if remaining > 0 {
        for_each_message(bag, progress, |_, m| {
            if m.channel.topic != opts.image_topic {
                return Ok(true);
            }
            let ord = ordinal;
            ordinal += 1;
            if let Some(&i) = by_ordinal.get(&ord) {
                batch.push((i, m.data.into_owned()));
                remaining -= 1;
                if batch.len() >= BATCH {
                    flush(&mut batch, &mut ok)?;
                }
            }
            Ok(remaining > 0)
        })?;
        flush(&mut batch, &mut ok)?;
    }
    let mut rows = Vec::new();
    let mut first_scan = None;
    for (s, good) in selected.iter().zip(&ok) {
        if !good {
            dropped.undecodable_image += 1;
            continue;
        }
        first_scan.get_or_insert_with(|| s.scan.clone());
        let q = s.pose.rotation.quaternion();
        rows.push(PoseRow {
            stamp_ns: s.stamp,
            x: s.pose.translation.x,
            y: s.pose.translation.y,
            z: s.pose.translation.z,
            q: [q.i, q.j, q.k, q.w],
        });
    }
    let summary = SequenceSummary {
        name: bag.name.clone(),
        bag: bag.path.clone(),
        images: fp.images.len(),
        scans: fp.scans.len(),
        poses: match &tf_chain {
            Some(_) => fp.tf.stamped_transforms(),
            None => fp.poses.items.len(),
        },
        kept: rows.len(),
        dropped,
        bad_messages: fp.bad_messages,
        scans_moved_from,
    };
    if rows.is_empty() {
        return Err(ImportError::NothingKept {
            bag: bag.path.clone(),
            summary: format!("{} images; dropped: {}", summary.images, summary.dropped),
        });
    }
    write_poses(&paths.poses(), &rows)?;
    Ok((summary, first_scan, laser_height))
}
