//! Fast 1-D bilinear lookup: the taps of one batch row are decoded once (index and
//! weight) and reused for every channel, and channels run in parallel. The arithmetic per
//! output is the reference's, so the two agree bit for bit.

use crate::isa::Isa;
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

/// The tap of position `x` in a row of width `w`: floor(x) in -2 ..= w + 1 (else zero),
/// and x - floor(x).
#[inline(always)]
pub fn decode(x: f32, w: usize) -> Tap {
    if x.is_nan() {
        Tap::Nan
    } else if !(x >= -2.0 && x < w as f32 + 2.0) {
        // floor(x) < -2 or > w + 1 (also +-inf).
        Tap::Zero
    } else {
        let x0 = floor_small(x);
        Tap::At(x0 as isize, x - x0)
    }
}

/// floor(x) for a finite x of magnitude below 2^31, bit for bit `f32::floor`'s (also
/// -0.0 for -0.0), without its libm call: the shipped binary is built for plain x86-64,
/// which has no rounding instruction, and a lookup decodes 0.3 M taps per call.
#[inline(always)]
fn floor_small(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else if t == 0.0 && x == 0.0 {
        // floor(-0.0) is -0.0.
        x
    } else {
        t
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

/// How many pixels ahead [`prefetch_pixel`] asks for the rows' windows.
const PREFETCH_AHEAD: usize = 4;
/// The fewest rows a pixel has for [`prefetch_pixel`] to run.
const PREFETCH_MIN_ROWS: usize = 2;

/// Asks the cache for the lines of the window each of a pixel's `c` rows (of width `w`,
/// from `rows`) will be read at, from its first inside tap's left index to its last one's
/// right one, when the pixel has [`PREFETCH_MIN_ROWS`] rows or more. A lookup reads 1-2
/// lines of each row at a position only its taps give, and the hardware prefetcher left
/// most of those loads waiting on memory: IGEV's geometry lookups (8 rows of 48 and of 24
/// a pixel) ran 1.5-1.9x faster with this on 1 and 2 threads (AMD EPYC Zen 5). A one-row
/// pixel (a correlation row) gained nothing.
/// `rows` and `taps` are a block's (`c * w` floats and `k` taps a pixel); pixel `i` past
/// the block is skipped.
#[inline(always)]
fn prefetch_pixel(rows: &[f32], taps: &[Tap], i: usize, (c, w, k): (usize, usize, usize)) {
    if c < PREFETCH_MIN_ROWS || w == 0 || (i + 1) * k > taps.len() || (i + 1) * c * w > rows.len() {
        return;
    }
    let (rows, taps) = (&rows[i * c * w..(i + 1) * c * w], &taps[i * k..(i + 1) * k]);
    let at = |t: &Tap| match *t {
        Tap::At(x, _) => Some(x),
        _ => None,
    };
    let (Some(first), Some(last)) = (taps.iter().find_map(at), taps.iter().rev().find_map(at))
    else {
        return;
    };
    // From the lower to the higher of the two (a stereo window's ends; taps in another
    // order still give a valid range, inside the row).
    let end = w as isize - 1;
    let (lo, hi) = (first.min(last), first.max(last) + 1);
    let (lo, hi) = (lo.clamp(0, end) as usize, hi.clamp(0, end) as usize);
    for row in rows.chunks_exact(w) {
        crate::isa::prefetch_run(row[lo..].as_ptr(), hi + 1 - lo);
    }
}

/// [`grid_sample_1d_forward`] with the output written channels-first into an NCHW map:
/// pixel p = b * hw + j (input row block p of [P, C, W], taps xs[p]) gives element
/// (b, ch0 + c * K + k, j) of out [B, CT, hw]. The same arithmetic, so the same bits, at
/// every level: at AVX-512 a pixel's taps at once where they are consecutive (see
/// `x86::block_avx512`).
pub(crate) fn grid_sample_1d_to_nchw_forward(
    isa: Isa,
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
    // The vector path holds a pixel's taps in one zmm.
    let wide = cfg!(target_arch = "x86_64") && isa >= Isa::Avx512 && k <= 16;
    (0..items).into_par_iter().for_each_init(
        || (Vec::new(), Vec::<f32>::new()),
        |(taps, buf), item| {
            let (b, j0) = (item / per_img, (item % per_img) * PIXEL_BLOCK);
            let n = PIXEL_BLOCK.min(hw - j0);
            let p0 = b * hw + j0;
            taps.clear();
            taps.extend(xs[p0 * k..(p0 + n) * k].iter().map(|&x| decode(x, w)));
            let rows = &input[p0 * c * w..(p0 + n) * c * w];
            // SAFETY: (b, ch0 .. ch0 + c * k, j0 .. j0 + n) lies inside out (the caller checked
            // the shapes) and belongs to this item alone.
            let o = unsafe { dst.get().add((b * ct + ch0) * hw + j0) };
            #[cfg(target_arch = "x86_64")]
            if wide {
                buf.resize(n * c * k, 0.0);
                // SAFETY: the level was detected on this CPU; k <= 16; rows holds the
                // block's n pixels' C x W rows, buf n x C x K, o the block's outputs.
                unsafe { x86::block_avx512(rows, taps, buf, (n, c, w, k), hw, o) };
                return;
            }
            let _ = wide;
            for i in 0..n {
                prefetch_pixel(rows, taps, i + PREFETCH_AHEAD, (c, w, k));
                let rows = &rows[i * c * w..(i + 1) * c * w];
                sample_pixel(rows, &taps[i * k..(i + 1) * k], (c, w), |j, v| {
                    // SAFETY: j < c * k: a plane of this item's block (above).
                    unsafe { *o.add(j * hw + i) = v }
                });
            }
        },
    );
}

/// One pixel's samples: `put(ci * K + kk, v)` for each channel ci of its C rows of width
/// `w` and each of its K taps.
#[inline(always)]
fn sample_pixel(
    rows: &[f32],
    taps: &[Tap],
    (c, w): (usize, usize),
    mut put: impl FnMut(usize, f32),
) {
    let k = taps.len();
    // C is given, not rows.len() / w: a level of width 0 (a row narrower than 2^level)
    // still has C rows, each sampled as zeros (or NaN for a NaN position).
    for ci in 0..c {
        let row = &rows[ci * w..(ci + 1) * w];
        for (kk, &tap) in taps.iter().enumerate() {
            put(ci * k + kk, sample(row, tap));
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{sample_pixel, Tap};
    use std::arch::x86_64::*;

    /// The lanes `lo .. hi` (empty when hi <= lo; at most 16).
    #[inline(always)]
    fn span(lo: isize, hi: isize) -> __mmask16 {
        let (lo, hi) = (lo.clamp(0, 16) as u32, hi.clamp(0, 16) as u32);
        if hi <= lo {
            0
        } else {
            (((1u32 << (hi - lo)) - 1) << lo) as __mmask16
        }
    }

    /// One block of `n` pixels (<= [`super::PIXEL_BLOCK`]) into `buf` (pixel-major: n x c
    /// x k), then `buf` transposed into the planes of `o`. A pixel whose k (<= 16) taps
    /// sit at consecutive left indices x0, x0 + 1, .. (a stereo lookup's taps, d + j - r)
    /// reads each channel's window row[x0 .. x0 + k + 1] with two masked loads (zero
    /// outside the row, as `sample_with` reads it) and blends all taps at once as
    /// `(1 - t) * a + t * b`; a pixel whose taps are all `Zero` (far outside) gets zeros;
    /// any other pixel (a `Zero` or `Nan` tap, or taps apart) runs [`super::sample`] tap
    /// by tap. The same operations per output, so the same bits.
    ///
    /// # Safety
    /// AVX-512F; k <= 16; `rows` holds n x c x w floats, `taps` n x k, `buf` n x c x k,
    /// and `o` is valid for writes at (ci * k + kk) * hw + i for ci < c, kk < k, i < n.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block_avx512(
        rows: &[f32],
        taps: &[Tap],
        buf: &mut [f32],
        (n, c, w, k): (usize, usize, usize, usize),
        hw: usize,
        o: *mut f32,
    ) {
        let ck = c * k;
        let wi = w as isize;
        let taps_mask = span(0, k as isize);
        for i in 0..n {
            super::prefetch_pixel(rows, taps, i + super::PREFETCH_AHEAD, (c, w, k));
            let pix = &taps[i * k..(i + 1) * k];
            let rows = &rows[i * c * w..(i + 1) * c * w];
            let out = &mut buf[i * ck..(i + 1) * ck];
            if pix.iter().all(|tap| matches!(tap, Tap::Zero)) {
                // Every tap far outside the row: zeros, as `sample` gives them (tap by tap
                // this had cost as much as a window inside).
                out.fill(0.0);
                continue;
            }
            let mut t = [0f32; 16];
            let x0 = match pix[0] {
                Tap::At(x0, _) => x0,
                _ => isize::MIN,
            };
            let consecutive = x0 != isize::MIN
                && pix.iter().enumerate().all(|(kk, tap)| match *tap {
                    Tap::At(x, tk) => {
                        t[kk] = tk;
                        x == x0 + kk as isize
                    }
                    _ => false,
                });
            if !consecutive {
                sample_pixel(rows, pix, (c, w), |j, v| out[j] = v);
                continue;
            }
            let tv = _mm512_loadu_ps(t.as_ptr());
            let one_t = _mm512_sub_ps(_mm512_set1_ps(1.0), tv);
            // Lane kk reads row[x0 + kk] (a) and row[x0 + kk + 1] (b) where inside.
            let in_a = taps_mask & span(-x0, wi - x0);
            let in_b = taps_mask & span(-x0 - 1, wi - x0 - 1);
            // Where 17 values from x0 lie inside the row, whole loads (the lanes past the
            // taps are never stored): 13% faster than masked ones on Zen 5.
            let whole = x0 >= 0 && x0 + 17 <= wi;
            for ci in 0..c {
                let row = rows.as_ptr().add(ci * w);
                let (a, b) = if whole {
                    (
                        _mm512_loadu_ps(row.offset(x0)),
                        _mm512_loadu_ps(row.offset(x0 + 1)),
                    )
                } else {
                    // Masked lanes are not read, so the window may start before the row.
                    (
                        _mm512_maskz_loadu_ps(in_a, row.wrapping_offset(x0)),
                        _mm512_maskz_loadu_ps(in_b, row.wrapping_offset(x0 + 1)),
                    )
                };
                let v = _mm512_add_ps(_mm512_mul_ps(one_t, a), _mm512_mul_ps(tv, b));
                _mm512_mask_storeu_ps(out.as_mut_ptr().add(ci * k), taps_mask, v);
            }
        }
        for j in 0..ck {
            let plane = o.add(j * hw);
            for i in 0..n {
                *plane.add(i) = *buf.get_unchecked(i * ck + j);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition `decode` computes without libm's floor.
    fn decode_by_floor(x: f32, w: usize) -> Tap {
        let x0 = x.floor();
        if x.is_nan() {
            Tap::Nan
        } else if !(x0 >= -2.0 && x0 <= w as f32 + 1.0) {
            Tap::Zero
        } else {
            Tap::At(x0 as isize, x - x0)
        }
    }

    fn bits(t: Tap) -> (u8, isize, u32) {
        match t {
            Tap::At(i, f) => (0, i, f.to_bits()),
            Tap::Zero => (1, 0, 0),
            Tap::Nan => (2, 0, 0),
        }
    }

    /// Bit for bit the floor-based decode, on zeros of both signs, integers, values just
    /// off them, the row's ends and far outside it, infinities and NaN.
    #[test]
    fn decode_is_the_floor_definition() {
        let mut xs = vec![
            0.0f32,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-30,
            -1e-30,
            3e9,
            -3e9,
            16777216.0,
        ];
        for i in -40..=40 {
            let v = i as f32 * 0.25;
            xs.extend([v, v.next_up(), v.next_down()]);
        }
        for w in [0usize, 1, 5, 7, 48, 312] {
            for &x in xs
                .iter()
                .chain(&[w as f32 + 1.0, w as f32 + 2.0, w as f32 + 1.999])
            {
                assert_eq!(
                    bits(decode(x, w)),
                    bits(decode_by_floor(x, w)),
                    "x {x:e} w {w}"
                );
            }
        }
    }
}
