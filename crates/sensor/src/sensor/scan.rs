use serde::{Deserialize, Serialize};

/// Most beams a scan may carry. A 0.313 degree 360 degree LiDAR gives about
/// 1,150; anything far larger is a malformed or hostile message.
pub const MAX_BEAMS: usize = 8192;

/// A 2D LiDAR scan in the layout of ROS `sensor_msgs/LaserScan`.
///
/// Beam `i` points at `angle_min + i * angle_increment` radians in the robot
/// frame (0 = forward, counter-clockwise positive); `ranges[i]` is metres.
/// Returns outside `[range_min, range_max]` or not finite mean "no return".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    pub angle_min: f32,
    pub angle_increment: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ScanError {
    #[error("scan has no beams")]
    Empty,
    #[error("scan has {0} beams, more than the {MAX_BEAMS} allowed")]
    TooManyBeams(usize),
    #[error("scan parameter {name} is {value}, which is not valid")]
    BadParameter { name: &'static str, value: f32 },
    #[error("scan has no valid returns (all {0} beams are NaN, inf or out of range)")]
    NoValidReturns(usize),
}

impl LaserScan {
    /// Checks the header fields and the beam count; does not require any valid return.
    pub fn validate(&self) -> Result<(), ScanError> {
        if self.ranges.is_empty() {
            return Err(ScanError::Empty);
        }
        if self.ranges.len() > MAX_BEAMS {
            return Err(ScanError::TooManyBeams(self.ranges.len()));
        }
        let bad = |name, value: f32| ScanError::BadParameter { name, value };
        if !self.angle_min.is_finite() {
            return Err(bad("angle_min", self.angle_min));
        }
        if !self.angle_increment.is_finite() || self.angle_increment == 0.0 {
            return Err(bad("angle_increment", self.angle_increment));
        }
        if !self.range_min.is_finite() || self.range_min < 0.0 {
            return Err(bad("range_min", self.range_min));
        }
        if !self.range_max.is_finite() || self.range_max <= self.range_min {
            return Err(bad("range_max", self.range_max));
        }
        Ok(())
    }

    /// Angle of beam `i`, radians in the robot frame.
    pub fn angle(&self, i: usize) -> f32 {
        self.angle_min + i as f32 * self.angle_increment
    }

    /// Whether a range reading is a real return.
    pub fn is_valid_range(&self, r: f32) -> bool {
        r.is_finite() && r >= self.range_min && r <= self.range_max
    }

    /// Valid returns as 2D points `(x, y)` in the robot frame, metres, in beam order.
    pub fn points(&self) -> Vec<[f32; 2]> {
        self.ranges
            .iter()
            .enumerate()
            .filter(|(_, &r)| self.is_valid_range(r))
            .map(|(i, &r)| {
                let (s, c) = self.angle(i).sin_cos();
                [r * c, r * s]
            })
            .collect()
    }

    /// Number of valid returns.
    pub fn valid_count(&self) -> usize {
        self.ranges
            .iter()
            .filter(|&&r| self.is_valid_range(r))
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(ranges: Vec<f32>) -> LaserScan {
        LaserScan {
            angle_min: 0.0,
            angle_increment: std::f32::consts::FRAC_PI_2,
            range_min: 0.1,
            range_max: 12.0,
            ranges,
        }
    }

    #[test]
    fn points_drop_invalid_returns() {
        let s = scan(vec![1.0, f32::NAN, 13.0, 2.0]);
        let p = s.points();
        assert_eq!(p.len(), 2);
        assert!((p[0][0] - 1.0).abs() < 1e-6 && p[0][1].abs() < 1e-6);
        // beam 3 at 270 degrees: (0, -2)
        assert!(p[1][0].abs() < 1e-5 && (p[1][1] + 2.0).abs() < 1e-5);
    }

    #[test]
    fn validation_catches_bad_headers() {
        assert_eq!(scan(vec![]).validate(), Err(ScanError::Empty));
        assert!(scan(vec![1.0; MAX_BEAMS + 1]).validate().is_err());
        let mut s = scan(vec![1.0]);
        s.angle_increment = f32::NAN;
        assert!(s.validate().is_err());
        let mut s = scan(vec![1.0]);
        s.range_max = 0.0;
        assert!(s.validate().is_err());
        assert!(scan(vec![1.0]).validate().is_ok());
    }
}

/// Errors reading a scan file (CSV or the compact binary `.scan` format).
#[derive(Debug, thiserror::Error)]
pub enum ScanFileError {
    #[error("scan file I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("malformed scan file: {0}")]
    Malformed(String),
    #[error(transparent)]
    Invalid(#[from] ScanError),
}

const BINARY_MAGIC: &[u8; 8] = b"FLSCAN01";

impl LaserScan {
    /// CSV form: a header line `angle_min,angle_increment,range_min,range_max`,
    /// a line with those four values, then one range per line (metres; `nan`
    /// or `inf` for no return).
    pub fn to_csv(&self) -> String {
        let mut s = String::with_capacity(16 * self.ranges.len() + 80);
        s.push_str("angle_min,angle_increment,range_min,range_max\n");
        s.push_str(&format!(
            "{},{},{},{}\n",
            self.angle_min, self.angle_increment, self.range_min, self.range_max
        ));
        for r in &self.ranges {
            s.push_str(&format!("{r}\n"));
        }
        s
    }

    /// Parses the CSV form written by [`LaserScan::to_csv`] and validates it.
    pub fn from_csv(text: &str) -> Result<Self, ScanFileError> {
        let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
        let header = lines
            .next()
            .ok_or_else(|| ScanFileError::Malformed("empty file".into()))?;
        if !header.starts_with("angle_min") {
            return Err(ScanFileError::Malformed(format!(
                "expected header 'angle_min,angle_increment,range_min,range_max', found '{header}'"
            )));
        }
        let values = lines
            .next()
            .ok_or_else(|| ScanFileError::Malformed("missing header values".into()))?;
        let v: Vec<f32> = values
            .split(',')
            .map(|x| x.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|e| ScanFileError::Malformed(format!("header values '{values}': {e}")))?;
        if v.len() != 4 {
            return Err(ScanFileError::Malformed(format!(
                "expected 4 header values, found {}",
                v.len()
            )));
        }
        let mut ranges = Vec::new();
        for (i, l) in lines.enumerate() {
            if ranges.len() >= MAX_BEAMS {
                return Err(ScanError::TooManyBeams(MAX_BEAMS + 1).into());
            }
            let r = l
                .parse::<f32>()
                .map_err(|e| ScanFileError::Malformed(format!("range {i} '{l}': {e}")))?;
            ranges.push(r);
        }
        let scan = LaserScan {
            angle_min: v[0],
            angle_increment: v[1],
            range_min: v[2],
            range_max: v[3],
            ranges,
        };
        scan.validate()?;
        Ok(scan)
    }

    /// Compact binary form: `FLSCAN01`, u32 beam count, four f32 header
    /// values, then the ranges as f32; all little-endian.
    pub fn to_binary(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(28 + 4 * self.ranges.len());
        out.extend_from_slice(BINARY_MAGIC);
        out.extend_from_slice(&(self.ranges.len() as u32).to_le_bytes());
        for v in [
            self.angle_min,
            self.angle_increment,
            self.range_min,
            self.range_max,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for r in &self.ranges {
            out.extend_from_slice(&r.to_le_bytes());
        }
        out
    }

    /// Parses [`LaserScan::to_binary`] output and validates it; a truncated
    /// or foreign file is an error.
    pub fn from_binary(bytes: &[u8]) -> Result<Self, ScanFileError> {
        if bytes.len() < 28 || &bytes[..8] != BINARY_MAGIC {
            return Err(ScanFileError::Malformed(
                "not a FLSCAN01 binary scan".into(),
            ));
        }
        let u32_at =
            |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
        let f32_at = |o: usize| f32::from_bits(u32_at(o));
        let n = u32_at(8) as usize;
        if n > MAX_BEAMS {
            return Err(ScanError::TooManyBeams(n).into());
        }
        let expected = 28 + 4 * n;
        if bytes.len() != expected {
            return Err(ScanFileError::Malformed(format!(
                "binary scan declares {n} beams ({expected} bytes) but has {} bytes",
                bytes.len()
            )));
        }
        let scan = LaserScan {
            angle_min: f32_at(12),
            angle_increment: f32_at(16),
            range_min: f32_at(20),
            range_max: f32_at(24),
            ranges: (0..n).map(|i| f32_at(28 + 4 * i)).collect(),
        };
        scan.validate()?;
        Ok(scan)
    }

    /// Reads a scan file: binary when it starts with the binary magic, CSV otherwise.
    pub fn read_file(path: &std::path::Path) -> Result<Self, ScanFileError> {
        let bytes = std::fs::read(path)?;
        if bytes.starts_with(BINARY_MAGIC) {
            Self::from_binary(&bytes)
        } else {
            let text = std::str::from_utf8(&bytes)
                .map_err(|_| ScanFileError::Malformed("neither binary nor UTF-8 CSV".into()))?;
            Self::from_csv(text)
        }
    }
}

#[cfg(test)]
mod file_tests {
    use super::*;

    fn sample() -> LaserScan {
        LaserScan {
            angle_min: -std::f32::consts::PI,
            angle_increment: 0.313f32.to_radians(),
            range_min: 0.15,
            range_max: 12.0,
            ranges: vec![1.5, f32::NAN, f32::INFINITY, 11.9, 0.2],
        }
    }

    fn same(a: &LaserScan, b: &LaserScan) -> bool {
        a.angle_min == b.angle_min
            && a.angle_increment == b.angle_increment
            && a.ranges.len() == b.ranges.len()
            && a.ranges
                .iter()
                .zip(&b.ranges)
                .all(|(x, y)| x == y || (x.is_nan() && y.is_nan()))
    }

    #[test]
    fn csv_and_binary_round_trip() {
        let s = sample();
        assert!(same(&s, &LaserScan::from_csv(&s.to_csv()).unwrap()));
        assert!(same(&s, &LaserScan::from_binary(&s.to_binary()).unwrap()));
    }

    #[test]
    fn truncated_and_foreign_files_are_errors() {
        let b = sample().to_binary();
        assert!(LaserScan::from_binary(&b[..b.len() - 2]).is_err());
        assert!(LaserScan::from_binary(b"FLSCAN01").is_err());
        assert!(LaserScan::from_binary(&[0u8; 64]).is_err());
        assert!(LaserScan::from_csv("").is_err());
        assert!(
            LaserScan::from_csv("angle_min,angle_increment,range_min,range_max\n1,2\n").is_err()
        );
        assert!(LaserScan::from_csv("angle_min,a,b,c\n0,0.1,0.1,12\nabc\n").is_err());
    }
}
