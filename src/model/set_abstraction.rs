//! PointNet++ set abstraction in 2D: farthest point sampling, ball query,
//! grouping and the shared MLP.
//!
//! Farthest point sampling and ball query are index computations done on the
//! CPU over the `(B, N, 2)` coordinates (no gradient flows through indices);
//! features are gathered with `index_select`, so gradients reach every MLP.
//! Layout is channel-last: features `(B, M, C)`, groups `(B, M, K, C)`.

use super::config::SaConfig;
use super::layers::BatchNorm;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Device, Layout, Result, Shape, Tensor, D};
use candle_nn::VarBuilder;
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

/// Max over axis 1 of a contiguous `(P, K, C)` f32 tensor -> `(P, C)`, whose
/// backward sends each gradient to the *first* maximal element, as torch's
/// `max_pool2d` in PointNet++. candle's generic `max` gives the full gradient
/// to every tied element, and ball-query padding creates exactly such ties
/// (repeated neighbours), which would multiply gradients.
struct GroupMax;

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<f32>()?[a..b]),
        None => candle_core::bail!("group max needs a contiguous tensor"),
    }
}

impl CustomOp1 for GroupMax {
    fn name(&self) -> &'static str {
        "group-max"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l)?;
        let (p, k, c) = l.shape().dims3()?;
        let mut out = vec![f32::NEG_INFINITY; p * c];
        out.par_chunks_mut(c.max(1))
            .enumerate()
            .for_each(|(i, dst)| {
                for j in 0..k {
                    let row = &x[(i * k + j) * c..][..c];
                    for (d, v) in dst.iter_mut().zip(row) {
                        if *v > *d {
                            *d = *v;
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((p, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            arg.apply_op2_no_bwd(&grad_res.contiguous()?, &GroupMaxBwd)?,
        ))
    }
}

struct GroupMaxBwd;

impl CustomOp2 for GroupMaxBwd {
    fn name(&self) -> &'static str {
        "group-max-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1)?;
        let g = f32_slice(s2, l2)?;
        let (p, k, c) = l1.shape().dims3()?;
        if g.len() != p * c {
            candle_core::bail!("group max backward: gradient shape mismatch");
        }
        let mut out = vec![0f32; p * k * c];
        out.par_chunks_mut((k * c).max(1))
            .enumerate()
            .for_each(|(i, dst)| {
                for ch in 0..c {
                    let mut best = 0;
                    let mut bv = f32::NEG_INFINITY;
                    for j in 0..k {
                        let v = x[(i * k + j) * c + ch];
                        if v > bv {
                            bv = v;
                            best = j;
                        }
                    }
                    dst[best * c + ch] = g[i * c + ch];
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((p, k, c))))
    }
}

/// Max over `axis` (1 or 2) of a channel-last tensor `(B, M, C)` or
/// `(B, M, K, C)`. On the CPU with torch's first-argmax gradient
/// ([`GroupMax`]); elsewhere candle's `max`.
pub fn group_max(x: &Tensor, axis: usize) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    if axis == 0 || axis + 1 >= dims.len() {
        candle_core::bail!("group_max over axis {axis} of {dims:?}");
    }
    if !x.device().is_cpu() || x.dtype() != candle_core::DType::F32 {
        return group_max_generic(x, axis);
    }
    let p: usize = dims[..axis].iter().product();
    let k = dims[axis];
    let c: usize = dims[axis + 1..].iter().product();
    let y = x.contiguous()?.reshape((p, k, c))?.apply_op1(GroupMax)?;
    let mut out = dims.clone();
    out.remove(axis);
    y.reshape(out)
}

/// [`group_max`] from generic (any-device) ops: the first maximal element
/// is selected by a detached one-hot mask (`eq(max) & cumsum == 1`), so the
/// gradient reaches only it, as on the CPU.
fn group_max_generic(x: &Tensor, axis: usize) -> Result<Tensor> {
    let m = x.max_keepdim(axis)?;
    let mask = x.broadcast_eq(&m)?.to_dtype(x.dtype())?;
    let c = mask.cumsum(axis)?;
    let first = mask
        .mul(&c.eq(&c.ones_like()?)?.to_dtype(x.dtype())?)?
        .detach();
    x.mul(&first)?.sum(axis)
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
        let y = group_max(&self.mlp.forward(&grouped, train)?, 2)?;
        Ok((new_xy, new_xyz, y))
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
    fn group_max_gradient_goes_to_the_first_maximum_only() {
        let dev = Device::Cpu;
        // (B=1, M=2, K=3, C=2) with ties in the first group
        let v = candle_core::Var::new(
            &[[
                [[1f32, 5.], [3., 5.], [3., 0.]],
                [[-1., 2.], [-2., 7.], [0., 1.]],
            ]],
            &dev,
        )
        .unwrap();
        let y = group_max(v.as_tensor(), 2).unwrap();
        assert_eq!(
            y.to_vec3::<f32>().unwrap(),
            vec![vec![vec![3., 5.], vec![0., 7.]]]
        );
        assert_eq!(
            y.to_vec3::<f32>().unwrap(),
            v.as_tensor().max(2).unwrap().to_vec3::<f32>().unwrap()
        );
        let w = Tensor::new(&[[[10f32, 20.], [30., 40.]]], &dev).unwrap();
        let g = (y * w).unwrap().sum_all().unwrap().backward().unwrap();
        let g: Vec<f32> = g.get(&v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        // ties (3 at k=1,2; 5 at k=0,1) credit only the first maximum
        assert_eq!(g, vec![0., 20., 10., 0., 0., 0., 0., 0., 0., 40., 30., 0.]);
        // the any-device formulation agrees in value and gradient
        let y2 = group_max_generic(v.as_tensor(), 2).unwrap();
        assert_eq!(
            y2.to_vec3::<f32>().unwrap(),
            vec![vec![vec![3., 5.], vec![0., 7.]]]
        );
        let w = Tensor::new(&[[[10f32, 20.], [30., 40.]]], &dev).unwrap();
        let g2 = (y2 * w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2: Vec<f32> = g2
            .get(&v)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(g2, g);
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
