//! Packed single-precision GEMM for the CPU convolutions, eval and training (x86-64 with
//! AVX-512F, or AVX2 + FMA, detected at run time).
//!
//! `C (M x N) = A (M x K) . B (K x N) + bias (N) [+ R (M x N)] [ReLU]`, all
//! row-major. In a convolution `M` = output pixels `(b, oy, ox)`, `K` =
//! `(kh, kw, c_in)`, `N` = `c_out`, so `C` is the NHWC output.
//!
//! * `B` (the BN-folded weights) is packed once at load time into panels of
//!   [`NR`] columns, `K`-major ([`PackedB`]).
//! * `A` is never materialised: each task gathers (im2col) its rows of the
//!   NHWC input straight into a cache-sized buffer of [`MR`]-row panels, one
//!   [`KC`]-deep slice of `K` at a time ([`ImageRows`]).
//! * A 14x32 register tile (28 zmm accumulators) does the FMAs; bias,
//!   residual and ReLU are applied as the last `K` slice is stored.
//!
//! Each output value is summed in the same order (k slices in order, k in
//! order within a slice) wherever its row lies in a block and whatever the
//! number of threads or the batch size, so a batch is bit-identical to single
//! calls.

use rayon::prelude::*;
use std::cell::RefCell;

/// Rows of the register tile.
pub const MR: usize = 14;
/// Columns of the register tile (two zmm registers).
pub const NR: usize = 32;
/// Depth of one `K` slice (256 and 128 measured alike within the noise of
/// this shared machine; 96 and 64 slower).
pub const KC: usize = 256;
/// Floats between two rows of a packed `A` panel: `KC` plus one cache line,
/// so the 14 rows do not share cache sets.
const A_STRIDE: usize = KC + 16;
/// Rows per task (and per packed `A` block): 8 register tiles.
const MC: usize = 8 * MR;

/// The micro-kernel [`gemm`] runs on this CPU: `"AVX-512"`, `"AVX2 + FMA"`,
/// or `"none"` where [`available`] is false.
pub fn kernel_name() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "AVX-512";
        }
        if available() {
            return "AVX2 + FMA";
        }
    }
    "none"
}

/// Whether this CPU runs the packed kernels: AVX-512F, or AVX2 with FMA
/// (a second micro-kernel over the same packed layout, same summation
/// order, so both give the same bits).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            || (std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// An f32 buffer whose first element is 64-byte aligned.
///
/// Dropped buffers of 16 KiB or more go to a small per-thread pool that
/// [`AlignedBuf::recycled`] draws from: a forward pass allocates the same
/// activation sizes every time, and fresh multi-megabyte allocations are
/// mapped pages whose first-touch faults cost as much as a small conv.
#[derive(Debug, Clone)]
pub struct AlignedBuf {
    raw: Vec<f32>,
    off: usize,
    len: usize,
}

/// Per-thread pool limits: entries and total floats (64 MiB).
const POOL_ENTRIES: usize = 12;
const POOL_FLOATS: usize = 16 << 20;

thread_local! {
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

impl AlignedBuf {
    fn with_raw(raw: Vec<f32>, len: usize) -> Self {
        debug_assert!(raw.len() >= len + 16);
        let misalign = (raw.as_ptr() as usize % 64) / 4;
        let off = (16 - misalign) % 16;
        Self { raw, off, len }
    }

    pub fn zeros(len: usize) -> Self {
        Self::with_raw(vec![0f32; len + 16], len)
    }

    /// A buffer of `len` floats whose contents are unspecified (stale values
    /// of an earlier buffer, or zeros), for outputs that are written whole.
    pub fn recycled(len: usize) -> Self {
        let need = len + 16;
        let hit = POOL
            .try_with(|p| {
                let mut p = p.borrow_mut();
                // the smallest pooled buffer that fits, if not much too big
                let i = p
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.len() >= need && v.len() <= 2 * need)
                    .min_by_key(|(_, v)| v.len())
                    .map(|(i, _)| i)?;
                Some(p.swap_remove(i))
            })
            .ok()
            .flatten();
        match hit {
            Some(raw) => Self::with_raw(raw, len),
            None => Self::zeros(len),
        }
    }

    pub fn from_slice(v: &[f32]) -> Self {
        let mut b = Self::recycled(v.len());
        b.as_mut_slice().copy_from_slice(v);
        b
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn as_slice(&self) -> &[f32] {
        &self.raw[self.off..self.off + self.len]
    }

    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.raw[self.off..self.off + self.len]
    }

    /// Grows (never shrinks) to at least `len` floats; contents unspecified.
    fn reserve_len(&mut self, len: usize) {
        if self.len < len {
            *self = Self::zeros(len);
        }
    }
}

impl Drop for AlignedBuf {
    fn drop(&mut self) {
        if self.raw.len() < 4096 {
            return;
        }
        let raw = std::mem::take(&mut self.raw);
        let _ = POOL.try_with(|p| {
            let mut p = p.borrow_mut();
            let total: usize = p.iter().map(Vec::len).sum();
            if p.len() < POOL_ENTRIES && total + raw.len() <= POOL_FLOATS {
                p.push(raw);
            }
        });
    }
}

/// `B (K x N)` packed into `ceil(N / NR)` panels of `K x NR` (zero-padded
/// columns), each 64-byte aligned.
#[derive(Debug, Clone)]
pub struct PackedB {
    data: AlignedBuf,
    k: usize,
    n: usize,
}

