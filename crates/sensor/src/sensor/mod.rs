//! What a robot measures: camera frames, 2D laser scans and planar poses.
//!
//! Frames and units used everywhere in the crate:
//! - **map frame**: the site's 2D map, x/y in metres, yaw `theta` in radians,
//!   counter-clockwise from the map's x axis;
//! - **robot frame**: x forward, y to the left, origin at the LiDAR centre
//!   (the drive unit's centre), metres.

mod image;
mod pose;
mod scan;

pub use self::image::{decode_image, ImageDecodeError, ImageFormat, ImageLimits};
pub use self::pose::{angle_diff, quaternion_from_yaw, wrap_angle, yaw_from_quaternion, Pose2};
pub use self::scan::{LaserScan, ScanError, ScanFileError, MAX_BEAMS};
