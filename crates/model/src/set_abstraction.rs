//! PointNet++ set abstraction in 2D: farthest point sampling, ball query,
//! grouping and the shared MLP.
//!
//! Farthest point sampling and ball query are index computations done on the
//! CPU over the `(B, N, 2)` coordinates (no gradient flows through indices);
//! on the CPU the grouping is one gather op with a scatter-add backward
//! ([`GroupGather`]), elsewhere `index_select`; gradients reach every MLP.
//! Layout is channel-last: features `(B, M, C)`, groups `(B, M, K, C)`.

use super::config::SaConfig;
use super::layers::BatchNorm;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, Device, Layout, Result, Shape, Tensor, D};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use std::sync::Arc;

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

/// Row indices of one set-abstraction layer's groups over the batch's
/// flattened `(B·N, ·)` rows, batch-major: `rows[(b·M + m)·K + k]` is
/// neighbour `k` of centre `m` of sample `b` (a row in `b·N..(b+1)·N`),
/// `centres[b·M + m]` that centre's row.
#[derive(Debug)]
struct GroupIndex {
    b: usize,
    n: usize,
    m: usize,
    k: usize,
    rows: Vec<u32>,
    centres: Vec<u32>,
}

impl GroupIndex {
    /// From per-sample indices (`group_idx[b]`: `M·K` point indices in
    /// `0..N`, `centre_idx[b]`: `M`).
    fn new(
        group_idx: &[Vec<usize>],
        centre_idx: &[Vec<usize>],
        n: usize,
        m: usize,
        k: usize,
    ) -> Result<Self> {
        let b = group_idx.len();
        if centre_idx.len() != b
            || group_idx.iter().any(|g| g.len() != m * k)
            || centre_idx.iter().any(|c| c.len() != m)
            || group_idx
                .iter()
                .chain(centre_idx)
                .flatten()
                .any(|&i| i >= n)
            || b * n > u32::MAX as usize
        {
            candle_core::bail!("group index: inconsistent indices for B={b} N={n} M={m} K={k}");
        }
        let flat = |v: &[Vec<usize>]| -> Vec<u32> {
            v.iter()
                .enumerate()
                .flat_map(|(bi, v)| v.iter().map(move |&i| (bi * n + i) as u32))
                .collect()
        };
        Ok(Self {
            b,
            n,
            m,
            k,
            rows: flat(group_idx),
            centres: flat(centre_idx),
        })
    }

    /// Rows of the grouped output `(B·M·K)`.
    fn out_rows(&self) -> usize {
        self.b * self.m * self.k
    }

    /// The grouped `(B·M·K, 2 + C)` rows: `xy[row] - xy[centre]` then
    /// `feats[row]` (`xy` `(B·N, 2)`, `feats` `(B·N, C)`, both row-major).
    fn gather(&self, xy: &[f32], feats: Option<(&[f32], usize)>) -> Vec<f32> {
        let c = feats.map_or(0, |f| f.1);
        let w = 2 + c;
        let (mk, k) = (self.m * self.k, self.k);
        let mut out = vec![0f32; self.out_rows() * w];
        if mk == 0 || w == 0 {
            return out;
        }
        out.par_chunks_mut(mk * w)
            .enumerate()
            .for_each(|(bi, dst)| {
                let rows = &self.rows[bi * mk..][..mk];
                let centres = &self.centres[bi * self.m..][..self.m];
                for (r, (d, &src)) in dst.chunks_exact_mut(w).zip(rows).enumerate() {
                    let (s, ctr) = (src as usize, centres[r / k] as usize);
                    d[0] = xy[2 * s] - xy[2 * ctr];
                    d[1] = xy[2 * s + 1] - xy[2 * ctr + 1];
                    if let Some((f, c)) = feats {
                        d[2..].copy_from_slice(&f[s * c..][..c]);
                    }
                }
            });
        out
    }

