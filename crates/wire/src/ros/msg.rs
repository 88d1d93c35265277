//! ROS 2 message types, field for field as their `.msg` files define them,
//! so that their serde form is their CDR form ([`super::cdr`]).
//!
//! Each type knows its ROS name (`sensor_msgs/msg/LaserScan`) and its
//! `.msg` definition; [`schema_text`] concatenates a type's definition with
//! those of every type it uses (the `ros2msg` schema encoding that rosbag2
//! writes into MCAP files and Foxglove reads).

use serde::de::{self, SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;

/// A ROS 2 message type: its CDR form is its serde form.
pub trait RosMessage: Serialize + for<'de> Deserialize<'de> {
    /// Full ROS type name, e.g. `sensor_msgs/msg/LaserScan`.
    const TYPE_NAME: &'static str;
}

/// `builtin_interfaces/msg/Time`: seconds and nanoseconds since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the epoch (negative stamps clamp to 0, stamps
    /// past 2038 saturate, as `i32` seconds cannot hold them).
    pub fn from_nanos(ns: i64) -> Self {
        let ns = ns.max(0);
        let sec = (ns / 1_000_000_000).min(i32::MAX as i64) as i32;
        let nanosec = (ns % 1_000_000_000) as u32;
        Self { sec, nanosec }
    }

    /// Nanoseconds since the epoch.
    pub fn to_nanos(self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    pub fn is_zero(self) -> bool {
        self.sec == 0 && self.nanosec == 0
    }
}

/// `std_msgs/msg/Header`: when and in which frame a message was measured.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    pub fn new(stamp_ns: i64, frame_id: &str) -> Self {
        Self {
            stamp: Time::from_nanos(stamp_ns),
            frame_id: frame_id.into(),
        }
    }
}

/// `geometry_msgs/msg/Point`, metres.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion` (x, y, z, w); the identity is w = 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/msg/Pose`: a position and an orientation.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// A row-major 6x6 covariance (`float64[36]`): x, y, z, rotation about x, y, z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Self([0.0; 36])
    }
}

impl Covariance {
    /// A diagonal covariance from the six variances.
    pub fn diagonal(var: [f64; 6]) -> Self {
        let mut c = [0.0; 36];
        for (i, v) in var.iter().enumerate() {
            c[i * 7] = *v;
        }
        Self(c)
    }
}

