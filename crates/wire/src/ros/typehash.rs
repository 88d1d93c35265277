//! ROS 2 type hashes (REP-2011, `RIHS01_<64 hex>`), computed from the `.msg`
//! definitions in [`super::msg`].
//!
//! From Iron on every topic and service carries the hash of its type
//! description; rmw_zenoh puts it in the key expression
//! (`<domain>/<topic>/<dds type>/RIHS01_<hex>`) and in its liveliness tokens,
//! so a publisher and a subscriber with different definitions of a type never
//! match. The hash is the SHA-256 of the "hashable" JSON of the type
//! description (`type_description_interfaces/TypeDescription`, field default
//! values left out): `{"type_description": {...}, "referenced_type_descriptions":
//! [... sorted by type name]}` as Python's `json.dumps` writes it with its
//! default separators (`", "` and `": "`). Humble has no type hashes
//! (rmw_zenoh writes `TypeHashNotSupported`).
//!
//! Checked by the tests against hashes published by ROS 2 installations.

use super::msg;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

/// What rmw_zenoh on Humble puts where the hash goes.
pub const HASH_NOT_SUPPORTED: &str = "TypeHashNotSupported";

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TypeHashError {
    #[error("type {0} has no definition in ros::msg")]
    Unknown(String),
    #[error("cannot parse field {line:?} of {type_name}")]
    Field { type_name: String, line: String },
}

/// One field as `type_description_interfaces/FieldType` describes it.
struct FieldType {
    type_id: u8,
    capacity: u64,
    string_capacity: u64,
    nested_type_name: String,
}

/// `type_description_interfaces/msg/FieldType` ids of the primitive types.
fn primitive_id(t: &str) -> Option<u8> {
    Some(match t {
        "int8" => 2,
        "uint8" | "char" => 3, // .msg `char` is an alias of uint8
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        "wstring" => 18,
        _ => return None,
    })
}

/// Normalises `pkg/Type` to `pkg/msg/Type`; three-part names stay.
fn full_name(t: &str) -> String {
    let parts: Vec<&str> = t.split('/').collect();
    match parts.as_slice() {
        [p, n] => format!("{p}/msg/{n}"),
        _ => t.to_string(),
    }
}

fn parse_field(type_name: &str, line: &str) -> Result<(String, FieldType), TypeHashError> {
    let bad = || TypeHashError::Field {
        type_name: type_name.to_string(),
        line: line.to_string(),
    };
    let mut it = line.split_whitespace();
    let (ty, name) = (it.next().ok_or_else(bad)?, it.next().ok_or_else(bad)?);
    let (base, suffix) = match ty.find('[') {
        Some(i) => (&ty[..i], Some(&ty[i..])),
        None => (ty, None),
    };
    // Array kinds add 48 (fixed), 96 (bounded sequence), 144 (unbounded).
    let (offset, capacity) = match suffix {
        None => (0u8, 0u64),
        Some("[]") => (144, 0),
        Some(s) => {
            let inner = s
                .strip_prefix('[')
                .and_then(|s| s.strip_suffix(']'))
                .ok_or_else(bad)?;
            match inner.strip_prefix("<=") {
                Some(n) => (96, n.parse().map_err(|_| bad())?),
                None => (48, inner.parse().map_err(|_| bad())?),
            }
        }
    };
    let (type_id, string_capacity, nested) = if base.contains('/') {
        (1, 0, full_name(base))
    } else if let Some(n) = base.strip_prefix("string<=") {
        (21, n.parse().map_err(|_| bad())?, String::new())
    } else {
        (primitive_id(base).ok_or_else(bad)?, 0, String::new())
    };
    Ok((
        name.to_string(),
        FieldType {
            type_id: type_id + offset,
            capacity,
            string_capacity,
            nested_type_name: nested,
        },
    ))
}

/// The hashable JSON of one individual type description.
fn description_json(type_name: &str, fields: &[(String, FieldType)]) -> String {
    let fields: Vec<String> = fields
        .iter()
        .map(|(name, t)| {
            format!(
                "{{\"name\": \"{name}\", \"type\": {{\"type_id\": {}, \"capacity\": {}, \"string_capacity\": {}, \"nested_type_name\": \"{}\"}}}}",
                t.type_id, t.capacity, t.string_capacity, t.nested_type_name
            )
        })
        .collect();
    format!(
        "{{\"type_name\": \"{type_name}\", \"fields\": [{}]}}",
        fields.join(", ")
    )
}

