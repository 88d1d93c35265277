//! What an import is asked (options, the pose source) and what it answers
//! (its summary, what it dropped and why, its errors).

use crate::ros::cdr::CdrError;
use std::fmt;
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
    Data(#[from] crate::data::DataError),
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

/// An I/O error on `path`, as an import error.
pub(super) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ImportError + '_ {
    move |e| ImportError::Io {
        path: path.to_path_buf(),
        source: e,
    }
}
