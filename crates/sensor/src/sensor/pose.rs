use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// A planar robot pose in the site's map frame: metres and radians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    /// Yaw in radians, wrapped to (-pi, pi].
    pub theta: f64,
}

impl Pose2 {
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Self {
            x,
            y,
            theta: wrap_angle(theta),
        }
    }

    /// Euclidean distance between the positions of two poses, metres.
    pub fn position_error(&self, other: &Pose2) -> f64 {
        ((self.x - other.x).powi(2) + (self.y - other.y).powi(2)).sqrt()
    }

    /// Absolute heading difference, degrees in [0, 180].
    pub fn orientation_error_deg(&self, other: &Pose2) -> f64 {
        angle_diff(self.theta, other.theta).abs().to_degrees()
    }

    pub fn to_isometry(&self) -> nalgebra::Isometry2<f64> {
        nalgebra::Isometry2::new(nalgebra::Vector2::new(self.x, self.y), self.theta)
    }

    /// Transforms a point given in this pose's local frame into the parent frame.
    pub fn transform_point(&self, px: f64, py: f64) -> (f64, f64) {
        let (s, c) = self.theta.sin_cos();
        (self.x + c * px - s * py, self.y + s * px + c * py)
    }
}

/// Wraps an angle in radians to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    if !a.is_finite() {
        return a;
    }
    let mut r = a.rem_euclid(2.0 * PI);
    if r > PI {
        r -= 2.0 * PI;
    }
    r
}

/// Signed smallest difference `a - b`, radians in (-pi, pi].
pub fn angle_diff(a: f64, b: f64) -> f64 {
    wrap_angle(a - b)
}

/// Yaw from a unit quaternion `(qx, qy, qz, qw)`, by the paper's formula
/// `theta = atan2(2 (qx qy + qw qz), 1 - 2 (qy^2 + qz^2))`.
pub fn yaw_from_quaternion(qx: f64, qy: f64, qz: f64, qw: f64) -> f64 {
    (2.0 * (qx * qy + qw * qz)).atan2(1.0 - 2.0 * (qy * qy + qz * qz))
}

/// The quaternion `(qx, qy, qz, qw)` of a pure rotation by `theta` about z.
pub fn quaternion_from_yaw(theta: f64) -> [f64; 4] {
    let (s, c) = (theta / 2.0).sin_cos();
    [0.0, 0.0, s, c]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_of_known_quaternions() {
        assert!((yaw_from_quaternion(0.0, 0.0, 0.0, 1.0)).abs() < 1e-12);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((yaw_from_quaternion(0.0, 0.0, h, h) - PI / 2.0).abs() < 1e-12);
        assert!((yaw_from_quaternion(0.0, 0.0, 1.0, 0.0).abs() - PI).abs() < 1e-12);
        for &t in &[-3.0, -1.0, 0.3, 2.5] {
            let [qx, qy, qz, qw] = quaternion_from_yaw(t);
            assert!((yaw_from_quaternion(qx, qy, qz, qw) - t).abs() < 1e-12);
        }
    }

    #[test]
    fn wrap_and_diff() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI / 2.0 - 2.0 * PI) + PI / 2.0).abs() < 1e-12);
        let a = 359f64.to_radians();
        let b = 1f64.to_radians();
        assert!((angle_diff(a, b).abs().to_degrees() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn transform_point_rotates_then_translates() {
        let p = Pose2::new(1.0, 2.0, PI / 2.0);
        let (x, y) = p.transform_point(1.0, 0.0);
        assert!((x - 1.0).abs() < 1e-12 && (y - 3.0).abs() < 1e-12);
    }
}
