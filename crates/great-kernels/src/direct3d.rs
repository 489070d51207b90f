//! 3x3x3, stride-1, padding-1 3-D convolutions with few channels (the cost-volume
//! hourglasses' 8-, 16- and 32-channel layers) as direct sums, at the AVX-512 level.
//!
//! Through im2col such a layer built a patch matrix 27 times its input (an 8 -> 8 layer at
//! 48 x 96 x 312: 216 rows of 1.4 M columns) for a GEMM too thin to hide it: 58 ms, 85
//! GFLOP/s (AMD EPYC Zen 5, 2 threads). Here two vectors of 16 outputs along a row, of 8
//! output channels, are 16 zmm accumulators; each in-range input row of each channel and
//! kernel depth / row is loaded at three shifts (the columns outside the row masked off)
//! and multiplied into all of them with broadcast weights, so the input is read in
//! place, never copied: 16 ms for that layer (317 GFLOP/s); 16 -> 16 at 24 x 48 x 156
//! 7.0 ms against 15.8, 32 -> 32 at 12 x 24 x 78 3.5 against 6.1.
//!
//! Each output is the sum over its in-range taps in (channel, kernel depth, kernel row,
//! kernel column) order from +0 by fused multiply-adds, then the bias: one fixed sequence
//! whatever the thread count. Its bits differ from the im2col path's (another summation
//! order), which the other kernel levels keep.

use crate::gemm::SendPtr;
use crate::geom::ConvGeom;
use crate::isa::Isa;
use rayon::prelude::*;

/// Output channels per accumulator block (8 zmm registers of 16 outputs).
pub(crate) const OB: usize = 8;
/// Outputs per vector.
pub(crate) const LANES: usize = 16;

/// The weights [O][C][taps] as [O / 8][C][taps][8]: the 8 weights a tap multiplies into
/// a block's 8 accumulators are contiguous.
pub(crate) fn weights_by_block(w: &[f32], o: usize, c: usize, taps: usize) -> Vec<f32> {
    arrange_by_block(o, c, taps, |oc, ci, t| w[(oc * c + ci) * taps + t])
}

/// [`weights_by_block`] from any layout: `weight(oc, ci, t)` is output channel oc's weight
/// of tap t of input channel ci (a transposed convolution's are [C][O][taps]).
pub(crate) fn arrange_by_block(
    o: usize,
    c: usize,
    taps: usize,
    weight: impl Fn(usize, usize, usize) -> f32,
) -> Vec<f32> {
    let mut wr = vec![0f32; o * c * taps];
    for oc in 0..o {
        for ci in 0..c {
            for t in 0..taps {
                let (ob, ol) = (oc / OB, oc % OB);
                wr[((ob * c + ci) * taps + t) * OB + ol] = weight(oc, ci, t);
            }
        }
    }
    wr
}

/// The lanes of a load of 16 columns from column `first` (maybe negative) that lie in a
/// row of `len` columns.
pub(crate) fn lanes_inside(first: isize, len: usize) -> u16 {
    let lo = (-first).clamp(0, 16) as u32;
    let hi = (len as isize - first).clamp(0, 16) as u32;
    if hi <= lo {
        return 0;
    }
    let upto = if hi == 16 { 0xFFFF } else { (1u32 << hi) - 1 };
    (upto & !((1u32 << lo) - 1)) as u16
}

/// An output row of `ow >= 16` columns in vectors of 16 from column 0, the last moved back
/// to end at the row's end (a column computed by two vectors gets the same value from
/// both), two at a time so that each broadcast weight feeds two vectors: `two` or `one`
/// is called with the vectors' first columns.
pub(crate) fn row_vectors(
    ow: usize,
    mut two: impl FnMut([usize; 2]),
    mut one: impl FnMut([usize; 1]),
) {
    let count = ow.div_ceil(LANES);
    let start = |v: usize| (v * LANES).min(ow - LANES);
    let mut v = 0;
    while v < count {
        if v + 1 < count {
            two([start(v), start(v + 1)]);
            v += 2;
        } else {
            one([start(v)]);
            v += 1;
        }
    }
}

