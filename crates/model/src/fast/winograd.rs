//! Winograd F(2x2, 3x3) for the packed fp32 engine's 3x3, stride-1, pad-1
//! convolutions (every 3x3 conv of ResNet's BasicBlocks but the stride-2
//! first one of stages 2-4: about 90 % of ResNet-34's multiply-adds).
//!
//! The output is cut into 2x2 tiles; tile `t` reads the 4x4 input patch
//! around it. With `Bᵀ` (4x4), `G` (4x3) and `Aᵀ` (2x4) of Lavin and Gray
//! (2016), for every input channel `c` and output channel `o`:
//!
//! * weights, once at load time: `U = G g Gᵀ` (4x4 per `(c, o)`);
//! * input: `V = Bᵀ d B` per tile and channel (additions only);
//! * then for each of the 16 positions `ξ` of the 4x4 grid one GEMM
//!   `M_ξ (T x C_out) = V_ξ (T x C_in) . U_ξ (C_in x C_out)` on the packed
//!   kernel, where `T` = tiles;
//! * output: `Y = Aᵀ M A` (2x2 per tile), then `+ bias [+ R]` and ReLU.
//!
//! That is 16 multiply-adds per 2x2 outputs and `(c, o)` instead of 36:
//! 2.25x fewer. The transforms' coefficients are 0, ±1 and ±1/2, so the
//! result differs from the direct sum only by float rounding (tested within
//! 1e-5 of the output's scale against an f64 direct sum). Every output is computed the
//! same way wherever its tile lies in a batch, so a batch stays
//! bit-identical to single images.

use super::gemm::{self, AlignedBuf, Epilogue, OutPtr, PackedB, StridedRows, NR};
use rayon::prelude::*;

/// `1` runs the packed engine's 3x3 stride-1 convs as Winograd, `0` as the
/// direct im2col GEMM; unset (or anything else), [`enabled`] decides by the
/// CPU. Read when an inference conv is built, and per call by the training
/// convs (`fast::train`: forward and input gradient).
pub const WINOGRAD_ENV: &str = "FUSIONLOC_WINOGRAD";

/// Whether convs built now use Winograd where it applies: by default only
/// where the packed GEMM runs its AVX2 kernel. There, Winograd made
/// ResNet-34's 3x3 stride-1 convs at 128-512 channels 1.4-2.3x faster and
/// the whole model about 1.5x (at 64 channels it was faster in one run and
/// slower in another: docs/PERFORMANCE.md);
/// on AVX-512 an earlier, unchunked Winograd was slower than the direct
/// GEMM at every shape, and this one has not been measured there.
/// [`with_enabled`] on this thread overrides it.
pub fn enabled() -> bool {
    if let Some(on) = OVERRIDE.with(|o| o.get()) {
        return on;
    }
    match std::env::var(WINOGRAD_ENV).as_deref() {
        Ok("1") => true,
        Ok("0") => false,
        _ => gemm::kernel_name() == "AVX2 + FMA",
    }
}

