//! A simulated run as a ROS 2 bag (MCAP), the way a real robot would record
//! it: what `fusionloc data import-mcap` reads, and what Foxglove or
//! `ros2 bag info` open.
//!
//! Frames: `map` (the site's map frame) -> `odom` (identical to the map:
//! the simulated odometry does not drift) -> `base_link` (the robot frame,
//! on the floor under the LiDAR centre) -> `laser` (the LiDAR, `height`
//! above) and `camera_link` -> `camera_optical_frame`.

use super::{CameraSpec, LidarSpec};
use crate::ros::bag::{BagError, BagWriter};
use crate::ros::convert::{pose_to_ros, scan_to_ros, transform_from_iso};
use crate::ros::msg;
use crate::sensor::{LaserScan, Pose2};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

pub const IMAGE_TOPIC: &str = "/camera/image_raw/compressed";
pub const SCAN_TOPIC: &str = "/scan";
pub const ODOM_TOPIC: &str = "/odom";
/// The simulator's ground truth, `PoseWithCovarianceStamped` in the map frame.
pub const GROUND_TRUTH_TOPIC: &str = "/ground_truth/pose";
pub const ODOM_FRAME: &str = "odom";
pub const BASE_FRAME: &str = "base_link";
pub const LASER_FRAME: &str = "laser";
pub const CAMERA_FRAME: &str = "camera_link";
pub const CAMERA_OPTICAL_FRAME: &str = "camera_optical_frame";

/// One sequence's bag being written; the file appears under its final name
/// only when [`SimBag::finish`] succeeds.
pub struct SimBag {
    /// `None` once finished.
    bag: Option<BagWriter<BufWriter<File>>>,
    path: PathBuf,
    partial: PathBuf,
    map_frame: String,
    camera: CameraSpec,
    lidar: LidarSpec,
    scan_time: f32,
    last: Option<(i64, Pose2)>,
}

fn tf(stamp: i64, parent: &str, child: &str, iso: &Isometry3<f64>) -> msg::TransformStamped {
    msg::TransformStamped {
        header: msg::Header::new(stamp, parent),
        child_frame_id: child.into(),
        transform: transform_from_iso(iso),
    }
}

impl SimBag {
    /// Starts `path` (written as `path.partial` until finished).
    pub fn create(
        path: &Path,
        map_frame: &str,
        camera: &CameraSpec,
        lidar: &LidarSpec,
    ) -> Result<Self, BagError> {
        let mut partial = path.as_os_str().to_owned();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        Ok(Self {
            bag: Some(BagWriter::create(&partial)?),
            path: path.to_path_buf(),
            partial,
            map_frame: map_frame.into(),
            camera: camera.clone(),
            lidar: lidar.clone(),
            scan_time: (1.0 / super::motion::SAMPLE_HZ) as f32,
            last: None,
        })
    }

    fn writer(&mut self) -> Result<&mut BagWriter<BufWriter<File>>, BagError> {
        self.bag.as_mut().ok_or_else(|| BagError::Io {
            path: self.path.clone(),
            source: std::io::Error::other("bag already finished"),
        })
    }

