//! The FusionLoc model family (AtLoc, PointLoc, Concat, FusionLoc) on candle.
//! One definition serves training and inference; see docs/MODEL.md.

// The building blocks are private: their items have one path, the
// re-exports below. `preprocess` (what a sample becomes before the network)
// and `fast` (the eval-only CPU path, its engines and kernels) are public
// namespaces whose items are not re-exported here.
// `crate::sensor::...` and `crate::fsutil::...` inside this crate.
use fusionloc_sensor::{fsutil, sensor};

mod attention;
mod backbone;
mod config;
mod error;
pub mod fast;
mod fusion;
mod heads;
mod io;
mod layers;
mod loss;
mod net;
mod output;
mod predictor;
pub mod preprocess;
mod scan;
mod set_abstraction;
mod shapes;
mod spec;
mod uncertainty;
mod validate;

pub use config::{LossReduction, ModelConfig, Norm, PoseStats, SaConfig, ScanAttention, Variant};
pub use error::ModelError;
pub use io::{
    fill_varmap, import_torchvision, load_model_bytes, load_model_file, model_to_bytes,
    read_config, save_model, varmap_tensors, with_calibration, write_atomic, ImportReport,
};
pub use loss::{LossParts, PoseLoss};
pub use net::{count_macs, MacCount, PoseNet, UncertainOutput, BACKBONE_PREFIX};
pub use output::PoseOutput;
pub use predictor::{synthetic_sample, Prediction, Predictor};
pub use spec::{
    build_model, expected_tensors, init_varmap, named_trainable_vars, parameter_count,
    trainable_vars,
};
pub use uncertainty::{
    combined_score, heading_ambiguity, quantile_sorted, scale_cov, Calibration, CalibrationCheck,
    Coverage, PoseUncertainty, ScoreForm, UncertaintyConfig, UncertaintyLoss, NAMED_PERCENTILES,
};
pub use validate::validate_model_bytes;

/// Building blocks of the networks, for benchmarks and tests of single layers.
pub use backbone::ResNet;
pub use fusion::FusionBlock;
pub use heads::PoseHeads;
pub use layers::BatchNorm;
pub use shapes::{backbone_macs, conv_layers, Backbone, ConvLayerShape};
