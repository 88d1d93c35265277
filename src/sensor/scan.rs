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
