//! Transposed convolutions with kernel 4, stride 2 and padding 1 on every spatial axis
//! (the IGEV hourglasses' `conv*_up` 3-D deconvolutions, MobileNetV2's 2-D `deconv*` of
//! `Conv2x`), output channels in 8s, as direct sums at the AVX-512 level.
//!
//! Along such an axis, output 2q takes inputs q and q - 1 (kernel taps 1 and 3) and
//! output 2q + 1 takes q + 1 and q (taps 0 and 2). An output row is then a sum over
//! (channel, depth tap, row tap) input rows, and along the row the even and odd outputs
//! of 16 consecutive q come from three loads of the input row (at q - 1, q, q + 1): 8
//! output channels of both parities are 16 zmm accumulators, interleaved into 32
//! consecutive outputs when stored. Through the phase decomposition (`crate::transpose`:
//! a patch matrix and a small GEMM per tile, weights gathered per tile, strided scalar
//! stores) IGEV-Stereo's conv1_up 16 -> 8 to 48x96x312 took 44-60 ms (AMD EPYC Zen 5, 2
//! threads).
//!
//! Each output is the sum of its in-range taps in (channel, depth tap, row tap, column
//! tap) order, taps in the order above, from +0 by fused multiply-adds, then the bias:
//! one fixed sequence whatever the thread count (other bits than the phase GEMMs').

use crate::direct3d::{lanes_inside, LANES, OB};
use crate::gemm::SendPtr;
use crate::geom::TransGeom;
use crate::isa::Isa;
use rayon::prelude::*;

/// Whether [`direct_transpose`] computes this transposed convolution: kernel 4, stride 2,
/// padding 1 on H and W (and on D for a 3-D one), output channels a multiple of 8, input
/// rows of at least one vector, at the AVX-512 level.
pub(crate) fn applies(g: &TransGeom) -> bool {
    let plane = g.i[0] == 1 && g.k[0] == 1 && g.stride[0] == 1 && g.pad[0] == 0;
    let cube = g.k[0] == 4 && g.stride[0] == 2 && g.pad[0] == 1;
    Isa::current() >= Isa::Avx512
        && (plane || cube)
        && g.k[1..] == [4, 4]
        && g.stride[1..] == [2, 2]
        && g.pad[1..] == [1, 1]
        && g.o.is_multiple_of(OB)
        && g.i[2] >= LANES
}

/// Output rows per work item.
const BAND_ROWS: usize = 8;

/// The (input index, kernel tap) pairs output `o` of an axis of `len` inputs takes, in
/// summation order: for kernel 4, stride 2, padding 1; or the one tap of an axis of
/// kernel 1 (a 2-D layer's depth).
fn taps(o: usize, len: usize, k: usize) -> impl Iterator<Item = (usize, usize)> {
    let (q, r) = (o / 2, o % 2);
    let pairs: [(isize, usize); 2] = if k == 1 {
        [(o as isize, 0), (-1, 0)]
    } else if r == 0 {
        [(q as isize, 1), (q as isize - 1, 3)]
    } else {
        [(q as isize + 1, 0), (q as isize, 2)]
    };
    let n = if k == 1 { 1 } else { 2 };
    pairs
        .into_iter()
        .take(n)
        .filter(move |&(i, _)| i >= 0 && (i as usize) < len)
        .map(|(i, t)| (i as usize, t))
}

