//! bf16 GEMM on the AMX tile unit (x86-64 Linux with AMX-BF16, detected at
//! run time and enabled with `arch_prctl(ARCH_REQ_XCOMP_PERM)`).
//!
//! Same contract as [`super::gemm::gemm`]: `C (M x N) = A (M x K) . B (K x N)
//! + bias [+ R] [ReLU]`, row-major, `A` gathered from a [`RowSource`] (the
//! im2col view of an NHWC image), but `A` and `B` are rounded to bf16
//! (round-to-nearest-even) and the products are summed in fp32 by
//! `tdpbf16ps`.
//!
//! * `B` is packed once at load time ([`PackedBf16`]) into 32-column panels,
//!   `K` padded with zeros to a multiple of 32, each 16-column half of a
//!   32-deep slice one 1 KiB tile in the "pair" layout `tdpbf16ps` expects:
//!   tile row `r`, column `c` holds `(B[2r][c], B[2r+1][c])`.
//! * Each task gathers its [`MC`] rows of `A` in fp32 (the fp32 engine's
//!   gather), converts them to bf16 with `vcvtneps2bf16` into a thread-local
//!   block, and multiplies it with its column panels: 2 x 2 tiles of 16 x 16
//!   fp32 accumulators (tmm0-3), two A tiles (tmm4-5) and two B tiles
//!   (tmm6-7) per 32-deep step, over the whole `K`.
//! * The accumulators go to a small buffer, and bias, residual and ReLU are
//!   applied with AVX-512 as they are stored (masked for ragged edges).
//!
//! Each output is summed in the same order wherever its row lies, so a batch
//! gives the same values as single calls (tested bit for bit).

use super::gemm::{Epilogue, ImageRows, RowSource};
use rayon::prelude::*;
use std::cell::RefCell;
use std::sync::OnceLock;

/// Columns of a packed panel (two 16-column tiles).
pub const NP: usize = 32;
/// `K` per tile step (32 bf16 = one 64-byte tile row).
pub const KB: usize = 32;
/// Rows per task: two 32-row register blocks.
const MC: usize = 64;
/// bf16 padding after each row of the `A` block (one cache line), so the 16
/// rows of a tile load do not share cache sets.
const A_PAD: usize = 32;

/// Why the AMX engine is not available.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AmxUnavailable {
    #[error("the CPU has no AMX-BF16 / AVX512-BF16")]
    NoCpuSupport,
    #[error(
        "the kernel refused AMX tile state (arch_prctl(ARCH_REQ_XCOMP_PERM) failed: errno {0})"
    )]
    NotPermitted(i32),
    #[error("AMX is only supported on x86-64 Linux")]
    Unsupported,
}

/// Whether this CPU and OS run the AMX kernels (checked, and the tile state
/// requested from Linux, once per process). Ignores `FUSIONLOC_NO_AMX`: that
/// override belongs to [`super::precision::Precision::resolve`].
pub fn hw_support() -> Result<(), AmxUnavailable> {
    static SUPPORT: OnceLock<Result<(), AmxUnavailable>> = OnceLock::new();
    SUPPORT.get_or_init(detect).clone()
}

