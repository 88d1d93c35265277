//! FusionLoc: camera + 2D LiDAR relocalization for serving-robot fleets.
//!
//! Modules follow the data path:
//! `sensor` (what a robot measures) -> `model::preprocess` -> `serve` batching ->
//! `model` (the networks) -> a [`sensor::Pose2`] in the site's map frame.
//! `sim` produces datasets in the `data` format; `train` fits models on them.
//!
//! What a user of the library calls (see docs/ARCHITECTURE.md):
//! - robots: [`client::RobotClient`] (and [`client::fleet`] for simulated
//!   fleets) speaking [`proto`] (wire types, [`proto::keys`] with
//!   [`proto::SiteId`] / [`proto::RobotId`]);
//! - servers: [`serve::Service`] + [`serve::Server`] (Zenoh), the model
//!   lifecycle [`serve::ModelManager`] over a [`registry::Registry`], the
//!   admin API [`serve::admin::router`], and the [`serve::PoseBackend`] /
//!   [`serve::ModelLoader`] traits to plug in other models
//!   ([`serve::PredictorLoader`] is FusionLoc's);
//! - models: [`model::ModelConfig`], [`model::build_model`],
//!   [`model::Predictor`], [`model::preprocess::InputSpec`] and the model file
//!   functions re-exported at [`model`];
//! - data and training: [`sim`], [`data::Dataset`] / [`data::Loader`],
//!   [`train`]; measurements: [`sensor`].

pub mod client;
pub mod data;
pub mod fsutil;
pub mod model;
pub mod proto;
pub mod registry;
pub mod sensor;
pub mod serve;
pub mod sim;
pub mod train;

#[cfg(test)]
mod architecture_rules;
