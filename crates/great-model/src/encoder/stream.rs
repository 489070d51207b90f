//! The lean plan's InstanceNorm trunk (RAFT-Stereo's and GREAT-RAFT's feature network,
//! RVC's context network): the stage at the 7x7 conv's resolution (the conv and layer1,
//! 64 channels at every pixel: 1.5 GB a map at Middlebury-F) held as one map in row bands
//! instead of two whole maps and a quarter.
//!
//! An InstanceNorm needs its whole map's statistics before any row of its output, so a
//! band schedule computes each convolution's statistics in a pass over the bands and
//! recomputes the convolution in the next pass. The first layer1 block recomputes the
//! stem instead (a quarter of a conv's work): each of its convs runs once; the second
//! must hold its input for the skip, and runs conv1 three times and conv2 twice. The statistics
//! are [`PlaneStats`] fed row by row in order, which is how `instance_norm_` computes
//! them on a whole map, and every band's rows are exact (`crate::bands`), so the output
//! is the whole trunk's, bit for bit (tests/memory_plan.rs).

use super::{EncoderTrunk, NormedConv, ResidualBlock};
use crate::bands::{copy_rows, input_rows_for, BandRows, RowConv};
use crate::layers::{Act, Conv2d, IN_EPS};
use crate::{ModelError, Result};
use great_tensor::ops::{self, PlaneStats};
use great_tensor::Tensor;
use rayon::prelude::*;

/// Band starts stay on this grid: the largest Winograd tile (F(4x4)).
const GRID: usize = 4;

/// The most bytes one band of a 64-channel map at the stem's resolution may take: 64 MiB
/// (88 rows at Middlebury-F's 2976 columns; a pass holds about four such maps).
const STREAM_BAND_BYTES: usize = 64 << 20;

/// A `[1, C, H, W]` map held as row bands `[a, b)` in order; bands every later band is
/// past are dropped, so that a map consumed band by band frees as it goes.
struct RowBands {
    c: usize,
    h: usize,
    w: usize,
    bands: Vec<(usize, usize, Option<Tensor>)>,
}

impl RowBands {
    fn new(c: usize, h: usize, w: usize) -> Self {
        Self {
            c,
            h,
            w,
            bands: Vec::new(),
        }
    }

    /// Appends rows `[a, a + rows of t)`.
    fn push(&mut self, a: usize, mut t: Tensor) -> Result<()> {
        // A band lives for a pass or more, perhaps in a larger band's reused buffer.
        t.shrink_to_fit();
        let (_, c, rows, w) = t.dims4("row band")?;
        let next = self.bands.last().map_or(0, |b| b.1);
        if (c, w) != (self.c, self.w) || a != next || a + rows > self.h {
            return Err(ModelError::Input(format!(
                "row band {:?} at row {a} of a {}x{}x{} map (next row {next})",
                t.shape(),
                self.c,
                self.h,
                self.w
            )));
        }
        self.bands.push((a, a + rows, Some(t)));
        Ok(())
    }

    /// Rows `[r0, r1)` as one `[1, C, r1 - r0, W]` tensor.
    fn gather(&self, r0: usize, r1: usize) -> Result<Tensor> {
        let (c, w, len) = (self.c, self.w, r1 - r0);
        let mut out = Tensor::for_overwrite(&[1, c, len, w]);
        let mut filled = 0;
        for (a, b, t) in &self.bands {
            let (lo, hi) = ((*a).max(r0), (*b).min(r1));
            if lo >= hi {
                continue;
            }
            let t = t.as_ref().ok_or_else(|| {
                ModelError::Input(format!("row band {a}..{b} read after it was dropped"))
            })?;
            crate::bands::copy_rows_at(t, *a, &mut out, r0, (lo, hi))?;
            filled += hi - lo;
        }
        if filled != len {
            return Err(ModelError::Input(format!(
                "rows {r0}..{r1} of a map whose bands hold {filled} of them"
            )));
        }
        Ok(out)
    }

    /// InstanceNorm with `norm`'s statistics, then `act`, on every band held.
    fn normalize(&mut self, norm: &[(f64, f64)], act: Act) -> Result<()> {
        for t in self.bands.iter_mut().filter_map(|b| b.2.as_mut()) {
            normalize(t, norm, act)?;
        }
        Ok(())
    }

