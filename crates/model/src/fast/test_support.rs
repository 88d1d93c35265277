//! Test scaffolding shared by the fp32 ([`super::gemm`]) and bf16
//! ([`super::amx`]) GEMM tests: pseudo-random data, the ragged shape cases
//! and a scalar reference with the epilogue applied.

use super::gemm::{Epilogue, ImageRows, RowSource};

/// Deterministic values in `[-1, 1)` (xorshift32).
pub fn pseudo(len: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
    (0..len)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s % 2000) as f32 / 1000.0 - 1.0
        })
        .collect()
}

/// `(b, h, w, c, k, stride, pad, n)`: an NHWC image batch, a square `k x k`
/// conv over it, and `N` output columns.
pub type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

/// Ragged M (not a multiple of 14 or 112), K over several slices and not a
/// multiple of 256, N with a partial panel and a partial half-panel.
pub const RAGGED: [Case; 5] = [
    (1, 9, 7, 3, 7, 2, 3, 20),
    (2, 11, 13, 37, 3, 1, 1, 48),
    (1, 12, 12, 5, 3, 2, 1, 7),
    (3, 6, 5, 130, 1, 2, 0, 64),
    (1, 17, 15, 64, 3, 1, 1, 70),
];

/// Scalar reference for `C = A . B + bias [+ R] [ReLU]`: `map` is applied
/// to `B` and to each gathered row of `A` before the products are summed in
/// f64.
pub fn reference(
    a: &impl RowSource,
    w: &[f32],
    n: usize,
    epi: &Epilogue<'_>,
    map: impl Fn(&[f32]) -> Vec<f32>,
) -> Vec<f32> {
    let (m, k) = (a.rows(), a.depth());
    let w = map(w);
    let mut row = vec![0f32; k];
    let mut out = vec![0f32; m * n];
    for i in 0..m {
        a.gather(i, 0, &mut row);
        let row = map(&row);
        for j in 0..n {
            let mut s = 0f64;
            for kk in 0..k {
                s += row[kk] as f64 * w[kk * n + j] as f64;
            }
            let mut v = s as f32 + epi.bias[j];
            if let Some(r) = epi.residual {
                v += r[i * n + j];
            }
            if epi.relu {
                v = v.max(0.0);
            }
            out[i * n + j] = v;
        }
    }
    out
}

/// Runs a packed-weights GEMM (`pack` then `run`) on each case, without and
/// then with residual and ReLU, and calls `check(case, kdim, got, want)` for
/// every output against [`reference`] (inputs mapped by `map`).
pub fn check_cases<P>(
    cases: &[Case],
    pack: impl Fn(&[f32], usize, usize) -> P,
    run: impl Fn(&ImageRows<'_>, &P, &Epilogue<'_>, &mut [f32], usize),
    map: impl Fn(&[f32]) -> Vec<f32> + Copy,
    check: impl Fn(usize, usize, f32, f32),
) {
    for (i, &(b, h, w, c, k, stride, pad, n)) in cases.iter().enumerate() {
        let x = pseudo(b * h * w * c, i as u32);
        let a = ImageRows {
            x: &x,
            b,
            h,
            w,
            c,
            k,
            stride,
            pad,
        };
        let kdim = a.depth();
        let wt = pseudo(kdim * n, 100 + i as u32);
        let bias = pseudo(n, 200 + i as u32);
        let res = pseudo(a.rows() * n, 300 + i as u32);
        let pb = pack(&wt, kdim, n);
        for (residual, relu) in [(None, false), (Some(&res[..]), true)] {
            let epi = Epilogue {
                bias: &bias,
                residual,
                relu,
            };
            let want = reference(&a, &wt, n, &epi, map);
            let mut got = vec![f32::NAN; a.rows() * n];
            run(&a, &pb, &epi, &mut got, n);
            for (g, r) in got.iter().zip(&want) {
                check(i, kdim, *g, *r);
            }
        }
    }
}
