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
//!
//! With [`crate::precision::Precision::Bf16`] chosen before packing, A is also rounded to
//! bf16 and laid out in pairs of k for `vdpbf16ps`, and each call converts its B panels
//! to bf16 pairs once (a thread-local buffer) before the bf16 micro-kernel runs; sums
//! stay f32 and are chunked over k as in f32.

use crate::isa::Isa;
use crate::precision::{weight_precision, Precision};
use std::cell::RefCell;

/// Rows of A per panel and columns of C per micro-tile, by ISA (16 or 12 accumulator
/// registers, leaving room for the B vectors and the broadcast).
const fn tile(isa: Isa) -> (usize, usize) {
    match isa {
        Isa::Avx512 => (8, 32),
        Isa::Avx2Fma => (6, 16),
        Isa::Portable => (1, 1),
    }
}

/// Floats in a cache line.
pub(crate) const LINE: usize = 16;

/// Floats from `buf`'s start to its first cache-line boundary, where scratch buffers of B
/// panels (and other vectors the kernels stream) are used from: a large Vec's memory
/// starts 16 bytes into a page (glibc), so without it every 64-byte load of a panel row
/// straddled two lines (a Winograd GRU layer 3-17% slower, AMD EPYC Zen 5).
pub(crate) fn line_offset(buf: &[f32]) -> usize {
    (buf.as_ptr() as usize).wrapping_neg() % 64 / 4
}

/// A (m x k) packed for [`Isa`]'s micro-kernel; for [`Isa::Portable`] it is kept
/// row-major and multiplied by matrixmultiply.
#[derive(Debug, Clone)]
pub struct PackedMatrix {
    isa: Isa,
    m: usize,
    k: usize,
    /// Panels of MR rows (the last zero-padded): panel p holds, for each column j of A,
    /// rows p*MR .. p*MR + MR of column j. Empty when `bf16` holds A.
    data: Vec<f32>,
    /// A in bf16 for the bf16 micro-kernel: panels of MR rows, for each pair of columns
    /// (2i, 2i + 1) of A the MR pairs (row r's two values adjacent; a missing last
    /// column zero).
    bf16: Option<Vec<u16>>,
}

impl PackedMatrix {
    /// Packs the row-major `a` (m x k) for `isa` (which must be one this CPU runs, see
    /// [`Isa::available`]; a higher one is lowered to [`Isa::detected`]).
    pub fn new(isa: Isa, a: &[f32], m: usize, k: usize) -> Self {
        Self::new_in(isa, weight_precision(), a, m, k)
    }

