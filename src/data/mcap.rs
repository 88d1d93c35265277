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

use super::format::{write_poses, PoseRow, SequencePaths};
use super::{LidarInfo, SiteMeta, Splits};
use crate::ros::cdr::{self, CdrError};
use crate::ros::convert::{
    image_to_rgb, iso_from_pose, iso_from_transform, scan_from_ros, scan_to_frame,
};
use crate::ros::msg::{self, HeaderOnly, RosMessage};
use crate::sensor::{decode_image, ImageLimits, LaserScan};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Where the robot's pose in the map frame comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseSource {
    /// A `geometry_msgs/msg/PoseWithCovarianceStamped` (e.g. `/amcl_pose`)
    /// or `nav_msgs/msg/Odometry` topic whose poses are in the map frame.
    Topic(String),
    /// TF (`/tf` and `/tf_static`): the chain from `parent` (the map frame)
    /// to `child` (the robot's base frame).
    Tf { parent: String, child: String },
}

impl PoseSource {
    /// Parses `map:base_link` into [`PoseSource::Tf`].
    pub fn tf(spec: &str) -> Result<Self, ImportError> {
        match spec.split_once(':') {
            Some((p, c)) if !p.trim().is_empty() && !c.trim().is_empty() => Ok(Self::Tf {
                parent: p.trim().into(),
                child: c.trim().into(),
            }),
            _ => Err(ImportError::Options(format!(
                "--pose-tf '{spec}' is not PARENT:CHILD, e.g. map:base_link"
            ))),
        }
    }
}

impl fmt::Display for PoseSource {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self {
            Self::Topic(t) => write!(f, "topic {t}"),
            Self::Tf { parent, child } => write!(f, "TF {parent} -> {child}"),
        }
    }
}

/// Options of [`import`].
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Site name written to `site.toml`.
    pub site: String,
    /// The map frame: poses from a topic must be in it.
    pub map_frame: String,
    /// `sensor_msgs/msg/CompressedImage` or `sensor_msgs/msg/Image` topic.
    pub image_topic: String,
    /// `sensor_msgs/msg/LaserScan` topic.
    pub scan_topic: String,
    pub pose: PoseSource,
    /// The robot frame scans are moved into; `None`: the TF child, the
    /// odometry's `child_frame_id`, else `base_link`.
    pub base_frame: Option<String>,
    /// Largest image/scan stamp difference of one sample, milliseconds.
    pub sync_tolerance_ms: f64,
    /// Largest gap between two poses (or transforms) interpolated across, milliseconds.
    pub max_pose_gap_ms: f64,
    /// Keep a frame only when the robot moved at least this far (metres) or
    /// turned at least `min_rotation_deg` since the last kept frame (0: keep all).
    pub min_travel_m: f64,
    pub min_rotation_deg: f64,
    /// Sequences (bag names) of the eval split; the rest train.
    pub eval_sequences: Vec<String>,
    /// Quality of the JPEGs encoded from raw `sensor_msgs/msg/Image`.
    pub jpeg_quality: u8,
    /// Replace an existing dataset at the output path.
    pub overwrite: bool,
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            site: String::new(),
            map_frame: "map".into(),
            image_topic: "/camera/image_raw/compressed".into(),
            scan_topic: "/scan".into(),
            pose: PoseSource::Tf {
                parent: "map".into(),
                child: "base_link".into(),
            },
            base_frame: None,
            sync_tolerance_ms: 50.0,
            max_pose_gap_ms: 1000.0,
            min_travel_m: 0.0,
            min_rotation_deg: 0.0,
            eval_sequences: Vec::new(),
            jpeg_quality: 90,
            overwrite: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("invalid options: {0}")]
    Options(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: unreadable bag at byte offset {offset} (file is {len} bytes; truncated or corrupt): {source}")]
    Bag {
        path: PathBuf,
        offset: u64,
        len: u64,
        #[source]
        source: ::mcap::McapError,
    },
    #[error("{bag}: no topic {topic} ({role}); topics in the bag: {available}")]
    MissingTopic {
        bag: PathBuf,
        topic: String,
        role: &'static str,
        available: String,
    },
    #[error("{bag}: topic {topic} carries {found}, expected {expected}")]
    TopicType {
        bag: PathBuf,
        topic: String,
        found: String,
        expected: String,
    },
    #[error("{bag}: topic {topic} has message encoding '{encoding}', expected 'cdr'")]
    Encoding {
        bag: PathBuf,
        topic: String,
        encoding: String,
    },
    #[error("{bag}: topic {topic}: {source}")]
    Message {
        bag: PathBuf,
        topic: String,
        #[source]
        source: CdrError,
    },
    #[error("{bag}: TF has no chain from frame '{parent}' to frame '{child}': {detail}")]
    NoTfChain {
        bag: PathBuf,
        parent: String,
        child: String,
        detail: String,
    },
    #[error("{bag}: pose topic {topic} gives poses in frame '{frame}', not the map frame '{map_frame}' (use --map-frame {frame} if that is the map)")]
    PoseFrame {
        bag: PathBuf,
        topic: String,
        frame: String,
        map_frame: String,
    },
    #[error("{bag}: no frame kept ({summary})")]
    NothingKept { bag: PathBuf, summary: String },
    #[error("{0} already exists; choose another folder or overwrite it")]
    OutputExists(PathBuf),
    #[error("image encoding: {0}")]
    Encode(String),
    #[error(transparent)]
    Data(#[from] super::DataError),
}

/// Frames of one bag that were not kept, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Dropped {
    /// No pose at the image stamp (outside the pose data or a gap too long).
    pub no_pose: usize,
    /// No scan within the sync tolerance of the image.
    pub no_scan: usize,
    /// The nearest scan is malformed or has no valid return.
    pub bad_scan: usize,
    /// The image message or its pixels cannot be decoded.
    pub undecodable_image: usize,
    /// An image with the stamp of an earlier kept one.
    pub duplicate_stamp: usize,
    /// Closer to the last kept frame than the minimum travel.
    pub min_travel: usize,
}

