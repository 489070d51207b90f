//! The lean lookups: the correlation taps of a block of pixels computed from the match
//! features at lookup time, instead of read from a stored all-pairs pyramid.
//!
//! Why the result is the stored pyramid's bit for bit:
//! * a block's correlation is the same `sgemm` as `local_correlation`'s, on a sub-block of
//!   rows (x1) and columns (x2) of one image row. matrixmultiply sums every element of C
//!   over k in the same order whatever the block of C (great_kernels' gemm.rs relies on
//!   this for its parallel split), and the packing of A and B only copies values, so
//!   strided operands give the same elements as the permuted ones;
//! * level l is halved from level l-1 as `halve_last` does, pair by pair, on a column
//!   range aligned to 2^l, so each pair is the stored pyramid's pair;
//! * the tap positions are computed by the stored lookups' formulas, and the bilinear
//!   arithmetic is great_kernels' `sample.rs`'s (replicated here: it is private there, and
//!   it decodes a position against the level's full width, so a chunk must not shift the
//!   position but map the decoded index).

use great_kernels::sgemm_serial;

/// Pixels (x1) per block: 32 keeps the columns a block reads close to the taps' own span
/// (RAFT-Stereo's coarsest level spans 80 level-0 columns per pixel) while the GEMM still
/// has four 8-row micro-panels to amortise packing the right features.
pub(crate) const BLOCK: usize = 32;

/// Levels above this are refused: 2^16 columns is beyond any image, and the level scale
/// `1 << l` must not overflow.
pub(crate) const MAX_LEVELS: usize = 16;

pub(crate) use great_kernels::sample::{decode, sample_with, Tap};

/// [`sample_with`] on a row of width `w` of which only the elements `start .. start +
/// chunk.len()` are held. The caller made the chunk cover every index its taps read inside
/// `0..w`; one outside the chunk would be a bug, caught in debug builds and read as 0.
#[inline(always)]
pub(crate) fn sample(chunk: &[f32], start: usize, w: usize, tap: Tap) -> f32 {
    sample_with(w, tap, |i| {
        let j = i.wrapping_sub(start);
        debug_assert!(j < chunk.len(), "lean lookup: column {i} not in its chunk");
        chunk.get(j).copied().unwrap_or(0.0)
    })
}

/// The level-0 columns `[lo, hi)` the taps of one block read, at any level.
#[derive(Clone, Copy)]
pub(crate) struct Needed {
    lo: usize,
    hi: usize,
}

impl Needed {
    pub(crate) fn new() -> Self {
        Self {
            lo: usize::MAX,
            hi: 0,
        }
    }

    /// Adds the columns of `tap` at level `lvl` (width `wl`): it reads i0 and i0 + 1 (also
    /// with weight 0, which still turns a NaN or infinity there into NaN), those inside
    /// `0..wl`; level-l element j is level-0 columns `[j << l, (j + 1) << l)`.
    #[inline(always)]
    pub(crate) fn add(&mut self, tap: Tap, lvl: usize, wl: usize) {
        if let Tap::At(i0, _) = tap {
            let first = i0.max(0) as usize;
            let last = (i0 + 1).min(wl as isize - 1);
            if last >= 0 && first <= last as usize {
                self.lo = self.lo.min(first << lvl);
                self.hi = self.hi.max((last as usize + 1) << lvl);
            }
        }
    }
}

/// One block's local pyramids, pixel by pixel: pixel i's level l holds elements
/// `start[l] .. start[l] + len[l]` of its level-l row, at `data[i * stride + off[l]..]`.
#[derive(Default)]
pub(crate) struct BlockPyramid {
    data: Vec<f32>,
    stride: usize,
    off: Vec<usize>,
    start: Vec<usize>,
    len: Vec<usize>,
}

impl BlockPyramid {
    /// Pixel `i`'s level-`lvl` chunk and the row index of its first element.
    #[inline(always)]
    pub(crate) fn level(&self, i: usize, lvl: usize) -> (&[f32], usize) {
        let o = i * self.stride + self.off[lvl];
        (&self.data[o..o + self.len[lvl]], self.start[lvl])
    }
}