    /// [`PackedMatrix::new`] in the given precision instead of the process's weight
    /// precision (bf16 only where the level is AVX-512 and the CPU has AVX512_BF16; f32
    /// elsewhere).
    pub fn new_in(isa: Isa, precision: Precision, a: &[f32], m: usize, k: usize) -> Self {
        assert_eq!(
            a.len(),
            m * k,
            "PackedMatrix: {m} x {k} needs {} values",
            m * k
        );
        let isa = isa.min(Isa::detected());
        if isa == Isa::Portable {
            // Row-major, for matrixmultiply (never bf16: see with_precision).
            return Self::with_precision(isa, precision, m, k, a.to_vec());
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
        Self::with_precision(isa, precision, m, k, data)
    }

    /// The packed f32 `data`, converted to bf16 pairs for [`Precision::Bf16`] where this
    /// level runs it.
    fn with_precision(isa: Isa, precision: Precision, m: usize, k: usize, data: Vec<f32>) -> Self {
        let bf16 =
            (precision == Precision::Bf16 && isa == Isa::Avx512 && crate::precision::bf16_cpu())
                .then(|| bf16_pairs(&data, tile(isa).0, k));
        let data = if bf16.is_some() { Vec::new() } else { data };
        Self {
            isa,
            m,
            k,
            data,
            bf16,
        }
    }

    /// Whether this matrix multiplies in bf16.
    pub fn is_bf16(&self) -> bool {
        self.bf16.is_some()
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
        Self::from_packed_in(isa, weight_precision(), m, k, data)
    }

    /// [`PackedMatrix::from_packed`] in f32 whatever `--precision` says (operands made
    /// at run time, such as attention's keys and values).
    pub(crate) fn from_packed_f32(isa: Isa, m: usize, k: usize, data: Vec<f32>) -> Self {
        Self::from_packed_in(isa, Precision::F32, m, k, data)
    }

    fn from_packed_in(isa: Isa, precision: Precision, m: usize, k: usize, data: Vec<f32>) -> Self {
        let isa = isa.min(Isa::detected());
        assert_eq!(
            data.len(),
            Self::packed_len(isa, m, k),
            "PackedMatrix::from_packed: {m} x {k} at {isa:?}"
        );
        Self::with_precision(isa, precision, m, k, data)
    }

    /// (rows per A panel, columns per B panel) at `isa` (lowered to what the CPU has), or
    /// `None` at the portable level, which has no panels.
    pub(crate) fn panels_at(isa: Isa) -> Option<(usize, usize)> {
        match isa.min(Isa::detected()) {
            Isa::Portable => None,
            isa => Some(tile(isa)),
        }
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
        // The portable path is counted by sgemm_serial, which it calls.
        if self.isa != Isa::Portable {
            crate::counters::gemm(self.m, self.k, n);
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(a) = &self.bf16 {
            return self.bf16_tiles(a, n, b, b_rows, row0, c, ldc, accumulate);
        }
        match self.isa {
            Isa::Portable => self.portable(n, b.add(row0 * n), n, c, ldc, accumulate),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => self.tiles_avx512(n, b.add(row0 * 32), b_rows * 32, c, ldc, accumulate),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => self.tiles::<6, 16>(
                n,
                b.add(row0 * 16),
                b_rows * 16,
                c,
                ldc,
                accumulate,
                (x86::kernel_avx2, x86::kernel_avx2_half),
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

    /// The bf16 GEMM: B's rows `row0 .. row0 + k` converted to bf16 pairs (panels of
    /// ceil(k / 2) x 32 pairs) in this thread's buffer, then the 8 x 32 bf16 micro-kernel
    /// over them, partial tiles through a local C tile as in [`PackedMatrix::tiles`].
    #[cfg(target_arch = "x86_64")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn bf16_tiles(
        &self,
        a: &[u16],
        n: usize,
        b: *const f32,
        b_rows: usize,
        row0: usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 8;
        const NR: usize = 32;
        let (k, kp) = (self.k, self.k.div_ceil(2));
        let panels = n.div_ceil(NR);
        BF16_B.with(|buf| {
            let mut buf = buf.borrow_mut();
            let need = panels * kp * 2 * NR;
            if buf.len() < need {
                buf.resize(need, 0);
            }
            for q in 0..panels {
                x86::b_to_bf16_pairs(
                    b.add(q * b_rows * NR + row0 * NR),
                    k,
                    buf.as_mut_ptr().add(q * kp * 2 * NR),
                );
            }
            let buf = &*buf;
            walk_tiles::<MR, NR>(self.m, n, c, ldc, accumulate, |p, q, ct, ldt, _| {
                x86::kernel_bf16(
                    kp,
                    a.as_ptr().add(p * MR * kp * 2),
                    buf.as_ptr().add(q * kp * 2 * NR),
                    ct,
                    ldt,
                    accumulate,
                )
            })
        })
    }

    /// [`PackedMatrix::tiles`] at the AVX-512 level, where a last panel of at most 16
    /// columns after a full one is computed with it by the 8 x 48 kernel
    /// ([`x86::kernel_avx512_wide`]); partial tiles through a local C tile.
    #[cfg(target_arch = "x86_64")]
    unsafe fn tiles_avx512(
        &self,
        n: usize,
        b: *const f32,
        panel_stride: usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 8;
        const NR: usize = 32;
        let panels = n.div_ceil(NR);
        let tail = n - (panels - 1) * NR;
        if panels < 2 || tail > NR / 2 {
            return self.tiles::<MR, NR>(
                n,
                b,
                panel_stride,
                c,
                ldc,
                accumulate,
                (x86::kernel_avx512, x86::kernel_avx512_half),
            );
        }
        // Panels 0 .. panels - 2 as usual, the last two together (32 + tail columns).
        let (head, k) = ((panels - 2) * NR, self.k);
        let wide = NR + tail;
        let mut local = [0f32; MR * 48];
        for p in 0..self.m.div_ceil(MR) {
            let rows = MR.min(self.m - p * MR);
            let a = self.data.as_ptr().add(p * MR * k);
            let c_rows = c.add(p * MR * ldc);
            for q in 0..panels - 2 {
                let bq = b.add(q * panel_stride);
                let cq = c_rows.add(q * NR);
                if rows == MR {
                    x86::kernel_avx512(k, a, bq, cq, ldc, accumulate);
                } else {
                    through_local(&mut local, NR, rows, NR, cq, ldc, accumulate, |t, ld| {
                        x86::kernel_avx512(k, a, bq, t, ld, accumulate)
                    });
                }
            }
            let bq = b.add((panels - 2) * panel_stride);
            let (bn, ch) = (bq.add(panel_stride), c_rows.add(head));
            if rows == MR {
                x86::kernel_avx512_wide(k, a, (bq, bn), (ch, wide), ldc, accumulate);
            } else {
                through_local(&mut local, 48, rows, wide, ch, ldc, accumulate, |t, ld| {
                    x86::kernel_avx512_wide(k, a, (bq, bn), (t, 48), ld, accumulate)
                });
            }
        }
    }

    /// Walks C in MR x NR micro-tiles: A panels outside (one panel stays in L1), B's
    /// panels (`panel_stride` floats apart) inside, streaming from L2. Partial tiles (the
    /// last rows, the last columns) go through a local C tile; a last panel of at most
    /// NR / 2 columns runs the `half` kernel (its first NR / 2 columns only).
    #[allow(dead_code, clippy::too_many_arguments)]
    unsafe fn tiles<const MR: usize, const NR: usize>(
        &self,
        n: usize,
        b: *const f32,
        panel_stride: usize,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
        (kernel, half): (Kernel, Kernel),
    ) {
        let k = self.k;
        walk_tiles::<MR, NR>(self.m, n, c, ldc, accumulate, |p, q, ct, ldt, cols| {
            let kernel = if cols <= NR / 2 { half } else { kernel };
            kernel(
                k,
                self.data.as_ptr().add(p * MR * k),
                b.add(q * panel_stride),
                ct,
                ldt,
                accumulate,
            )
        })
    }
}

/// Calls `tile(p, q, c, ldc, cols)` for each MR x NR micro-tile of the m x n C (A panel
/// p, B panel q, its `cols` real columns): full tiles in place, partial ones (the last
/// rows, the last columns) on a local tile (loaded from C first when `accumulate`) whose
/// stored part is copied back.
///
/// # Safety
/// `c` valid for m rows of n floats at stride `ldc`; `tile` writes MR x NR floats at its
/// pointer and stride.
unsafe fn walk_tiles<const MR: usize, const NR: usize>(
    m: usize,
    n: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    mut tile: impl FnMut(usize, usize, *mut f32, usize, usize),
) {
    let mut local = [0f32; 8 * 32];
    assert!(MR * NR <= local.len());
    for p in 0..m.div_ceil(MR) {
        let rows = MR.min(m - p * MR);
        let c_rows = c.add(p * MR * ldc);
        for q in 0..n.div_ceil(NR) {
            let (col, cols) = (q * NR, NR.min(n - q * NR));
            if rows == MR && cols == NR {
                tile(p, q, c_rows.add(col), ldc, cols);
                continue;
            }
            through_local(
                &mut local,
                NR,
                rows,
                cols,
                c_rows.add(col),
                ldc,
                accumulate,
                |t, ld| tile(p, q, t, ld, cols),
            );
        }
    }
}

/// Runs `tile(ptr, ld)` for a micro-tile of `rows` x `cols` of C (at `c`, stride `ldc`)
/// on `local` (row stride `ld`; loaded from C first when `accumulate`), whose stored
/// part is copied back.
///
/// # Safety
/// `c` valid for `rows` rows of `cols` floats at stride `ldc`; `local` holds `rows` x `ld`
/// with `cols` <= `ld`, and `tile` writes its tile's rows of `ld` floats there.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn through_local(
    local: &mut [f32],
    ld: usize,
    rows: usize,
    cols: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    tile: impl FnOnce(*mut f32, usize),
) {
    if accumulate {
        for r in 0..rows {
            std::ptr::copy_nonoverlapping(c.add(r * ldc), local.as_mut_ptr().add(r * ld), cols);
        }
    }
    tile(local.as_mut_ptr(), ld);
    for r in 0..rows {
        std::ptr::copy_nonoverlapping(local.as_ptr().add(r * ld), c.add(r * ldc), cols);
    }
}

thread_local! {
    /// B converted to bf16 pairs for the bf16 micro-kernel (grown to the largest call).
    static BF16_B: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
}

/// Bytes of this thread's bf16 B buffer.
pub(crate) fn bf16_buffer_bytes() -> usize {
    BF16_B.with(|b| b.borrow().capacity() * 2)
}

/// Frees this thread's bf16 B buffer.
pub(crate) fn release_bf16_buffer() {
    BF16_B.with(|b| *b.borrow_mut() = Vec::new());
}

/// f32 panels of `mr` rows ([`PackedMatrix`]'s layout, k columns) as bf16 pairs: for
/// each pair of columns (2i, 2i + 1), the `mr` rows' two values side by side.
fn bf16_pairs(data: &[f32], mr: usize, k: usize) -> Vec<u16> {
    use crate::precision::f32_to_bf16;
    let kp = k.div_ceil(2);
    let panels = data.len() / (mr * k).max(1);
    let mut out = vec![0u16; panels * kp * 2 * mr];
    for p in 0..panels {
        let src = &data[p * mr * k..(p + 1) * mr * k];
        let dst = &mut out[p * kp * 2 * mr..(p + 1) * kp * 2 * mr];
        for j in 0..k {
            for r in 0..mr {
                dst[(j / 2) * 2 * mr + 2 * r + j % 2] = f32_to_bf16(src[j * mr + r]);
            }
        }
    }
    out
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

    /// The 8 x 16V accumulators into C (row stride ldc), added to what C holds when `add`;
    /// of the last vector of each row only the lanes in `last` (all for a whole tile).
    ///
    /// # Safety
    /// AVX-512F; `c` valid for 8 rows of 16(V - 1) floats and the lanes of `last` at
    /// stride `ldc`.
    #[inline(always)]
    unsafe fn store_8xv<const V: usize>(
        acc: &[[__m512; V]; 8],
        c: *mut f32,
        ldc: usize,
        add: bool,
        last: __mmask16,
    ) {
        for (i, row) in acc.iter().enumerate() {
            let ci = c.add(i * ldc);
            for (v, &r) in row.iter().enumerate() {
                let at = ci.add(16 * v);
                if v + 1 < V || last == 0xFFFF {
                    let r = if add {
                        _mm512_add_ps(_mm512_loadu_ps(at), r)
                    } else {
                        r
                    };
                    _mm512_storeu_ps(at, r);
                } else {
                    let r = if add {
                        _mm512_add_ps(_mm512_maskz_loadu_ps(last, at), r)
                    } else {
                        r
                    };
                    _mm512_mask_storeu_ps(at, last, r);
                }
            }
        }
    }

    /// 8 x 16V on the first 16V columns of a B panel of 32 (V zmm accumulators a row, V B
    /// vectors, one broadcast per row). The sum over k runs in chunks of
    /// [`super::K_CHUNK`] whose partial sums are added into C, which keeps the rounding of
    /// long sums (k = 256..640 here) at the level of a blocked GEMM's. Each column gets the
    /// same products in the same order for either V, so the same bits.
    ///
    /// # Safety
    /// AVX-512F (inlined into a caller that enables it); pointers as in
    /// [`super::PackedMatrix::gemm_panels`] for one micro-tile of 8 x 16V.
    #[inline(always)]
    unsafe fn tile_avx512<const V: usize>(
        k: usize,
        a: *const f32,
        (b, b_next): (*const f32, *const f32),
        (c, last): (*mut f32, __mmask16),
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 8;
        let mut k0 = 0;
        while k0 < k || k0 == 0 {
            let k1 = (k0 + super::K_CHUNK).min(k);
            let mut acc = [[_mm512_setzero_ps(); V]; MR];
            for j in k0..k1 {
                let br = b.add(j * 32);
                // A third vector (V = 3) is the first 16 columns of the next panel.
                let bn = b_next.wrapping_add(j * 32);
                let bv: [__m512; V] = std::array::from_fn(|v| {
                    _mm512_loadu_ps(if v < 2 { br.add(16 * v) } else { bn })
                });
                let ar = a.add(j * MR);
                // The next A panel (the same row of it), so that it is in L1 when the
                // walk moves on to it: A comes from L3 (each of a Winograd layer's 36
                // transformed kernels is used for one block's tiles, then the next), and
                // waiting for it cost the micro-kernel 5-25% in a block's GEMMs with
                // distinct kernels (AMD EPYC Zen 5). A prefetch never faults, also past
                // the last panel.
                _mm_prefetch::<_MM_HINT_T0>(ar.wrapping_add(MR * k) as *const i8);
                for (i, row) in acc.iter_mut().enumerate() {
                    let ai = _mm512_set1_ps(*ar.add(i));
                    for (r, &bj) in row.iter_mut().zip(&bv) {
                        *r = _mm512_fmadd_ps(ai, bj, *r);
                    }
                }
            }
            store_8xv(&acc, c, ldc, k0 > 0 || accumulate, last);
            if k1 == k {
                break;
            }
            k0 = k1;
        }
    }

    /// 8 x 32: 16 zmm accumulators ([`tile_avx512`] with two vectors a row).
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
        tile_avx512::<2>(k, a, (b, b), (c, 0xFFFF), ldc, accumulate)
    }

    /// 8 x 48: a full panel `b` and the first 16 columns of the next one, `b_next` (24
    /// zmm accumulators). For a last panel of at most 16 columns after a full one: the
    /// 8 x 16 kernel that would run on it alone does 9 loads per 8 FMAs and was 41% slower
    /// a column than this one (one tile row of 78 Winograd tiles is panels of 32, 32 and
    /// 14). The same bits (each column's sum in the same order).
    ///
    /// C's columns 32 .. `cols` of the tile are stored through a lane mask: the copies of
    /// a local tile for them (`memcpy` calls) had cost 4% of a GRU loop.
    ///
    /// # Safety
    /// As [`kernel_avx512`], with `b_next` the next panel, 32 < `cols` <= 48, and `c`
    /// valid for 8 rows of `cols` floats at stride `ldc`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn kernel_avx512_wide(
        k: usize,
        a: *const f32,
        (b, b_next): (*const f32, *const f32),
        (c, cols): (*mut f32, usize),
        ldc: usize,
        accumulate: bool,
    ) {
        let last = ((1u32 << (cols - 32)) - 1) as __mmask16;
        tile_avx512::<3>(k, a, (b, b_next), (c, last), ldc, accumulate)
    }

    /// [`kernel_avx512`] on the first 16 columns of the B panel only (8 x 16, 8 zmm
    /// accumulators): for a last panel with at most 16 real columns, which the full kernel
    /// would compute at 32 (a 1/4-resolution row of 78 Winograd tiles is panels of 32, 32
    /// and 14). The same bits.
    ///
    /// # Safety
    /// As [`kernel_avx512`]; `c` valid for 8 rows of 16 floats at stride `ldc`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn kernel_avx512_half(
        k: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        tile_avx512::<1>(k, a, (b, b), (c, 0xFFFF), ldc, accumulate)
    }