/// A type's fields: a message from its definition, a service as its three
/// messages (`request_message`, `response_message`, `event_message`).
fn fields_of(type_name: &str) -> Result<Vec<(String, FieldType)>, TypeHashError> {
    if let Some((_, parts)) = msg::SERVICES.iter().find(|(n, _)| *n == type_name) {
        return Ok(["request_message", "response_message", "event_message"]
            .iter()
            .zip(parts)
            .map(|(f, t)| {
                (
                    f.to_string(),
                    FieldType {
                        type_id: 1,
                        capacity: 0,
                        string_capacity: 0,
                        nested_type_name: t.to_string(),
                    },
                )
            })
            .collect());
    }
    let def = msg::definition(type_name).ok_or_else(|| TypeHashError::Unknown(type_name.into()))?;
    def.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| parse_field(type_name, l))
        .collect()
}

/// The hashable JSON of `type_name` (a message or service of [`msg`]).
pub fn hashable_json(type_name: &str) -> Result<String, TypeHashError> {
    let main = fields_of(type_name)?;
    let mut refs: BTreeMap<String, String> = BTreeMap::new();
    let mut stack: Vec<String> = main
        .iter()
        .map(|(_, t)| t.nested_type_name.clone())
        .filter(|n| !n.is_empty())
        .collect();
    while let Some(t) = stack.pop() {
        if refs.contains_key(&t) {
            continue;
        }
        let f = fields_of(&t)?;
        stack.extend(
            f.iter()
                .map(|(_, t)| t.nested_type_name.clone())
                .filter(|n| !n.is_empty()),
        );
        refs.insert(t.clone(), description_json(&t, &f));
    }
    let refs: Vec<String> = refs.into_values().collect();
    Ok(format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
        description_json(type_name, &main),
        refs.join(", ")
    ))
}

/// `RIHS01_<sha256 hex>` of `type_name` (a message or service of [`msg`]).
pub fn rihs01(type_name: &str) -> Result<String, TypeHashError> {
    let json = hashable_json(type_name)?;
    Ok(format!(
        "RIHS01_{}",
        hex::encode(Sha256::digest(json.as_bytes()))
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hashes as ROS 2 (Jazzy/Kilted/Rolling) installations publish them, in
    /// the `type_hashes` of `share/<pkg>/msg/<Type>.json` and in the key
    /// expressions of running rmw_zenoh nodes.
    const PUBLISHED: &[(&str, &str)] = &[
        (
            "sensor_msgs/msg/LaserScan",
            "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
        ),
        (
            "geometry_msgs/msg/Twist",
            "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
        ),
        (
            "nav_msgs/msg/Odometry",
            "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
        ),
        (
            "tf2_msgs/msg/TFMessage",
            "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
        ),
        // The two types the bridge reads and writes besides LaserScan and
        // Trigger (corroborated by independent tables, one captured from Jazzy).
        (
            "sensor_msgs/msg/CompressedImage",
            "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
        ),
        (
            "geometry_msgs/msg/PoseWithCovarianceStamped",
            "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
        ),
        (
            "std_srvs/srv/Trigger",
            "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f",
        ),
    ];

    #[test]
    fn hashes_equal_the_published_ones() {
        for (t, want) in PUBLISHED {
            assert_eq!(rihs01(t).unwrap(), *want, "{t}");
        }
    }

    #[test]
    fn the_json_has_the_python_layout() {
        let j = hashable_json("builtin_interfaces/msg/Time").unwrap();
        assert_eq!(
            j,
            "{\"type_description\": {\"type_name\": \"builtin_interfaces/msg/Time\", \"fields\": [\
             {\"name\": \"sec\", \"type\": {\"type_id\": 6, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": \"\"}}, \
             {\"name\": \"nanosec\", \"type\": {\"type_id\": 7, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": \"\"}}]}, \
             \"referenced_type_descriptions\": []}"
        );
        assert!(matches!(
            rihs01("foo_msgs/msg/Nope"),
            Err(TypeHashError::Unknown(_))
        ));
    }

    #[test]
    fn every_defined_type_hashes() {
        for (t, _) in msg::DEFINITIONS {
            let h = rihs01(t).unwrap();
            assert_eq!(h.len(), 71, "{t}");
        }
    }
}