    /// Drops the bands that end at or before `row`.
    fn release_before(&mut self, row: usize) {
        for (_, b, t) in &mut self.bands {
            if *b <= row {
                *t = None;
            }
        }
    }
}

/// Output bands `[a, b)` of `rows` rows covering `h`.
fn out_bands(h: usize, rows: usize) -> Vec<(usize, usize)> {
    (0..h)
        .step_by(rows.max(1))
        .map(|a| (a, (a + rows).min(h)))
        .collect()
}

/// Adds rows `[skip, skip + len)` of every channel of `y` (`[1, C, h, W]`) to `stats`.
fn push_stats(stats: &mut [PlaneStats], y: &Tensor, skip: usize, len: usize) -> Result<()> {
    let (_, c, h, w) = y.dims4("instance statistics")?;
    if c != stats.len() || skip + len > h {
        return Err(ModelError::Input(format!(
            "rows {skip}..{} of {:?} for {} channels' statistics",
            skip + len,
            y.shape(),
            stats.len()
        )));
    }
    stats
        .par_iter_mut()
        .zip(y.data().par_chunks(h * w))
        .for_each(|(s, plane)| {
            plane[skip * w..(skip + len) * w]
                .chunks(w)
                .for_each(|row| s.push_row(row))
        });
    Ok(())
}

fn finish(stats: &[PlaneStats]) -> Vec<(f64, f64)> {
    stats.iter().map(|s| s.mean_inv(IN_EPS)).collect()
}

/// InstanceNorm with the given statistics, then `act`, as `NormedConv::forward` does it.
fn normalize(y: &mut Tensor, norm: &[(f64, f64)], act: Act) -> Result<()> {
    let (_, c, h, w) = y.dims4("instance norm band")?;
    if c != norm.len() {
        return Err(ModelError::Input(format!(
            "{c} channels normalised with {} channels' statistics",
            norm.len()
        )));
    }
    let planes = y.data_mut().par_chunks_mut(h * w).zip(norm);
    if act == Act::Relu {
        // The ReLU in the same pass (the same bits, one pass over the band fewer).
        planes.for_each(|(plane, &(mean, inv))| {
            ops::normalize_plane_map(plane, mean, inv, ops::relu_f)
        });
        return Ok(());
    }
    planes.for_each(|(plane, &(mean, inv))| ops::normalize_plane(plane, mean, inv));
    act.apply_(y);
    Ok(())
}

/// The input rows for output rows `[a, b)` of the stack `f` over a map `h` rows high, and
/// where row `a` lies in the stack's output band.
fn rows_for(
    f: impl Fn(&BandRows) -> Option<BandRows> + Copy,
    (a, b): (usize, usize),
    h: usize,
    grid: usize,
) -> Result<(usize, usize, usize)> {
    let (r0, r1) = input_rows_for(f, (a, b), h, grid)
        .ok_or_else(|| ModelError::Input(format!("no exact band for rows {a}..{b} of {h}")))?;
    let band = f(&BandRows::input(r0, r1 - r0, h))
        .ok_or_else(|| ModelError::Input(format!("rows {r0}..{r1} make no exact band")))?;
    Ok((r0, r1, a - band.row0))
}

impl EncoderTrunk {
    /// Whether [`EncoderTrunk::forward_streamed`] applies: InstanceNorm, layer1's blocks
    /// with identity skips, and layer2 starting with a strided block.
    pub(super) fn streams(&self) -> bool {
        let [l1, l2, _] = &self.layers;
        self.conv1.instance
            && l1
                .iter()
                .all(|b| b.conv1.instance && b.downsample.is_none())
            && l2[0].downsample.as_ref().is_some_and(|d| d.instance)
    }