impl Dropped {
    pub fn total(&self) -> usize {
        self.no_pose
            + self.no_scan
            + self.bad_scan
            + self.undecodable_image
            + self.duplicate_stamp
            + self.min_travel
    }

    fn add(&mut self, o: &Dropped) {
        self.no_pose += o.no_pose;
        self.no_scan += o.no_scan;
        self.bad_scan += o.bad_scan;
        self.undecodable_image += o.undecodable_image;
        self.duplicate_stamp += o.duplicate_stamp;
        self.min_travel += o.min_travel;
    }
}

impl fmt::Display for Dropped {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(
            f,
            "no pose {}, no scan {}, bad scan {}, undecodable image {}, duplicate stamp {}, min travel {}",
            self.no_pose,
            self.no_scan,
            self.bad_scan,
            self.undecodable_image,
            self.duplicate_stamp,
            self.min_travel
        )
    }
}

/// What one bag gave.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SequenceSummary {
    pub name: String,
    pub bag: PathBuf,
    pub images: usize,
    pub scans: usize,
    pub poses: usize,
    pub kept: usize,
    pub dropped: Dropped,
    /// Messages on the scan or pose topics, or TF, that failed to decode (skipped).
    pub bad_messages: usize,
    /// Whether scans were moved from their own frame into the base frame.
    pub scans_moved_from: Option<String>,
}

/// What [`import`] wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ImportSummary {
    pub out: PathBuf,
    pub sequences: Vec<SequenceSummary>,
}

impl ImportSummary {
    pub fn kept(&self) -> usize {
        self.sequences.iter().map(|s| s.kept).sum()
    }
    pub fn images(&self) -> usize {
        self.sequences.iter().map(|s| s.images).sum()
    }
    pub fn dropped(&self) -> Dropped {
        let mut d = Dropped::default();
        for s in &self.sequences {
            d.add(&s.dropped);
        }
        d
    }
}

impl fmt::Display for ImportSummary {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        writeln!(
            f,
            "{:<16} {:>7} {:>7} {:>7} {:>7}  dropped",
            "sequence", "images", "scans", "poses", "kept"
        )?;
        for s in &self.sequences {
            writeln!(
                f,
                "{:<16} {:>7} {:>7} {:>7} {:>7}  {}",
                s.name, s.images, s.scans, s.poses, s.kept, s.dropped
            )?;
            if s.bad_messages > 0 {
                writeln!(
                    f,
                    "{:<16} {} undecodable scan/pose/TF messages skipped",
                    "", s.bad_messages
                )?;
            }
            if let Some(fr) = &s.scans_moved_from {
                writeln!(
                    f,
                    "{:<16} scans moved from frame '{fr}' into the base frame",
                    ""
                )?;
            }
        }
        write!(
            f,
            "kept {} of {} frames in {} sequences ({}) -> {}",
            self.kept(),
            self.images(),
            self.sequences.len(),
            self.dropped(),
            self.out.display()
        )
    }
}