    /// Backward of [`Self::gather`] for the features: `(B·N, C)`, each
    /// row the sum of the gradient rows (columns `2..2+C` of `grad`
    /// `(B·M·K, 2+C)`) that gathered it, summed in group order.
    fn scatter_feats(&self, grad: &[f32], c: usize) -> Vec<f32> {
        let w = 2 + c;
        let mk = self.m * self.k;
        let mut out = vec![0f32; self.b * self.n * c];
        if c == 0 || self.n == 0 {
            return out;
        }
        out.par_chunks_mut(self.n * c)
            .enumerate()
            .for_each(|(bi, dst)| {
                let base = bi * self.n;
                let rows = &self.rows[bi * mk..][..mk];
                let g = &grad[bi * mk * w..][..mk * w];
                for (gr, &src) in g.chunks_exact(w).zip(rows) {
                    let d = &mut dst[(src as usize - base) * c..][..c];
                    for (a, v) in d.iter_mut().zip(&gr[2..]) {
                        *a += *v;
                    }
                }
            });
        out
    }

    /// Backward of [`Self::gather`] for the coordinates: `(B·N, 2)`, `+g`
    /// at each gathered row and `-g` at its centre.
    fn scatter_xy(&self, grad: &[f32], w: usize) -> Vec<f32> {
        let (mk, k) = (self.m * self.k, self.k);
        let mut out = vec![0f32; self.b * self.n * 2];
        if self.n == 0 {
            return out;
        }
        out.par_chunks_mut(self.n * 2)
            .enumerate()
            .for_each(|(bi, dst)| {
                let base = bi * self.n;
                let rows = &self.rows[bi * mk..][..mk];
                let centres = &self.centres[bi * self.m..][..self.m];
                let g = &grad[bi * mk * w..][..mk * w];
                for (r, (gr, &src)) in g.chunks_exact(w).zip(rows).enumerate() {
                    let (s, ctr) = (src as usize - base, centres[r / k] as usize - base);
                    dst[2 * s] += gr[0];
                    dst[2 * s + 1] += gr[1];
                    dst[2 * ctr] -= gr[0];
                    dst[2 * ctr + 1] -= gr[1];
                }
            });
        out
    }
}

/// The grouping of a set-abstraction layer as one op: `(B·N, 2)`
/// coordinates (and `(B·N, C)` features) -> `(B·M·K, 2 + C)` rows of
/// relative coordinates and features, with a scatter-add backward. Replaces
/// two `index_select`s, a broadcast subtraction and a concatenation (and
/// their backward chains) on the CPU.
struct GroupGather(Arc<GroupIndex>);

/// Backward of [`GroupGather`]: the gradient `(B·M·K, 2 + C)` scattered to
/// the coordinates (`feats: None`) or to the `C` feature channels.
struct GroupScatter {
    index: Arc<GroupIndex>,
    feats: Option<usize>,
}

fn check_rows(idx: &GroupIndex, l: &Layout, w: usize, what: &str) -> Result<()> {
    let (r, c) = l.shape().dims2()?;
    if r != idx.b * idx.n || c != w {
        candle_core::bail!(
            "group gather: {what} has shape {:?}, want ({}, {w})",
            l.shape(),
            idx.b * idx.n
        );
    }
    Ok(())
}

impl CustomOp1 for GroupGather {
    fn name(&self) -> &'static str {
        "group-gather"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        check_rows(&self.0, l, 2, "xy")?;
        let out = self.0.gather(f32_slice(s, l)?, None);
        Ok((CpuStorage::F32(out), Shape::from((self.0.out_rows(), 2))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        if !arg.track_op() {
            return Ok(None);
        }
        let op = GroupScatter {
            index: self.0.clone(),
            feats: None,
        };
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&op)?))
    }
}

