//! The dataset format on disk (docs/DATASET.md): `site.toml`, `splits.toml`
//! and per sequence `poses.csv`, `images/<stamp>.jpg`, `scans/<stamp>.scan`.

use super::DataError;
use crate::sensor::{yaw_from_quaternion, LaserScan, Pose2};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const SITE_FILE: &str = "site.toml";
pub const SPLITS_FILE: &str = "splits.toml";
pub const SEQUENCES_DIR: &str = "sequences";
pub const POSES_FILE: &str = "poses.csv";
pub const IMAGES_DIR: &str = "images";
pub const SCANS_DIR: &str = "scans";
pub const POSES_HEADER: &str = "stamp,x,y,z,qx,qy,qz,qw";
/// Image file extensions accepted when reading.
pub const IMAGE_EXTS: [&str; 3] = ["jpg", "jpeg", "png"];
/// Scan file extensions accepted when reading (`.scan` binary, `.csv` text).
pub const SCAN_EXTS: [&str; 2] = ["scan", "csv"];

fn default_frame() -> String {
    "map".into()
}
fn default_tolerance() -> f64 {
    50.0
}

/// Camera description in `site.toml` (`[camera]`): pinhole intrinsics in
/// pixels; mount `[x, y, z]` metres in the robot frame; pitch up, degrees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub mount: [f64; 3],
    #[serde(default)]
    pub pitch_deg: f64,
    #[serde(default)]
    pub rate_hz: Option<f64>,
}

/// LiDAR description in `site.toml` (`[lidar]`): radians and metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarInfo {
    pub beams: usize,
    pub angle_min: f64,
    pub angle_increment: f64,
    pub range_min: f64,
    pub range_max: f64,
    /// Scan plane height above the floor, metres.
    #[serde(default)]
    pub height: Option<f64>,
}

/// `site.toml`: what the dataset is and how its stamps are matched.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteMeta {
    pub name: String,
    #[serde(default = "default_frame")]
    pub map_frame: String,
    /// Image, scan and pose stamps within this many milliseconds of each
    /// other belong to one sample.
    #[serde(default = "default_tolerance")]
    pub sync_tolerance_ms: f64,
    #[serde(default)]
    pub camera: Option<CameraInfo>,
    #[serde(default)]
    pub lidar: Option<LidarInfo>,
    /// Free-form provenance (simulator seed, scale, ...).
    #[serde(default)]
    pub source: Option<toml::Table>,
}

impl SiteMeta {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.into(),
            map_frame: default_frame(),
            sync_tolerance_ms: default_tolerance(),
            camera: None,
            lidar: None,
            source: None,
        }
    }

    pub fn read(root: &Path) -> Result<Self, DataError> {
        let p = root.join(SITE_FILE);
        let text = read_text(&p)?;
        let meta: SiteMeta = toml::from_str(&text).map_err(|e| DataError::Parse {
            path: p.clone(),
            message: e.to_string(),
        })?;
        if meta.name.trim().is_empty() {
            return Err(DataError::Parse {
                path: p,
                message: "name is empty".into(),
            });
        }
        if !(meta.sync_tolerance_ms.is_finite() && meta.sync_tolerance_ms >= 0.0) {
            return Err(DataError::Parse {
                path: p,
                message: format!(
                    "sync_tolerance_ms {} is not a non-negative number",
                    meta.sync_tolerance_ms
                ),
            });
        }
        Ok(meta)
    }

    pub fn write(&self, root: &Path) -> Result<(), DataError> {
        let text = toml::to_string_pretty(self).map_err(|e| DataError::Encode(e.to_string()))?;
        write_file(&root.join(SITE_FILE), text.as_bytes())
    }

    pub fn tolerance_ns(&self) -> i64 {
        (self.sync_tolerance_ms * 1.0e6).round() as i64
    }
}

/// `splits.toml`: `train = [...]` and `eval = [...]` sequence names, and
/// for datasets spanning several days (`sim generate --days`) the
/// `next-day` and `anywhere` evaluation splits, the day of every sequence
/// and each split's conditions. The extra keys are optional: a dataset
/// without them has `train` and `eval` (= `same-day`) only.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Splits {
    #[serde(default)]
    pub train: Vec<String>,
    #[serde(default)]
    pub eval: Vec<String>,
    /// A later day's routes, with that day's changes.
    #[serde(default, rename = "next-day", skip_serializing_if = "Vec::is_empty")]
    pub next_day: Vec<String>,
    /// A later day's kidnapped poses (anywhere on the floor, any heading).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub anywhere: Vec<String>,
    /// Day of each sequence (1 = the reference day), when known.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub days: BTreeMap<String, u32>,
    /// What each split saw, by split name (`train`, `same-day`, ...).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub conditions: BTreeMap<String, SplitConditions>,
}

