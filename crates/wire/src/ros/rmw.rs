//! rmw_zenoh's wire conventions, without Zenoh itself: key expressions of
//! topics and services, the attachment every publication, service request
//! and service reply carries, and the liveliness tokens of the ROS graph.
//! The transport (`serve::ros2`, `client::ros2`) declares them on a session.
//!
//! Checked against the rmw_zenoh_cpp release trees (the ROS build farm's
//! release repository, tags `release/<distro>/rmw_zenoh_cpp/<version>`:
//! Humble 0.1.x, Jazzy 0.2.0–0.2.10, Kilted 0.6.x, Rolling 0.3–0.12,
//! Lyrical 0.10.5): `liveliness_utils.cpp`, `attachment_helpers.cpp`,
//! `rmw_publisher_data.cpp`, `buffer_endpoint_helpers.hpp`; docs/ROS2.md
//! says which release does what.
//!
//! - Topic / service key: `<domain>/<fully qualified name without the leading
//!   slash>/<dds type>/<type hash>`, e.g.
//!   `0/robot1/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1…`.
//!   Rolling 0.12 / Lyrical 0.10.5 add per-subscriber channels under a
//!   topic key for types with an unbounded `uint8[]` ([`Channel`]).
//! - Liveliness token: `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/
//!   <enclave>/<namespace>/<node>[/<topic>/<dds type>/<hash>/<qos>[/<backends>]]`,
//!   every `/` inside a name replaced by `%` (an empty namespace or enclave is `%`).
//! - GID of an entity: XXH3-128 (seed 0) of its whole token ([`gid_of`]).
//! - Attachment: two layouts, see [`AttachmentLayout`].

/// Liveliness admin space of rmw_zenoh's graph.
pub const ADMIN_SPACE: &str = "@ros2_lv";

/// The QoS chunk of rclcpp's default publisher/subscription QoS: reliable,
/// **volatile**, keep last 10, default deadline, lifespan and liveliness.
///
/// rmw_zenoh writes only the policies that differ from its own defaults and
/// leaves the others empty (`<reliability>:<durability>:<history>,<depth>:
/// <deadline>:<lifespan>:<liveliness>`; reliable = 1, transient local = 1,
/// volatile = 2). Its default durability was TRANSIENT_LOCAL in Humble
/// 0.1.0–0.1.1, Jazzy 0.2.0–0.2.2 and Rolling 0.3–0.4 and is VOLATILE since,
/// so an empty durability (`::,10:,:,:,,`) reads differently by release;
/// volatile written out reads the same everywhere.
pub const QOS_RELIABLE_VOLATILE_DEPTH_10: &str = ":2:,10:,:,:,,";

/// The 14th token chunk of a CPU-only buffer-aware subscription (Rolling
/// 0.12, Lyrical 0.10.5): a buffer-aware publisher sends such a subscriber
/// its messages on [`Channel::BufCpu`].
pub const BACKENDS_CPU: &str = "backends:cpu:";

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RmwError {
    #[error("attachment of {0} bytes is in neither of the two known layouts")]
    BadAttachment(usize),
    #[error("key {0:?} is not <domain>/<name>/<type>/<hash>")]
    BadKey(String),
    #[error("liveliness token {0:?} is not an entity token of the ROS graph")]
    BadToken(String),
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
    /// The kind from its token code (`NN`, `MP`, ...).
    pub fn from_code(code: &str) -> Option<Self> {
        [
            Self::Node,
            Self::Publisher,
            Self::Subscription,
            Self::ServiceServer,
            Self::ServiceClient,
        ]
        .into_iter()
        .find(|k| k.code() == code)
    }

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

/// Where on a topic's key a publication travels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Channel {
    /// The topic key itself (every release; and Rolling 0.12 publishers of
    /// non-buffer types, or transient local ones).
    Base,
    /// `<key>/_buf_cpu`: a Rolling 0.12 / Lyrical 0.10.5 buffer-aware
    /// publisher (a type with an unbounded `uint8[]`, such as
    /// CompressedImage, not transient local) sends here for every
    /// subscriber whose token says [`BACKENDS_CPU`]. Plain CDR, the usual
    /// attachment.
    BufCpu,
    /// `<key>/_buf/<subscriber gid hex>`: the same publisher's channel for
    /// one subscriber that said other backends, or none at all (an older
    /// subscriber, which never subscribes there). CPU buffers are plain CDR.
    Buf(String),
}

