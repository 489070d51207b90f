//! Row bands: a stack of convolutions computed on a horizontal band of its input at a
//! time, so that a full-resolution stage (the context network's 7x7 conv and layer1, 64
//! channels at every pixel) holds one band of its maps instead of whole ones.
//!
//! A band is run through the very same layers as the whole map; what this module adds is
//! the bookkeeping of which of the band's output rows are exactly the whole map's rows:
//! an output row is exact when every input row it reads is exact or is the map's own zero
//! padding. On the Winograd path a whole output tile is computed from its input tile, so
//! a tile is exact only when all of its input rows are, and band starts are kept on the
//! tile grid (the rounding inside a tile depends on where the tile lies). With that, the
//! exact rows are bit for bit the whole map's, which the tests check.

use crate::layers::{Act, Conv2d};
use great_kernels::{PreparedConv2d, WinogradTile};
use great_tensor::Tensor;

/// The freed buffers a loop over row bands keeps for its next bands
/// ([`great_tensor::BandReuse`]): about two bands' worth (a band of a 64-channel
/// stem-resolution map is 64-73 MiB at Middlebury-F); 256 MiB took RAFT-Stereo-RVC's lean
/// peak there over 3 GiB.
pub const BAND_REUSE_BYTES: usize = 128 << 20;

/// Which rows of a map a band holds, and which of them are exact.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BandRows {
    /// The first row of the map the band holds.
    pub row0: usize,
    /// Rows held.
    pub h: usize,
    /// Rows of the whole map.
    pub full_h: usize,
    /// Rows `[lo, hi)` of the map (not of the band) that equal the whole map's.
    pub exact: (usize, usize),
}

/// A convolution along the rows: kernel, stride, padding, and the Winograd output tile
/// when it runs on the Winograd path; `window` when that layer runs on a band's window
/// ([`conv_band`]: only the tiles whose input rows the band holds exactly) instead of on
/// the band with zero padding at its edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowConv {
    pub k: usize,
    pub s: usize,
    pub p: usize,
    pub tile: Option<usize>,
    pub window: bool,
}

impl RowConv {
    /// The row geometry of `conv` as it runs.
    pub fn of(conv: &Conv2d) -> Self {
        Self::of_prepared(conv.prepared())
    }

    /// The row geometry of a prepared convolution as it runs.
    pub fn of_prepared(prepared: &PreparedConv2d) -> Self {
        let params = prepared.params();
        Self {
            k: prepared.weight().shape()[2],
            s: params.stride.0,
            p: params.padding.0,
            tile: prepared.winograd_tile().map(WinogradTile::m),
            window: false,
        }
    }

    /// The row geometry of `conv` as [`conv_band`] runs it: a Winograd layer on the band's
    /// window, any other on the band as it is.
    pub fn windowed(conv: &Conv2d) -> Self {
        Self::windowed_prepared(conv.prepared())
    }

    /// [`RowConv::windowed`] of a prepared convolution.
    pub fn windowed_prepared(prepared: &PreparedConv2d) -> Self {
        let c = Self::of_prepared(prepared);
        Self {
            window: c.tile.is_some(),
            ..c
        }
    }
}

impl BandRows {
    /// Rows `[row0, row0 + h)` of an input map `full_h` rows high, all exact.
    pub fn input(row0: usize, h: usize, full_h: usize) -> Self {
        Self {
            row0,
            h,
            full_h,
            exact: (row0, row0 + h),
        }
    }

    /// Whether the band holds every exact row of `[lo, hi)`.
    pub fn covers(&self, lo: usize, hi: usize) -> bool {
        self.exact.0 <= lo && hi <= self.exact.1
    }

    /// Whether row `r` of the band's own padded frame (negative: above it) is what the
    /// whole map's convolution reads there: an exact row, or the map's zero padding.
    fn reads_exact(&self, r: isize) -> bool {
        if r < 0 {
            return self.row0 == 0;
        }
        let r = r as usize;
        if r >= self.h {
            return self.row0 + self.h == self.full_h;
        }
        let g = self.row0 + r;
        self.exact.0 <= g && g < self.exact.1
    }