/// The conditions of one split of a simulated dataset: how much of the
/// world differed from the reference day (day 1) in its samples.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct SplitConditions {
    /// Days the split's sequences come from.
    pub days: Vec<u32>,
    pub samples: usize,
    /// Mean over the samples of the share of movable furniture pieces
    /// (tables, chairs, plants, added objects) not as on day 1.
    pub changed_furniture: f64,
    /// Mean number of people in the room per sample.
    pub people: f64,
    /// Share of samples with at least one person in the room.
    pub with_people: f64,
    /// Share of samples lit otherwise than day 1 (daylight, dimmed or
    /// switched-off lights).
    pub changed_light: f64,
}

/// The evaluation split names `eval`'s `--split` takes besides `train` and
/// `eval`: `same-day` is `eval`.
pub const EVAL_SPLITS: [&str; 3] = ["same-day", "next-day", "anywhere"];

impl Splits {
    pub fn read(root: &Path) -> Result<Self, DataError> {
        let p = root.join(SPLITS_FILE);
        let text = read_text(&p)?;
        toml::from_str(&text).map_err(|e| DataError::Parse {
            path: p,
            message: e.to_string(),
        })
    }

    pub fn write(&self, root: &Path) -> Result<(), DataError> {
        let text = toml::to_string_pretty(self).map_err(|e| DataError::Encode(e.to_string()))?;
        write_file(&root.join(SPLITS_FILE), text.as_bytes())
    }

    /// Every evaluation sequence: `eval`, `next-day` and `anywhere`.
    pub fn evaluation(&self) -> impl Iterator<Item = &String> {
        self.eval.iter().chain(&self.next_day).chain(&self.anywhere)
    }

    /// Every named sequence of every split.
    pub fn all(&self) -> impl Iterator<Item = &String> {
        self.train.iter().chain(self.evaluation())
    }

    /// Sequences named in `train` and in an evaluation split (`eval`,
    /// `next-day`, `anywhere`), in `train` order. A model evaluated on
    /// sequences it trained on reports errors that mean nothing, so
    /// [`super::Dataset::open`] refuses such splits and `data check`
    /// reports them.
    pub fn overlap(&self) -> Vec<&str> {
        self.train
            .iter()
            .filter(|n| self.evaluation().any(|e| e == *n))
            .map(String::as_str)
            .collect()
    }

    /// Sequence names of a split: `train`, `eval` (or its other name
    /// `same-day`), `next-day` or `anywhere`. A dataset without a
    /// `next-day` or `anywhere` split says so.
    pub fn get(&self, split: &str) -> Result<&[String], DataError> {
        match split {
            "train" => Ok(&self.train),
            "eval" | "same-day" => Ok(&self.eval),
            "next-day" | "anywhere" => {
                let v = if split == "next-day" {
                    &self.next_day
                } else {
                    &self.anywhere
                };
                if v.is_empty() {
                    Err(DataError::MissingSplit(split.into()))
                } else {
                    Ok(v)
                }
            }
            other => Err(DataError::UnknownSplit(other.into())),
        }
    }
}

/// One row of `poses.csv`: the pose of the robot (LiDAR centre) in the map
/// frame at `stamp_ns`, position metres, orientation a unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseRow {
    pub stamp_ns: i64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub q: [f64; 4],
}

impl PoseRow {
    pub fn from_pose(stamp_ns: i64, p: &Pose2) -> Self {
        Self {
            stamp_ns,
            x: p.x,
            y: p.y,
            z: 0.0,
            q: crate::sensor::quaternion_from_yaw(p.theta),
        }
    }

    /// Planar pose, yaw by the paper's formula.
    pub fn pose2(&self) -> Pose2 {
        let [qx, qy, qz, qw] = self.q;
        Pose2::new(self.x, self.y, yaw_from_quaternion(qx, qy, qz, qw))
    }
}

/// Parses a stamp: integer nanoseconds (`1700000000123456789`) or seconds
/// with up to nine decimals (`1700000000.123456`). `None` if neither.
pub fn parse_stamp(s: &str) -> Option<i64> {
    let s = s.trim();
    let (int, frac) = match s.split_once('.') {
        Some((i, f)) => (i, Some(f)),
        None => (s, None),
    };
    if int.is_empty() || int.len() > 19 || !int.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    match frac {
        None => int.parse::<i64>().ok(),
        Some(f) => {
            if f.is_empty() || f.len() > 9 || !f.bytes().all(|b| b.is_ascii_digit()) {
                return None;
            }
            let secs = int.parse::<i64>().ok()?;
            let mut frac_ns = f.parse::<i64>().ok()?;
            for _ in f.len()..9 {
                frac_ns *= 10;
            }
            secs.checked_mul(1_000_000_000)?.checked_add(frac_ns)
        }
    }
}

/// The canonical stamp text written by this crate: integer nanoseconds.
pub fn format_stamp(ns: i64) -> String {
    ns.to_string()
}

