//! Fast 1-D bilinear lookup: the taps of one batch row are decoded once (index and
//! weight) and reused for every channel, and channels run in parallel. The arithmetic per
//! output is the reference's, so the two agree bit for bit.

use rayon::prelude::*;

/// A decoded bilinear tap: left index (may be -2 ..= W + 1) and the fractional weight,
/// zero far outside, NaN for a NaN position. Public for great-volume's lean lookups, which
/// must sample with the very same arithmetic.
#[derive(Clone, Copy, Debug)]
pub enum Tap {
    At(isize, f32),
    Zero,
    Nan,
}

/// The tap of position `x` in a row of width `w`.
#[inline(always)]
pub fn decode(x: f32, w: usize) -> Tap {
    let x0 = x.floor();
    if x.is_nan() {
        Tap::Nan
    } else if !(x0 >= -2.0 && x0 <= w as f32 + 1.0) {
        Tap::Zero
    } else {
        Tap::At(x0 as isize, x - x0)
    }
}

/// The sample at `tap` of the row of width `w` whose element j is `get(j)` (called for j
/// in `0..w` only; an index outside reads 0): the reference's arithmetic.
#[inline(always)]
pub fn sample_with(w: usize, tap: Tap, get: impl Fn(usize) -> f32) -> f32 {
    let at = |i: isize| {
        if i >= 0 && (i as usize) < w {
            get(i as usize)
        } else {
            0.0
        }
    };
    match tap {
        Tap::At(i0, t) => (1.0 - t) * at(i0) + t * at(i0 + 1),
        Tap::Zero => 0.0,
        Tap::Nan => f32::NAN,
    }
}

/// [`sample_with`] on a whole row.
#[inline(always)]
fn sample(row: &[f32], tap: Tap) -> f32 {
    sample_with(row.len(), tap, |i| row[i])
}

pub(crate) fn grid_sample_1d_forward(
    input: &[f32],
    xs: &[f32],
    dims: (usize, usize, usize, usize),
    out: &mut [f32],
) {
    let (n, c, w, k) = dims;
    if k == 0 || c == 0 {
        return;
    }
    let taps: Vec<Tap> = xs.par_iter().map(|&x| decode(x, w)).collect();
    out.par_chunks_mut(k).enumerate().for_each(|(rowi, o)| {
        let b = rowi / c;
        debug_assert!(b < n);
        let row = &input[rowi * w..(rowi + 1) * w];
        for (v, &tap) in o.iter_mut().zip(&taps[b * k..(b + 1) * k]) {
            *v = sample(row, tap);
        }
    });
}

/// Pixels per work item of [`grid_sample_1d_to_nchw_forward`]: their input rows (C x W
/// each) stay in L2 while every (channel, tap) plane gets a contiguous run of outputs.
const PIXEL_BLOCK: usize = 64;

/// [`grid_sample_1d_forward`] with the output written channels-first into an NCHW map:
/// pixel p = b * hw + j (input row block p of [P, C, W], taps xs[p]) gives element
/// (b, ch0 + c * K + k, j) of out [B, CT, hw]. The same arithmetic, so the same bits.
pub(crate) fn grid_sample_1d_to_nchw_forward(
    input: &[f32],
    xs: &[f32],
    dims: (usize, usize, usize, usize),
    (hw, ct, ch0): (usize, usize, usize),
    out: &mut [f32],
) {
    let (p, c, w, k) = dims;
    if k == 0 || c == 0 || p == 0 || hw == 0 {
        return;
    }
    let per_img = hw.div_ceil(PIXEL_BLOCK);
    let items = (p / hw) * per_img;
    let dst = crate::gemm::SendPtr(out.as_mut_ptr());
    (0..items)
        .into_par_iter()
        .for_each_init(Vec::new, |taps, item| {
            let (b, j0) = (item / per_img, (item % per_img) * PIXEL_BLOCK);
            let n = PIXEL_BLOCK.min(hw - j0);
            let p0 = b * hw + j0;
            taps.clear();
            taps.extend(xs[p0 * k..(p0 + n) * k].iter().map(|&x| decode(x, w)));
            // SAFETY: (b, ch0 .. ch0 + c * k, j0 .. j0 + n) lies inside out (the caller checked
            // the shapes) and belongs to this item alone.
            let o = unsafe { dst.get().add((b * ct + ch0) * hw + j0) };
            for i in 0..n {
                let rows = &input[(p0 + i) * c * w..(p0 + i + 1) * c * w];
                let pix_taps = &taps[i * k..(i + 1) * k];
                // Not chunks_exact(w): a level of width 0 (a row narrower than 2^level)
                // still has C rows, each sampled as zeros (or NaN for a NaN position).
                for ci in 0..c {
                    let row = &rows[ci * w..(ci + 1) * w];
                    for (kk, &tap) in pix_taps.iter().enumerate() {
                        unsafe { *o.add((ci * k + kk) * hw + i) = sample(row, tap) };
                    }
                }
            }
        });
}