impl PackedB {
    /// `w`: row-major `(k, n)`.
    pub fn new(w: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(w.len(), k * n, "PackedB::new: weight is not k x n");
        let panels = n.div_ceil(NR);
        let mut data = AlignedBuf::zeros(panels * k * NR);
        let d = data.as_mut_slice();
        for j in 0..panels {
            let cols = NR.min(n - j * NR);
            for kk in 0..k {
                let src = &w[kk * n + j * NR..][..cols];
                d[(j * k + kk) * NR..][..cols].copy_from_slice(src);
            }
        }
        Self { data, k, n }
    }

    /// A `(k, n)` matrix packed panel by panel, in parallel: `fill(j, cols,
    /// panel)` writes columns `j * NR..j * NR + cols` into `panel` (`k x NR`,
    /// element `(kk, q)` at `kk * NR + q`; it arrives zeroed, so the padded
    /// columns `cols..NR` may be left alone). For weights stored in another
    /// layout (torch's conv weights in training), packed without an
    /// intermediate transposed copy.
    pub fn from_fn(k: usize, n: usize, fill: impl Fn(usize, usize, &mut [f32]) + Sync) -> Self {
        let panels = n.div_ceil(NR);
        let mut data = AlignedBuf::zeros(panels * k * NR);
        if k > 0 {
            data.as_mut_slice()
                .par_chunks_mut(k * NR)
                .enumerate()
                .for_each(|(j, panel)| fill(j, NR.min(n - j * NR), panel));
        }
        Self { data, k, n }
    }

    /// `count` matrices of the same `(k, n)` packed together, in parallel
    /// over the panel index: `fill(j, cols, panels)` gets panel `j` of every
    /// matrix (`panels[i]` is matrix `i`'s, laid out and zeroed as in
    /// [`PackedB::from_fn`]). For weights whose matrices are computed
    /// together from one source value (Winograd's 16 transformed matrices in
    /// training, from torch's 3x3 kernels).
    pub fn many_from_fn(
        count: usize,
        k: usize,
        n: usize,
        fill: impl Fn(usize, usize, &mut [&mut [f32]]) + Sync,
    ) -> Vec<Self> {
        let panels = n.div_ceil(NR);
        let mut bufs: Vec<AlignedBuf> = (0..count)
            .map(|_| AlignedBuf::zeros(panels * k * NR))
            .collect();
        if k > 0 && panels > 0 {
            // per panel index, that panel of every matrix
            let mut per_panel: Vec<Vec<&mut [f32]>> =
                (0..panels).map(|_| Vec::with_capacity(count)).collect();
            for buf in bufs.iter_mut() {
                for (j, p) in buf.as_mut_slice().chunks_exact_mut(k * NR).enumerate() {
                    per_panel[j].push(p);
                }
            }
            per_panel
                .into_par_iter()
                .enumerate()
                .for_each(|(j, mut ps)| fill(j, NR.min(n - j * NR), &mut ps));
        }
        bufs.into_iter().map(|data| Self { data, k, n }).collect()
    }

    /// Packs the `(rows, depth)` matrix a [`RowSource`] describes as `B`
    /// (`k` = its rows, `n` = its depth), into `buf` when it is big enough
    /// (its old contents are overwritten). Used by training for the weight
    /// gradient, whose `B` is `dY`, in a buffer kept across steps.
    pub fn from_rows<A: RowSource>(src: &A, buf: AlignedBuf) -> Self {
        let (k, n) = (src.rows(), src.depth());
        let panels = n.div_ceil(NR);
        let len = panels * k * NR;
        let mut data = buf;
        if data.len() >= len {
            data.len = len;
        } else {
            data = AlignedBuf::zeros(len);
        }
        let dptr = OutPtr(data.as_mut_slice().as_mut_ptr());
        // one task per block of rows: gather each row whole, then cut it into
        // its panels (the padded columns of the last panel are zeroed)
        const ROWS: usize = 64;
        (0..k.div_ceil(ROWS)).into_par_iter().for_each(|t| {
            let mut row = vec![0f32; panels * NR];
            for kk in t * ROWS..k.min((t + 1) * ROWS) {
                src.gather(kk, 0, &mut row[..n]);
                for j in 0..panels {
                    // SAFETY: row `kk` of panel `j` is written by this task
                    // only, and lies inside `data` (`(j * k + kk + 1) * NR <= len`).
                    unsafe {
                        std::ptr::copy_nonoverlapping(
                            row.as_ptr().add(j * NR),
                            dptr.at((j * k + kk) * NR),
                            NR,
                        );
                    }
                }
            }
        });
        Self { data, k, n }
    }

    /// The buffer back, for reuse by [`PackedB::from_rows`].
    pub fn into_buf(self) -> AlignedBuf {
        self.data
    }

    /// The `(k, n)` row-major weights back.
    pub fn unpack(&self) -> Vec<f32> {
        let d = self.data.as_slice();
        let mut w = vec![0f32; self.k * self.n];
        for j in 0..self.panels() {
            let cols = NR.min(self.n - j * NR);
            for kk in 0..self.k {
                w[kk * self.n + j * NR..][..cols]
                    .copy_from_slice(&d[(j * self.k + kk) * NR..][..cols]);
            }
        }
        w
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }

    fn panels(&self) -> usize {
        self.n.div_ceil(NR)
    }

    /// Panel `j`, rows `k0..`.
    fn panel(&self, j: usize, k0: usize) -> &[f32] {
        &self.data.as_slice()[(j * self.k + k0) * NR..(j + 1) * self.k * NR]
    }
}