pub(crate) fn direct_transpose(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &TransGeom,
    out: &mut [f32],
) {
    debug_assert!(applies(g));
    let [od, oh, ow] = g.out;
    let taps_per = g.k[0] * 16;
    // Each output takes 2 taps an axis (1 along a 2-D layer's depth), in range or not.
    let axes = if g.k[0] == 1 { 4 } else { 8 };
    crate::counters::gemm(g.o, g.c * axes, g.n * od * oh * ow);
    // [block of 8 outputs][channel][kernel depth][kernel row][kernel column][8], from
    // PyTorch's [C][O][taps].
    let wr = crate::direct3d::arrange_by_block(g.o, g.c, taps_per, |oc, ci, t| {
        w[(ci * g.o + oc) * taps_per + t]
    });
    let band = crate::conv::rows_per_item(oh, g.n * od, BAND_ROWS);
    let bands = oh.div_ceil(band);
    let dst = SendPtr(out.as_mut_ptr());
    (0..g.n * od * bands).into_par_iter().for_each(|item| {
        let (nz, yb) = (item / bands, item % bands);
        let rows = yb * band..((yb + 1) * band).min(oh);
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `applies` checked the AVX-512 level on this CPU; rows `rows` of image n
        // and output depth z belong to this item alone.
        unsafe {
            x86::rows_avx512(x, &wr, bias, g, (nz / od, nz % od), rows, dst)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (nz, rows, &wr, dst);
    });
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{lanes_inside, taps, SendPtr, TransGeom, LANES, OB};
    use std::arch::x86_64::*;

    /// The 32 outputs 2 q0 .. 2 q0 + 32 of 8 channels: the sum over `src`'s rows (pointer,
    /// offset of the row tap's 4 x 8 weights in `wb`) of both parities' column taps, then
    /// the bias, stored interleaved at `out(o) + 2 q0`.
    ///
    /// # Safety
    /// AVX-512F enabled in the caller; each row valid for its `iw` columns, q0 + 16 <= iw,
    /// `out(o)` for outputs 2 q0 .. 2 q0 + 32.
    #[inline(always)]
    unsafe fn vector(
        src: &[(*const f32, usize)],
        wb: *const f32,
        q0: usize,
        iw: usize,
        bv: &[f32; OB],
        out: impl Fn(usize) -> *mut f32,
    ) {
        let first = [q0 as isize - 1, q0 as isize, q0 as isize + 1];
        let masks = first.map(|f| lanes_inside(f, iw));
        let mut even = [_mm512_setzero_ps(); OB];
        let mut odd = [_mm512_setzero_ps(); OB];
        for &(r, t) in src {
            let wt = wb.add(t);
            let [before, at, after] =
                [0, 1, 2].map(|j| _mm512_maskz_loadu_ps(masks[j], r.wrapping_offset(first[j])));
            for o in 0..OB {
                // Column taps 1, 3 (even outputs) and 0, 2 (odd), in that order.
                let w = |e: usize| _mm512_set1_ps(*wt.add(e * OB + o));
                even[o] = _mm512_fmadd_ps(w(1), at, even[o]);
                even[o] = _mm512_fmadd_ps(w(3), before, even[o]);
                odd[o] = _mm512_fmadd_ps(w(0), after, odd[o]);
                odd[o] = _mm512_fmadd_ps(w(2), at, odd[o]);
            }
        }
        let lo = _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
        let hi = _mm512_set_epi32(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8);
        for o in 0..OB {
            let b = _mm512_set1_ps(bv[o]);
            let (e, d) = (_mm512_add_ps(even[o], b), _mm512_add_ps(odd[o], b));
            let p = out(o).add(2 * q0);
            _mm512_storeu_ps(p, _mm512_permutex2var_ps(e, lo, d));
            _mm512_storeu_ps(p.add(LANES), _mm512_permutex2var_ps(e, hi, d));
        }
    }

    /// Output rows `rows` of image n and output depth z (`at` = (n, z)), every output
    /// channel.
    ///
    /// # Safety
    /// AVX-512F on this CPU; `wr` the weights as [`super::direct_transpose`] arranges
    /// them; `dst` the [N, O, OD, OH, OW] output, whose rows named here no other thread
    /// writes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn rows_avx512(
        x: &[f32],
        wr: &[f32],
        bias: Option<&[f32]>,
        g: &TransGeom,
        (n, z): (usize, usize),
        rows: std::ops::Range<usize>,
        dst: SendPtr<f32>,
    ) {
        let ([id, ih, iw], [od, oh, ow]) = (g.i, g.out);
        let (c, kd) = (g.c, g.k[0]);
        let taps_per = kd * 16;
        assert!(x.len() >= g.n * c * id * ih * iw && wr.len() >= g.o * c * taps_per);
        let mut src: Vec<(*const f32, usize)> = Vec::with_capacity(c * 4);
        for y in rows {
            src.clear();
            for ci in 0..c {
                for (zi, a) in taps(z, id, kd) {
                    for (yi, b) in taps(y, ih, 4) {
                        let at = (((n * c + ci) * id + zi) * ih + yi) * iw;
                        src.push((x.as_ptr().add(at), ((ci * kd + a) * 4 + b) * 4 * OB));
                    }
                }
            }
            for ob in 0..g.o / OB {
                let bv: [f32; OB] = std::array::from_fn(|o| bias.map_or(0.0, |b| b[ob * OB + o]));
                let wb = wr.as_ptr().add(ob * c * taps_per * OB);
                let out = |o: usize| {
                    dst.get()
                        .add((((n * g.o + ob * OB + o) * od + z) * oh + y) * ow)
                };
                // Vectors of 16 q from 0, the last moved back to end at the row's end (an
                // output computed twice gets the same value both times).
                for v in 0..iw.div_ceil(LANES) {
                    vector(&src, wb, (v * LANES).min(iw - LANES), iw, &bv, out);
                }
            }
        }
    }
}