    /// The band a convolution makes of this one; `None` when its rows do not line up with
    /// the whole map's (a start off the stride or the Winograd tile grid) or none is exact.
    pub fn conv(&self, c: RowConv) -> Option<BandRows> {
        if c.window {
            return self.window_conv(c);
        }
        if c.s == 0 || !self.row0.is_multiple_of(c.s) || self.h + 2 * c.p < c.k {
            return None;
        }
        let out = |h: usize| (h + 2 * c.p - c.k) / c.s + 1;
        let row0 = self.row0 / c.s;
        if let Some(m) = c.tile {
            if !row0.is_multiple_of(m) {
                return None;
            }
        }
        let h = out(self.h);
        let rows_exact = |lo: isize, hi: isize| (lo..hi).all(|r| self.reads_exact(r));
        let is_exact = |j: usize| -> bool {
            let (s, p, k) = (c.s as isize, c.p as isize, c.k as isize);
            match c.tile {
                // The tile of j reads input rows [t0 - 1, t0 + m + 1).
                Some(m) => {
                    let t0 = (j / m * m) as isize;
                    rows_exact(t0 - p, t0 + m as isize + p)
                }
                None => {
                    let j = j as isize;
                    rows_exact(j * s - p, j * s - p + k)
                }
            }
        };
        let first = (0..h).find(|&j| is_exact(j))?;
        let end = (first..h).find(|&j| !is_exact(j)).unwrap_or(h);
        Some(BandRows {
            row0,
            h,
            full_h: out(self.full_h),
            exact: (row0 + first, row0 + end),
        })
    }

    /// The band a Winograd layer makes of this one on its window: the tiles whose input
    /// rows (`m t - 1 .. m t + m + 1` inside the map) are all exact, the output holding
    /// just their rows (see `great_kernels::PreparedConv2d::forward_rows`).
    fn window_conv(&self, c: RowConv) -> Option<BandRows> {
        let m = c.tile?;
        if (c.k, c.s, c.p) != (3, 1, 1) {
            return None;
        }
        let (first, end) = great_kernels::tile_rows_inside(m, self.full_h, self.exact)?;
        let row0 = m * first;
        let h = (m * end).min(self.full_h) - row0;
        Some(BandRows {
            row0,
            h,
            full_h: self.full_h,
            exact: (row0, row0 + h),
        })
    }

    /// The band of an elementwise op of two bands (the residual sum, a blend): the same
    /// rows with the exact rows both have; of bands of other rows (a windowed layer's
    /// output beside another band), just the rows exact in both, as a band that holds
    /// only them (what the op's caller reads of each).
    pub fn meet(&self, other: &BandRows) -> Option<BandRows> {
        if self.full_h != other.full_h {
            return None;
        }
        let exact = (
            self.exact.0.max(other.exact.0),
            self.exact.1.min(other.exact.1),
        );
        if exact.0 >= exact.1 {
            return None;
        }
        if (self.row0, self.h) == (other.row0, other.h) {
            return Some(BandRows { exact, ..*self });
        }
        Some(BandRows {
            row0: exact.0,
            h: exact.1 - exact.0,
            full_h: self.full_h,
            exact,
        })
    }
}

/// The fewest input rows `[r0, r1)` of a map `full_h` rows high, `r0` on `grid`, whose band
/// `f` (the band a stack of layers makes of its input band) is exact on the rows
/// `[lo, hi)`; `None` when no band is (then the stage runs whole).
pub fn input_rows_for(
    f: impl Fn(&BandRows) -> Option<BandRows>,
    (lo, hi): (usize, usize),
    full_h: usize,
    grid: usize,
) -> Option<(usize, usize)> {
    if lo >= hi || hi > full_h || grid == 0 {
        return None;
    }
    let out = |r0: usize, r1: usize| f(&BandRows::input(r0, r1 - r0, full_h));
    // Input rows per output row (a strided stack's output row lo reads from about
    // lo * ratio on; starting at lo would take every row in between).
    let ratio = out(0, full_h).map_or(1, |b| (full_h / b.full_h.max(1)).max(1));
    // The top edge first, with the band open to the map's bottom: the exact rows' top
    // depends on the band's top alone once the band is tall enough.
    let mut r0 = (lo * ratio).min(full_h - 1) / grid * grid;
    while out(r0, full_h).is_none_or(|b| b.exact.0 > lo) {
        if r0 == 0 {
            return None;
        }
        r0 = r0.saturating_sub(grid);
    }
    ((hi * ratio).clamp(r0 + 1, full_h)..=full_h)
        .find(|&r1| out(r0, r1).is_some_and(|b| b.covers(lo, hi)))
        .map(|r1| (r0, r1))
}

/// A band of a map computed by [`conv_band`]: rows from `row0`, of which `exact` (map
/// rows) are the whole map's.
#[derive(Debug)]
pub struct Band {
    pub t: Tensor,
    pub row0: usize,
    pub exact: (usize, usize),
}

impl Band {
    /// A band whose rows are all exact.
    pub fn exact(t: Tensor, row0: usize) -> crate::Result<Self> {
        let h = t.dims4("band")?.2;
        Ok(Self {
            t,
            row0,
            exact: (row0, row0 + h),
        })
    }

    /// This band as a part of a windowed layer's input.
    pub fn part(&self) -> (&Tensor, usize) {
        (&self.t, self.row0)
    }
}