/// Where the rows of `A` come from.
pub trait RowSource: Sync {
    /// `M`.
    fn rows(&self) -> usize;
    /// `K`.
    fn depth(&self) -> usize;
    /// Writes columns `k0..k0 + dst.len()` of row `m` into `dst`.
    fn gather(&self, m: usize, k0: usize, dst: &mut [f32]);
    /// Writes columns `k0..k0 + kc` of rows `m0..m0 + rows` into `dst`, row
    /// `m0 + i` at `dst[i * stride..][..kc]` (`stride >= kc`), as [`gather`]
    /// per row would. A source whose rows are scattered (a transpose) gathers
    /// a block faster than row by row.
    ///
    /// [`gather`]: RowSource::gather
    fn gather_block(
        &self,
        m0: usize,
        rows: usize,
        k0: usize,
        kc: usize,
        dst: &mut [f32],
        stride: usize,
    ) {
        for i in 0..rows {
            self.gather(m0 + i, k0, &mut dst[i * stride..][..kc]);
        }
    }
}

/// A plain row-major matrix: row `m` is `x[m * ld + off..][..depth]`.
#[derive(Debug, Clone, Copy)]
pub struct StridedRows<'a> {
    pub x: &'a [f32],
    pub rows: usize,
    pub depth: usize,
    pub ld: usize,
    pub off: usize,
}

impl RowSource for StridedRows<'_> {
    fn rows(&self) -> usize {
        self.rows
    }

    fn depth(&self) -> usize {
        self.depth
    }

    fn gather(&self, m: usize, k0: usize, dst: &mut [f32]) {
        let src = m * self.ld + self.off + k0;
        dst.copy_from_slice(&self.x[src..src + dst.len()]);
    }
}

/// Where the rows of `A` come from: the im2col view of a contiguous NHWC
/// image batch `(b, h, w, c)` for a square `k x k` conv (zero padding).
#[derive(Debug, Clone, Copy)]
pub struct ImageRows<'a> {
    pub x: &'a [f32],
    pub b: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ImageRows<'_> {
    pub fn out_hw(&self) -> (usize, usize) {
        (
            (self.h + 2 * self.pad - self.k) / self.stride + 1,
            (self.w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }

    /// Columns `k0..k0 + len` of row `m` as runs, in order: `f(offset from
    /// k0, Some(index into x) or None for zero padding, run length)`.
    pub fn runs(
        &self,
        m: usize,
        k0: usize,
        len: usize,
        mut f: impl FnMut(usize, Option<usize>, usize),
    ) {
        let (ho, wo) = self.out_hw();
        let (c, k) = (self.c, self.k);
        let bi = m / (ho * wo);
        let oy = (m / wo) % ho;
        let ox = m % wo;
        let iy0 = (oy * self.stride) as isize - self.pad as isize;
        let ix0 = (ox * self.stride) as isize - self.pad as isize;
        let end = k0 + len;
        let mut kk = k0;
        while kk < end {
            let t = kk / c;
            let c0 = kk % c;
            let (kh, kw) = (t / k, t % k);
            let iy = iy0 + kh as isize;
            let ix = ix0 + kw as isize;
            let len = if iy < 0 || iy >= self.h as isize {
                // the rest of this kernel row is padding
                let len = ((k - kw) * c - c0).min(end - kk);
                f(kk - k0, None, len);
                len
            } else if ix < 0 || ix >= self.w as isize {
                let len = (c - c0).min(end - kk);
                f(kk - k0, None, len);
                len
            } else {
                // kernel columns kw.. that stay inside the image are contiguous in NHWC
                let kw_end = k.min((self.w as isize - ix0) as usize);
                let len = ((kw_end - kw) * c - c0).min(end - kk);
                let src = ((bi * self.h + iy as usize) * self.w + ix as usize) * c + c0;
                f(kk - k0, Some(src), len);
                len
            };
            kk += len;
        }
    }

    /// Columns `k0..k0 + len` of an im2col row cut where the kernel's rows
    /// change, as `(offset from k0, offset in x from the window's first
    /// element, length)`: for a window that lies inside the image each is
    /// one contiguous run of `x`. The same for every row, so computed once
    /// per block (what [`Self::runs`] recomputes per row and run, with
    /// divisions that cost about as much as copying a run of 64 channels).
    pub fn interior_runs(&self, k0: usize, len: usize) -> Vec<(usize, usize, usize)> {
        let (c, k) = (self.c, self.k);
        let mut out = Vec::new();
        let end = k0 + len;
        let mut kk = k0;
        while kk < end {
            let (t, c0) = (kk / c, kk % c);
            let (kh, kw) = (t / k, t % k);
            let l = ((k - kw) * c - c0).min(end - kk);
            out.push((kk - k0, (kh * self.w + kw) * c + c0, l));
            kk += l;
        }
        out
    }

    /// Where row `m`'s window starts in `x`, when the whole window lies
    /// inside the image (no padding in it).
    #[inline]
    fn interior_start(&self, m: usize, (ho, wo): (usize, usize)) -> Option<usize> {
        let bi = m / (ho * wo);
        let oy = (m / wo) % ho;
        let ox = m % wo;
        let iy0 = (oy * self.stride).checked_sub(self.pad)?;
        let ix0 = (ox * self.stride).checked_sub(self.pad)?;
        (iy0 + self.k <= self.h && ix0 + self.k <= self.w)
            .then(|| ((bi * self.h + iy0) * self.w + ix0) * self.c)
    }

    /// [`RowSource::gather`] of columns `k0..k0 + dst.len()` of row `m`
    /// with that range's [`Self::interior_runs`]: copies the runs where the
    /// window lies inside the image, the general path elsewhere.
    #[inline]
    pub fn gather_with(
        &self,
        runs: &[(usize, usize, usize)],
        hw: (usize, usize),
        m: usize,
        k0: usize,
        dst: &mut [f32],
    ) {
        match self.interior_start(m, hw) {
            Some(base) => {
                for &(o, xo, l) in runs {
                    dst[o..o + l].copy_from_slice(&self.x[base + xo..][..l]);
                }
            }
            None => RowSource::gather(self, m, k0, dst),
        }
    }
}

impl RowSource for ImageRows<'_> {
    fn rows(&self) -> usize {
        let (ho, wo) = self.out_hw();
        self.b * ho * wo
    }

    fn depth(&self) -> usize {
        self.k * self.k * self.c
    }

    fn gather(&self, m: usize, k0: usize, dst: &mut [f32]) {
        self.runs(m, k0, dst.len(), |off, src, len| {
            let out = &mut dst[off..off + len];
            match src {
                Some(s) => out.copy_from_slice(&self.x[s..s + len]),
                None => out.fill(0.0),
            }
        });
    }

    fn gather_block(
        &self,
        m0: usize,
        rows: usize,
        k0: usize,
        kc: usize,
        dst: &mut [f32],
        stride: usize,
    ) {
        let runs = self.interior_runs(k0, kc);
        let hw = self.out_hw();
        for i in 0..rows {
            self.gather_with(&runs, hw, m0 + i, k0, &mut dst[i * stride..][..kc]);
        }
    }
}

