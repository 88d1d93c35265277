//! The wire format (`proto/fusionloc.proto`, package `fusionloc.v1`), generated
//! by prost at build time, plus conversions to and from the crate's sensor types.

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/fusionloc.v1.rs"));
}

pub use v1::*;

use crate::sensor;

/// Why a wire scan cannot become a [`sensor::LaserScan`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireScanError {
    #[error("scan carries no ranges")]
    NoRanges,
    #[error("ranges_mm_u16le has an odd length ({0} bytes)")]
    OddMillimetreBytes(usize),
    #[error("scan has {0} beams, more than the {max} allowed", max = sensor::MAX_BEAMS)]
    TooManyBeams(usize),
}

/// How a client puts ranges on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RangeEncoding {
    /// float32 metres (exact).
    #[default]
    Metres,
    /// uint16 millimetres (2 bytes per beam; 1 mm resolution, at most 65.534 m).
    Millimetres,
}

impl LaserScan {
    /// Encodes a sensor scan. With [`RangeEncoding::Millimetres`], returns that
    /// are not valid (NaN, inf, out of range) or do not fit in 1..=65535 mm are
    /// sent as 0 ("no return").
    pub fn from_sensor(scan: &sensor::LaserScan, encoding: RangeEncoding) -> Self {
        let ranges = match encoding {
            RangeEncoding::Metres => laser_scan::Ranges::RangesM(RangesMetres {
                values: scan.ranges.clone(),
            }),
            RangeEncoding::Millimetres => {
                let mut bytes = Vec::with_capacity(2 * scan.ranges.len());
                for &r in &scan.ranges {
                    let mm = if scan.is_valid_range(r) {
                        let v = (r as f64 * 1000.0).round();
                        if (1.0..=65535.0).contains(&v) {
                            v as u16
                        } else {
                            0
                        }
                    } else {
                        0
                    };
                    bytes.extend_from_slice(&mm.to_le_bytes());
                }
                laser_scan::Ranges::RangesMmU16le(bytes)
            }
        };
        Self {
            angle_min: scan.angle_min,
            angle_increment: scan.angle_increment,
            range_min: scan.range_min,
            range_max: scan.range_max,
            ranges: Some(ranges),
        }
    }

    /// Number of beams, without decoding them.
    pub fn beam_count(&self) -> usize {
        match &self.ranges {
            Some(laser_scan::Ranges::RangesM(m)) => m.values.len(),
            Some(laser_scan::Ranges::RangesMmU16le(b)) => b.len() / 2,
            None => 0,
        }
    }

    /// Decodes into a sensor scan (millimetre 0 becomes NaN: no return). The
    /// beam count is checked before anything is allocated.
    pub fn to_sensor(&self) -> Result<sensor::LaserScan, WireScanError> {
        let n = self.beam_count();
        if n > sensor::MAX_BEAMS {
            return Err(WireScanError::TooManyBeams(n));
        }
        let ranges = match &self.ranges {
            None => return Err(WireScanError::NoRanges),
            Some(laser_scan::Ranges::RangesM(m)) => m.values.clone(),
            Some(laser_scan::Ranges::RangesMmU16le(b)) => {
                if b.len() % 2 != 0 {
                    return Err(WireScanError::OddMillimetreBytes(b.len()));
                }
                b.chunks_exact(2)
                    .map(|c| match u16::from_le_bytes([c[0], c[1]]) {
                        0 => f32::NAN,
                        mm => mm as f32 / 1000.0,
                    })
                    .collect()
            }
        };
        Ok(sensor::LaserScan {
            angle_min: self.angle_min,
            angle_increment: self.angle_increment,
            range_min: self.range_min,
            range_max: self.range_max,
            ranges,
        })
    }
}

impl From<sensor::ImageFormat> for ImageFormat {
    fn from(f: sensor::ImageFormat) -> Self {
        match f {
            sensor::ImageFormat::Jpeg => ImageFormat::Jpeg,
            sensor::ImageFormat::Png => ImageFormat::Png,
        }
    }
}

impl ImageFormat {
    /// The sensor-side format; `None` for `UNSPECIFIED` (the server then sniffs the bytes).
    pub fn to_sensor(self) -> Option<sensor::ImageFormat> {
        match self {
            ImageFormat::Unspecified => None,
            ImageFormat::Jpeg => Some(sensor::ImageFormat::Jpeg),
            ImageFormat::Png => Some(sensor::ImageFormat::Png),
        }
    }
}

impl From<sensor::Pose2> for Pose2 {
    fn from(p: sensor::Pose2) -> Self {
        Self {
            x: p.x,
            y: p.y,
            theta: p.theta,
        }
    }
}

