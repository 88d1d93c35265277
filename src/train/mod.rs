//! Training and evaluation: the paper's recipe (Sec. IV-B) on candle.
//!
//! - [`optim`]: Adam with torch's L2 weight-decay semantics, resumable state;
//! - [`baselines`]: training-free answers (mean pose, nearest scan, nearest image) that calibrate a model's errors;
//! - [`metrics`]: median / mean position (m) and orientation (deg) errors in the paper's table form;
//! - [`plots`]: error maps (Fig. 6/8) and error curves over epochs (Fig. 7) as PNG;
//! - [`checkpoint`]: model weights + optimizer + epoch + RNG in one safetensors file;
//! - [`log`]: the per-epoch metrics CSV written beside the model.

pub mod baselines;
pub mod checkpoint;
pub mod log;
pub mod metrics;
pub mod optim;
pub mod plots;
mod tensorfile;
mod trainer;
pub mod uncertainty;

pub use trainer::{
    evaluate_samples, evaluate_split, pose_stats, prepare_sample, train, train_until, TrainConfig,
    TrainOutcome, TrainRun, DEFAULT_CACHE_MB,
};

/// Errors of the training and evaluation library.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("I/O error on {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("invalid file {path}: {reason}")]
    Format {
        path: std::path::PathBuf,
        reason: String,
    },
    #[error("optimizer state does not match the parameters: {0}")]
    StateMismatch(String),
    #[error("invalid argument: {0}")]
    Invalid(String),
    #[error("image error: {0}")]
    Image(#[from] image::ImageError),
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
}

impl TrainError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        TrainError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn format(path: &std::path::Path, reason: impl Into<String>) -> Self {
        TrainError::Format {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}