impl CustomOp2 for GroupGather {
    fn name(&self) -> &'static str {
        "group-gather"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        check_rows(&self.0, l1, 2, "xy")?;
        let c = l2.shape().dims2()?.1;
        check_rows(&self.0, l2, c, "features")?;
        let out = self
            .0
            .gather(f32_slice(s1, l1)?, Some((f32_slice(s2, l2)?, c)));
        Ok((
            CpuStorage::F32(out),
            Shape::from((self.0.out_rows(), 2 + c)),
        ))
    }

    fn bwd(
        &self,
        xy: &Tensor,
        feats: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = grad_res.contiguous()?;
        let gxy = if xy.track_op() {
            let op = GroupScatter {
                index: self.0.clone(),
                feats: None,
            };
            Some(g.apply_op1_no_bwd(&op)?)
        } else {
            None
        };
        let gf = if feats.track_op() {
            let op = GroupScatter {
                index: self.0.clone(),
                feats: Some(feats.dim(1)?),
            };
            Some(g.apply_op1_no_bwd(&op)?)
        } else {
            None
        };
        Ok((gxy, gf))
    }
}

impl CustomOp1 for GroupScatter {
    fn name(&self) -> &'static str {
        "group-scatter"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s, l)?;
        let (r, w) = l.shape().dims2()?;
        let c = self.feats.unwrap_or(w.saturating_sub(2));
        if r != self.index.out_rows() || w != 2 + c {
            candle_core::bail!("group scatter: gradient shape {:?} mismatch", l.shape());
        }
        let rows = self.index.b * self.index.n;
        Ok(match self.feats {
            Some(c) => (
                CpuStorage::F32(self.index.scatter_feats(g, c)),
                Shape::from((rows, c)),
            ),
            None => (
                CpuStorage::F32(self.index.scatter_xy(g, w)),
                Shape::from((rows, 2)),
            ),
        })
    }
}

/// The grouped rows of a set-abstraction layer, `(B·M·K, 2 + C)`: for
/// neighbour `k` of centre `m` of sample `b`, the neighbour's coordinates
/// relative to the centre, then its `C` features (none when `feats` is
/// `None`). `xy` `(B·N, 2)`, `feats` `(B·N, C)`; `centre_idx[b]` (`M`) and
/// `group_idx[b]` (`M·K`) index the sample's `N` points; `nmk` = `(N, M, K)`.
/// One [`GroupGather`] op on the CPU; elsewhere [`group_points_reference`].
fn group_points(
    xy: &Tensor,
    feats: Option<&Tensor>,
    centre_idx: &[Vec<usize>],
    group_idx: &[Vec<usize>],
    nmk: (usize, usize, usize),
) -> Result<Tensor> {
    let f32_cpu = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32;
    if !f32_cpu(xy) || !feats.is_none_or(f32_cpu) {
        return group_points_reference(xy, feats, centre_idx, group_idx, nmk);
    }
    let (n, m, k) = nmk;
    let op = GroupGather(Arc::new(GroupIndex::new(group_idx, centre_idx, n, m, k)?));
    let xy = xy.contiguous()?;
    match feats {
        Some(f) => xy.apply_op2(&f.contiguous()?, op),
        None => xy.apply_op1(op),
    }
}

/// [`group_points`] from generic (any-device) ops: `index_select` of the
/// coordinates, centres and features, a broadcast subtraction and a
/// concatenation; the reference the CPU op is tested against.
fn group_points_reference(
    xy: &Tensor,
    feats: Option<&Tensor>,
    centre_idx: &[Vec<usize>],
    group_idx: &[Vec<usize>],
    (n, m, k): (usize, usize, usize),
) -> Result<Tensor> {
    let dev = xy.device();
    let b = group_idx.len();
    let centres = xy
        .index_select(&index_tensor(centre_idx, n, dev)?, 0)?
        .reshape((b, m, 1, 2))?;
    let gidx = index_tensor(group_idx, n, dev)?;
    let rel = xy
        .index_select(&gidx, 0)?
        .reshape((b, m, k, 2))?
        .broadcast_sub(&centres)?
        .reshape((b * m * k, 2))?;
    match feats {
        Some(f) => Tensor::cat(&[&rel, &f.index_select(&gidx, 0)?], D::Minus1),
        None => Ok(rel),
    }
}

