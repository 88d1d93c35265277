//! The scan branch (PointLoc in 2D): set-abstraction layers, PointLoc's
//! self-attention and the group-all layer. Channel-last: features `(B, M, C)`.

use super::config::{SaConfig, ScanAttention};
use super::layers::linear;
use super::set_abstraction::{group_max, SetAbstraction, SharedMlp};
use candle_core::{Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};

/// PointLoc's self-attention on features `f` `(B, M, C)`: a weight
/// `w = sigmoid(out(MLP(f)))`, output `f * w` (same shape). MLP = one 1x1
/// conv, BN and ReLU (`mlp.0`, C -> C), then a 1x1 conv with bias (`out`)
/// whose width the form decides:
///
/// - [`ScanAttention::Point`] (the paper): `out` C -> 1, `w` `(B, M, 1)`,
///   one weight per point broadcast over the C channels;
/// - [`ScanAttention::Channel`]: `out` C -> C, `w` `(B, M, C)`, a gate per
///   point and channel.
#[derive(Debug, Clone)]
pub struct PointAttention {
    mlp: SharedMlp,
    out: Linear,
}

impl PointAttention {
    pub fn new(c: usize, form: ScanAttention, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            mlp: SharedMlp::new(c, &[c], vb.pp("mlp"))?,
            out: linear(c, form.out_channels(c), vb.pp("out"))?,
        })
    }

    /// `(B, M, C)` -> `(B, M, C)`.
    pub fn forward(&self, f: &Tensor, train: bool) -> Result<Tensor> {
        let w = candle_nn::ops::sigmoid(&self.out.forward(&self.mlp.forward(f, train)?)?)?;
        // (B, M, 1) broadcasts over the channels; (B, M, C) multiplies as is.
        f.broadcast_mul(&w)
    }

    /// Multiply-accumulates per point: the C x C MLP conv and the C x out conv.
    pub fn macs(c: usize, form: ScanAttention) -> u64 {
        (c * c + c * form.out_channels(c)) as u64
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
        attention: ScanAttention,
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
            attention: PointAttention::new(c, attention, vb.pp("attention"))?,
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
    pub fn macs(
        sa: &[SaConfig],
        group_all: &[usize],
        d_scan: usize,
        attention: ScanAttention,
    ) -> u64 {
        let mut c = 0;
        let mut m = 0u64;
        let mut last_n = 0;
        for s in sa {
            m += (s.npoint * s.nsample) as u64 * SharedMlp::macs(c + 2, &s.mlp);
            c = *s.mlp.last().unwrap_or(&0);
            last_n = s.npoint;
        }
        m += last_n as u64 * PointAttention::macs(c, attention);
        let mut widths = group_all.to_vec();
        widths.push(d_scan);
        m + last_n as u64 * SharedMlp::macs(c + 2, &widths)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use rand::{Rng, SeedableRng};

    /// The attention's eval-mode output from plain f64 loops over the
    /// layer's own weights: `h = relu(W1 f / sqrt(1 + eps))` (BN with fresh
    /// running statistics 0 / 1, weight 1, bias 0), `w = sigmoid(Wo h + b)`
    /// with `Wo` `(o, C)`, output `f[c] * w[c]` (o = C) or `f[c] * w[0]` (o = 1).
    fn reference(f: &[Vec<f64>], w1: &[Vec<f64>], wo: &[Vec<f64>], bo: &[f64]) -> Vec<Vec<f64>> {
        let s = (1.0f64 + 1e-5).sqrt();
        f.iter()
            .map(|x| {
                let h: Vec<f64> = w1
                    .iter()
                    .map(|r| (r.iter().zip(x).map(|(a, b)| a * b).sum::<f64>() / s).max(0.0))
                    .collect();
                let w: Vec<f64> = wo
                    .iter()
                    .zip(bo)
                    .map(|(r, b)| {
                        let z = r.iter().zip(&h).map(|(a, b)| a * b).sum::<f64>() + b;
                        1.0 / (1.0 + (-z).exp())
                    })
                    .collect();
                x.iter()
                    .enumerate()
                    .map(|(c, v)| v * if w.len() == 1 { w[0] } else { w[c] })
                    .collect()
            })
            .collect()
    }

    fn rows(t: &Tensor) -> Vec<Vec<f64>> {
        t.to_dtype(DType::F64).unwrap().to_vec2::<f64>().unwrap()
    }

    #[test]
    fn both_forms_match_a_plain_reference() {
        let (b, m, c) = (2, 5, 6);
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let fv: Vec<f32> = (0..b * m * c)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let f = Tensor::from_vec(fv, (b, m, c), &dev).unwrap();
        for (form, outs) in [(ScanAttention::Point, 1), (ScanAttention::Channel, c)] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let att = PointAttention::new(c, form, vb).unwrap();
            let get = |n: &str| vm.data().lock().unwrap()[n].as_tensor().clone();
            let wo = get("out.weight");
            assert_eq!(wo.dims(), &[outs, c], "{form}");
            assert_eq!(get("out.bias").dims(), &[outs], "{form}");
            let (w1, wo, bo) = (
                rows(&get("mlp.0.weight")),
                rows(&wo),
                get("out.bias")
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap(),
            );
            let y = att.forward(&f, false).unwrap();
            assert_eq!(y.dims(), &[b, m, c]);
            let flat_in = rows(&f.reshape((b * m, c)).unwrap());
            let want = reference(&flat_in, &w1, &wo, &bo);
            let got = rows(&y.reshape((b * m, c)).unwrap());
            for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
                assert!((g - w).abs() < 1e-5, "{form}: {g} vs {w}");
            }
            if form == ScanAttention::Point {
                // One weight per point: every channel of a point scaled alike.
                for (g, x) in got.iter().zip(&flat_in) {
                    let r: Vec<f64> = g.iter().zip(x).map(|(a, b)| a / b).collect();
                    assert!(r.iter().all(|v| (v - r[0]).abs() < 1e-5), "{r:?}");
                }
            }
        }
    }

    #[test]
    fn macs_count_the_out_conv_of_each_form() {
        // c x c (MLP) + c x out per point.
        assert_eq!(
            PointAttention::macs(64, ScanAttention::Channel),
            64 * 64 * 2
        );
        assert_eq!(PointAttention::macs(64, ScanAttention::Point), 64 * 64 + 64);
    }
}
