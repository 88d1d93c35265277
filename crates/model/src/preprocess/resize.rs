//! The resize-and-crop kernel behind [`super::resize_crop`] and the fused
//! inference path ([`super::PreprocessConfig::prepare_image_with`]): one
//! output row at a time, a vertical pass over the source rows the row's taps
//! read (into one line of f32, RGB interleaved), then a horizontal pass over
//! a table of taps padded to the same count per column, rounded to 8-bit
//! values and written as RGB bytes or as normalised CHW floats.
//!
//! The arithmetic per value is `image`'s (f32 multiply then add, taps in the
//! same order from 0, clamp to 0..=255, round half away from zero): padding
//! taps have weight 0 and read a pixel of the line, and adding `p * 0 = +0`
//! to a sum of non-negative terms changes no bit. Normalising computes
//! `(v / 255 - mean) / std` as `PreprocessConfig::normalize`'s table does.
//! The AVX2 form runs the same operations on 8 values at a time (no FMA), so
//! both forms give the same bits (tested).

/// Per output pixel of one axis: its first source pixel and its weights.
pub(super) type Taps = Vec<(usize, Vec<f32>)>;

/// Where a plan writes the crop.
pub(super) enum Output<'a> {
    /// Interleaved RGB bytes, `cw x ch x 3`.
    Rgb8(&'a mut [u8]),
    /// Normalised floats, CHW: `3 x ch x cw`, channel `c` as
    /// `(v / 255 - mean[c]) / std[c]`.
    Chw {
        out: &'a mut [f32],
        mean: [f32; 3],
        std: [f32; 3],
    },
}

/// The precomputed taps of one (source size, output size, crop).
pub(super) struct Plan {
    /// Per output row: first source row and weights.
    rows: Taps,
    /// Source columns read: `c_lo..c_lo + span`.
    c_lo: usize,
    span: usize,
    /// Output columns.
    cw: usize,
    /// Taps per output column after padding.
    taps: usize,
    /// `cw x taps`: offset in the line (source pixel x 3) of each tap.
    idx: Vec<usize>,
    /// `cw x taps`: each tap's weight (0 for a padding tap).
    wts: Vec<f32>,
    /// The AVX2 form's weights: per group of 8 output columns `j0..j0 + 8`,
    /// per tap, per `i` in 0..4, `[w(j0 + i); 4] ++ [w(j0 + 4 + i); 4]`.
    wide: Vec<f32>,
}

/// Floats after the line's last pixel, so that a 4-float load of it stays
/// in bounds (the 4th lane is ignored).
const LINE_PAD: usize = 4;

impl Plan {
    /// `cols`, `rows`: the triangle taps of the crop's columns and rows
    /// (leading and trailing zero taps already dropped).
    pub(super) fn new(cols: Taps, rows: Taps) -> Self {
        let c_lo = cols.iter().map(|(l, _)| *l).min().unwrap_or(0);
        let c_hi = cols.iter().map(|(l, t)| l + t.len()).max().unwrap_or(c_lo);
        let span = c_hi.saturating_sub(c_lo).max(1);
        let cw = cols.len();
        let taps = cols.iter().map(|(_, t)| t.len()).max().unwrap_or(0).max(1);
        let mut idx = vec![0usize; cw * taps];
        let mut wts = vec![0f32; cw * taps];
        for (j, (left, ws)) in cols.iter().enumerate() {
            let base = left - c_lo;
            for k in 0..taps {
                let (p, w) = match ws.get(k) {
                    Some(&w) => (base + k, w),
                    None => (base + ws.len().saturating_sub(1), 0.0),
                };
                idx[j * taps + k] = p.min(span - 1) * 3;
                wts[j * taps + k] = w;
            }
        }
        let mut wide = Vec::with_capacity(cw / 8 * taps * 32);
        for j0 in (0..cw / 8 * 8).step_by(8) {
            for k in 0..taps {
                for i in 0..4 {
                    let (a, b) = (wts[(j0 + i) * taps + k], wts[(j0 + 4 + i) * taps + k]);
                    wide.extend([a, a, a, a, b, b, b, b]);
                }
            }
        }
        Self {
            rows,
            c_lo,
            span,
            cw,
            taps,
            idx,
            wts,
            wide,
        }
    }

    /// Output size (columns, rows).
    pub(super) fn dims(&self) -> (usize, usize) {
        (self.cw, self.rows.len())
    }