/// Whether [`direct3d`] computes this convolution: 3x3x3, stride 1, padding 1, no
/// dilation, one group, output channels a multiple of 8, rows of at least one vector, at
/// the AVX-512 level.
pub(crate) fn applies(g: &ConvGeom) -> bool {
    Isa::current() >= Isa::Avx512
        && g.k == [3, 3, 3]
        && g.stride == [1, 1, 1]
        && g.pad == [1, 1, 1]
        && g.dil == [1, 1, 1]
        && g.groups == 1
        && g.o.is_multiple_of(OB)
        && g.c <= 64
        && g.out[2] >= LANES
}

/// Output rows per work item.
const BAND_ROWS: usize = 8;

pub(crate) fn direct3d(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &ConvGeom, out: &mut [f32]) {
    debug_assert!(applies(g));
    let [od, oh, ow] = g.out;
    crate::counters::gemm(g.o, g.c * 27, g.n * od * oh * ow);
    let blocks = g.o / OB;
    let wr = weights_by_block(w, g.o, g.c, 27);
    let band = crate::conv::rows_per_item(oh, g.n * blocks * od, BAND_ROWS);
    let bands = oh.div_ceil(band);
    let dst = SendPtr(out.as_mut_ptr());
    (0..g.n * blocks * od * bands)
        .into_par_iter()
        .for_each(|item| {
            let yb = item % bands;
            let z = (item / bands) % od;
            let ob = (item / (bands * od)) % blocks;
            let n = item / (bands * od * blocks);
            let rows = yb * band..((yb + 1) * band).min(oh);
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `applies` checked the AVX-512 level on this CPU; rows (n, ob's 8
            // channels, z, rows) of the output belong to this item alone.
            unsafe {
                x86::rows_avx512(x, &wr, bias, g, (n, ob, z), rows, dst)
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (n, ob, z, rows, &wr, dst);
        });
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use super::{lanes_inside, ConvGeom, SendPtr, OB};
    use std::arch::x86_64::*;

    /// `X` vectors of 16 outputs of 8 channels, from columns `x0`: the sum over `src`'s
    /// rows (pointer, offset of the tap's 8 x 3 weights in `wb`) and the three columns of
    /// each, then the bias; stored at `out(o) + x0`.
    ///
    /// # Safety
    /// AVX-512F enabled in the caller; each row valid for its `ow` columns, x0 + 16 <= ow,
    /// `out(o)` for columns x0 .. x0 + 16 of each vector.
    #[inline(always)]
    unsafe fn vectors<const X: usize>(
        src: &[(*const f32, usize)],
        wb: *const f32,
        x0: [usize; X],
        ow: usize,
        bv: &[f32; OB],
        out: impl Fn(usize) -> *mut f32,
    ) {
        // Lanes whose tap e lies in the row: all but lane 0 of a vector at column 0 for
        // e = 0, all but lane 15 of one ending at the row's end for e = 2.
        let masks: [[u16; 3]; X] = std::array::from_fn(|j| {
            std::array::from_fn(|e| lanes_inside(x0[j] as isize + e as isize - 1, ow))
        });
        let mut acc = [[_mm512_setzero_ps(); X]; OB];
        for &(r, t) in src {
            let wt = wb.add(t);
            for e in 0..3 {
                let mut v = [_mm512_setzero_ps(); X];
                for ((vj, &xj), m) in v.iter_mut().zip(&x0).zip(&masks) {
                    // A masked-off lane is not read, so the column before the row's
                    // first is never touched.
                    let at = r.wrapping_offset(xj as isize + e as isize - 1);
                    *vj = _mm512_maskz_loadu_ps(m[e], at);
                }
                fma_tap(&mut acc, wt.add(e * OB), &v);
            }
        }
        store_biased(&acc, x0, bv, out);
    }

    /// `acc[o][j] += w[o] * v[j]` for the 8 weights at `w` (one tap's, one per output
    /// channel), broadcast.
    ///
    /// # Safety
    /// AVX-512F enabled in the caller; `w` valid for 8 floats.
    #[inline(always)]
    pub(crate) unsafe fn fma_tap<const X: usize>(
        acc: &mut [[__m512; X]; OB],
        w: *const f32,
        v: &[__m512; X],
    ) {
        for (o, ao) in acc.iter_mut().enumerate() {
            let wv = _mm512_set1_ps(*w.add(o));
            for (a, &vj) in ao.iter_mut().zip(v) {
                *a = _mm512_fmadd_ps(wv, vj, *a);
            }
        }
    }

    /// Stores `acc[o][j] + bias[o]` at `out(o) + x0[j]`.
    ///
    /// # Safety
    /// AVX-512F enabled in the caller; `out(o)` valid for columns x0[j] .. x0[j] + 16.
    #[inline(always)]
    pub(crate) unsafe fn store_biased<const X: usize>(
        acc: &[[__m512; X]; OB],
        x0: [usize; X],
        bias: &[f32; OB],
        out: impl Fn(usize) -> *mut f32,
    ) {
        for (o, ao) in acc.iter().enumerate() {
            for (a, &xj) in ao.iter().zip(&x0) {
                _mm512_storeu_ps(out(o).add(xj), _mm512_add_ps(*a, _mm512_set1_ps(bias[o])));
            }
        }
    }

    /// Output rows `rows` of depth z, channels ob * 8 .. ob * 8 + 8, image n.
    ///
    /// # Safety
    /// AVX-512F on this CPU; `wr` the weights as [`super::direct3d`] arranges them; `dst`
    /// the [N, O, OD, OH, OW] output, whose rows named here no other thread writes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn rows_avx512(
        x: &[f32],
        wr: &[f32],
        bias: Option<&[f32]>,
        g: &ConvGeom,
        (n, ob, z): (usize, usize, usize),
        rows: std::ops::Range<usize>,
        dst: SendPtr<f32>,
    ) {
        let ([id, ih, iw], [od, oh, ow]) = (g.i, g.out);
        let c = g.c;
        assert!(x.len() >= g.n * c * id * ih * iw && wr.len() >= (ob + 1) * c * 27 * OB);
        let bv: [f32; OB] = std::array::from_fn(|o| bias.map_or(0.0, |b| b[ob * OB + o]));
        // The in-range taps' input rows: (channel, depth, row) with their tap index, in
        // summation order; refilled for each output row.
        let mut src: Vec<(*const f32, usize)> = Vec::with_capacity(c * 9);
        for y in rows {
            src.clear();
            for ci in 0..c {
                for a in 0..3 {
                    let zi = z + a;
                    if zi == 0 || zi > id {
                        continue;
                    }
                    for b in 0..3 {
                        let yi = y + b;
                        if yi == 0 || yi > ih {
                            continue;
                        }
                        let at = ((n * c + ci) * id + zi - 1) * ih * iw + (yi - 1) * iw;
                        src.push((x.as_ptr().add(at), (ci * 27 + a * 9 + b * 3) * OB));
                    }
                }
            }
            let wb = wr.as_ptr().add(ob * c * 27 * OB);
            let out_at = |o: usize| ((n * g.o + ob * OB + o) * od + z) * oh * ow + y * ow;
            // The taps left of column 0 and right of the last are masked-off lanes (zero,
            // never read).
            let out = |o: usize| dst.get().add(out_at(o));
            super::row_vectors(
                ow,
                |x0| vectors::<2>(&src, wb, x0, ow, &bv, out),
                |x0| vectors::<1>(&src, wb, x0, ow, &bv, out),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::lanes_inside;

    #[test]
    fn lanes_inside_a_row() {
        assert_eq!(lanes_inside(0, 100), 0xFFFF);
        assert_eq!(lanes_inside(-1, 100), 0xFFFE);
        assert_eq!(lanes_inside(-3, 100), 0xFFF8);
        assert_eq!(lanes_inside(90, 100), 0x03FF);
        assert_eq!(lanes_inside(-2, 5), 0b111_1100);
        assert_eq!(lanes_inside(100, 100), 0);
        assert_eq!(lanes_inside(-20, 100), 0);
    }
}