/// The match features of one correlation: left `[B, C, H, W1]`, right `[B, C, H, W2]`,
/// read in place (NCHW) by strided GEMMs.
pub(crate) struct RowCorrelation<'a> {
    pub left: &'a [f32],
    pub right: &'a [f32],
    pub c: usize,
    pub h: usize,
    pub w1: usize,
    pub w2: usize,
}

impl RowCorrelation<'_> {
    /// Builds into `pyr` the levels `0..levels` of the correlation of pixels `x0 .. x0 + n`
    /// of image row `row` (= b * H + y) over the columns `need` asks for, level 0 divided
    /// by `root` when given (RAFT's `/ sqrt(C)`), then halved level by level.
    pub(crate) fn block_pyramid(
        &self,
        row: usize,
        (x0, n): (usize, usize),
        need: Needed,
        levels: usize,
        root: Option<f32>,
        pyr: &mut BlockPyramid,
    ) {
        let w2 = self.w2;
        // Align to the coarsest level that has elements at all (w2 >> l > 0): levels above
        // it read nothing, and a wider alignment would only widen the range.
        let top = levels.saturating_sub(1).min(w2.max(1).ilog2() as usize);
        let align = 1usize << top;
        let (lo, hi) = if need.lo < need.hi {
            (
                need.lo / align * align,
                need.hi.div_ceil(align).saturating_mul(align).min(w2),
            )
        } else {
            (0, 0)
        };
        pyr.off.clear();
        pyr.start.clear();
        pyr.len.clear();
        let mut stride = 0;
        for l in 0..levels {
            // lo is a multiple of 2^l, so each level's pairs are the full row's pairs.
            let (s, e) = if l <= top { (lo >> l, hi >> l) } else { (0, 0) };
            pyr.off.push(stride);
            pyr.start.push(s);
            pyr.len.push(e - s);
            stride += e - s;
        }
        pyr.stride = stride;
        pyr.data.clear();
        let cols = hi - lo;
        if cols == 0 || n == 0 {
            return;
        }
        pyr.data.resize(n * stride, 0.0);
        let (b, y) = (row / self.h, row % self.h);
        let (hw1, hw2) = (self.h * self.w1, self.h * self.w2);
        let a0 = b * self.c * hw1 + y * self.w1 + x0;
        let b0 = b * self.c * hw2 + y * self.w2 + lo;
        // Programming errors, not user input: the callers derive every index from the
        // shapes they checked.
        assert!(
            x0 + n <= self.w1
                && hi <= w2
                && (self.c == 0
                    || (a0 + (self.c - 1) * hw1 + n <= self.left.len()
                        && b0 + (self.c - 1) * hw2 + cols <= self.right.len())),
            "lean correlation block out of its features"
        );
        // SAFETY: A is n x C (rows: x1 at stride 1, columns: channels at stride H*W1)
        // inside `left`, B is C x cols inside `right` (both checked above), and C is n rows
        // of `cols` at row stride `stride` >= cols inside `data` (n * stride long), which
        // borrows neither.
        unsafe {
            sgemm_serial(
                n,
                self.c,
                cols,
                1.0,
                self.left.as_ptr().add(a0),
                1,
                hw1 as isize,
                self.right.as_ptr().add(b0),
                hw2 as isize,
                1,
                0.0,
                pyr.data.as_mut_ptr(),
                stride as isize,
                1,
            );
        }
        for i in 0..n {
            let px = &mut pyr.data[i * stride..(i + 1) * stride];
            if let Some(root) = root {
                for v in &mut px[..cols] {
                    *v /= root;
                }
            }
            for l in 1..levels {
                let (prev, at, len) = (pyr.off[l - 1], pyr.off[l], pyr.len[l]);
                debug_assert!(prev + 2 * len <= at);
                for j in 0..len {
                    px[at + j] = (px[prev + 2 * j] + px[prev + 2 * j + 1]) / 2.0;
                }
            }
        }
    }
}

