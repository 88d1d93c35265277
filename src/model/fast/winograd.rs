//! Winograd F(2x2, 3x3) for the 3x3 stride-1 pad-1 convolutions (Lavin &
//! Gray 2016), on the packed GEMM.
//!
//! The image is cut into 2x2 output tiles; each tile's 4x4 input patch `d`
//! becomes `V = B^T d B` and each filter `g` becomes `U = G g G^T` (once, at
//! load time). The 16 positions `xi` of the 4x4 transformed domain are 16
//! independent GEMMs `M_xi (tiles x C_out) = V_xi (tiles x C_in) . U_xi
//! (C_in x C_out)`, and each output tile is `A^T M A`. That is 16 products of
//! depth `C_in` per tile instead of 4 x 9: 2.25x fewer multiplies. Channels
//! are contiguous in NHWC, so both transforms run along channel vectors.
//!
//! Like the direct path, every value is computed by the same operations in
//! the same order wherever its tile lies, so a batch stays bit-identical to
//! single calls.

use super::gemm::{self, AlignedBuf, Epilogue, PackedB, StridedRows};
use super::Nhwc;
use candle_core::Result;
use rayon::prelude::*;

/// A BN-folded 3x3 conv transformed for F(2x2, 3x3).
#[derive(Debug, Clone)]
pub struct Winograd23 {
    /// `U_xi`, each `(C_in, C_out)`, for xi = 4 * i + j.
    u: Vec<PackedB>,
    /// `(C_out,)`.
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
}

impl Winograd23 {
    /// `w`: row-major `(9 * C_in, C_out)` with rows ordered `(kh, kw, c)`
    /// (the direct path's layout); `bias`: `(C_out,)`.
    /// Needs [`Winograd23::suits`].
    #[allow(clippy::needless_range_loop)] // matrix indices read as the maths
    pub fn new(w: &[f32], bias: &[f32], cin: usize, cout: usize) -> Self {
        assert!(
            Self::suits(cin, cout),
            "Winograd23: channels must be multiples of 16"
        );
        assert_eq!(w.len(), 9 * cin * cout, "Winograd23: weight size");
        let mut u = vec![vec![0f32; cin * cout]; 16];
        for c in 0..cin {
            for o in 0..cout {
                let g = |kh: usize, kw: usize| w[((kh * 3 + kw) * cin + c) * cout + o];
                // t = G g (4x3), G = [[1,0,0],[.5,.5,.5],[.5,-.5,.5],[0,0,1]]
                let mut t = [[0f32; 3]; 4];
                for j in 0..3 {
                    let (g0, g1, g2) = (g(0, j), g(1, j), g(2, j));
                    t[0][j] = g0;
                    t[1][j] = 0.5 * (g0 + g1 + g2);
                    t[2][j] = 0.5 * (g0 - g1 + g2);
                    t[3][j] = g2;
                }
                // U = t G^T (4x4)
                for (i, ti) in t.iter().enumerate() {
                    let (a, b, d) = (ti[0], ti[1], ti[2]);
                    let row = [a, 0.5 * (a + b + d), 0.5 * (a - b + d), d];
                    for (j, v) in row.iter().enumerate() {
                        u[4 * i + j][c * cout + o] = *v;
                    }
                }
            }
        }
        Self {
            u: u.iter().map(|m| PackedB::new(m, cin, cout)).collect(),
            bias: bias.to_vec(),
            cin,
            cout,
        }
    }

    /// Whether a conv with these channel counts can use this path (whole
    /// 16-lane vectors).
    pub fn suits(cin: usize, cout: usize) -> bool {
        cin.is_multiple_of(16) && cout.is_multiple_of(16) && cin > 0 && cout > 0
    }

