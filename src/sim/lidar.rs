//! The 2D LiDAR: 360 degree ray casting in the horizontal plane at the drive
//! unit's height, with gaussian range noise and random dropouts.

use super::people::Person;
use super::world::World;
use crate::sensor::{LaserScan, Pose2};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Beam layout and noise of the simulated LiDAR (an RPLiDAR A1-like sensor).
///
/// Beam `i` points at `angle_min + i * 2 pi / beams` radians in the robot
/// frame; the scan origin is the robot frame origin at `height` metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarSpec {
    pub beams: usize,
    pub angle_min: f32,
    pub range_min: f32,
    pub range_max: f32,
    /// Scan plane height above the floor, metres.
    pub height: f32,
}

impl Default for LidarSpec {
    /// 1,150 beams (0.313 degree steps) over 360 degrees, 0.15-12 m, 0.2 m high.
    fn default() -> Self {
        Self {
            beams: 1150,
            angle_min: -std::f32::consts::PI,
            range_min: 0.15,
            range_max: 12.0,
            height: 0.2,
        }
    }
}

impl LidarSpec {
    pub fn angle_increment(&self) -> f32 {
        std::f32::consts::TAU / self.beams.max(1) as f32
    }
}

/// Range noise and dropouts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarNoise {
    /// Gaussian range noise: `std = range_std + range_std_per_m * range`, metres.
    pub range_std: f32,
    pub range_std_per_m: f32,
    /// Probability that a beam returns nothing (NaN), grows at grazing incidence.
    pub dropout: f32,
    /// Probability that a dropped beam reports `range_max` instead of NaN
    /// (some drivers do that).
    pub max_range_fraction: f32,
}

impl Default for LidarNoise {
    fn default() -> Self {
        Self {
            range_std: 0.005,
            range_std_per_m: 0.004,
            dropout: 0.015,
            max_range_fraction: 0.3,
        }
    }
}

impl LidarNoise {
    pub fn none() -> Self {
        Self {
            range_std: 0.0,
            range_std_per_m: 0.0,
            dropout: 0.0,
            max_range_fraction: 0.0,
        }
    }
}

/// Casts one scan from `pose`. Beams that hit nothing within `range_max`
/// are `+inf` (no return). `noise = None` gives exact ranges.
pub fn cast_scan<R: Rng>(
    world: &World,
    spec: &LidarSpec,
    pose: &Pose2,
    people: &[Person],
    noise: Option<(&LidarNoise, &mut R)>,
) -> LaserScan {
    let inc = spec.angle_increment();
    let (x, y) = (pose.x as f32, pose.y as f32);
    let legs: Vec<_> = people
        .iter()
        .flat_map(|p| p.prisms())
        .filter(|p| p.z0 <= spec.height && p.z1 >= spec.height)
        .collect();
    let mut ranges = Vec::with_capacity(spec.beams);
    let mut normals = Vec::with_capacity(spec.beams);
    for i in 0..spec.beams {
        let a = pose.theta as f32 + spec.angle_min + i as f32 * inc;
        let (dy, dx) = a.sin_cos();
        let mut best = world.trace_2d(x, y, dx, dy, spec.range_max);
        for l in &legs {
            if let Some(h) = l.shape.intersect(x, y, dx, dy) {
                if h.t_in >= 0.0 && best.is_none_or(|(t, _)| h.t_in < t) && h.t_in <= spec.range_max
                {
                    best = Some((h.t_in, [h.nx, h.ny]));
                }
            }
        }
        match best {
            Some((t, n)) => {
                ranges.push(t);
                normals.push((n[0] * dx + n[1] * dy).abs());
            }
            None => {
                ranges.push(f32::INFINITY);
                normals.push(1.0);
            }
        }
    }
    if let Some((cfg, rng)) = noise {
        for (r, cos) in ranges.iter_mut().zip(&normals) {
            if !r.is_finite() {
                continue;
            }
            let grazing = (1.0 - cos).powi(4);
            let p_drop = cfg.dropout * (1.0 + 8.0 * grazing) + 0.002 * (*r / spec.range_max);
            if rng.random::<f32>() < p_drop {
                *r = if rng.random::<f32>() < cfg.max_range_fraction {
                    spec.range_max
                } else {
                    f32::NAN
                };
                continue;
            }
            let std = cfg.range_std + cfg.range_std_per_m * *r;
            if std > 0.0 {
                if let Ok(n) = Normal::new(0.0f32, std) {
                    *r = (*r + n.sample(rng)).max(0.0);
                }
            }
        }
    }
    LaserScan {
        angle_min: spec.angle_min,
        angle_increment: inc,
        range_min: spec.range_min,
        range_max: spec.range_max,
        ranges,
    }
}