/// The output map, written by many blocks at once, each its own `(b, channel, y, x0..x0+n)`
/// runs.
#[derive(Clone, Copy)]
pub(crate) struct OutPtr(*mut f32, usize);
// SAFETY: every user writes disjoint elements (see `run`'s contract).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    pub(crate) fn new(out: &mut [f32]) -> Self {
        Self(out.as_mut_ptr(), out.len())
    }

    /// The `n` elements from `at`: one block's run of one output channel. Bounds are
    /// checked (a run out of the map is a bug here, not user input).
    ///
    /// # Safety
    /// No other live reference may overlap `at .. at + n` (each block writes its own runs),
    /// and the map must outlive the slice (it is borrowed mutably for the whole lookup).
    #[inline(always)]
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn run<'a>(self, at: usize, n: usize) -> &'a mut [f32] {
        assert!(at + n <= self.1, "lean lookup: output run out of the map");
        // SAFETY: in bounds (above); exclusive by the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.0.add(at), n) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampler::{halve_last, local_correlation};
    use great_tensor::Tensor;

    /// Every element a block pyramid holds is the full pyramid's, for column ranges that
    /// start at odd columns (a level-0 tap alone: the alignment to 2^(levels-1) is what
    /// keeps the halving pairs the full row's), are clipped at either end, or are empty;
    /// and a narrow range stays narrow (the block does not compute the whole row).
    #[test]
    fn block_pyramid_holds_the_full_pyramids_elements() {
        let (b, c, h, w1, w2, levels) = (2, 7, 3, 70, 61, 4);
        let mut k = 0u32;
        let mut next = || {
            k = k.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (k >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let left = Tensor::from_fn(&[b, c, h, w1], |_| next());
        let right = Tensor::from_fn(&[b, c, h, w2], |_| next());
        let root = (c as f32).sqrt();
        let mut corr = local_correlation(&left, &right).unwrap();
        corr.map_inplace(|v| v / root);
        let mut full = vec![corr.reshape(&[b * h * w1, 1, w2]).unwrap()];
        for _ in 1..levels {
            full.push(halve_last(full.last().unwrap()).unwrap());
        }
        let rc = RowCorrelation {
            left: left.data(),
            right: right.data(),
            c,
            h,
            w1,
            w2,
        };
        // (level-0 taps at these left indices, taps at level 3) -> expected [lo, hi).
        type Case<'a> = (&'a [isize], &'a [isize], (usize, usize));
        let cases: &[Case] = &[
            (&[13], &[], (8, 16)),
            (&[13, 21], &[], (8, 24)),
            (&[-2], &[], (0, 0)),
            (&[-1], &[], (0, 8)),
            (&[60], &[], (56, 61)),
            (&[61], &[], (0, 0)),
            (&[30], &[-1], (0, 32)),
            (&[], &[6], (48, 56)),
            (&[], &[7], (0, 0)),
        ];
        let mut pyr = BlockPyramid::default();
        for (l0, l3, (lo, hi)) in cases {
            let mut need = Needed::new();
            for &i0 in *l0 {
                need.add(Tap::At(i0, 0.5), 0, w2);
            }
            for &i0 in *l3 {
                need.add(Tap::At(i0, 0.5), 3, w2 >> 3);
            }
            for (row, x0, n) in [(0, 0, 32), (4, 32, 32), (5, 64, 6)] {
                rc.block_pyramid(row, (x0, n), need, levels, Some(root), &mut pyr);
                assert_eq!(
                    (pyr.start[0], pyr.start[0] + pyr.len[0]),
                    (*lo, *hi),
                    "{l0:?} {l3:?}"
                );
                for (l, full_l) in full.iter().enumerate() {
                    let wl = w2 >> l;
                    for i in 0..n {
                        let (chunk, start) = pyr.level(i, l);
                        assert!(start + chunk.len() <= wl);
                        let p = row * w1 + x0 + i;
                        let want = &full_l.data()[p * wl + start..p * wl + start + chunk.len()];
                        let same = chunk
                            .iter()
                            .zip(want)
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "{l0:?} {l3:?} row {row} x {} level {l}", x0 + i);
                    }
                }
            }
        }
    }
}