/// One bag: a single `.mcap` file, or a rosbag2 folder whose `.mcap` files
/// (in name order) are one recording.
#[derive(Debug, Clone)]
struct BagInput {
    name: String,
    path: PathBuf,
    files: Vec<PathBuf>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ImportError + '_ {
    move |e| ImportError::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

fn bag_input(path: &Path) -> Result<BagInput, ImportError> {
    let meta = std::fs::metadata(path).map_err(io_err(path))?;
    let files = if meta.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(io_err(path))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        v.sort();
        if v.is_empty() {
            return Err(ImportError::Options(format!(
                "{} is a folder without .mcap files",
                path.display()
            )));
        }
        v
    } else {
        vec![path.to_path_buf()]
    };
    let name = if meta.is_dir() {
        path.file_name()
    } else {
        path.file_stem()
    }
    .map(|s| s.to_string_lossy().into_owned())
    .unwrap_or_default();
    if name.is_empty() || name.starts_with('.') || name.contains(['/', '\\']) {
        return Err(ImportError::Options(format!(
            "{}: '{name}' is not usable as a sequence name (rename the bag)",
            path.display()
        )));
    }
    Ok(BagInput {
        name,
        path: path.to_path_buf(),
        files,
    })
}

/// Counts the bytes read, for the error offset and progress.
struct Counting<'a, R> {
    inner: R,
    pos: u64,
    progress: &'a (dyn Fn(u64) + Sync),
}

impl<R: Read> Read for Counting<'_, R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.pos += n as u64;
        (self.progress)(n as u64);
        Ok(n)
    }
}