    /// [`EncoderTrunk::forward`] of one image (`[1, 3, H, W]`) with the stem's resolution
    /// in bands of at most `rows` rows (fewer on wide maps: [`STREAM_BAND_BYTES`]).
    pub(super) fn forward_streamed(&self, x: &Tensor, rows: usize) -> Result<Tensor> {
        let w = x.dims4("encoder trunk")?.3;
        let stem_w = w.div_ceil(RowConv::of(&self.conv1.conv).s);
        let by_bytes = STREAM_BAND_BYTES / (64 * 4 * stem_w.max(1));
        let rows = rows.min(by_bytes).max(GRID) / GRID * GRID;
        let _reuse = great_tensor::BandReuse::start(crate::bands::BAND_REUSE_BYTES);
        let [l1, l2, l3] = &self.layers;
        let Some((first, rest)) = l1.split_first() else {
            return Err(ModelError::Input("an encoder without layer1 blocks".into()));
        };
        let stem = Stem::new(&self.conv1, x, rows)?;
        let mut h = stream_first_block(first, &stem, rows)?;
        drop(stem);
        for block in rest {
            h = stream_identity_block(block, h, rows)?;
        }
        let mut t = consume_strided_block(&l2[0], h, (rows / 2).max(GRID))?;
        for block in l2[1..].iter().chain(l3) {
            t = block.forward_in_place(t)?;
        }
        Ok(t)
    }
}

/// The 7x7 conv, its InstanceNorm and ReLU, any rows of it on request: the statistics
/// from a pass over the image in bands (the raw conv dropped band by band), then each
/// request recomputes its rows from the image. The stem is a quarter of a layer1 conv's
/// work (3 input channels, 7x7, against 64 channels, 3x3), so recomputing it is cheaper
/// than holding its map where that would mean recomputing a layer1 conv instead.
struct Stem<'a> {
    conv: &'a NormedConv,
    image: &'a Tensor,
    /// Rows of the image and of the stem's output.
    h: usize,
    out_h: usize,
    out_w: usize,
    norm: Vec<(f64, f64)>,
}

impl<'a> Stem<'a> {
    fn new(conv: &'a NormedConv, image: &'a Tensor, rows: usize) -> Result<Self> {
        let (_, _, h, _) = image.dims4("encoder stem")?;
        let rc = RowConv::of(&conv.conv);
        let f = move |r: &BandRows| r.conv(rc);
        let whole = f(&BandRows::input(0, h, h))
            .ok_or_else(|| ModelError::Input(format!("the stem makes no rows of {h}")))?;
        let cout = conv.conv.weight().shape()[0];
        let mut stats = vec![PlaneStats::default(); cout];
        let mut out_w = 0;
        for (a, b) in out_bands(whole.full_h, rows) {
            let (r0, r1, skip) = rows_for(f, (a, b), h, GRID * rc.s)?;
            let y = conv.conv.forward(&ops::narrow(image, 2, r0, r1 - r0)?)?;
            push_stats(&mut stats, &y, skip, b - a)?;
            out_w = y.shape()[3];
        }
        Ok(Self {
            conv,
            image,
            h,
            out_h: whole.full_h,
            out_w,
            norm: finish(&stats),
        })
    }

    /// Output rows `[a, b)`, normalised and activated: the whole stem's bits (the rows are
    /// exact, `crate::bands`, and normalised with the whole map's statistics).
    fn rows(&self, (a, b): (usize, usize)) -> Result<Tensor> {
        let rc = RowConv::of(&self.conv.conv);
        let (r0, r1, skip) = rows_for(move |r: &BandRows| r.conv(rc), (a, b), self.h, GRID * rc.s)?;
        let y = self
            .conv
            .conv
            .forward(&ops::narrow(self.image, 2, r0, r1 - r0)?)?;
        let mut y = ops::narrow(&y, 2, skip, b - a)?;
        normalize(&mut y, &self.norm, Act::Relu)?;
        Ok(y)
    }
}