/// The transpose of an [`ImageRows`] im2col matrix: row `r` is im2col
/// column `r` (tap `(kh, kw)` = `r / c`, channel `r % c`), its depth runs
/// over the output pixels `(b, oy, ox)`. The `A` of a convolution's weight
/// gradient `dW = im2col(X)ᵀ . dY`, gathered a block at a time (each pixel
/// gives a contiguous run of channels per tap) so that the im2col matrix is
/// never stored whole.
#[derive(Debug, Clone, Copy)]
pub struct ImageColumns<'a>(pub ImageRows<'a>);

impl RowSource for ImageColumns<'_> {
    fn rows(&self) -> usize {
        self.0.depth()
    }

    fn depth(&self) -> usize {
        self.0.rows()
    }

    fn gather(&self, m: usize, k0: usize, dst: &mut [f32]) {
        let kc = dst.len();
        self.gather_block(m, 1, k0, kc, dst, kc.max(1));
    }

    fn gather_block(
        &self,
        m0: usize,
        rows: usize,
        k0: usize,
        kc: usize,
        dst: &mut [f32],
        stride: usize,
    ) {
        // eight pixels at a time: each pixel's rows are contiguous runs of
        // X (one im2col row), gathered into `tmp`, then turned into eight
        // columns of `dst` by 8x8 register transposes
        let mut tmp = [[0f32; MC]; 8];
        let hw = self.0.out_hw();
        let mut r0 = 0;
        while r0 < rows {
            let n = MC.min(rows - r0);
            // the same im2col columns (m0 + r0..) of every pixel
            let runs = self.0.interior_runs(m0 + r0, n);
            let mut j = 0;
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                while j + 8 <= kc {
                    for (p, t) in tmp.iter_mut().enumerate() {
                        self.0
                            .gather_with(&runs, hw, k0 + j + p, m0 + r0, &mut t[..n]);
                    }
                    let full = n - n % 8;
                    // SAFETY: AVX2 was detected; rows `r0..r0 + full` of
                    // columns `j..j + 8` lie inside `dst` (row `i` at
                    // `i * stride`, `stride >= kc >= j + 8`), checked below.
                    assert!(
                        (r0 + full).saturating_sub(1) * stride + j + 8 <= dst.len() || full == 0
                    );
                    unsafe {
                        transpose_8_rows(&tmp, full, dst[r0 * stride + j..].as_mut_ptr(), stride);
                    }
                    for i in full..n {
                        for (p, t) in tmp.iter().enumerate() {
                            dst[(r0 + i) * stride + j + p] = t[i];
                        }
                    }
                    j += 8;
                }
            }
            for j in j..kc {
                self.0
                    .gather_with(&runs, hw, k0 + j, m0 + r0, &mut tmp[0][..n]);
                for (i, v) in tmp[0][..n].iter().enumerate() {
                    dst[(r0 + i) * stride + j] = *v;
                }
            }
            r0 += n;
        }
    }
}

/// Writes `tmp[p][i]` to `dst[i * stride + p]` for `i < rows` (a multiple of
/// 8), `p < 8`: eight rows of `tmp` become eight columns of `dst`.
///
/// # Safety
/// AVX2 must be available and `dst[(rows - 1) * stride + 8]` in bounds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn transpose_8_rows(tmp: &[[f32; MC]; 8], rows: usize, dst: *mut f32, stride: usize) {
    use std::arch::x86_64::*;
    for c0 in (0..rows).step_by(8) {
        let r: [__m256; 8] = std::array::from_fn(|p| _mm256_loadu_ps(tmp[p].as_ptr().add(c0)));
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        let cols = [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ];
        for (i, v) in cols.iter().enumerate() {
            _mm256_storeu_ps(dst.add((c0 + i) * stride), *v);
        }
    }
}

/// What is applied to the finished sums before they are stored.
#[derive(Debug, Clone, Copy)]
pub struct Epilogue<'a> {
    /// `(N,)`.
    pub bias: &'a [f32],
    /// `(M, N)`, added after the bias.
    pub residual: Option<&'a [f32]>,
    pub relu: bool,
}

thread_local! {
    static A_BLOCK: RefCell<AlignedBuf> = RefCell::new(AlignedBuf::zeros(0));
}

/// An output pointer shared by parallel tasks that write disjoint parts
/// (tiles of a GEMM, pixels of a Winograd output, AMX row blocks).
#[derive(Clone, Copy)]
pub(super) struct OutPtr(pub(super) *mut f32);
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// (A method, so closures capture the whole `Sync` wrapper.)
    pub(super) fn at(self, off: usize) -> *mut f32 {
        self.0.wrapping_add(off)
    }
}

