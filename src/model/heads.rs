//! Regression heads: a position branch and an orientation branch, each
//! `Linear + ReLU` per hidden width, then `Linear(.., 2)`.

use super::layers::linear;
use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

/// One branch; tensors `{i}.weight`, `{i}.bias` for i = 0..=hidden.len().
#[derive(Debug, Clone)]
pub struct Branch {
    layers: Vec<Linear>,
}

impl Branch {
    pub fn new(d: usize, hidden: &[usize], vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::new();
        let mut c = d;
        for (i, &w) in hidden.iter().chain(std::iter::once(&2)).enumerate() {
            layers.push(linear(c, w, vb.pp(i.to_string()))?);
            c = w;
        }
        Ok(Self { layers })
    }

    /// `(B, d)` -> `(B, 2)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        let last = self.layers.len().saturating_sub(1);
        for (i, l) in self.layers.iter().enumerate() {
            y = l.forward(&y)?;
            if i < last {
                y = y.relu()?;
            }
        }
        Ok(y)
    }

    pub fn macs(d: usize, hidden: &[usize]) -> u64 {
        let mut c = d as u64;
        let mut m = 0;
        for &w in hidden.iter().chain(std::iter::once(&2)) {
            m += c * w as u64;
            c = w as u64;
        }
        m
    }
}

/// Both branches: tensors `position.*` and `orientation.*`.
#[derive(Debug, Clone)]
pub struct PoseHeads {
    pub position: Branch,
    pub orientation: Branch,
}

impl PoseHeads {
    pub fn new(d: usize, hidden: &[usize], vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            position: Branch::new(d, hidden, vb.pp("position"))?,
            orientation: Branch::new(d, hidden, vb.pp("orientation"))?,
        })
    }
}
