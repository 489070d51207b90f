//! The multiply-adds the kernels execute, counted process-wide for `--timings`' effective
//! GFLOP/s per stage: one relaxed atomic add per GEMM call (a call is a block of at least
//! thousands of multiply-adds), so counting costs nothing measurable and is always on.
//!
//! Counted: every GEMM (matrixmultiply's, through [`crate::gemm`], and the packed
//! microkernel of [`crate::packed`]), which is where the convolutions (im2col, pointwise,
//! Winograd), the attention and the correlation lookups spend their multiply-adds, and the
//! direct 2-D and 3-D convolutions (at their definition's count, as im2col's GEMM). Not
//! counted: depthwise and few-output convolutions, sampling and elementwise work (they
//! are memory-bound, and a small share of any network's multiply-adds).

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

static GEMM: AtomicU64 = AtomicU64::new(0);
static WINOGRAD_EXECUTED: AtomicU64 = AtomicU64::new(0);
static WINOGRAD_DIRECT: AtomicU64 = AtomicU64::new(0);

/// Multiply-adds since the process started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MacCount {
    /// What the kernels really executed (a Winograd convolution's own GEMMs).
    pub executed: u64,
    /// The same work at the direct definition's count (a Winograd convolution's outputs
    /// at 9 multiply-adds per input channel; everything else as executed).
    pub direct: u64,
}

impl MacCount {
    /// The multiply-adds between `earlier` and this count.
    pub fn since(self, earlier: MacCount) -> MacCount {
        MacCount {
            executed: self.executed.saturating_sub(earlier.executed),
            direct: self.direct.saturating_sub(earlier.direct),
        }
    }
}

/// The counts now.
pub fn mac_count() -> MacCount {
    let (gemm, wexec, wdirect) = (
        GEMM.load(Relaxed),
        WINOGRAD_EXECUTED.load(Relaxed),
        WINOGRAD_DIRECT.load(Relaxed),
    );
    MacCount {
        executed: gemm,
        direct: gemm.saturating_sub(wexec) + wdirect,
    }
}

/// A GEMM of `m x k` by `k x n`.
pub(crate) fn gemm(m: usize, k: usize, n: usize) {
    GEMM.fetch_add((m as u64) * (k as u64) * (n as u64), Relaxed);
}

/// A Winograd block's GEMMs (`executed` multiply-adds, also counted by [`gemm`]) and the
/// direct definition's count for the outputs they make.
pub(crate) fn winograd(executed: u64, direct: u64) {
    WINOGRAD_EXECUTED.fetch_add(executed, Relaxed);
    WINOGRAD_DIRECT.fetch_add(direct, Relaxed);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_winograd_conv_counts_its_gemms_and_four_times_them_direct() {
        // 3x3, 32 -> 16 channels on 8 x 12 (stride 1, pad 1): F(4x4) tiles 2 x 3.
        let (c, o, h, w) = (32, 16, 8, 12);
        let x = great_tensor::Tensor::from_fn(&[1, c, h, w], |i| (i % 7) as f32 * 0.1);
        let wt = great_tensor::Tensor::from_fn(&[o, c, 3, 3], |i| (i % 5) as f32 * 0.01);
        let conv = crate::PreparedConv2d::with_winograd_tile(
            wt,
            None,
            crate::Conv2dParams::new(1, 1),
            crate::WinogradTile::F4,
        )
        .unwrap();
        // Other tests run GEMMs at the same time: count the difference, at least this one's.
        let before = mac_count();
        conv.forward(&x).unwrap();
        let d = mac_count().since(before);
        let tiles = (h / 4 * (w / 4)) as u64;
        assert!(d.executed >= 36 * (c * o) as u64 * tiles, "{d:?}");
        assert!(d.direct >= 9 * (c * o * h * w) as u64, "{d:?}");
    }
}