/// How [`gemm_many`] cuts its work into tasks: `m_blocks` blocks of
/// `block_rows` rows (a multiple of [`MR`], at most [`MC`]; the blocks as
/// even as whole tiles allow) times `n_chunks` column chunks of `per_chunk`
/// panels. A task gathers its rows of `A` once per `K` slice, so splitting
/// the columns repeats that gather per chunk: columns are split only while
/// each chunk keeps at least [`MIN_CHUNK_PANELS`] panels, and rows are cut
/// into smaller blocks after that. Either is done when there are too few
/// tasks for the threads, or too few to share out evenly (five row blocks
/// on two threads leave one thread idle for a fifth of the time; ten do not).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Split {
    block_rows: usize,
    m_blocks: usize,
    n_chunks: usize,
    per_chunk: usize,
}

/// See [`Split`].
const MIN_CHUNK_PANELS: usize = 4;

impl Split {
    fn new(m: usize, panels: usize, jobs: usize, threads: usize) -> Self {
        let tiles = m.div_ceil(MR).max(1);
        let threads = threads.max(1);
        let enough = |tasks: usize| {
            let rounds = tasks.div_ceil(threads);
            let even = tasks as f64 / (rounds * threads) as f64;
            tasks >= 2 * threads && (even >= 0.9 || rounds >= 8)
        };
        let blocks_of = |want: usize| {
            let block_rows = tiles.div_ceil(want) * MR;
            (block_rows, m.div_ceil(block_rows).max(1))
        };
        let (mut block_rows, mut m_blocks) = blocks_of(tiles.div_ceil(MC / MR));
        let mut n_chunks = 1;
        while !enough(jobs * m_blocks * n_chunks) && panels / (2 * n_chunks) >= MIN_CHUNK_PANELS {
            n_chunks *= 2;
        }
        let mut want = m_blocks;
        while !enough(jobs * m_blocks * n_chunks) && want < tiles {
            want += 1;
            (block_rows, m_blocks) = blocks_of(want);
        }
        Self {
            block_rows,
            m_blocks,
            n_chunks,
            per_chunk: panels.div_ceil(n_chunks).max(1),
        }
    }
}

/// `out (M x N) = a . b` with the epilogue, row `i` of the result at
/// `out[i * ldc..][..N]` (the residual has the same layout); runs on
/// rayon's pool. Panics unless [`available`] (callers check once at load
/// time) and the shapes agree (checked by the conv layers).
pub fn gemm<A: RowSource>(a: &A, b: &PackedB, epi: &Epilogue<'_>, out: &mut [f32], ldc: usize) {
    gemm_many(
        std::slice::from_ref(a),
        std::slice::from_ref(b),
        &[0],
        epi,
        out,
        ldc,
    );
}

/// Several same-shaped GEMMs in one parallel region: job `j` is
/// `out[offs[j]..] (M x N, row stride ldc) = a[j] . b[j]` with the epilogue
/// (a residual is indexed like `out`). One region instead of one per job
/// saves the pool's start and idle spin per job (Winograd's 16 GEMMs per
/// conv). Each job's results are bit-identical to [`gemm`] on it alone.
/// Panics as [`gemm`] does, and unless the jobs' outputs are disjoint in one
/// of two ways: side by side (offsets at least `N` apart, all within the
/// first `ldc` columns) or one after another (each job's rows end before the
/// next job's start).
pub fn gemm_many<A: RowSource>(
    a: &[A],
    b: &[PackedB],
    offs: &[usize],
    epi: &Epilogue<'_>,
    out: &mut [f32],
    ldc: usize,
) {
    assert!(
        a.len() == b.len() && a.len() == offs.len(),
        "gemm_many: job count"
    );
    let Some((a0, b0)) = a.first().zip(b.first()) else {
        return;
    };
    let (m, n, k) = (a0.rows(), b0.n(), b0.k());
    assert!(ldc >= n, "gemm: output row stride");
    assert_eq!(epi.bias.len(), n, "gemm: bias size");
    let need = if m == 0 { 0 } else { (m - 1) * ldc + n };
    for ((aj, bj), &off) in a.iter().zip(b).zip(offs) {
        assert!(
            aj.rows() == m && bj.n() == n && bj.k() == k,
            "gemm_many: jobs differ in shape"
        );
        assert_eq!(aj.depth(), k, "gemm: depth mismatch");
        assert!(out.len() >= off + need, "gemm: output size");
        if let Some(r) = epi.residual {
            assert!(r.len() >= off + need, "gemm: residual size");
        }
    }
    if m > 0 {
        let mut sorted = offs.to_vec();
        sorted.sort_unstable();
        let gaps_at_least = |d: usize| sorted.windows(2).all(|p| p[1] - p[0] >= d);
        let side_by_side = gaps_at_least(n) && sorted.last().is_some_and(|&o| o + n <= ldc);
        assert!(
            side_by_side || gaps_at_least(need),
            "gemm_many: job outputs overlap"
        );
    }
    assert!(available(), "packed GEMM needs AVX-512F or AVX2 + FMA");
    let tile_kernel = kernel::pick();
    let panels = b0.panels();
    let jobs = a.len();
    let split = Split::new(m, panels, jobs, rayon::current_num_threads());
    let (block_rows, n_chunks, per_chunk) = (split.block_rows, split.n_chunks, split.per_chunk);
    let optr = OutPtr(out.as_mut_ptr());
    let per_job = split.m_blocks * n_chunks;
    (0..jobs * per_job).into_par_iter().for_each(|t| {
        let (job, t) = (t / per_job, t % per_job);
        let (mb, nc) = (t / n_chunks, t % n_chunks);
        let (a, b, off) = (&a[job], &b[job], offs[job]);
        let m0 = mb * block_rows;
        let rows = block_rows.min(m - m0);
        let p0 = nc * per_chunk;
        let p1 = panels.min(p0 + per_chunk);
        if p0 >= p1 {
            return;
        }
        let tiles = rows.div_ceil(MR);
        A_BLOCK.with(|buf| {
            let mut buf = buf.borrow_mut();
            buf.reserve_len(block_rows.div_ceil(MR) * MR * A_STRIDE);
            let abuf = buf.as_mut_slice();
            let mut k0 = 0;
            while k0 < k {
                let kc = KC.min(k - k0);
                a.gather_block(m0, rows, k0, kc, abuf, A_STRIDE);
                for i in rows..tiles * MR {
                    abuf[i * A_STRIDE..][..kc].fill(0.0);
                }
                let last = k0 + kc == k;
                for j in p0..p1 {
                    let bp = b.panel(j, k0);
                    let cols = NR.min(n - j * NR);
                    for tile in 0..tiles {
                        let r0 = m0 + tile * MR;
                        let tile_rows = MR.min(m - r0);
                        let ap = &abuf[tile * MR * A_STRIDE..][..MR * A_STRIDE];
                        let o = off + r0 * ldc + j * NR;
                        let bias = &epi.bias[j * NR..];
                        let res = epi.residual.map(|r| &r[o..]);
                        // SAFETY: the kernel's features were checked above; the tile
                        // `rows r0..r0+tile_rows, cols j*NR..+cols` of this job lies
                        // inside `out` (and `res`), and no other task writes it.
                        unsafe {
                            tile_kernel(
                                kc,
                                ap.as_ptr(),
                                bp.as_ptr(),
                                optr.at(o),
                                ldc,
                                tile_rows,
                                cols,
                                k0 > 0,
                                last.then_some((bias.as_ptr(), res.map(|r| r.as_ptr()), epi.relu)),
                            );
                        }
                    }
                }
                k0 += kc;
            }
        });
    });
}