// serde derives arrays only up to 32 elements; a fixed-size array is a CDR
// tuple (no length prefix).
impl Serialize for Covariance {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Covariance;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Covariance, A::Error> {
                let mut c = [0.0; 36];
                for (i, slot) in c.iter_mut().enumerate() {
                    *slot = seq
                        .next_element()?
                        .ok_or_else(|| de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance(c))
            }
        }
        d.deserialize_tuple(36, V)
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/msg/PoseWithCovarianceStamped` (AMCL's `/amcl_pose`, RViz's `/initialpose`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseWithCovarianceStamped {
    pub header: Header,
    pub pose: PoseWithCovariance,
}

/// `geometry_msgs/msg/Transform`: the child frame's pose in the parent frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/msg/TransformStamped`: `header.frame_id` is the parent,
/// `child_frame_id` the child.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `geometry_msgs/msg/Twist`: metres per second and radians per second.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// `geometry_msgs/msg/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `nav_msgs/msg/Odometry`: the pose of `child_frame_id` in `header.frame_id`,
/// the twist in `child_frame_id`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `sensor_msgs/msg/CompressedImage`: `format` is e.g. `jpeg`, `png` or
/// image_transport's `bgr8; jpeg compressed bgr8`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/Image`: raw pixels, `step` bytes per row.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    /// `rgb8`, `bgr8`, `mono8`, ... (sensor_msgs/image_encodings.hpp).
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/LaserScan`: beam `i` at `angle_min + i * angle_increment`
/// radians in `header.frame_id`, ranges in metres.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}

/// `tf2_msgs/msg/TFMessage`, the type of `/tf` and `/tf_static`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `std_srvs/srv/Trigger` request. An empty ROS 2 struct still carries one
/// byte on the wire, which this field stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TriggerRequest {
    pub structure_needs_at_least_one_member: u8,
}

/// `std_srvs/srv/Trigger` response.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TriggerResponse {
    pub success: bool,
    pub message: String,
}

/// Only a message's leading header: decodes the header of any stamped
/// message (CDR needs no more than the prefix), for cheap stamp scans.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct HeaderOnly {
    pub header: Header,
}

macro_rules! ros_message {
    ($($t:ty => $name:literal),* $(,)?) => {
        $(impl RosMessage for $t { const TYPE_NAME: &'static str = $name; })*
    };
}

ros_message! {
    Time => "builtin_interfaces/msg/Time",
    Header => "std_msgs/msg/Header",
    Point => "geometry_msgs/msg/Point",
    Vector3 => "geometry_msgs/msg/Vector3",
    Quaternion => "geometry_msgs/msg/Quaternion",
    Pose => "geometry_msgs/msg/Pose",
    PoseWithCovariance => "geometry_msgs/msg/PoseWithCovariance",
    PoseWithCovarianceStamped => "geometry_msgs/msg/PoseWithCovarianceStamped",
    Transform => "geometry_msgs/msg/Transform",
    TransformStamped => "geometry_msgs/msg/TransformStamped",
    Twist => "geometry_msgs/msg/Twist",
    TwistWithCovariance => "geometry_msgs/msg/TwistWithCovariance",
    Odometry => "nav_msgs/msg/Odometry",
    CompressedImage => "sensor_msgs/msg/CompressedImage",
    Image => "sensor_msgs/msg/Image",
    LaserScan => "sensor_msgs/msg/LaserScan",
    TFMessage => "tf2_msgs/msg/TFMessage",
    TriggerRequest => "std_srvs/srv/Trigger_Request",
    TriggerResponse => "std_srvs/srv/Trigger_Response",
}

/// `.msg` definitions (comments and constants left out), by full type name.
/// Field types are written fully qualified.
pub const DEFINITIONS: &[(&str, &str)] = &[
    ("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n"),
    (
        "std_msgs/msg/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    ),
    ("geometry_msgs/msg/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
    (
        "geometry_msgs/msg/Vector3",
        "float64 x\nfloat64 y\nfloat64 z\n",
    ),
    (
        "geometry_msgs/msg/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    ),
    (
        "geometry_msgs/msg/Pose",
        "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    ),
    (
        "geometry_msgs/msg/PoseWithCovariance",
        "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    ),
    (
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n",
    ),
    (
        "geometry_msgs/msg/Transform",
        "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    ),
    (
        "geometry_msgs/msg/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
    ),
    (
        "geometry_msgs/msg/Twist",
        "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    ),
    (
        "geometry_msgs/msg/TwistWithCovariance",
        "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
    ),
    (
        "nav_msgs/msg/Odometry",
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
    ),
    (
        "sensor_msgs/msg/CompressedImage",
        "std_msgs/Header header\nstring format\nuint8[] data\n",
    ),
    (
        "sensor_msgs/msg/Image",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    ),
    (
        "sensor_msgs/msg/LaserScan",
        "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities\n",
    ),
    (
        "tf2_msgs/msg/TFMessage",
        "geometry_msgs/TransformStamped[] transforms\n",
    ),
    (
        "std_srvs/srv/Trigger_Request",
        "uint8 structure_needs_at_least_one_member\n",
    ),
    (
        "std_srvs/srv/Trigger_Response",
        "bool success\nstring message\n",
    ),
    // The service event message every ROS 2 service type carries (Iron on);
    // only its type description matters here (the Trigger type hash).
    (
        "service_msgs/msg/ServiceEventInfo",
        "uint8 event_type\nbuiltin_interfaces/Time stamp\nchar[16] client_gid\nint64 sequence_number\n",
    ),
    (
        "std_srvs/srv/Trigger_Event",
        "service_msgs/ServiceEventInfo info\nstd_srvs/srv/Trigger_Request[<=1] request\nstd_srvs/srv/Trigger_Response[<=1] response\n",
    ),
];

/// ROS 2 service types: full name -> (request, response, event) message types.
pub const SERVICES: &[(&str, [&str; 3])] = &[(
    "std_srvs/srv/Trigger",
    [
        "std_srvs/srv/Trigger_Request",
        "std_srvs/srv/Trigger_Response",
        "std_srvs/srv/Trigger_Event",
    ],
)];

/// `pkg/msg/Type` (or `pkg/srv/Type`) as the DDS type name rmw_zenoh puts in
/// its key expressions and liveliness tokens: `pkg::msg::dds_::Type_`.
pub fn dds_type_name(type_name: &str) -> String {
    let mut parts: Vec<&str> = type_name.split('/').collect();
    let last = parts.pop().unwrap_or_default();
    let mut out = String::new();
    for p in parts {
        out.push_str(p);
        out.push_str("::");
    }
    out.push_str("dds_::");
    out.push_str(last);
    out.push('_');
    out
}

/// The `.msg` definition of one type (without its dependencies).
pub fn definition(type_name: &str) -> Option<&'static str> {
    DEFINITIONS
        .iter()
        .find(|(n, _)| *n == type_name)
        .map(|(_, d)| *d)
}

/// `pkg/Type` or `pkg/msg/Type` as the full `pkg/msg/Type` name.
fn full_name(t: &str) -> String {
    let mut parts = t.split('/');
    match (parts.next(), parts.next(), parts.next()) {
        (Some(p), Some(n), None) => format!("{p}/msg/{n}"),
        _ => t.to_string(),
    }
}

/// Complex field types a definition refers to, as full names, in order.
fn field_types(def: &str) -> Vec<String> {
    def.lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|t| t.contains('/'))
        .map(|t| full_name(t.split('[').next().unwrap_or(t)))
        .collect()
}

/// The complete `ros2msg` schema of a type: its definition, then each type it
/// uses (depth first, once each) behind a line of 80 `=` and `MSG: pkg/msg/Type`.
/// `None` for a type this module does not define.
pub fn schema_text(type_name: &str) -> Option<String> {
    let mut out = definition(type_name)?.to_string();
    let mut seen = vec![type_name.to_string()];
    let mut stack: Vec<String> = field_types(&out).into_iter().rev().collect();
    while let Some(t) = stack.pop() {
        if seen.contains(&t) {
            continue;
        }
        let def = definition(&t)?;
        out.push_str(&"=".repeat(80));
        out.push_str("\nMSG: ");
        out.push_str(&t);
        out.push('\n');
        out.push_str(def);
        stack.extend(field_types(def).into_iter().rev());
        seen.push(t);
    }
    Some(out)
}

/// serde helper: `uint8[]` as one length-prefixed byte block (not byte by byte).
mod bytes {
    use serde::de::{self, Visitor};
    use serde::{Deserializer, Serializer};
    use std::fmt;

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a byte sequence")
            }
            fn visit_bytes<E: de::Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E: de::Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
            fn visit_seq<A: de::SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
                let mut out = Vec::new();
                while let Some(b) = seq.next_element()? {
                    out.push(b);
                }
                Ok(out)
            }
        }
        d.deserialize_byte_buf(V)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_message_type_has_a_complete_schema() {
        for (name, _) in DEFINITIONS {
            let s = schema_text(name).unwrap_or_else(|| panic!("{name}"));
            assert!(s.ends_with('\n'));
        }
        let s = schema_text(Odometry::TYPE_NAME).unwrap();
        for dep in [
            "MSG: std_msgs/msg/Header",
            "MSG: builtin_interfaces/msg/Time",
            "MSG: geometry_msgs/msg/PoseWithCovariance",
            "MSG: geometry_msgs/msg/Pose",
            "MSG: geometry_msgs/msg/Point",
            "MSG: geometry_msgs/msg/Quaternion",
            "MSG: geometry_msgs/msg/TwistWithCovariance",
            "MSG: geometry_msgs/msg/Twist",
            "MSG: geometry_msgs/msg/Vector3",
        ] {
            assert_eq!(s.matches(&format!("{dep}\n")).count(), 1, "{dep} in\n{s}");
        }
        assert!(s.starts_with("std_msgs/Header header\n"));
        assert!(schema_text("foo_msgs/msg/Nope").is_none());
    }

    #[test]
    fn time_round_trips_nanoseconds() {
        let ns = 1_700_000_000_666_666_667;
        let t = Time::from_nanos(ns);
        assert_eq!((t.sec, t.nanosec), (1_700_000_000, 666_666_667));
        assert_eq!(t.to_nanos(), ns);
        assert_eq!(Time::from_nanos(-5), Time::default());
    }
}
