//! The scan branch (PointLoc in 2D): set-abstraction layers, PointLoc's
//! self-attention and the group-all layer. Channel-last: features `(B, M, C)`.

use super::config::SaConfig;
use super::layers::linear;
use super::set_abstraction::{group_max, SetAbstraction, SharedMlp};
use candle_core::{Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};

/// PointLoc's self-attention: `w = sigmoid(MLP(f))`, output `f * w`
/// (same shape `(B, M, C)`). MLP = 1x1 conv + BN + ReLU (`mlp.0`), then a
/// 1x1 conv with bias (`out`).
#[derive(Debug, Clone)]
pub struct PointAttention {
    mlp: SharedMlp,
    out: Linear,
}

impl PointAttention {
    pub fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            mlp: SharedMlp::new(c, &[c], vb.pp("mlp"))?,
            out: linear(c, c, vb.pp("out"))?,
        })
    }

    pub fn forward(&self, f: &Tensor, train: bool) -> Result<Tensor> {
        let w = candle_nn::ops::sigmoid(&self.out.forward(&self.mlp.forward(f, train)?)?)?;
        f.mul(&w)
    }
}

/// The scan branch: SA layers, PointLoc attention, group-all (absolute xy ++
/// features -> shared MLP -> max over points) to `d_scan`.
#[derive(Debug, Clone)]
pub struct ScanBranch {
    sa: Vec<SetAbstraction>,
    attention: PointAttention,
    group_all: SharedMlp,
}

impl ScanBranch {
    /// Tensors `sa{i}.mlp.*` (i from 1), `attention.*`, `group_all.*`.
    pub fn new(
        sa: &[SaConfig],
        group_all: &[usize],
        d_scan: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut layers = Vec::new();
        let mut c = 0;
        for (i, s) in sa.iter().enumerate() {
            let l = SetAbstraction::new(s, c, vb.pp(format!("sa{}", i + 1)))?;
            c = l.out_channels();
            layers.push(l);
        }
        let mut widths = group_all.to_vec();
        widths.push(d_scan);
        Ok(Self {
            sa: layers,
            attention: PointAttention::new(c, vb.pp("attention"))?,
            group_all: SharedMlp::new(c + 2, &widths, vb.pp("group_all"))?,
        })
    }

    /// `(B, N, 2)` points in metres (robot frame) -> `(B, d_scan)`.
    pub fn forward(&self, points: &Tensor, train: bool) -> Result<Tensor> {
        let mut xy: Vec<Vec<f32>> = points
            .to_vec3::<f32>()?
            .into_iter()
            .map(|p| p.into_iter().flatten().collect())
            .collect();
        let mut xyz = points.clone();
        let mut feats: Option<Tensor> = None;
        for l in &self.sa {
            let (nxy, nxyz, f) = l.forward(&xy, &xyz, feats.as_ref(), train)?;
            xy = nxy;
            xyz = nxyz;
            feats = Some(f);
        }
        let f = match feats {
            Some(f) => f,
            None => candle_core::bail!("scan branch without set-abstraction layers"),
        };
        let f = self.attention.forward(&f, train)?;
        let g = Tensor::cat(&[&xyz, &f], D::Minus1)?;
        group_max(&self.group_all.forward(&g, train)?, 1)
    }

    /// Multiply-accumulates per sample (MLPs and attention; FPS and ball
    /// query are index work on the CPU and not counted).
    pub fn macs(sa: &[SaConfig], group_all: &[usize], d_scan: usize) -> u64 {
        let mut c = 0;
        let mut m = 0u64;
        let mut last_n = 0;
        for s in sa {
            m += (s.npoint * s.nsample) as u64 * SharedMlp::macs(c + 2, &s.mlp);
            c = *s.mlp.last().unwrap_or(&0);
            last_n = s.npoint;
        }
        m += last_n as u64 * 2 * (c * c) as u64;
        let mut widths = group_all.to_vec();
        widths.push(d_scan);
        m + last_n as u64 * SharedMlp::macs(c + 2, &widths)
    }
}
