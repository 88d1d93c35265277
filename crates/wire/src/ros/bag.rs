//! Writing ROS 2 bags as MCAP files the way rosbag2's MCAP storage does
//! (profile `ros2`, schemas in `ros2msg` with their dependencies, `cdr`
//! messages, each channel's `offered_qos_profiles`), so `ros2 bag info`,
//! `ros2 bag play` and Foxglove open them.

use super::cdr::{self, CdrError};
use super::msg::{schema_text, RosMessage};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error(transparent)]
    Cdr(#[from] CdrError),
    #[error("no ros2msg definition for {0}")]
    UnknownType(&'static str),
    #[error("topic {topic} already carries {existing}, not {requested}")]
    TopicType {
        topic: String,
        existing: &'static str,
        requested: &'static str,
    },
}

/// The QoS a topic was offered with, as rosbag2 records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Qos {
    /// Reliable, volatile, keep last (sensor and odometry topics as recorded).
    Reliable,
    /// Reliable, transient local (latched: `/tf_static`, maps).
    Latched,
}

impl Qos {
    /// rosbag2's YAML form (`offered_qos_profiles` channel metadata).
    pub fn yaml(self) -> String {
        let durability = match self {
            Qos::Reliable => 2,
            Qos::Latched => 1,
        };
        let inf = "\n    sec: 2147483647\n    nsec: 4294967295";
        format!(
            "- history: 3\n  depth: 0\n  reliability: 1\n  durability: {durability}\n  deadline:{inf}\n  lifespan:{inf}\n  liveliness: 1\n  liveliness_lease_duration:{inf}\n  avoid_ros_namespace_conventions: false"
        )
    }
}

/// A ROS 2 bag being written: one channel per topic, messages in the order
/// given (write them in time order), zstd-compressed 1 MiB chunks.
pub struct BagWriter<W: Write + Seek> {
    writer: mcap::Writer<W>,
    schemas: HashMap<&'static str, u16>,
    topics: HashMap<String, (u16, &'static str)>,
    sequence: u32,
}

impl BagWriter<BufWriter<File>> {
    /// Creates (or truncates) an `.mcap` file.
    pub fn create(path: &Path) -> Result<Self, BagError> {
        let f = File::create(path).map_err(|e| BagError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        Self::new(BufWriter::with_capacity(1 << 20, f))
    }
}

impl<W: Write + Seek> BagWriter<W> {
    pub fn new(w: W) -> Result<Self, BagError> {
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("fusionloc ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .create(w)?;
        Ok(Self {
            writer,
            schemas: HashMap::new(),
            topics: HashMap::new(),
            sequence: 0,
        })
    }

    /// Declares `topic` with message type `T` (done by [`Self::write`] on first use).
    pub fn add_topic<T: RosMessage>(&mut self, topic: &str, qos: Qos) -> Result<u16, BagError> {
        if let Some(&(id, ty)) = self.topics.get(topic) {
            if ty != T::TYPE_NAME {
                return Err(BagError::TopicType {
                    topic: topic.into(),
                    existing: ty,
                    requested: T::TYPE_NAME,
                });
            }
            return Ok(id);
        }
        let schema = match self.schemas.get(T::TYPE_NAME) {
            Some(&id) => id,
            None => {
                let text = schema_text(T::TYPE_NAME).ok_or(BagError::UnknownType(T::TYPE_NAME))?;
                let id = self
                    .writer
                    .add_schema(T::TYPE_NAME, "ros2msg", text.as_bytes())?;
                self.schemas.insert(T::TYPE_NAME, id);
                id
            }
        };
        let mut meta = BTreeMap::new();
        meta.insert("offered_qos_profiles".to_string(), qos.yaml());
        let id = self.writer.add_channel(schema, topic, "cdr", &meta)?;
        self.topics.insert(topic.into(), (id, T::TYPE_NAME));
        Ok(id)
    }

    /// Writes one message received at `log_time_ns` (nanoseconds since the epoch).
    pub fn write<T: RosMessage>(
        &mut self,
        topic: &str,
        log_time_ns: i64,
        msg: &T,
    ) -> Result<(), BagError> {
        let qos = if topic == "/tf_static" {
            Qos::Latched
        } else {
            Qos::Reliable
        };
        let channel_id = self.add_topic::<T>(topic, qos)?;
        let data = cdr::encode(msg)?;
        self.sequence = self.sequence.wrapping_add(1);
        let t = log_time_ns.max(0) as u64;
        self.writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time: t,
                publish_time: t,
            },
            &data,
        )?;
        Ok(())
    }

    /// Writes the summary and footer; the file is complete after this.
    pub fn finish(mut self) -> Result<W, BagError> {
        self.writer.finish()?;
        Ok(self.writer.into_inner())
    }
}
