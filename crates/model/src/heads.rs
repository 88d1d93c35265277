//! Regression heads: a position branch and an orientation branch, each
//! `Linear + ReLU` per hidden width, then `Linear(.., 2)`; with the
//! uncertainty head a third branch `scale` ending in `Linear(.., 3)` (the
//! per-sample log-scales, see [`super::uncertainty`]).

use super::layers::linear;
use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

/// Constant offsets added to the scale branch's output: the paper's initial
/// beta (positions x, y) and gamma (orientation), so that a fresh head
/// starts from the paper's loss.
pub const LOG_SCALE_OFFSETS: [f32; 3] = [
    super::output::BETA0 as f32,
    super::output::BETA0 as f32,
    super::output::GAMMA0 as f32,
];

/// One branch; tensors `{i}.weight`, `{i}.bias` for i = 0..=hidden.len().
#[derive(Debug, Clone)]
pub struct Branch {
    layers: Vec<Linear>,
}

impl Branch {
    /// A branch ending in `Linear(.., 2)`.
    pub fn new(d: usize, hidden: &[usize], vb: VarBuilder) -> Result<Self> {
        Self::with_outputs(d, hidden, 2, vb)
    }

    /// A branch ending in `Linear(.., out)`.
    pub fn with_outputs(d: usize, hidden: &[usize], out: usize, vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::new();
        let mut c = d;
        for (i, &w) in hidden.iter().chain(std::iter::once(&out)).enumerate() {
            layers.push(linear(c, w, vb.pp(i.to_string()))?);
            c = w;
        }
        Ok(Self { layers })
    }

    /// `(B, d)` -> `(B, out)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.last(&self.hidden(x)?)
    }

    /// `(B, d)` -> the input of the last linear layer, `(B, hidden.last())`
    /// (the input itself when there is no hidden layer).
    pub fn hidden(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        let last = self.layers.len().saturating_sub(1);
        for l in &self.layers[..last] {
            y = l.forward(&y)?.relu()?;
        }
        Ok(y)
    }

    /// The last linear layer on `(.., hidden.last())`.
    pub fn last(&self, h: &Tensor) -> Result<Tensor> {
        match self.layers.last() {
            Some(l) => l.forward(h),
            None => Ok(h.clone()),
        }
    }

    /// The last linear layer (weight `(out, in)`, bias `(out,)`).
    pub fn last_linear(&self) -> Option<&Linear> {
        self.layers.last()
    }

    pub fn macs(d: usize, hidden: &[usize]) -> u64 {
        Self::macs_out(d, hidden, 2)
    }

    pub fn macs_out(d: usize, hidden: &[usize], out: usize) -> u64 {
        let mut c = d as u64;
        let mut m = 0;
        for &w in hidden.iter().chain(std::iter::once(&out)) {
            m += c * w as u64;
            c = w as u64;
        }
        m
    }
}

/// The branches: tensors `position.*`, `orientation.*` and, with the
/// uncertainty head, `scale.*`.
#[derive(Debug, Clone)]
pub struct PoseHeads {
    pub position: Branch,
    pub orientation: Branch,
    /// `(B, d)` -> `(B, 3)` log-scales (before [`LOG_SCALE_OFFSETS`]).
    pub scale: Option<Branch>,
}

impl PoseHeads {
    pub fn new(d: usize, hidden: &[usize], uncertainty: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            position: Branch::new(d, hidden, vb.pp("position"))?,
            orientation: Branch::new(d, hidden, vb.pp("orientation"))?,
            scale: if uncertainty {
                Some(Branch::with_outputs(d, hidden, 3, vb.pp("scale"))?)
            } else {
                None
            },
        })
    }
}
