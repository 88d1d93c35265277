//! Reading a bag: its files, streaming its messages, the first pass (what
//! topics, stamps, scans, poses and TF it holds) and the choice of the
//! frames to keep.

use super::options::*;
use crate::ros::cdr::{self};
use crate::ros::convert::{image_to_rgb, iso_from_pose, scan_from_ros};
use crate::ros::msg::{self, HeaderOnly, RosMessage};
use crate::ros::tf::{stamp_of, Series, TfTree};
use crate::sensor::{decode_image, ImageLimits, LaserScan};
use nalgebra::Isometry3;
use std::collections::{BTreeMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};

/// One bag: a single `.mcap` file, or a rosbag2 folder whose `.mcap` files
/// (in name order) are one recording.
#[derive(Debug, Clone)]
pub(super) struct BagInput {
    pub(super) name: String,
    pub(super) path: PathBuf,
    pub(super) files: Vec<PathBuf>,
}

pub(super) fn bag_input(path: &Path) -> Result<BagInput, ImportError> {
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
pub(super) struct Counting<'a, R> {
    pub(super) inner: R,
    pub(super) pos: u64,
    pub(super) progress: &'a (dyn Fn(u64) + Sync),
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
pub(super) fn for_each_message(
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
pub(super) struct TopicInfo {
    pub(super) schema: String,
    pub(super) encoding: String,
}

pub(super) fn topic_list(topics: &BTreeMap<String, TopicInfo>) -> String {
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
/// What the first pass keeps of a bag.
#[derive(Default)]
pub(super) struct FirstPass {
    pub(super) topics: BTreeMap<String, TopicInfo>,
    /// (ordinal among the image topic's messages, stamp); `None` stamp: undecodable header.
    pub(super) images: Vec<(u64, Option<i64>)>,
    pub(super) scans: Vec<(i64, String, LaserScan)>,
    pub(super) poses: Series,
    pub(super) pose_frame: Option<String>,
    pub(super) pose_child: Option<String>,
    pub(super) tf: TfTree,
    pub(super) bad_messages: usize,
}

pub(super) const IMAGE_TYPES: [&str; 2] = [msg::CompressedImage::TYPE_NAME, msg::Image::TYPE_NAME];
pub(super) const POSE_TYPES: [&str; 2] = [
    msg::PoseWithCovarianceStamped::TYPE_NAME,
    msg::Odometry::TYPE_NAME,
];

/// Checks a needed topic's declaration the first time it is seen.
pub(super) fn check_topic(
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

pub(super) fn first_pass(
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
pub(super) struct Selected {
    pub(super) ordinal: u64,
    pub(super) stamp: i64,
    pub(super) pose: Isometry3<f64>,
    pub(super) scan: LaserScan,
}

/// Image bytes for the dataset: JPEG or PNG as recorded (checked to
/// decode), raw pixels encoded to JPEG. `Err` when undecodable.
pub(super) fn dataset_image(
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
