//! GEMM with a left operand packed once: C (m x n) = A (m x k) * B (k x n), for A that
//! never changes (a layer's weights) and B written by the caller in column panels.
//!
//! matrixmultiply packs both operands on every call; for the Winograd GEMMs of the GRU
//! (the same transformed kernels 32 iterations x 16 or 36 tile positions x every block)
//! that repacking was ~11-16% of all samples. Here A is packed at load into panels of MR
//! rows (for each k, the MR values of one column), the caller writes B in panels of NR
//! columns (the Winograd input transform produces them in that layout), and a
//! register-tiled MR x NR micro-kernel per ISA streams both contiguously. Each element
//! of C is one sequential fused multiply-add chain over k, so results do not depend on
//! how C is split.

use crate::isa::Isa;

/// Rows of A per panel and columns of C per micro-tile, by ISA (16 or 12 accumulator
/// registers, leaving room for the B vectors and the broadcast).
const fn tile(isa: Isa) -> (usize, usize) {
    match isa {
        Isa::Avx512 => (8, 32),
        Isa::Avx2Fma => (6, 16),
        Isa::Portable => (1, 1),
    }
}

/// A (m x k) packed for [`Isa`]'s micro-kernel; for [`Isa::Portable`] it is kept
/// row-major and multiplied by matrixmultiply.
#[derive(Debug, Clone)]
pub struct PackedMatrix {
    isa: Isa,
    m: usize,
    k: usize,
    /// Panels of MR rows (the last zero-padded): panel p holds, for each column j of A,
    /// rows p*MR .. p*MR + MR of column j.
    data: Vec<f32>,
}

impl PackedMatrix {
    /// Packs the row-major `a` (m x k) for `isa` (which must be one this CPU runs, see
    /// [`Isa::available`]; a higher one is lowered to [`Isa::detected`]).
    pub fn new(isa: Isa, a: &[f32], m: usize, k: usize) -> Self {
        assert_eq!(
            a.len(),
            m * k,
            "PackedMatrix: {m} x {k} needs {} values",
            m * k
        );
        let isa = isa.min(Isa::detected());
        if isa == Isa::Portable {
            return Self {
                isa,
                m,
                k,
                data: a.to_vec(),
            };
        }
        let (mr, _) = tile(isa);
        let panels = m.div_ceil(mr);
        let mut data = vec![0f32; panels * mr * k];
        for p in 0..panels {
            let panel = &mut data[p * mr * k..(p + 1) * mr * k];
            for r in 0..mr.min(m - p * mr) {
                let row = &a[(p * mr + r) * k..(p * mr + r + 1) * k];
                for (j, &v) in row.iter().enumerate() {
                    panel[j * mr + r] = v;
                }
            }
        }
        Self { isa, m, k, data }
    }

    /// Rows of A per panel at `isa`'s level once lowered as [`PackedMatrix::new`] lowers
    /// it (1 at the portable level, whose row-major A is panels of one row): a caller that
    /// produces A itself writes row i, column j at `(i / mr) * mr * k + j * mr + i % mr`
    /// of a buffer of [`PackedMatrix::packed_len`] floats (every element, the last panel's
    /// padding rows as zeros) and hands it to [`PackedMatrix::from_packed`], skipping the
    /// row-major copy and its repacking.
    pub fn panel_rows(isa: Isa) -> usize {
        tile(isa.min(Isa::detected())).0
    }

    /// Floats of the packed form of an m x k matrix at `isa`'s level.
    pub fn packed_len(isa: Isa, m: usize, k: usize) -> usize {
        let mr = Self::panel_rows(isa);
        m.div_ceil(mr) * mr * k
    }