/// `act(conv(cat(parts)))` on a band of a map `full_h` rows high, as
/// [`RowConv::windowed`] says it runs: a Winograd layer on the tile rows that read only
/// rows inside `usable` (map rows) that every part (a tensor and its first map row)
/// holds, all exact; any other layer on the parts as they are (then they hold the same
/// rows), its exact rows those [`BandRows::conv`] gives from `usable`. The exact rows are
/// the whole map's bits.
pub fn conv_band(
    conv: &Conv2d,
    parts: &[(&Tensor, usize)],
    usable: (usize, usize),
    full_h: usize,
    act: Act,
) -> crate::Result<Band> {
    let prepared = conv.prepared();
    if prepared.winograd_tile().is_some() && matches!(act, Act::Relu | Act::None) {
        let (t, row0) = prepared.forward_rows(parts, usable, full_h, act == Act::Relu)?;
        return Band::exact(t, row0);
    }
    let Some(&(first, row0)) = parts.first() else {
        return Err(crate::ModelError::Input("a band conv of no inputs".into()));
    };
    let h = first.dims4("conv_band")?.2;
    for (t, r0) in parts {
        if (*r0, t.dims4("conv_band")?.2) != (row0, h) {
            return Err(crate::ModelError::Input(format!(
                "a band conv off the Winograd path on parts of other rows: {:?} from {r0} beside {h} from {row0}",
                t.shape()
            )));
        }
    }
    let input = BandRows {
        row0,
        h,
        full_h,
        exact: (usable.0.max(row0), usable.1.min(row0 + h)),
    };
    let out = (input.exact.0 < input.exact.1)
        .then(|| input.conv(RowConv::of(conv)))
        .flatten()
        .ok_or_else(|| {
            crate::ModelError::Input(format!(
                "no exact row of a band conv from rows {}..{} of {full_h}",
                input.exact.0, input.exact.1
            ))
        })?;
    let t = conv.forward_cat_act(&parts.iter().map(|p| p.0).collect::<Vec<_>>(), act)?;
    Ok(Band {
        t,
        row0: out.row0,
        exact: out.exact,
    })
}

/// Rows `[r0, r1)` of a map from `band`, a band of it whose first row is `band_row0`.
pub fn rows_of_band(
    band: &Tensor,
    band_row0: usize,
    (r0, r1): (usize, usize),
) -> crate::Result<Tensor> {
    let h = band.dims4("rows_of_band")?.2;
    if r0 < band_row0 || r1 > band_row0 + h || r0 > r1 {
        return Err(crate::ModelError::Input(format!(
            "rows {r0}..{r1} of a band of {h} rows from row {band_row0}"
        )));
    }
    Ok(great_tensor::ops::narrow(band, 2, r0 - band_row0, r1 - r0)?)
}

/// Copies rows `[a, b)` of a map from `src`, a band of it whose first row is `src_row0`,
/// into the same rows of `dst`, the whole map (both `[N, C, h, W]`).
pub fn copy_rows(
    src: &Tensor,
    src_row0: usize,
    dst: &mut Tensor,
    rows: (usize, usize),
) -> crate::Result<()> {
    copy_rows_at(src, src_row0, dst, 0, rows)
}

/// [`copy_rows`] into a band of the map as well: `dst` holds its rows from `dst_row0`.
pub fn copy_rows_at(
    src: &Tensor,
    src_row0: usize,
    dst: &mut Tensor,
    dst_row0: usize,
    (a, b): (usize, usize),
) -> crate::Result<()> {
    use rayon::prelude::*;
    let (n, c, sh, w) = src.dims4("copy_rows")?;
    let (dn, dc, dh, dw) = dst.dims4("copy_rows")?;
    if (dn, dc, dw) != (n, c, w)
        || a < src_row0
        || b > src_row0 + sh
        || a < dst_row0
        || b > dst_row0 + dh
        || a > b
    {
        return Err(crate::ModelError::Input(format!(
            "rows {a}..{b} of a band {:?} at row {src_row0} into {:?} at row {dst_row0}",
            src.shape(),
            dst.shape()
        )));
    }
    let len = (b - a) * w;
    let (skip, at) = ((a - src_row0) * w, (a - dst_row0) * w);
    dst.data_mut()
        .par_chunks_mut(dh * w)
        .zip(src.data().par_chunks(sh * w))
        .for_each(|(d, s)| d[at..at + len].copy_from_slice(&s[skip..skip + len]));
    Ok(())
}