    /// 6 x 8V on the first 8V columns of a B panel of 16 (V ymm accumulators a row), k in
    /// chunks as in [`tile_avx512`]; the same bits for either V.
    ///
    /// # Safety
    /// AVX2 and FMA (inlined into a caller that enables them); pointers as for
    /// [`tile_avx512`], one micro-tile of 6 x 8V.
    #[inline(always)]
    unsafe fn tile_avx2<const V: usize>(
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
            let mut acc = [[_mm256_setzero_ps(); V]; MR];
            for j in k0..k1 {
                let br = b.add(j * 16);
                let bv: [__m256; V] = std::array::from_fn(|v| _mm256_loadu_ps(br.add(8 * v)));
                let ar = a.add(j * MR);
                for (i, row) in acc.iter_mut().enumerate() {
                    let ai = _mm256_broadcast_ss(&*ar.add(i));
                    for (r, &bj) in row.iter_mut().zip(&bv) {
                        *r = _mm256_fmadd_ps(ai, bj, *r);
                    }
                }
            }
            for (i, row) in acc.iter().enumerate() {
                let ci = c.add(i * ldc);
                for (v, &r) in row.iter().enumerate() {
                    let r = if k0 > 0 || accumulate {
                        _mm256_add_ps(_mm256_loadu_ps(ci.add(8 * v)), r)
                    } else {
                        r
                    };
                    _mm256_storeu_ps(ci.add(8 * v), r);
                }
            }
            if k1 == k {
                break;
            }
            k0 = k1;
        }
    }

    /// 6 x 16: 12 ymm accumulators ([`tile_avx2`] with two vectors a row).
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
        tile_avx2::<2>(k, a, b, c, ldc, accumulate)
    }

    /// [`kernel_avx2`] on the first 8 columns of the B panel only (6 x 8), for a last
    /// panel with at most 8 real columns, as [`kernel_avx512_half`] (same bits).
    ///
    /// # Safety
    /// As [`kernel_avx2`]; `c` valid for 6 rows of 8 floats at stride `ldc`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn kernel_avx2_half(
        k: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        tile_avx2::<1>(k, a, b, c, ldc, accumulate)
    }

    /// 8 x 32 in bf16: 16 zmm f32 accumulators, each `vdpbf16ps` adding two products
    /// (k = 2i, 2i + 1) per lane; `kp` pairs of k, summed in chunks of
    /// [`super::K_CHUNK`] / 2 pairs whose partial sums are added into C as in f32.
    ///
    /// # Safety
    /// The CPU must have AVX-512F/BW and AVX512_BF16; `a` holds kp x 8 pairs, `b` kp x 32
    /// pairs, `c` one full micro-tile.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn kernel_bf16(
        kp: usize,
        a: *const u16,
        b: *const u16,
        c: *mut f32,
        ldc: usize,
        accumulate: bool,
    ) {
        const MR: usize = 8;
        let chunk = super::K_CHUNK / 2;
        let mut p0 = 0;
        while p0 < kp || p0 == 0 {
            let p1 = (p0 + chunk).min(kp);
            let mut acc = [[_mm512_setzero_ps(); 2]; MR];
            for j in p0..p1 {
                let br = b.add(j * 64);
                let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(br as *const _));
                let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(br.add(32) as *const _));
                let ar = a.add(j * 2 * MR) as *const i32;
                for (i, row) in acc.iter_mut().enumerate() {
                    let ai: __m512bh =
                        std::mem::transmute(_mm512_set1_epi32(ar.add(i).read_unaligned()));
                    row[0] = _mm512_dpbf16_ps(row[0], ai, b0);
                    row[1] = _mm512_dpbf16_ps(row[1], ai, b1);
                }
            }
            store_8xv(&acc, c, ldc, p0 > 0 || accumulate, 0xFFFF);
            if p1 == kp {
                break;
            }
            p0 = p1;
        }
    }

    /// One B panel (k rows of 32 f32, contiguous) as ceil(k / 2) rows of 32 bf16 pairs
    /// (rows 2i and 2i + 1 of a column side by side; a missing last row zero), rounded to
    /// nearest even.
    ///
    /// # Safety
    /// The CPU must have AVX-512F/BW and AVX512_BF16; `b` holds k x 32 floats, `out`
    /// room for ceil(k / 2) x 64 values.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn b_to_bf16_pairs(b: *const f32, k: usize, out: *mut u16) {
        // cvtne2ps gives [row 2i's 16 columns, row 2i+1's 16 columns]: interleave them.
        let idx = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20,
            4, 19, 3, 18, 2, 17, 1, 16, 0,
        );
        for i in 0..k.div_ceil(2) {
            let r0 = b.add(2 * i * 32);
            let (lo1, hi1) = if 2 * i + 1 < k {
                let r1 = r0.add(32);
                (_mm512_loadu_ps(r1), _mm512_loadu_ps(r1.add(16)))
            } else {
                (_mm512_setzero_ps(), _mm512_setzero_ps())
            };
            let lo: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(lo1, _mm512_loadu_ps(r0)));
            let hi: __m512i =
                std::mem::transmute(_mm512_cvtne2ps_pbh(hi1, _mm512_loadu_ps(r0.add(16))));
            let o = out.add(i * 64);
            _mm512_storeu_si512(o as *mut _, _mm512_permutexvar_epi16(idx, lo));
            _mm512_storeu_si512(o.add(32) as *mut _, _mm512_permutexvar_epi16(idx, hi));
        }
    }
}