/// Suffix of [`Channel::BufCpu`].
pub const BUF_CPU: &str = "_buf_cpu";
/// Chunk before the GID of [`Channel::Buf`].
pub const BUF: &str = "_buf";

impl Channel {
    /// The channel's key under the topic key `base`.
    pub fn key(&self, base: &str) -> String {
        match self {
            Self::Base => base.to_string(),
            Self::BufCpu => format!("{base}/{BUF_CPU}"),
            Self::Buf(gid_hex) => format!("{base}/{BUF}/{gid_hex}"),
        }
    }
}

/// A data key's parts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DataKey<'a> {
    pub domain: u32,
    /// Fully qualified name, with the leading `/`.
    pub name: String,
    pub dds_type: &'a str,
    pub hash: &'a str,
    pub channel: Channel,
}

/// Splits a data key (with or without a buffer channel suffix).
pub fn parse_data_key<'a>(key: &'a str) -> Result<DataKey<'a>, RmwError> {
    let bad = || RmwError::BadKey(key.chars().take(160).collect());
    // `<key>/_buf_cpu`, `<key>/_buf/<32 hex>` or the topic key itself.
    let under = |k: &'a str, chunk: &str| k.strip_suffix(chunk)?.strip_suffix('/');
    let buf_gid = || {
        let (k, gid) = key.rsplit_once('/')?;
        let is_gid = gid.len() == 32 && gid.bytes().all(|b| b.is_ascii_hexdigit());
        Some((under(k, BUF).filter(|_| is_gid)?, gid))
    };
    let (key_part, channel) = if let Some(k) = under(key, BUF_CPU) {
        (k, Channel::BufCpu)
    } else if let Some((k, gid)) = buf_gid() {
        (k, Channel::Buf(gid.to_string()))
    } else {
        (key, Channel::Base)
    };
    let (domain, rest) = key_part.split_once('/').ok_or_else(bad)?;
    let domain: u32 = domain.parse().map_err(|_| bad())?;
    let (rest, hash) = rest.rsplit_once('/').ok_or_else(bad)?;
    let (name, ty) = rest.rsplit_once('/').ok_or_else(bad)?;
    if name.is_empty() || ty.is_empty() || hash.is_empty() {
        return Err(bad());
    }
    Ok(DataKey {
        domain,
        name: format!("/{name}"),
        dds_type: ty,
        hash,
        channel,
    })
}

/// An entity's liveliness token, read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EntityToken {
    pub domain: u32,
    pub zid: String,
    pub kind: EntityKind,
    /// The node's namespace (`/` or `/robot1`).
    pub namespace: String,
    pub node: String,
    /// Fully qualified topic or service name.
    pub fq_name: String,
    pub dds_type: String,
    pub hash: String,
    pub qos: String,
    /// The 14th chunk, when present (e.g. [`BACKENDS_CPU`]).
    pub backends: Option<String>,
}

impl EntityToken {
    /// Parses a publisher, subscription, service or client token (not a
    /// node's: it has no topic).
    pub fn parse(token: &str) -> Result<Self, RmwError> {
        let bad = || RmwError::BadToken(token.chars().take(160).collect());
        let parts: Vec<&str> = token.split('/').collect();
        if !(13..=14).contains(&parts.len()) || parts[0] != ADMIN_SPACE {
            return Err(bad());
        }
        let demangle = |s: &str| s.replace('%', "/");
        Ok(Self {
            domain: parts[1].parse().map_err(|_| bad())?,
            zid: parts[2].to_string(),
            kind: EntityKind::from_code(parts[5]).ok_or_else(bad)?,
            namespace: demangle(parts[7]),
            node: parts[8].to_string(),
            fq_name: demangle(parts[9]),
            dds_type: demangle(parts[10]),
            hash: parts[11].to_string(),
            qos: parts[12].to_string(),
            backends: parts.get(13).map(|b| b.to_string()),
        })
    }

