//! Slabs: the cost-volume stage of the IGEV family computed on horizontal slabs of its
//! rows, so that the volume-sized tensors between its first 3-D convolutions (the
//! correlation or the concat stems up to the hourglass's first stride-2 stage) exist one
//! slab at a time (`MemoryPlan::cost_volume`); GREAT's 2-D attention stages use the same
//! helpers for their row bands.
//!
//! A slab runs through the very same layers as the whole volume; this module keeps the
//! row bookkeeping of [`crate::bands`] for the 3-D case: which of a slab's output rows
//! (along H, the 1/4-resolution rows) are exactly the whole volume's. A 3-D convolution
//! on the im2col path computes each output as one dot product whose terms do not depend
//! on where the slab lies (the same for a transposed convolution, phase by phase), so an
//! output row is exact when every input row it reads is exact or is the volume's own zero
//! padding; stride-2 layers need an even start, Winograd layers (the concat stems' 2-D
//! convolutions) a start on their tile grid. The slabs' exact rows are then copied out.

use crate::bands::{BandRows, RowConv};
use crate::{ModelError, Result};
use great_tensor::{ops, Tensor};
use rayon::prelude::*;
use std::ops::Range;

/// Disparity levels (at 1/4 resolution) at which a plan's slab height holds as given:
/// max_disp 192, the evaluation scripts' default.
const BASE_DISPARITIES: usize = 48;

/// Rows (a multiple of 8) per slab at the 1/4 resolution for a plan asking for `rows`,
/// for slabs whose tensors grow with the `disparities` levels and are held beside
/// volume-sized maps: fewer above 48 levels (max_disp 192; at least 8), so that they stay
/// about the same size at max_disp 768. `disparities` 0: as asked.
pub fn slab_rows(rows: usize, disparities: usize) -> usize {
    let scaled = if disparities > BASE_DISPARITIES {
        rows * BASE_DISPARITIES / disparities
    } else {
        rows
    };
    (scaled / 8 * 8).max(8)
}

/// A 3-D convolution along H (kernel `k`, stride `s`, padding `p`; never Winograd).
pub fn conv(b: BandRows, k: usize, s: usize, p: usize) -> Option<BandRows> {
    b.conv(RowConv {
        k,
        s,
        p,
        tile: None,
        window: false,
    })
}

/// The transposed convolution of the hourglass (kernel 4, stride 2, padding 1): output row
/// y = 2i - 1 + k reads input rows floor((y - 1) / 2) and floor((y + 1) / 2).
pub fn deconv(b: BandRows) -> Option<BandRows> {
    let (row0, h, full_h) = (2 * b.row0, 2 * b.h, 2 * b.full_h);
    let reads_exact = |i: isize| {
        i < 0 || i >= b.full_h as isize || (b.exact.0 as isize <= i && i < b.exact.1 as isize)
    };
    let is_exact = |y: usize| {
        let y = y as isize;
        reads_exact((y - 1).div_euclid(2)) && reads_exact((y + 1).div_euclid(2))
    };
    let first = (row0..row0 + h).find(|&y| is_exact(y))?;
    let end = (first..row0 + h)
        .find(|&y| !is_exact(y))
        .unwrap_or(row0 + h);
    Some(BandRows {
        row0,
        h,
        full_h,
        exact: (first, end),
    })
}

/// The band of input rows (of a map `in_h` rows high) that makes the output rows
/// `target` exact through `through`, with the smallest halo in steps of `align` rows (its
/// start a multiple of `align`). An output row sits at about `ratio.0 / ratio.1` input
/// rows per output row.
pub fn input_band(
    target: Range<usize>,
    in_h: usize,
    ratio: (usize, usize),
    align: usize,
    through: impl Fn(BandRows) -> Option<BandRows>,
) -> Result<BandRows> {
    let align = align.max(1);
    let lo = target.start * ratio.0 / ratio.1;
    let hi = (target.end * ratio.0).div_ceil(ratio.1).min(in_h);
    let mut halo = 0;
    loop {
        let a = lo.saturating_sub(halo) / align * align;
        let b = (hi + halo).min(in_h);
        let band = BandRows::input(a, b - a, in_h);
        if b > a && through(band).is_some_and(|o| o.covers(target.start, target.end)) {
            return Ok(band);
        }
        if a == 0 && b == in_h {
            return Err(ModelError::Input(format!(
                "no input rows make rows {target:?} exact (a layer's row geometry is not tracked)"
            )));
        }
        halo += align;
    }
}

/// `rows` of `total` in slabs of `step` rows.
pub fn chunks(total: usize, step: usize) -> impl Iterator<Item = Range<usize>> {
    let step = step.max(1);
    (0..total.div_ceil(step)).map(move |i| i * step..((i + 1) * step).min(total))
}

/// Rows `rows` (along the second-last axis) of `t`; the tensor itself when they are all.
pub fn take_rows(t: &Tensor, rows: Range<usize>) -> Result<std::borrow::Cow<'_, Tensor>> {
    let axis = t
        .rank()
        .checked_sub(2)
        .ok_or_else(|| ModelError::Input(format!("rows of a tensor of shape {:?}", t.shape())))?;
    if rows.start == 0 && rows.end == t.shape()[axis] {
        return Ok(std::borrow::Cow::Borrowed(t));
    }
    Ok(std::borrow::Cow::Owned(ops::narrow(
        t,
        axis,
        rows.start,
        rows.len(),
    )?))
}

