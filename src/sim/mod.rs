//! The simulated serving robot and its sites (see docs/SIMULATOR.md).
//!
//! A [`Site`] is a 2D floor plan extruded to 3D ([`world`]); the robot's
//! lower camera ([`camera`]) and 2D LiDAR ([`lidar`]) are ray cast in it; a
//! differential-drive robot ([`motion`]) serves tables while people
//! ([`people`]) walk around. [`generate`] writes a dataset in the
//! [`crate::data`] format; [`Simulator`] and [`LiveRobot`] give live frames.
//!
//! Determinism: everything is driven by ChaCha8 generators derived from the
//! seed, and each sample's sensor noise from `(seed, sequence, sample)`, so a
//! seed gives identical bytes however many threads render.

pub mod bag;
mod builtin;
mod camera;
mod day;
mod generate;
mod lidar;
mod light;
mod motion;
pub mod nav;
mod people;
pub mod preview;
mod site;
pub mod texture;
pub mod world;

pub use self::camera::{Camera, CameraNoise, CameraSpec};
pub use self::day::{
    sun_direction, BusySettings, Day, DaySettings, FurnitureSettings, Levels, LightDraws,
    LightSettings,
};
pub use self::generate::{
    encode_jpeg, generate, generate_planned, generate_planned_with_bags, plan, site_meta,
    GenerateOptions, GenerateSummary, PlannedSample, PlannedSequence,
};
pub use self::lidar::{LidarNoise, LidarSpec};
pub use self::light::{Lighting, WindowLight};
pub use self::motion::Trajectory;
pub use self::people::{Person, Posture};
pub use self::site::{
    ChairSpec, CounterSpec, ExtraKind, ExtraSpec, Site, SiteSpec, TableSpec, WindowSpec,
};

use crate::sensor::{LaserScan, Pose2};
use image::RgbImage;
use motion::{Driver, STEPS_PER_SAMPLE};
use people::Crowd;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown built-in site '{0}' (expected set01 or set02, or a .toml file)")]
    UnknownSite(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid site description: {message}")]
    SiteToml { path: PathBuf, message: String },
    #[error("invalid site: {0}")]
    InvalidSite(String),
    #[error("invalid options: {0}")]
    Options(String),
    #[error("image encoding: {0}")]
    Encode(String),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    #[error("bag: {0}")]
    Bag(#[from] crate::ros::bag::BagError),
}

/// Mixes a seed with stream indices (splitmix64), for independent generators.
pub fn mix_seed(seed: u64, a: u64, b: u64) -> u64 {
    let mut z =
        seed ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Renders sensor data of a site from arbitrary poses.
#[derive(Debug, Clone)]
pub struct Simulator {
    pub site: Site,
    pub camera: Camera,
    pub lidar: LidarSpec,
    pub camera_noise: CameraNoise,
    pub lidar_noise: LidarNoise,
}

impl Simulator {
    /// Default sensors (420x240 camera, 1,150-beam LiDAR) and default noise.
    pub fn new(site: Site) -> Self {
        Self::with_sensors(site, CameraSpec::default(), LidarSpec::default())
    }

    pub fn with_sensors(site: Site, camera: CameraSpec, lidar: LidarSpec) -> Self {
        Self {
            site,
            camera: Camera::new(camera),
            lidar,
            camera_noise: CameraNoise::default(),
            lidar_noise: LidarNoise::default(),
        }
    }

    /// Noise-free camera image from `pose` (no people).
    pub fn render_camera(&self, pose: &Pose2) -> RgbImage {
        self.camera
            .render::<ChaCha8Rng>(&self.site.world, pose, &[], None)
    }

    /// Exact LiDAR scan from `pose` (no people, no noise).
    pub fn scan(&self, pose: &Pose2) -> LaserScan {
        lidar::cast_scan::<ChaCha8Rng>(&self.site.world, &self.lidar, pose, &[], None)
    }

    /// Camera image with people and, when `rng` is given, this simulator's noise.
    pub fn render_camera_with(
        &self,
        pose: &Pose2,
        people: &[Person],
        rng: Option<&mut ChaCha8Rng>,
    ) -> RgbImage {
        let noise = rng.map(|r| (&self.camera_noise, r));
        self.camera.render(&self.site.world, pose, people, noise)
    }

    /// [`Simulator::render_camera_with`] in the given light (a day's, see [`day`]).
    pub fn render_camera_lit(
        &self,
        pose: &Pose2,
        people: &[Person],
        light: &Lighting,
        rng: Option<&mut ChaCha8Rng>,
    ) -> RgbImage {
        let noise = rng.map(|r| (&self.camera_noise, r));
        self.camera
            .render_lit(&self.site.world, pose, people, light, noise)
    }

    /// LiDAR scan with people and, when `rng` is given, this simulator's noise.
    pub fn scan_with(
        &self,
        pose: &Pose2,
        people: &[Person],
        rng: Option<&mut ChaCha8Rng>,
    ) -> LaserScan {
        let noise = rng.map(|r| (&self.lidar_noise, r));
        lidar::cast_scan(&self.site.world, &self.lidar, pose, people, noise)
    }
}

/// One live sensor frame of a simulated robot.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Seconds since the robot started.
    pub time_s: f64,
    /// Ground truth, map frame.
    pub pose: Pose2,
    pub image: RgbImage,
    pub scan: LaserScan,
}

/// A robot driving its serving routes forever, producing frames at 1.5 Hz
/// (for the service's simulated robots and the demo). Deterministic per seed.
#[derive(Debug, Clone)]
pub struct LiveRobot {
    sim: std::sync::Arc<Simulator>,
    driver: Driver,
    crowd: Crowd,
    rng: ChaCha8Rng,
    frames: u64,
    seed: u64,
}

impl LiveRobot {
    pub fn new(sim: std::sync::Arc<Simulator>, seed: u64, people: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(seed, 1, 0));
        let driver = Driver::new(&sim.site, &mut rng);
        let crowd = Crowd::new(
            sim.site.people_nav.clone(),
            sim.site.people_spots.clone(),
            people,
            sim.site.home,
            &mut rng,
        );
        Self {
            sim,
            driver,
            crowd,
            rng,
            frames: 0,
            seed,
        }
    }

    /// Current ground-truth pose.
    pub fn pose(&self) -> Pose2 {
        self.driver.pose
    }

    /// Advances one sample period (1/1.5 s) and renders the sensors.
    pub fn next_frame(&mut self) -> Frame {
        for _ in 0..STEPS_PER_SAMPLE {
            self.driver.step(&mut self.rng);
            let r = [self.driver.pose.x as f32, self.driver.pose.y as f32];
            self.crowd.step(motion::DT as f32, r, &mut self.rng);
        }
        self.frames += 1;
        let pose = self.driver.pose;
        let people = self.crowd.people();
        let mut nrng = ChaCha8Rng::seed_from_u64(mix_seed(self.seed, 2, self.frames));
        let image = self.sim.render_camera_with(&pose, &people, Some(&mut nrng));
        let scan = self.sim.scan_with(&pose, &people, Some(&mut nrng));
        Frame {
            time_s: self.frames as f64 / motion::SAMPLE_HZ,
            pose,
            image,
            scan,
        }
    }
}
