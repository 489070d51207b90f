//! Square 3x3 and 5x5 2-D convolutions that Winograd does not take (stride 2, 5x5, 3x3
//! with few channels) as direct sums, at the AVX-512 level: the encoders' strided layers,
//! the IGEV stems, the spatial refiner's 5x5; and 3x3x3 3-D convolutions at stride 2 (the
//! hourglasses' downsampling layers), each output row a sum of the same row taps over
//! (channel, kernel depth, kernel row) input rows: through im2col 8 -> 16 at 48x96x312
//! took 36-40 ms (17 GMAC/s).
//!
//! Through im2col these built a patch matrix K*K times the input for matrixmultiply, whose
//! GEMMs ran at 170-230 GFLOP/s (AMD EPYC Zen 5, 2 threads, issue 28's tenth round): the
//! context trunk's 3x3 stride-2 layers are 6-25% faster here, the 5x5 96 -> 96 at 96x312
//! 35%, the 3 -> 32 stride-2 stems 35-43%. (7x7 stems stay im2col: 3 -> 64 at 384x1248
//! was 10% slower here, with 49 broadcast weights a row of taps.) Here,
//! as in [`crate::direct3d`], two vectors of 16 outputs along a row, of 8 output channels,
//! are 16 zmm accumulators; for each in-range input row of each channel and kernel row,
//! each kernel column's 16 inputs are loaded (at stride 2: 32 consecutive columns, the
//! even ones picked by a permute) with the columns outside the row masked off, and
//! multiplied into all accumulators with broadcast weights. The input is read in place.
//!
//! Each output is the sum over its in-range taps in (channel, kernel depth, kernel row,
//! kernel column) order from +0 by fused multiply-adds, then the bias: one fixed sequence
//! whatever the thread count. Its bits differ from the im2col path's (another summation order), which
//! the other kernel levels keep.

use crate::gemm::SendPtr;
use crate::geom::ConvGeom;
use crate::isa::Isa;
use rayon::prelude::*;

use crate::direct3d::{lanes_inside, LANES, OB};

/// Whether [`direct2d`] computes this convolution: 2-D, square kernel of 3 or 5 with
/// padding k/2, stride 1 or 2 (3x3 stride 1 only where Winograd does not take it: the
/// strategy asks Winograd first), or 3-D 3x3x3 with padding 1 and stride 2; no dilation,
/// one group, output channels a multiple of 8, rows of at least one vector, at the
/// AVX-512 level.
pub(crate) fn applies(g: &ConvGeom) -> bool {
    let k = g.k[1];
    let plane = g.i[0] == 1 && g.k[0] == 1 && g.pad[0] == 0 && g.stride[0] == 1;
    let cube_s2 = g.k[0] == 3 && k == 3 && g.pad[0] == 1 && g.stride[0] == 2 && g.stride[1] == 2;
    Isa::current() >= Isa::Avx512
        && (plane || cube_s2)
        && matches!(k, 3 | 5)
        && g.k[2] == k
        && g.pad[1..] == [k / 2, k / 2]
        && g.stride[1] == g.stride[2]
        && matches!(g.stride[1], 1 | 2)
        && g.dil == [1, 1, 1]
        && g.groups == 1
        && g.o.is_multiple_of(OB)
        && g.out[2] >= LANES
}

/// Output rows per work item.
const BAND_ROWS: usize = 8;