    /// A matrix already in the packed layout of [`PackedMatrix::panel_rows`] (the
    /// padding rows of the last panel zero). Panics if `data` is not
    /// [`PackedMatrix::packed_len`] long.
    pub fn from_packed(isa: Isa, m: usize, k: usize, data: Vec<f32>) -> Self {
        let isa = isa.min(Isa::detected());
        assert_eq!(
            data.len(),
            Self::packed_len(isa, m, k),
            "PackedMatrix::from_packed: {m} x {k} at {isa:?}"
        );
        Self { isa, m, k, data }
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    #[cfg(test)]
    pub(crate) fn packed_data(&self) -> &[f32] {
        &self.data
    }

    pub fn rows(&self) -> usize {
        self.m
    }

    pub fn depth(&self) -> usize {
        self.k
    }

    /// Columns per panel of B that [`PackedMatrix::gemm_panels`] expects: NR of the
    /// micro-kernel, or `None` for the portable level (B row-major, one panel of n).
    pub fn panel_width(&self) -> Option<usize> {
        match self.isa {
            Isa::Portable => None,
            isa => Some(tile(isa).1),
        }
    }

    /// C = A * B on the calling thread, B (k x n) and C (m x n) row-major with row strides
    /// `ldb`, `ldc` (C write-only). B is copied into panels first; callers that can write
    /// B in panels directly use [`PackedMatrix::gemm_panels`].
    ///
    /// # Safety
    /// `b` must be valid for k rows of n floats at stride `ldb`, `c` for m rows of n
    /// floats at stride `ldc`, and C must not overlap A or B.
    pub unsafe fn gemm(&self, n: usize, b: *const f32, ldb: usize, c: *mut f32, ldc: usize) {
        let Some(nr) = self.panel_width() else {
            return self.portable(n, b, ldb, c, ldc, false);
        };
        let k = self.k;
        let mut panels = vec![0f32; n.div_ceil(nr) * k * nr];
        for q in 0..n.div_ceil(nr) {
            let cols = nr.min(n - q * nr);
            for j in 0..k {
                std::ptr::copy_nonoverlapping(
                    b.add(j * ldb + q * nr),
                    panels.as_mut_ptr().add((q * k + j) * nr),
                    cols,
                );
            }
        }
        self.gemm_panels(n, panels.as_ptr(), c, ldc)
    }

    /// C = A * B on the calling thread with B given as ceil(n / NR) contiguous panels
    /// (NR = [`PackedMatrix::panel_width`]), panel q holding, for each of the k rows of
    /// B, its columns q*NR .. q*NR + NR (the last panel's extra lanes may hold anything:
    /// they only reach columns that are not stored). At the portable level B is the
    /// row-major k x n matrix. C is m x n row-major at stride `ldc`, write-only.
    ///
    /// # Safety
    /// `b` must be valid for the panels (or the k x n matrix), `c` for m rows of n floats
    /// at stride `ldc`, and C must not overlap A or B.
    pub unsafe fn gemm_panels(&self, n: usize, b: *const f32, c: *mut f32, ldc: usize) {
        self.gemm_panel_rows(n, b, self.k, 0, c, ldc, false)
    }

    /// [`PackedMatrix::gemm_panels`] on rows `row0 .. row0 + k` of a B with `b_rows`
    /// rows (its panels hold all of them: NR * b_rows floats each; at the portable level
    /// B is b_rows x n row-major), so one transformed input can feed layers that read
    /// different channel ranges of it. With `accumulate`, C += A * B: C holds a partial
    /// sum that the chunks of this one are added to in turn (as the chunks over k are).
    ///
    /// # Safety
    /// As for [`PackedMatrix::gemm_panels`], with row0 + k <= b_rows; with `accumulate`,
    /// C must be initialised.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn gemm_panel_rows(
        &self,
        n: usize,
        b: *const f32,
        b_rows: usize,
        row0: usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        assert!(row0 + self.k <= b_rows, "gemm_panel_rows: rows out of B");
        if self.m == 0 || n == 0 {
            return;
        }
        crate::counters::gemm(self.m, self.k, n);
        match self.isa {
            Isa::Portable => self.portable(n, b.add(row0 * n), n, c, ldc, accumulate),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => self.tiles::<8, 32>(
                n,
                b.add(row0 * 32),
                b_rows * 32,
                c,
                ldc,
                accumulate,
                x86::kernel_avx512,
            ),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => self.tiles::<6, 16>(
                n,
                b.add(row0 * 16),
                b_rows * 16,
                c,
                ldc,
                accumulate,
                x86::kernel_avx2,
            ),
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("no SIMD level off x86-64"),
        }
    }

    /// matrixmultiply on the row-major A (sgemm_serial returns at once for empty C).
    unsafe fn portable(
        &self,
        n: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        crate::gemm::sgemm_serial(
            self.m,
            self.k,
            n,
            1.0,
            self.data.as_ptr(),
            self.k as isize,
            1,
            b,
            ldb as isize,
            1,
            if accumulate { 1.0 } else { 0.0 },
            c,
            ldc as isize,
            1,
        )
    }

    /// Walks C in MR x NR micro-tiles: A panels outside (one panel stays in L1), B's
    /// panels (`panel_stride` floats apart) inside, streaming from L2. Partial tiles (the
    /// last rows, the last columns) go through a local C tile.
    #[allow(dead_code, clippy::too_many_arguments)]
    unsafe fn tiles<const MR: usize, const NR: usize>(
        &self,
        n: usize,
        b: *const f32,
        panel_stride: usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
        kernel: Kernel,
    ) {
        let k = self.k;
        let mut local = [0f32; 8 * 32];
        for p in 0..self.m.div_ceil(MR) {
            let a = self.data.as_ptr().add(p * MR * k);
            let rows = MR.min(self.m - p * MR);
            let c_rows = c.add(p * MR * ldc);
            for q in 0..n.div_ceil(NR) {
                let bp = b.add(q * panel_stride);
                let (col, cols) = (q * NR, NR.min(n - q * NR));
                if rows == MR && cols == NR {
                    kernel(k, a, bp, c_rows.add(col), ldc, accumulate);
                } else {
                    if accumulate {
                        for r in 0..rows {
                            std::ptr::copy_nonoverlapping(
                                c_rows.add(r * ldc + col),
                                local.as_mut_ptr().add(r * NR),
                                cols,
                            );
                        }
                    }
                    kernel(k, a, bp, local.as_mut_ptr(), NR, accumulate);
                    for r in 0..rows {
                        std::ptr::copy_nonoverlapping(
                            local.as_ptr().add(r * NR),
                            c_rows.add(r * ldc + col),
                            cols,
                        );
                    }
                }
            }
        }
    }
}