    /// Where a Rolling 0.12 buffer-aware publisher sends this subscriber
    /// its messages (`rmw_publisher_data.cpp`, `on_subscriber_discovered`):
    /// the shared CPU channel when the subscriber said exactly
    /// [`BACKENDS_CPU`], else its own channel, named by the GID of `token`.
    pub fn buffer_channel(&self, token: &str) -> Channel {
        if self.backends.as_deref() == Some(BACKENDS_CPU) {
            Channel::BufCpu
        } else {
            Channel::Buf(gid_hex(&gid_of(token)))
        }
    }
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

/// The 16-byte GID of an entity, as rmw_zenoh derives it
/// (`liveliness_utils.cpp`, every release): XXH3-128 with seed 0 of the
/// entity's whole liveliness token, low 64 bits then high 64 bits, each
/// little endian. `ros2 topic info -v` shows it; attachments carry it.
pub fn gid_of(token: &str) -> [u8; 16] {
    xxhash_rust::xxh3::xxh3_128_with_seed(token.as_bytes(), 0).to_le_bytes()
}

/// A GID as rmw_zenoh writes it into a key: 32 lowercase hex digits, bytes
/// in order.
pub fn gid_hex(gid: &[u8; 16]) -> String {
    hex::encode(gid)
}

/// A ROS 2 distribution rmw_zenoh_cpp is released for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Distro {
    Humble,
    Jazzy,
    Kilted,
    Rolling,
    Lyrical,
}

/// One rmw_zenoh_cpp release (`jazzy/0.2.3`), and what of the wire format
/// and the defaults depends on it, as the release trees show (the build
/// farm's tags `release/<distro>/rmw_zenoh_cpp/<version>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RmwRelease {
    pub distro: Distro,
    /// (major, minor, patch).
    pub version: (u32, u32, u32),
}

impl std::str::FromStr for RmwRelease {
    type Err = String;

    /// `<distro>/<major>.<minor>.<patch>`, e.g. `jazzy/0.2.10`.
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?}: expected <distro>/<version>, e.g. jazzy/0.2.10");
        let (d, v) = s.split_once('/').ok_or_else(bad)?;
        let distro = match d.to_ascii_lowercase().as_str() {
            "humble" => Distro::Humble,
            "jazzy" => Distro::Jazzy,
            "kilted" => Distro::Kilted,
            "rolling" => Distro::Rolling,
            "lyrical" => Distro::Lyrical,
            _ => {
                return Err(format!(
                    "{s:?}: unknown distro {d:?} (humble, jazzy, kilted, rolling, lyrical)"
                ))
            }
        };
        let n: Vec<u32> = v
            .split('.')
            .map(|p| p.parse().map_err(|_| bad()))
            .collect::<Result<_, _>>()?;
        let [a, b, c] = n[..] else {
            return Err(bad());
        };
        Ok(Self {
            distro,
            version: (a, b, c),
        })
    }
}

impl RmwRelease {
    fn at_least(&self, v: (u32, u32, u32)) -> bool {
        self.version >= v
    }

    /// The attachment layout it writes: labelled in Jazzy 0.2.0–0.2.3,
    /// Rolling ≤ 0.5.0 and Humble 0.1.0–0.1.1; compact in every later
    /// release (Humble's from 0.1.2 is a backport), all of Kilted and
    /// Lyrical.
    pub fn attachment_layout(&self) -> AttachmentLayout {
        let compact = match self.distro {
            Distro::Humble => self.at_least((0, 1, 2)),
            Distro::Jazzy => self.at_least((0, 2, 4)),
            Distro::Rolling => self.at_least((0, 6, 0)),
            Distro::Kilted | Distro::Lyrical => true,
        };
        if compact {
            AttachmentLayout::Compact
        } else {
            AttachmentLayout::Labelled
        }
    }

    /// Whether an empty durability in a token's QoS chunk means
    /// TRANSIENT_LOCAL (its default durability): Humble 0.1.0–0.1.1, Jazzy
    /// 0.2.0–0.2.2, Rolling 0.3–0.4. Later: VOLATILE.
    pub fn empty_durability_is_transient_local(&self) -> bool {
        match self.distro {
            Distro::Humble => !self.at_least((0, 1, 2)),
            Distro::Jazzy => !self.at_least((0, 2, 3)),
            Distro::Rolling => !self.at_least((0, 5, 0)),
            Distro::Kilted | Distro::Lyrical => false,
        }
    }