impl From<Pose2> for sensor::Pose2 {
    fn from(p: Pose2) -> Self {
        sensor::Pose2::new(p.x, p.y, p.theta)
    }
}

impl Status {
    /// A stable lower-case name for logs, stats and reports (`ok`, `overloaded`, ...).
    pub fn code_name(self) -> &'static str {
        match self {
            Status::Unspecified => "unspecified",
            Status::Ok => "ok",
            Status::MalformedMessage => "malformed_message",
            Status::UndecodableImage => "undecodable_image",
            Status::InvalidScan => "invalid_scan",
            Status::UnknownSite => "unknown_site",
            Status::NoActiveModel => "no_active_model",
            Status::Overloaded => "overloaded",
            Status::DeadlineExceeded => "deadline_exceeded",
            Status::Internal => "internal",
            Status::ShuttingDown => "shutting_down",
            Status::PayloadTooLarge => "payload_too_large",
            Status::LowConfidence => "low_confidence",
        }
    }
}

/// Reads only the top-level `request_id` (field 1) of an encoded
/// `RelocalizeRequest`, skipping other fields without copying them, so that
/// an error reply for an oversized or malformed message can still name the
/// request. Returns `None` when the bytes are not parseable that far.
pub fn peek_request_id(mut buf: &[u8]) -> Option<u64> {
    use prost::encoding::{decode_key, decode_varint, WireType};
    while !buf.is_empty() {
        let (tag, wire) = decode_key(&mut buf).ok()?;
        match wire {
            WireType::Varint => {
                let v = decode_varint(&mut buf).ok()?;
                if tag == 1 {
                    return Some(v);
                }
            }
            WireType::LengthDelimited => {
                let len = usize::try_from(decode_varint(&mut buf).ok()?).ok()?;
                if len > buf.len() {
                    return None;
                }
                buf = &buf[len..];
            }
            WireType::SixtyFourBit => buf = buf.get(8..)?,
            WireType::ThirtyTwoBit => buf = buf.get(4..)?,
            _ => return None,
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    fn scan() -> sensor::LaserScan {
        sensor::LaserScan {
            angle_min: -1.0,
            angle_increment: 0.01,
            range_min: 0.1,
            range_max: 20.0,
            ranges: vec![1.2345, f32::NAN, 30.0, 0.05, 19.999, 2.0],
        }
    }

    #[test]
    fn millimetre_ranges_round_trip_to_one_mm() {
        let w = LaserScan::from_sensor(&scan(), RangeEncoding::Millimetres);
        match &w.ranges {
            Some(laser_scan::Ranges::RangesMmU16le(b)) => assert_eq!(b.len(), 12),
            other => panic!("unexpected {other:?}"),
        }
        let back = w.to_sensor().unwrap();
        assert!((back.ranges[0] - 1.235).abs() < 1e-6);
        assert!(back.ranges[1].is_nan() && back.ranges[2].is_nan() && back.ranges[3].is_nan());
        assert!((back.ranges[4] - 19.999).abs() < 1e-6);
        assert_eq!(back.valid_count(), 3);
    }

    #[test]
    fn metre_ranges_are_exact_and_limits_checked() {
        let w = LaserScan::from_sensor(&scan(), RangeEncoding::Metres);
        let back = w.to_sensor().unwrap();
        assert_eq!(back.ranges[0], 1.2345);
        let mut big = scan();
        big.ranges = vec![1.0; sensor::MAX_BEAMS + 1];
        let w = LaserScan::from_sensor(&big, RangeEncoding::Millimetres);
        assert!(matches!(w.to_sensor(), Err(WireScanError::TooManyBeams(_))));
        let odd = LaserScan {
            ranges: Some(laser_scan::Ranges::RangesMmU16le(vec![1, 2, 3])),
            ..w.clone()
        };
        assert_eq!(odd.to_sensor(), Err(WireScanError::OddMillimetreBytes(3)));
        let none = LaserScan { ranges: None, ..w };
        assert_eq!(none.to_sensor(), Err(WireScanError::NoRanges));
    }

    #[test]
    fn peek_finds_request_id_after_large_fields() {
        let req = RelocalizeRequest {
            site_id: "s".into(),
            image: Some(Image {
                format: ImageFormat::Png as i32,
                data: vec![7; 1000],
            }),
            request_id: 42,
            ..Default::default()
        };
        let bytes = req.encode_to_vec();
        assert_eq!(peek_request_id(&bytes), Some(42));
        assert_eq!(peek_request_id(b"\xff\xff\xff"), None);
        assert_eq!(peek_request_id(&[]), None);
    }
}
