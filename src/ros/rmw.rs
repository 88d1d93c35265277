//! rmw_zenoh's wire conventions, without Zenoh itself: key expressions of
//! topics and services, the attachment every publication, service request
//! and service reply carries, and the liveliness tokens of the ROS graph.
//! The transport (`serve::ros2`, `client::ros2`) declares them on a session.
//!
//! Checked against rmw_zenoh's `docs/design.md` and its sources
//! (`liveliness_utils.cpp`, `attachment_helpers.cpp`, `type_support_common.cpp`);
//! docs/ROS2.md names the releases.
//!
//! - Topic / service key: `<domain>/<fully qualified name without the leading
//!   slash>/<dds type>/<type hash>`, e.g.
//!   `0/robot1/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1…`.
//! - Liveliness token: `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/
//!   <enclave>/<namespace>/<node>[/<topic>/<dds type>/<hash>/<qos>]`, every
//!   `/` inside a name replaced by `%` (an empty namespace or enclave is `%`).
//! - Attachment: two layouts, see [`AttachmentLayout`].

use sha2::{Digest, Sha256};

/// Liveliness admin space of rmw_zenoh's graph.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// A QoS chunk with every policy at rmw_zenoh's default (reliable, volatile,
/// keep last) and depth 10, as rclcpp's default publisher/subscription QoS.
pub const QOS_DEFAULT_DEPTH_10: &str = "::,10:,:,:,,";

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RmwError {
    #[error("attachment of {0} bytes is in neither of the two known layouts")]
    BadAttachment(usize),
    #[error("key {0:?} is not <domain>/<name>/<type>/<hash>")]
    BadKey(String),
}

/// Graph entity kinds of liveliness tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EntityKind {
    Node,
    Publisher,
    Subscription,
    ServiceServer,
    ServiceClient,
}

impl EntityKind {
    pub fn code(self) -> &'static str {
        match self {
            Self::Node => "NN",
            Self::Publisher => "MP",
            Self::Subscription => "MS",
            Self::ServiceServer => "SS",
            Self::ServiceClient => "SC",
        }
    }
}

/// A ROS name (namespace, topic, node): `/`-separated tokens of ASCII
/// letters, digits and `_`, none starting with a digit.
pub fn is_ros_name(s: &str) -> bool {
    !s.is_empty()
        && s.split('/').filter(|p| !p.is_empty()).all(|p| {
            p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                && !p.starts_with(|c: char| c.is_ascii_digit())
        })
}

/// `/` -> `%`, as rmw_zenoh mangles names inside a token chunk.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// A ROS namespace (`robot1`, `/robot1`, `/` or empty) as `/robot1` or `/`.
pub fn normalize_namespace(ns: &str) -> String {
    let t = ns.trim_matches('/');
    if t.is_empty() {
        "/".into()
    } else {
        format!("/{t}")
    }
}

/// The fully qualified name of `name` in namespace `ns` (`name` absolute
/// when it starts with `/`).
pub fn qualify(ns: &str, name: &str) -> String {
    if name.starts_with('/') {
        return name.to_string();
    }
    let ns = normalize_namespace(ns);
    if ns == "/" {
        format!("/{name}")
    } else {
        format!("{ns}/{name}")
    }
}

/// The key expression of a topic or service: `hash` is `RIHS01_…`,
/// [`super::typehash::HASH_NOT_SUPPORTED`] (Humble) or `*` (any).
pub fn data_key(domain: u32, fq_name: &str, dds_type: &str, hash: &str) -> String {
    format!(
        "{domain}/{}/{dds_type}/{hash}",
        fq_name.trim_start_matches('/').trim_end_matches('/')
    )
}

/// The parts of a data key: (domain, fully qualified name, dds type, hash).
pub fn parse_data_key(key: &str) -> Result<(u32, String, &str, &str), RmwError> {
    let bad = || RmwError::BadKey(key.chars().take(160).collect());
    let (domain, rest) = key.split_once('/').ok_or_else(bad)?;
    let domain: u32 = domain.parse().map_err(|_| bad())?;
    let (rest, hash) = rest.rsplit_once('/').ok_or_else(bad)?;
    let (name, ty) = rest.rsplit_once('/').ok_or_else(bad)?;
    if name.is_empty() || ty.is_empty() || hash.is_empty() {
        return Err(bad());
    }
    Ok((domain, format!("/{name}"), ty, hash))
}

/// Who declares a token: the session's Zenoh id and the node's place.
#[derive(Debug, Clone)]
pub struct NodeIdentity {
    pub domain: u32,
    /// `zenoh::Session::zid()` as text (lowercase hex).
    pub zid: String,
    /// Node id within the session (rmw_zenoh counts entities from 0).
    pub node_id: u64,
    /// Namespace, `/` or `/robot1`.
    pub namespace: String,
    pub name: String,
}

