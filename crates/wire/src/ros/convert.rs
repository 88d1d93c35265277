//! Conversions between the ROS 2 messages and the crate's own types
//! ([`crate::sensor::LaserScan`], [`crate::sensor::Pose2`], RGB images,
//! nalgebra isometries for TF).

use super::msg;
use crate::sensor::{self, quaternion_from_yaw, yaw_from_quaternion, Pose2};
use image::RgbImage;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A ROS scan as the crate's scan (same beams; intensities dropped).
pub fn scan_from_ros(m: &msg::LaserScan) -> sensor::LaserScan {
    sensor::LaserScan {
        angle_min: m.angle_min,
        angle_increment: m.angle_increment,
        range_min: m.range_min,
        range_max: m.range_max,
        ranges: m.ranges.clone(),
    }
}

/// The crate's scan as a ROS scan in `header`'s frame. `scan_time` is the
/// sweep period in seconds (0 when unknown).
pub fn scan_to_ros(s: &sensor::LaserScan, header: msg::Header, scan_time: f32) -> msg::LaserScan {
    let n = s.ranges.len();
    msg::LaserScan {
        header,
        angle_min: s.angle_min,
        angle_max: s.angle_min + n.saturating_sub(1) as f32 * s.angle_increment,
        angle_increment: s.angle_increment,
        time_increment: 0.0,
        scan_time,
        range_min: s.range_min,
        range_max: s.range_max,
        ranges: s.ranges.clone(),
        intensities: Vec::new(),
    }
}

/// A planar pose as a ROS pose (z = 0, rotation about z).
pub fn pose_to_ros(p: &Pose2) -> msg::Pose {
    let [x, y, z, w] = quaternion_from_yaw(p.theta);
    msg::Pose {
        position: msg::Point {
            x: p.x,
            y: p.y,
            z: 0.0,
        },
        orientation: msg::Quaternion { x, y, z, w },
    }
}

/// The planar part of a ROS pose (yaw by [`yaw_from_quaternion`]).
pub fn pose2_from_ros(p: &msg::Pose) -> Pose2 {
    let q = p.orientation;
    Pose2::new(
        p.position.x,
        p.position.y,
        yaw_from_quaternion(q.x, q.y, q.z, q.w),
    )
}

fn unit(q: &msg::Quaternion) -> Option<UnitQuaternion<f64>> {
    let q = Quaternion::new(q.w, q.x, q.y, q.z);
    let n = q.norm();
    (n.is_finite() && n > 1e-9).then(|| UnitQuaternion::from_quaternion(q))
}

/// A ROS pose as an isometry; `None` when a value is not finite or the
/// quaternion is zero (it is normalised otherwise).
pub fn iso_from_pose(p: &msg::Pose) -> Option<Isometry3<f64>> {
    let t = Vector3::new(p.position.x, p.position.y, p.position.z);
    if !t.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::from(t),
        unit(&p.orientation)?,
    ))
}

/// A ROS transform (child in parent) as an isometry, as [`iso_from_pose`].
pub fn iso_from_transform(t: &msg::Transform) -> Option<Isometry3<f64>> {
    iso_from_pose(&msg::Pose {
        position: msg::Point {
            x: t.translation.x,
            y: t.translation.y,
            z: t.translation.z,
        },
        orientation: t.rotation,
    })
}