pub fn available() -> bool {
    hw_support().is_ok()
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> Result<(), AmxUnavailable> {
    // (std's detection of the AMX flags is not stable yet: read CPUID leaf
    // 7 directly; EDX bit 22 = AMX-BF16, bit 24 = AMX-TILE)
    // SAFETY: CPUID leaf 7 exists on every x86-64 CPU with AVX-512 (the
    // intrinsic is safe since Rust 1.94, unsafe before).
    let amx = std::arch::is_x86_feature_detected!("avx512f") && {
        #[allow(unused_unsafe)]
        let l7 = unsafe { std::arch::x86_64::__cpuid_count(7, 0) };
        l7.edx & (1 << 22) != 0 && l7.edx & (1 << 24) != 0
    };
    let cpu = amx
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("avx512bf16");
    if !cpu {
        return Err(AmxUnavailable::NoCpuSupport);
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl with this request only changes the process's
    // permitted xsave features; it reads no memory of ours.
    let r = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    if r != 0 {
        let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
        return Err(AmxUnavailable::NotPermitted(errno));
    }
    Ok(())
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> Result<(), AmxUnavailable> {
    Err(AmxUnavailable::Unsupported)
}

/// fp32 -> bf16, round to nearest even (NaN stays NaN), as `vcvtneps2bf16`.
pub fn to_bf16(x: f32) -> u16 {
    half::bf16::from_f32(x).to_bits()
}

/// bf16 bits -> fp32 (exact).
pub fn from_bf16(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// A u16 buffer whose first element is 64-byte aligned.
#[derive(Debug, Clone, Default)]
struct AlignedU16 {
    raw: Vec<u16>,
    off: usize,
    len: usize,
}

impl AlignedU16 {
    fn zeros(len: usize) -> Self {
        let raw = vec![0u16; len + 32];
        let misalign = (raw.as_ptr() as usize % 64) / 2;
        let off = (32 - misalign) % 32;
        Self { raw, off, len }
    }

    fn as_slice(&self) -> &[u16] {
        &self.raw[self.off..self.off + self.len]
    }

    fn as_mut_slice(&mut self) -> &mut [u16] {
        &mut self.raw[self.off..self.off + self.len]
    }
}

/// `B (K x N)` in bf16, packed for `tdpbf16ps`: `ceil(N / 32)` panels, each
/// `ceil(K / 32)` steps of two 16 x 16-pair tiles (1 KiB each, 64-byte rows),
/// zero-padded in `K` and `N`.
#[derive(Debug, Clone)]
pub struct PackedBf16 {
    data: AlignedU16,
    k: usize,
    n: usize,
}

impl PackedBf16 {
    /// `w`: row-major `(k, n)` fp32, rounded to bf16 here.
    pub fn new(w: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(w.len(), k * n, "PackedBf16::new: weight is not k x n");
        let steps = k.div_ceil(KB);
        let panels = n.div_ceil(NP);
        let mut data = AlignedU16::zeros(panels * steps * KB * NP);
        let d = data.as_mut_slice();
        for j in 0..panels {
            for s in 0..steps {
                for half in 0..2 {
                    let tile = &mut d[((j * steps + s) * 2 + half) * 512..][..512];
                    for r in 0..16 {
                        for c in 0..16 {
                            let col = j * NP + half * 16 + c;
                            for e in 0..2 {
                                let kk = s * KB + 2 * r + e;
                                if col < n && kk < k {
                                    tile[(r * 16 + c) * 2 + e] = to_bf16(w[kk * n + col]);
                                }
                            }
                        }
                    }
                }
            }
        }
        Self { data, k, n }
    }

    /// `(k, n)` row-major fp32 values of the packed (bf16) weights.
    pub fn unpack(&self) -> Vec<f32> {
        let steps = self.k.div_ceil(KB);
        let d = self.data.as_slice();
        let mut w = vec![0f32; self.k * self.n];
        for kk in 0..self.k {
            let (s, r, e) = (kk / KB, (kk % KB) / 2, kk % 2);
            for col in 0..self.n {
                let (j, half, c) = (col / NP, (col % NP) / 16, col % 16);
                let tile = ((j * steps + s) * 2 + half) * 512;
                w[kk * self.n + col] = from_bf16(d[tile + (r * 16 + c) * 2 + e]);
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

    fn steps(&self) -> usize {
        self.k.div_ceil(KB)
    }

    fn panels(&self) -> usize {
        self.n.div_ceil(NP)
    }

    /// Panel `j`: `steps` pairs of tiles.
    fn panel_ptr(&self, j: usize) -> *const u16 {
        self.data.as_slice()[j * self.steps() * KB * NP..].as_ptr()
    }
}

/// Per-thread scratch of a task: the bf16 `A` block and the 32 x 32 fp32
/// accumulator spill.
struct Scratch {
    a: AlignedU16,
    c: super::gemm::AlignedBuf,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch {
        a: AlignedU16::zeros(0),
        c: super::gemm::AlignedBuf::zeros(32 * 32),
    });
}

/// `out (M x N) = bf16(a) . bf16(b)` (fp32 sums) with the epilogue; row `i`
/// of the result at `out[i * ldc..][..N]` (the residual has the same
/// layout). Runs on rayon's pool. Panics unless [`available`] (callers check
/// once at load time) and the shapes agree.
pub fn gemm(a: &ImageRows<'_>, b: &PackedBf16, epi: &Epilogue<'_>, out: &mut [f32], ldc: usize) {
    assert!(available(), "AMX GEMM needs AMX-BF16");
    let (m, n, k) = (a.rows(), b.n(), b.k());
    assert_eq!(a.depth(), k, "gemm: depth mismatch");
    assert!(ldc >= n, "gemm: output row stride");
    let need = if m == 0 { 0 } else { (m - 1) * ldc + n };
    assert!(out.len() >= need, "gemm: output size");
    assert_eq!(epi.bias.len(), n, "gemm: bias size");
    if let Some(r) = epi.residual {
        assert!(r.len() >= need, "gemm: residual size");
    }
    if m == 0 || n == 0 {
        return;
    }
    let panels = b.panels();
    let steps = b.steps();
    let lda = steps * KB + A_PAD;
    let m_blocks = m.div_ceil(MC);
    let want = 2 * rayon::current_num_threads();
    let mut n_chunks = 1;
    while m_blocks * n_chunks < want && n_chunks * 2 <= panels {
        n_chunks *= 2;
    }
    let per_chunk = panels.div_ceil(n_chunks);
    let optr = super::gemm::OutPtr(out.as_mut_ptr());
    // Where the im2col repeats input values (3x3 and 7x7 kernels), round the
    // image to bf16 once up front, so the gather only copies; 1x1 convs
    // round as they gather.
    let mut pre_buf = None;
    if a.k * a.k > 2 * a.stride * a.stride {
        let mut buf = super::gemm::AlignedBuf::recycled(a.x.len().div_ceil(2));
        // SAFETY: the f32 buffer holds at least `a.x.len()` u16s, is
        // 64-byte aligned and every bit pattern is a valid u16.
        let xb: &mut [u16] = unsafe {
            std::slice::from_raw_parts_mut(buf.as_mut_slice().as_mut_ptr().cast::<u16>(), a.x.len())
        };
        xb.par_chunks_mut(1 << 14)
            .zip(a.x.par_chunks(1 << 14))
            // SAFETY: AVX512-BF16 is part of `available`.
            .for_each(|(d, s)| unsafe { kernel::convert(s, d) });
        pre_buf = Some(buf);
    }
    let pre: Option<&[u16]> = pre_buf.as_ref().map(|buf| {
        // SAFETY: as above; only read from here on.
        unsafe { std::slice::from_raw_parts(buf.as_slice().as_ptr().cast::<u16>(), a.x.len()) }
    });
    (0..m_blocks * n_chunks).into_par_iter().for_each(|t| {
        let (mb, nc) = (t / n_chunks, t % n_chunks);
        let m0 = mb * MC;
        let rows = MC.min(m - m0);
        let p0 = nc * per_chunk;
        let p1 = panels.min(p0 + per_chunk);
        if p0 >= p1 {
            return;
        }
        // whole 32-row blocks (the extra rows are zeros, never stored)
        let blocks = rows.div_ceil(32);
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let s = &mut *s;
            if s.a.len < MC * lda {
                s.a = AlignedU16::zeros(MC * lda);
            }
            let abuf = s.a.as_mut_slice();
            for i in 0..blocks * 32 {
                let dst = &mut abuf[i * lda..][..steps * KB];
                if i < rows {
                    // the im2col runs, rounded to bf16 straight from the image
                    a.runs(m0 + i, 0, k, |off, src, len| {
                        let d = &mut dst[off..off + len];
                        match (src, pre) {
                            (Some(s), Some(xb)) => d.copy_from_slice(&xb[s..s + len]),
                            // SAFETY: AVX512-BF16 is part of `available`.
                            (Some(s), None) => unsafe { kernel::convert(&a.x[s..s + len], d) },
                            (None, _) => d.fill(0),
                        }
                    });
                    dst[k..].fill(0);
                } else {
                    dst.fill(0);
                }
            }
            let cbuf = s.c.as_mut_slice().as_mut_ptr();
            // SAFETY: AMX was checked above (and the tile state granted);
            // every tile load reads inside `abuf` (blocks * 32 rows of
            // `steps * 32` values) or panel `j` of `b`; the tile stores go to
            // the 32 x 32 `cbuf`; the epilogue writes rows `r0..r0 + nrows`,
            // columns `j * NP..+cols` of `out`, which no other task writes.
            unsafe {
                kernel::config();
                for j in p0..p1 {
                    let bp = b.panel_ptr(j);
                    let cols = NP.min(n - j * NP);
                    for blk in 0..blocks {
                        let r0 = m0 + blk * 32;
                        let nrows = 32.min(m - r0);
                        kernel::block_32x32(abuf[blk * 32 * lda..].as_ptr(), lda, bp, steps, cbuf);
                        let off = r0 * ldc + j * NP;
                        kernel::store(
                            cbuf,
                            optr.at(off),
                            ldc,
                            nrows,
                            cols,
                            epi.bias[j * NP..].as_ptr(),
                            epi.residual.map(|r| r[off..].as_ptr()),
                            epi.relu,
                        );
                    }
                }
                kernel::release();
            }
        });
    });
}

#[cfg(target_arch = "x86_64")]
mod kernel {
    use std::arch::asm;
    use std::arch::x86_64::*;

    /// The tile configuration: palette 1, all eight tiles 16 rows x 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    const CONFIG: TileConfig = {
        let mut c = [0u8; 64];
        c[0] = 1;
        let mut t = 0;
        while t < 8 {
            c[16 + 2 * t] = 64;
            c[48 + t] = 16;
            t += 1;
        }
        TileConfig(c)
    };

    /// Loads the tile configuration on this thread.
    ///
    /// # Safety
    /// AMX must be available and permitted.
    pub(super) unsafe fn config() {
        asm!("ldtilecfg [{0}]", in(reg) CONFIG.0.as_ptr(), options(nostack, readonly));
    }

    /// Releases this thread's tile state.
    ///
    /// # Safety
    /// AMX must be available and permitted.
    pub(super) unsafe fn release() {
        asm!("tilerelease", options(nostack, nomem));
    }

    /// `c (32 x 32 fp32, 128-byte rows) = A (32 rows, lda apart) . B panel`
    /// over `steps` 32-deep steps.
    ///
    /// # Safety
    /// [`config`] on this thread; `a` has 32 rows of `steps * 32` bf16 `lda`
    /// apart, `b` `steps * 2` tiles, `c` 4 KiB.
    #[inline]
    pub(super) unsafe fn block_32x32(
        a: *const u16,
        lda: usize,
        b: *const u16,
        steps: usize,
        c: *mut f32,
    ) {
        let stride_a = lda * 2;
        let a1 = a.add(16 * lda);
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            "2:",
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm6, [{b}  + {sb}*1]",
            "tileloadd tmm7, [{b}  + {sb}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 64",
            "add {a1}, 64",
            "add {b}, 2048",
            "dec {n}",
            "jnz 2b",
            "tilestored [{c} + {sc}*1], tmm0",
            "tilestored [{c1} + {sc}*1], tmm1",
            "tilestored [{c2} + {sc}*1], tmm2",
            "tilestored [{c3} + {sc}*1], tmm3",
            a0 = inout(reg) a => _,
            a1 = inout(reg) a1 => _,
            b = inout(reg) b => _,
            n = inout(reg) steps => _,
            sa = in(reg) stride_a,
            sb = in(reg) 64usize,
            sc = in(reg) 128usize,
            c = in(reg) c,
            c1 = in(reg) c.add(16),
            c2 = in(reg) c.add(16 * 32),
            c3 = in(reg) c.add(16 * 32 + 16),
            out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
            out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
            options(nostack),
        );
    }

    /// `dst = bf16(src)` (same length).
    ///
    /// # Safety
    /// AVX-512F/BW/VL and AVX512-BF16.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    pub(super) unsafe fn convert(src: &[f32], dst: &mut [u16]) {
        let n = src.len();
        assert_eq!(dst.len(), n);
        let mut i = 0;
        while i + 16 <= n {
            let v = _mm512_loadu_ps(src.as_ptr().add(i));
            let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
            _mm256_storeu_si256(dst.as_mut_ptr().add(i) as *mut __m256i, h);
            i += 16;
        }
        if i < n {
            let mk: __mmask16 = (1u16 << (n - i)) - 1;
            let v = _mm512_maskz_loadu_ps(mk, src.as_ptr().add(i));
            let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
            _mm256_mask_storeu_epi16(dst.as_mut_ptr().add(i) as *mut i16, mk, h);
        }
    }

    /// Stores `rows x cols` of the 32 x 32 sums `c` to `out` (row stride
    /// `ldc`) adding `bias` (and `res`, same layout as `out`), then ReLU.
    ///
    /// # Safety
    /// AVX-512F; `out`/`res` valid for `rows` rows of `cols` at `ldc`,
    /// `bias` for `cols`.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn store(
        c: *const f32,
        out: *mut f32,
        ldc: usize,
        rows: usize,
        cols: usize,
        bias: *const f32,
        res: Option<*const f32>,
        relu: bool,
    ) {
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
        let bv = [
            _mm512_maskz_loadu_ps(masks[0], bias),
            _mm512_maskz_loadu_ps(masks[1], bias.add(16)),
        ];
        let zero = _mm512_setzero_ps();
        for r in 0..rows {
            let o = out.add(r * ldc);
            for h in 0..2 {
                let mk = masks[h];
                if mk == 0 {
                    continue;
                }
                let mut v = _mm512_add_ps(_mm512_load_ps(c.add(r * 32 + 16 * h)), bv[h]);
                if let Some(res) = res {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(mk, res.add(r * ldc + 16 * h)));
                }
                if relu {
                    v = _mm512_max_ps(v, zero);
                }
                _mm512_mask_storeu_ps(o.add(16 * h), mk, v);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod kernel {
    //! Never called: [`super::available`] is false off x86-64.
    pub(super) unsafe fn config() {
        unreachable!()
    }
    pub(super) unsafe fn release() {
        unreachable!()
    }
    pub(super) unsafe fn block_32x32(
        _: *const u16,
        _: usize,
        _: *const u16,
        _: usize,
        _: *mut f32,
    ) {
        unreachable!()
    }
    pub(super) unsafe fn convert(_: &[f32], _: &mut [u16]) {
        unreachable!()
    }
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn store(
        _: *const f32,
        _: *mut f32,
        _: usize,
        _: usize,
        _: usize,
        _: *const f32,
        _: Option<*const f32>,
        _: bool,
    ) {
        unreachable!()
    }
}

#[cfg(test)]
mod tests {
    use super::super::gemm::ImageRows;
    use super::super::test_support::{check_cases, pseudo, RAGGED};
    use super::*;

    fn round(v: &[f32]) -> Vec<f32> {
        v.iter().map(|x| from_bf16(to_bf16(*x))).collect()
    }

    #[test]
    fn bf16_rounding_is_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1.0)
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
    }

    #[test]
    fn packing_round_trips_through_bf16() {
        let (k, n) = (70, 45);
        let w = pseudo(k * n, 9);
        assert_eq!(PackedBf16::new(&w, k, n).unpack(), round(&w));
    }

    /// Issue 17: the AMX kernel against a scalar reference on ragged shapes
    /// (M not a multiple of 16/32/64, K not a multiple of 32 and over many
    /// steps, N with partial tiles), with and without residual and ReLU.
    #[test]
    fn amx_gemm_matches_a_scalar_reference_on_ragged_shapes() {
        if let Err(e) = hw_support() {
            eprintln!("AMX GEMM not tested on this machine: {e}");
            return;
        }
        let mut cases = RAGGED.to_vec();
        cases.push((1, 5, 5, 200, 3, 1, 1, 33));
        check_cases(&cases, PackedBf16::new, gemm, round, |i, kdim, g, r| {
            // only the fp32 summation order differs from the reference
            assert!(
                (g - r).abs() <= 1e-5 * (kdim as f32).sqrt() * (1.0 + r.abs()),
                "case {i}: {g} vs {r}"
            );
        });
    }

    /// A batch of images gives bit-identical rows to each image alone.
    #[test]
    fn amx_gemm_rows_do_not_depend_on_the_batch() {
        if hw_support().is_err() {
            return;
        }
        let (h, w, c, n) = (9, 11, 24, 40);
        let x = pseudo(3 * h * w * c, 5);
        let wt = pseudo(9 * c * n, 6);
        let bias = pseudo(n, 7);
        let pb = PackedBf16::new(&wt, 9 * c, n);
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            relu: false,
        };
        let rows = |x: &[f32], b: usize| {
            let a = ImageRows {
                x,
                b,
                h,
                w,
                c,
                k: 3,
                stride: 1,
                pad: 1,
            };
            let mut out = vec![0f32; a.rows() * n];
            gemm(&a, &pb, &epi, &mut out, n);
            out
        };
        let all = rows(&x, 3);
        let per = h * w * n;
        for i in 0..3 {
            let one = rows(&x[i * h * w * c..(i + 1) * h * w * c], 1);
            assert_eq!(one, all[i * per..(i + 1) * per], "image {i}");
        }
    }
}
