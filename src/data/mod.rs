//! The dataset format on disk (see docs/DATASET.md), its validator and the
//! augmenting batch loader used by the trainer.
//!
//! This module does not depend on candle: batches are plain `Vec<f32>`s that
//! the trainer turns into tensors.

mod check;
mod dataset;
pub mod format;
mod loader;
pub mod mcap;

pub use self::check::{check, CheckOptions, CheckReport, Counts, SequenceReport};
pub use self::dataset::{
    index_sequence, list_sequences, Dataset, MatchIssue, Sample, Sequence, SequenceIndex,
};
pub use self::format::{
    parse_stamp, CameraInfo, LidarInfo, PoseRow, SequencePaths, SiteMeta, SplitConditions, Splits,
    EVAL_SPLITS,
};
pub use self::loader::{
    color_jitter, hsv_to_rgb, read_raw_sample, read_sample, rgb_to_hsv, Batch, ColorJitter,
    EpochIter, Loader, LoaderConfig, RawSample, DEFAULT_CACHE_BYTES,
};

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("cannot encode: {0}")]
    Encode(String),
    #[error("unknown split '{0}' (expected train, eval, same-day, next-day or anywhere)")]
    UnknownSplit(String),
    #[error("this dataset has no '{0}' split (make one with `fusionloc sim generate --days 2 --anywhere N`)")]
    MissingSplit(String),
    #[error("splits.toml names sequence '{0}', which is not in sequences/")]
    UnknownSequence(String),
    #[error("splits.toml puts sequence(s) {0} in both train and eval: an evaluation on training data means nothing (run `fusionloc data check`)")]
    OverlappingSplits(String),
    #[error("{path}: {message}")]
    Sample { path: PathBuf, message: String },
    #[error("loader: {0}")]
    Loader(String),
}
