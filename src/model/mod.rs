//! The FusionLoc model family (AtLoc, PointLoc, Concat, FusionLoc) on candle.
//! One definition serves training and inference; see docs/MODEL.md.

pub mod attention;
pub mod backbone;
pub mod config;
pub mod error;
pub mod fast;
pub mod fusion;
pub mod heads;
pub mod io;
pub mod layers;
pub mod loss;
pub mod net;
pub mod predictor;
pub mod preprocess;
pub mod scan;
pub mod set_abstraction;
pub mod spec;
pub mod uncertainty;
pub mod validate;

pub use config::{Backbone, ModelConfig, Norm, PoseStats, SaConfig, Variant};
pub use error::ModelError;
pub use io::{
    fill_varmap, import_torchvision, load_model_bytes, load_model_file, model_to_bytes,
    read_config, save_model,
};
pub use loss::{LossParts, PoseLoss};
pub use net::{count_macs, MacCount, PoseNet, PoseOutput, UncertainOutput};
pub use predictor::{Prediction, Predictor};
pub use spec::{
    build_model, expected_tensors, init_varmap, named_trainable_vars, parameter_count,
    trainable_vars,
};
pub use uncertainty::{Calibration, PoseUncertainty, UncertaintyConfig};
pub use validate::validate_model_bytes;
