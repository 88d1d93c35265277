//! PointNet++ set abstraction in 2D, PointLoc's attention and the group-all
//! layer: the scan branch.
//!
//! Farthest point sampling and ball query are index computations done on the
//! CPU over the `(B, N, 2)` coordinates (no gradient flows through indices);
//! features are gathered with `index_select`, so gradients reach every MLP.
//! Layout is channel-last: features `(B, M, C)`, groups `(B, M, K, C)`.

use super::config::SaConfig;
use super::layers::{linear, BatchNorm};
use candle_core::{Device, Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};
use rayon::prelude::*;

/// Farthest point sampling on `n` points (`xy` = `n*2` interleaved). Starts
/// at point 0 (fixed, so the same input always gives the same output); each
/// next index is the first point with the largest squared distance to the
/// chosen set. Returns `npoint` indices (repeats only when `npoint > n`).
pub fn farthest_point_sample(xy: &[f32], npoint: usize) -> Vec<usize> {
    let n = xy.len() / 2;
    let mut out = Vec::with_capacity(npoint);
    if n == 0 {
        return out;
    }
    let mut dist = vec![f32::INFINITY; n];
    let mut far = 0usize;
    for _ in 0..npoint {
        out.push(far);
        let (cx, cy) = (xy[2 * far], xy[2 * far + 1]);
        let mut best = (0usize, -1f32);
        for j in 0..n {
            let dx = xy[2 * j] - cx;
            let dy = xy[2 * j + 1] - cy;
            let d = dx * dx + dy * dy;
            if d < dist[j] {
                dist[j] = d;
            }
            if dist[j] > best.1 {
                best = (j, dist[j]);
            }
        }
        far = best.0;
    }
    out
}

/// Ball query with PointNet++ semantics: for each centre, the first
/// `nsample` points (in index order) with squared distance `< radius^2`;
/// missing slots repeat the first one found (index 0 if none). Returns
/// `centres.len()/2 * nsample` indices, centre-major.
pub fn ball_query(xy: &[f32], centres: &[f32], radius: f32, nsample: usize) -> Vec<usize> {
    let n = xy.len() / 2;
    let r2 = radius * radius;
    let m = centres.len() / 2;
    let mut out = Vec::with_capacity(m * nsample);
    for c in 0..m {
        let (cx, cy) = (centres[2 * c], centres[2 * c + 1]);
        let start = out.len();
        for j in 0..n {
            let dx = xy[2 * j] - cx;
            let dy = xy[2 * j + 1] - cy;
            if dx * dx + dy * dy < r2 {
                out.push(j);
                if out.len() - start == nsample {
                    break;
                }
            }
        }
        let first = out.get(start).copied().unwrap_or(0);
        out.resize(start + nsample, first);
    }
    out
}

fn gather_xy(xy: &[f32], idx: &[usize]) -> Vec<f32> {
    idx.iter()
        .flat_map(|&i| [xy[2 * i], xy[2 * i + 1]])
        .collect()
}

fn index_tensor(batch_idx: &[Vec<usize>], per_batch: usize, dev: &Device) -> Result<Tensor> {
    let flat: Vec<u32> = batch_idx
        .iter()
        .enumerate()
        .flat_map(|(b, v)| v.iter().map(move |&i| (b * per_batch + i) as u32))
        .collect();
    let n = flat.len();
    Tensor::from_vec(flat, n, dev)
}

/// Shared MLP = 1x1 conv (no bias) + BN + ReLU per layer, on the last axis.
/// Tensors `{i}.weight` `(out, in)` and `{i}.bn.*`.
#[derive(Debug, Clone)]
pub struct SharedMlp {
    layers: Vec<(Tensor, BatchNorm)>,
}

impl SharedMlp {
    pub fn new(cin: usize, widths: &[usize], vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::new();
        let mut c = cin;
        for (i, &w) in widths.iter().enumerate() {
            let v = vb.pp(i.to_string());
            let bound = 1.0 / (c as f64).sqrt();
            let weight = v.get_with_hints(
                (w, c),
                "weight",
                candle_nn::Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?;
            layers.push((weight, BatchNorm::new(w, v.pp("bn"))?));
            c = w;
        }
        Ok(Self { layers })
    }

    /// `(..., Cin)` -> `(..., Cout)`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut dims = x.dims().to_vec();
        let cin = *dims.last().unwrap_or(&0);
        let rows = x.elem_count() / cin.max(1);
        let mut y = x.reshape((rows, cin))?;
        for (w, bn) in &self.layers {
            y = bn.forward_axis(&y.matmul(&w.t()?)?, 1, train)?.relu()?;
        }
        if let (Some(last), Some((w, _))) = (dims.last_mut(), self.layers.last()) {
            *last = w.dim(0)?;
        }
        y.reshape(dims)
    }

    pub fn macs(cin: usize, widths: &[usize]) -> u64 {
        let mut c = cin as u64;
        let mut m = 0;
        for &w in widths {
            m += c * w as u64;
            c = w as u64;
        }
        m
    }
}

/// One set-abstraction layer: FPS -> ball query -> group (relative xy ++
/// features) -> shared MLP -> max over the group.
#[derive(Debug, Clone)]
pub struct SetAbstraction {
    cfg: SaConfig,
    mlp: SharedMlp,
}