#[cfg(target_arch = "x86_64")]
mod kernel {
    use super::{A_STRIDE, MR, NR};
    use std::arch::x86_64::*;

    /// The signature of the tile kernels below.
    pub(super) type Tile = unsafe fn(
        usize,
        *const f32,
        *const f32,
        *mut f32,
        usize,
        usize,
        usize,
        bool,
        Option<(*const f32, Option<*const f32>, bool)>,
    );

    /// The widest tile kernel this CPU runs (callers checked `available`).
    pub(super) fn pick() -> Tile {
        if std::arch::is_x86_feature_detected!("avx512f") {
            tile_14x32
        } else {
            tile_14x32_avx2
        }
    }

    /// One register block of the AVX2 tile: rows `0..R` (from `a`, rows
    /// `A_STRIDE` apart) by `8 W` columns (from `b`, rows `NR` apart), with
    /// `R W` ymm accumulators (12 for the classic 6x16 block, 8 for the 2x32
    /// block of the tile's last two rows: enough independent sums to hide the
    /// FMA latency), each a sum over k in order. The sums are then finished
    /// as [`tile_14x32`] does (`+ C`, `+ bias`, `+ R`, ReLU) and stored to
    /// `c` (row stride `ldc`): straight from the registers when the block
    /// lies wholly inside the `rows x cols` that may be written, through a
    /// small buffer otherwise, so ragged tiles need no masks.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn block_avx2<const R: usize, const W: usize>(
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        cols: usize,
        accumulate: bool,
        epi: Option<(*const f32, Option<*const f32>, bool)>,
    ) {
        let mut acc = [[_mm256_setzero_ps(); W]; R];
        let mut ap = a;
        let mut bp = b;
        // two k per iteration: the next B row loads while this one's FMAs run
        let step = |acc: &mut [[__m256; W]; R], ap: *const f32, bp: *const f32| {
            let mut bv = [_mm256_setzero_ps(); W];
            for (w, v) in bv.iter_mut().enumerate() {
                *v = _mm256_load_ps(bp.add(8 * w));
            }
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*ap.add(r * A_STRIDE));
                for (w, s) in acc_r.iter_mut().enumerate() {
                    *s = _mm256_fmadd_ps(av, bv[w], *s);
                }
            }
        };
        for _ in 0..kc / 2 {
            step(&mut acc, ap, bp);
            step(&mut acc, ap.add(1), bp.add(NR));
            ap = ap.add(2);
            bp = bp.add(2 * NR);
        }
        if kc % 2 == 1 {
            step(&mut acc, ap, bp);
        }
        if rows >= R && cols >= 8 * W {
            let zero = _mm256_setzero_ps();
            for (r, acc_r) in acc.iter().enumerate() {
                let cr = c.add(r * ldc);
                for (w, s) in acc_r.iter().enumerate() {
                    let mut v = *s;
                    if accumulate {
                        v = _mm256_add_ps(v, _mm256_loadu_ps(cr.add(8 * w)));
                    }
                    if let Some((bias, res, relu)) = epi {
                        v = _mm256_add_ps(v, _mm256_loadu_ps(bias.add(8 * w)));
                        if let Some(res) = res {
                            v = _mm256_add_ps(v, _mm256_loadu_ps(res.add(r * ldc + 8 * w)));
                        }
                        if relu {
                            v = _mm256_max_ps(v, zero);
                        }
                    }
                    _mm256_storeu_ps(cr.add(8 * w), v);
                }
            }
            return;
        }
        let mut sums = [[0f32; NR]; R];
        for (r, acc_r) in acc.iter().enumerate() {
            for (w, s) in acc_r.iter().enumerate() {
                _mm256_storeu_ps(sums[r].as_mut_ptr().add(8 * w), *s);
            }
        }
        for (r, row) in sums.iter().enumerate().take(rows) {
            let cr = c.add(r * ldc);
            for (j, s) in row.iter().enumerate().take(cols.min(8 * W)) {
                let mut v = *s;
                if accumulate {
                    v += *cr.add(j);
                }
                if let Some((bias, res, relu)) = epi {
                    v += *bias.add(j);
                    if let Some(res) = res {
                        v += *res.add(r * ldc + j);
                    }
                    // `_mm256_max_ps(v, 0)`'s result for NaN and -0.0 too
                    if relu {
                        v = if v > 0.0 { v } else { 0.0 };
                    }
                }
                *cr.add(j) = v;
            }
        }
    }

    /// [`tile_14x32`] on AVX2 + FMA, same layout, contract and arithmetic
    /// (a per-element sum over k in order, then `+ C`, `+ bias`, `+ R`,
    /// ReLU): rows 0-11 as four 6x16 blocks, rows 12-13 as one 2x32 block.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn tile_14x32_avx2(
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        cols: usize,
        accumulate: bool,
        epi: Option<(*const f32, Option<*const f32>, bool)>,
    ) {
        for half in 0..2 {
            if 16 * half >= cols {
                break;
            }
            let epi_h = epi.map(|(bias, res, relu)| {
                (bias.add(16 * half), res.map(|r| r.add(16 * half)), relu)
            });
            for r0 in [0, 6] {
                if r0 >= rows {
                    break;
                }
                let epi_r =
                    epi_h.map(|(bias, res, relu)| (bias, res.map(|p| p.add(r0 * ldc)), relu));
                block_avx2::<6, 2>(
                    kc,
                    a.add(r0 * A_STRIDE),
                    b.add(16 * half),
                    c.add(r0 * ldc + 16 * half),
                    ldc,
                    rows - r0,
                    cols - 16 * half,
                    accumulate,
                    epi_r,
                );
            }
        }
        if rows > 12 {
            let epi_r = epi.map(|(bias, res, relu)| (bias, res.map(|p| p.add(12 * ldc)), relu));
            block_avx2::<2, 4>(
                kc,
                a.add(12 * A_STRIDE),
                b,
                c.add(12 * ldc),
                ldc,
                rows - 12,
                cols,
                accumulate,
                epi_r,
            );
        }
    }

    /// One `MR x NR` tile: `C = [C +] A_panel . B_panel`, then optionally
    /// `+ bias [+ R]` and ReLU. `a`: `MR` rows `A_STRIDE` apart, `kc` deep;
    /// `b`: `kc x NR`, 64-byte aligned; `c`/`res`: row stride `ldc`; only
    /// `rows x cols` are read or written.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn tile_14x32(
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        cols: usize,
        accumulate: bool,
        epi: Option<(*const f32, Option<*const f32>, bool)>,
    ) {
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        let mut ap = a;
        let mut bp = b;
        for _ in 0..kc {
            let b0 = _mm512_load_ps(bp);
            let b1 = _mm512_load_ps(bp.add(16));
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ap.add(r * A_STRIDE));
                acc_r[0] = _mm512_fmadd_ps(av, b0, acc_r[0]);
                acc_r[1] = _mm512_fmadd_ps(av, b1, acc_r[1]);
            }
            ap = ap.add(1);
            bp = bp.add(NR);
        }
        let masks: [__mmask16; 2] = [
            if cols >= 16 {
                0xffff
            } else {
                (1u16 << cols) - 1
            },
            if cols >= 32 {
                0xffff
            } else if cols > 16 {
                (1u16 << (cols - 16)) - 1
            } else {
                0
            },
        ];
        let zero = _mm512_setzero_ps();
        for (r, acc_r) in acc.iter().enumerate() {
            if r >= rows {
                break;
            }
            let cr = c.add(r * ldc);
            for h in 0..2 {
                let mk = masks[h];
                let mut v = acc_r[h];
                if accumulate {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mk, cr.add(16 * h)));
                }
                if let Some((bias, res, relu)) = epi {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mk, bias.add(16 * h)));
                    if let Some(res) = res {
                        let rr = res.add(r * ldc + 16 * h);
                        v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mk, rr));
                    }
                    if relu {
                        v = _mm512_max_ps(v, zero);
                    }
                }
                _mm512_mask_storeu_ps(cr.add(16 * h), mk, v);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod kernel {
    pub(super) type Tile = unsafe fn(
        usize,
        *const f32,
        *const f32,
        *mut f32,
        usize,
        usize,
        usize,
        bool,
        Option<(*const f32, Option<*const f32>, bool)>,
    );

    pub(super) fn pick() -> Tile {
        tile_14x32
    }

    /// Never called: [`super::available`] is false off x86-64.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn tile_14x32(
        _kc: usize,
        _a: *const f32,
        _b: *const f32,
        _c: *mut f32,
        _ldc: usize,
        _rows: usize,
        _cols: usize,
        _accumulate: bool,
        _epi: Option<(*const f32, Option<*const f32>, bool)>,
    ) {
        unreachable!("packed GEMM needs x86-64")
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{check_cases, pseudo, RAGGED};
    use super::*;

    #[test]
    #[should_panic(expected = "job outputs overlap")]
    fn gemm_many_refuses_overlapping_outputs() {
        let x = vec![1f32; 4 * 3];
        let rows = StridedRows {
            x: &x,
            rows: 4,
            depth: 3,
            ld: 3,
            off: 0,
        };
        let b = PackedB::new(&[1f32; 3 * 2], 3, 2);
        let bias = [0f32; 2];
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            relu: false,
        };
        let mut out = vec![0f32; 16];
        // offsets 1 apart with N = 2: the jobs would write the same floats
        gemm_many(&[rows, rows], &[b.clone(), b], &[0, 1], &epi, &mut out, 4);
    }

    #[test]
    fn packed_gemm_matches_a_triple_loop_on_ragged_shapes() {
        if !available() {
            eprintln!("no AVX-512F or AVX2: packed GEMM not tested on this CPU");
            return;
        }
        check_cases(
            &RAGGED,
            PackedB::new,
            |a, b, epi, out, ldc| gemm(a, b, epi, out, ldc),
            <[f32]>::to_vec,
            |i, _, g, r| {
                assert!(
                    (g - r).abs() <= 1e-4 * (1.0 + r.abs()),
                    "case {i}: {g} vs {r}"
                );
            },
        );
    }

    #[test]
    fn splits_cover_every_row_and_panel_and_share_out_evenly() {
        for m in [1, 13, 14, 64, 111, 112, 113, 512, 576, 4608, 32768] {
            for panels in [1, 2, 3, 16, 144] {
                for jobs in [1, 16] {
                    for threads in [1, 2, 3, 8] {
                        let s = Split::new(m, panels, jobs, threads);
                        assert_eq!(s.block_rows % MR, 0, "{s:?}");
                        assert!(s.block_rows <= MC && s.block_rows >= MR, "{s:?}");
                        assert!(s.m_blocks * s.block_rows >= m, "rows lost: {s:?}");
                        assert!((s.m_blocks - 1) * s.block_rows < m, "empty block: {s:?}");
                        assert!(s.n_chunks * s.per_chunk >= panels, "panels lost: {s:?}");
                        assert!(s.n_chunks <= panels.max(1), "{s:?}");
                    }
                }
            }
        }
        // the last ResNet stage at batch 8: 512 rows are 5 blocks of 112; on
        // two threads the columns are split in two so that 10 tasks share out
        let s = Split::new(512, 16, 1, 2);
        assert_eq!((s.block_rows, s.m_blocks, s.n_chunks), (112, 5, 2));
        // at batch 1 (64 rows, one block) four chunks of four panels
        let s = Split::new(64, 16, 1, 2);
        assert_eq!((s.m_blocks, s.n_chunks, s.per_chunk), (1, 4, 4));
        // 576 rows (a 64-channel weight gradient): 6 even blocks of 7 tiles
        let s = Split::new(576, 2, 1, 2);
        assert_eq!((s.block_rows, s.m_blocks, s.n_chunks), (98, 6, 1));
        // the stem's weight gradient (147 rows, 2 panels): smaller row blocks
        // rather than column chunks of one panel that would gather A twice
        let s = Split::new(147, 2, 1, 2);
        assert_eq!((s.block_rows, s.m_blocks, s.n_chunks), (42, 4, 1));
    }

    #[test]
    fn image_columns_are_the_transpose_of_image_rows_and_blocks_match_rows() {
        // (b, h, w, c, k, stride, pad): padding, stride 2, taps that split a
        // block, more rows (180) than one block gathers at once (112)
        for (b, h, w, c, k, stride, pad) in [
            (2, 5, 6, 3, 3, 1, 1),
            (1, 7, 5, 17, 3, 2, 1),
            (3, 4, 4, 5, 1, 2, 0),
            (1, 9, 9, 2, 7, 2, 3),
            (1, 6, 6, 20, 3, 1, 1),
        ] {
            let x = pseudo(b * h * w * c, (c * k) as u32);
            let rows = ImageRows {
                x: &x,
                b,
                h,
                w,
                c,
                k,
                stride,
                pad,
            };
            let cols = ImageColumns(rows);
            let (m, kk) = (rows.rows(), rows.depth());
            assert_eq!((cols.rows(), cols.depth()), (kk, m));
            let mut full = vec![0f32; m * kk];
            for p in 0..m {
                rows.gather(p, 0, &mut full[p * kk..][..kk]);
            }
            // ImageRows' own block gather (inside windows through their
            // precomputed runs) gives the same rows
            for (m0, n_rows, k0, kc) in
                [(0, m, 0, kk), (1, m - 1, 2, kk - 3), (m - 1, 1, kk - 1, 1)]
            {
                let ld = kc + 2;
                let mut dst = vec![f32::NAN; n_rows * ld];
                rows.gather_block(m0, n_rows, k0, kc, &mut dst, ld);
                for i in 0..n_rows {
                    assert_eq!(
                        &dst[i * ld..][..kc],
                        &full[(m0 + i) * kk + k0..][..kc],
                        "rows {:?}, block {:?}, row {i}",
                        (b, h, w, c, k, stride, pad),
                        (m0, n_rows, k0, kc)
                    );
                }
            }
            // blocks at odd offsets, a destination stride wider than the block
            for (m0, n_rows, k0, kc) in [
                (0, kk, 0, m),
                (1, (kk - 1).min(5), 2, m - 3),
                (kk - 1, 1, m - 1, 1),
            ] {
                let ld = kc + 3;
                let mut dst = vec![f32::NAN; n_rows * ld];
                cols.gather_block(m0, n_rows, k0, kc, &mut dst, ld);
                for i in 0..n_rows {
                    for j in 0..kc {
                        assert_eq!(
                            dst[i * ld + j],
                            full[(k0 + j) * kk + m0 + i],
                            "case {:?} block {:?}: ({i}, {j})",
                            (b, h, w, c, k, stride, pad),
                            (m0, n_rows, k0, kc)
                        );
                    }
                }
                let mut row = vec![f32::NAN; kc];
                cols.gather(m0, k0, &mut row);
                assert_eq!(
                    row,
                    (0..kc)
                        .map(|j| full[(k0 + j) * kk + m0])
                        .collect::<Vec<_>>()
                );
            }
        }
    }
}
