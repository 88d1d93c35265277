//! Errors of the model family: building, loading, saving and predicting.

/// Everything that can go wrong with a model or a model file.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("model file i/o: {0}")]
    Io(#[from] std::io::Error),
    /// Not a readable FusionLoc model file (truncated, foreign, bad metadata).
    #[error("invalid model file: {0}")]
    Format(String),
    /// The configuration is inconsistent.
    #[error("invalid model config: {0}")]
    Config(String),
    /// A tensor's presence, shape or dtype differs from what the config implies.
    #[error("tensor `{name}`: expected {expected}, found {found}")]
    Mismatch {
        name: String,
        expected: String,
        found: String,
    },
    /// A prediction input does not fit the model.
    #[error("invalid input: {0}")]
    Input(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}
