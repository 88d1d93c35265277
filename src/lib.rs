//! FusionLoc: camera + 2D LiDAR relocalization for serving-robot fleets.
//!
//! Modules follow the data path:
//! `sensor` (what a robot measures) -> `model::preprocess` -> `serve` batching ->
//! `model` (the networks) -> a [`sensor::Pose2`] in the site's map frame.
//! `sim` produces datasets in the `data` format; `train` fits models on them.

pub mod client;
pub mod data;
pub mod fsutil;
pub mod model;
pub mod proto;
pub mod registry;
pub mod ros;
pub mod sensor;
pub mod serve;
pub mod sim;
pub mod train;