/// How a stage is computed when memory is short: in row bands of about this many rows of
/// its output (at the stage's output resolution), or whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Banding {
    /// Whole maps: the default, fastest where memory allows.
    #[default]
    Whole,
    /// Bands of this many output rows (a multiple of 4 is kept).
    Rows(usize),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conv3(tile: Option<usize>) -> RowConv {
        RowConv {
            k: 3,
            s: 1,
            p: 1,
            tile,
            window: false,
        }
    }

    #[test]
    fn a_windowed_winograd_conv_keeps_the_tiles_whose_input_rows_are_exact() {
        let win = RowConv {
            window: true,
            ..conv3(Some(4))
        };
        // Rows 5..30 held: tile 8..12 reads 7..13, the first whose rows are all there
        // (4..8 reads 3..9); the last, 24..28, reads 23..29.
        let b = BandRows::input(5, 25, 40).conv(win).unwrap();
        assert_eq!((b.row0, b.h, b.exact), (8, 20, (8, 28)));
        // Only the exact rows are read: a band exact on 9..30 starts a tile lower.
        let inexact = BandRows {
            exact: (9, 30),
            ..BandRows::input(5, 25, 40)
        };
        assert_eq!(inexact.conv(win).unwrap().row0, 12);
        // The map's padding is its own: the whole map gives every row.
        let b = BandRows::input(0, 38, 38).conv(win).unwrap();
        assert_eq!((b.row0, b.h), (0, 38));
        // Two windowed convs lose a tile and a row at an inner edge, where on the band
        // with zero padding they lose two tiles.
        let two = |c: RowConv| move |r: &BandRows| r.conv(c)?.conv(c);
        let (w0, _) = input_rows_for(two(win), (20, 28), 64, 1).unwrap();
        let (p0, _) = input_rows_for(two(conv3(Some(4))), (20, 28), 64, 4).unwrap();
        assert_eq!((w0, p0), (15, 12));
        // Bands of other rows meet on the rows exact in both.
        let a = BandRows::input(8, 20, 40);
        let m = a.meet(&BandRows::input(4, 18, 40)).unwrap();
        assert_eq!((m.row0, m.h, m.exact), (8, 14, (8, 22)));
    }

    #[test]
    fn a_direct_conv_loses_one_row_at_an_inner_edge_and_none_at_the_map_border() {
        let b = BandRows::input(0, 10, 20).conv(conv3(None)).unwrap();
        assert_eq!(b.exact, (0, 9));
        let b = BandRows::input(10, 10, 20).conv(conv3(None)).unwrap();
        assert_eq!(b.exact, (11, 20));
        let b = BandRows::input(4, 10, 20).conv(conv3(None)).unwrap();
        assert_eq!(b.exact, (5, 13));
    }

    #[test]
    fn a_winograd_conv_loses_whole_tiles_and_needs_the_tile_grid() {
        // Tiles of 4: rows 4..8 read 3..9, so an inner top edge at 4 loses the tile 4..8.
        let b = BandRows::input(4, 12, 40).conv(conv3(Some(4))).unwrap();
        assert_eq!(b.exact, (8, 12));
        assert_eq!(BandRows::input(2, 12, 40).conv(conv3(Some(4))), None);
        // At the map's top and bottom the zero padding is the map's own.
        let b = BandRows::input(0, 40, 40).conv(conv3(Some(4))).unwrap();
        assert_eq!(b.exact, (0, 40));
    }

    #[test]
    fn the_input_rows_of_a_stack_are_the_fewest_on_the_grid() {
        // Two direct 3x3 convs: rows 20..30 need input rows 18..32 (r0 on a grid of 4: 16).
        let two = |r: &BandRows| r.conv(conv3(None))?.conv(conv3(None));
        assert_eq!(input_rows_for(two, (20, 30), 64, 4), Some((16, 32)));
        // At the map's edges its own padding is exact.
        assert_eq!(input_rows_for(two, (0, 10), 64, 4), Some((0, 12)));
        assert_eq!(input_rows_for(two, (50, 64), 64, 4), Some((48, 64)));
        // Two F(4x4) convs: each loses a whole tile at an inner edge.
        let f4 = |r: &BandRows| r.conv(conv3(Some(4)))?.conv(conv3(Some(4)));
        let (r0, r1) = input_rows_for(f4, (20, 28), 64, 4).unwrap();
        assert_eq!(r0, 12);
        let b = f4(&BandRows::input(r0, r1 - r0, 64)).unwrap();
        assert!(b.covers(20, 28));
        assert!(!f4(&BandRows::input(r0, r1 - 1 - r0, 64))
            .unwrap()
            .covers(20, 28));
    }

    #[test]
    fn a_strided_conv_halves_the_rows_and_needs_an_even_start() {
        let c = RowConv {
            k: 3,
            s: 2,
            p: 1,
            tile: None,
            window: false,
        };
        let b = BandRows::input(8, 16, 64).conv(c).unwrap();
        assert_eq!((b.row0, b.h, b.full_h), (4, 8, 32));
        // Output row 4 reads input rows 7..10 (7 is outside the band), row 11 reads 21..24.
        assert_eq!(b.exact, (5, 12));
        assert_eq!(BandRows::input(7, 16, 64).conv(c), None);
    }
}
