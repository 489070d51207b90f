//! Strided single-precision GEMM over `matrixmultiply`, split across rayon.
//!
//! matrixmultiply picks its AVX-512 / AVX2+FMA / SSE micro-kernel at run time; we build it
//! without its own threading and split C into column or row blocks here instead. Each
//! element of C is then summed by matrixmultiply over k in the same blocked order no
//! matter which block (or thread) computes it, so the split never changes a bit.

use rayon::prelude::*;

/// A raw pointer that may cross threads; every user writes disjoint elements through it.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr<T>(pub *mut T);
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

impl<T> SendPtr<T> {
    /// Accessing the pointer through a method makes closures capture the whole wrapper
    /// (which is Send) rather than its raw field.
    #[inline(always)]
    pub fn get(self) -> *mut T {
        self.0
    }
}

/// Below this many multiply-adds a GEMM runs on the calling thread.
const PAR_MIN_MACS: usize = 1 << 18;
/// Smallest multiply-adds per parallel block: enough to amortise packing of A or B.
const BLOCK_MACS: usize = 1 << 22;

/// C = alpha * A * B + beta * C on the calling thread (matrixmultiply::sgemm).
///
/// # Safety
/// The pointers and strides must describe valid m x k, k x n and m x n matrices; C must
/// not alias A or B. With beta == 0, C is write-only (it may hold NaN).
#[allow(clippy::too_many_arguments)]
#[inline]
pub unsafe fn sgemm_serial(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
    csc: isize,
) {
    crate::counters::gemm(m, k, n);
    if m == 0 || n == 0 {
        return;
    }
    matrixmultiply::sgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
}

/// Strided GEMM C = alpha * A * B + beta * C, split over rayon into blocks of rows of C
/// (when m >= n) or of columns. matrixmultiply sums each element over k in the same
/// fixed blocks whatever the block of C it sits in, so the result does not depend on the
/// split or the thread count.
///
/// # Safety
/// As [`sgemm_serial`]: valid matrices, C not aliasing A or B, and C's elements distinct
/// (no zero or overlapping strides).
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
    csc: isize,
) {
    let macs = m.saturating_mul(n).saturating_mul(k.max(1));
    if macs < PAR_MIN_MACS {
        sgemm_serial(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
        return;
    }
    let split_rows = m >= n;
    let (len, _) = if split_rows { (m, n) } else { (n, m) };
    // Few, large blocks: every block re-packs the whole other operand, so splitting finer
    // than a few blocks per thread only adds packing. (Using the thread count here is
    // safe: the arithmetic of each element does not depend on the split.)
    let want = (macs / BLOCK_MACS).clamp(1, 4 * rayon::current_num_threads());
    let block = len.div_ceil(want).div_ceil(32) * 32;
    let blocks = len.div_ceil(block);
    if blocks <= 1 {
        sgemm_serial(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
        return;
    }
    let (ap, bp, cp) = (SendPtr(a as *mut f32), SendPtr(b as *mut f32), SendPtr(c));
    (0..blocks).into_par_iter().for_each(|i| {
        let s = i * block;
        let l = block.min(len - s);
        // SAFETY: each block addresses a disjoint row (or column) range of C.
        unsafe {
            if split_rows {
                sgemm_serial(
                    l,
                    k,
                    n,
                    alpha,
                    ap.get().offset(s as isize * rsa),
                    rsa,
                    csa,
                    bp.get(),
                    rsb,
                    csb,
                    beta,
                    cp.get().offset(s as isize * rsc),
                    rsc,
                    csc,
                );
            } else {
                sgemm_serial(
                    m,
                    k,
                    l,
                    alpha,
                    ap.get(),
                    rsa,
                    csa,
                    bp.get().offset(s as isize * csb),
                    rsb,
                    csb,
                    beta,
                    cp.get().offset(s as isize * csc),
                    rsc,
                    csc,
                );
            }
        }
    });
}

/// Safe row-major GEMM: C [m, n] = alpha * A [m, k] * B + beta * C, where B is [k, n], or
/// [n, k] with `trans_b`. Panics only on slice lengths that do not match (m, k, n), which
/// is a programming error inside great-infer, not a user shape.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    b: &[f32],
    trans_b: bool,
    beta: f32,
    c: &mut [f32],
) {
    assert!(
        a.len() >= m * k && b.len() >= k * n && c.len() >= m * n,
        "gemm: slice lengths"
    );
    let (rsb, csb) = if trans_b {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    // SAFETY: lengths checked above; c is a distinct &mut slice.
    unsafe {
        sgemm(
            m,
            k,
            n,
            alpha,
            a.as_ptr(),
            k as isize,
            1,
            b.as_ptr(),
            rsb,
            csb,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}