/// Length of the chunks of the sum over k in the micro-kernels: each chunk is summed in
/// registers and then added to C. A single chain of 384-512 products rounded ~1.4x more
/// than matrixmultiply's blocked sum (ConvGRU block, every statistic); chunks of 64 bring
/// it back below that level.
const K_CHUNK: usize = 64;

/// A micro-kernel: C (MR x NR, row stride ldc) = packed A panel (k x MR) * B panel
/// (k x NR, contiguous), or C += that product when the last argument is true.
#[allow(dead_code)]
type Kernel = unsafe fn(usize, *const f32, *const f32, *mut f32, usize, bool);

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// 8 x 32: 16 zmm accumulators, two B vectors, one broadcast per row. The sum over k
    /// runs in chunks of [`super::K_CHUNK`] whose partial sums are added into C, which keeps
    /// the rounding of long sums (k = 256..640 here) at the level of a blocked GEMM's.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; pointers as in [`super::PackedMatrix::gemm_panels`] for
    /// one full micro-tile.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn kernel_avx512(
        k: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 8;
        let mut k0 = 0;
        while k0 < k || k0 == 0 {
            let k1 = (k0 + super::K_CHUNK).min(k);
            let mut acc = [[_mm512_setzero_ps(); 2]; MR];
            for j in k0..k1 {
                let br = b.add(j * 32);
                let b0 = _mm512_loadu_ps(br);
                let b1 = _mm512_loadu_ps(br.add(16));
                let ar = a.add(j * MR);
                for (i, row) in acc.iter_mut().enumerate() {
                    let ai = _mm512_set1_ps(*ar.add(i));
                    row[0] = _mm512_fmadd_ps(ai, b0, row[0]);
                    row[1] = _mm512_fmadd_ps(ai, b1, row[1]);
                }
            }
            for (i, row) in acc.iter().enumerate() {
                let ci = c.add(i * ldc);
                let (mut r0, mut r1) = (row[0], row[1]);
                if k0 > 0 || accumulate {
                    r0 = _mm512_add_ps(_mm512_loadu_ps(ci), r0);
                    r1 = _mm512_add_ps(_mm512_loadu_ps(ci.add(16)), r1);
                }
                _mm512_storeu_ps(ci, r0);
                _mm512_storeu_ps(ci.add(16), r1);
            }
            if k1 == k {
                break;
            }
            k0 = k1;
        }
    }

    /// 6 x 16: 12 ymm accumulators, two B vectors, one broadcast per row; k in chunks as
    /// for [`kernel_avx512`].
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; pointers as for [`kernel_avx512`].
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn kernel_avx2(
        k: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 6;
        let mut k0 = 0;
        while k0 < k || k0 == 0 {
            let k1 = (k0 + super::K_CHUNK).min(k);
            let mut acc = [[_mm256_setzero_ps(); 2]; MR];
            for j in k0..k1 {
                let br = b.add(j * 16);
                let b0 = _mm256_loadu_ps(br);
                let b1 = _mm256_loadu_ps(br.add(8));
                let ar = a.add(j * MR);
                for (i, row) in acc.iter_mut().enumerate() {
                    let ai = _mm256_broadcast_ss(&*ar.add(i));
                    row[0] = _mm256_fmadd_ps(ai, b0, row[0]);
                    row[1] = _mm256_fmadd_ps(ai, b1, row[1]);
                }
            }
            for (i, row) in acc.iter().enumerate() {
                let ci = c.add(i * ldc);
                let (mut r0, mut r1) = (row[0], row[1]);
                if k0 > 0 || accumulate {
                    r0 = _mm256_add_ps(_mm256_loadu_ps(ci), r0);
                    r1 = _mm256_add_ps(_mm256_loadu_ps(ci.add(8)), r1);
                }
                _mm256_storeu_ps(ci, r0);
                _mm256_storeu_ps(ci.add(8), r1);
            }
            if k1 == k {
                break;
            }
            k0 = k1;
        }
    }
}