/// Elements per rayon task of the element-wise ops below.
const ELEMWISE_CHUNK: usize = 1 << 14;

/// ReLU as one op whose backward is one pass, `grad * (x >= 0)` (candle's
/// own convention at 0), instead of candle's chain of five element-wise
/// ops (`zeros_like`, `ge`, `to_dtype`, `mul`, ...). f32 on the CPU.
struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "relu-fast"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l)?;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ELEMWISE_CHUNK)
            .zip(x.par_chunks(ELEMWISE_CHUNK))
            .for_each(|(d, x)| {
                for (d, v) in d.iter_mut().zip(x) {
                    *d = v.max(0.0);
                }
            });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            arg.apply_op2_no_bwd(&grad_res.contiguous()?, &ReluBwd)?,
        ))
    }
}

struct ReluBwd;

impl CustomOp2 for ReluBwd {
    fn name(&self) -> &'static str {
        "relu-fast-bwd"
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
        if x.len() != g.len() {
            candle_core::bail!("relu backward: gradient shape mismatch");
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(ELEMWISE_CHUNK)
            .zip(
                x.par_chunks(ELEMWISE_CHUNK)
                    .zip(g.par_chunks(ELEMWISE_CHUNK)),
            )
            .for_each(|(d, (x, g))| {
                for ((d, x), g) in d.iter_mut().zip(x).zip(g) {
                    *d = if *x >= 0.0 { *g } else { 0.0 };
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// ReLU: [`Relu`] for f32 on the CPU, candle's `relu` elsewhere.
fn relu(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(Relu)
    } else {
        x.relu()
    }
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
            let z = y.matmul(&w.t()?)?;
            // in training on the CPU kernels ReLU is fused into batch norm
            // (no pass of its own, the mask recomputed in backward)
            y = if train && bn.fuses_relu(&z, 1) {
                bn.forward_axis_relu(&z, 1, true)?
            } else {
                relu(&bn.forward_axis(&z, 1, train)?)?
            };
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
        let xyz_flat = xyz.reshape((b * n, 2))?.contiguous()?;
        let new_xyz = xyz_flat
            .index_select(&index_tensor(&centre_idx, n, dev)?, 0)?
            .reshape((b, m, 2))?;
        let feats_flat = match feats {
            Some(f) => {
                let c = f.dim(2)?;
                Some(f.reshape((b * n, c))?)
            }
            None => None,
        };
        let grouped = group_points(
            &xyz_flat,
            feats_flat.as_ref(),
            &centre_idx,
            &group_idx,
            (n, m, k),
        )?;
        let y = self.mlp.forward(&grouped, train)?;
        let cout = y.dim(1)?;
        let y = group_max(&y.reshape((b, m, k, cout))?, 2)?;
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

    fn random_tensor(shape: &[usize], seed: u64) -> Tensor {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn assert_close(got: &Tensor, want: &Tensor, what: &str) {
        assert_eq!(got.dims(), want.dims(), "{what}: shape");
        let g: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
        let w: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        let scale = w.iter().fold(0f32, |a, v| a.max(v.abs())).max(1e-12);
        for (i, (a, b)) in g.iter().zip(&w).enumerate() {
            assert!(
                (a - b).abs() <= 1e-5 * scale,
                "{what}[{i}]: {a} vs {b} (scale {scale})"
            );
        }
    }

    /// Per-sample FPS centres and ball-query groups, as `SetAbstraction`.
    fn sample_groups(
        xy: &[Vec<f32>],
        m: usize,
        r: f32,
        k: usize,
    ) -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
        xy.iter()
            .map(|p| {
                let c = farthest_point_sample(p, m);
                let g = ball_query(p, &gather_xy(p, &c), r, k);
                (c, g)
            })
            .unzip()
    }

    #[test]
    fn group_gather_matches_index_select_in_value_and_gradient() {
        let (b, n, m, k) = (3, 150, 40, 8);
        for (seed, c) in [(0u64, 0usize), (1, 5), (2, 16)] {
            let xy_t = (random_tensor(&[b * n, 2], seed) * 2.0).unwrap();
            let xy_cpu: Vec<Vec<f32>> = xy_t.reshape((b, n * 2)).unwrap().to_vec2().unwrap();
            let (centres, groups) = sample_groups(&xy_cpu, m, 0.5, k);
            let xy = candle_core::Var::from_tensor(&xy_t).unwrap();
            let feats = candle_core::Var::from_tensor(&random_tensor(&[b * n, c.max(1)], seed + 7))
                .unwrap();
            let f = (c > 0).then(|| feats.as_tensor());
            let got = group_points(xy.as_tensor(), f, &centres, &groups, (n, m, k)).unwrap();
            let want =
                group_points_reference(xy.as_tensor(), f, &centres, &groups, (n, m, k)).unwrap();
            assert_close(&got, &want, "grouped values");
            let w = random_tensor(got.dims(), seed + 100);
            let gg = (&got * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let gw = (&want * &w).unwrap().sum_all().unwrap().backward().unwrap();
            assert_close(gg.get(&xy).unwrap(), gw.get(&xy).unwrap(), "xy gradient");
            if c > 0 {
                assert_close(
                    gg.get(&feats).unwrap(),
                    gw.get(&feats).unwrap(),
                    "feature gradient",
                );
            }
        }
    }

    #[test]
    fn group_gather_skips_gradients_of_untracked_inputs() {
        let (b, n, m, k) = (2, 60, 10, 4);
        let xy_t = random_tensor(&[b * n, 2], 3);
        let xy_cpu: Vec<Vec<f32>> = xy_t.reshape((b, n * 2)).unwrap().to_vec2().unwrap();
        let (centres, groups) = sample_groups(&xy_cpu, m, 0.8, k);
        let feats = candle_core::Var::from_tensor(&random_tensor(&[b * n, 3], 4)).unwrap();
        let got =
            group_points(&xy_t, Some(feats.as_tensor()), &centres, &groups, (n, m, k)).unwrap();
        let want =
            group_points_reference(&xy_t, Some(feats.as_tensor()), &centres, &groups, (n, m, k))
                .unwrap();
        let w = random_tensor(got.dims(), 5);
        let gg = (&got * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gw = (&want * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(gg.get(&xy_t).is_none());
        assert_close(
            gg.get(&feats).unwrap(),
            gw.get(&feats).unwrap(),
            "feature gradient",
        );
    }

    #[test]
    fn fast_relu_matches_candle_relu_in_value_and_gradient() {
        let x = candle_core::Var::from_tensor(&random_tensor(&[70_000], 9)).unwrap();
        let w = random_tensor(&[70_000], 10);
        let got = relu(x.as_tensor()).unwrap();
        let want = x.as_tensor().relu().unwrap();
        assert_close(&got, &want, "relu values");
        let gg = (&got * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gw = (&want * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert_close(gg.get(&x).unwrap(), gw.get(&x).unwrap(), "relu gradient");
    }

    #[test]
    fn group_max_matches_candle_max_on_random_input() {
        // Random values have no ties, so candle's max and its gradient are a
        // reference for the custom op in both directions.
        let x = candle_core::Var::from_tensor(&random_tensor(&[4, 30, 8, 20], 11)).unwrap();
        let w = random_tensor(&[4, 30, 20], 12);
        let got = group_max(x.as_tensor(), 2).unwrap();
        let want = x.as_tensor().max(2).unwrap();
        assert_close(&got, &want, "max values");
        let gg = (&got * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gw = (&want * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert_close(gg.get(&x).unwrap(), gw.get(&x).unwrap(), "max gradient");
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
