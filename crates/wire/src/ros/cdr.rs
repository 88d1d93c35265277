//! The CDR wire format of ROS 2 messages (XCDR1, what rmw_fastrtps,
//! rmw_cyclonedds and rmw_zenoh send and rosbag2 stores): a 4-byte
//! encapsulation header (`00 01` little endian or `00 00` big endian, then
//! two option bytes), then the message body with each primitive aligned to
//! its size relative to the body's start. The body codec is `cdr-encoding`.

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Serialize};

/// Encapsulation header of little-endian plain CDR, as ROS 2 writes it.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CdrError {
    #[error("CDR message of {0} bytes is shorter than its 4-byte encapsulation header")]
    TooShort(usize),
    #[error("unsupported CDR representation {0:#06x} (only plain CDR, 0x0000 and 0x0001)")]
    Representation(u16),
    #[error("malformed CDR message: {0}")]
    Decode(String),
    #[error("cannot encode CDR message: {0}")]
    Encode(String),
}

/// Encodes a message as little-endian CDR with its encapsulation header.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, CdrError> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&CDR_LE_HEADER);
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, msg)
        .map_err(|e| CdrError::Encode(e.to_string()))?;
    Ok(out)
}

/// Decodes a CDR message (either byte order). Bytes after the message
/// (alignment padding) are ignored, so a prefix type such as
/// [`super::msg::HeaderOnly`] decodes any stamped message's header.
pub fn decode<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, CdrError> {
    if bytes.len() < 4 {
        return Err(CdrError::TooShort(bytes.len()));
    }
    let rep = u16::from_be_bytes([bytes[0], bytes[1]]);
    let body = &bytes[4..];
    let res = match rep {
        0x0001 => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        0x0000 => cdr_encoding::from_bytes::<T, BigEndian>(body),
        other => return Err(CdrError::Representation(other)),
    };
    res.map(|(v, _)| v)
        .map_err(|e| CdrError::Decode(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::msg::*;

    #[test]
    fn laser_scan_has_the_ros2_byte_layout() {
        let m = LaserScan {
            header: Header::new(1_000_000_002, "ls"),
            angle_min: 1.0,
            ranges: vec![2.0],
            ..Default::default()
        };
        let b = encode(&m).unwrap();
        let mut want = vec![0u8, 1, 0, 0];
        want.extend_from_slice(&1i32.to_le_bytes()); // sec
        want.extend_from_slice(&2u32.to_le_bytes()); // nanosec
        want.extend_from_slice(&3u32.to_le_bytes()); // "ls\0"
        want.extend_from_slice(b"ls\0");
        want.push(0); // pad to 4
        want.extend_from_slice(&1.0f32.to_le_bytes());
        for _ in 0..6 {
            want.extend_from_slice(&0.0f32.to_le_bytes());
        }
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&2.0f32.to_le_bytes());
        want.extend_from_slice(&0u32.to_le_bytes());
        assert_eq!(b, want);
        assert_eq!(decode::<LaserScan>(&b).unwrap(), m);
        let h: HeaderOnly = decode(&b).unwrap();
        assert_eq!(h.header, m.header);
    }

    #[test]
    fn float64_fields_align_to_8_after_a_string() {
        let m = PoseWithCovarianceStamped {
            header: Header::new(0, "map"),
            pose: PoseWithCovariance {
                pose: Pose {
                    position: Point {
                        x: 1.5,
                        y: -2.0,
                        z: 0.0,
                    },
                    orientation: Quaternion::default(),
                },
                covariance: Covariance::diagonal([0.1, 0.2, 0.0, 0.0, 0.0, 0.3]),
            },
        };
        let b = encode(&m).unwrap();
        // header 8 + len 4 + "map\0" 4 = 16, already 8-aligned: x at body offset 16.
        assert_eq!(&b[4 + 16..4 + 24], &1.5f64.to_le_bytes());
        assert_eq!(b.len(), 4 + 16 + 7 * 8 + 36 * 8);
        assert_eq!(decode::<PoseWithCovarianceStamped>(&b).unwrap(), m);
    }

    #[test]
    fn big_endian_and_bad_headers() {
        let mut b = vec![0u8, 0, 0, 0];
        b.extend_from_slice(&7i32.to_be_bytes());
        b.extend_from_slice(&9u32.to_be_bytes());
        assert_eq!(decode::<Time>(&b).unwrap(), Time { sec: 7, nanosec: 9 });
        assert_eq!(decode::<Time>(&b[..2]), Err(CdrError::TooShort(2)));
        b[1] = 7;
        assert_eq!(decode::<Time>(&b), Err(CdrError::Representation(7)));
        let short = encode(&CompressedImage {
            data: vec![1, 2, 3, 4, 5],
            ..Default::default()
        })
        .unwrap();
        assert!(matches!(
            decode::<CompressedImage>(&short[..short.len() - 2]),
            Err(CdrError::Decode(_))
        ));
    }

    #[test]
    fn trigger_request_is_one_byte() {
        assert_eq!(
            encode(&TriggerRequest::default()).unwrap(),
            vec![0, 1, 0, 0, 0]
        );
        let r = TriggerResponse {
            success: true,
            message: "ok".into(),
        };
        assert_eq!(decode::<TriggerResponse>(&encode(&r).unwrap()).unwrap(), r);
    }
}