pub fn pose_from_iso(i: &Isometry3<f64>) -> msg::Pose {
    let q = i.rotation.quaternion();
    msg::Pose {
        position: msg::Point {
            x: i.translation.x,
            y: i.translation.y,
            z: i.translation.z,
        },
        orientation: msg::Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

pub fn transform_from_iso(i: &Isometry3<f64>) -> msg::Transform {
    let p = pose_from_iso(i);
    msg::Transform {
        translation: msg::Vector3 {
            x: p.position.x,
            y: p.position.y,
            z: p.position.z,
        },
        rotation: p.orientation,
    }
}

/// Re-expresses a scan measured in a laser frame in the robot frame, given
/// the laser's pose in the robot frame (`base_T_laser`, from the static TF).
///
/// A laser at the robot's origin, level and only turned about z keeps its
/// beams exactly: `angle_min` moves by the yaw. Otherwise (an offset, or an
/// upside-down mount) each return is moved into the robot frame, projected
/// on the floor plane and put in the beam of the same angular layout nearest
/// its direction from the robot's origin (the closest return wins a beam;
/// beams left empty are "no return", `+inf`).
pub fn scan_to_frame(s: &sensor::LaserScan, base_t_laser: &Isometry3<f64>) -> sensor::LaserScan {
    let t = base_t_laser.translation.vector;
    let (roll, pitch, yaw) = base_t_laser.rotation.euler_angles();
    let level = roll.abs() < 1e-6 && pitch.abs() < 1e-6;
    if level && t.x.abs() < 1e-6 && t.y.abs() < 1e-6 {
        let mut out = s.clone();
        out.angle_min = (s.angle_min as f64 + yaw) as f32;
        return out;
    }
    let n = s.ranges.len();
    let mut out = s.clone();
    out.ranges = vec![f32::INFINITY; n];
    let inc = s.angle_increment as f64;
    if n == 0 || inc == 0.0 || !inc.is_finite() {
        return out;
    }
    let span = inc * n as f64;
    let centre = s.angle_min as f64 + 0.5 * inc * (n - 1) as f64;
    let full = span.abs() >= 2.0 * std::f64::consts::PI - 0.5 * inc.abs();
    for (i, &r) in s.ranges.iter().enumerate() {
        if !s.is_valid_range(r) {
            continue;
        }
        let a = s.angle(i) as f64;
        let p = base_t_laser * nalgebra::Point3::new(r as f64 * a.cos(), r as f64 * a.sin(), 0.0);
        let range = (p.x * p.x + p.y * p.y).sqrt();
        // The beam index of the direction, taking the angle's turn nearest
        // the scan's centre; a full-turn scan wraps around.
        let rel =
            crate::sensor::wrap_angle(p.y.atan2(p.x) - centre) + (centre - s.angle_min as f64);
        let mut k = (rel / inc).round();
        if full {
            k = k.rem_euclid((2.0 * std::f64::consts::PI / inc.abs()).round());
        }
        if !(k >= 0.0 && (k as usize) < n) {
            continue;
        }
        let k = k as usize;
        let range = range as f32;
        if range < out.ranges[k] {
            out.ranges[k] = range;
        }
    }
    out
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ImageMsgError {
    #[error("unsupported image encoding '{0}' (expected rgb8, bgr8 or mono8)")]
    Encoding(String),
    #[error("image is {width}x{height}, which is empty or larger than 8192x8192")]
    Size { width: u32, height: u32 },
    #[error("image step {step} is less than {min} bytes per row")]
    Step { step: u32, min: usize },
    #[error("image data is {got} bytes, expected at least {want}")]
    Data { got: usize, want: usize },
}

/// Pixels of a raw `sensor_msgs/Image` in `rgb8`, `bgr8` or `mono8` as RGB.
pub fn image_to_rgb(m: &msg::Image) -> Result<RgbImage, ImageMsgError> {
    let channels = match m.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "mono8" | "8UC1" => 1,
        other => return Err(ImageMsgError::Encoding(other.into())),
    };
    let (w, h) = (m.width, m.height);
    if w == 0 || h == 0 || w > 8192 || h > 8192 {
        return Err(ImageMsgError::Size {
            width: w,
            height: h,
        });
    }
    let row = w as usize * channels;
    if (m.step as usize) < row {
        return Err(ImageMsgError::Step {
            step: m.step,
            min: row,
        });
    }
    let want = m.step as usize * (h as usize - 1) + row;
    if m.data.len() < want {
        return Err(ImageMsgError::Data {
            got: m.data.len(),
            want,
        });
    }
    let mut px = Vec::with_capacity(w as usize * h as usize * 3);
    for y in 0..h as usize {
        let r = &m.data[y * m.step as usize..y * m.step as usize + row];
        match m.encoding.as_str() {
            "rgb8" => px.extend_from_slice(r),
            "bgr8" => r
                .chunks_exact(3)
                .for_each(|c| px.extend_from_slice(&[c[2], c[1], c[0]])),
            _ => r.iter().for_each(|&v| px.extend_from_slice(&[v, v, v])),
        }
    }
    RgbImage::from_raw(w, h, px).ok_or(ImageMsgError::Data {
        got: m.data.len(),
        want,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan() -> sensor::LaserScan {
        sensor::LaserScan {
            angle_min: -std::f32::consts::PI,
            angle_increment: std::f32::consts::PI / 180.0,
            range_min: 0.1,
            range_max: 20.0,
            ranges: (0..360).map(|i| 2.0 + (i % 7) as f32 * 0.1).collect(),
        }
    }

    #[test]
    fn identity_and_yaw_mounts_keep_every_beam() {
        let s = scan();
        assert_eq!(scan_to_frame(&s, &Isometry3::identity()), s);
        let r = Isometry3::rotation(Vector3::new(0.0, 0.0, 0.5));
        let o = scan_to_frame(&s, &r);
        assert_eq!(o.ranges, s.ranges);
        assert!((o.angle_min - (s.angle_min + 0.5)).abs() < 1e-6);
    }

    #[test]
    fn offset_mount_moves_points_into_the_robot_frame() {
        let mut s = scan();
        s.ranges = (0..360)
            .map(|i| 2.0 + 0.3 * (i as f32).to_radians().sin())
            .collect();
        let t = Isometry3::translation(0.3, 0.0, 0.2);
        let o = scan_to_frame(&s, &t);
        // A return straight ahead of the laser lies 0.3 m further ahead of the robot.
        let ahead = o.ranges[180];
        assert!((ahead - (s.ranges[180] + 0.3)).abs() < 0.02, "{ahead}");
        // Every robot-frame point is a laser point moved by the offset.
        for p in o.points() {
            let (lx, ly) = (p[0] as f64 - 0.3, p[1] as f64);
            let a = ly.atan2(lx);
            let i = ((a - s.angle_min as f64) / s.angle_increment as f64).round() as usize % 360;
            let r = (lx * lx + ly * ly).sqrt();
            assert!(
                (r - s.ranges[i] as f64).abs() < 0.02,
                "{r} vs {}",
                s.ranges[i]
            );
        }
        assert!(o.valid_count() > 300);
    }

    #[test]
    fn upside_down_laser_mirrors_the_beams() {
        let mut s = scan();
        s.ranges = vec![f32::INFINITY; 360];
        s.ranges[270] = 3.0; // +90 degrees in the laser frame: to its left
        let flip = Isometry3::rotation(Vector3::new(std::f64::consts::PI, 0.0, 0.0));
        let o = scan_to_frame(&s, &flip);
        let p = o.points();
        assert_eq!(p.len(), 1);
        assert!(
            p[0][0].abs() < 0.05 && (p[0][1] + 3.0).abs() < 0.05,
            "{p:?}"
        );
    }

    #[test]
    fn raw_images_convert_to_rgb() {
        let m = msg::Image {
            height: 1,
            width: 2,
            encoding: "bgr8".into(),
            step: 8,
            data: vec![1, 2, 3, 4, 5, 6, 0, 0],
            ..Default::default()
        };
        let img = image_to_rgb(&m).unwrap();
        assert_eq!(img.into_raw(), vec![3, 2, 1, 6, 5, 4]);
        let mono = msg::Image {
            encoding: "mono8".into(),
            step: 2,
            data: vec![9, 7],
            ..m.clone()
        };
        assert_eq!(
            image_to_rgb(&mono).unwrap().into_raw(),
            vec![9, 9, 9, 7, 7, 7]
        );
        let bad = msg::Image {
            encoding: "yuv422".into(),
            ..m.clone()
        };
        assert!(matches!(
            image_to_rgb(&bad),
            Err(ImageMsgError::Encoding(_))
        ));
        let short = msg::Image {
            data: vec![1, 2, 3],
            ..m
        };
        assert!(matches!(
            image_to_rgb(&short),
            Err(ImageMsgError::Data { .. })
        ));
    }
}