/// Writes `poses.csv` (header, then one row per pose; 6 decimals for metres,
/// 9 for quaternion components).
pub fn write_poses(path: &Path, rows: &[PoseRow]) -> Result<(), DataError> {
    let mut s = String::with_capacity(80 * rows.len() + 32);
    s.push_str(POSES_HEADER);
    s.push('\n');
    for r in rows {
        s.push_str(&format!(
            "{},{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9}\n",
            format_stamp(r.stamp_ns),
            r.x,
            r.y,
            r.z,
            r.q[0],
            r.q[1],
            r.q[2],
            r.q[3]
        ));
    }
    write_file(path, s.as_bytes())
}

/// Problems found in single rows of `poses.csv`, with 1-based line numbers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BadRow {
    pub line: usize,
    pub message: String,
}

/// Reads `poses.csv`. Fails only when the file is unreadable or its header
/// is wrong; bad rows are returned separately so a validator can count them.
pub fn read_poses(path: &Path) -> Result<(Vec<PoseRow>, Vec<BadRow>), DataError> {
    let text = read_text(path)?;
    let mut lines = text.lines().enumerate();
    let header = loop {
        match lines.next() {
            Some((_, l)) if l.trim().is_empty() => continue,
            Some((_, l)) => break l.trim().to_string(),
            None => {
                return Err(DataError::Parse {
                    path: path.to_path_buf(),
                    message: "empty poses.csv".into(),
                })
            }
        }
    };
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    if cols != POSES_HEADER.split(',').collect::<Vec<_>>() {
        return Err(DataError::Parse {
            path: path.to_path_buf(),
            message: format!("header is '{header}', expected '{POSES_HEADER}'"),
        });
    }
    let mut rows = Vec::new();
    let mut bad = Vec::new();
    for (i, l) in lines {
        let l = l.trim();
        if l.is_empty() {
            continue;
        }
        let f: Vec<&str> = l.split(',').map(str::trim).collect();
        let line = i + 1;
        if f.len() != 8 {
            bad.push(BadRow {
                line,
                message: format!("{} fields, expected 8", f.len()),
            });
            continue;
        }
        let Some(stamp_ns) = parse_stamp(f[0]) else {
            bad.push(BadRow {
                line,
                message: format!("bad stamp '{}'", f[0]),
            });
            continue;
        };
        let v: Result<Vec<f64>, _> = f[1..].iter().map(|x| x.parse::<f64>()).collect();
        let v = match v {
            Ok(v) if v.iter().all(|x| x.is_finite()) => v,
            _ => {
                bad.push(BadRow {
                    line,
                    message: "non-numeric or non-finite value".into(),
                });
                continue;
            }
        };
        let q = [v[3], v[4], v[5], v[6]];
        let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > 1e-3 {
            bad.push(BadRow {
                line,
                message: format!("quaternion norm {norm:.4} is not 1"),
            });
            continue;
        }
        rows.push(PoseRow {
            stamp_ns,
            x: v[0],
            y: v[1],
            z: v[2],
            q,
        });
    }
    Ok((rows, bad))
}

/// Paths of one sequence's folders.
#[derive(Debug, Clone)]
pub struct SequencePaths {
    pub dir: PathBuf,
}

impl SequencePaths {
    pub fn new(root: &Path, name: &str) -> Self {
        Self {
            dir: root.join(SEQUENCES_DIR).join(name),
        }
    }
    pub fn poses(&self) -> PathBuf {
        self.dir.join(POSES_FILE)
    }
    pub fn images(&self) -> PathBuf {
        self.dir.join(IMAGES_DIR)
    }
    pub fn scans(&self) -> PathBuf {
        self.dir.join(SCANS_DIR)
    }
    pub fn image(&self, stamp_ns: i64) -> PathBuf {
        self.images()
            .join(format!("{}.jpg", format_stamp(stamp_ns)))
    }
    pub fn scan(&self, stamp_ns: i64) -> PathBuf {
        self.scans()
            .join(format!("{}.scan", format_stamp(stamp_ns)))
    }

    /// Creates the sequence, image and scan folders.
    pub fn create(&self) -> Result<(), DataError> {
        for d in [self.images(), self.scans()] {
            std::fs::create_dir_all(&d).map_err(|e| DataError::Io {
                path: d.clone(),
                source: e,
            })?;
        }
        Ok(())
    }

    /// Writes one sample's files (JPEG bytes as given, the scan in binary).
    pub fn write_sample(
        &self,
        stamp_ns: i64,
        jpeg: &[u8],
        scan: &LaserScan,
    ) -> Result<(), DataError> {
        write_file(&self.image(stamp_ns), jpeg)?;
        write_file(&self.scan(stamp_ns), &scan.to_binary())
    }
}

pub(crate) fn read_text(p: &Path) -> Result<String, DataError> {
    std::fs::read_to_string(p).map_err(|e| DataError::Io {
        path: p.to_path_buf(),
        source: e,
    })
}

pub(crate) fn write_file(p: &Path, bytes: &[u8]) -> Result<(), DataError> {
    std::fs::write(p, bytes).map_err(|e| DataError::Io {
        path: p.to_path_buf(),
        source: e,
    })
}