/// Copies rows `rows` of the map (not of the slab) from `src`, a slab whose first row is
/// row `src_row0` of the map, into the same rows of `dst`. Both have the same shape but
/// for the rows (the second-last axis).
pub fn put_rows(dst: &mut Tensor, src: &Tensor, src_row0: usize, rows: Range<usize>) -> Result<()> {
    let r = dst.rank();
    let bad = || {
        ModelError::Input(format!(
            "rows {rows:?} of a slab {:?} from row {src_row0} into {:?}",
            src.shape(),
            dst.shape()
        ))
    };
    if r < 2 || src.rank() != r || dst.shape()[..r - 2] != src.shape()[..r - 2] {
        return Err(bad());
    }
    let (h, w, sh) = (dst.shape()[r - 2], dst.shape()[r - 1], src.shape()[r - 2]);
    if src.shape()[r - 1] != w
        || rows.start < src_row0
        || rows.end > src_row0 + sh
        || rows.end > h
        || rows.start > rows.end
    {
        return Err(bad());
    }
    if h == 0 || w == 0 {
        return Ok(());
    }
    let (n, s) = (rows.len() * w, (rows.start - src_row0) * w);
    dst.data_mut()
        .par_chunks_mut(h * w)
        .zip(src.data().par_chunks(sh * w))
        .for_each(|(d, x)| d[rows.start * w..][..n].copy_from_slice(&x[s..s + n]));
    Ok(())
}

/// [`put_rows`] into the map `dst`, made on the first slab: `src`'s shape with `full_h`
/// rows.
pub fn put_rows_into(
    dst: &mut Option<Tensor>,
    full_h: usize,
    src: &Tensor,
    src_row0: usize,
    rows: Range<usize>,
) -> Result<()> {
    let map = match dst {
        Some(t) => t,
        None => {
            let mut shape = src.shape().to_vec();
            let r = shape.len().checked_sub(2).ok_or_else(|| {
                ModelError::Input(format!("rows of a tensor of shape {:?}", src.shape()))
            })?;
            shape[r] = full_h;
            dst.insert(Tensor::zeros(&shape))
        }
    };
    put_rows(map, src, src_row0, rows)
}

/// The map [`put_rows_into`] made (an error when there were no slabs: an empty map).
pub fn filled(map: Option<Tensor>) -> Result<Tensor> {
    map.ok_or_else(|| ModelError::Input("a cost volume of no rows".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_deconv_doubles_the_rows_and_loses_its_edge_rows_inside_the_map() {
        // Inputs 4..12 of 20: outputs 8..24, of which 8 reads input 3 (outside).
        let b = deconv(BandRows::input(4, 8, 20)).unwrap();
        assert_eq!((b.row0, b.h, b.full_h), (8, 16, 40));
        assert_eq!(b.exact, (9, 23));
        // At the map's edges nothing is lost.
        let b = deconv(BandRows::input(0, 20, 20)).unwrap();
        assert_eq!(b.exact, (0, 40));
    }

    #[test]
    fn the_input_band_is_the_smallest_aligned_one() {
        let through = |b: BandRows| conv(b, 3, 1, 1).and_then(|b| conv(b, 3, 1, 1));
        let band = input_band(16..24, 64, (1, 1), 4, through).unwrap();
        assert_eq!((band.row0, band.h), (12, 16));
        // The map's own edges need no halo.
        let band = input_band(0..8, 64, (1, 1), 4, through).unwrap();
        assert_eq!((band.row0, band.h), (0, 12));
        // Stride 2: output rows 4..8 of a 32-row input.
        let band = input_band(4..8, 32, (2, 1), 2, |b| conv(b, 3, 2, 1)).unwrap();
        assert!(band.row0 <= 7 && band.row0 + band.h >= 16 && band.row0 % 2 == 0);
    }

    #[test]
    fn slabs_shrink_with_more_disparities() {
        assert_eq!(slab_rows(64, 48), 64);
        assert_eq!(slab_rows(64, 16), 64);
        assert_eq!(slab_rows(64, 192), 16);
        assert_eq!(slab_rows(8, 192), 8);
        assert_eq!(slab_rows(12, 16), 8);
    }

    #[test]
    fn rows_go_back_where_they_came_from() {
        let whole = Tensor::from_fn(&[2, 3, 10, 4], |i| i as f32);
        let slab = take_rows(&whole, 3..8).unwrap().into_owned();
        let mut out = Tensor::zeros(&[2, 3, 10, 4]);
        put_rows(&mut out, &slab, 3, 4..7).unwrap();
        for (i, (&a, &b)) in out.data().iter().zip(whole.data()).enumerate() {
            let row = i / 4 % 10;
            assert_eq!(a, if (4..7).contains(&row) { b } else { 0.0 });
        }
        assert!(put_rows(&mut out, &slab, 3, 2..5).is_err());
    }
}
