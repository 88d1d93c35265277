//! What the network answers and the values its loss starts from: below
//! the network, the heads and the loss, which all use them (so none of
//! them imports another for these).

use candle_core::Tensor;

/// Initial values (beta0, gamma0) of the paper's learnable loss weights;
/// the uncertainty head's log-scale offsets start from them too.
pub const BETA0: f64 = 0.0;
pub const GAMMA0: f64 = -3.0;

/// Network output (both `(B, 2)`): normalised position `(p - mean) / std`
/// and orientation `(cos theta, sin theta)` (not unit-normalised).
#[derive(Debug, Clone)]
pub struct PoseOutput {
    pub position: Tensor,
    pub orientation: Tensor,
    /// With the uncertainty head: `(B, 3)` Laplace log-scales
    /// `(s_x, s_y, s_q)` of the normalised position residuals and of the
    /// per-sample mean `|q - q^|` (see `loss`).
    pub log_scale: Option<Tensor>,
}