    fn write_static(&mut self, stamp: i64) -> Result<(), BagError> {
        let c = &self.camera;
        let laser = Isometry3::translation(0.0, 0.0, self.lidar.height as f64);
        // Pitched up: a negative rotation about the robot's y (left) axis.
        let camera = Isometry3::from_parts(
            Translation3::new(c.mount_x as f64, c.mount_y as f64, c.mount_z as f64),
            UnitQuaternion::from_euler_angles(0.0, -(c.pitch_deg as f64).to_radians(), 0.0),
        );
        let optical = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_euler_angles(
                -std::f64::consts::FRAC_PI_2,
                0.0,
                -std::f64::consts::FRAC_PI_2,
            ),
        );
        let m = msg::TFMessage {
            transforms: vec![
                tf(stamp, BASE_FRAME, LASER_FRAME, &laser),
                tf(stamp, BASE_FRAME, CAMERA_FRAME, &camera),
                tf(stamp, CAMERA_FRAME, CAMERA_OPTICAL_FRAME, &optical),
            ],
        };
        self.writer()?.write("/tf_static", stamp, &m)
    }

    /// Writes one sample: TF, odometry, ground truth, scan and image, all
    /// stamped `stamp` (nanoseconds).
    pub fn write_sample(
        &mut self,
        stamp: i64,
        pose: &Pose2,
        jpeg: &[u8],
        scan: &LaserScan,
    ) -> Result<(), BagError> {
        if self.last.is_none() {
            self.write_static(stamp)?;
        }
        let p = pose_to_ros(pose);
        let base = crate::ros::convert::iso_from_pose(&p).unwrap_or_else(Isometry3::identity);
        let m = msg::TFMessage {
            transforms: vec![
                tf(stamp, &self.map_frame, ODOM_FRAME, &Isometry3::identity()),
                tf(stamp, ODOM_FRAME, BASE_FRAME, &base),
            ],
        };
        let map_frame = self.map_frame.clone();
        self.writer()?.write("/tf", stamp, &m)?;
        // Twist in the robot frame from the previous sample.
        let mut twist = msg::Twist::default();
        if let Some((t0, p0)) = self.last {
            let dt = (stamp - t0) as f64 * 1e-9;
            if dt > 0.0 {
                let (s, c) = p0.theta.sin_cos();
                let (dx, dy) = (pose.x - p0.x, pose.y - p0.y);
                twist.linear.x = (c * dx + s * dy) / dt;
                twist.linear.y = (-s * dx + c * dy) / dt;
                twist.angular.z = crate::sensor::angle_diff(pose.theta, p0.theta) / dt;
            }
        }
        let odom = msg::Odometry {
            header: msg::Header::new(stamp, ODOM_FRAME),
            child_frame_id: BASE_FRAME.into(),
            pose: msg::PoseWithCovariance {
                pose: p,
                covariance: msg::Covariance::default(),
            },
            twist: msg::TwistWithCovariance {
                twist,
                covariance: msg::Covariance::default(),
            },
        };
        self.writer()?.write(ODOM_TOPIC, stamp, &odom)?;
        let gt = msg::PoseWithCovarianceStamped {
            header: msg::Header::new(stamp, &map_frame),
            pose: msg::PoseWithCovariance {
                pose: p,
                covariance: msg::Covariance::default(),
            },
        };
        self.writer()?.write(GROUND_TRUTH_TOPIC, stamp, &gt)?;
        let s = scan_to_ros(scan, msg::Header::new(stamp, LASER_FRAME), self.scan_time);
        self.writer()?.write(SCAN_TOPIC, stamp, &s)?;
        let img = msg::CompressedImage {
            header: msg::Header::new(stamp, CAMERA_OPTICAL_FRAME),
            format: "jpeg".into(),
            data: jpeg.to_vec(),
        };
        self.writer()?.write(IMAGE_TOPIC, stamp, &img)?;
        self.last = Some((stamp, *pose));
        Ok(())
    }

    /// Completes the bag and moves it to its final name.
    pub fn finish(mut self) -> Result<PathBuf, BagError> {
        self.writer()?;
        let Some(bag) = self.bag.take() else {
            return Ok(self.path.clone());
        };
        let res = (|| {
            let mut w = bag.finish()?;
            std::io::Write::flush(&mut w).map_err(|e| BagError::Io {
                path: self.partial.clone(),
                source: e,
            })?;
            drop(w);
            std::fs::rename(&self.partial, &self.path).map_err(|e| BagError::Io {
                path: self.path.clone(),
                source: e,
            })
        })();
        if res.is_err() {
            let _ = std::fs::remove_file(&self.partial);
        }
        res.map(|_| self.path.clone())
    }
}

impl Drop for SimBag {
    /// An unfinished bag is removed, not left half written.
    fn drop(&mut self) {
        if self.bag.take().is_some() {
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}