    /// `(B, H, W, C_in)` -> `(B, H, W, C_out)`, with `residual` added after
    /// the bias and before the optional ReLU.
    pub fn forward(&self, x: &Nhwc, residual: Option<&Nhwc>, relu: bool) -> Result<Nhwc> {
        if x.c != self.cin {
            candle_core::bail!("conv: input has {} channels, expected {}", x.c, self.cin);
        }
        if x.h == 0 || x.w == 0 {
            candle_core::bail!("conv: empty {}x{} input", x.h, x.w);
        }
        if let Some(r) = residual {
            if (r.b, r.h, r.w, r.c) != (x.b, x.h, x.w, self.cout) {
                candle_core::bail!("conv: residual shape does not match the output");
            }
        }
        let (th, tw) = (x.h.div_ceil(2), x.w.div_ceil(2));
        let tiles = x.b * th * tw;
        let (ci, co) = (self.cin, self.cout);

        // V: (tiles, 16, C_in)
        let mut v = AlignedBuf::recycled(tiles * 16 * ci);
        let xs = x.data.as_slice();
        let zeros = vec![0f32; ci];
        v.as_mut_slice()
            .par_chunks_mut(16 * ci)
            .enumerate()
            .for_each(|(t, vt)| {
                let bi = t / (th * tw);
                let (ty, tx) = ((t / tw) % th, t % tw);
                // the 4x4 input patch, rows 2ty-1.., cols 2tx-1.. (zero outside)
                let d: [[*const f32; 4]; 4] = std::array::from_fn(|i| {
                    std::array::from_fn(|j| {
                        let iy = (2 * ty + i) as isize - 1;
                        let ix = (2 * tx + j) as isize - 1;
                        if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                            zeros.as_ptr()
                        } else {
                            let p = ((bi * x.h + iy as usize) * x.w + ix as usize) * ci;
                            xs[p..p + ci].as_ptr()
                        }
                    })
                });
                // SAFETY: AVX-512F (the packed engine's precondition, checked
                // when the layer was built); each pointer covers `ci` floats,
                // `vt` is `16 ci`, and `ci % 16 == 0` (`suits`).
                unsafe { simd::input_transform(&d, vt.as_mut_ptr(), ci) };
            });

        // M_xi = V_xi . U_xi: M is (tiles, 16, C_out)
        let mut m = AlignedBuf::recycled(tiles * 16 * co);
        let no_bias = vec![0f32; co];
        let epi = Epilogue {
            bias: &no_bias,
            residual: None,
            relu: false,
        };
        for (xi, u) in self.u.iter().enumerate() {
            let a = StridedRows {
                x: v.as_slice(),
                rows: tiles,
                depth: ci,
                ld: 16 * ci,
                off: xi * ci,
            };
            gemm::gemm(&a, u, &epi, &mut m.as_mut_slice()[xi * co..], 16 * co);
        }

        // Y = A^T M A + bias [+ residual], ReLU; one output row pair per
        // task (one row at the bottom of an odd-height image). Pixels of
        // edge tiles that fall outside an odd-sized image go to `spill`.
        let mut out = AlignedBuf::recycled(x.b * x.h * x.w * co);
        let ms = m.as_slice();
        let res = residual.map(|r| r.data.as_slice());
        let row = x.w * co;
        let img = x.h * row;
        out.as_mut_slice()
            .par_chunks_mut(img)
            .enumerate()
            .for_each(|(bi, out_img)| {
                out_img
                    .par_chunks_mut(2 * row)
                    .enumerate()
                    .for_each(|(ty, dst)| {
                        let mut spill = vec![0f32; co];
                        let spill_in = vec![0f32; co];
                        let rows_here = dst.len() / row;
                        let res_rows = res.map(|rr| &rr[bi * img + ty * 2 * row..][..dst.len()]);
                        let base = dst.as_mut_ptr();
                        for tx in 0..tw {
                            let t = (bi * th + ty) * tw + tx;
                            let mt = &ms[t * 16 * co..(t + 1) * 16 * co];
                            let inside = |i: usize, j: usize| i < rows_here && 2 * tx + j < x.w;
                            let o = |i: usize, j: usize| (i * x.w + 2 * tx + j) * co;
                            let y: [[*mut f32; 2]; 2] = std::array::from_fn(|i| {
                                std::array::from_fn(|j| {
                                    if inside(i, j) {
                                        base.wrapping_add(o(i, j))
                                    } else {
                                        spill.as_mut_ptr()
                                    }
                                })
                            });
                            let rp = res_rows.map(|rr| -> [[*const f32; 2]; 2] {
                                std::array::from_fn(|i| {
                                    std::array::from_fn(|j| {
                                        if inside(i, j) {
                                            rr[o(i, j)..o(i, j) + co].as_ptr()
                                        } else {
                                            spill_in.as_ptr()
                                        }
                                    })
                                })
                            });
                            // SAFETY: AVX-512F as above; the pixels written lie
                            // in this task's rows `dst` or in `spill`, each `co`
                            // floats, and `co % 16 == 0`.
                            unsafe {
                                simd::output_transform(
                                    mt.as_ptr(),
                                    self.bias.as_ptr(),
                                    &y,
                                    rp.as_ref(),
                                    relu,
                                    co,
                                )
                            };
                        }
                    });
            });
        Ok(Nhwc {
            data: out,
            b: x.b,
            h: x.h,
            w: x.w,
            c: co,
        })
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;