    /// Its `queries_default_timeout`: how long a service client waits for
    /// the reply.
    pub fn query_timeout(&self) -> std::time::Duration {
        let ms = match self.distro {
            Distro::Humble if !self.at_least((0, 1, 2)) => 10_000,
            Distro::Humble if !self.at_least((0, 1, 7)) => 60_000,
            Distro::Jazzy if !self.at_least((0, 2, 3)) => 10_000,
            Distro::Jazzy if !self.at_least((0, 2, 8)) => 60_000,
            Distro::Kilted if !self.at_least((0, 6, 5)) => 60_000,
            Distro::Rolling if !self.at_least((0, 5, 0)) => 10_000,
            Distro::Rolling if !self.at_least((0, 10, 0)) => 60_000,
            _ => 600_000,
        };
        std::time::Duration::from_millis(ms)
    }

    /// Whether it publishes CompressedImage buffer-aware ([`Channel`]):
    /// Rolling 0.12 on, Lyrical 0.10.5 on.
    pub fn buffer_aware_images(&self) -> bool {
        match self.distro {
            Distro::Rolling => self.at_least((0, 12, 0)),
            Distro::Lyrical => self.at_least((0, 10, 5)),
            _ => false,
        }
    }

    /// Whether its keys carry `TypeHashNotSupported` (Humble has no type hashes).
    pub fn without_type_hashes(&self) -> bool {
        self.distro == Distro::Humble
    }

