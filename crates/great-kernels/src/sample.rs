//! Fast 1-D bilinear lookup: the taps of one batch row are decoded once (index and
//! weight) and reused for every channel, and channels run in parallel. The arithmetic per
//! output is the reference's, so the two agree bit for bit.

use rayon::prelude::*;

/// Decoded tap: left index (may be -1 or W-1..) and the fractional weight; `None` far
/// outside or NaN.
#[derive(Clone, Copy)]
enum Tap {
    At(isize, f32),
    Zero,
    Nan,
}

fn decode(x: f32, w: usize) -> Tap {
    let x0 = x.floor();
    if x.is_nan() {
        Tap::Nan
    } else if !(x0 >= -2.0 && x0 <= w as f32 + 1.0) {
        Tap::Zero
    } else {
        Tap::At(x0 as isize, x - x0)
    }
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
    let wi = w as isize;
    out.par_chunks_mut(k).enumerate().for_each(|(rowi, o)| {
        let b = rowi / c;
        debug_assert!(b < n);
        let row = &input[rowi * w..(rowi + 1) * w];
        let at = |i: isize| {
            if i >= 0 && i < wi {
                row[i as usize]
            } else {
                0.0
            }
        };
        for (v, tap) in o.iter_mut().zip(&taps[b * k..(b + 1) * k]) {
            *v = match *tap {
                Tap::At(i0, t) => (1.0 - t) * at(i0) + t * at(i0 + 1),
                Tap::Zero => 0.0,
                Tap::Nan => f32::NAN,
            };
        }
    });
}
