//! Robot motion: a differential-drive robot that waits at home, serves a few
//! tables (driving planned routes at serving speeds, dwelling at each stop and
//! turning to face the table) and returns, forever. Integrated at 15 Hz and
//! sampled at the sensor rate (1.5 Hz).

use super::nav::NavGrid;
use super::site::{Site, Stop};
use crate::sensor::{angle_diff, Pose2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::sync::Arc;

/// Integration step, seconds.
pub const DT: f64 = 1.0 / 15.0;
/// Sensor sampling rate of the recordings, Hz.
pub const SAMPLE_HZ: f64 = 1.5;
/// Maximum angular speed, rad/s.
const MAX_W: f64 = 1.0;
/// Acceleration limits: m/s^2 and rad/s^2.
const ACC_V: f64 = 0.5;
const ACC_W: f64 = 2.0;

#[derive(Debug, Clone)]
enum Phase {
    /// Waiting; then turn towards `face` if any.
    Dwell {
        left: f64,
        face: Option<[f32; 2]>,
    },
    Drive,
}

/// The differential-drive robot and its serving behaviour.
#[derive(Debug, Clone)]
pub struct Driver {
    nav: Arc<NavGrid>,
    collision: Arc<NavGrid>,
    stops: Vec<Stop>,
    home: [f32; 2],
    /// Centroid of the stops: what the robot faces while waiting at home.
    home_face: [f32; 2],
    speed: [f64; 2],
    dwell: [f64; 2],
    per_trip: [usize; 2],
    pub pose: Pose2,
    /// Linear (m/s) and angular (rad/s) velocity.
    pub v: f64,
    pub w: f64,
    path: VecDeque<[f32; 2]>,
    /// Stops still to serve on this trip (home is appended at the end).
    trip: VecDeque<Stop>,
    cruise: f64,
    phase: Phase,
    stuck: u32,
    last_stop: Option<usize>,
}

impl Driver {
    /// Starts at the site's home with a random heading.
    pub fn new(site: &Site, rng: &mut ChaCha8Rng) -> Self {
        let r = &site.spec.route;
        let n = site.stops.len().max(1) as f32;
        let home_face = [
            site.stops.iter().map(|s| s.at[0]).sum::<f32>() / n,
            site.stops.iter().map(|s| s.at[1]).sum::<f32>() / n,
        ];
        Self {
            nav: site.nav.clone(),
            collision: site.collision.clone(),
            stops: site.stops.clone(),
            home: site.home,
            home_face,
            speed: r.speed,
            dwell: r.dwell_s,
            per_trip: r.tables_per_trip,
            pose: Pose2::new(
                site.home[0] as f64,
                site.home[1] as f64,
                rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            ),
            v: 0.0,
            w: 0.0,
            path: VecDeque::new(),
            trip: VecDeque::new(),
            cruise: r.speed[0],
            phase: Phase::Dwell {
                left: rng.random_range(0.0..2.0),
                face: None,
            },
            stuck: 0,
            last_stop: None,
        }
    }

    fn plan_next(&mut self, rng: &mut ChaCha8Rng) {
        if self.trip.is_empty() {
            let n = rng.random_range(self.per_trip[0]..=self.per_trip[1]);
            for _ in 0..n {
                // Do not serve the same table twice in a row.
                let mut k = rng.random_range(0..self.stops.len());
                if self.stops.len() > 1 && Some(k) == self.last_stop {
                    k = (k + 1) % self.stops.len();
                }
                self.last_stop = Some(k);
                self.trip.push_back(self.stops[k]);
            }
            // Back home, waiting with the camera towards the dining area.
            self.trip.push_back(Stop {
                at: self.home,
                face: Some(self.home_face),
            });
        }
        while let Some(goal) = self.trip.pop_front() {
            let here = [self.pose.x as f32, self.pose.y as f32];
            if let Some(p) = self.nav.plan(here, goal.at) {
                self.path = p.into();
                self.cruise = rng.random_range(self.speed[0]..=self.speed[1]);
                self.phase = Phase::Drive;
                // Kept at the front: on arrival it says what to face.
                self.trip.push_front(goal);
                return;
            }
        }
        // Nothing reachable: wait a while and try again.
        self.phase = Phase::Dwell {
            left: 2.0,
            face: None,
        };
    }

    /// Advances the robot by one integration step of [`DT`] seconds.
    pub fn step(&mut self, rng: &mut ChaCha8Rng) {
        let (mut v_cmd, mut w_cmd) = (0.0, 0.0);
        match &mut self.phase {
            Phase::Dwell { left, face } => {
                *left -= DT;
                if let Some(f) = *face {
                    let want = ((f[1] as f64 - self.pose.y).atan2(f[0] as f64 - self.pose.x))
                        .rem_euclid(std::f64::consts::TAU);
                    let err = angle_diff(want, self.pose.theta);
                    if err.abs() > 0.05 {
                        w_cmd = (1.5 * err).clamp(-0.6, 0.6);
                    }
                }
                if *left <= 0.0 {
                    self.plan_next(rng);
                }
            }
            Phase::Drive => {
                if let Some(&t) = self.path.front() {
                    let (dx, dy) = (t[0] as f64 - self.pose.x, t[1] as f64 - self.pose.y);
                    let dist = dx.hypot(dy);
                    let last = self.path.len() == 1;
                    if dist < if last { 0.08 } else { 0.25 } {
                        self.path.pop_front();
                        self.stuck = 0;
                    } else {
                        let err = angle_diff(dy.atan2(dx), self.pose.theta);
                        if err.abs() > 0.7 {
                            w_cmd = (2.0 * err).clamp(-MAX_W, MAX_W);
                        } else {
                            let remaining: f64 = dist
                                + self
                                    .path
                                    .iter()
                                    .zip(self.path.iter().skip(1))
                                    .map(|(a, b)| {
                                        ((b[0] - a[0]) as f64).hypot((b[1] - a[1]) as f64)
                                    })
                                    .sum::<f64>();
                            v_cmd = self.cruise * err.cos().max(0.2);
                            v_cmd = v_cmd.min(0.7 * remaining + 0.05);
                            w_cmd = (2.2 * err).clamp(-MAX_W, MAX_W);
                        }
                        self.stuck += 1;
                        if self.stuck > 15 * 20 {
                            // No waypoint reached for 20 s: plan the leg again from here.
                            self.stuck = 0;
                            let here = [self.pose.x as f32, self.pose.y as f32];
                            let goal = self.path.back().copied();
                            self.path.clear();
                            if let Some(p) = goal.and_then(|g| self.nav.plan(here, g)) {
                                self.path = p.into();
                            }
                        }
                    }
                }
                if self.path.is_empty() {
                    let goal = self.trip.pop_front();
                    let left = rng.random_range(self.dwell[0]..=self.dwell[1]);
                    self.phase = Phase::Dwell {
                        left,
                        face: goal.and_then(|g| g.face),
                    };
                    self.stuck = 0;
                }
            }
        }
        let dv = (v_cmd - self.v).clamp(-ACC_V * DT, ACC_V * DT);
        let dw = (w_cmd - self.w).clamp(-ACC_W * DT, ACC_W * DT);
        self.v += dv;
        self.w += dw;
        let th = self.pose.theta + 0.5 * self.w * DT;
        let nx = self.pose.x + self.v * th.cos() * DT;
        let ny = self.pose.y + self.v * th.sin() * DT;
        // The drive never enters occupied space (a bumper stop).
        if self.collision.is_free(nx as f32, ny as f32)
            || !self
                .collision
                .is_free(self.pose.x as f32, self.pose.y as f32)
        {
            self.pose.x = nx;
            self.pose.y = ny;
        } else {
            self.v = 0.0;
        }
        self.pose.theta = crate::sensor::wrap_angle(self.pose.theta + self.w * DT);
    }
}

/// Ground-truth poses of one sequence at the sensor rate.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub name: String,
    /// `(stamp in nanoseconds, pose)` per sample.
    pub samples: Vec<(i64, Pose2)>,
}

/// Steps per sample at [`SAMPLE_HZ`].
pub const STEPS_PER_SAMPLE: usize = 10;