    /// Whether `ZENOH_CONFIG_OVERRIDE` exists (Humble 0.1.2, Jazzy 0.2.3,
    /// Rolling 0.5.0 on; every Kilted and Lyrical): before it, a router's
    /// connect endpoints need a config file (`ZENOH_ROUTER_CONFIG_URI`).
    pub fn has_config_override(&self) -> bool {
        match self.distro {
            Distro::Humble => self.at_least((0, 1, 2)),
            Distro::Jazzy => self.at_least((0, 2, 3)),
            Distro::Rolling => self.at_least((0, 5, 0)),
            Distro::Kilted | Distro::Lyrical => true,
        }
    }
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
    /// Jazzy 0.2.4 on, every Kilted release (0.6.x), Rolling 0.6.0 on,
    /// Lyrical, and Humble 0.1.2 on (backported).
    #[default]
    Compact,
    /// 77 bytes: each field behind its name as a string:
    /// `"sequence_number", i64, "source_timestamp", i64, "source_gid", 0x10, gid[16]`.
    /// Jazzy 0.2.0 to 0.2.3, Rolling up to 0.5.0, Humble 0.1.0 and 0.1.1
    /// (before the wire-breaking change of rmw_zenoh PRs #601/#605). The GID
    /// is 16 bytes in every release, Humble's too.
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
        let k = parse_data_key("3/robot1/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_ab").unwrap();
        assert_eq!(
            (k.domain, k.name.as_str(), k.dds_type, k.hash, k.channel),
            (
                3,
                "/robot1/camera/image_raw/compressed",
                "sensor_msgs::msg::dds_::CompressedImage_",
                "RIHS01_ab",
                Channel::Base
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

    /// XXH3-128 (seed 0) of the reference implementation (python `xxhash`
    /// 3.x, `xxh3_128(data).intdigest()`), over inputs that cover each of
    /// the algorithm's length classes (0-16, 17-128, 129-240, longer).
    #[test]
    fn gids_are_rmw_zenohs_xxh3_of_the_token() {
        let vectors: [(usize, u128); 13] = [
            (0, 0x99aa06d3014798d86001c324468d497f),
            (1, 0x495b62073ef70ca44c5cca45d0f4811f),
            (3, 0x46f66cb93538156515f7093b173d005c),
            (16, 0xda917c385cc874c00d463cb04ceffbaf),
            (17, 0xd443578f2c4e2fb495c34448580e19c8),
            (100, 0xaacc1d3c47a4615020d4a7247ef15e39),
            (128, 0x22c34350373a38ae5b77925b2c683a12),
            (129, 0xc4a7d8f7893f2090d6d9e73553568be1),
            (200, 0x7d5b21c921158e644ec0706f02ef2a5b),
            (240, 0xe29d70b8920fd24bc6ed4333f79384f8),
            (241, 0xf91b3cb8ed0fa91a07525dbc14902c7f),
            (500, 0x8f54717132f6993e821bfabe31bf88ff),
            (1000, 0xe719034ed2c87a3684b0c79e3e1ac40e),
        ];
        let mut bad = Vec::new();
        for (n, want) in vectors {
            let data: Vec<u8> = (0..n).map(|i| ((i * 31 + 7) % 251) as u8).collect();
            if xxhash_rust::xxh3::xxh3_128_with_seed(&data, 0) != want {
                bad.push(n);
            }
        }
        assert!(bad.is_empty(), "wrong for {bad:?} bytes");
        // rmw_zenoh stores low64 then high64, little endian: the byte
        // reverse of the digest's hex. The design.md example publisher:
        let t = "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,";
        assert_eq!(gid_hex(&gid_of(t)), "eb85fa883b7846dc448a4501890ad062");
        // A 247-byte subscription token with the backends chunk (the
        // chunk is part of what is hashed).
        let t = "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/3/MS/%/%robot1/fusionloc/%robot1%camera%image_raw%compressed/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a/:2:,10:,:,:,,/backends:cpu:";
        assert_eq!(t.len(), 247);
        assert_eq!(gid_hex(&gid_of(t)), "38b5e2c222f044f824092dc7d85b9f35");
    }

    #[test]
    fn the_qos_chunk_says_volatile_explicitly() {
        // reliability empty (reliable is the default everywhere), durability
        // 2 = VOLATILE, keep last 10, the rest default.
        let parts: Vec<&str> = QOS_RELIABLE_VOLATILE_DEPTH_10.split(':').collect();
        assert_eq!(parts.len(), 6);
        assert_eq!((parts[0], parts[1], parts[2]), ("", "2", ",10"));
        assert_eq!(&parts[3..], [",", ",", ",,"]);
    }

    #[test]
    fn buffer_channel_keys_parse_back_to_their_topic() {
        let base = "0/robot1/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_1564";
        let gid = "38b5e2c222f044f824092dc7d85b9f35";
        for ch in [Channel::Base, Channel::BufCpu, Channel::Buf(gid.into())] {
            let key = ch.key(base);
            let k = parse_data_key(&key).unwrap();
            assert_eq!(k.name, "/robot1/camera/image_raw/compressed", "{key}");
            assert_eq!(k.dds_type, "sensor_msgs::msg::dds_::CompressedImage_");
            assert_eq!(k.hash, "RIHS01_1564");
            assert_eq!(k.channel, ch);
        }
        assert_eq!(
            Channel::BufCpu.key(base),
            format!("{base}/_buf_cpu"),
            "rmw_zenoh's make_cpu_group_key"
        );
        // A topic whose own name has a `_buf` part is still a base key.
        let k = parse_data_key("0/a/_buf/b/T_/RIHS01_x").unwrap();
        assert_eq!((k.name.as_str(), k.channel), ("/a/_buf/b", Channel::Base));
        // `_buf/<not a 32-hex gid>` is not a channel either.
        let k = parse_data_key("0/a/T_/RIHS01_x/_buf/zz").unwrap();
        assert_eq!(k.channel, Channel::Base);
        assert!(parse_data_key("0/_buf_cpu").is_err());
    }

    #[test]
    fn entity_tokens_parse_and_choose_the_buffer_channel() {
        let n = NodeIdentity {
            domain: 0,
            zid: "8b20917502ee955ac4476e0266340d5c".into(),
            node_id: 0,
            namespace: "/robot1".into(),
            name: "fusionloc".into(),
        };
        let base = n.entity_token(
            3,
            EntityKind::Subscription,
            "/robot1/camera/image_raw/compressed",
            "sensor_msgs::msg::dds_::CompressedImage_",
            "RIHS01_1564",
            QOS_RELIABLE_VOLATILE_DEPTH_10,
        );
        let cpu = format!("{base}/{BACKENDS_CPU}");
        let t = EntityToken::parse(&cpu).unwrap();
        assert_eq!(t.kind, EntityKind::Subscription);
        assert_eq!(t.namespace, "/robot1");
        assert_eq!(t.node, "fusionloc");
        assert_eq!(t.fq_name, "/robot1/camera/image_raw/compressed");
        assert_eq!(t.dds_type, "sensor_msgs::msg::dds_::CompressedImage_");
        assert_eq!(t.qos, QOS_RELIABLE_VOLATILE_DEPTH_10);
        assert_eq!(t.backends.as_deref(), Some(BACKENDS_CPU));
        assert_eq!(t.buffer_channel(&cpu), Channel::BufCpu);
        // No backends chunk (an older subscriber) or other backends: its own channel.
        let old = EntityToken::parse(&base).unwrap();
        assert_eq!(old.backends, None);
        assert_eq!(
            old.buffer_channel(&base),
            Channel::Buf(gid_hex(&gid_of(&base)))
        );
        let cuda = format!("{base}/backends:cpu:;cuda:x");
        assert!(matches!(
            EntityToken::parse(&cuda).unwrap().buffer_channel(&cuda),
            Channel::Buf(_)
        ));
        assert!(EntityToken::parse(&n.node_token()).is_err());
        assert!(EntityToken::parse("@ros2_lv/0/z/0/1/XX/%/%/n/%t/T/H/Q").is_err());
    }

    #[test]
    fn what_each_release_does() {
        let r = |s: &str| s.parse::<RmwRelease>().unwrap();
        use AttachmentLayout::{Compact, Labelled};
        for (rel, layout) in [
            ("humble/0.1.0", Labelled),
            ("humble/0.1.1", Labelled),
            ("humble/0.1.2", Compact),
            ("jazzy/0.2.0", Labelled),
            ("jazzy/0.2.3", Labelled),
            ("jazzy/0.2.4", Compact),
            ("jazzy/0.2.10", Compact),
            ("kilted/0.6.0", Compact),
            ("rolling/0.3.0", Labelled),
            ("rolling/0.5.0", Labelled),
            ("rolling/0.6.0", Compact),
            ("rolling/0.12.0", Compact),
            ("lyrical/0.10.5", Compact),
        ] {
            assert_eq!(r(rel).attachment_layout(), layout, "{rel}");
        }
        for (rel, tl) in [
            ("humble/0.1.1", true),
            ("humble/0.1.2", false),
            ("jazzy/0.2.2", true),
            ("jazzy/0.2.3", false),
            ("rolling/0.4.0", true),
            ("rolling/0.5.0", false),
            ("kilted/0.6.0", false),
        ] {
            assert_eq!(r(rel).empty_durability_is_transient_local(), tl, "{rel}");
        }
        let secs = |rel: &str| r(rel).query_timeout().as_secs();
        assert_eq!(secs("humble/0.1.0"), 10);
        assert_eq!(secs("jazzy/0.2.0"), 10);
        assert_eq!(secs("jazzy/0.2.3"), 60);
        assert_eq!(secs("jazzy/0.2.4"), 60);
        assert_eq!(secs("jazzy/0.2.10"), 600);
        assert_eq!(secs("kilted/0.6.0"), 60);
        assert_eq!(secs("rolling/0.5.0"), 60);
        assert_eq!(secs("rolling/0.6.0"), 60);
        assert_eq!(secs("rolling/0.12.0"), 600);
        assert_eq!(secs("rolling/0.3.0"), 10);
        assert!(r("rolling/0.12.0").buffer_aware_images());
        assert!(r("lyrical/0.10.5").buffer_aware_images());
        assert!(!r("rolling/0.11.0").buffer_aware_images());
        assert!(!r("jazzy/0.2.10").buffer_aware_images());
        assert!(r("humble/0.1.9").without_type_hashes());
        assert!(!r("jazzy/0.2.2").has_config_override());
        assert!(r("jazzy/0.2.3").has_config_override());
        for bad in ["jazzy", "iron/0.1.0", "jazzy/0.2", "jazzy/x.y.z"] {
            assert!(bad.parse::<RmwRelease>().is_err(), "{bad}");
        }
    }
}