impl NodeIdentity {
    fn prefix(&self, entity_id: u64, kind: EntityKind) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{entity_id}/{}/%/{}/{}",
            self.domain,
            self.zid,
            self.node_id,
            kind.code(),
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The node's own token (its entity id is its node id).
    pub fn node_token(&self) -> String {
        self.prefix(self.node_id, EntityKind::Node)
    }

    /// The token of a publisher, subscription, service server or client.
    pub fn entity_token(
        &self,
        entity_id: u64,
        kind: EntityKind,
        fq_name: &str,
        dds_type: &str,
        hash: &str,
        qos: &str,
    ) -> String {
        format!(
            "{}/{}/{}/{}/{qos}",
            self.prefix(entity_id, kind),
            mangle(fq_name),
            mangle(dds_type),
            mangle(hash)
        )
    }
}

/// A 16-byte GID for an entity, derived from its liveliness token (rmw_zenoh
/// also derives it from the token, with another hash; a GID is opaque).
pub fn gid_of(token: &str) -> [u8; 16] {
    let d = Sha256::digest(token.as_bytes());
    let mut g = [0u8; 16];
    g.copy_from_slice(&d[..16]);
    g
}

/// The metadata rmw_zenoh attaches to each publication, request and reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// Per publisher (or client) from 1; a reply echoes its request's.
    pub sequence_number: i64,
    /// Nanoseconds since the Unix epoch, the sender's clock.
    pub source_timestamp: i64,
    /// Publisher (or client) GID; a reply echoes the client's.
    pub source_gid: [u8; 16],
}

/// The two attachment layouts rmw_zenoh releases have sent, both written
/// with Zenoh's `ext` serializer (integers little endian, strings and byte
/// sequences behind a LEB128 length).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AttachmentLayout {
    /// 33 bytes: `i64 sequence_number, i64 source_timestamp, 0x10, gid[16]`.
    /// rmw_zenoh 0.2.4 on (Jazzy), 0.6.0 on (Kilted), Rolling (Humble's
    /// binaries: not checked).
    #[default]
    Compact,
    /// 77 bytes: each field behind its name as a string:
    /// `"sequence_number", i64, "source_timestamp", i64, "source_gid", 0x10, gid[16]`.
    /// rmw_zenoh 0.2.0 to 0.2.3 (Jazzy) and the Kilted/Rolling releases
    /// before 0.6.0 (Zenoh 1.x, before the wire-breaking change of PRs
    /// #601/#605).
    Labelled,
}

const LABELS: [&str; 3] = ["sequence_number", "source_timestamp", "source_gid"];

fn put_str(out: &mut Vec<u8>, s: &str) {
    // Labels are shorter than 128 bytes: their LEB128 length is one byte.
    out.push(s.len() as u8);
    out.extend_from_slice(s.as_bytes());
}

impl Attachment {
    pub fn encode(&self, layout: AttachmentLayout) -> Vec<u8> {
        let mut out = Vec::with_capacity(80);
        let labelled = layout == AttachmentLayout::Labelled;
        if labelled {
            put_str(&mut out, LABELS[0]);
        }
        out.extend_from_slice(&self.sequence_number.to_le_bytes());
        if labelled {
            put_str(&mut out, LABELS[1]);
        }
        out.extend_from_slice(&self.source_timestamp.to_le_bytes());
        if labelled {
            put_str(&mut out, LABELS[2]);
        }
        out.push(16);
        out.extend_from_slice(&self.source_gid);
        out
    }

