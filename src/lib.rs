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
//! - models: [`model::ModelConfig`] (whose [`model::ModelConfig::inputs`]
//!   is the one [`model::preprocess::InputSpec`]), [`model::build_model`],
//!   [`model::Predictor`], the model file functions
//!   ([`model::load_model_file`], [`model::save_model`],
//!   [`model::validate_model_bytes`], ...) and, for benchmarks of single
//!   layers, the building blocks ([`model::ResNet`], [`model::FusionBlock`],
//!   [`model::PoseHeads`], [`model::BatchNorm`]), all at [`model`];
//!   [`model::preprocess`] (what a sample becomes before the network) and
//!   [`model::fast`] (the eval-only CPU path) are namespaces of their own;
//! - data and training: [`sim`], [`data::Dataset`] / [`data::Loader`] /
//!   [`data::read_sample`], [`train`] (with the namespaces
//!   [`train::metrics`], [`train::optim`], [`train::checkpoint`],
//!   [`train::log`], [`train::plots`]); measurements: [`sensor`];
//! - ROS 2: [`ros`] (namespaces [`ros::msg`] message types, [`ros::cdr`]
//!   wire format, [`ros::convert`] to the crate's types, [`ros::bag`] MCAP
//!   writer, [`ros::typehash`] REP-2011 type hashes, [`ros::rmw`]
//!   rmw_zenoh's keys, attachments and liveliness tokens), used by
//!   [`data::mcap`] (bag import), [`sim::bag`], the ROS 2 transport
//!   [`serve::ros2`] and the simulated ROS 2 robots [`client::ros2`].
//!
//! Every item has one path: a module's building blocks are private and
//! their public items re-exported once at the module (`model::Predictor`,
//! not `model::predictor::Predictor`); a public submodule is a namespace
//! whose items are not re-exported. Exceptions: [`proto`] re-exports its ids
//! and wire types, and `data::format`'s types are also at [`data`] (see
//! docs/ARCHITECTURE.md; `src/architecture_rules.rs` checks the rest).

// The lower layers are crates of their own (crates/): each is re-exported
// once here, under the name the rest of the stack uses.
pub use fusionloc_model as model;
pub use fusionloc_sensor::{fsutil, sensor};
pub use fusionloc_wire::{proto, ros};

pub mod client;
pub mod data;
pub mod registry;
pub mod serve;
pub mod sim;
pub mod train;

#[cfg(test)]
mod architecture_rules;
#[cfg(test)]
mod passes;