/// layer1's first block (InstanceNorm, identity skip) on the stem, in row bands, holding
/// one map: conv1's raw output while its statistics accumulate (its input, the stem's
/// rows, recomputed per band), then conv2's raw output in its place band by band, then
/// the block's output in conv2's (the skip's stem rows recomputed once more). Each conv
/// runs once; [`stream_identity_block`], which must hold its input for the skip, runs
/// conv1 three times and conv2 twice.
fn stream_first_block(block: &ResidualBlock, stem: &Stem<'_>, rows: usize) -> Result<RowBands> {
    let (h, w) = (stem.out_h, stem.out_w);
    let c1 = RowConv::of(&block.conv1.conv);
    let bands = out_bands(h, rows);
    let cout = block.conv1.conv.weight().shape()[0];

    let mut s1 = vec![PlaneStats::default(); cout];
    let mut y1 = RowBands::new(cout, h, w);
    for &(a, b) in &bands {
        let (r0, r1, skip) = rows_for(move |r: &BandRows| r.conv(c1), (a, b), h, GRID)?;
        let y = block.conv1.conv.forward(&stem.rows((r0, r1))?)?;
        push_stats(&mut s1, &y, skip, b - a)?;
        y1.push(a, ops::narrow(&y, 2, skip, b - a)?)?;
    }
    y1.normalize(&finish(&s1), Act::Relu)?;
    let (mut y2, n2) = stream_conv(&block.conv2.conv, y1, rows)?;

    let mut out = RowBands::new(cout, h, w);
    for band in &mut y2.bands {
        let (a, b) = (band.0, band.1);
        let mut y = band
            .2
            .take()
            .ok_or_else(|| ModelError::Input(format!("row band {a}..{b} dropped early")))?;
        normalize(&mut y, &n2, Act::Relu)?;
        ops::add_relu_(&mut y, &stem.rows((a, b))?)?;
        out.push(a, y)?;
    }
    Ok(out)
}

/// An InstanceNorm residual block with an identity skip, `x` in row bands in, row bands
/// out: a pass for conv1's statistics, one for conv2's, one for the output; `x`'s bands
/// are dropped as the output passes them.
fn stream_identity_block(block: &ResidualBlock, mut x: RowBands, rows: usize) -> Result<RowBands> {
    let h = x.h;
    let (c1, c2) = (
        RowConv::of(&block.conv1.conv),
        RowConv::of(&block.conv2.conv),
    );
    let first = move |r: &BandRows| r.conv(c1);
    let both = move |r: &BandRows| r.conv(c1)?.conv(c2);
    let bands = out_bands(h, rows);
    let cout = block.conv1.conv.weight().shape()[0];

    let mut s1 = vec![PlaneStats::default(); cout];
    for &(a, b) in &bands {
        let (r0, r1, skip) = rows_for(first, (a, b), h, GRID)?;
        let y = block.conv1.conv.forward(&x.gather(r0, r1)?)?;
        push_stats(&mut s1, &y, skip, b - a)?;
    }
    let n1 = finish(&s1);

    // The input rows of both convs for each band, for the two passes that follow.
    let inputs = bands
        .iter()
        .map(|&ab| rows_for(both, ab, h, GRID))
        .collect::<Result<Vec<_>>>()?;
    // conv2 of a band's rows from conv1's normalised output, and the input band it read.
    let second = |x: &RowBands, (r0, r1, _): (usize, usize, usize)| -> Result<(Tensor, Tensor)> {
        let xin = x.gather(r0, r1)?;
        let mut y1 = block.conv1.conv.forward(&xin)?;
        normalize(&mut y1, &n1, Act::Relu)?;
        Ok((block.conv2.conv.forward(&y1)?, xin))
    };
    let mut s2 = vec![PlaneStats::default(); cout];
    for (&(a, b), &rows) in bands.iter().zip(&inputs) {
        push_stats(&mut s2, &second(&x, rows)?.0, rows.2, b - a)?;
    }
    let n2 = finish(&s2);

    let mut out = RowBands::new(cout, h, x.w);
    for (i, (&(a, b), &rows)) in bands.iter().zip(&inputs).enumerate() {
        let (y2, xin) = second(&x, rows)?;
        // The input rows no later band reads go before this band's outputs are made (this
        // band has its copy in xin), so their buffers can serve those outputs; it cannot
        // raise a peak (at Middlebury-F it did not lower RAFT-Stereo's, which lies elsewhere).
        if let Some(next) = inputs.get(i + 1) {
            x.release_before(next.0);
        }
        let mut y = ops::narrow(&y2, 2, rows.2, b - a)?;
        drop(y2);
        normalize(&mut y, &n2, Act::Relu)?;
        ops::add_relu_(&mut y, &ops::narrow(&xin, 2, a - rows.0, b - a)?)?;
        drop(xin);
        out.push(a, y)?;
    }
    Ok(out)
}