    /// Decodes either layout and says which one it was.
    pub fn decode(bytes: &[u8]) -> Result<(Self, AttachmentLayout), RmwError> {
        let bad = || RmwError::BadAttachment(bytes.len());
        let mut r = Reader { b: bytes, at: 0 };
        let labelled = bytes.first() == Some(&(LABELS[0].len() as u8))
            && bytes.get(1..1 + LABELS[0].len()) == Some(LABELS[0].as_bytes());
        let field = |r: &mut Reader, i: usize| -> Result<(), RmwError> {
            if labelled && r.bytes_block().ok_or_else(bad)? != LABELS[i].as_bytes() {
                return Err(bad());
            }
            Ok(())
        };
        field(&mut r, 0)?;
        let sequence_number = r.i64().ok_or_else(bad)?;
        field(&mut r, 1)?;
        let source_timestamp = r.i64().ok_or_else(bad)?;
        field(&mut r, 2)?;
        let gid = r.bytes_block().ok_or_else(bad)?;
        let source_gid: [u8; 16] = gid.try_into().map_err(|_| bad())?;
        let layout = if labelled {
            AttachmentLayout::Labelled
        } else {
            AttachmentLayout::Compact
        };
        Ok((
            Self {
                sequence_number,
                source_timestamp,
                source_gid,
            },
            layout,
        ))
    }
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.at..self.at.checked_add(n)?)?;
        self.at += n;
        Some(s)
    }

    fn i64(&mut self) -> Option<i64> {
        Some(i64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }

    /// LEB128 length, then that many bytes.
    fn bytes_block(&mut self) -> Option<&'a [u8]> {
        let mut len: usize = 0;
        for shift in (0..35).step_by(7) {
            let b = *self.take(1)?.first()?;
            len |= ((b & 0x7f) as usize) << shift;
            if b & 0x80 == 0 {
                return self.take(len);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Attachment {
        Attachment {
            sequence_number: 42,
            source_timestamp: 1_793_854_588_123_456_789,
            source_gid: std::array::from_fn(|i| (i * 7) as u8),
        }
    }

    #[test]
    fn compact_layout_is_33_bytes_in_order() {
        let b = sample().encode(AttachmentLayout::Compact);
        let hex = hex::encode(&b);
        assert_eq!(
            hex,
            "2a0000000000000015a5cd5f3e0de5181000070e151c232a31383f464d545b6269"
        );
        assert_eq!(
            Attachment::decode(&b).unwrap(),
            (sample(), AttachmentLayout::Compact)
        );
    }

    #[test]
    fn labelled_layout_names_each_field() {
        let b = sample().encode(AttachmentLayout::Labelled);
        assert_eq!(b.len(), 1 + 15 + 8 + 1 + 16 + 8 + 1 + 10 + 1 + 16);
        assert_eq!(&b[..16], b"\x0fsequence_number");
        assert_eq!(&b[16..24], &42i64.to_le_bytes());
        assert_eq!(&b[24..41], b"\x10source_timestamp");
        assert_eq!(&b[49..60], b"\x0asource_gid");
        assert_eq!(b[60], 16);
        assert_eq!(
            Attachment::decode(&b).unwrap(),
            (sample(), AttachmentLayout::Labelled)
        );
    }

    #[test]
    fn broken_attachments_are_errors() {
        let b = sample().encode(AttachmentLayout::Compact);
        for cut in [0, 5, 16, 17, 32] {
            assert_eq!(
                Attachment::decode(&b[..cut]),
                Err(RmwError::BadAttachment(cut))
            );
        }
        let mut wrong_len = b.clone();
        wrong_len[16] = 8;
        assert!(Attachment::decode(&wrong_len).is_err());
        let mut l = sample().encode(AttachmentLayout::Labelled);
        l[30] = b'X'; // inside "source_timestamp"
        assert!(Attachment::decode(&l).is_err());
        // A huge LEB128 length does not overflow.
        let mut huge = b[..16].to_vec();
        huge.extend_from_slice(&[0xff, 0xff, 0xff, 0xff, 0x7f]);
        assert!(Attachment::decode(&huge).is_err());
    }

    #[test]
    fn keys_and_tokens_follow_rmw_zenoh() {
        assert_eq!(
            data_key(
                0,
                &qualify("robot1", "chatter"),
                "std_msgs::msg::dds_::String_",
                "RIHS01_x"
            ),
            "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_x"
        );
        assert_eq!(qualify("/", "scan"), "/scan");
        assert_eq!(qualify("", "/abs/topic"), "/abs/topic");
        assert_eq!(
            parse_data_key("3/robot1/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_ab").unwrap(),
            (
                3,
                "/robot1/camera/image_raw/compressed".to_string(),
                "sensor_msgs::msg::dds_::CompressedImage_",
                "RIHS01_ab"
            )
        );
        assert!(parse_data_key("x/a/b/c").is_err());
        assert!(parse_data_key("0/a").is_err());
        let n = NodeIdentity {
            domain: 0,
            zid: "8b20917502ee955ac4476e0266340d5c".into(),
            node_id: 0,
            namespace: "/".into(),
            name: "talker".into(),
        };
        assert_eq!(
            n.node_token(),
            "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/0/NN/%/%/talker"
        );
        // The example token of rmw_zenoh's design.md (depth 7).
        assert_eq!(
            n.entity_token(
                10,
                EntityKind::Publisher,
                "/chatter",
                "std_msgs::msg::dds_::String_",
                "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
                "::,7:,:,:,,"
            ),
            "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
        );
        assert_ne!(gid_of("a"), gid_of("b"));
    }
}