    /// Runs the plan over `src` (interleaved RGB, `stride` bytes a row) into
    /// `out`, which must be `cw x ch x 3` long.
    pub(super) fn run(&self, src: &[u8], stride: usize, out: Output<'_>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above).
            return unsafe { self.run_avx2(src, stride, out) };
        }
        self.run_portable(src, stride, out);
    }

    /// The form a CPU without AVX2 runs (public to the tests as well).
    pub(super) fn run_portable(&self, src: &[u8], stride: usize, mut out: Output<'_>) {
        let mut line = vec![0f32; self.span * 3 + LINE_PAD];
        for y in 0..self.rows.len() {
            self.vertical_line(src, stride, y, &mut line, vertical);
            for j in 0..self.cw {
                let px = [0, 1, 2].map(|c| self.column(&line, c, j));
                write_pixel(&mut out, self.cw, self.rows.len(), y, j, px);
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, src: &[u8], stride: usize, mut out: Output<'_>) {
        let mut line = vec![0f32; self.span * 3 + LINE_PAD];
        let full = self.cw / 8 * 8;
        let ch = self.rows.len();
        // SAFETY (all calls below): this function only runs where AVX2 is present.
        let vertical = |d: &mut [f32], r: &[u8], w: f32| unsafe { vertical_avx2(d, r, w) };
        for y in 0..ch {
            self.vertical_line(src, stride, y, &mut line, vertical);
            for j0 in (0..full).step_by(8) {
                let rgb = unsafe { self.eight_columns(&line, j0) };
                unsafe { write_eight(&mut out, self.cw, ch, y, j0, rgb) };
            }
            for j in full..self.cw {
                let px = [0, 1, 2].map(|c| self.column(&line, c, j));
                write_pixel(&mut out, self.cw, ch, y, j, px);
            }
        }
    }

    /// Output row `y`'s vertical pass into `line` (its first `span x 3`
    /// floats; the padding stays 0).
    #[inline(always)]
    fn vertical_line(
        &self,
        src: &[u8],
        stride: usize,
        y: usize,
        line: &mut [f32],
        vertical: impl Fn(&mut [f32], &[u8], f32),
    ) {
        let n = self.span * 3;
        let (top, ws) = &self.rows[y];
        line[..n].fill(0.0);
        for (k, &wt) in ws.iter().enumerate() {
            let start = (top + k) * stride + self.c_lo * 3;
            vertical(&mut line[..n], &src[start..start + n], wt);
        }
    }

    /// Output column `j` of channel `c`, rounded.
    #[inline(always)]
    fn column(&self, line: &[f32], c: usize, j: usize) -> f32 {
        let mut acc = 0f32;
        for k in 0..self.taps {
            let o = j * self.taps + k;
            acc += line[self.idx[o] + c] * self.wts[o];
        }
        round_to_byte(acc)
    }

    /// Output columns `j0..j0 + 8` (`j0 + 8 <= cw`), rounded, as R, G and B
    /// vectors. Each 256-bit accumulator holds two pixels' `(r, g, b, -)`:
    /// `acc[i] = [pixel j0 + i | pixel j0 + 4 + i]`, so a 4x4 transpose per
    /// 128-bit half gives the channels in column order.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn eight_columns(&self, line: &[f32], j0: usize) -> [std::arch::x86_64::__m256; 3] {
        use std::arch::x86_64::*;
        let t = self.taps;
        let wide = &self.wide[(j0 / 8) * t * 32..(j0 / 8 + 1) * t * 32];
        let mut acc = [_mm256_setzero_ps(); 4];
        for k in 0..t {
            for (i, a) in acc.iter_mut().enumerate() {
                // In bounds: every idx + 4 <= span x 3 + LINE_PAD = line.len().
                let lo = _mm_loadu_ps(line.as_ptr().add(self.idx[(j0 + i) * t + k]));
                let hi = _mm_loadu_ps(line.as_ptr().add(self.idx[(j0 + 4 + i) * t + k]));
                let p = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(lo), hi);
                let w = _mm256_loadu_ps(wide.as_ptr().add((k * 4 + i) * 8));
                *a = _mm256_add_ps(*a, _mm256_mul_ps(p, w));
            }
        }
        // round_to_byte on every lane: clamp, truncate, +1 where the
        // fraction is at least one half.
        let (zero, top) = (_mm256_setzero_ps(), _mm256_set1_ps(255.0));
        let (half, one) = (_mm256_set1_ps(0.5), _mm256_set1_ps(1.0));
        let acc = acc.map(|a| {
            let v = _mm256_min_ps(_mm256_max_ps(a, zero), top);
            let t = _mm256_round_ps::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(v);
            let up = _mm256_cmp_ps::<_CMP_GE_OQ>(_mm256_sub_ps(v, t), half);
            _mm256_add_ps(t, _mm256_and_ps(up, one))
        });
        // acc[i] lanes: (r, g, b, -) of pixel i | of pixel 4 + i.
        let t0 = _mm256_unpacklo_ps(acc[0], acc[1]); // r0 r1 g0 g1 | r4 r5 g4 g5
        let t1 = _mm256_unpackhi_ps(acc[0], acc[1]); // b0 b1 -  -  | b4 b5 -  -
        let t2 = _mm256_unpacklo_ps(acc[2], acc[3]); // r2 r3 g2 g3 | r6 r7 g6 g7
        let t3 = _mm256_unpackhi_ps(acc[2], acc[3]); // b2 b3 -  -  | b6 b7 -  -
        let r = _mm256_castpd_ps(_mm256_unpacklo_pd(
            _mm256_castps_pd(t0),
            _mm256_castps_pd(t2),
        ));
        let g = _mm256_castpd_ps(_mm256_unpackhi_pd(
            _mm256_castps_pd(t0),
            _mm256_castps_pd(t2),
        ));
        let b = _mm256_castpd_ps(_mm256_unpacklo_pd(
            _mm256_castps_pd(t1),
            _mm256_castps_pd(t3),
        ));
        [r, g, b]
    }
}