thread_local! {
    static OVERRIDE: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Runs `f` with [`enabled`] answering `on` on this thread (tests and
/// benchmarks: both forms in one process, whatever the CPU or the
/// environment). Convs decide on the thread that builds or calls them.
pub fn with_enabled<T>(on: bool, f: impl FnOnce() -> T) -> T {
    super::with_override(&OVERRIDE, on, f)
}

/// Whether a conv of this shape runs as Winograd F(2x2, 3x3).
pub fn applies(k: usize, stride: usize, pad: usize) -> bool {
    k == 3 && stride == 1 && pad == 1
}

/// Tiles per rayon task in the input and output transforms.
const TILES_PER_TASK: usize = 16;

/// Transformed 3x3 weights: `U_ξ` for the 16 positions `ξ = 4 i + j` of
/// the 4x4 grid (`i` along the image's rows), each a packed
/// `(C_in, C_out)` matrix.
#[derive(Debug, Clone)]
pub struct WinogradWeights {
    u: Vec<PackedB>,
    cin: usize,
    cout: usize,
    /// `(C_out,)` zeros: the GEMMs' bias (the real bias is added after the
    /// output transform).
    zeros: Vec<f32>,
}

impl WinogradWeights {
    /// From the folded weights `kn`, row-major `(9 C_in, C_out)` with rows
    /// ordered `(kh, kw, c)` (the layout [`PackedB::new`] takes for the
    /// direct conv). `U` is computed in f64 and rounded once.
    pub fn new(kn: &[f32], cin: usize, cout: usize) -> Self {
        assert_eq!(kn.len(), 9 * cin * cout, "winograd: weight size");
        let mut u = vec![vec![0f32; cin * cout]; 16];
        for c in 0..cin {
            for o in 0..cout {
                let g = |kh: usize, kw: usize| kn[((kh * 3 + kw) * cin + c) * cout + o];
                for (xi, v) in transform_kernel(g).into_iter().enumerate() {
                    u[xi][c * cout + o] = v;
                }
            }
        }
        Self {
            u: u.iter().map(|m| PackedB::new(m, cin, cout)).collect(),
            cin,
            cout,
            zeros: vec![0.0; cout],
        }
    }

    /// From torch's `(C_out, C_in, 3, 3)` weights, packed in parallel with
    /// no intermediate copy (training: the weights change every step; the
    /// same `U` as [`Self::new`] gives for the same kernels).
    ///
    /// * `flipped = false`: the conv itself, `C_in -> C_out`;
    /// * `flipped = true`: its stride-1 input gradient, a conv of `dY` over
    ///   `C_out` channels into `C_in` with the kernel flipped in both axes
    ///   (`g[o -> c](kh, kw) = w[o, c, 2 - kh, 2 - kw]`), so the result's
    ///   `cin` is torch's `C_out`.
    ///
    /// Panics unless `w.len() == 9 * cout * cin`.
    pub fn from_torch(w: &[f32], cout: usize, cin: usize, flipped: bool) -> Self {
        assert_eq!(w.len(), 9 * cin * cout, "winograd: weight size");
        // the Winograd conv's own input and output channel counts
        let (rows, cols) = if flipped { (cout, cin) } else { (cin, cout) };
        let u = PackedB::many_from_fn(16, rows, cols, |j, n, panels| {
            for r in 0..rows {
                for q in 0..n {
                    let col = j * NR + q;
                    let taps = if flipped {
                        &w[(r * cin + col) * 9..][..9]
                    } else {
                        &w[(col * cin + r) * 9..][..9]
                    };
                    let g = |kh: usize, kw: usize| {
                        if flipped {
                            taps[8 - (kh * 3 + kw)]
                        } else {
                            taps[kh * 3 + kw]
                        }
                    };
                    for (p, v) in panels.iter_mut().zip(transform_kernel(g)) {
                        p[r * NR + q] = v;
                    }
                }
            }
        });
        Self {
            u,
            cin: rows,
            cout: cols,
            zeros: vec![0.0; cols],
        }
    }

    /// The direct weights back, `(9 C_in, C_out)` as [`Self::new`] takes
    /// them: `G` has rows `e0`, `e2` and two half-sums, so `g` follows from
    /// `U` exactly up to the f32 rounding of `U` (for re-packing in another
    /// engine).
    pub fn direct(&self) -> Vec<f32> {
        let (cin, cout) = (self.cin, self.cout);
        let u: Vec<Vec<f32>> = self.u.iter().map(PackedB::unpack).collect();
        let mut kn = vec![0f32; 9 * cin * cout];
        for c in 0..cin {
            for o in 0..cout {
                let at = |i: usize, j: usize| f64::from(u[4 * i + j][c * cout + o]);
                // t (4x3) from U = t Gᵀ: columns 0 and 2 are U's 0 and 3
                let mut t = [[0f64; 3]; 4];
                for (i, ti) in t.iter_mut().enumerate() {
                    ti[0] = at(i, 0);
                    ti[2] = at(i, 3);
                    ti[1] = 2.0 * at(i, 1) - ti[0] - ti[2];
                }
                // g from t = G g, the same way along the other axis
                for kw in 0..3 {
                    let g0 = t[0][kw];
                    let g2 = t[3][kw];
                    let g1 = 2.0 * t[1][kw] - g0 - g2;
                    for (kh, v) in [g0, g1, g2].into_iter().enumerate() {
                        kn[((kh * 3 + kw) * cin + c) * cout + o] = v as f32;
                    }
                }
            }
        }
        kn
    }
}

/// `U = G g Gᵀ` of one 3x3 kernel `g(kh, kw)` (4x4, row-major: `ξ = 4 i +
/// j`), in f64, rounded once.
#[inline]
#[allow(clippy::needless_range_loop)]
fn transform_kernel(g: impl Fn(usize, usize) -> f32) -> [f32; 16] {
    // t = G g (4x3)
    let mut t = [[0f64; 3]; 4];
    for kw in 0..3 {
        let (g0, g1, g2) = (
            f64::from(g(0, kw)),
            f64::from(g(1, kw)),
            f64::from(g(2, kw)),
        );
        t[0][kw] = g0;
        t[1][kw] = 0.5 * (g0 + g1 + g2);
        t[2][kw] = 0.5 * (g0 - g1 + g2);
        t[3][kw] = g2;
    }
    // U = t Gᵀ (4x4)
    let mut u = [0f32; 16];
    for (i, ti) in t.iter().enumerate() {
        let (a, b, e) = (ti[0], ti[1], ti[2]);
        let row = [a, 0.5 * (a + b + e), 0.5 * (a - b + e), e];
        for (j, v) in row.iter().enumerate() {
            u[4 * i + j] = *v as f32;
        }
    }
    u
}

/// `out (B, H, W, C_out) = conv3x3(x (B, H, W, C_in)) + bias [+ residual]
/// [ReLU]`, zero padding 1, stride 1, all NHWC and contiguous. Needs
/// [`gemm::available`] (AVX2 + FMA at least); panics on mismatched sizes
/// (checked by the conv layer).
pub fn conv3x3(
    x: &[f32],
    (b, h, w): (usize, usize, usize),
    wts: &WinogradWeights,
    epi: &Epilogue<'_>,
    out: &mut [f32],
) {
    assert!(gemm::available(), "winograd needs AVX-512F or AVX2 + FMA");
    let (c, k) = (wts.cin, wts.cout);
    assert_eq!(x.len(), b * h * w * c, "winograd: input size");
    assert_eq!(out.len(), b * h * w * k, "winograd: output size");
    assert_eq!(epi.bias.len(), k, "winograd: bias size");
    if let Some(r) = epi.residual {
        assert_eq!(r.len(), out.len(), "winograd: residual size");
    }
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let tiles = b * th * tw;
    if tiles == 0 {
        return;
    }
    let geo = Geometry { h, w, th, tw };

    // Tiles go through in chunks whose V and M stay cache-sized: at batch 8
    // the whole layer's V and M are tens of MiB, and the three passes over
    // them then wait on memory.
    let chunk = chunk_tiles(c, k).min(tiles);
    let mut v = AlignedBuf::recycled(chunk * 16 * c);
    let mut m = AlignedBuf::recycled(chunk * 16 * k);
    let zero_epi = Epilogue {
        bias: &wts.zeros,
        residual: None,
        relu: false,
    };
    let offs: Vec<usize> = (0..16).map(|xi| xi * k).collect();
    let optr = OutPtr(out.as_mut_ptr());
    let mut t0 = 0;
    while t0 < tiles {
        let n = chunk.min(tiles - t0);
        // V: (n, 16, C_in), tile-major
        v.as_mut_slice()[..n * 16 * c]
            .par_chunks_mut(TILES_PER_TASK * 16 * c)
            .enumerate()
            .for_each(|(task, part)| {
                for (i, dst) in part.chunks_exact_mut(16 * c).enumerate() {
                    let t = t0 + task * TILES_PER_TASK + i;
                    // SAFETY: `available()` was checked above (AVX2 + FMA).
                    unsafe { input_tile(x, c, &geo, t, dst) };
                }
            });
        // M_ξ = V_ξ . U_ξ: (n, 16, C_out), tile-major
        let rows: Vec<StridedRows<'_>> = (0..16)
            .map(|xi| StridedRows {
                x: v.as_slice(),
                rows: n,
                depth: c,
                ld: 16 * c,
                off: xi * c,
            })
            .collect();
        gemm::gemm_many(&rows, &wts.u, &offs, &zero_epi, m.as_mut_slice(), 16 * k);
        let ms = m.as_slice();
        (0..n.div_ceil(TILES_PER_TASK))
            .into_par_iter()
            .for_each(|task| {
                let i1 = n.min((task + 1) * TILES_PER_TASK);
                for i in task * TILES_PER_TASK..i1 {
                    // SAFETY: `available()` was checked above; tile `t0 + i`
                    // writes only its own (at most 2x2) output pixels, inside `out`.
                    unsafe { output_tile(&ms[i * 16 * k..][..16 * k], k, &geo, t0 + i, epi, optr) };
                }
            });
        t0 += n;
    }
}

/// Tiles per chunk for `C_in = c`, `C_out = k`: V and M together about
/// [`CHUNK_FLOATS`], a multiple of the GEMM's 14-row tile, at least 56.
fn chunk_tiles(c: usize, k: usize) -> usize {
    let t = CHUNK_FLOATS / (16 * (c + k));
    (t / gemm::MR * gemm::MR).max(4 * gemm::MR)
}

/// V + M floats per chunk (1 MiB). Measured on the AVX2 VM (L2 512 KiB per
/// core), inference: the 512-channel 8 px conv at batch 8 took 8.6 ms at
/// 1 MiB against 9.4-9.9 ms with the whole layer at once, the batch-1 convs
/// alike within the noise; in a build that also ran the training convs as
/// Winograd, their 3x3 64 -> 64 conv at 64 px, batch 8, took 130-150 ms
/// unchunked, 57-63 ms at 1 MiB, 62-75 ms at 4 MiB, 62-66 ms at 256 KiB.
const CHUNK_FLOATS: usize = 1 << 18;

/// Sizes shared by the transforms.
struct Geometry {
    h: usize,
    w: usize,
    th: usize,
    tw: usize,
}

impl Geometry {
    /// `(image, tile row, tile column)` of tile `t`.
    fn tile(&self, t: usize) -> (usize, usize, usize) {
        (
            t / (self.th * self.tw),
            (t / self.tw) % self.th,
            t % self.tw,
        )
    }
}

/// `V = Bᵀ d B` for tile `t` and every channel, into `dst (16, C)`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn input_tile(x: &[f32], c: usize, g: &Geometry, t: usize, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let (bi, ty, tx) = g.tile(t);
    // the 16 patch pixels' channel runs, None outside the image
    let mut src: [Option<&[f32]>; 16] = [None; 16];
    for i in 0..4 {
        let iy = (2 * ty + i) as isize - 1;
        if iy < 0 || iy >= g.h as isize {
            continue;
        }
        for j in 0..4 {
            let ix = (2 * tx + j) as isize - 1;
            if ix < 0 || ix >= g.w as isize {
                continue;
            }
            let p = (bi * g.h + iy as usize) * g.w + ix as usize;
            src[4 * i + j] = Some(&x[p * c..][..c]);
        }
    }
    let dp = dst.as_mut_ptr();
    let mut c0 = 0;
    while c0 + 8 <= c {
        let mut d = [_mm256_setzero_ps(); 16];
        for (dv, s) in d.iter_mut().zip(&src) {
            if let Some(s) = s {
                *dv = _mm256_loadu_ps(s.as_ptr().add(c0));
            }
        }
        let v = transform_in(d, |a, b| _mm256_add_ps(a, b), |a, b| _mm256_sub_ps(a, b));
        for (xi, vv) in v.iter().enumerate() {
            _mm256_storeu_ps(dp.add(xi * c + c0), *vv);
        }
        c0 += 8;
    }
    for cc in c0..c {
        let mut d = [0f32; 16];
        for (dv, s) in d.iter_mut().zip(&src) {
            if let Some(s) = s {
                *dv = s[cc];
            }
        }
        let v = transform_in(d, |a, b| a + b, |a, b| a - b);
        for (xi, vv) in v.iter().enumerate() {
            dst[xi * c + cc] = *vv;
        }
    }
}

/// `Bᵀ d B` on a 4x4 patch `d` (row-major), for any lane type.
#[inline(always)]
fn transform_in<T: Copy>(d: [T; 16], add: impl Fn(T, T) -> T, sub: impl Fn(T, T) -> T) -> [T; 16] {
    // q = Bᵀ d, row by row
    let mut q = d;
    for j in 0..4 {
        let (d0, d1, d2, d3) = (d[j], d[4 + j], d[8 + j], d[12 + j]);
        q[j] = sub(d0, d2);
        q[4 + j] = add(d1, d2);
        q[8 + j] = sub(d2, d1);
        q[12 + j] = sub(d1, d3);
    }
    // v = q B, column by column
    let mut v = q;
    for i in 0..4 {
        let (q0, q1, q2, q3) = (q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3]);
        v[4 * i] = sub(q0, q2);
        v[4 * i + 1] = add(q1, q2);
        v[4 * i + 2] = sub(q2, q1);
        v[4 * i + 3] = sub(q1, q3);
    }
    v
}