    /// `V = B^T d B` along the channel vectors, 16 channels at a time:
    /// `d[i][j]` points at `C` input channels, `v` is `(16, C)`.
    /// `B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]]`.
    ///
    /// # Safety
    /// AVX-512F; every `d[i][j]` and `v` hold `c` (resp. `16 c`) floats, `c % 16 == 0`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn input_transform(d: &[[*const f32; 4]; 4], v: *mut f32, c: usize) {
        let mut ch = 0;
        while ch < c {
            let mut t = [[_mm512_setzero_ps(); 4]; 4];
            for j in 0..4 {
                let d0 = _mm512_loadu_ps(d[0][j].add(ch));
                let d1 = _mm512_loadu_ps(d[1][j].add(ch));
                let d2 = _mm512_loadu_ps(d[2][j].add(ch));
                let d3 = _mm512_loadu_ps(d[3][j].add(ch));
                t[0][j] = _mm512_sub_ps(d0, d2);
                t[1][j] = _mm512_add_ps(d1, d2);
                t[2][j] = _mm512_sub_ps(d2, d1);
                t[3][j] = _mm512_sub_ps(d1, d3);
            }
            for (i, ti) in t.iter().enumerate() {
                let o = v.add(4 * i * c + ch);
                _mm512_storeu_ps(o, _mm512_sub_ps(ti[0], ti[2]));
                _mm512_storeu_ps(o.add(c), _mm512_add_ps(ti[1], ti[2]));
                _mm512_storeu_ps(o.add(2 * c), _mm512_sub_ps(ti[2], ti[1]));
                _mm512_storeu_ps(o.add(3 * c), _mm512_sub_ps(ti[1], ti[3]));
            }
            ch += 16;
        }
    }

    /// One tile's `Y = A^T M A` (`m`: `(16, C)`), then `+ bias [+ residual]`
    /// and ReLU, into the four output pixels `y[i][j]` (and residual pixels
    /// `r[i][j]`). `A^T = [[1,1,1,0],[0,1,-1,-1]]`.
    ///
    /// # Safety
    /// AVX-512F; all pointers hold `c` floats (`m`: `16 c`), `c % 16 == 0`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::needless_range_loop)]
    pub(super) unsafe fn output_transform(
        m: *const f32,
        bias: *const f32,
        y: &[[*mut f32; 2]; 2],
        r: Option<&[[*const f32; 2]; 2]>,
        relu: bool,
        c: usize,
    ) {
        let zero = _mm512_setzero_ps();
        let mut ch = 0;
        while ch < c {
            let at = |x: usize| _mm512_loadu_ps(m.add(x * c + ch));
            // s[i][k] = (A^T M)[i][k]
            let mut s = [[zero; 4]; 2];
            for k in 0..4 {
                let (m0, m1, m2, m3) = (at(k), at(4 + k), at(8 + k), at(12 + k));
                s[0][k] = _mm512_add_ps(_mm512_add_ps(m0, m1), m2);
                s[1][k] = _mm512_sub_ps(_mm512_sub_ps(m1, m2), m3);
            }
            let b = _mm512_loadu_ps(bias.add(ch));
            for i in 0..2 {
                let si = s[i];
                let out = [
                    _mm512_add_ps(_mm512_add_ps(si[0], si[1]), si[2]),
                    _mm512_sub_ps(_mm512_sub_ps(si[1], si[2]), si[3]),
                ];
                for j in 0..2 {
                    let mut o = _mm512_add_ps(out[j], b);
                    if let Some(r) = r {
                        o = _mm512_add_ps(o, _mm512_loadu_ps(r[i][j].add(ch)));
                    }
                    if relu {
                        o = _mm512_max_ps(o, zero);
                    }
                    _mm512_storeu_ps(y[i][j].add(ch), o);
                }
            }
            ch += 16;
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod simd {
    pub(super) unsafe fn input_transform(_: &[[*const f32; 4]; 4], _: *mut f32, _: usize) {
        unreachable!("Winograd path needs AVX-512F")
    }
    pub(super) unsafe fn output_transform(
        _: *const f32,
        _: *const f32,
        _: &[[*mut f32; 2]; 2],
        _: Option<&[[*const f32; 2]; 2]>,
        _: bool,
        _: usize,
    ) {
        unreachable!("Winograd path needs AVX-512F")
    }
}