impl SetAbstraction {
    /// `cin`: feature channels of the input points (0 for raw points).
    pub fn new(cfg: &SaConfig, cin: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            cfg: cfg.clone(),
            mlp: SharedMlp::new(cin + 2, &cfg.mlp, vb.pp("mlp"))?,
        })
    }

    pub fn out_channels(&self) -> usize {
        *self.cfg.mlp.last().unwrap_or(&0)
    }

    /// `xy`: the batch's coordinates on the CPU (`B` vectors of `N*2`), `xyz`
    /// the same as a `(B, N, 2)` tensor, `feats` `(B, N, C)` or none.
    /// Returns the centroids (CPU and `(B, M, 2)`) and features `(B, M, C')`.
    pub fn forward(
        &self,
        xy: &[Vec<f32>],
        xyz: &Tensor,
        feats: Option<&Tensor>,
        train: bool,
    ) -> Result<(Vec<Vec<f32>>, Tensor, Tensor)> {
        let (b, n, _) = xyz.dims3()?;
        let (m, k) = (self.cfg.npoint, self.cfg.nsample);
        let dev = xyz.device();
        // Index work per sample, in parallel over the batch.
        let per: Vec<(Vec<usize>, Vec<f32>, Vec<usize>)> = xy
            .par_iter()
            .map(|pts| {
                let c = farthest_point_sample(pts, m);
                let cxy = gather_xy(pts, &c);
                let g = ball_query(pts, &cxy, self.cfg.radius, k);
                (c, cxy, g)
            })
            .collect();
        let mut centre_idx = Vec::with_capacity(b);
        let mut group_idx = Vec::with_capacity(b);
        let mut new_xy = Vec::with_capacity(b);
        for (c, cxy, g) in per {
            centre_idx.push(c);
            new_xy.push(cxy);
            group_idx.push(g);
        }
        let xyz_flat = xyz.reshape((b * n, 2))?;
        let new_xyz = xyz_flat
            .index_select(&index_tensor(&centre_idx, n, dev)?, 0)?
            .reshape((b, m, 2))?;
        let gidx = index_tensor(&group_idx, n, dev)?;
        let rel = xyz_flat
            .index_select(&gidx, 0)?
            .reshape((b, m, k, 2))?
            .broadcast_sub(&new_xyz.unsqueeze(2)?)?;
        let grouped = match feats {
            Some(f) => {
                let c = f.dim(2)?;
                let g = f
                    .reshape((b * n, c))?
                    .index_select(&gidx, 0)?
                    .reshape((b, m, k, c))?;
                Tensor::cat(&[&rel, &g], D::Minus1)?
            }
            None => rel,
        };
        let y = self.mlp.forward(&grouped, train)?.max(2)?;
        Ok((new_xy, new_xyz, y))
    }
}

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
        self.group_all.forward(&g, train)?.max(1)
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_points(n: usize, seed: u64) -> Vec<f32> {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..2 * n).map(|_| r.random_range(-2.0f32..2.0)).collect()
    }

    fn d2(xy: &[f32], i: usize, j: usize) -> f32 {
        let dx = xy[2 * i] - xy[2 * j];
        let dy = xy[2 * i + 1] - xy[2 * j + 1];
        dx * dx + dy * dy
    }

    #[test]
    fn fps_matches_brute_force() {
        for seed in 0..5 {
            let xy = random_points(200, seed);
            let got = farthest_point_sample(&xy, 40);
            // Reference: recompute min distances from scratch at every step.
            let mut chosen = vec![0usize];
            while chosen.len() < 40 {
                let mut best = (0, -1f32);
                for j in 0..200 {
                    let d = chosen
                        .iter()
                        .map(|&c| d2(&xy, j, c))
                        .fold(f32::INFINITY, f32::min);
                    if d > best.1 {
                        best = (j, d);
                    }
                }
                chosen.push(best.0);
            }
            assert_eq!(got, chosen, "seed {seed}");
            let mut u = got.clone();
            u.sort();
            u.dedup();
            assert_eq!(u.len(), 40, "FPS picks distinct points");
        }
    }

    #[test]
    fn ball_query_matches_brute_force() {
        for seed in 0..5 {
            let xy = random_points(300, seed + 10);
            let centres = gather_xy(&xy, &farthest_point_sample(&xy, 30));
            let (r, k) = (0.3f32, 8);
            let got = ball_query(&xy, &centres, r, k);
            assert_eq!(got.len(), 30 * k);
            for c in 0..30 {
                let inside: Vec<usize> = (0..300)
                    .filter(|&j| {
                        let dx = xy[2 * j] - centres[2 * c];
                        let dy = xy[2 * j + 1] - centres[2 * c + 1];
                        dx * dx + dy * dy < r * r
                    })
                    .collect();
                let mut want: Vec<usize> = inside.iter().copied().take(k).collect();
                let first = want[0];
                want.resize(k, first);
                assert_eq!(
                    &got[c * k..(c + 1) * k],
                    want.as_slice(),
                    "seed {seed} centre {c}"
                );
            }
        }
    }
}