/// Writes output pixel `(j, y)` (8-bit values as f32) to `out`.
#[inline(always)]
fn write_pixel(out: &mut Output<'_>, cw: usize, ch: usize, y: usize, j: usize, px: [f32; 3]) {
    match out {
        Output::Rgb8(bytes) => {
            let o = (y * cw + j) * 3;
            for c in 0..3 {
                // An integer in 0..=255: the cast is exact.
                bytes[o + c] = px[c] as u8;
            }
        }
        Output::Chw { out, mean, std } => {
            for c in 0..3 {
                out[(c * ch + y) * cw + j] = (px[c] / 255.0 - mean[c]) / std[c];
            }
        }
    }
}

/// [`write_pixel`] for columns `j0..j0 + 8`, from R, G and B vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn write_eight(
    out: &mut Output<'_>,
    cw: usize,
    ch: usize,
    y: usize,
    j0: usize,
    rgb: [std::arch::x86_64::__m256; 3],
) {
    use std::arch::x86_64::*;
    match out {
        Output::Rgb8(bytes) => {
            let mut v = [[0f32; 8]; 3];
            for (dst, src) in v.iter_mut().zip(rgb) {
                _mm256_storeu_ps(dst.as_mut_ptr(), src);
            }
            let row = &mut bytes[(y * cw + j0) * 3..(y * cw + j0 + 8) * 3];
            for (x, px) in row.chunks_exact_mut(3).enumerate() {
                for c in 0..3 {
                    px[c] = v[c][x] as u8;
                }
            }
        }
        Output::Chw { out, mean, std } => {
            let k = _mm256_set1_ps(255.0);
            for (c, v) in rgb.into_iter().enumerate() {
                let n = _mm256_div_ps(
                    _mm256_sub_ps(_mm256_div_ps(v, k), _mm256_set1_ps(mean[c])),
                    _mm256_set1_ps(std[c]),
                );
                let dst = &mut out[(c * ch + y) * cw + j0..(c * ch + y) * cw + j0 + 8];
                _mm256_storeu_ps(dst.as_mut_ptr(), n);
            }
        }
    }
}

/// `dst[i] += row[i] as f32 * wt`.
#[inline(always)]
fn vertical(dst: &mut [f32], row: &[u8], wt: f32) {
    for (d, &v) in dst.iter_mut().zip(row) {
        *d += v as f32 * wt;
    }
}

/// [`vertical`], compiled for AVX2 (the compiler widens the same loop).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn vertical_avx2(dst: &mut [f32], row: &[u8], wt: f32) {
    vertical(dst, row, wt)
}

/// `v.clamp(0.0, 255.0).round()` (round half away from zero) as an f32
/// holding an integer: for `v` in 0..=255 the fraction `v - trunc(v)` is
/// exact in f32, so comparing it with 0.5 rounds exactly as `round` does.
#[inline(always)]
pub(super) fn round_to_byte(v: f32) -> f32 {
    let v = v.clamp(0.0, 255.0);
    // (Not `trunc()`: baseline x86-64 makes a libm call of it.)
    let t = (v as u8) as f32;
    if v - t >= 0.5 {
        t + 1.0
    } else {
        t
    }
}