/// `Aᵀ M A` on a 4x4 grid `m` (row-major) -> the 2x2 outputs, row-major.
#[inline(always)]
fn transform_out<T: Copy>(m: [T; 16], add: impl Fn(T, T) -> T, sub: impl Fn(T, T) -> T) -> [T; 4] {
    // z = Aᵀ m (2x4)
    let mut z = [m[0]; 8];
    for j in 0..4 {
        let (m0, m1, m2, m3) = (m[j], m[4 + j], m[8 + j], m[12 + j]);
        z[j] = add(add(m0, m1), m2);
        z[4 + j] = sub(sub(m1, m2), m3);
    }
    // y = z A (2x2)
    let mut y = [m[0]; 4];
    for r in 0..2 {
        let (z0, z1, z2, z3) = (z[4 * r], z[4 * r + 1], z[4 * r + 2], z[4 * r + 3]);
        y[2 * r] = add(add(z0, z1), z2);
        y[2 * r + 1] = sub(sub(z1, z2), z3);
    }
    y
}

/// `Y = Aᵀ M A` for tile `t` from `m (16, C_out)`, then the epilogue, into
/// the tile's output pixels that lie inside the image.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_tile(
    m: &[f32],
    k: usize,
    g: &Geometry,
    t: usize,
    epi: &Epilogue<'_>,
    out: OutPtr,
) {
    use std::arch::x86_64::*;
    let (bi, ty, tx) = g.tile(t);
    // output pixel index of each of the 2x2, None outside the image
    let mut px: [Option<usize>; 4] = [None; 4];
    for r in 0..2 {
        for s in 0..2 {
            let (oy, ox) = (2 * ty + r, 2 * tx + s);
            if oy < g.h && ox < g.w {
                px[2 * r + s] = Some((bi * g.h + oy) * g.w + ox);
            }
        }
    }
    let mp = m.as_ptr();
    let zero = _mm256_setzero_ps();
    let mut k0 = 0;
    while k0 + 8 <= k {
        let mut mv = [zero; 16];
        for (xi, v) in mv.iter_mut().enumerate() {
            *v = _mm256_loadu_ps(mp.add(xi * k + k0));
        }
        let y = transform_out(mv, |a, b| _mm256_add_ps(a, b), |a, b| _mm256_sub_ps(a, b));
        let bias = _mm256_loadu_ps(epi.bias.as_ptr().add(k0));
        for (yv, p) in y.iter().zip(&px) {
            let Some(p) = p else { continue };
            let off = p * k + k0;
            let mut v = _mm256_add_ps(*yv, bias);
            if let Some(res) = epi.residual {
                v = _mm256_add_ps(v, _mm256_loadu_ps(res.as_ptr().add(off)));
            }
            if epi.relu {
                v = _mm256_max_ps(v, zero);
            }
            _mm256_storeu_ps(out.at(off), v);
        }
        k0 += 8;
    }
    for kk in k0..k {
        let mut mv = [0f32; 16];
        for (xi, v) in mv.iter_mut().enumerate() {
            *v = m[xi * k + kk];
        }
        let y = transform_out(mv, |a, b| a + b, |a, b| a - b);
        for (yv, p) in y.iter().zip(&px) {
            let Some(p) = p else { continue };
            let off = p * k + kk;
            let mut v = *yv + epi.bias[kk];
            if let Some(res) = epi.residual {
                v += res[off];
            }
            // `_mm256_max_ps(v, 0)`'s result for NaN and -0.0 too
            if epi.relu {
                v = if v > 0.0 { v } else { 0.0 };
            }
            *out.at(off) = v;
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn input_tile(_: &[f32], _: usize, _: &Geometry, _: usize, _: &mut [f32]) {
    unreachable!("winograd needs x86-64")
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn output_tile(_: &[f32], _: usize, _: &Geometry, _: usize, _: &Epilogue<'_>, _: OutPtr) {
    unreachable!("winograd needs x86-64")
}

#[cfg(test)]
mod tests {
    use super::super::gemm::ImageRows;
    use super::super::test_support::{pseudo, reference};
    use super::*;

    /// Odd and even sizes, channel counts off the 8-lane width, a batch:
    /// Winograd against the direct sum within 1e-5 of the output's scale,
    /// with and without the epilogue's residual and ReLU.
    #[test]
    fn winograd_matches_the_direct_conv_on_ragged_shapes() {
        if !gemm::available() {
            eprintln!("no AVX-512F or AVX2: Winograd not tested on this CPU");
            return;
        }
        for (i, &(b, h, w, c, k)) in [
            (1, 5, 7, 3, 5),
            (2, 8, 8, 16, 32),
            (1, 13, 10, 37, 20),
            (3, 2, 3, 8, 9),
        ]
        .iter()
        .enumerate()
        {
            let x = pseudo(b * h * w * c, i as u32);
            let kn = pseudo(9 * c * k, 50 + i as u32);
            let bias = pseudo(k, 90 + i as u32);
            let res = pseudo(b * h * w * k, 120 + i as u32);
            let wts = WinogradWeights::new(&kn, c, k);
            let rows = ImageRows {
                x: &x,
                b,
                h,
                w,
                c,
                k: 3,
                stride: 1,
                pad: 1,
            };
            for (residual, relu) in [(None, false), (Some(&res[..]), true)] {
                let epi = Epilogue {
                    bias: &bias,
                    residual,
                    relu,
                };
                let mut got = vec![f32::NAN; b * h * w * k];
                conv3x3(&x, (b, h, w), &wts, &epi, &mut got);
                // the direct conv: im2col rows times the (9 C_in, C_out) weights, summed in f64
                let want = reference(&rows, &kn, k, &epi, <[f32]>::to_vec);
                let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
                for (j, (g, r)) in got.iter().zip(&want).enumerate() {
                    assert!((g - r).abs() <= 1e-5 * scale, "case {i} at {j}: {g} vs {r}");
                }
            }
        }
    }

    #[test]
    fn winograd_weights_give_the_direct_weights_back() {
        let (c, k) = (5, 7);
        let kn = pseudo(9 * c * k, 3);
        let back = WinogradWeights::new(&kn, c, k).direct();
        for (a, b) in back.iter().zip(&kn) {
            assert!((a - b).abs() <= 1e-6, "{a} vs {b}");
        }
    }

    /// Training's packing straight from torch's layout gives the same `U`
    /// bits as [`WinogradWeights::new`] on the re-laid-out kernels, for the
    /// conv and (flipped) for its input gradient; channel counts span
    /// partial panels.
    #[test]
    fn winograd_weights_from_torch_layout_match_the_folded_layout() {
        for (cout, cin) in [(5, 3), (33, 40), (64, 70)] {
            let w = pseudo(cout * cin * 9, (cout + cin) as u32);
            // (9 C_in, C_out), rows (kh, kw, c): the conv itself
            let mut kn = vec![0f32; 9 * cin * cout];
            // (9 C_out, C_in), rows (kh, kw, o): the flipped kernel
            let mut flip = vec![0f32; 9 * cin * cout];
            for o in 0..cout {
                for c in 0..cin {
                    for t in 0..9 {
                        let v = w[(o * cin + c) * 9 + t];
                        kn[(t * cin + c) * cout + o] = v;
                        flip[((8 - t) * cout + o) * cin + c] = v;
                    }
                }
            }
            for (flipped, want) in [
                (false, WinogradWeights::new(&kn, cin, cout)),
                (true, WinogradWeights::new(&flip, cout, cin)),
            ] {
                let got = WinogradWeights::from_torch(&w, cout, cin, flipped);
                assert_eq!((got.cin, got.cout), (want.cin, want.cout));
                for (xi, (a, b)) in got.u.iter().zip(&want.u).enumerate() {
                    assert_eq!(
                        a.unpack(),
                        b.unpack(),
                        "{cout}x{cin} flipped {flipped} ξ {xi}"
                    );
                }
            }
        }
    }

    /// A batch gives the same bits as its images one at a time.
    #[test]
    fn winograd_batch_is_bit_identical_to_single_images() {
        if !gemm::available() {
            return;
        }
        let (b, h, w, c, k) = (3, 6, 9, 16, 24);
        let x = pseudo(b * h * w * c, 7);
        let wts = WinogradWeights::new(&pseudo(9 * c * k, 8), c, k);
        let bias = pseudo(k, 9);
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            relu: true,
        };
        let mut all = vec![0f32; b * h * w * k];
        conv3x3(&x, (b, h, w), &wts, &epi, &mut all);
        let per = h * w;
        for bi in 0..b {
            let mut one = vec![0f32; per * k];
            conv3x3(
                &x[bi * per * c..][..per * c],
                (1, h, w),
                &wts,
                &epi,
                &mut one,
            );
            assert_eq!(&all[bi * per * k..][..per * k], &one[..], "image {bi}");
        }
    }
}