/// A stride-1, same-size conv over a map in row bands: its raw output in the bands
/// `out_bands(h, rows)` and the InstanceNorm statistics of that output; `x`'s bands are
/// dropped as the pass goes past them.
fn stream_conv(conv: &Conv2d, mut x: RowBands, rows: usize) -> Result<(RowBands, Vec<(f64, f64)>)> {
    let h = x.h;
    let rc = RowConv::of(conv);
    let bands = out_bands(h, rows);
    let inputs = bands
        .iter()
        .map(|&ab| rows_for(move |r: &BandRows| r.conv(rc), ab, h, GRID))
        .collect::<Result<Vec<_>>>()?;
    let cout = conv.weight().shape()[0];
    let mut stats = vec![PlaneStats::default(); cout];
    let mut y = RowBands::new(cout, h, x.w);
    for (i, (&(a, b), &(r0, r1, skip))) in bands.iter().zip(&inputs).enumerate() {
        let xin = x.gather(r0, r1)?;
        // As in stream_identity_block: what no later band reads goes first.
        if let Some(next) = inputs.get(i + 1) {
            x.release_before(next.0);
        }
        let t = conv.forward(&xin)?;
        drop(xin);
        push_stats(&mut stats, &t, skip, b - a)?;
        y.push(a, ops::narrow(&t, 2, skip, b - a)?)?;
    }
    Ok((y, finish(&stats)))
}

/// layer2's first block (stride 2 with a 1x1 downsample) reading its input's row bands:
/// both convolutions' raw outputs (half resolution) made in bands while the input's are
/// dropped, normalised from their statistics, conv2 in bands of those, and the block's
/// output assembled as its last bands are finished; the same operations as
/// `ResidualBlock::forward`.
fn consume_strided_block(block: &ResidualBlock, mut x: RowBands, rows: usize) -> Result<Tensor> {
    let down = block
        .downsample
        .as_ref()
        .ok_or_else(|| ModelError::Input("a strided block without a downsample".into()))?;
    let h = x.h;
    let (c1, cd) = (RowConv::of(&block.conv1.conv), RowConv::of(&down.conv));
    let f = move |r: &BandRows| r.conv(c1)?.meet(&r.conv(cd)?);
    let whole = f(&BandRows::input(0, h, h))
        .ok_or_else(|| ModelError::Input(format!("layer2 makes no rows of {h}")))?;
    let ho = whole.full_h;
    let bands = out_bands(ho, rows);
    let cout = block.conv1.conv.weight().shape()[0];
    let (mut s1, mut sd) = (
        vec![PlaneStats::default(); cout],
        vec![PlaneStats::default(); cout],
    );
    let (mut y1, mut d): (Option<RowBands>, Option<RowBands>) = (None, None);
    for (i, &(a, b)) in bands.iter().enumerate() {
        let (r0, r1, skip) = rows_for(f, (a, b), h, GRID)?;
        let xin = x.gather(r0, r1)?;
        if let Some(&(na, nb)) = bands.get(i + 1) {
            x.release_before(rows_for(f, (na, nb), h, GRID)?.0);
        }
        for (conv, dst, stats) in [
            (&block.conv1.conv, &mut y1, &mut s1),
            (&down.conv, &mut d, &mut sd),
        ] {
            let y = conv.forward(&xin)?;
            push_stats(stats, &y, skip, b - a)?;
            let y = ops::narrow(&y, 2, skip, b - a)?;
            dst.get_or_insert_with(|| RowBands::new(cout, ho, y.shape()[3]))
                .push(a, y)?;
        }
    }
    drop(x);
    let (Some(mut y1), Some(mut d)) = (y1, d) else {
        return Err(ModelError::Input("layer2 on an empty map".into()));
    };
    y1.normalize(&finish(&s1), Act::Relu)?;
    d.normalize(&finish(&sd), Act::None)?;

    // conv2 in bands of y1 (dropped as passed), its statistics, then the output.
    let (mut y2, n2) = stream_conv(&block.conv2.conv, y1, rows)?;
    let mut out = Tensor::for_overwrite(&[1, cout, ho, y2.w]);
    for ((a, b, y), (_, _, dd)) in y2.bands.iter_mut().zip(d.bands.iter_mut()) {
        let (Some(mut y), Some(dd)) = (y.take(), dd.take()) else {
            return Err(ModelError::Input("layer2 band dropped early".into()));
        };
        normalize(&mut y, &n2, Act::Relu)?;
        ops::add_relu_(&mut y, &dd)?;
        copy_rows(&y, *a, &mut out, (*a, *b))?;
    }
    Ok(out)
}