pub(crate) fn direct2d(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &ConvGeom, out: &mut [f32]) {
    debug_assert!(applies(g));
    let [od, oh, ow] = g.out;
    let taps = g.k[0] * g.k[1] * g.k[2];
    crate::counters::gemm(g.o, g.c * taps, g.n * od * oh * ow);
    let wr = crate::direct3d::weights_by_block(w, g.o, g.c, taps);
    // Items of output rows of one image (and output depth), every block of 8 output
    // channels in each: an output row's input rows (C x K rows) are read from memory once
    // and then from L2 for the other blocks (blocks outermost made each item stream them
    // from memory again).
    let band = crate::conv::rows_per_item(oh, g.n * od, BAND_ROWS);
    let bands = oh.div_ceil(band);
    let dst = SendPtr(out.as_mut_ptr());
    (0..g.n * od * bands).into_par_iter().for_each(|item| {
        let (nz, yb) = (item / bands, item % bands);
        let at = (nz / od, nz % od);
        let rows = yb * band..((yb + 1) * band).min(oh);
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `applies` checked the AVX-512 level on this CPU; rows `rows` of image n
        // and output depth z belong to this item alone.
        unsafe {
            match (g.k[1], g.stride[1]) {
                (3, 1) => x86::rows_avx512::<3, 1>(x, &wr, bias, g, at, rows, dst),
                (3, _) => x86::rows_avx512::<3, 2>(x, &wr, bias, g, at, rows, dst),
                (_, 1) => x86::rows_avx512::<5, 1>(x, &wr, bias, g, at, rows, dst),
                _ => x86::rows_avx512::<5, 2>(x, &wr, bias, g, at, rows, dst),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (at, rows, &wr, dst);
    });
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{lanes_inside, ConvGeom, SendPtr, LANES, OB};
    use crate::direct3d::x86::{fma_tap, store_biased};
    use std::arch::x86_64::*;

    /// `X` vectors of 16 outputs of 8 channels, from output columns `x0`: the sum over
    /// `src`'s rows (pointer, offset of the kernel row's 8 x K weights in `wb`) and the K
    /// kernel columns of each, then the bias; stored at `out(o) + x0`.
    ///
    /// # Safety
    /// AVX-512F enabled in the caller; each row valid for its `iw` columns, x0 + 16 <= the
    /// output width, `out(o)` for columns x0 .. x0 + 16 of each vector.
    #[inline(always)]
    unsafe fn vectors<const K: usize, const S: usize, const X: usize>(
        src: &[(*const f32, usize)],
        wb: *const f32,
        x0: [usize; X],
        iw: usize,
        bv: &[f32; OB],
        out: impl Fn(usize) -> *mut f32,
    ) {
        let pad = (K / 2) as isize;
        // The first input column of each vector's tap e, and the lanes of its load(s)
        // inside the row (a masked-off lane is not read: nothing outside the row is).
        let mut first = [[0isize; K]; X];
        let mut masks = [[[0u16; 2]; K]; X];
        for j in 0..X {
            for e in 0..K {
                let f = (S * x0[j]) as isize + e as isize - pad;
                first[j][e] = f;
                masks[j][e] = [lanes_inside(f, iw), lanes_inside(f + 16, iw)];
            }
        }
        let evens = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
        let odds = _mm512_set_epi32(31, 29, 27, 25, 23, 21, 19, 17, 15, 13, 11, 9, 7, 5, 3, 1);
        let mut acc = [[_mm512_setzero_ps(); X]; OB];
        // Each input row's columns two calls ahead (the rows are read a few lines at a
        // time, C x K of them interleaved: too many streams for the hardware prefetcher).
        let ahead = first[X - 1][0] + (2 * X * LANES * S) as isize;
        for &(r, t) in src {
            let wt = wb.add(t);
            for l in 0..X * S {
                let p = r.wrapping_offset(ahead + (l * LANES) as isize);
                _mm_prefetch::<_MM_HINT_T0>(p as *const i8);
            }
            // At stride 2, the 32 columns loaded for an even tap e hold tap e + 1's inputs
            // too (the odd ones).
            let mut pair = [[_mm512_setzero_ps(); 2]; X];
            for e in 0..K {
                let mut v = [_mm512_setzero_ps(); X];
                for j in 0..X {
                    let at = r.wrapping_offset(first[j][e]);
                    let m = masks[j][e];
                    v[j] = if S == 1 {
                        _mm512_maskz_loadu_ps(m[0], at)
                    } else if e % 2 == 0 {
                        pair[j] = [
                            _mm512_maskz_loadu_ps(m[0], at),
                            _mm512_maskz_loadu_ps(m[1], at.wrapping_add(16)),
                        ];
                        _mm512_permutex2var_ps(pair[j][0], evens, pair[j][1])
                    } else {
                        _mm512_permutex2var_ps(pair[j][0], odds, pair[j][1])
                    };
                }
                fma_tap(&mut acc, wt.add(e * OB), &v);
            }
        }
        store_biased(&acc, x0, bv, out);
    }

    /// Output rows `rows` of image n and output depth z (`at` = (n, z)), every output
    /// channel.
    ///
    /// # Safety
    /// AVX-512F on this CPU; `wr` the weights as [`super::direct2d`] arranges them; `dst`
    /// the [N, O, OD, OH, OW] output, whose rows named here no other thread writes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn rows_avx512<const K: usize, const S: usize>(
        x: &[f32],
        wr: &[f32],
        bias: Option<&[f32]>,
        g: &ConvGeom,
        (n, z): (usize, usize),
        rows: std::ops::Range<usize>,
        dst: SendPtr<f32>,
    ) {
        let ([id, ih, iw], [od, oh, ow]) = (g.i, g.out);
        let (c, kd, pd, sd) = (g.c, g.k[0], g.pad[0], g.stride[0]);
        let taps = kd * K * K;
        assert!(x.len() >= g.n * c * id * ih * iw && wr.len() >= g.o * c * taps);
        // The in-range kernel rows' input rows: (channel, kernel depth, kernel row) with
        // the offset of their weights, in summation order; refilled for each output row.
        let mut src: Vec<(*const f32, usize)> = Vec::with_capacity(c * kd * K);
        let pad = K / 2;
        for y in rows {
            src.clear();
            for ci in 0..c {
                for a in 0..kd {
                    // Input depth z * sd + a - pd, if inside.
                    let Some(zi) = (z * sd + a).checked_sub(pd).filter(|&zi| zi < id) else {
                        continue;
                    };
                    for b in 0..K {
                        // Input row y * S + b - pad, if inside.
                        let Some(yi) = (y * S + b).checked_sub(pad).filter(|&yi| yi < ih) else {
                            continue;
                        };
                        let at = (((n * c + ci) * id + zi) * ih + yi) * iw;
                        src.push((x.as_ptr().add(at), ((ci * kd + a) * K * K + b * K) * OB));
                    }
                }
            }
            for ob in 0..g.o / OB {
                let bv: [f32; OB] = std::array::from_fn(|o| bias.map_or(0.0, |b| b[ob * OB + o]));
                let wb = wr.as_ptr().add(ob * c * taps * OB);
                let out_at = |o: usize| (((n * g.o + ob * OB + o) * od + z) * oh + y) * ow;
                let out = |o: usize| dst.get().add(out_at(o));
                crate::direct3d::row_vectors(
                    ow,
                    |x0| vectors::<K, S, 2>(&src, wb, x0, iw, &bv, out),
                    |x0| vectors::<K, S, 1>(&src, wb, x0, iw, &bv, out),
                );
            }
        }
    }
}