/// Streams every message of a bag's files to `f` (which returns `false` to
/// stop early). Errors name the file and the byte offset reached.
fn for_each_message(
    bag: &BagInput,
    progress: &(dyn Fn(u64) + Sync),
    mut f: impl FnMut(&Path, ::mcap::Message<'static>) -> Result<bool, ImportError>,
) -> Result<(), ImportError> {
    for file in &bag.files {
        let fh = std::fs::File::open(file).map_err(io_err(file))?;
        let len = fh.metadata().map_err(io_err(file))?.len();
        let mut src = Counting {
            inner: std::io::BufReader::with_capacity(1 << 20, fh),
            pos: 0,
            progress,
        };
        let mut reader = ::mcap::io::MessageReader::new(&mut src);
        let mut err = None;
        for m in reader.by_ref() {
            match m {
                Ok(m) => {
                    if !f(file, m)? {
                        return Ok(());
                    }
                }
                Err(e) => {
                    err = Some(e);
                    break;
                }
            }
        }
        drop(reader);
        if let Some(e) = err {
            return Err(ImportError::Bag {
                path: file.clone(),
                offset: src.pos,
                len,
                source: e,
            });
        }
    }
    Ok(())
}

/// How a topic was declared in the bag.
#[derive(Debug, Clone)]
struct TopicInfo {
    schema: String,
    encoding: String,
}

fn topic_list(topics: &BTreeMap<String, TopicInfo>) -> String {
    if topics.is_empty() {
        return "none".into();
    }
    topics
        .iter()
        .map(|(t, i)| format!("{t} [{}]", i.schema))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Stamp of a message: its header stamp, or the bag's log time when the
/// header stamp is zero (drivers that leave it unset).
fn stamp_of(h: &msg::Header, log_time: u64) -> i64 {
    if h.stamp.is_zero() {
        log_time.min(i64::MAX as u64) as i64
    } else {
        h.stamp.to_nanos()
    }
}

/// Interpolates between two poses: position linearly, rotation by slerp.
fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    let tr = a.translation.vector.lerp(&b.translation.vector, t);
    let qa = a.rotation;
    let mut qb = b.rotation;
    if qa.coords.dot(&qb.coords) < 0.0 {
        qb = UnitQuaternion::new_unchecked(-qb.into_inner());
    }
    let q = qa
        .try_slerp(&qb, t, 1e-12)
        .unwrap_or(if t < 0.5 { qa } else { qb });
    Isometry3::from_parts(Translation3::from(tr), q)
}

/// A stamped series (sorted by stamp) looked up with interpolation.
#[derive(Debug, Default)]
struct Series {
    items: Vec<(i64, Isometry3<f64>)>,
}

impl Series {
    fn sort(&mut self) {
        self.items.sort_by_key(|(t, _)| *t);
    }

    /// The value at `t`: an exact stamp, or interpolated between the
    /// neighbours when they are at most `max_gap` ns apart.
    fn at(&self, t: i64, max_gap: i64) -> Option<Isometry3<f64>> {
        let i = self.items.partition_point(|(s, _)| *s < t);
        if let Some((s, v)) = self.items.get(i) {
            if *s == t {
                return Some(*v);
            }
        }
        let (ta, a) = self.items.get(i.checked_sub(1)?)?;
        let (tb, b) = self.items.get(i)?;
        if tb - ta > max_gap {
            return None;
        }
        Some(interpolate(a, b, (t - ta) as f64 / (tb - ta) as f64))
    }
}

/// The TF tree of a bag: each child frame's parent and its transform
/// (static, or a stamped series).
#[derive(Debug, Default)]
struct TfTree {
    parent: HashMap<String, String>,
    statics: HashMap<String, Isometry3<f64>>,
    dynamic: HashMap<String, Series>,
}

impl TfTree {
    fn add(&mut self, t: &msg::TransformStamped, is_static: bool, log_time: u64) -> bool {
        let Some(iso) = iso_from_transform(&t.transform) else {
            return false;
        };
        let child = t.child_frame_id.trim_start_matches('/').to_string();
        let parent = t.header.frame_id.trim_start_matches('/').to_string();
        if child.is_empty() || parent.is_empty() || child == parent {
            return false;
        }
        self.parent.insert(child.clone(), parent);
        if is_static {
            self.statics.insert(child, iso);
        } else {
            self.dynamic
                .entry(child)
                .or_default()
                .items
                .push((stamp_of(&t.header, log_time), iso));
        }
        true
    }

    fn finish(&mut self) {
        for s in self.dynamic.values_mut() {
            s.sort();
        }
    }

    /// Frames from `frame` up to its root, `frame` first.
    fn ancestors(&self, frame: &str) -> Vec<String> {
        let mut v = vec![frame.to_string()];
        let mut cur = frame;
        while let Some(p) = self.parent.get(cur) {
            if v.iter().any(|f| f == p) {
                break; // a cycle: stop rather than loop
            }
            v.push(p.clone());
            cur = p;
        }
        v
    }

    fn frames(&self) -> String {
        let mut f: Vec<&str> = self
            .parent
            .iter()
            .flat_map(|(c, p)| [c.as_str(), p.as_str()])
            .collect::<HashSet<_>>()
            .into_iter()
            .collect();
        f.sort();
        if f.is_empty() {
            "no frames at all".into()
        } else {
            format!("frames {}", f.join(", "))
        }
    }

    /// The frames of the chain `parent` -> `child` through their lowest
    /// common ancestor, or why there is none.
    fn chain(&self, parent: &str, child: &str) -> Result<(Vec<String>, Vec<String>), String> {
        let known = |f: &str| self.parent.contains_key(f) || self.parent.values().any(|p| p == f);
        for f in [parent, child] {
            if !known(f) {
                return Err(format!(
                    "frame '{f}' is not in the TF tree ({})",
                    self.frames()
                ));
            }
        }
        let up_c = self.ancestors(child);
        let up_p = self.ancestors(parent);
        match up_c.iter().position(|f| up_p.contains(f)) {
            Some(i) => {
                let lca = &up_c[i];
                let j = up_p.iter().position(|f| f == lca).unwrap_or(0);
                Ok((up_p[..j].to_vec(), up_c[..i].to_vec()))
            }
            None => Err(format!(
                "'{parent}' is under root '{}' and '{child}' under root '{}', which are not connected ({})",
                up_p.last().map(String::as_str).unwrap_or(parent),
                up_c.last().map(String::as_str).unwrap_or(child),
                self.frames()
            )),
        }
    }

    /// A frame's transform from its parent at `t`.
    fn edge(&self, frame: &str, t: Option<i64>, max_gap: i64) -> Option<Isometry3<f64>> {
        if let Some(s) = self.statics.get(frame) {
            return Some(*s);
        }
        self.dynamic.get(frame)?.at(t?, max_gap)
    }

    /// The pose of `child` in `parent` at `t` (`None`: static transforms only).
    fn lookup(
        &self,
        chain: &(Vec<String>, Vec<String>),
        t: Option<i64>,
        max_gap: i64,
    ) -> Option<Isometry3<f64>> {
        // lca_T_child = product over the child's side, lca_T_parent likewise.
        let side = |frames: &[String]| -> Option<Isometry3<f64>> {
            let mut acc = Isometry3::identity();
            for f in frames {
                acc = self.edge(f, t, max_gap)? * acc;
            }
            Some(acc)
        };
        let lca_t_parent = side(&chain.0)?;
        let lca_t_child = side(&chain.1)?;
        Some(lca_t_parent.inverse() * lca_t_child)
    }
}

/// What the first pass keeps of a bag.
#[derive(Default)]
struct FirstPass {
    topics: BTreeMap<String, TopicInfo>,
    /// (ordinal among the image topic's messages, stamp); `None` stamp: undecodable header.
    images: Vec<(u64, Option<i64>)>,
    scans: Vec<(i64, String, LaserScan)>,
    poses: Series,
    pose_frame: Option<String>,
    pose_child: Option<String>,
    tf: TfTree,
    bad_messages: usize,
}

const IMAGE_TYPES: [&str; 2] = [msg::CompressedImage::TYPE_NAME, msg::Image::TYPE_NAME];
const POSE_TYPES: [&str; 2] = [
    msg::PoseWithCovarianceStamped::TYPE_NAME,
    msg::Odometry::TYPE_NAME,
];

/// Checks a needed topic's declaration the first time it is seen.
fn check_topic(
    bag: &Path,
    topic: &str,
    info: &TopicInfo,
    expected: &[&str],
) -> Result<(), ImportError> {
    if info.encoding != "cdr" {
        return Err(ImportError::Encoding {
            bag: bag.to_path_buf(),
            topic: topic.into(),
            encoding: info.encoding.clone(),
        });
    }
    if !expected.contains(&info.schema.as_str()) {
        return Err(ImportError::TopicType {
            bag: bag.to_path_buf(),
            topic: topic.into(),
            found: if info.schema.is_empty() {
                "no schema".into()
            } else {
                info.schema.clone()
            },
            expected: expected.join(" or "),
        });
    }
    Ok(())
}

fn first_pass(
    bag: &BagInput,
    opts: &ImportOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<FirstPass, ImportError> {
    let mut fp = FirstPass::default();
    let pose_topic = match &opts.pose {
        PoseSource::Topic(t) => Some(t.as_str()),
        PoseSource::Tf { .. } => None,
    };
    let mut checked: HashSet<u16> = HashSet::new();
    let mut image_ordinal = 0u64;
    for_each_message(bag, progress, |file, m| {
        let topic = m.channel.topic.as_str();
        let needed = topic == opts.image_topic
            || topic == opts.scan_topic
            || Some(topic) == pose_topic
            || topic == "/tf"
            || topic == "/tf_static";
        let schema = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        if checked.insert(m.channel.id) {
            let info = TopicInfo {
                schema,
                encoding: m.channel.message_encoding.clone(),
            };
            if needed {
                let expected: &[&str] = if topic == opts.image_topic {
                    &IMAGE_TYPES
                } else if topic == opts.scan_topic {
                    &[msg::LaserScan::TYPE_NAME]
                } else if Some(topic) == pose_topic {
                    &POSE_TYPES
                } else {
                    &[msg::TFMessage::TYPE_NAME]
                };
                check_topic(file, topic, &info, expected)?;
            }
            fp.topics.insert(topic.to_string(), info);
        }
        if !needed {
            return Ok(true);
        }
        let data = &m.data[..];
        if topic == opts.image_topic {
            let stamp = cdr::decode::<HeaderOnly>(data)
                .ok()
                .map(|h| stamp_of(&h.header, m.log_time));
            fp.images.push((image_ordinal, stamp));
            image_ordinal += 1;
        } else if topic == opts.scan_topic {
            match cdr::decode::<msg::LaserScan>(data) {
                Ok(s) => {
                    let frame = s.header.frame_id.trim_start_matches('/').to_string();
                    fp.scans
                        .push((stamp_of(&s.header, m.log_time), frame, scan_from_ros(&s)));
                }
                Err(_) => fp.bad_messages += 1,
            }
        } else if Some(topic) == pose_topic {
            let odom = m
                .channel
                .schema
                .as_ref()
                .is_some_and(|s| s.name == msg::Odometry::TYPE_NAME);
            let decoded = if odom {
                cdr::decode::<msg::Odometry>(data)
                    .map(|o| (o.header, Some(o.child_frame_id), o.pose.pose))
            } else {
                cdr::decode::<msg::PoseWithCovarianceStamped>(data)
                    .map(|p| (p.header, None, p.pose.pose))
            };
            match decoded
                .ok()
                .and_then(|(h, c, p)| Some((h, c, iso_from_pose(&p)?)))
            {
                Some((h, c, iso)) => {
                    let frame = h.frame_id.trim_start_matches('/').to_string();
                    if !frame.is_empty() && frame != opts.map_frame {
                        return Err(ImportError::PoseFrame {
                            bag: file.to_path_buf(),
                            topic: topic.into(),
                            frame,
                            map_frame: opts.map_frame.clone(),
                        });
                    }
                    fp.pose_frame.get_or_insert(frame);
                    if let Some(c) = c {
                        fp.pose_child
                            .get_or_insert(c.trim_start_matches('/').to_string());
                    }
                    fp.poses.items.push((stamp_of(&h, m.log_time), iso));
                }
                None => fp.bad_messages += 1,
            }
        } else {
            match cdr::decode::<msg::TFMessage>(data) {
                Ok(tf) => {
                    for t in &tf.transforms {
                        if !fp.tf.add(t, topic == "/tf_static", m.log_time) {
                            fp.bad_messages += 1;
                        }
                    }
                }
                Err(_) => fp.bad_messages += 1,
            }
        }
        Ok(true)
    })?;
    fp.poses.sort();
    fp.scans.sort_by_key(|(t, _, _)| *t);
    fp.tf.finish();
    Ok(fp)
}

/// A frame chosen to keep: where its image is and what goes with it.
struct Selected {
    ordinal: u64,
    stamp: i64,
    pose: Isometry3<f64>,
    scan: LaserScan,
}

/// Image bytes for the dataset: JPEG or PNG as recorded (checked to
/// decode), raw pixels encoded to JPEG. `Err` when undecodable.
fn dataset_image(
    schema_is_raw: bool,
    data: &[u8],
    quality: u8,
) -> Result<(Vec<u8>, &'static str), String> {
    let limits = ImageLimits::default();
    if schema_is_raw {
        let m: msg::Image = cdr::decode(data).map_err(|e| e.to_string())?;
        let rgb = image_to_rgb(&m).map_err(|e| e.to_string())?;
        if rgb.width() < 8 || rgb.height() < 8 {
            return Err(format!(
                "image is {}x{}, under 8x8",
                rgb.width(),
                rgb.height()
            ));
        }
        let mut jpeg = Vec::with_capacity(32 * 1024);
        let enc =
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality.clamp(1, 100));
        rgb.write_with_encoder(enc).map_err(|e| e.to_string())?;
        Ok((jpeg, "jpg"))
    } else {
        let m: msg::CompressedImage = cdr::decode(data).map_err(|e| e.to_string())?;
        let img = decode_image(&m.data, None, &limits).map_err(|e| e.to_string())?;
        if img.width() < 8 || img.height() < 8 {
            return Err(format!(
                "image is {}x{}, under 8x8",
                img.width(),
                img.height()
            ));
        }
        let ext = if m.data.starts_with(&[0xFF, 0xD8]) {
            "jpg"
        } else {
            "png"
        };
        Ok((m.data, ext))
    }
}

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

/// The hidden folder a dataset is written into before it is renamed into
/// place; removed on drop unless committed.
struct Staging {
    dir: PathBuf,
    done: bool,
}

impl Staging {
    fn new(out: &Path) -> Result<Self, ImportError> {
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| {
                ImportError::Options(format!("{} is not a folder path", out.display()))
            })?;
        std::fs::create_dir_all(&parent).map_err(io_err(&parent))?;
        let dir = parent.join(format!(".{name}.import-{}", std::process::id()));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
        }
        std::fs::create_dir(&dir).map_err(io_err(&dir))?;
        Ok(Self { dir, done: false })
    }

    /// Renames the staged dataset to `out` (replacing what is there when
    /// `overwrite`; an empty folder is replaced regardless).
    fn commit(mut self, out: &Path, overwrite: bool) -> Result<(), ImportError> {
        let mut old = None;
        if out.exists() {
            let empty = out.is_dir()
                && std::fs::read_dir(out)
                    .map_err(io_err(out))?
                    .next()
                    .is_none();
            if empty {
                std::fs::remove_dir(out).map_err(io_err(out))?;
            } else if overwrite {
                let aside = self.dir.with_extension("old");
                std::fs::rename(out, &aside).map_err(io_err(out))?;
                old = Some(aside);
            } else {
                return Err(ImportError::OutputExists(out.to_path_buf()));
            }
        }
        std::fs::rename(&self.dir, out).map_err(io_err(out))?;
        self.done = true;
        if let Some(o) = old {
            if let Err(e) = std::fs::remove_dir_all(&o) {
                tracing::warn!(path = %o.display(), error = %e, "could not remove the replaced dataset");
            }
        }
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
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
            Some(_) => fp.tf.dynamic.values().map(|s| s.items.len()).sum(),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn iso(x: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::new(
            nalgebra::Vector3::new(x, 0.0, 0.0),
            nalgebra::Vector3::new(0.0, 0.0, yaw),
        )
    }

    #[test]
    fn series_interpolates_within_the_gap_only() {
        let mut s = Series {
            items: vec![
                (100, iso(1.0, 0.0)),
                (0, iso(0.0, 0.0)),
                (300, iso(3.0, 1.0)),
            ],
        };
        s.sort();
        assert_eq!(s.at(0, 10).unwrap().translation.x, 0.0);
        let m = s.at(50, 100).unwrap();
        assert!((m.translation.x - 0.5).abs() < 1e-12);
        assert!(s.at(50, 99).is_none());
        assert!(s.at(200, 150).is_none());
        let m = s.at(200, 200).unwrap();
        assert!((m.rotation.angle() - 0.5).abs() < 1e-9);
        assert!(s.at(-1, 1000).is_none() && s.at(301, 1000).is_none());
    }

    #[test]
    fn tf_chain_composes_through_the_common_ancestor() {
        let mut tf = TfTree::default();
        let ts = |p: &str, c: &str, x: f64, stamp: i64| msg::TransformStamped {
            header: msg::Header::new(stamp, p),
            child_frame_id: c.into(),
            transform: crate::ros::convert::transform_from_iso(&iso(x, 0.0)),
        };
        assert!(tf.add(&ts("map", "odom", 1.0, 10), false, 0));
        assert!(tf.add(&ts("odom", "base_link", 2.0, 10), false, 0));
        assert!(tf.add(&ts("base_link", "laser", 0.25, 0), true, 0));
        tf.finish();
        let c = tf.chain("map", "base_link").unwrap();
        assert!((tf.lookup(&c, Some(10), 0).unwrap().translation.x - 3.0).abs() < 1e-12);
        assert!(tf.lookup(&c, Some(11), 0).is_none());
        let c = tf.chain("base_link", "laser").unwrap();
        assert!((tf.lookup(&c, None, 0).unwrap().translation.x - 0.25).abs() < 1e-12);
        // The chain may go up before it goes down.
        let c = tf.chain("laser", "odom").unwrap();
        assert!((tf.lookup(&c, Some(10), 0).unwrap().translation.x + 2.25).abs() < 1e-12);
        let e = tf.chain("map", "camera").unwrap_err();
        assert!(e.contains("'camera' is not in the TF tree"), "{e}");
        assert!(tf.add(&ts("world", "other", 1.0, 10), false, 0));
        let e = tf.chain("map", "other").unwrap_err();
        assert!(e.contains("not connected"), "{e}");
    }
}
